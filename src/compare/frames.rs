//! Hit buffers of two ray casters side by side: the CPU/GPU cross-check.

use crate::render::Frame;

/// How two frames of the same rays differ.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FrameDiff {
    pub pixels: u64,
    /// Fraction of pixels where both miss, or both hit the same voxel (node and child).
    pub same_voxel: f64,
    /// Fraction of pixels where exactly one hits.
    pub hit_mismatch: f64,
    /// Largest `|t_a − t_b| / t_b` over pixels with the same voxel.
    pub t_rel_max: f64,
    /// Up to 16 pixel indices whose voxels differ, for debugging.
    pub differing: Vec<u32>,
}

/// Compare `a` with the reference `b` (same size; panics otherwise).
pub fn diff_frames(a: &Frame, b: &Frame) -> FrameDiff {
    assert_eq!(
        (a.width, a.height),
        (b.width, b.height),
        "frames of different sizes"
    );
    let (mut same, mut mismatch, mut t_rel_max) = (0u64, 0u64, 0f64);
    let mut differing = Vec::new();
    for (i, (ha, hb)) in a.hits.iter().zip(&b.hits).enumerate() {
        match (ha, hb) {
            (None, None) => same += 1,
            (Some(x), Some(y)) if (x.node, x.child) == (y.node, y.child) => {
                same += 1;
                let rel = (x.t as f64 - y.t as f64).abs() / (y.t as f64).abs().max(1e-30);
                t_rel_max = t_rel_max.max(if x.t == y.t { 0.0 } else { rel });
            }
            _ => {
                mismatch += (ha.is_some() != hb.is_some()) as u64;
                if differing.len() < 16 {
                    differing.push(i as u32);
                }
            }
        }
    }
    let n = a.hits.len().max(1) as f64;
    FrameDiff {
        pixels: a.hits.len() as u64,
        same_voxel: same as f64 / n,
        hit_mismatch: mismatch as f64 / n,
        t_rel_max,
        differing,
    }
}
