//! The beam pass of paper §5: a coarse pre-pass traces one ray per corner of every 4×4 pixel
//! block, and gives each block a distance to start its rays from that no hit of those rays
//! lies before, so that the beam never changes a hit.
//!
//! # Why the start is conservative
//!
//! Units: `a` is the pixel angle (image-plane units per pixel at unit distance, `RayGen`'s
//! `pixel_angle`), `B` = [`BEAM_BLOCK`]; rays have unit directions from the eye `e`, so `t` is
//! the distance. The corner rays pass through the image points `(i·B, j·B)` of a square grid
//! that reaches [`BEAM_MARGIN`] corners beyond the image on every side; they trace cubes
//! (contours off) with the footprint [`BeamPlan::dir_size`].
//!
//! Let a fine ray of block `b` hit at `t_F`, the point `p` (on the hit voxel `V`'s cube; the
//! contours only move the hit later along the ray). Take `ρ = c·t_F`, the ball radius of
//! [`BeamPlan`]'s derivation, and `A`: the coarsest ancestor of `V` no larger than
//! `f·t_F·(1 − (1+√3)c)` (`f` the corner footprint), or `V` itself when `V` is larger (then `V`
//! is a leaf or within the fine footprint, which `f` covers). `A` exists (it holds `V`), its
//! size is at least `2ρ` (the footprint is chosen so), so `A` holds a ball of radius `ρ` whose
//! centre `q` is within `√3ρ` of `p` (clamp `p` into `A` shrunk by `ρ`).
//!
//! The rays from `e` through that ball form a cone of angular radius at least
//! `c/(1 + √3c)`, chosen ≥ `(B/√2)·a·cos φ` where `φ` is the ball's angle off the view axis;
//! its image is an ellipse whose smaller semi-axis is at least `B/√2` pixels, so it holds a
//! grid point (no point of the plane is farther than `B/√2` from the grid). That grid point is
//! within `D = (asin(√3c) + asin(c/(1 − √3c))) / cos²(φ_max)` of `p`'s image (the angle from `p`
//! to `q`, then from `q` across the cone; the image plane stretches angles by at most `1/cos²`
//! of the largest off-axis angle involved); [`BeamPlan::reach`] gives, per block, how many
//! corners beyond its own that takes (1 near the image centre, more towards wide corners).
//!
//! So a corner ray `R` within the block's window passes through the ball, hence through `A`
//! and all of its ancestors. The kernel stops `R` at the first existing voxel no larger than
//! `R`'s footprint at its exit, so at `A` at the latest: `A` exists, and is a leaf or no larger
//! than `f·t_exit` (`R` leaves the ball after `t_F(1 − (1+√3)c)`). `R` enters `A` before it
//! reaches the ball's centre, at most `|q − e| ≤ t_F(1 + √3c)`. So `R`'s hit `t_R ≤ t_F(1 +
//! √3c)`: the block's start, the minimum of `t_R` over its window times
//! [`BeamPlan::scale`] `< 1/(1 + √3c)`, is at most `t_F`. A block whose window's corner rays
//! all miss has no hit; a corner ray that reached the iteration cap counts as a hit at 0.
//!
//! Then the fine ray traces from the block's start with its origin unmoved (`Ray::t_min`):
//! the same t values bit for bit as from 0, so the same hit record (only the iterations
//! differ; a ray that reaches the iteration cap from 0, and so misses, may not from its start:
//! the cap counts iterations, 10,000 of them). The slack factors cover the kernel's round-off; `tests/beam.rs` compares beam on
//! and off bit for bit on random cameras for every back end, LOD and supersampling.
//!
//! Where no such bound exists (a very coarse image, a fine footprint of many pixels on a
//! coarse image, an octree smaller than a few blocks on screen) the frame's rays start at 0.

use glam::DVec3;
use rayon::prelude::*;

use super::{Backend, CounterSums, RayGen};
use crate::cpu_trace::{self, Counters, Hit, PacketBackend, PacketStats, Ray, TraceOptions};
use crate::octree::Octree;

