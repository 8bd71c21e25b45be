//! The post-process blur of paper §6, by projected voxel size.

use rayon::prelude::*;

use super::Frame;

/// The post-process blur of paper §6: each pixel averages a disc whose radius is its voxel's
/// projected size in pixels, shrunk to any smaller radius it meets (no bleeding from finer
/// voxels). Pixels whose voxel is at most one pixel wide are copied.
pub fn blur(f: &Frame, rgb: &[[f32; 3]]) -> Vec<[f32; 3]> {
    const MAX_R: i32 = 24;
    let radius: Vec<f32> = f
        .hits
        .iter()
        .map(|h| match h {
            Some(h) => ((-(h.level as f32)).exp2() / (h.t.max(1e-30) * f.pixel_angle))
                .clamp(1.0, MAX_R as f32),
            None => 1.0,
        })
        .collect();
    let mut offsets: Vec<(i32, i32, f32)> = Vec::new();
    for dy in -MAX_R..=MAX_R {
        for dx in -MAX_R..=MAX_R {
            let d = ((dx * dx + dy * dy) as f32).sqrt();
            if d <= MAX_R as f32 {
                offsets.push((dx, dy, d));
            }
        }
    }
    offsets.sort_by(|a, b| a.2.total_cmp(&b.2));
    let (w, h) = (f.width as i32, f.height as i32);
    (0..(w * h) as usize)
        .into_par_iter()
        .map(|i| {
            let mut r = radius[i];
            if r <= 1.0 || f.hits[i].is_none() {
                return rgb[i];
            }
            let (x, y) = (i as i32 % w, i as i32 / w);
            let (mut acc, mut wsum) = ([0.0f32; 3], 0.0f32);
            for &(dx, dy, d) in &offsets {
                if d >= r {
                    break;
                }
                let (sx, sy) = (x + dx, y + dy);
                if sx < 0 || sy < 0 || sx >= w || sy >= h {
                    continue;
                }
                let j = (sy * w + sx) as usize;
                if f.hits[j].is_none() {
                    continue;
                }
                r = r.min(radius[j].max(d + 0.5));
                let wt = (r - d).clamp(0.0, 1.0);
                for k in 0..3 {
                    acc[k] += rgb[j][k] * wt;
                }
                wsum += wt;
            }
            if wsum > 0.0 {
                acc.map(|a| a / wsum)
            } else {
                rgb[i]
            }
        })
        .collect()
}
