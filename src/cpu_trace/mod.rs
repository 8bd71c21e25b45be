//! CPU ray casters over the laid-out [`Octree`](crate::octree::Octree) words.
//!
//! [`trace`] is the scalar reference: the traversal kernel of Laine & Karras (2010) as the public
//! ESVO source implements it (`cuda/Raycast.inl`), one ray at a time, reading the same dwords a
//! GPU ray caster reads. Faster CPU variants and the GPU kernel are checked against it.
//!
//! [`trace_packet`] ([`packet`]) traces 8 rays at once as a SIMT packet (AVX2 or AVX-512 where
//! the CPU has them), [`trace_rays`] any number of rays with several packets in flight (16-ray
//! packets with AVX-512); their
//! results are identical to [`trace`] ray for ray.
//!
//! # Conventions
//!
//! - Everything is in octree space: the root voxel is `[1, 2]^3`, a voxel at level `L` has size
//!   `2^-L` and the deepest level is 23 (one f32 ulp in `[1, 2)`).
//! - A [`Ray`] is the segment `origin + t·dir`, `t ∈ [max(t_min, 0), t_max]`. The reference
//!   kernel fixes `t_max = 1` (near plane to far plane); [`Ray::new`] uses `t_min = 0`,
//!   `t_max = ∞`. A ray started at `t_min > 0` (the beam pass's start distance) follows the
//!   same line with the same origin, so every t value it computes has the bits of the ray
//!   started at 0: where the hit of the ray from 0 lies at or after `t_min`, the ray from
//!   `t_min` returns it bit for bit (`t`, `pos` and voxel; only the iterations differ).
//! - Direction components smaller than [`DIR_EPSILON`] in magnitude are replaced by
//!   `±DIR_EPSILON`, keeping the sign (so `+0.0` and `-0.0` pick opposite sides of a plane the
//!   origin lies on); [`clamp_direction`] gives the direction the kernel actually follows.
//! - Level of detail: the ray's footprint at `t` is `origin_size + t·dir_size`; the traversal
//!   stops at the first voxel no larger than the footprint at its exit (both 0: never).
//! - A ray that runs past [`TraceOptions::max_iterations`] is a miss; [`trace_counted`] says so.
//! - The octree must have passed [`validate`](crate::octree::validate::validate). On other
//!   words the kernel neither panics nor loops forever (reads out of range give zero words and
//!   the iteration cap bounds the loop), but its answers mean nothing.

pub mod packet;
mod scalar;

pub use packet::{
    trace_packet, trace_packet_counted, trace_packet_with, trace_rays, trace_rays_with,
    PacketBackend, PacketStats,
};
pub use scalar::{trace, trace_counted};

use glam::Vec3;

/// Direction components below this magnitude are clamped to it (2^-23, as in the reference;
/// in [`crate::interface`], shared with the shader).
pub use crate::interface::DIR_EPSILON;

/// Iteration cap of the reference kernel (`MAX_RAYCAST_ITERATIONS`).
pub const MAX_ITERATIONS: u32 = 10_000;

/// A ray segment in octree space.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub origin: Vec3,
    /// Need not be normalised; `t` is measured in units of `dir`.
    pub dir: Vec3,
    /// Footprint (voxel size the ray may stop at) at `t = 0`.
    pub origin_size: f32,
    /// Growth of the footprint per unit of `t`.
    pub dir_size: f32,
    /// Start of the segment (values below 0, and `-0.0`, count as 0; NaN is a miss). The
    /// traversal starts at the root with its span cut to `t ≥ t_min`, the origin unmoved.
    pub t_min: f32,
    /// End of the segment; the ray covers `t ∈ [max(t_min, 0), t_max]`.
    pub t_max: f32,
}

impl Ray {
    /// An unbounded ray (`t_min = 0`, `t_max = ∞`) without level of detail.
    pub fn new(origin: Vec3, dir: Vec3) -> Self {
        Ray {
            origin,
            dir,
            origin_size: 0.0,
            dir_size: 0.0,
            t_min: 0.0,
            t_max: f32::INFINITY,
        }
    }

    /// Where the traversal starts: `t_min` if it is above 0, else `+0.0` (so that the root
    /// span's `max` never sees a `-0.0` or a negative start). The scalar kernel, the packets
    /// and the shader all start from this value.
    pub fn start(&self) -> f32 {
        if self.t_min > 0.0 {
            self.t_min
        } else {
            0.0
        }
    }

    /// A ray whose segment is empty (`t_max < 0`): every traversal misses it before its loop.
    /// Fills the lanes of a packet that have no ray.
    pub fn idle() -> Self {
        Ray {
            t_max: -1.0,
            ..Ray::new(Vec3::ZERO, Vec3::ONE)
        }
    }
}

/// The direction the kernel follows: `dir` with every component of magnitude below
/// [`DIR_EPSILON`] replaced by `±DIR_EPSILON`, sign kept (`-0.0` becomes `-DIR_EPSILON`).
pub fn clamp_direction(dir: Vec3) -> Vec3 {
    let clamp = |d: f32| {
        if d.abs() < DIR_EPSILON {
            DIR_EPSILON.copysign(d)
        } else {
            d
        }
    };
    Vec3::new(clamp(dir.x), clamp(dir.y), clamp(dir.z))
}

/// The voxel a ray stopped at.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit: where the ray enters the voxel (narrowed by contours).
    pub t: f32,
    /// `origin + t·dir`, clamped into the voxel cube shrunk by 2^-23 on each side.
    pub pos: Vec3,
    /// Dword address of the parent's child descriptor; `(node, child)` identifies the voxel.
    pub node: u32,
    /// Child slot 0..8 in the parent (bit 0 = +x, bit 1 = +y, bit 2 = +z).
    pub child: u32,
    /// Voxel level 1..=23 (size 2^-level).
    pub level: u32,
    /// Traversal loop iterations this ray took.
    pub iterations: u32,
}

/// Per-kernel-step counts, as in the paper's Table 6. [`trace_counted`] adds to them, so one
/// value can sum a whole image.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Counters {
    /// Loop iterations (each ends in a hit, a PUSH or an ADVANCE).
    pub iterations: u32,
    /// INTERSECT steps: a valid child whose span was evaluated.
    pub intersect: u32,
    pub push: u32,
    /// Stack writes (PUSH writes only when leaving the child does not leave the parent).
    pub stores: u32,
    pub advance: u32,
    pub pop: u32,
}

/// What the traversal uses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceOptions {
    /// Clip voxels by their contours (and their ancestors'); without, voxels are cubes.
    pub contours: bool,
    /// Iterations after which the ray counts as a miss.
    pub max_iterations: u32,
}

impl Default for TraceOptions {
    /// Contours on, [`MAX_ITERATIONS`].
    fn default() -> Self {
        TraceOptions {
            contours: true,
            max_iterations: MAX_ITERATIONS,
        }
    }
}
