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

use crate::contour::Contour;
use crate::octree::{Octree, ROOT_SCALE};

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
    let mut unused = Counters::default();
    let (o, r, s) = (octree, rays, opts);
    macro_rules! run {
        ($m:ident) => {
            match (counters, opts.contours) {
                (Some(c), true) => $m::kernel::<true, true>(o, r, s, out, stats, c),
                (Some(c), false) => $m::kernel::<true, false>(o, r, s, out, stats, c),
                (None, true) => $m::kernel::<false, true>(o, r, s, out, stats, &mut unused),
                (None, false) => $m::kernel::<false, false>(o, r, s, out, stats, &mut unused),
            }
        };
    }
    match backend {
        // SAFETY: `avx512_available` found every feature `avx512::kernel` is compiled with.
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        PacketBackend::Avx512 if avx512_available() => unsafe { run!(avx512) },
        // SAFETY: `avx2_available` found every feature `avx2::kernel` is compiled with.
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        PacketBackend::Avx2 if avx2_available() => unsafe { run!(avx2) },
        _ => run!(portable),
    }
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
    let mut unused = Counters::default();
    let (o, r, s) = (octree, rays, opts);
    macro_rules! run {
        ($m:ident) => {
            match (counters, opts.contours) {
                (Some(c), true) => $m::stream::<true, true>(o, r, s, out, stats, c),
                (Some(c), false) => $m::stream::<true, false>(o, r, s, out, stats, c),
                (None, true) => $m::stream::<false, true>(o, r, s, out, stats, &mut unused),
                (None, false) => $m::stream::<false, false>(o, r, s, out, stats, &mut unused),
            }
        };
    }
    match backend {
        // SAFETY: `avx512_available` found every feature `avx512x16::stream` is compiled
        // with.
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        PacketBackend::Avx512 if avx512_available() => unsafe { run!(avx512x16) },
        // SAFETY: `avx2_available` found every feature `avx2::stream` is compiled with.
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        PacketBackend::Avx2 if avx2_available() => unsafe { run!(avx2) },
        _ => run!(portable),
    }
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

/// Stack rows: row `s` holds every lane's entry for scale `s`.
const STACK_ROWS: usize = S_MAX as usize;

/// `scale_exp2` of the deepest voxels (scale 0): a PUSH below them leaves the scalar loop.
const MIN_SCALE_EXP2: f32 = 1.0 / (1u32 << S_MAX) as f32;

/// Packets the x86 backends keep in flight in `stream`: independent traversals whose steps
/// (and descriptor gathers) the CPU overlaps; 4 measured best on the depth-10 sphere.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
const X86_IN_FLIGHT: usize = 4;

// ---------------------------------------------------------------------------------------------
// The kernel, written once over lane vector types `F` (8 × f32) and `U` (8 × u32; masks live
// in the sign bit) and expanded per backend with that backend's function attributes.

