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
            Self::Avx2 => avx2_token().is_some(),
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
    if backend == PacketBackend::Avx2 {
        if let Some(token) = avx2_token() {
            return match counters {
                // SAFETY: `token` exists only after `is_x86_feature_detected!` found AVX2,
                // POPCNT and BMI1, the features the function is compiled with.
                Some(c) => unsafe {
                    avx2::kernel::<true>(token, octree, rays, opts, out, stats, c)
                },
                // SAFETY: as above.
                None => unsafe {
                    let mut unused = Counters::default();
                    avx2::kernel::<false>(token, octree, rays, opts, out, stats, &mut unused)
                },
            };
        }
    }
    let _ = backend;
    match counters {
        Some(c) => kernel::<Portable, true>(Portable, octree, rays, opts, out, stats, c),
        None => {
            let mut unused = Counters::default();
            kernel::<Portable, false>(Portable, octree, rays, opts, out, stats, &mut unused)
        }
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
    assert_eq!(rays.len(), out.len(), "trace_rays: rays and out differ in length");
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    if backend == PacketBackend::Avx2 {
        if let Some(token) = avx2_token() {
            // SAFETY: `token` exists only after `is_x86_feature_detected!` found AVX2, POPCNT
            // and BMI1, the features the function is compiled with.
            unsafe { avx2::stream(token, octree, rays, opts, out, stats) };
            return;
        }
    }
    let _ = backend;
    stream(Portable, octree, rays, opts, out, stats);
}

// ---------------------------------------------------------------------------------------------
// Lane vectors. Each operation is one loop over the 8 lanes, which the compiler turns into one
// vector instruction (or two on 128-bit targets) once inlined into a kernel.

#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C, align(32))]
struct F8([f32; LANES]);

/// Integers and lane masks (all ones or zero per lane).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(C, align(32))]
struct U8([u32; LANES]);

