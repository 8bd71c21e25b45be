//! 8-ray packet traversal: a software model of the GPU's SIMT execution of the reference kernel.
//!
//! The eight rays of a packet are the eight lanes of one warp. All lanes run one shared loop;
//! each loop *step* performs exactly one iteration of the scalar kernel ([`super::trace`]) for
//! every lane still running (PUSH, ADVANCE with or without POP, or a hit), and lanes that have
//! finished are masked off. Every lane makes the scalar algorithm's state transitions on the
//! scalar algorithm's values, so the result of each ray is the scalar one: the same
//! `Option<Hit>`, bit for bit (`t` included), and the same iteration count.
//!
//! State is kept as structure of arrays (`[f32; 8]` / `[u32; 8]` per variable). The parts that
//! are uniform across lanes are vector code: the per-axis corner and centre t values, the
//! corner/step/child masks, the LOD test, the child pointer arithmetic (7-bit popcount) and the
//! POP bit tricks (highest differing bit through an integer-to-float conversion, truncation by
//! variable shifts). PUSH and ADVANCE/POP are both evaluated for all lanes and merged by lane
//! masks. Only the divergent memory operations are per lane: stack writes, far pointers and
//! contours; descriptor fetches and stack reads are gathers (AVX2) or per-lane loads.
//!
//! Why the results are bit-identical: each lane evaluates the same IEEE operations as the scalar
//! kernel in the same order (a product and a sum are two roundings here as there; no fused
//! multiply-add is ever emitted because Rust does not contract float expressions, and this module
//! enables no FMA feature). Minima and maxima only differ from `f32::min`/`max` in the sign of
//! a zero result; the corner t values are never `-0.0` (`pos·coef` is nonzero), and the only
//! min/max whose zero sign can reach the output (`t_min` narrowed by a contour) and the ray setup
//! are evaluated per lane with the scalar code.
//!
//! Dispatch ([`PacketBackend`]): on x86/x86-64 with AVX2 (detected at run time) the kernel is
//! compiled with `target_feature(enable = "avx2")`, lanes in one 256-bit register per variable,
//! with gathers for descriptor and stack reads. Elsewhere the same kernel is compiled for the
//! baseline target (SSE2 on x86-64, two 128-bit halves; plain scalar lanes on other CPUs).

use glam::Vec3;

use crate::contour::Contour;
use crate::octree::{Octree, ROOT_SCALE};

use super::{clamp_direction, Counters, Hit, Ray, TraceOptions, DIR_EPSILON};

/// Rays per packet.
pub const LANES: usize = 8;

const S_MAX: u32 = ROOT_SCALE;

/// SIMT execution counts of packets; add up over many packets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PacketStats {
    /// Loop steps the packets executed (each step runs for all lanes still active).
    pub steps: u64,
    /// Sum over steps of the lanes active in the step (= the rays' total iterations).
    pub active_lane_steps: u64,
}

impl PacketStats {
    /// `active_lane_steps / (8 · steps)`: the fraction of lane slots doing useful work, the
    /// paper's measure of SIMT efficiency. 1 when no step ran.
    pub fn simd_efficiency(&self) -> f64 {
        if self.steps == 0 {
            1.0
        } else {
            self.active_lane_steps as f64 / (LANES as u64 * self.steps) as f64
        }
    }
}

impl std::ops::AddAssign for PacketStats {
    fn add_assign(&mut self, o: Self) {
        self.steps += o.steps;
        self.active_lane_steps += o.active_lane_steps;
    }
}

/// Which compilation of the packet kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PacketBackend {
    /// 256-bit AVX2 lanes and gathers (x86/x86-64 with AVX2 only).
    Avx2,
    /// The same kernel for the baseline target: SSE2 on x86-64, scalar lanes elsewhere.
    Portable,
}

impl PacketBackend {
    /// The fastest backend this CPU supports.
    pub fn detect() -> Self {
        if Self::Avx2.is_available() {
            Self::Avx2
        } else {
            Self::Portable
        }
    }

    /// Whether this CPU can run the backend.
    pub fn is_available(self) -> bool {
        match self {
            Self::Portable => true,
            Self::Avx2 => avx2_available(),
        }
    }

    /// Every backend this CPU can run, fastest first.
    pub fn available() -> Vec<Self> {
        [Self::Avx2, Self::Portable]
            .into_iter()
            .filter(|b| b.is_available())
            .collect()
    }
}

/// Trace 8 rays as one packet with the best backend; `out[i]` is what [`super::trace`] returns
/// for `rays[i]`. Adds the packet's steps to `stats`.
pub fn trace_packet(
    octree: &Octree,
    rays: &[Ray; LANES],
    opts: &TraceOptions,
    out: &mut [Option<Hit>; LANES],
    stats: &mut PacketStats,
) {
    trace_packet_with(
        PacketBackend::detect(),
        octree,
        rays,
        opts,
        out,
        stats,
        None,
    );
}

/// [`trace_packet`], adding the rays' step counts to `counters` (the sums of what
/// [`super::trace_counted`] adds per ray). Returns, per lane, whether the ray reached
/// `opts.max_iterations` (and so missed).
pub fn trace_packet_counted(
    octree: &Octree,
    rays: &[Ray; LANES],
    opts: &TraceOptions,
    out: &mut [Option<Hit>; LANES],
    stats: &mut PacketStats,
    counters: &mut Counters,
) -> [bool; LANES] {
    trace_packet_with(
        PacketBackend::detect(),
        octree,
        rays,
        opts,
        out,
        stats,
        Some(counters),
    )
}

