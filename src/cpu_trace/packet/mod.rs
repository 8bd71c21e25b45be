//! Ray packet traversal: a software model of the GPU's SIMT execution of the reference kernel.
//!
//! The 8 (or 16) rays of a packet are the lanes of one warp. All lanes run one shared loop;
//! each loop *step* performs exactly one iteration of the scalar kernel ([`super::trace`]) for
//! every lane still running (a hit, a PUSH, or an ADVANCE with or without POP), and lanes that
//! have finished are masked off. Every lane makes the scalar algorithm's state transitions on
//! the scalar algorithm's values, so the result of each ray is the scalar one: the same
//! `Option<Hit>`, bit for bit (`t` and `pos` included), and the same iteration count.
//! [`PacketStats`] counts steps and active lanes, the paper's SIMD efficiency.
//!
//! # Structure
//!
//! State is structure of arrays: one lane vector per variable (`F`: 8 or 16 × f32, `U`: u32;
//! lane masks live in the sign bit, as `blendv` and `movmsk` read them). Everything uniform is
//! vector code: the ray setup, the corner and centre t values, the LOD and span tests, the
//! child masks (shifted so that the valid / non-leaf bit lands in the sign bit), the child
//! pointer (7-bit popcount by nibble lookup), the ADVANCE step masks, the POP bit tricks (the
//! highest differing bit from the exponent of an integer-to-float conversion, truncation by
//! variable shifts) and the hit record. PUSH, ADVANCE and POP are all evaluated for every lane
//! and merged by lane masks. Descriptor words are gathered (bounds-checked lane by lane);
//! the stack is kept by rows (row `s`: every lane's entry for scale `s`), written and read with
//! one blend per distinct scale among the lanes that PUSH or POP. The contour slab test is
//! vector code too (the scalar formula's operations in its order); only the
//! slab test's f64 fallback for inputs beyond about 1e36 runs per lane, with the scalar code;
//! far pointers are one more gather.
//!
//! [`trace_rays`] keeps several packets in flight and interleaves their steps, each step
//! gathering the next step's descriptors at its end, so that one packet's gather latency
//! overlaps the others' work; a finished packet's slot takes the next 8 rays.
//!
//! # Why the results are bit-identical
//!
//! Each lane evaluates the scalar kernel's IEEE operations in the same order on the same
//! values: products and sums round separately here as there (Rust never contracts float
//! expressions into fused multiply-adds, and no FMA intrinsic is used), divisions are IEEE
//! divisions. Vector minima and maxima (`a < b ? a : b`) differ from `f32::min`/`max` only for
//! NaN and in the sign of a zero result; the operands here are never NaN, and the t values
//! they pick from are never `−0.0` (`pos·coef` and `2·coef`, `coef` are nonzero) except for
//! `t_max`, which is only ever compared. Where a `−0.0` may reach `t_min` (a contour's entry),
//! the scalar kernel compares (`if t_enter > t_min`) rather than calling `f32::max`, which is
//! exactly what `maxps` does. The shortcuts that replace scalar
//! steps are exact: the POP's "position after the step + scale" is the position before it
//! (positions are multiples of the voxel size in `[0.5, 2)`), and fetching the descriptor
//! every step rather than after each PUSH or POP reads the same word.
//!
//! # Dispatch
//!
//! [`PacketBackend`], detected at run time: [`PacketBackend::Avx512`] and
//! [`PacketBackend::Avx2`] compile the kernel with `#[target_feature]` for those extensions;
//! [`PacketBackend::Portable`] compiles it for the baseline target (SSE2 on x86-64, scalar
//! lanes elsewhere). The one-packet entry points ([`trace_packet`]) are 8 lanes in one 256-bit
//! register everywhere (AVX-512 adds 32 registers and mask registers). The streaming entry
//! point ([`trace_rays`]) runs the same code in 16 lanes of one 512-bit register with
//! AVX-512 (half the instructions per ray; `esvo render` feeds it 4x4 pixel blocks) and in 8
//! lanes otherwise. All of them are tested against the scalar kernel.

use glam::Vec3;

use crate::contour::{Contour, SLAB_ROUND_OFF, SLAB_ROUND_OFF_SIZES};
use crate::octree::{descriptor, Octree, ROOT_SCALE};

use super::{Counters, Hit, Ray, TraceOptions, DIR_EPSILON};

/// Rays per packet of the one-packet entry points ([`trace_packet`]).
pub const LANES: usize = 8;

const S_MAX: u32 = ROOT_SCALE;

/// SIMT execution counts of packets; add up over many packets.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PacketStats {
    /// Loop steps the packets executed (each step runs for all lanes still active).
    pub steps: u64,
    /// Sum over steps of the lanes active in the step (= the rays' total iterations).
    pub active_lane_steps: u64,
    /// Sum over steps of the packet's width (8, or 16 for the 16-lane AVX-512 stream).
    pub lane_slots: u64,
}

