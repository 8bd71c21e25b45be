//! Shading: hit buffers of voxels ([`shade`]) and of triangles ([`shade_triangles`]) into linear
//! RGB, mode for mode alike, over one [`BACKGROUND`]; sRGB output bytes ([`to_srgb8`]).

use glam::Vec3;
use rayon::prelude::*;

use super::triangles::{hit_color, hit_normal, TriangleFrame, NO_MEANING};
use super::{Frame, RayGen, RenderOptions};
use crate::cpu_trace::Hit;
use crate::mesh::Mesh;
use crate::octree::Octree;

/// The colour of a miss (linear RGB): dark grey-blue, on every backend and for triangles
/// (`shaders/trace.wgsl` has the same value).
pub const BACKGROUND: [f32; 3] = [0.05, 0.06, 0.09];

/// What to show.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shade {
    /// Voxel colour with headlight Lambert shading.
    Color,
    Normal,
    Depth,
    Iterations,
    Level,
}

/// Colour and normal of a hit voxel (white and the view-facing normal without attributes).
pub fn hit_attributes(o: &Octree, hit: &Hit, view: Vec3) -> ([u8; 4], Vec3) {
    o.voxel_attributes(hit.node, hit.child)
        .unwrap_or(([255, 255, 255, 255], -view))
}

fn heat(v: f32) -> [f32; 3] {
    let v = v.clamp(0.0, 1.0);
    [
        (1.5 - (4.0 * v - 3.0).abs()).clamp(0.0, 1.0),
        (1.5 - (4.0 * v - 2.0).abs()).clamp(0.0, 1.0),
        (1.5 - (4.0 * v - 1.0).abs()).clamp(0.0, 1.0),
    ]
}

/// Headlight Lambert factor of the colour shading: `0.15 + 0.85·|n·(−d)|`.
pub(crate) fn lambert(n: Vec3, d: Vec3) -> f32 {
    0.15 + 0.85 * n.dot(-d).abs()
}

/// False colour of a unit normal: `(n + 1) / 2` as sRGB bytes, back in linear RGB.
pub(crate) fn normal_color(n: Vec3) -> [f32; 3] {
    let n = n * 0.5 + 0.5;
    [n.x, n.y, n.z].map(|c| crate::srgb::decode((c * 255.0) as u8))
}

/// Grey of the depth shading: near white, far dark, over the frame's hit range.
pub(crate) fn depth_gray(t: f32, tmin: f32, tmax: f32) -> [f32; 3] {
    let v = if tmax > tmin {
        1.0 - (t - tmin) / (tmax - tmin)
    } else {
        1.0
    };
    [v * v; 3]
}

/// The linear RGB of every pixel of a `width`-wide hit buffer traced by `gen`: [`BACKGROUND`]
/// for a miss, `color(hit, d, t_range)` for a hit, with `d` the pixel's ray direction and
/// `t_range` the frame's smallest and largest hit distance (`t` of a hit).
fn shade_hits<H: Sync>(
    hits: &[Option<H>],
    width: u32,
    gen: &RayGen,
    t: impl Fn(&H) -> f32,
    color: impl Fn(&H, Vec3, (f32, f32)) -> [f32; 3] + Sync,
) -> Vec<[f32; 3]> {
    let (mut tmin, mut tmax) = (f32::INFINITY, 0.0f32);
    for h in hits.iter().flatten() {
        tmin = tmin.min(t(h));
        tmax = tmax.max(t(h));
    }
    hits.par_iter()
        .enumerate()
        .map(|(i, hit)| {
            let Some(hit) = hit else {
                return BACKGROUND;
            };
            let (x, y) = (i as u32 % width, i as u32 / width);
            let d = gen.ray(x as f64 + 0.5, y as f64 + 0.5, 0.0).dir;
            color(hit, d, (tmin, tmax))
        })
        .collect()
}

/// Shade a frame into linear RGB (misses: [`BACKGROUND`]).
pub fn shade(o: &Octree, f: &Frame, opts: &RenderOptions, mode: Shade) -> Vec<[f32; 3]> {
    let gen = RayGen::new(&opts.camera, &o.transform, f.width, f.height);
    shade_hits(
        &f.hits,
        f.width,
        &gen,
        |h| h.t,
        |hit, d, (tmin, tmax)| match mode {
            Shade::Color => {
                let (c, n) = hit_attributes(o, hit, d);
                let lambert = lambert(n, d);
                [
                    crate::srgb::decode(c[0]) * lambert,
                    crate::srgb::decode(c[1]) * lambert,
                    crate::srgb::decode(c[2]) * lambert,
                ]
            }
            Shade::Normal => normal_color(hit_attributes(o, hit, d).1),
            Shade::Depth => depth_gray(hit.t, tmin, tmax),
            Shade::Iterations => heat(hit.iterations as f32 / 100.0),
            Shade::Level => heat(hit.level as f32 / 16.0),
        },
    )
}

/// Shade a triangle frame into linear RGB, mode for mode like [`shade`]:
/// - `Color`: surface colour ([`hit_color`]) × headlight Lambert `0.15 + 0.85·|n·(-d)|` with
///   the interpolated normal ([`hit_normal`]);
/// - `Normal`: `n·0.5 + 0.5` through 8 bits, as the voxel renderer shows it;
/// - `Depth`: `(1 - (t - t_min)/(t_max - t_min))²` over the frame's hits;
/// - `Iterations`, `Level`: meaningless for triangles; hits are [`NO_MEANING`] (black).
///
/// Misses get the voxel renderer's background.
pub fn shade_triangles(mesh: &Mesh, f: &TriangleFrame, mode: Shade) -> Vec<[f32; 3]> {
    shade_hits(
        &f.hits,
        f.width,
        &f.gen,
        |h| h.t,
        |hit, d, (tmin, tmax)| match mode {
            Shade::Color => {
                let n = hit_normal(mesh, hit);
                let c = hit_color(mesh, f, hit, d);
                (c * lambert(n, d)).to_array()
            }
            Shade::Normal => normal_color(hit_normal(mesh, hit)),
            Shade::Depth => depth_gray(hit.t, tmin, tmax),
            Shade::Iterations | Shade::Level => NO_MEANING,
        },
    )
}

/// Linear RGB to sRGB bytes.
pub fn to_srgb8(rgb: &[[f32; 3]]) -> Vec<u8> {
    rgb.iter()
        .flat_map(|c| c.map(crate::srgb::encode))
        .collect()
}