/// [`trace_packet_counted`] on a chosen backend (counting only when `counters` is given). A
/// backend this CPU cannot run falls back to [`PacketBackend::Portable`].
pub fn trace_packet_with(
    backend: PacketBackend,
    octree: &Octree,
    rays: &[Ray; LANES],
    opts: &TraceOptions,
    out: &mut [Option<Hit>; LANES],
    stats: &mut PacketStats,
    counters: Option<&mut Counters>,
) -> [bool; LANES] {
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    if backend == PacketBackend::Avx2 && avx2_available() {
        let mut unused = Counters::default();
        return match counters {
            // SAFETY: `avx2_available` found every feature `avx2::kernel` is compiled with.
            Some(c) => unsafe { avx2::kernel::<true>(octree, rays, opts, out, stats, c) },
            // SAFETY: as above.
            None => unsafe { avx2::kernel::<false>(octree, rays, opts, out, stats, &mut unused) },
        };
    }
    let _ = backend;
    let mut unused = Counters::default();
    match counters {
        Some(c) => portable::kernel::<true>(octree, rays, opts, out, stats, c),
        None => portable::kernel::<false>(octree, rays, opts, out, stats, &mut unused),
    }
}

/// Trace any number of rays in packets of 8 (the last one padded with idle lanes) with the
/// best backend, keeping two packets in flight so that the CPU overlaps their steps;
/// `out[i]` is what [`super::trace`] returns for `rays[i]`. `out.len()` must equal `rays.len()`.
pub fn trace_rays(
    octree: &Octree,
    rays: &[Ray],
    opts: &TraceOptions,
    out: &mut [Option<Hit>],
    stats: &mut PacketStats,
) {
    trace_rays_with(PacketBackend::detect(), octree, rays, opts, out, stats);
}

/// [`trace_rays`] on a chosen backend (falling back to [`PacketBackend::Portable`] where this
/// CPU cannot run it).
pub fn trace_rays_with(
    backend: PacketBackend,
    octree: &Octree,
    rays: &[Ray],
    opts: &TraceOptions,
    out: &mut [Option<Hit>],
    stats: &mut PacketStats,
) {
    assert_eq!(
        rays.len(),
        out.len(),
        "trace_rays: rays and out differ in length"
    );
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    if backend == PacketBackend::Avx2 && avx2_available() {
        // SAFETY: `avx2_available` found every feature `avx2::stream` is compiled with.
        unsafe { avx2::stream(octree, rays, opts, out, stats) };
        return;
    }
    let _ = backend;
    portable::stream(octree, rays, opts, out, stats);
}

/// Whether this CPU runs the AVX2 backend (AVX2, POPCNT and BMI1, detected at run time).
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
fn avx2_available() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("popcnt")
        && is_x86_feature_detected!("bmi1")
}

#[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
fn avx2_available() -> bool {
    false
}

// ---------------------------------------------------------------------------------------------
// The scalar parts: per-lane setup, contours, far pointers and the hit record, the reference
// code verbatim.

/// One lane's ray after the scalar setup.
struct Setup {
    coef: Vec3,
    bias: Vec3,
    octant_mask: u32,
    t_min: f32,
    t_max: f32,
    h: f32,
    idx: u32,
    pos: Vec3,
    d: Vec3,
}

/// The scalar kernel's setup, verbatim; `None` where it returns a miss before the loop.
#[inline(always)]
fn setup(ray: &Ray) -> Option<Setup> {
    if !(ray.origin.is_finite() && ray.dir.is_finite()) || ray.t_max.is_nan() {
        return None;
    }
    let o = ray.origin;
    let d = clamp_direction(ray.dir);
    let coef = Vec3::new(1.0 / -d.x.abs(), 1.0 / -d.y.abs(), 1.0 / -d.z.abs());
    let mut bias = coef * o;
    let mut octant_mask = 7u32;
    if d.x > 0.0 {
        octant_mask ^= 1;
        bias.x = 3.0 * coef.x - bias.x;
    }
    if d.y > 0.0 {
        octant_mask ^= 2;
        bias.y = 3.0 * coef.y - bias.y;
    }
    if d.z > 0.0 {
        octant_mask ^= 4;
        bias.z = 3.0 * coef.z - bias.z;
    }
    if !bias.is_finite() {
        return None;
    }
    let t_root_min = (2.0 * coef - bias).max_element();
    let t_root_max = (coef - bias).min_element();
    let h = t_root_max;
    let t_min = t_root_min.max(0.0);
    let t_max = t_root_max.min(ray.t_max);
    if t_min > t_max {
        return None;
    }
    let mut idx = 0u32;
    let mut pos = Vec3::ONE;
    let t_mid = 1.5 * coef - bias;
    if t_mid.x > t_min {
        idx ^= 1;
        pos.x = 1.5;
    }
    if t_mid.y > t_min {
        idx ^= 2;
        pos.y = 1.5;
    }
    if t_mid.z > t_min {
        idx ^= 4;
        pos.z = 1.5;
    }
    Some(Setup {
        coef,
        bias,
        octant_mask,
        t_min,
        t_max,
        h,
        idx,
        pos,
        d,
    })
}

/// The 8 lanes' setup as arrays (idle lanes: `act` 0, harmless values elsewhere).
struct LaneSetup {
    coef: [[f32; LANES]; 3],
    bias: [[f32; LANES]; 3],
    pos: [[f32; LANES]; 3],
    t_min: [f32; LANES],
    t_max: [f32; LANES],
    h: [f32; LANES],
    octant: [u32; LANES],
    idx: [u32; LANES],
    dir_size: [f32; LANES],
    origin_size: [f32; LANES],
    act: [u32; LANES],
    rays: LaneRays,
}

/// What the per-lane scalar code needs of the rays.
#[derive(Clone, Copy)]
struct LaneRays {
    origin: [Vec3; LANES],
    dir: [Vec3; LANES],
    /// The direction the kernel follows ([`clamp_direction`]).
    d_clamped: [Vec3; LANES],
}