impl PacketStats {
    /// `active_lane_steps / lane_slots`: the fraction of lane slots doing useful work, the
    /// paper's measure of SIMT efficiency. 1 when no step ran.
    pub fn simd_efficiency(&self) -> f64 {
        if self.lane_slots == 0 {
            1.0
        } else {
            self.active_lane_steps as f64 / self.lane_slots as f64
        }
    }
}

impl std::ops::AddAssign for PacketStats {
    fn add_assign(&mut self, o: Self) {
        self.steps += o.steps;
        self.active_lane_steps += o.active_lane_steps;
        self.lane_slots += o.lane_slots;
    }
}

/// Which compilation of the packet kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PacketBackend {
    /// The kernel compiled for AVX-512 (F, VL, BW, DQ): 16 lanes of 512 bits in
    /// [`trace_rays`], 8 lanes of 256 bits with 32 vector registers and mask registers in
    /// [`trace_packet`] (x86 only).
    Avx512,
    /// 256-bit AVX2 lanes and gathers (x86 with AVX2, POPCNT and BMI1 only).
    Avx2,
    /// The same kernel for the baseline target: SSE2 on x86-64, scalar lanes elsewhere.
    Portable,
}

impl PacketBackend {
    /// The fastest backend this CPU supports.
    pub fn detect() -> Self {
        Self::available()[0]
    }

    /// Whether this CPU can run the backend.
    pub fn is_available(self) -> bool {
        match self {
            Self::Portable => true,
            Self::Avx2 => avx2_available(),
            Self::Avx512 => avx512_available(),
        }
    }