macro_rules! packet_kernel {
    // `single`: the one-packet `kernel`; `stream, N`: the streaming `stream` with N packets in
    // flight; `both, N`: both; `kernel` and `types` are their parts.
    (both, $in_flight:expr $(, #[$attr:meta])*) => {
        packet_kernel!(stream, $in_flight $(, #[$attr])*);
        packet_kernel!(kernel $(, #[$attr])*);
    };
    (single $(, #[$attr:meta])*) => {
        packet_kernel!(types $(, #[$attr])*);
        packet_kernel!(kernel $(, #[$attr])*);
    };
    (kernel $(, #[$attr:meta])*) => {
        /// One packet; `COUNT = false` compiles every counter update away, `CONTOURS` is
        /// `opts.contours`.
        $(#[$attr])*
        pub(super) fn kernel<const COUNT: bool, const CONTOURS: bool>(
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
            let words = &octree.words[..];
            let (mut steps, mut lane_steps) = (0u64, 0u64);
            let (mut p, lane_rays) = packet_new!(root, rays, words);
            let mut stack = Stack::new();
            while packet_step!(
                p, &mut stack, &lane_rays, words, opts, counters, COUNT, CONTOURS, steps,
                lane_steps
            ) {}
            stats.steps += steps;
            stats.active_lane_steps += lane_steps;
            stats.lane_slots += steps * LANES as u64;
            Packet::finish(p.end(), &lane_rays, out);
            std::array::from_fn(|l| p.capped >> l & 1 != 0)
        }
    };
    (stream, $in_flight:expr $(, #[$attr:meta])*) => {
        packet_kernel!(types $(, #[$attr])*);

        /// Packets kept in flight by `stream`.
        const IN_FLIGHT: usize = $in_flight;

        impl Stack {
            /// Every entry zero, as in a new stack (and the scalar kernel's).
            $(#[$attr])*
            #[inline]
            fn clear(&mut self) {
                for r in 0..STACK_ROWS {
                    self.parent[r] = U::splat(0);
                    self.t_max[r] = F::splat(0.0);
                }
            }
        }

        /// `rays` in packets of `LANES` with `IN_FLIGHT` packets interleaved step by step;
        /// a slot that finishes takes the next rays (persistent threads, in miniature).
        $(#[$attr])*
        pub(super) fn stream<const COUNT: bool, const CONTOURS: bool>(
            octree: &Octree,
            rays: &[Ray],
            opts: &TraceOptions,
            out: &mut [Option<Hit>],
            stats: &mut PacketStats,
            counters: &mut Counters,
        ) -> u64 {
            let Some(root) = octree.root else {
                out.fill(None);
                return 0;
            };
            let words = &octree.words[..];
            let (mut steps, mut lane_steps) = (0u64, 0u64);
            let mut capped = 0u64;
            // A non-finite origin makes a lane idle from the start.
            let idle = Ray::new(Vec3::NAN, Vec3::ONE);
            let chunk = |first: usize| -> [Ray; LANES] {
                std::array::from_fn(|i| rays.get(first.saturating_add(i)).copied().unwrap_or(idle))
            };
            let mut next = 0usize;
            let mut first = [usize::MAX; IN_FLIGHT];
            let mut slots: [(Packet, LaneRays<LANES>); IN_FLIGHT] = std::array::from_fn(|s| {
                if next < rays.len() {
                    first[s] = next;
                    next += LANES;
                }
                packet_new!(root, &chunk(first[s]), words)
            });
            let mut stacks: [Stack; IN_FLIGHT] = std::array::from_fn(|_| Stack::new());
            loop {
                let mut running = false;
                for s in 0..IN_FLIGHT {
                    let (p, lane_rays) = &mut slots[s];
                    if packet_step!(
                        *p, &mut stacks[s], lane_rays, words, opts, counters, COUNT, CONTOURS,
                        steps, lane_steps
                    ) {
                        running = true;
                        continue;
                    }
                    if first[s] == usize::MAX {
                        continue;
                    }
                    let f = first[s];
                    capped += u64::from(p.capped.count_ones());
                    let mut hits = [None; LANES];
                    Packet::finish(p.end(), lane_rays, &mut hits);
                    let n = LANES.min(rays.len() - f);
                    out[f..f + n].copy_from_slice(&hits[..n]);
                    first[s] = usize::MAX;
                    if next < rays.len() {
                        first[s] = next;
                        next += LANES;
                        slots[s] = packet_new!(root, &chunk(next - LANES), words);
                        stacks[s].clear();
                        running = true;
                    }
                }
                if !running {
                    break;
                }
            }
            stats.steps += steps;
            stats.active_lane_steps += lane_steps;
            stats.lane_slots += steps * LANES as u64;
            capped
        }
    };
    (types $(, #[$attr:meta])*) => {
        /// One packet in flight: per-ray constants and the traversal state of its lanes (their
        /// stack is a [`Stack`]).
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
            /// Word 0 of each running lane's parent descriptor, fetched during the previous
            /// step (0 for stopped lanes).
            desc0: U,
            /// Word 1 (contour mask and pointer), fetched with word 0 when `CONTOURS`.
            desc1: U,
            /// Iterations of lanes that hit (0 for the others; a hit takes at least one).
            iterations: U,
            capped: u32,
            step: u32,
            /// Whether any lane has a footprint (else the LOD test never stops a lane).
            lod: bool,
        }

        /// A packet's stack by rows: row `s` holds every lane's entry for scale `s`. Kept
        /// apart from [`Packet`] so that a slot taking new rays clears it in place.
        struct Stack {
            parent: [U; STACK_ROWS],
            t_max: [F; STACK_ROWS],
        }

        impl Stack {
            $(#[$attr])*
            #[inline]
            fn new() -> Stack {
                Stack {
                    parent: [U::splat(0); STACK_ROWS],
                    t_max: [F::splat(0.0); STACK_ROWS],
                }
            }

        }

        /// What the hit records need of a finished packet.
        #[derive(Clone, Copy)]
        struct PacketEnd {
            pos: [F; 3],
            scale_exp2: F,
            t_min: F,
            octant: U,
            parent: U,
            idx: U,
            iterations: U,
        }

        impl Packet {
            /// The results of a finished packet (what the scalar kernel returns per lane):
            /// the lower corner un-mirrored, `origin + t·dir` clamped into the voxel.
            $(#[$attr])*
            #[inline]
            fn finish(end: PacketEnd, rays: &LaneRays<LANES>, out: &mut [Option<Hit>]) {
                let size = end.scale_exp2;
                let t = end.t_min;
                let lo_corner = axes!(|k| {
                    let mirrored = end.octant.and(U::splat(1 << k)).eq(U::splat(0));
                    let p = end.pos[k];
                    F::select(mirrored, F::splat(3.0).sub(p).sub(size), p)
                });
                let pos = axes!(|k| {
                    let p = F::from_array(rays.origin[k])
                        .add(t.mul(F::from_array(rays.dir[k])));
                    let lo = lo_corner[k].add(F::splat(DIR_EPSILON));
                    let hi = lo_corner[k].add(size.sub(F::splat(DIR_EPSILON)));
                    p.max(lo).min(hi).to_array()
                });
                let scale = size.bits().shr::<23>().sub(U::splat(127 - S_MAX));
                LaneHits {
                    t: t.to_array(),
                    pos,
                    node: end.parent.to_array(),
                    child: end.idx.xor(end.octant).xor(U::splat(7)).to_array(),
                    level: U::splat(S_MAX).sub(scale).to_array(),
                    iterations: end.iterations.to_array(),
                }
                .write(out);
            }

            fn end(&self) -> PacketEnd {
                PacketEnd {
                    pos: self.pos,
                    scale_exp2: self.scale_exp2,
                    t_min: self.t_min,
                    octant: self.octant,
                    parent: self.parent,
                    idx: self.idx,
                    iterations: self.iterations,
                }
            }
        }
    };
}

/// The scalar kernel's setup in every lane of a packet for the rays `$rays`: the same
/// operations on the same values (minima and maxima here see neither NaN nor −0.0 where the
/// result matters). Lanes the setup rejects (non-finite input, empty span) are idle. Gives
/// `(Packet, LaneRays)`; a macro so that the state is built in place, in registers.
macro_rules! packet_new {
    ($root:expr, $rays:expr, $words:expr) => {{
        let root: u32 = $root;
        let rays: &[Ray; LANES] = $rays;
        let words: &[u32] = $words;
        let mut o = [[0.0f32; LANES]; 3];
        let mut d = [[0.0f32; LANES]; 3];
        let mut size = [[0.0f32; LANES]; 3];
        for (l, r) in rays.iter().enumerate() {
            for k in 0..3 {
                o[k][l] = r.origin[k];
                d[k][l] = r.dir[k];
            }
            size[0][l] = r.origin_size;
            size[1][l] = r.dir_size;
            size[2][l] = r.t_max;
        }
        let ov = axes!(|k| F::from_array(o[k]));
        let dv = axes!(|k| F::from_array(d[k]));
        let ray_t_max = F::from_array(size[2]);
        let exponent = U::splat(0x7f80_0000);
        let sign = U::splat(0x8000_0000);
        let non_finite = |x: F| x.bits().and(exponent).eq(exponent);
        // Finite origin and direction, t_max not NaN.
        let mut ok = ray_t_max.eq(ray_t_max);
        for k in 0..3 {
            ok = ok.and_not(non_finite(ov[k])).and_not(non_finite(dv[k]));
        }
        // clamp_direction: |d| < 2^-23 becomes ±2^-23, sign kept.
        let dc = axes!(|k| {
            let abs = dv[k].bits().and_not(sign).as_f32();
            let eps = dv[k]
                .bits()
                .and(sign)
                .or(F::splat(DIR_EPSILON).bits())
                .as_f32();
            F::select(abs.lt(F::splat(DIR_EPSILON)), eps, dv[k])
        });
        // coef = 1/−|d|, bias = coef·o; an axis with d > 0 is mirrored.
        let coef = axes!(|k| F::splat(1.0).div(dc[k].bits().or(sign).as_f32()));
        let positive = axes!(|k| dc[k].gt(F::splat(0.0)));
        let bias = axes!(|k| {
            let b = coef[k].mul(ov[k]);
            F::select(positive[k], F::splat(3.0).mul(coef[k]).sub(b), b)
        });
        let octant = U::splat(7).xor(
            positive[0]
                .and(U::splat(1))
                .or(positive[1].and(U::splat(2)))
                .or(positive[2].and(U::splat(4))),
        );
        for k in 0..3 {
            ok = ok.and_not(non_finite(bias[k]));
        }
        // The root span. Its t values are never −0.0 (`2·coef`, `coef` are nonzero).
        let t2 = axes!(|k| F::splat(2.0).mul(coef[k]).sub(bias[k]));
        let t1 = axes!(|k| coef[k].sub(bias[k]));
        let t_root_min = t2[0].max(t2[1].max(t2[2]));
        let t_root_max = t1[0].min(t1[1].min(t1[2]));
        let t_min = t_root_min.max(F::splat(0.0));
        // Only the sign of a zero may differ from `f32::min` here, and t_max is only
        // ever compared.
        let t_max = t_root_max.min(ray_t_max);
        ok = ok.and(t_min.le(t_max));
        let mid = axes!(|k| F::splat(1.5).mul(coef[k]).sub(bias[k]).gt(t_min));
        let idx = mid[0]
            .and(U::splat(1))
            .or(mid[1].and(U::splat(2)))
            .or(mid[2].and(U::splat(4)));
        let packet = Packet {
            coef,
            bias,
            octant,
            dir_size: F::from_array(size[1]),
            origin_size: F::from_array(size[0]),
            pos: axes!(|k| F::select(mid[k], F::splat(1.5), F::splat(1.0))),
            t_min,
            t_max,
            h: t_root_max,
            scale_exp2: F::splat(0.5),
            parent: U::splat(root),
            idx,
            act: ok,
            iterations: U::splat(0),
            desc0: U::gather(words, U::splat(root), ok),
            desc1: U::gather(words, U::splat(root.wrapping_add(1)), ok),
            capped: 0,
            step: 0,
            lod: size[0].iter().chain(&size[1]).any(|&x| x != 0.0),
        };
        let lane_rays = LaneRays {
            origin: o,
            dir: d,
            d_clamped: axes!(|k| dc[k].to_array()),
        };
        (packet, lane_rays)
    }};
}

/// The slab interval of each child in `$lanes` along its ray: [`Contour::ray_interval_world`]
/// in vector form, the same f32 operations in the same order (the voxel centre relative to the
/// origin as the scalar kernel's `voxel_center_from_origin`, the fields decoded by masking and sign extension).
/// Lanes whose `num`, `hw` or `den` is not finite (inputs beyond about 1e36) take the scalar
/// function, whose f64 fallback they need. Gives `(t_enter, t_exit)`.
macro_rules! contour_interval {
    ($value:expr, $lanes:expr, $pos:expr, $size:expr, $half:expr, $octant:expr, $rays:expr) => {{
        let value: U = $value;
        let lanes: U = $lanes;
        let pos: [F; 3] = $pos;
        let (size, half, octant): (F, F, U) = ($size, $half, $octant);
        let rays: &LaneRays<LANES> = $rays;
        let w = axes!(|k| {
            let mirrored = octant.and(U::splat(1 << k)).eq(U::splat(0));
            let lower = F::select(mirrored, F::splat(3.0).sub(pos[k]).sub(size), pos[k]);
            lower.sub(F::from_array(rays.origin[k])).add(half)
        });
        let n = [
            value.shl::<14>().sra::<26>().i32_to_f32(),
            value.shl::<20>().sra::<26>().i32_to_f32(),
            value.shl::<26>().sra::<26>().i32_to_f32(),
        ];
        let centre = F::splat(0.75).mul(value.shl::<7>().sra::<25>().i32_to_f32());
        let thickness = F::splat(0.375).mul(value.shr::<25>().i32_to_f32());
        let d = axes!(|k| F::from_array(rays.d_clamped[k]));
        let num = n[0]
            .mul(w[0])
            .add(n[1].mul(w[1]))
            .add(n[2].mul(w[2]))
            .add(centre.mul(size));
        let hw = thickness.mul(size);
        let den = n[0].mul(d[0]).add(n[1].mul(d[1])).add(n[2].mul(d[2]));
        let a = num.sub(hw).div(den);
        let b = num.add(hw).div(den);
        let rising = den.gt(F::splat(0.0));
        let sign = U::splat(0x8000_0000);
        let inside = num.bits().and_not(sign).as_f32().le(hw);
        let flat = den.eq(F::splat(0.0));
        let (inf, neg_inf) = (F::splat(f32::INFINITY), F::splat(f32::NEG_INFINITY));
        let t_enter = F::select(
            flat,
            F::select(inside, neg_inf, inf),
            F::select(rising, a, b),
        );
        let t_exit = F::select(
            flat,
            F::select(inside, inf, neg_inf),
            F::select(rising, b, a),
        );
        let exponent = U::splat(0x7f80_0000);
        let non_finite = |x: F| x.bits().and(exponent).eq(exponent);
        let bad = lanes
            .and(non_finite(num).or(non_finite(hw)).or(non_finite(den)))
            .bitmask();
        if bad == 0 {
            (t_enter, t_exit)
        } else {
            let (mut te, mut tx) = (t_enter.to_array(), t_exit.to_array());
            let (value, size) = (value.to_array(), size.to_array());
            let w = axes!(|k| w[k].to_array());
            for_lanes(bad, |l| {
                let centre = Vec3::new(w[0][l], w[1][l], w[2][l]);
                (te[l], tx[l]) = Contour(value[l]).ray_interval_world(
                    centre,
                    size[l],
                    Vec3::ZERO,
                    rays.d_clamped(l),
                );
            });
            (F::from_array(te), F::from_array(tx))
        }
    }};
}

/// One loop iteration of the scalar kernel in every active lane of the packet `$p`; false
/// (doing nothing) once no lane is active. Lanes reaching the iteration cap retire here.
/// A macro rather than a method so that it is inlined into each loop with the backend's
/// target features.
macro_rules! packet_step {
    ($p:expr, $stack:expr, $rays:expr, $words:expr, $opts:expr, $counters:expr, $count:expr,
     $contours:expr, $steps:ident, $lane_steps:ident) => {{
        let p = &mut $p;
        let stack: &mut Stack = $stack;
        let lane_rays: &LaneRays<LANES> = $rays;
        let words: &[u32] = $words;
        let counters: &mut Counters = $counters;
        let act = p.act;
        let active = act.bitmask();
        if active == 0 {
            false
        } else if p.step >= $opts.max_iterations {
            p.capped = active;
            p.act = U::splat(0);
            false
        } else {
            p.step += 1;
            let n_active = active.count_ones();
            $steps += 1;
            $lane_steps += n_active as u64;
            if $count {
                counters.iterations += n_active;
            }
            let (coef, bias, octant) = (p.coef, p.bias, p.octant);
            let (pos, t_max, h, scale_exp2) = (p.pos, p.t_max, p.h, p.scale_exp2);
            let (parent, idx) = (p.parent, p.idx);
            let mut t_min = p.t_min;

            // The parent's descriptor.
            let desc0 = p.desc0;

            // The child's exit corner.
            let tc = axes!(|k| pos[k].mul(coef[k]).sub(bias[k]));
            let tc_max = tc[0].min(tc[1].min(tc[2]));

            // Shifting the child masks left by 16 (24) puts the child's valid (non-leaf) bit
            // into the sign bit, where masks live.
            let child_shift = idx.xor(octant);
            let child_masks = desc0.shl_var(child_shift);
            // (Idle lanes have desc0 = 0, hence no valid child.)
            let valid = child_masks.shl::<16>().and(t_min.le(t_max));
            // LOD: with both sizes zero, the footprint `tc_max·0 + 0` is never ≥ scale_exp2.
            let lod = if p.lod {
                valid.and(tc_max.mul(p.dir_size).add(p.origin_size).ge(scale_exp2))
            } else {
                U::splat(0)
            };
            let isect = valid.and_not(lod);
            let nonleaf = child_masks.shl::<24>();

            // The child pointer (through the far slot where the far bit is set: `ofs =
            // words[parent + 2·ofs]`, as the scalar kernel) and the child's descriptor, fetched
            // now for every lane that may PUSH, so that these gathers overlap the contour test.
            let may_push = isect.and(nonleaf);
            let mut ofs = desc0.shr::<17>();
            let far = may_push.and(desc0.shl::<15>());
            if far.bitmask() != 0 {
                let slot = parent.add(ofs.shl::<1>());
                ofs = U::select(far, U::gather(words, slot, far), ofs);
            }
            let child_parent = parent.add(ofs.add(child_masks.popcount7()).shl::<1>());
            let child_desc0 = U::gather(words, child_parent, may_push);
            let child_desc1 = if $contours {
                U::gather(words, child_parent.add(U::splat(1)), may_push)
            } else {
                U::splat(0)
            };

            // INTERSECT
            let mut tv_max = t_max.min(tc_max);
            let half = scale_exp2.mul(F::splat(0.5));
            if $contours {
                let desc1 = p.desc1;
                let contour_mask = desc1.shl_var(child_shift);
                let with_contour = isect.and(contour_mask.shl::<24>());
                if with_contour.bitmask() != 0 {
                    let addr = parent.add(desc1.shr::<8>()).add(contour_mask.popcount7());
                    let value = U::gather(words, addr, with_contour);
                    let (t_enter, t_exit) = contour_interval!(
                        value,
                        with_contour,
                        pos,
                        scale_exp2,
                        half,
                        octant,
                        lane_rays
                    );
                    // The scalar kernel's `if t_enter > t_min` and `if t_exit < tv_max`.
                    t_min = F::select(with_contour, t_enter.max(t_min), t_min);
                    tv_max = F::select(with_contour, t_exit.min(tv_max), tv_max);
                }
            }
            let ok = isect.and(t_min.le(tv_max));
            let hit_now = lod.or(ok.and_not(nonleaf));
            let push = ok.and(nonleaf);
            let advance = act.and_not(hit_now.or(push));

            // PUSH
            let store = push.and(tc_max.lt(h));
            if $count {
                counters.intersect += isect.bitmask().count_ones();
                counters.push += push.bitmask().count_ones();
                counters.stores += store.bitmask().count_ones();
                counters.advance += advance.bitmask().count_ones();
            }
            // Scatter into the stack by rows: one read-modify-write per distinct scale among
            // the storing lanes, the first without a branch (a no-op when no lane stores).
            {
                let scale = scale_exp2.bits().shr::<23>().sub(U::splat(127 - S_MAX));
                let scales = scale.to_array();
                let mut pending = store.bitmask();
                loop {
                    let first = (pending | 1 << LANES).trailing_zeros() as usize;
                    let s = scales[first & (LANES - 1)];
                    let m = store.and(scale.eq(U::splat(s)));
                    if let (Some(rp), Some(rt)) = (
                        stack.parent.get_mut(s as usize),
                        stack.t_max.get_mut(s as usize),
                    ) {
                        // Opaque old rows: a blend of a row into itself would become a
                        // masked store, which later row loads cannot forward from.
                        let (old_p, old_t) = std::hint::black_box((*rp, *rt));
                        *rp = U::select(m, parent, old_p);
                        *rt = F::select(m, t_max, old_t);
                    }
                    pending &= !m.bitmask();
                    if pending == 0 {
                        break;
                    }
                }
            }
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

            // POP: the highest bit in which a stepped coordinate changed. pos is a multiple of
            // scale_exp2, so `(pos − s) + s` (the scalar's "after + s") is `pos` exactly, and
            // unstepped axes contribute nothing. The bit is the exponent of the conversion to
            // f32 (exact below 2^24; at or above, the ray left the root either way, as it does
            // for no differing bit).
            let differing = axes!(|k| adv_pos[k].bits().xor(pos[k].bits()));
            let differing = differing[0].or(differing[1]).or(differing[2]);
            let pop_scale = differing.i32_to_f32().bits().shr::<23>().sub(U::splat(127));
            let leave = pop.and_not(pop_scale.min_u(U::splat(S_MAX - 1)).eq(pop_scale));
            let pop_in = pop.and_not(leave);
            if $count {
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
                    if let (Some(rp), Some(rt)) =
                        (stack.parent.get(s as usize), stack.t_max.get(s as usize))
                    {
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
            p.pos = axes!(|k| F::select(
                advance,
                F::select(pop_in, pop_pos[k], adv_pos[k]),
                F::select(push, push_pos[k], pos[k]),
            ));
            p.idx = U::select(
                advance,
                U::select(pop_in, pop_idx, adv_idx),
                U::select(push, push_idx, idx),
            );
            p.t_min = F::select(advance, tc_max, t_min);
            p.t_max = F::select(push, tv_max, F::select(pop_in, pop_t_max, t_max));
            p.h = F::select(push, tc_max, F::select(pop_in, F::splat(0.0), h));
            p.scale_exp2 = F::select(push, half, F::select(pop_in, pop_exp2, scale_exp2));
            p.parent = U::select(push, child_parent, U::select(pop_in, pop_parent, parent));
            // A PUSH below the deepest level ends the scalar loop (the scale wraps): a miss.
            let underflow = push.and(scale_exp2.eq(F::splat(MIN_SCALE_EXP2)));
            p.iterations = U::select(hit_now, U::splat(p.step), p.iterations);
            p.act = act.and_not(hit_now.or(leave).or(underflow));
            // The new parents' descriptors: the child's for PUSH lanes (gathered above), the
            // ancestor's for POP lanes, this step's where the parent stays; 0 for lanes that
            // stopped (so that they find no valid child).
            let mut desc0 = U::select(push, child_desc0, desc0);
            let mut desc1 = U::select(push, child_desc1, p.desc1);
            if pop_in.bitmask() != 0 {
                desc0 = U::select(pop_in, U::gather(words, pop_parent, pop_in), desc0);
                if $contours {
                    let at = pop_parent.add(U::splat(1));
                    desc1 = U::select(pop_in, U::gather(words, at, pop_in), desc1);
                }
            }
            p.desc0 = U::select(p.act, desc0, U::splat(0));
            p.desc1 = U::select(p.act, desc1, U::splat(0));
            true
        }
    }};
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
        #[inline(always)]
        fn div(self, b: F) -> F {
            lanes!(F, 0.0, |i| self.0[i] / b.0[i])
        }
        /// `a < b ? a : b` (`minps`); `f32::min` but for NaN and the sign of a zero result.
        #[inline(always)]
        fn min(self, b: F) -> F {
            lanes!(F, 0.0, |i| if self.0[i] < b.0[i] {
                self.0[i]
            } else {
                b.0[i]
            })
        }
        /// `a > b ? a : b` (`maxps`); `f32::max` but for NaN and the sign of a zero result.
        #[inline(always)]
        fn max(self, b: F) -> F {
            lanes!(F, 0.0, |i| if self.0[i] > b.0[i] {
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
        /// Arithmetic (sign-extending) shift right.
        #[inline(always)]
        fn sra<const S: i32>(self) -> U {
            lanes!(U, 0, |i| ((self.0[i] as i32) >> S) as u32)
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

    // Without vector registers to spare, interleaving packets only adds spills.
    packet_kernel!(both, 1);
}

// ---------------------------------------------------------------------------------------------
// x86 backends: one 256-bit register per lane vector, the same code compiled for AVX2 and for
// AVX-512 (VL: 32 vector registers, mask registers). Every function of a backend is compiled
// with the features its `*_available` detects and is only reachable through its `kernel` and
// `stream`, which the dispatch calls after that detection; value intrinsics are safe in such
// functions, so `unsafe` is only needed for the gathers (raw pointers). No FMA: products and
// sums must round separately, as in the scalar kernel.

/// Functions with the backend's target features.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
macro_rules! x86_fns {
    ($feat:literal; $(
        $(#[$m:meta])*
        fn $name:ident $(<const $c:ident: $ct:ty>)? ($($args:tt)*) -> $ret:ty $body:block
    )*) => {
        $(
            $(#[$m])*
            #[target_feature(enable = $feat)]
            #[inline]
            fn $name $(<const $c: $ct>)? ($($args)*) -> $ret $body
        )*
    };
}

#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
macro_rules! x86_backend {
    ($feat:literal, $($kind:tt)*) => {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::*;

    #[derive(Clone, Copy)]
    struct F(__m256);

    #[derive(Clone, Copy)]
    struct U(__m256i);

    impl F {
        x86_fns! {
            $feat;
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
            fn div(self, b: F) -> F {
                F(_mm256_div_ps(self.0, b.0))
            }
            /// `a < b ? a : b`, as the portable backend.
            fn min(self, b: F) -> F {
                F(_mm256_min_ps(self.0, b.0))
            }
            /// `a > b ? a : b`, as the portable backend.
            fn max(self, b: F) -> F {
                F(_mm256_max_ps(self.0, b.0))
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
        x86_fns! {
            $feat;
            fn splat(v: u32) -> U {
                U(_mm256_set1_epi32(v as i32))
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
            fn sra<const S: i32>(self) -> U {
                U(_mm256_srai_epi32::<S>(self.0))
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

    packet_kernel!($($kind)*, #[target_feature(enable = $feat)]);
    };
}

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

/// The streaming kernel in 16 lanes of one 512-bit register (AVX-512 F/VL/BW/DQ): the same
/// code as the 8-lane backends with twice the rays per instruction. Lane masks stay in the sign
/// bit of each lane, as everywhere; comparisons and blends go through mask registers.
#[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
mod avx512x16 {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::*;

    /// Rays per packet here (shadows the 8 of the other backends).
    const LANES: usize = 16;

    #[derive(Clone, Copy)]
    struct F(__m512);

    #[derive(Clone, Copy)]
    struct U(__m512i);

    impl F {
        x86_fns! {
            "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1";
            fn splat(v: f32) -> F {
                F(_mm512_set1_ps(v))
            }
            fn from_array(a: [f32; LANES]) -> F {
                let lo: [f32; 8] = a[..8].try_into().unwrap_or([0.0; 8]);
                let hi: [f32; 8] = a[8..].try_into().unwrap_or([0.0; 8]);
                let (lo, hi): (__m256, __m256) = (bytemuck::cast(lo), bytemuck::cast(hi));
                F(_mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi))
            }
            fn to_array(self) -> [f32; LANES] {
                let lo: [f32; 8] = bytemuck::cast(_mm512_extractf32x8_ps::<0>(self.0));
                let hi: [f32; 8] = bytemuck::cast(_mm512_extractf32x8_ps::<1>(self.0));
                std::array::from_fn(|i| if i < 8 { lo[i] } else { hi[i - 8] })
            }
            fn add(self, b: F) -> F {
                F(_mm512_add_ps(self.0, b.0))
            }
            fn sub(self, b: F) -> F {
                F(_mm512_sub_ps(self.0, b.0))
            }
            fn mul(self, b: F) -> F {
                F(_mm512_mul_ps(self.0, b.0))
            }
            fn div(self, b: F) -> F {
                F(_mm512_div_ps(self.0, b.0))
            }
            /// `a < b ? a : b` (`vminps` returns its second operand for equal or NaN inputs).
            fn min(self, b: F) -> F {
                F(_mm512_min_ps(self.0, b.0))
            }
            /// `a > b ? a : b`.
            fn max(self, b: F) -> F {
                F(_mm512_max_ps(self.0, b.0))
            }
            fn lt(self, b: F) -> U {
                U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(self.0, b.0)))
            }
            fn le(self, b: F) -> U {
                U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_LE_OQ>(self.0, b.0)))
            }
            fn gt(self, b: F) -> U {
                U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(self.0, b.0)))
            }
            fn ge(self, b: F) -> U {
                U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(self.0, b.0)))
            }
            fn eq(self, b: F) -> U {
                U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_EQ_OQ>(self.0, b.0)))
            }
            fn bits(self) -> U {
                U(_mm512_castps_si512(self.0))
            }
            fn and_mask(self, m: U) -> F {
                F(_mm512_and_ps(self.0, _mm512_castsi512_ps(m.0)))
            }
            fn select(m: U, a: F, b: F) -> F {
                F(_mm512_mask_blend_ps(_mm512_movepi32_mask(m.0), b.0, a.0))
            }
        }
    }

    impl U {
        x86_fns! {
            "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1";
            fn splat(v: u32) -> U {
                U(_mm512_set1_epi32(v as i32))
            }
            fn from_array(a: [u32; LANES]) -> U {
                let lo: [u32; 8] = a[..8].try_into().unwrap_or([0; 8]);
                let hi: [u32; 8] = a[8..].try_into().unwrap_or([0; 8]);
                let (lo, hi): (__m256i, __m256i) = (bytemuck::cast(lo), bytemuck::cast(hi));
                U(_mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo), hi))
            }
            fn to_array(self) -> [u32; LANES] {
                let lo: [u32; 8] = bytemuck::cast(_mm512_extracti64x4_epi64::<0>(self.0));
                let hi: [u32; 8] = bytemuck::cast(_mm512_extracti64x4_epi64::<1>(self.0));
                std::array::from_fn(|i| if i < 8 { lo[i] } else { hi[i - 8] })
            }
            fn as_f32(self) -> F {
                F(_mm512_castsi512_ps(self.0))
            }
            fn i32_to_f32(self) -> F {
                F(_mm512_cvtepi32_ps(self.0))
            }
            fn add(self, b: U) -> U {
                U(_mm512_add_epi32(self.0, b.0))
            }
            fn sub(self, b: U) -> U {
                U(_mm512_sub_epi32(self.0, b.0))
            }
            fn and(self, b: U) -> U {
                U(_mm512_and_si512(self.0, b.0))
            }
            fn or(self, b: U) -> U {
                U(_mm512_or_si512(self.0, b.0))
            }
            fn xor(self, b: U) -> U {
                U(_mm512_xor_si512(self.0, b.0))
            }
            fn and_not(self, b: U) -> U {
                U(_mm512_andnot_si512(b.0, self.0))
            }
            fn shl<const S: i32>(self) -> U {
                U(_mm512_sll_epi32(self.0, _mm_cvtsi32_si128(S)))
            }
            fn shr<const S: i32>(self) -> U {
                U(_mm512_srl_epi32(self.0, _mm_cvtsi32_si128(S)))
            }
            fn sra<const S: i32>(self) -> U {
                U(_mm512_sra_epi32(self.0, _mm_cvtsi32_si128(S)))
            }
            /// `vpsllvd`: 0 for counts of 32 or more, as the portable backend.
            fn shl_var(self, s: U) -> U {
                U(_mm512_sllv_epi32(self.0, s.0))
            }
            fn shr_var(self, s: U) -> U {
                U(_mm512_srlv_epi32(self.0, s.0))
            }
            fn eq(self, b: U) -> U {
                U(_mm512_movm_epi32(_mm512_cmpeq_epi32_mask(self.0, b.0)))
            }
            fn min_u(self, b: U) -> U {
                U(_mm512_min_epu32(self.0, b.0))
            }
            fn select(m: U, a: U, b: U) -> U {
                U(_mm512_mask_blend_epi32(_mm512_movepi32_mask(m.0), b.0, a.0))
            }
            fn bitmask(self) -> u32 {
                u32::from(_mm512_movepi32_mask(self.0))
            }
            /// Two nibble lookups (bits 0..3 and 4..6); the other bytes are zero and look up 0.
            fn popcount7(self) -> U {
                let lut = _mm512_broadcast_i32x4(_mm_setr_epi8(
                    0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
                ));
                let lo = _mm512_and_si512(self.0, _mm512_set1_epi32(0x0f));
                let hi = _mm512_and_si512(
                    _mm512_srl_epi32(self.0, _mm_cvtsi32_si128(4)),
                    _mm512_set1_epi32(0x07),
                );
                U(_mm512_add_epi32(
                    _mm512_shuffle_epi8(lut, lo),
                    _mm512_shuffle_epi8(lut, hi),
                ))
            }
            /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
            fn gather(words: &[u32], idx: U, mask: U) -> U {
                let Some(last) = words.len().checked_sub(1) else {
                    return U::splat(0);
                };
                if last > i32::MAX as usize {
                    // Offsets would not fit the gather's signed 32-bit indices.
                    return U::from_array(load_lanes(words, idx.to_array(), mask.to_array()));
                }
                let in_range = idx.min_u(U::splat(last as u32)).eq(idx);
                let k = mask.and(in_range).bitmask() as __mmask16;
                // SAFETY: AVX-512 F is enabled (see the x86 backends' comment). Only lanes
                // whose bit of `k` is set are read, and each of those has
                // `idx <= words.len() - 1 <= i32::MAX`, so the sign-extended offset `4·idx`
                // addresses an element of `words`.
                U(unsafe {
                    _mm512_mask_i32gather_epi32::<4>(
                        _mm512_setzero_si512(),
                        k,
                        idx.0,
                        words.as_ptr() as *const i32,
                    )
                })
            }
        }
    }

    packet_kernel!(
        stream,
        X86_IN_FLIGHT,
        #[target_feature(enable = "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1")]
    );
}