fn lane_setup(rays: &[Ray; LANES]) -> LaneSetup {
    let mut s = LaneSetup {
        coef: [[-1.0; LANES]; 3],
        bias: [[0.0; LANES]; 3],
        pos: [[1.0; LANES]; 3],
        t_min: [0.0; LANES],
        t_max: [0.0; LANES],
        h: [0.0; LANES],
        octant: [0; LANES],
        idx: [0; LANES],
        dir_size: [0.0; LANES],
        origin_size: [0.0; LANES],
        act: [0; LANES],
        rays: LaneRays {
            origin: [Vec3::ZERO; LANES],
            dir: [Vec3::ZERO; LANES],
            d_clamped: [Vec3::ZERO; LANES],
        },
    };
    for (l, ray) in rays.iter().enumerate() {
        s.rays.origin[l] = ray.origin;
        s.rays.dir[l] = ray.dir;
        let Some(r) = setup(ray) else { continue };
        s.act[l] = !0;
        for k in 0..3 {
            s.coef[k][l] = r.coef[k];
            s.bias[k][l] = r.bias[k];
            s.pos[k][l] = r.pos[k];
        }
        s.t_min[l] = r.t_min;
        s.t_max[l] = r.t_max;
        s.h[l] = r.h;
        s.octant[l] = r.octant_mask;
        s.idx[l] = r.idx;
        s.dir_size[l] = ray.dir_size;
        s.origin_size[l] = ray.origin_size;
        s.rays.d_clamped[l] = r.d;
    }
    s
}

#[inline(always)]
fn word(words: &[u32], addr: u32) -> u32 {
    words.get(addr as usize).copied().unwrap_or(0)
}

/// `words[idx]` in lanes whose mask has the top bit set and `idx < words.len()`, 0 elsewhere:
/// eight independent loads without branches (the index clamped into range, the value dropped
/// afterwards).
#[inline(always)]
fn load_lanes(words: &[u32], idx: [u32; LANES], mask: [u32; LANES]) -> [u32; LANES] {
    let Some(last) = words.len().checked_sub(1) else {
        return [0; LANES];
    };
    let last = last.min(u32::MAX as usize) as u32;
    let mut r = [0u32; LANES];
    for l in 0..LANES {
        let i = idx[l];
        let v = words.get(i.min(last) as usize).copied().unwrap_or(0);
        r[l] = if i <= last && (mask[l] as i32) < 0 {
            v
        } else {
            0
        };
    }
    r
}

/// Lower corner of a mirrored axis' voxel `[p, p + size]`: `(3 − p) − size` (as the scalar).
#[inline(always)]
fn unmirror_lower(p: f32, size: f32) -> f32 {
    (3.0 - p) - size
}

/// `c − o` of the current child, un-mirrored (as the scalar kernel computes it).
#[inline(always)]
fn voxel_center_from_origin(pos: Vec3, size: f32, half: f32, octant_mask: u32, o: Vec3) -> Vec3 {
    let lower = |p: f32, axis: u32| {
        if octant_mask >> axis & 1 == 0 {
            unmirror_lower(p, size)
        } else {
            p
        }
    };
    Vec3::new(
        (lower(pos.x, 0) - o.x) + half,
        (lower(pos.y, 1) - o.y) + half,
        (lower(pos.z, 2) - o.z) + half,
    )
}

/// The lanes of one step that INTERSECT a child with a contour (bits of `lanes`).
struct ContourLanes<'a> {
    words: &'a [u32],
    rays: &'a LaneRays,
    desc1: [u32; LANES],
    child_shift: [u32; LANES],
    parent: [u32; LANES],
    scale_exp2: [f32; LANES],
    octant: [u32; LANES],
    pos: [[f32; LANES]; 3],
}

impl ContourLanes<'_> {
    /// Narrow `t_min` and `tv_max` of each lane in `lanes` by its child's contour, with the
    /// scalar kernel's code.
    #[inline(never)]
    fn narrow(&self, lanes: u32, t_min: &mut [f32; LANES], tv_max: &mut [f32; LANES]) {
        for_lanes(lanes, |l| {
            let contour_mask = self.desc1[l] << self.child_shift[l];
            let rank = (contour_mask & 0x7f).count_ones();
            let value = word(
                self.words,
                self.parent[l]
                    .wrapping_add(self.desc1[l] >> 8)
                    .wrapping_add(rank),
            );
            let size = self.scale_exp2[l];
            let half = size * 0.5;
            let pos = Vec3::new(self.pos[0][l], self.pos[1][l], self.pos[2][l]);
            let w = voxel_center_from_origin(pos, size, half, self.octant[l], self.rays.origin[l]);
            let (t_enter, t_exit) =
                Contour(value).ray_interval_world(w, size, Vec3::ZERO, self.rays.d_clamped[l]);
            t_min[l] = t_min[l].max(t_enter);
            tv_max[l] = tv_max[l].min(t_exit);
        });
    }
}

/// Far pointers of the lanes in `lanes`: `ofs = words[parent + 2·ofs]`, as the scalar kernel.
#[inline(never)]
fn far_lanes(
    words: &[u32],
    lanes: u32,
    mut ofs: [u32; LANES],
    parent: [u32; LANES],
) -> [u32; LANES] {
    for_lanes(lanes, |l| {
        ofs[l] = word(words, parent[l].wrapping_add(ofs[l].wrapping_mul(2)));
    });
    ofs
}

/// The 8 lanes' state at the end of a packet.
struct LaneEnd {
    pos: [[f32; LANES]; 3],
    scale_exp2: [f32; LANES],
    t_min: [f32; LANES],
    octant: [u32; LANES],
    parent: [u32; LANES],
    idx: [u32; LANES],
    /// 0 for lanes that did not hit.
    iterations: [u32; LANES],
}