/// Side of a beam block in pixels, and the corner grid's margin beyond the image in corners
/// (in [`crate::interface`], shared with the shader).
pub use crate::interface::{BEAM_BLOCK, BEAM_MARGIN};

/// Slack on the ball's angular size and on the corner footprint (covers the f32 ray
/// directions, about 1e-7 radians, and the f64 arithmetic of the plan).
const SLACK: f64 = 1.0 / 1024.0;
/// Relative slack on the start distance, for the kernel's round-off in both rays' t values.
const START_SLACK: f64 = 1.0 / 4096.0;

/// How one frame's beam pass bounds its rays' start, the same for every back end: computed on
/// the host from the ray generator and the fine rays' LOD.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BeamPlan {
    /// Footprint growth of the corner rays ([`Ray::dir_size`]).
    pub dir_size: f32,
    /// A block's start is `scale` times the least hit distance of its window's corner rays.
    pub scale: f32,
    /// `reach[n]` (`n = 1..=BEAM_MARGIN`; `reach[0]` is 0): a block whose centre's squared
    /// distance from the image centre, in half pixels ([`block_distance2`]), is below it reads
    /// `n` corners beyond its own on each side; the least such `n` is taken, and a block
    /// below none starts at 0.
    pub reach: [u32; 4],
}

const _: () = assert!(
    BEAM_MARGIN == 3,
    "BeamPlan::reach has BEAM_MARGIN + 1 entries"
);

impl BeamPlan {
    /// The plan for rays of `gen` with a footprint of `lod` traced pixels (`--lod` times
    /// `--supersample`), or `None` where the beam cannot bound them (their start is 0).
    pub fn new(gen: &RayGen, lod: f32) -> Option<BeamPlan> {
        let pa = gen.pixel_angle as f64;
        let b = BEAM_BLOCK as f64;
        let sqrt3 = 3f64.sqrt();
        if !(pa > 0.0 && pa.is_finite() && lod >= 0.0 && lod.is_finite()) {
            return None;
        }
        // The ball's angular radius near the view axis, the largest asked for anywhere.
        let alpha = b / 2f64.sqrt() * pa * (1.0 + SLACK);
        let c_of = |alpha: f64| alpha / (1.0 - sqrt3 * alpha);
        if sqrt3 * alpha >= 0.25 {
            return None;
        }
        let c = c_of(alpha);
        // R leaves the ball after t_F·q2; V within the fine footprint is at most
        // lod·a·t_F / q1.
        let q1 = 1.0 - sqrt3 * lod as f64 * pa;
        let q2 = 1.0 - (1.0 + sqrt3) * c;
        if q1 < 0.25 || q2 < 0.5 {
            return None;
        }
        // The octree's voxels of level 1 (size 0.5, the coarsest the kernel tests) hold the
        // ball wherever a hit can be: 2ρ ≤ 0.5 for t_F up to the far side of the root.
        let far = (gen.origin().as_dvec3() - DVec3::splat(1.5)).length() + sqrt3 * 0.5;
        if 2.0 * c * far > 0.5 {
            return None;
        }
        // Footprint in pixels: a level between 2ρ and the footprint at the ball's exit (a
        // factor of 2 apart), and the fine rays' own footprint.
        let f = (4.0 * c / pa / q2).max(lod as f64 / (q1 * q2)) * (1.0 + SLACK);
        let dir_size = next_up((pa * f) as f32, pa * f);
        let scale = next_down(
            ((1.0 - START_SLACK) / (1.0 + sqrt3 * c)) as f32,
            (1.0 - START_SLACK) / (1.0 + sqrt3 * c),
        );
        // Per reach n: the block centres (distance r from the image centre, in pixels) whose
        // window of n corners beyond their own holds the grid point, i.e. D(r) < (n + 1)·B.
        let half_diag = b / 2f64.sqrt();
        let fits = |r: f64, n: u32| {
            let reach = n as f64 * b;
            let phi_lo = (pa * (r - half_diag - reach).max(0.0)).atan();
            let phi_hi = (pa * (r + half_diag + reach)).atan();
            let c = c_of(alpha * phi_lo.cos());
            let theta = (sqrt3 * c).min(1.0).asin() + (c / (1.0 - sqrt3 * c)).min(1.0).asin();
            let cos_hi = (phi_hi + theta).cos();
            if phi_hi + theta >= 1.5 || cos_hi <= 0.0 {
                return false;
            }
            // The grid point lies within D of p's image, p's image within the block: the
            // corners n beyond the block's own are the last ones closer than (n + 1)·B.
            theta / (cos_hi * cos_hi) / pa * (1.0 + SLACK) < reach + b
        };
        // The image's half diagonal bounds every block centre's distance.
        let (w, h) = gen.size();
        let r_max = (w as f64).hypot(h as f64); // in half pixels
        let mut reach = [0u32; 4];
        for (n, slot) in reach.iter_mut().enumerate().skip(1) {
            // The largest r (half pixels) such that every r' ≤ r fits: blocks with d² < r² + 1.
            let mut r = 0u32;
            if !fits(0.0, n as u32) {
                continue;
            }
            while (r as f64) <= r_max && fits((r + 1) as f64 * 0.5, n as u32) {
                r += 1;
            }
            *slot = if (r as f64) > r_max {
                u32::MAX
            } else {
                (r as u64 * r as u64 + 1).min(u32::MAX as u64) as u32
            };
        }
        Some(BeamPlan {
            dir_size,
            scale,
            reach,
        })
    }