macro_rules! lanes {
    ($ty:ident, $z:expr, |$i:ident| $e:expr) => {{
        let mut r = [$z; LANES];
        for $i in 0..LANES {
            r[$i] = $e;
        }
        $ty(r)
    }};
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

impl F8 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        F8([v; LANES])
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        lanes!(F8, 0.0, |i| self.0[i] + b.0[i])
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        lanes!(F8, 0.0, |i| self.0[i] - b.0[i])
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        lanes!(F8, 0.0, |i| self.0[i] * b.0[i])
    }
    /// `a < b ? a : b` (`minps`); equal to `f32::min` except for the sign of a zero result.
    #[inline(always)]
    fn min(self, b: Self) -> Self {
        lanes!(F8, 0.0, |i| if self.0[i] < b.0[i] {
            self.0[i]
        } else {
            b.0[i]
        })
    }
    #[inline(always)]
    fn lt(self, b: Self) -> U8 {
        lanes!(U8, 0, |i| if self.0[i] < b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn le(self, b: Self) -> U8 {
        lanes!(U8, 0, |i| if self.0[i] <= b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn gt(self, b: Self) -> U8 {
        lanes!(U8, 0, |i| if self.0[i] > b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn ge(self, b: Self) -> U8 {
        lanes!(U8, 0, |i| if self.0[i] >= b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn bits(self) -> U8 {
        lanes!(U8, 0, |i| self.0[i].to_bits())
    }
    /// `m ? a : b` per lane, by the top bit of `m`: `blendv`.
    #[inline(always)]
    fn select(m: U8, a: Self, b: Self) -> Self {
        lanes!(F8, 0.0, |i| if (m.0[i] as i32) < 0 { a.0[i] } else { b.0[i] })
    }
}

impl U8 {
    const ZERO: U8 = U8([0; LANES]);

    #[inline(always)]
    fn splat(v: u32) -> Self {
        U8([v; LANES])
    }
    #[inline(always)]
    fn as_f32(self) -> F8 {
        lanes!(F8, 0.0, |i| f32::from_bits(self.0[i]))
    }
    /// The lanes as i32, converted to f32 (rounding to nearest).
    #[inline(always)]
    fn i32_to_f32(self) -> F8 {
        lanes!(F8, 0.0, |i| self.0[i] as i32 as f32)
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i].wrapping_add(b.0[i]))
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i].wrapping_sub(b.0[i]))
    }
    #[inline(always)]
    fn and(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i] & b.0[i])
    }
    #[inline(always)]
    fn or(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i] | b.0[i])
    }
    #[inline(always)]
    fn xor(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i] ^ b.0[i])
    }
    /// `self & !b`.
    #[inline(always)]
    fn and_not(self, b: Self) -> Self {
        lanes!(U8, 0, |i| self.0[i] & !b.0[i])
    }
    #[inline(always)]
    fn shl<const S: u32>(self) -> Self {
        lanes!(U8, 0, |i| self.0[i] << S)
    }
    #[inline(always)]
    fn shr<const S: u32>(self) -> Self {
        lanes!(U8, 0, |i| self.0[i] >> S)
    }
    /// Per-lane shift left; 0 for shifts of 32 or more (`vpsllvd`).
    #[inline(always)]
    fn shl_var(self, s: Self) -> Self {
        lanes!(U8, 0, |i| if s.0[i] < 32 { self.0[i] << s.0[i] } else { 0 })
    }
    /// Per-lane logical shift right; 0 for shifts of 32 or more (`vpsrlvd`).
    #[inline(always)]
    fn shr_var(self, s: Self) -> Self {
        lanes!(U8, 0, |i| if s.0[i] < 32 { self.0[i] >> s.0[i] } else { 0 })
    }
    #[inline(always)]
    fn eq(self, b: Self) -> Self {
        lanes!(U8, 0, |i| if self.0[i] == b.0[i] { !0 } else { 0 })
    }
    /// Lanes with any bit of `bits` set.
    #[inline(always)]
    fn any_bit(self, bits: u32) -> Self {
        lanes!(U8, 0, |i| if self.0[i] & bits != 0 { !0 } else { 0 })
    }
    /// Unsigned `self >= b`.
    #[inline(always)]
    fn ge_u(self, b: Self) -> Self {
        lanes!(U8, 0, |i| if self.0[i] >= b.0[i] { !0 } else { 0 })
    }
    /// `m ? a : b` per lane, by the top bit of `m` (masks are all ones or zero): `blendv`.
    #[inline(always)]
    fn select(m: Self, a: Self, b: Self) -> Self {
        lanes!(U8, 0, |i| if (m.0[i] as i32) < 0 { a.0[i] } else { b.0[i] })
    }
    /// Population count of lanes below 2^8.
    #[inline(always)]
    fn popcount8(self) -> Self {
        lanes!(U8, 0, |i| {
            let x = self.0[i];
            let x = x - ((x >> 1) & 0x55);
            let x = (x & 0x33) + ((x >> 2) & 0x33);
            (x + (x >> 4)) & 0x0f
        })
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

/// The backend-specific operations: lane bitmasks and bounds-checked gathers.
trait Isa: Copy {
    /// Bit `i` set where lane `i` of the mask is set (its top bit).
    fn bitmask(self, m: U8) -> u32;
    /// `words[idx]` in lanes of `mask` with `idx < words.len()`, 0 elsewhere.
    fn gather(self, words: &[u32], idx: U8, mask: U8) -> U8;
}

#[derive(Clone, Copy)]
struct Portable;

impl Isa for Portable {
    #[inline(always)]
    fn bitmask(self, m: U8) -> u32 {
        let mut r = 0;
        for i in 0..LANES {
            r |= (m.0[i] >> 31) << i;
        }
        r
    }
    #[inline(always)]
    fn gather(self, words: &[u32], idx: U8, mask: U8) -> U8 {
        load_lanes(words, idx, mask)
    }
}

/// `words[idx]` in lanes of `mask` with `idx < words.len()`, 0 elsewhere: eight independent
/// loads without branches (each index is clamped into range, the value masked afterwards).
#[inline(always)]
fn load_lanes(words: &[u32], idx: U8, mask: U8) -> U8 {
    let Some(last) = words.len().checked_sub(1) else {
        return U8::ZERO;
    };
    let last = last.min(u32::MAX as usize) as u32;
    let mut r = [0u32; LANES];
    for l in 0..LANES {
        let i = idx.0[l];
        let v = words.get(i.min(last) as usize).copied().unwrap_or(0);
        r[l] = if i <= last { v & mask.0[l] } else { 0 };
    }
    U8(r)
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
fn avx2_token() -> Option<avx2::Avx2> {
    avx2::Avx2::new()
}

#[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
fn avx2_token() -> Option<()> {
    None
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx2 {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::*;

    const HW_GATHER: bool = true;

    /// Proof that the CPU runs AVX2 (and POPCNT, BMI1): only [`Avx2::new`] makes one, after
    /// run-time detection.
    #[derive(Clone, Copy)]
    pub(super) struct Avx2(());

    impl Avx2 {
        pub(super) fn new() -> Option<Self> {
            (is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("popcnt")
                && is_x86_feature_detected!("bmi1"))
            .then_some(Avx2(()))
        }
    }

    #[inline(always)]
    fn m256i(v: U8) -> __m256i {
        bytemuck::cast(v.0)
    }

    impl Isa for Avx2 {
        #[inline(always)]
        fn bitmask(self, m: U8) -> u32 {
            // SAFETY: `self` proves AVX2 (hence AVX) was detected at run time; the intrinsic
            // only reads its register argument.
            unsafe { _mm256_movemask_ps(_mm256_castsi256_ps(m256i(m))) as u32 }
        }

        #[inline(always)]
        fn gather(self, words: &[u32], idx: U8, mask: U8) -> U8 {
            if !HW_GATHER || words.len() > i32::MAX as usize {
                // Offsets would not fit the gather's signed 32-bit indices.
                return Portable.gather(words, idx, mask);
            }
            let len = words.len() as u32;
            let in_range = lanes!(U8, 0, |i| if idx.0[i] < len { !0 } else { 0 });
            let mask = mask.and(in_range);
            // SAFETY: AVX2 was detected at run time (`self`). Only lanes whose mask is set are
            // read, and each of those has `idx < words.len() <= i32::MAX`, so the
            // sign-extended offset `4 * idx` addresses an element of `words`.
            let r = unsafe {
                _mm256_mask_i32gather_epi32::<4>(
                    _mm256_setzero_si256(),
                    words.as_ptr() as *const i32,
                    m256i(idx),
                    m256i(mask),
                )
            };
            U8(bytemuck::cast(r))
        }
    }

    /// The kernel compiled for AVX2.
    #[target_feature(enable = "avx2,popcnt,bmi1")]
    pub(super) fn kernel<const COUNT: bool>(
        isa: Avx2,
        octree: &Octree,
        rays: &[Ray; LANES],
        opts: &TraceOptions,
        out: &mut [Option<Hit>; LANES],
        stats: &mut PacketStats,
        counters: &mut Counters,
    ) -> [bool; LANES] {
        super::kernel::<Avx2, COUNT>(isa, octree, rays, opts, out, stats, counters)
    }

    /// [`super::stream`] compiled for AVX2.
    #[target_feature(enable = "avx2,popcnt,bmi1")]
    pub(super) fn stream(
        isa: Avx2,
        octree: &Octree,
        rays: &[Ray],
        opts: &TraceOptions,
        out: &mut [Option<Hit>],
        stats: &mut PacketStats,
    ) {
        super::stream::<Avx2>(isa, octree, rays, opts, out, stats)
    }
}

// ---------------------------------------------------------------------------------------------
// The kernel.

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

#[inline(always)]
fn word(words: &[u32], addr: u32) -> u32 {
    words.get(addr as usize).copied().unwrap_or(0)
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

/// Where the stack rows live: row `s` holds every lane's entry for scale `s` (rows 0..23).
const STACK_ROWS: usize = S_MAX as usize;

/// One packet in flight: per-ray constants, the traversal state of the 8 lanes, their stacks.
struct Packet {
    coef: [F8; 3],
    bias: [F8; 3],
    octant: U8,
    dir_size: F8,
    origin_size: F8,
    pos: [F8; 3],
    t_min: F8,
    t_max: F8,
    h: F8,
    scale_exp2: F8,
    parent: U8,
    desc0: U8,
    desc1: U8,
    idx: U8,
    scale: U8,
    /// Lanes still running (mask) and the same as bits.
    act: U8,
    active: u32,
    hit: u32,
    capped: u32,
    iterations: U8,
    step: u32,
    stack_parent: [U8; STACK_ROWS],
    stack_t_max: [F8; STACK_ROWS],
    origin: [Vec3; LANES],
    dir: [Vec3; LANES],
    d_clamped: [Vec3; LANES],
}

impl Packet {
    /// The packet after each lane's scalar setup; lanes rejected there are idle from the start.
    #[inline(always)]
    fn new(root: u32, rays: &[Ray; LANES]) -> Packet {
        let mut coef = [[-1.0f32; LANES]; 3];
        let mut bias = [[0.0f32; LANES]; 3];
        let mut pos = [[1.0f32; LANES]; 3];
        let mut t_min = [0.0f32; LANES];
        let mut t_max = [0.0f32; LANES];
        let mut h = [0.0f32; LANES];
        let mut octant = [0u32; LANES];
        let mut idx = [0u32; LANES];
        let mut dir_size = [0.0f32; LANES];
        let mut origin_size = [0.0f32; LANES];
        let mut act = [0u32; LANES];
        let mut origin = [Vec3::ZERO; LANES];
        let mut dir = [Vec3::ZERO; LANES];
        let mut d_clamped = [Vec3::ZERO; LANES];
        let mut active = 0u32;
        for l in 0..LANES {
            let ray = &rays[l];
            origin[l] = ray.origin;
            dir[l] = ray.dir;
            let Some(s) = setup(ray) else { continue };
            active |= 1 << l;
            act[l] = !0;
            for k in 0..3 {
                coef[k][l] = s.coef[k];
                bias[k][l] = s.bias[k];
                pos[k][l] = s.pos[k];
            }
            t_min[l] = s.t_min;
            t_max[l] = s.t_max;
            h[l] = s.h;
            octant[l] = s.octant_mask;
            idx[l] = s.idx;
            dir_size[l] = ray.dir_size;
            origin_size[l] = ray.origin_size;
            d_clamped[l] = s.d;
        }
        Packet {
            coef: axes!(|k| F8(coef[k])),
            bias: axes!(|k| F8(bias[k])),
            octant: U8(octant),
            dir_size: F8(dir_size),
            origin_size: F8(origin_size),
            pos: axes!(|k| F8(pos[k])),
            t_min: F8(t_min),
            t_max: F8(t_max),
            h: F8(h),
            scale_exp2: F8::splat(0.5),
            parent: U8::splat(root),
            desc0: U8::ZERO,
            desc1: U8::ZERO,
            idx: U8(idx),
            scale: U8::splat(S_MAX - 1),
            act: U8(act),
            active,
            hit: 0,
            capped: 0,
            iterations: U8::ZERO,
            step: 0,
            stack_parent: [U8::ZERO; STACK_ROWS],
            stack_t_max: [F8::splat(0.0); STACK_ROWS],
            origin,
            dir,
            d_clamped,
        }
    }

    /// One loop iteration of the scalar kernel in every active lane. Returns false (and does
    /// nothing) once no lane is active; lanes reaching the iteration cap are retired here.
    #[inline(always)]
    fn step<I: Isa, const COUNT: bool>(
        &mut self,
        isa: I,
        words: &[u32],
        opts: &TraceOptions,
        stats: &mut PacketStats,
        counters: &mut Counters,
    ) -> bool {
        if self.active == 0 {
            return false;
        }
        if self.step >= opts.max_iterations {
            self.capped = self.active;
            self.active = 0;
            self.act = U8::ZERO;
            return false;
        }
        self.step += 1;
        let n_active = self.active.count_ones();
        stats.steps += 1;
        stats.active_lane_steps += n_active as u64;
        if COUNT {
            counters.iterations += n_active;
        }
        let act = self.act;
        let (coef, bias, octant) = (self.coef, self.bias, self.octant);
        let (pos, t_max, h, scale_exp2) = (self.pos, self.t_max, self.h, self.scale_exp2);
        let (parent, idx, scale) = (self.parent, self.idx, self.scale);
        let mut t_min = self.t_min;

        // Fetch the descriptors of lanes that entered a new parent (word 1 only for contours).
        let need = act.and(self.desc0.eq(U8::ZERO));
        let desc0 = U8::select(need, isa.gather(words, parent, need), self.desc0);
        let desc1 = if opts.contours {
            let w1 = isa.gather(words, parent.add(U8::splat(1)), need);
            U8::select(need, w1, self.desc1)
        } else {
            self.desc1
        };

        // The child's exit corner.
        let tc = axes!(|k| pos[k].mul(coef[k]).sub(bias[k]));
        let tc_max = tc[0].min(tc[1].min(tc[2]));

        let child_shift = idx.xor(octant);
        let child_masks = desc0.shl_var(child_shift);
        let valid = act.and(child_masks.any_bit(0x8000)).and(t_min.le(t_max));
        let lod = valid.and(
            tc_max
                .mul(self.dir_size)
                .add(self.origin_size)
                .ge(scale_exp2),
        );
        let isect = valid.and_not(lod);

        // INTERSECT
        let mut tv_max = t_max.min(tc_max);
        let half = scale_exp2.mul(F8::splat(0.5));
        let t_center = axes!(|k| half.mul(coef[k]).add(tc[k]));
        if opts.contours {
            let with_contour = isect.and(desc1.shl_var(child_shift).any_bit(0x80));
            let bits = isa.bitmask(with_contour);
            if bits != 0 {
                let (mut tmin, mut tvmax) = (t_min.0, tv_max.0);
                let (d1, shift, par, size, hf, oct) = (
                    desc1.0,
                    child_shift.0,
                    parent.0,
                    scale_exp2.0,
                    half.0,
                    octant.0,
                );
                let p = axes!(|k| pos[k].0);
                for_lanes(bits, |l| {
                    let contour_mask = d1[l] << shift[l];
                    let rank = (contour_mask & 0x7f).count_ones();
                    let value = word(words, par[l].wrapping_add(d1[l] >> 8).wrapping_add(rank));
                    let lane_pos = Vec3::new(p[0][l], p[1][l], p[2][l]);
                    let w = voxel_center_from_origin(lane_pos, size[l], hf[l], oct[l], self.origin[l]);
                    let (t_enter, t_exit) =
                        Contour(value).ray_interval_world(w, size[l], Vec3::ZERO, self.d_clamped[l]);
                    tmin[l] = tmin[l].max(t_enter);
                    tvmax[l] = tvmax[l].min(t_exit);
                });
                t_min = F8(tmin);
                tv_max = F8(tvmax);
            }
        }
        let ok = isect.and(t_min.le(tv_max));
        let leaf = child_masks.any_bit(0x80).xor(U8::splat(!0));
        let hit_now = lod.or(ok.and(leaf));
        let push = ok.and_not(leaf);
        let advance = act.and_not(hit_now.or(push));

        // PUSH
        let store = push.and(tc_max.lt(h));
        let store_bits = isa.bitmask(store);
        if COUNT {
            counters.intersect += isa.bitmask(isect).count_ones();
            counters.push += isa.bitmask(push).count_ones();
            counters.stores += store_bits.count_ones();
            counters.advance += isa.bitmask(advance).count_ones();
        }
        // Scatter by rows: one read-modify-write per distinct scale among the storing lanes.
        let mut pending = store_bits;
        let scales = scale.0;
        while pending != 0 {
            let s = scales[pending.trailing_zeros() as usize];
            let m = store.and(scale.eq(U8::splat(s)));
            if let (Some(rp), Some(rt)) = (
                self.stack_parent.get_mut(s as usize),
                self.stack_t_max.get_mut(s as usize),
            ) {
                *rp = U8::select(m, parent, *rp);
                *rt = F8::select(m, t_max, *rt);
            }
            pending &= !isa.bitmask(m);
        }
        let mut ofs = desc0.shr::<17>();
        let far = isa.bitmask(push.and(desc0.any_bit(0x1_0000)));
        if far != 0 {
            let (mut o, par) = (ofs.0, parent.0);
            for_lanes(far, |l| {
                o[l] = word(words, par[l].wrapping_add(o[l].wrapping_mul(2)));
            });
            ofs = U8(o);
        }
        ofs = ofs.add(child_masks.and(U8::splat(0x7f)).popcount8());
        let child_parent = parent.add(ofs.shl::<1>());
        let to_center = axes!(|k| t_center[k].gt(t_min));
        let push_idx = to_center[0]
            .and(U8::splat(1))
            .or(to_center[1].and(U8::splat(2)))
            .or(to_center[2].and(U8::splat(4)));
        let push_pos = axes!(|k| F8::select(to_center[k], pos[k].add(half), pos[k]));

        // ADVANCE
        let stepped = axes!(|k| tc[k].le(tc_max));
        let step_mask = stepped[0]
            .and(U8::splat(1))
            .or(stepped[1].and(U8::splat(2)))
            .or(stepped[2].and(U8::splat(4)));
        let adv_pos = axes!(|k| F8::select(stepped[k], pos[k].sub(scale_exp2), pos[k]));
        let adv_idx = idx.xor(step_mask);
        let pop = advance.and_not(adv_idx.and(step_mask).eq(U8::ZERO));

        // POP: the highest bit in which a stepped coordinate changed, from the exponent of its
        // conversion to f32 (exact below 2^24; at or above, the ray left the root either way).
        let mut differing = U8::ZERO;
        for k in 0..3 {
            let changed = adv_pos[k].bits().xor(adv_pos[k].add(scale_exp2).bits());
            differing = differing.or(changed.and(stepped[k]));
        }
        let exponent = differing.i32_to_f32().bits().shr::<23>();
        let pop_scale = exponent.sub(U8::splat(127));
        let leave = pop.and(pop_scale.ge_u(U8::splat(S_MAX)));
        let pop_in = pop.and_not(leave);
        if COUNT {
            counters.pop += isa.bitmask(pop).count_ones();
        }
        // Gather by rows, as the scatter above.
        let (mut pop_parent, mut pop_t_max) = (parent, t_max);
        let mut pending = isa.bitmask(pop_in);
        let pop_scales = pop_scale.0;
        while pending != 0 {
            let s = pop_scales[pending.trailing_zeros() as usize];
            let m = pop_in.and(pop_scale.eq(U8::splat(s)));
            if let (Some(rp), Some(rt)) = (
                self.stack_parent.get(s as usize),
                self.stack_t_max.get(s as usize),
            ) {
                pop_parent = U8::select(m, *rp, pop_parent);
                pop_t_max = F8::select(m, *rt, pop_t_max);
            }
            pending &= !isa.bitmask(m);
        }
        let shifted = axes!(|k| adv_pos[k].bits().shr_var(pop_scale));
        let pop_pos = axes!(|k| shifted[k].shl_var(pop_scale).as_f32());
        let pop_idx = shifted[0]
            .and(U8::splat(1))
            .or(shifted[1].and(U8::splat(1)).shl::<1>())
            .or(shifted[2].and(U8::splat(1)).shl::<2>());
        let pop_exp2 = pop_scale.add(U8::splat(127 - S_MAX)).shl::<23>().as_f32();

        // Merge: PUSH lanes, POP lanes, other ADVANCE lanes; finished lanes keep their state.
        self.pos = axes!(|k| F8::select(
            push,
            push_pos[k],
            F8::select(pop_in, pop_pos[k], F8::select(advance, adv_pos[k], pos[k])),
        ));
        self.idx = U8::select(
            push,
            push_idx,
            U8::select(pop_in, pop_idx, U8::select(advance, adv_idx, idx)),
        );
        self.t_min = F8::select(advance, tc_max, t_min);
        self.t_max = F8::select(push, tv_max, F8::select(pop_in, pop_t_max, t_max));
        self.h = F8::select(push, tc_max, F8::select(pop_in, F8::splat(0.0), h));
        self.scale = U8::select(
            push,
            scale.sub(U8::splat(1)),
            U8::select(pop_in, pop_scale, scale),
        );
        self.scale_exp2 = F8::select(push, half, F8::select(pop_in, pop_exp2, scale_exp2));
        self.parent = U8::select(push, child_parent, U8::select(pop_in, pop_parent, parent));
        self.desc0 = U8::select(push.or(pop_in), U8::ZERO, desc0);
        self.desc1 = desc1;

        let done = hit_now.or(leave);
        self.iterations = U8::select(hit_now, U8::splat(self.step), self.iterations);
        self.hit |= isa.bitmask(hit_now);
        self.act = act.and_not(done);
        self.active = isa.bitmask(self.act);
        true
    }

    /// The results of a finished packet (what the scalar kernel returns per lane).
    #[inline(always)]
    fn finish(&self, out: &mut [Option<Hit>]) {
        let (size, oct, t_min, parent, idx, scale, iterations) = (
            self.scale_exp2.0,
            self.octant.0,
            self.t_min.0,
            self.parent.0,
            self.idx.0,
            self.scale.0,
            self.iterations.0,
        );
        let p = axes!(|k| self.pos[k].0);
        for (l, out) in out.iter_mut().enumerate().take(LANES) {
            if self.hit >> l & 1 == 0 {
                *out = None;
                continue;
            }
            let scale_exp2 = size[l];
            let octant_mask = oct[l];
            let mut p_lo = Vec3::new(p[0][l], p[1][l], p[2][l]);
            if octant_mask & 1 == 0 {
                p_lo.x = unmirror_lower(p_lo.x, scale_exp2);
            }
            if octant_mask & 2 == 0 {
                p_lo.y = unmirror_lower(p_lo.y, scale_exp2);
            }
            if octant_mask & 4 == 0 {
                p_lo.z = unmirror_lower(p_lo.z, scale_exp2);
            }
            let t = t_min[l];
            let hp = self.origin[l] + t * self.dir[l];
            let lo = p_lo + Vec3::splat(DIR_EPSILON);
            let hi = p_lo + Vec3::splat(scale_exp2 - DIR_EPSILON);
            let hit_pos = Vec3::new(
                hp.x.max(lo.x).min(hi.x),
                hp.y.max(lo.y).min(hi.y),
                hp.z.max(lo.z).min(hi.z),
            );
            *out = Some(Hit {
                t,
                pos: hit_pos,
                node: parent[l],
                child: idx[l] ^ octant_mask ^ 7,
                level: S_MAX - scale[l],
                iterations: iterations[l],
            });
        }
    }

    fn capped_lanes(&self) -> [bool; LANES] {
        std::array::from_fn(|l| self.capped >> l & 1 != 0)
    }
}

/// The packet kernel; `COUNT = false` compiles every counter update away.
#[inline(always)]
fn kernel<I: Isa, const COUNT: bool>(
    isa: I,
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
    while packet.step::<I, COUNT>(isa, &octree.words, opts, stats, counters) {}
    packet.finish(out);
    packet.capped_lanes()
}

/// Packets kept in flight by [`stream`]: independent traversals whose steps the CPU overlaps.
const IN_FLIGHT: usize = 2;

/// Trace `rays` in packets of 8 with [`IN_FLIGHT`] packets interleaved step by step; a packet
/// slot that finishes takes the next 8 rays (persistent threads, in miniature).
#[inline(always)]
fn stream<I: Isa>(
    isa: I,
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
            if slots[s].step::<I, false>(isa, words, opts, stats, &mut unused) {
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