/// The scalar kernel's hit record for each lane that hit, `None` for the others.
fn finish_lanes(end: &LaneEnd, rays: &LaneRays, out: &mut [Option<Hit>]) {
    for (l, out) in out.iter_mut().enumerate().take(LANES) {
        if end.iterations[l] == 0 {
            *out = None;
            continue;
        }
        let scale_exp2 = end.scale_exp2[l];
        let octant_mask = end.octant[l];
        let mut pos = Vec3::new(end.pos[0][l], end.pos[1][l], end.pos[2][l]);
        if octant_mask & 1 == 0 {
            pos.x = unmirror_lower(pos.x, scale_exp2);
        }
        if octant_mask & 2 == 0 {
            pos.y = unmirror_lower(pos.y, scale_exp2);
        }
        if octant_mask & 4 == 0 {
            pos.z = unmirror_lower(pos.z, scale_exp2);
        }
        let t = end.t_min[l];
        let p = rays.origin[l] + t * rays.dir[l];
        let lo = pos + Vec3::splat(DIR_EPSILON);
        let hi = pos + Vec3::splat(scale_exp2 - DIR_EPSILON);
        let hit_pos = Vec3::new(
            p.x.max(lo.x).min(hi.x),
            p.y.max(lo.y).min(hi.y),
            p.z.max(lo.z).min(hi.z),
        );
        // scale_exp2 = 2^(scale − 23): its exponent field is scale + 104.
        let scale = (scale_exp2.to_bits() >> 23).wrapping_sub(127 - S_MAX);
        *out = Some(Hit {
            t,
            pos: hit_pos,
            node: end.parent[l],
            child: end.idx[l] ^ octant_mask ^ 7,
            level: S_MAX.wrapping_sub(scale),
            iterations: end.iterations[l],
        });
    }
}

/// Iterate over the set bits of a lane bitmask.
#[inline(always)]
fn for_lanes(mut bits: u32, mut f: impl FnMut(usize)) {
    while bits != 0 {
        f(bits.trailing_zeros() as usize);
        bits &= bits - 1;
    }
}

/// `[e(0), e(1), e(2)]` for an expression in the axis `k`, without closures (`array::map` is
/// not reliably inlined).
macro_rules! axes {
    (|$k:ident| $e:expr) => {
        [
            {
                let $k = 0;
                $e
            },
            {
                let $k = 1;
                $e
            },
            {
                let $k = 2;
                $e
            },
        ]
    };
}

/// Stack rows: row `s` holds every lane's entry for scale `s`.
const STACK_ROWS: usize = S_MAX as usize;

/// `scale_exp2` of the deepest voxels (scale 0): a PUSH below them leaves the scalar loop.
const MIN_SCALE_EXP2: f32 = 1.0 / (1u32 << S_MAX) as f32;

/// Packets kept in flight by `stream`: independent traversals whose steps the CPU overlaps.
const IN_FLIGHT: usize = 4;

// ---------------------------------------------------------------------------------------------
// The kernel, written once over lane vector types `F` (8 × f32) and `U` (8 × u32; masks live
// in the sign bit) and expanded per backend with that backend's function attributes.