    /// Every backend this CPU can run, fastest first.
    pub fn available() -> Vec<Self> {
        [Self::Avx512, Self::Avx2, Self::Portable]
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

/// Call the entry point `$f` of the backend module `backend` picks (`$avx512` for
/// [`PacketBackend::Avx512`], `avx2`, or `portable`, the fallback where this CPU cannot run the
/// one asked for) with `(octree, rays, opts, out, stats)`, in the instance for whether
/// `counters` is given and for `opts.contours`.
macro_rules! dispatch {
    ($backend:expr, $avx512:ident, $f:ident, $counters:expr, ($o:expr, $r:expr, $s:expr, $out:expr, $stats:expr)) => {{
        let mut unused = Counters::default();
        let (o, r, s, out, stats) = ($o, $r, $s, $out, $stats);
        macro_rules! run {
            ($m:ident) => {
                match ($counters, s.contours) {
                    (Some(c), true) => $m::$f::<true, true>(o, r, s, out, stats, c),
                    (Some(c), false) => $m::$f::<true, false>(o, r, s, out, stats, c),
                    (None, true) => $m::$f::<false, true>(o, r, s, out, stats, &mut unused),
                    (None, false) => $m::$f::<false, false>(o, r, s, out, stats, &mut unused),
                }
            };
        }
        match $backend {
            // SAFETY: `avx512_available` found every feature the AVX-512 modules' entry points
            // (`avx512::kernel`, `avx512x16::stream`) are compiled with.
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            PacketBackend::Avx512 if avx512_available() => unsafe { run!($avx512) },
            // SAFETY: `avx2_available` found every feature `avx2::kernel` and `avx2::stream`
            // are compiled with.
            #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
            PacketBackend::Avx2 if avx2_available() => unsafe { run!(avx2) },
            _ => run!(portable),
        }
    }};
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
    dispatch!(
        backend,
        avx512,
        kernel,
        counters,
        (octree, rays, opts, out, stats)
    )
}

/// Trace any number of rays in packets of 8 (the last one padded with idle lanes) with the
/// best backend, keeping several packets in flight so that the CPU overlaps their steps;
/// `out[i]` is what [`super::trace`] returns for `rays[i]`. `out.len()` must equal `rays.len()`.
pub fn trace_rays(
    octree: &Octree,
    rays: &[Ray],
    opts: &TraceOptions,
    out: &mut [Option<Hit>],
    stats: &mut PacketStats,
) {
    trace_rays_with(
        PacketBackend::detect(),
        octree,
        rays,
        opts,
        out,
        stats,
        None,
    );
}

/// [`trace_rays`] on a chosen backend (falling back to [`PacketBackend::Portable`] where this
/// CPU cannot run it), adding the rays' step counts to `counters` when given (the sums of what
/// [`super::trace_counted`] adds per ray). Returns how many rays reached
/// `opts.max_iterations` (and so missed).
pub fn trace_rays_with(
    backend: PacketBackend,
    octree: &Octree,
    rays: &[Ray],
    opts: &TraceOptions,
    out: &mut [Option<Hit>],
    stats: &mut PacketStats,
    counters: Option<&mut Counters>,
) -> u64 {
    assert_eq!(
        rays.len(),
        out.len(),
        "trace_rays: rays and out differ in length"
    );
    dispatch!(
        backend,
        avx512x16,
        stream,
        counters,
        (octree, rays, opts, out, stats)
    )
}

/// Whether this CPU runs the AVX2 backend (AVX2, POPCNT and BMI1, detected at run time).
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
fn avx2_available() -> bool {
    is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("popcnt")
        && is_x86_feature_detected!("bmi1")
}

/// Whether this CPU runs the AVX-512 backend (the AVX2 features and AVX-512 F, VL, BW, DQ).
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
fn avx512_available() -> bool {
    avx2_available()
        && is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512dq")
}

#[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
fn avx2_available() -> bool {
    false
}

#[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
fn avx512_available() -> bool {
    false
}

// ---------------------------------------------------------------------------------------------
// The scalar parts: contours and far pointers (per lane, the reference code verbatim), the hit
// record.

/// What the per-lane scalar code (contours) and the hit record need of the rays, per axis.
#[derive(Clone, Copy)]
struct LaneRays<const N: usize> {
    origin: [[f32; N]; 3],
    dir: [[f32; N]; 3],
    /// The direction the kernel follows ([`super::clamp_direction`]).
    d_clamped: [[f32; N]; 3],
}

impl<const N: usize> LaneRays<N> {
    fn d_clamped(&self, l: usize) -> Vec3 {
        Vec3::new(
            self.d_clamped[0][l],
            self.d_clamped[1][l],
            self.d_clamped[2][l],
        )
    }
}

/// `words[idx]` in lanes whose mask has the top bit set and `idx < words.len()`, 0 elsewhere:
/// eight independent loads without branches (the index clamped into range, the value dropped
/// afterwards).
#[inline(always)]
fn load_lanes<const N: usize>(words: &[u32], idx: [u32; N], mask: [u32; N]) -> [u32; N] {
    let Some(last) = words.len().checked_sub(1) else {
        return [0; N];
    };
    let last = last.min(u32::MAX as usize) as u32;
    let mut r = [0u32; N];
    for l in 0..N {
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

/// The hit records of a finished packet: lanes with `iterations[l] != 0` hit.
struct LaneHits<const N: usize> {
    t: [f32; N],
    pos: [[f32; N]; 3],
    node: [u32; N],
    child: [u32; N],
    level: [u32; N],
    iterations: [u32; N],
}

impl<const N: usize> LaneHits<N> {
    fn write(&self, out: &mut [Option<Hit>]) {
        for (l, out) in out.iter_mut().enumerate().take(N) {
            *out = (self.iterations[l] != 0).then(|| Hit {
                t: self.t[l],
                pos: Vec3::new(self.pos[0][l], self.pos[1][l], self.pos[2][l]),
                node: self.node[l],
                child: self.child[l],
                level: self.level[l],
                iterations: self.iterations[l],
            });
        }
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

/// Descriptor bits for the kernel's shifts ([`descriptor`] defines them): the left shifts that
/// move a shifted child-mask word's valid bit and non-leaf (contour) bit, and word 0's far bit,
/// into the sign bit where lane masks live, and the pointer fields' shifts.
const VALID_TO_SIGN: i32 = 31 - descriptor::SHIFTED_VALID_BIT.trailing_zeros() as i32;
const MASK_TO_SIGN: i32 = 31 - descriptor::SHIFTED_MASK_BIT.trailing_zeros() as i32;
const FAR_TO_SIGN: i32 = 31 - descriptor::FAR_SHIFT as i32;
const CHILD_PTR_SHIFT: i32 = descriptor::CHILD_PTR_SHIFT as i32;
const CONTOUR_PTR_SHIFT: i32 = descriptor::CONTOUR_PTR_SHIFT as i32;

/// Stack rows: row `s` holds every lane's entry for scale `s`.
const STACK_ROWS: usize = S_MAX as usize;

/// `scale_exp2` of the deepest voxels (scale 0): a PUSH below them leaves the scalar loop.
const MIN_SCALE_EXP2: f32 = 1.0 / (1u32 << S_MAX) as f32;

/// Packets the x86 backends keep in flight in `stream`: independent traversals whose steps
/// (and descriptor gathers) the CPU overlaps; 4 measured best on the depth-10 sphere.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
const X86_IN_FLIGHT: usize = 4;

#[macro_use]
mod kernel;
mod portable;

/// x86 backends: the target-feature functions and lane types of AVX2 and AVX-512.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
#[macro_use]
mod x86;

/// AVX2 (and POPCNT, BMI1).
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx2 {
    x86_backend!("avx2,popcnt,bmi1", both, X86_IN_FLIGHT);
}

/// The same code with AVX-512 F/VL/BW/DQ enabled.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx512 {
    x86_backend!(
        "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1",
        single
    );
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx512x16;