    /// Corners beyond its own on each side that block `(bx, by)` of a `w`×`h` frame reads, or
    /// `None` when it is too far off axis for any (it starts at 0). Integer arithmetic, the
    /// shader's too.
    pub fn block_reach(&self, bx: u32, by: u32, w: u32, h: u32) -> Option<u32> {
        let d2 = block_distance2(bx, by, w, h);
        (1..=BEAM_MARGIN).find(|&n| d2 < self.reach[n as usize])
    }
}

/// The squared distance from the image centre of block `(bx, by)`'s centre, in half pixels
/// (exact in u32 for images up to 16384 pixels a side; saturating beyond).
pub fn block_distance2(bx: u32, by: u32, w: u32, h: u32) -> u32 {
    let dx = (2 * (bx * BEAM_BLOCK) + BEAM_BLOCK) as i64 - w as i64;
    let dy = (2 * (by * BEAM_BLOCK) + BEAM_BLOCK) as i64 - h as i64;
    (dx * dx + dy * dy).min(u32::MAX as i64) as u32
}

/// The smallest f32 at least `exact`, starting from its rounding `x`.
fn next_up(mut x: f32, exact: f64) -> f32 {
    while (x as f64) < exact {
        x = f32::from_bits(x.to_bits() + 1);
    }
    x
}

/// The largest f32 at most `exact` (positive), starting from its rounding `x`.
fn next_down(mut x: f32, exact: f64) -> f32 {
    while (x as f64) > exact {
        x = f32::from_bits(x.to_bits() - 1);
    }
    x
}

/// Beam corners per row and column of a `w`×`h` frame: the blocks' corners and
/// [`BEAM_MARGIN`] more on every side.
pub fn beam_corners(w: u32, h: u32) -> (u32, u32) {
    (
        w.div_ceil(BEAM_BLOCK) + 1 + 2 * BEAM_MARGIN,
        h.div_ceil(BEAM_BLOCK) + 1 + 2 * BEAM_MARGIN,
    )
}

/// The image point of corner `i` of a row or column (`(i − BEAM_MARGIN)·BEAM_BLOCK` pixels;
/// integers, exact in f64, as the ray generation shader computes it).
pub fn corner_coordinate(i: u32) -> f64 {
    (i as i64 - BEAM_MARGIN as i64) as f64 * BEAM_BLOCK as f64
}

/// The distance a corner ray gives its blocks: its hit's t, `+∞` on a miss, 0 when it reached
/// the iteration cap (nothing is known beyond it).
fn corner_value(hit: Option<Hit>, capped: bool) -> f32 {
    match hit {
        Some(h) => h.t,
        None if capped => 0.0,
        None => f32::INFINITY,
    }
}