macro_rules! packet_kernel {
    ($(#[$attr:meta])*) => {
        /// One packet in flight: per-ray constants, the traversal state of the 8 lanes, their
        /// stacks.
        ///
        /// Per lane the state is the scalar kernel's, except that the scale is kept only as
        /// `scale_exp2` (the scale is its exponent) and the descriptor is fetched every step
        /// rather than after each PUSH or POP (the parent is the same, so is the word).
        struct Packet {
            coef: [F; 3],
            bias: [F; 3],
            octant: U,
            dir_size: F,
            origin_size: F,
            pos: [F; 3],
            t_min: F,
            t_max: F,
            h: F,
            scale_exp2: F,
            parent: U,
            idx: U,
            /// Lanes still running (sign bit).
            act: U,
            /// Iterations of lanes that hit (0 for the others; a hit takes at least one).
            iterations: U,
            capped: u32,
            step: u32,
            stack_parent: [U; STACK_ROWS],
            stack_t_max: [F; STACK_ROWS],
            rays: LaneRays,
        }

        impl Packet {
            /// The packet after each lane's scalar setup; lanes rejected there are idle.
            $(#[$attr])*
            #[inline]
            fn new(root: u32, rays: &[Ray; LANES]) -> Packet {
                let s = lane_setup(rays);
                Packet {
                    coef: axes!(|k| F::from_array(s.coef[k])),
                    bias: axes!(|k| F::from_array(s.bias[k])),
                    octant: U::from_array(s.octant),
                    dir_size: F::from_array(s.dir_size),
                    origin_size: F::from_array(s.origin_size),
                    pos: axes!(|k| F::from_array(s.pos[k])),
                    t_min: F::from_array(s.t_min),
                    t_max: F::from_array(s.t_max),
                    h: F::from_array(s.h),
                    scale_exp2: F::splat(0.5),
                    parent: U::splat(root),
                    idx: U::from_array(s.idx),
                    act: U::from_array(s.act),
                    iterations: U::splat(0),
                    capped: 0,
                    step: 0,
                    stack_parent: [U::splat(0); STACK_ROWS],
                    stack_t_max: [F::splat(0.0); STACK_ROWS],
                    rays: s.rays,
                }
            }

            /// One loop iteration of the scalar kernel in every active lane. Returns false
            /// (doing nothing) once no lane is active; lanes reaching the cap retire here.
            $(#[$attr])*
            #[inline]
            fn step<const COUNT: bool>(
                &mut self,
                words: &[u32],
                opts: &TraceOptions,
                stats: &mut PacketStats,
                counters: &mut Counters,
            ) -> bool {
                let act = self.act;
                let active = act.bitmask();
                if active == 0 {
                    return false;
                }
                if self.step >= opts.max_iterations {
                    self.capped = active;
                    self.act = U::splat(0);
                    return false;
                }
                self.step += 1;
                let n_active = active.count_ones();
                stats.steps += 1;
                stats.active_lane_steps += n_active as u64;
                if COUNT {
                    counters.iterations += n_active;
                }
                let (coef, bias, octant) = (self.coef, self.bias, self.octant);
                let (pos, t_max, h, scale_exp2) = (self.pos, self.t_max, self.h, self.scale_exp2);
                let (parent, idx) = (self.parent, self.idx);
                let mut t_min = self.t_min;

                // The parent's descriptor.
                let desc0 = U::gather(words, parent, act);

                // The child's exit corner.
                let tc = axes!(|k| pos[k].mul(coef[k]).sub(bias[k]));
                let tc_max = tc[0].min(tc[1].min(tc[2]));

                // Shifting the child masks left by 16 (24) puts the child's valid (non-leaf)
                // bit into the sign bit, where masks live.
                let child_shift = idx.xor(octant);
                let child_masks = desc0.shl_var(child_shift);
                let valid = act.and(child_masks.shl::<16>()).and(t_min.le(t_max));
                let lod = valid.and(
                    tc_max
                        .mul(self.dir_size)
                        .add(self.origin_size)
                        .ge(scale_exp2),
                );
                let isect = valid.and_not(lod);

                // INTERSECT
                let mut tv_max = t_max.min(tc_max);
                let half = scale_exp2.mul(F::splat(0.5));
                if opts.contours {
                    let desc1 = U::gather(words, parent.add(U::splat(1)), isect);
                    let with_contour = isect.and(desc1.shl_var(child_shift).shl::<24>());
                    let lanes = with_contour.bitmask();
                    if lanes != 0 {
                        let c = ContourLanes {
                            words,
                            rays: &self.rays,
                            desc1: desc1.to_array(),
                            child_shift: child_shift.to_array(),
                            parent: parent.to_array(),
                            scale_exp2: scale_exp2.to_array(),
                            octant: octant.to_array(),
                            pos: axes!(|k| pos[k].to_array()),
                        };
                        let (mut tmin, mut tvmax) = (t_min.to_array(), tv_max.to_array());
                        c.narrow(lanes, &mut tmin, &mut tvmax);
                        t_min = F::from_array(tmin);
                        tv_max = F::from_array(tvmax);
                    }
                }
                let ok = isect.and(t_min.le(tv_max));
                let nonleaf = child_masks.shl::<24>();
                let hit_now = lod.or(ok.and_not(nonleaf));
                let push = ok.and(nonleaf);
                let advance = act.and_not(hit_now.or(push));

                // PUSH
                let store = push.and(tc_max.lt(h));
                if COUNT {
                    counters.intersect += isect.bitmask().count_ones();
                    counters.push += push.bitmask().count_ones();
                    counters.stores += store.bitmask().count_ones();
                    counters.advance += advance.bitmask().count_ones();
                }
                // Scatter into the stack by rows: one read-modify-write per distinct scale
                // among the storing lanes, the first without a branch (a no-op when no lane
                // stores).
                {
                    let scale = scale_exp2.bits().shr::<23>().sub(U::splat(127 - S_MAX));
                    let scales = scale.to_array();
                    let mut pending = store.bitmask();
                    loop {
                        let first = (pending | 1 << LANES).trailing_zeros() as usize;
                        let s = scales[first & (LANES - 1)];
                        let m = store.and(scale.eq(U::splat(s)));
                        if let (Some(rp), Some(rt)) = (
                            self.stack_parent.get_mut(s as usize),
                            self.stack_t_max.get_mut(s as usize),
                        ) {
                            *rp = U::select(m, parent, *rp);
                            *rt = F::select(m, t_max, *rt);
                        }
                        pending &= !m.bitmask();
                        if pending == 0 {
                            break;
                        }
                    }
                }
                let mut ofs = desc0.shr::<17>();
                let far = push.and(desc0.shl::<15>()).bitmask();
                if far != 0 {
                    ofs = U::from_array(far_lanes(words, far, ofs.to_array(), parent.to_array()));
                }
                let child_parent = parent.add(ofs.add(child_masks.popcount7()).shl::<1>());
                let to_center = axes!(|k| half.mul(coef[k]).add(tc[k]).gt(t_min));
                let push_idx = to_center[0]
                    .and(U::splat(1))
                    .or(to_center[1].and(U::splat(2)))
                    .or(to_center[2].and(U::splat(4)));
                let push_pos = axes!(|k| pos[k].add(half.and_mask(to_center[k])));

                // ADVANCE
                let stepped = axes!(|k| tc[k].le(tc_max));
                let step_mask = stepped[0]
                    .and(U::splat(1))
                    .or(stepped[1].and(U::splat(2)))
                    .or(stepped[2].and(U::splat(4)));
                let adv_pos = axes!(|k| pos[k].sub(scale_exp2.and_mask(stepped[k])));
                let adv_idx = idx.xor(step_mask);
                let pop = advance.and_not(adv_idx.and(step_mask).eq(U::splat(0)));

                // POP: the highest bit in which a stepped coordinate changed. pos is a
                // multiple of scale_exp2, so `(pos − s) + s` (the scalar's "after + s") is
                // `pos` exactly, and unstepped axes contribute nothing. The bit is the exponent
                // of the conversion to f32 (exact below 2^24; at or above, the ray left the
                // root either way, as it does for no differing bit).
                let differing = axes!(|k| adv_pos[k].bits().xor(pos[k].bits()));
                let differing = differing[0].or(differing[1]).or(differing[2]);
                let pop_scale = differing.i32_to_f32().bits().shr::<23>().sub(U::splat(127));
                let leave = pop.and_not(pop_scale.min_u(U::splat(S_MAX - 1)).eq(pop_scale));
                let pop_in = pop.and_not(leave);
                if COUNT {
                    counters.pop += pop.bitmask().count_ones();
                }
                // Gather from the stack by rows, as the scatter above.
                let (mut pop_parent, mut pop_t_max) = (parent, t_max);
                {
                    let pop_scales = pop_scale.to_array();
                    let mut pending = pop_in.bitmask();
                    loop {
                        let first = (pending | 1 << LANES).trailing_zeros() as usize;
                        let s = pop_scales[first & (LANES - 1)];
                        let m = pop_in.and(pop_scale.eq(U::splat(s)));
                        if let (Some(rp), Some(rt)) = (
                            self.stack_parent.get(s as usize),
                            self.stack_t_max.get(s as usize),
                        ) {
                            pop_parent = U::select(m, *rp, pop_parent);
                            pop_t_max = F::select(m, *rt, pop_t_max);
                        }
                        pending &= !m.bitmask();
                        if pending == 0 {
                            break;
                        }
                    }
                }
                let shifted = axes!(|k| adv_pos[k].bits().shr_var(pop_scale));
                let pop_pos = axes!(|k| shifted[k].shl_var(pop_scale).as_f32());
                let pop_idx = shifted[0]
                    .and(U::splat(1))
                    .or(shifted[1].shl::<1>().and(U::splat(2)))
                    .or(shifted[2].shl::<2>().and(U::splat(4)));
                let pop_exp2 = pop_scale.add(U::splat(127 - S_MAX)).shl::<23>().as_f32();

                // Merge: PUSH, POP and other ADVANCE lanes; finished lanes keep their state.
                self.pos = axes!(|k| F::select(
                    advance,
                    F::select(pop_in, pop_pos[k], adv_pos[k]),
                    F::select(push, push_pos[k], pos[k]),
                ));
                self.idx = U::select(
                    advance,
                    U::select(pop_in, pop_idx, adv_idx),
                    U::select(push, push_idx, idx),
                );
                self.t_min = F::select(advance, tc_max, t_min);
                self.t_max = F::select(push, tv_max, F::select(pop_in, pop_t_max, t_max));
                self.h = F::select(push, tc_max, F::select(pop_in, F::splat(0.0), h));
                self.scale_exp2 =
                    F::select(push, half, F::select(pop_in, pop_exp2, scale_exp2));
                self.parent =
                    U::select(push, child_parent, U::select(pop_in, pop_parent, parent));
                // A PUSH below the deepest level ends the scalar loop (the scale wraps): a miss.
                let underflow = push.and(scale_exp2.eq(F::splat(MIN_SCALE_EXP2)));
                self.iterations = U::select(hit_now, U::splat(self.step), self.iterations);
                self.act = act.and_not(hit_now.or(leave).or(underflow));
                true
            }

            /// The results of a finished packet (what the scalar kernel returns per lane).
            $(#[$attr])*
            #[inline]
            fn finish(&self, out: &mut [Option<Hit>]) {
                let end = LaneEnd {
                    pos: axes!(|k| self.pos[k].to_array()),
                    scale_exp2: self.scale_exp2.to_array(),
                    t_min: self.t_min.to_array(),
                    octant: self.octant.to_array(),
                    parent: self.parent.to_array(),
                    idx: self.idx.to_array(),
                    iterations: self.iterations.to_array(),
                };
                finish_lanes(&end, &self.rays, out);
            }

            fn capped_lanes(&self) -> [bool; LANES] {
                std::array::from_fn(|l| self.capped >> l & 1 != 0)
            }
        }

        /// One packet; `COUNT = false` compiles every counter update away.
        $(#[$attr])*
        pub(super) fn kernel<const COUNT: bool>(
            octree: &Octree,
            rays: &[Ray; LANES],
            opts: &TraceOptions,
            out: &mut [Option<Hit>; LANES],
            stats: &mut PacketStats,
            counters: &mut Counters,
        ) -> [bool; LANES] {
            let Some(root) = octree.root else {
                *out = [None; LANES];
                return [false; LANES];
            };
            let mut packet = Packet::new(root, rays);
            while packet.step::<COUNT>(&octree.words, opts, stats, counters) {}
            packet.finish(out);
            packet.capped_lanes()
        }

        /// `rays` in packets of 8 with [`IN_FLIGHT`] packets interleaved step by step; a
        /// slot that finishes takes the next 8 rays (persistent threads, in miniature).
        $(#[$attr])*
        pub(super) fn stream(
            octree: &Octree,
            rays: &[Ray],
            opts: &TraceOptions,
            out: &mut [Option<Hit>],
            stats: &mut PacketStats,
        ) {
            let Some(root) = octree.root else {
                out.fill(None);
                return;
            };
            let words = &octree.words[..];
            let mut unused = Counters::default();
            // A non-finite origin makes a lane idle from the start.
            let idle = Ray::new(Vec3::NAN, Vec3::ONE);
            let chunk = |first: usize| -> [Ray; LANES] {
                std::array::from_fn(|i| rays.get(first + i).copied().unwrap_or(idle))
            };
            let mut next = 0usize;
            let mut first = [usize::MAX; IN_FLIGHT];
            let mut slots: [Packet; IN_FLIGHT] = std::array::from_fn(|s| {
                if next < rays.len() {
                    first[s] = next;
                    next += LANES;
                }
                Packet::new(root, &chunk(first[s]))
            });
            loop {
                let mut running = false;
                for s in 0..IN_FLIGHT {
                    if slots[s].step::<false>(words, opts, stats, &mut unused) {
                        running = true;
                        continue;
                    }
                    if first[s] == usize::MAX {
                        continue;
                    }
                    let f = first[s];
                    let mut hits = [None; LANES];
                    slots[s].finish(&mut hits);
                    let n = LANES.min(rays.len() - f);
                    out[f..f + n].copy_from_slice(&hits[..n]);
                    first[s] = usize::MAX;
                    if next < rays.len() {
                        first[s] = next;
                        next += LANES;
                        slots[s] = Packet::new(root, &chunk(first[s]));
                        running = true;
                    }
                }
                if !running {
                    break;
                }
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Portable backend: lanes as arrays, each operation one loop over the 8 lanes (vectorised by
// the compiler for the baseline target: SSE2 on x86-64).

mod portable {
    use super::*;

    #[derive(Clone, Copy)]
    #[repr(C, align(32))]
    struct F([f32; LANES]);

    #[derive(Clone, Copy)]
    #[repr(C, align(32))]
    struct U([u32; LANES]);

    macro_rules! lanes {
        ($ty:ident, $z:expr, |$i:ident| $e:expr) => {{
            let mut r = [$z; LANES];
            for $i in 0..LANES {
                r[$i] = $e;
            }
            $ty(r)
        }};
    }

    impl F {
        #[inline(always)]
        fn splat(v: f32) -> F {
            F([v; LANES])
        }
        #[inline(always)]
        fn from_array(a: [f32; LANES]) -> F {
            F(a)
        }
        #[inline(always)]
        fn to_array(self) -> [f32; LANES] {
            self.0
        }
        #[inline(always)]
        fn add(self, b: F) -> F {
            lanes!(F, 0.0, |i| self.0[i] + b.0[i])
        }
        #[inline(always)]
        fn sub(self, b: F) -> F {
            lanes!(F, 0.0, |i| self.0[i] - b.0[i])
        }
        #[inline(always)]
        fn mul(self, b: F) -> F {
            lanes!(F, 0.0, |i| self.0[i] * b.0[i])
        }
        /// `a < b ? a : b` (`minps`); `f32::min` but for the sign of a zero result.
        #[inline(always)]
        fn min(self, b: F) -> F {
            lanes!(F, 0.0, |i| if self.0[i] < b.0[i] {
                self.0[i]
            } else {
                b.0[i]
            })
        }
        #[inline(always)]
        fn lt(self, b: F) -> U {
            lanes!(U, 0, |i| if self.0[i] < b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn le(self, b: F) -> U {
            lanes!(U, 0, |i| if self.0[i] <= b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn gt(self, b: F) -> U {
            lanes!(U, 0, |i| if self.0[i] > b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn ge(self, b: F) -> U {
            lanes!(U, 0, |i| if self.0[i] >= b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn eq(self, b: F) -> U {
            lanes!(U, 0, |i| if self.0[i] == b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn bits(self) -> U {
            lanes!(U, 0, |i| self.0[i].to_bits())
        }
        /// `self` where `m` is all ones, `+0.0` where it is zero.
        #[inline(always)]
        fn and_mask(self, m: U) -> F {
            lanes!(F, 0.0, |i| f32::from_bits(self.0[i].to_bits() & m.0[i]))
        }
        /// `a` where the sign bit of `m` is set, else `b`.
        #[inline(always)]
        fn select(m: U, a: F, b: F) -> F {
            lanes!(F, 0.0, |i| if (m.0[i] as i32) < 0 {
                a.0[i]
            } else {
                b.0[i]
            })
        }
    }

    impl U {
        #[inline(always)]
        fn splat(v: u32) -> U {
            U([v; LANES])
        }
        #[inline(always)]
        fn from_array(a: [u32; LANES]) -> U {
            U(a)
        }
        #[inline(always)]
        fn to_array(self) -> [u32; LANES] {
            self.0
        }
        #[inline(always)]
        fn as_f32(self) -> F {
            lanes!(F, 0.0, |i| f32::from_bits(self.0[i]))
        }
        /// The lanes as i32, converted to f32 (round to nearest).
        #[inline(always)]
        fn i32_to_f32(self) -> F {
            lanes!(F, 0.0, |i| self.0[i] as i32 as f32)
        }
        #[inline(always)]
        fn add(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i].wrapping_add(b.0[i]))
        }
        #[inline(always)]
        fn sub(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i].wrapping_sub(b.0[i]))
        }
        #[inline(always)]
        fn and(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i] & b.0[i])
        }
        #[inline(always)]
        fn or(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i] | b.0[i])
        }
        #[inline(always)]
        fn xor(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i] ^ b.0[i])
        }
        /// `self & !b`.
        #[inline(always)]
        fn and_not(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i] & !b.0[i])
        }
        #[inline(always)]
        fn shl<const S: i32>(self) -> U {
            lanes!(U, 0, |i| self.0[i] << S)
        }
        #[inline(always)]
        fn shr<const S: i32>(self) -> U {
            lanes!(U, 0, |i| self.0[i] >> S)
        }
        /// Per-lane shift; 0 for counts of 32 or more.
        #[inline(always)]
        fn shl_var(self, s: U) -> U {
            lanes!(U, 0, |i| if s.0[i] < 32 { self.0[i] << s.0[i] } else { 0 })
        }
        /// Per-lane logical shift; 0 for counts of 32 or more.
        #[inline(always)]
        fn shr_var(self, s: U) -> U {
            lanes!(U, 0, |i| if s.0[i] < 32 { self.0[i] >> s.0[i] } else { 0 })
        }
        #[inline(always)]
        fn eq(self, b: U) -> U {
            lanes!(U, 0, |i| if self.0[i] == b.0[i] { !0 } else { 0 })
        }
        #[inline(always)]
        fn min_u(self, b: U) -> U {
            lanes!(U, 0, |i| self.0[i].min(b.0[i]))
        }
        /// `a` where the sign bit of `m` is set, else `b`.
        #[inline(always)]
        fn select(m: U, a: U, b: U) -> U {
            lanes!(U, 0, |i| if (m.0[i] as i32) < 0 { a.0[i] } else { b.0[i] })
        }
        /// Bit `i` set where lane `i` has its sign bit set.
        #[inline(always)]
        fn bitmask(self) -> u32 {
            let mut r = 0;
            for i in 0..LANES {
                r |= (self.0[i] >> 31) << i;
            }
            r
        }
        /// Population count of the low 7 bits.
        #[inline(always)]
        fn popcount7(self) -> U {
            lanes!(U, 0, |i| {
                let x = self.0[i] & 0x7f;
                let x = x - ((x >> 1) & 0x55);
                let x = (x & 0x33) + ((x >> 2) & 0x33);
                (x + (x >> 4)) & 0x0f
            })
        }
        /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
        #[inline(always)]
        fn gather(words: &[u32], idx: U, mask: U) -> U {
            U(load_lanes(words, idx.0, mask.0))
        }
    }

    packet_kernel!();
}

// ---------------------------------------------------------------------------------------------
// AVX2 backend: one 256-bit register per lane vector. Every function here is compiled with
// the features `avx2_available` detects and is only reachable through `avx2::kernel` and
// `avx2::stream`, which the dispatch calls after that detection; value intrinsics are safe in
// such functions, so `unsafe` is only needed for the gathers (raw pointers).

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx2 {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::*;

    #[derive(Clone, Copy)]
    struct F(__m256);

    #[derive(Clone, Copy)]
    struct U(__m256i);

    /// The functions, with the backend's features (no FMA: products and sums must round
    /// separately, as in the scalar kernel).
    macro_rules! avx2_fns {
        ($($(#[$m:meta])* fn $name:ident $(<const $c:ident: $ct:ty>)? ($($args:tt)*) -> $ret:ty $body:block)*) => {
            $(
                $(#[$m])*
                #[target_feature(enable = "avx2,popcnt,bmi1")]
                #[inline]
                fn $name $(<const $c: $ct>)? ($($args)*) -> $ret $body
            )*
        };
    }

    impl F {
        avx2_fns! {
            fn splat(v: f32) -> F {
                F(_mm256_set1_ps(v))
            }
            fn from_array(a: [f32; LANES]) -> F {
                F(bytemuck::cast(a))
            }
            fn to_array(self) -> [f32; LANES] {
                bytemuck::cast(self.0)
            }
            fn add(self, b: F) -> F {
                F(_mm256_add_ps(self.0, b.0))
            }
            fn sub(self, b: F) -> F {
                F(_mm256_sub_ps(self.0, b.0))
            }
            fn mul(self, b: F) -> F {
                F(_mm256_mul_ps(self.0, b.0))
            }
            /// `a < b ? a : b`, as the portable backend.
            fn min(self, b: F) -> F {
                F(_mm256_min_ps(self.0, b.0))
            }
            fn lt(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(self.0, b.0)))
            }
            fn le(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OQ>(self.0, b.0)))
            }
            fn gt(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(self.0, b.0)))
            }
            fn ge(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_GE_OQ>(self.0, b.0)))
            }
            fn eq(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(self.0, b.0)))
            }
            fn bits(self) -> U {
                U(_mm256_castps_si256(self.0))
            }
            fn and_mask(self, m: U) -> F {
                F(_mm256_and_ps(self.0, _mm256_castsi256_ps(m.0)))
            }
            fn select(m: U, a: F, b: F) -> F {
                F(_mm256_blendv_ps(b.0, a.0, _mm256_castsi256_ps(m.0)))
            }
        }
    }

    impl U {
        avx2_fns! {
            fn splat(v: u32) -> U {
                U(_mm256_set1_epi32(v as i32))
            }
            fn from_array(a: [u32; LANES]) -> U {
                U(bytemuck::cast(a))
            }
            fn to_array(self) -> [u32; LANES] {
                bytemuck::cast(self.0)
            }
            fn as_f32(self) -> F {
                F(_mm256_castsi256_ps(self.0))
            }
            fn i32_to_f32(self) -> F {
                F(_mm256_cvtepi32_ps(self.0))
            }
            fn add(self, b: U) -> U {
                U(_mm256_add_epi32(self.0, b.0))
            }
            fn sub(self, b: U) -> U {
                U(_mm256_sub_epi32(self.0, b.0))
            }
            fn and(self, b: U) -> U {
                U(_mm256_and_si256(self.0, b.0))
            }
            fn or(self, b: U) -> U {
                U(_mm256_or_si256(self.0, b.0))
            }
            fn xor(self, b: U) -> U {
                U(_mm256_xor_si256(self.0, b.0))
            }
            fn and_not(self, b: U) -> U {
                U(_mm256_andnot_si256(b.0, self.0))
            }
            fn shl<const S: i32>(self) -> U {
                U(_mm256_slli_epi32::<S>(self.0))
            }
            fn shr<const S: i32>(self) -> U {
                U(_mm256_srli_epi32::<S>(self.0))
            }
            /// `vpsllvd`: 0 for counts of 32 or more, as the portable backend.
            fn shl_var(self, s: U) -> U {
                U(_mm256_sllv_epi32(self.0, s.0))
            }
            fn shr_var(self, s: U) -> U {
                U(_mm256_srlv_epi32(self.0, s.0))
            }
            fn eq(self, b: U) -> U {
                U(_mm256_cmpeq_epi32(self.0, b.0))
            }
            fn min_u(self, b: U) -> U {
                U(_mm256_min_epu32(self.0, b.0))
            }
            /// By the sign bit of each 32-bit lane (`blendvps`, not the bytewise `pblendvb`).
            fn select(m: U, a: U, b: U) -> U {
                U(_mm256_castps_si256(_mm256_blendv_ps(
                    _mm256_castsi256_ps(b.0),
                    _mm256_castsi256_ps(a.0),
                    _mm256_castsi256_ps(m.0),
                )))
            }
            fn bitmask(self) -> u32 {
                _mm256_movemask_ps(_mm256_castsi256_ps(self.0)) as u32
            }
            /// Two nibble lookups (bits 0..3 and 4..6); the other bytes are zero and look up 0.
            fn popcount7(self) -> U {
                let lut = _mm256_setr_epi8(
                    0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2,
                    2, 3, 2, 3, 3, 4,
                );
                let lo = _mm256_and_si256(self.0, _mm256_set1_epi32(0x0f));
                let hi = _mm256_and_si256(_mm256_srli_epi32::<4>(self.0), _mm256_set1_epi32(0x07));
                U(_mm256_add_epi32(
                    _mm256_shuffle_epi8(lut, lo),
                    _mm256_shuffle_epi8(lut, hi),
                ))
            }
            /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
            fn gather(words: &[u32], idx: U, mask: U) -> U {
                let Some(last) = words.len().checked_sub(1) else {
                    return U::splat(0);
                };
                if last > i32::MAX as usize {
                    // Offsets would not fit the gather's signed 32-bit indices.
                    return U(bytemuck::cast(load_lanes(words, idx.to_array(), mask.to_array())));
                }
                let in_range = idx.min_u(U::splat(last as u32)).eq(idx);
                let mask = mask.and(in_range);
                // SAFETY: AVX2 is enabled (see the module comment). Only lanes whose mask
                // has the sign bit set are read, and each of those has
                // `idx <= words.len() - 1 <= i32::MAX`, so the sign-extended offset `4·idx`
                // addresses an element of `words`.
                U(unsafe {
                    _mm256_mask_i32gather_epi32::<4>(
                        _mm256_setzero_si256(),
                        words.as_ptr() as *const i32,
                        idx.0,
                        mask.0,
                    )
                })
            }
        }
    }

    packet_kernel!(#[target_feature(enable = "avx2,popcnt,bmi1")]);
}
