//! The beam pass of paper §5: a coarse pre-pass traces one ray per corner of every 4×4 pixel
//! block, with a footprint wide enough that no geometry slips between the corner rays, and
//! gives each block a conservative distance to start its rays from.

use glam::DVec3;
use rayon::prelude::*;

use super::{Backend, CounterSums, RayGen};
use crate::cpu_trace::{self, Counters, Hit, PacketBackend, PacketStats, Ray, TraceOptions};
use crate::octree::Octree;

/// Side of a beam block in pixels (in [`crate::interface`], shared with the shader).
pub use crate::interface::BEAM_BLOCK;
/// LOD footprint of beam rays in pixels: 2·√2 block sizes, so geometry cannot slip between
/// the corner rays.
pub const BEAM_LOD: f32 = BEAM_BLOCK as f32 * 2.83;

/// `ray` re-parameterised to start at `t0`: origin moved there, footprint kept consistent.
pub(super) fn moved(ray: &Ray, t0: f32) -> Ray {
    if t0 <= 0.0 {
        return *ray;
    }
    Ray {
        origin: ray.origin + ray.dir * t0,
        origin_size: ray.origin_size + t0 * ray.dir_size,
        t_max: ray.t_max - t0,
        ..*ray
    }
}

/// Trace `ray` starting at `t0` (its origin moved there, footprint kept consistent).
pub(super) fn trace_from(
    o: &Octree,
    ray: &Ray,
    t0: f32,
    opts: &TraceOptions,
    c: &mut Counters,
) -> (Option<Hit>, bool) {
    let t0 = t0.max(0.0);
    let (hit, capped) = cpu_trace::trace_counted(o, &moved(ray, t0), opts, c);
    (hit.map(|h| Hit { t: h.t + t0, ..h }), capped)
}

/// The beam pass: for each 4×4 block corner, a conservative distance that no geometry of the
/// block's rays lies before (`+∞` where the corner ray misses). Traced by the frame's backend,
/// a row of corners at a time.
pub(super) fn beam_pass(
    o: &Octree,
    gen: &RayGen,
    backend: Backend,
    w: u32,
    h: u32,
    sums: &mut CounterSums,
) -> (Vec<f32>, u32) {
    let cw = w.div_ceil(BEAM_BLOCK) + 1;
    let ch = h.div_ceil(BEAM_BLOCK) + 1;
    let opts = TraceOptions {
        contours: false,
        ..Default::default()
    };
    // Bands of 4 corner rows, traced in 4x4 blocks of corners (one 16-lane packet, or two of
    // 8), as the fine pass traces pixels: coherent packets.
    let bands: Vec<(Vec<f32>, CounterSums)> = (0..ch.div_ceil(4))
        .into_par_iter()
        .map(|band| {
            let mut s = CounterSums::default();
            let mut c = Counters::default();
            let j0 = band * 4;
            let rows = (ch - j0).min(4);
            // Lane l of block b holds corner (i, j0 + jj).
            let corner = |k: usize| {
                let (b, l) = (k as u32 / 16, k as u32 % 16);
                (b * 4 + l % 4, l / 4)
            };
            let mut rays = vec![Ray::idle(); (cw.div_ceil(4) * 16) as usize];
            let corner_rows: [DVec3; 4] =
                std::array::from_fn(|k| gen.row(((j0 + k as u32) * BEAM_BLOCK) as f64));
            for (b, block) in rays.chunks_mut(16).enumerate() {
                let columns: [DVec3; 4] = std::array::from_fn(|k| {
                    gen.column(((b as u32 * 4 + k as u32) * BEAM_BLOCK) as f64)
                });
                let dirs = RayGen::block_dirs(&columns, &corner_rows);
                for (l, ray) in block.iter_mut().enumerate() {
                    let (i, jj) = corner(b * 16 + l);
                    if i < cw && jj < rows {
                        *ray = gen.ray_along(dirs[l], BEAM_LOD);
                    }
                }
            }
            s.beam_rays += (cw * rows) as u64;
            let hits: Vec<Option<Hit>> = match backend {
                Backend::CpuScalar => rays
                    .iter()
                    .map(|ray| {
                        if ray.t_max < 0.0 {
                            None
                        } else {
                            cpu_trace::trace_counted(o, ray, &opts, &mut c).0
                        }
                    })
                    .collect(),
                Backend::Cpu | Backend::Vulkan | Backend::Wgpu => {
                    let mut out = vec![None; rays.len()];
                    let mut stats = PacketStats::default();
                    cpu_trace::trace_rays_with(
                        PacketBackend::detect(),
                        o,
                        &rays,
                        &opts,
                        &mut out,
                        &mut stats,
                        Some(&mut c),
                    );
                    out
                }
            };
            let mut t = vec![f32::INFINITY; (cw * rows) as usize];
            for (k, hit) in hits.into_iter().enumerate() {
                let (i, jj) = corner(k);
                if i < cw && jj < rows {
                    if let Some(hit) = hit {
                        t[(jj * cw + i) as usize] =
                            (hit.t - 0.5 * (-(hit.level as f32)).exp2()).max(0.0);
                    }
                }
            }
            s.add(&c);
            (t, s)
        })
        .collect();
    let mut out = Vec::with_capacity((cw * ch) as usize);
    for (t, s) in bands {
        out.extend(t);
        sums.merge(&s);
    }
    (out, cw)
}