/// Each block's start from the corner distances `t` (`cw` per row): the least over its window
/// times the plan's scale, 0 for a block outside every window, `+∞` where no corner hit.
pub fn block_starts(plan: &BeamPlan, t: &[f32], cw: u32, w: u32, h: u32) -> Vec<f32> {
    let (bw, bh) = (w.div_ceil(BEAM_BLOCK), h.div_ceil(BEAM_BLOCK));
    (0..bw * bh)
        .into_par_iter()
        .map(|k| {
            let (bx, by) = (k % bw, k / bw);
            let Some(n) = plan.block_reach(bx, by, w, h) else {
                return 0.0;
            };
            let (i0, j0) = (bx + BEAM_MARGIN - n, by + BEAM_MARGIN - n);
            let mut m = f32::INFINITY;
            for j in j0..j0 + 2 * n + 2 {
                for i in i0..i0 + 2 * n + 2 {
                    let v = t[(j * cw + i) as usize];
                    if v < m {
                        m = v;
                    }
                }
            }
            m * plan.scale
        })
        .collect()
}

/// The beam pass: each 4×4 block's start distance (row by row, `w.div_ceil(4)` per row; `+∞`
/// where the block has no hit). Traced by the frame's backend, a band of corner rows at a time.
pub(super) fn beam_pass(
    o: &Octree,
    gen: &RayGen,
    plan: &BeamPlan,
    backend: Backend,
    w: u32,
    h: u32,
    sums: &mut CounterSums,
) -> Vec<f32> {
    let (cw, ch) = beam_corners(w, h);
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
                std::array::from_fn(|k| gen.row(corner_coordinate(j0 + k as u32)));
            for (b, block) in rays.chunks_mut(16).enumerate() {
                let columns: [DVec3; 4] =
                    std::array::from_fn(|k| gen.column(corner_coordinate(b as u32 * 4 + k as u32)));
                let dirs = RayGen::block_dirs(&columns, &corner_rows);
                for (l, ray) in block.iter_mut().enumerate() {
                    let (i, jj) = corner(b * 16 + l);
                    if i < cw && jj < rows {
                        *ray = Ray {
                            dir_size: plan.dir_size,
                            ..gen.ray_along(dirs[l], 0.0)
                        };
                    }
                }
            }
            s.beam_rays += (cw * rows) as u64;
            let values: Vec<f32> = match backend {
                Backend::CpuScalar => rays
                    .iter()
                    .map(|ray| {
                        if ray.t_max < 0.0 {
                            f32::INFINITY
                        } else {
                            let (hit, capped) = cpu_trace::trace_counted(o, ray, &opts, &mut c);
                            corner_value(hit, capped)
                        }
                    })
                    .collect(),
                Backend::Cpu | Backend::Vulkan | Backend::Wgpu => {
                    let mut out = vec![None; rays.len()];
                    let mut stats = PacketStats::default();
                    let capped = cpu_trace::trace_rays_with(
                        PacketBackend::detect(),
                        o,
                        &rays,
                        &opts,
                        &mut out,
                        &mut stats,
                        Some(&mut c),
                    );
                    rays.iter()
                        .zip(out)
                        .map(|(ray, hit)| {
                            // The packets say how many rays were capped, not which: where any
                            // were, the scalar kernel (the same result) tells the misses apart.
                            let cap = capped > 0
                                && hit.is_none()
                                && ray.t_max >= 0.0
                                && cpu_trace::trace_counted(
                                    o,
                                    ray,
                                    &opts,
                                    &mut Counters::default(),
                                )
                                .1;
                            corner_value(hit, cap)
                        })
                        .collect()
                }
            };
            let mut t = vec![f32::INFINITY; (cw * rows) as usize];
            for (k, v) in values.into_iter().enumerate() {
                let (i, jj) = corner(k);
                if i < cw && jj < rows {
                    t[(jj * cw + i) as usize] = v;
                }
            }
            s.add(&c);
            (t, s)
        })
        .collect();
    let mut t = Vec::with_capacity((cw * ch) as usize);
    for (band, s) in bands {
        t.extend(band);
        sums.merge(&s);
    }
    block_starts(plan, &t, cw, w, h)
}
