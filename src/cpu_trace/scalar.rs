//! The scalar reference traversal (`cuda/Raycast.inl` of the ESVO source, in Rust).
//!
//! Mirroring makes every direction component negative, so the ray enters each voxel through its
//! upper faces and leaves through its lower ones; then `t(x) = x·coef − bias` per axis and the
//! exit corner of the current child is its lower corner `pos`. Coordinates live in `[1, 2)`,
//! where the 23 mantissa bits of an f32 are the fixed-point voxel coordinate: the level to POP to
//! is the highest bit in which the position before and after a step differ, and truncating the
//! position to a voxel is a shift of its bits.
//!
//! Contours (INTERSECT): the child's slab is intersected with the ray in un-mirrored octree
//! space by [`Contour::ray_interval_world`], the formula the GPU shader shares, with the centre
//! given relative to the origin (`c − o`, see [`voxel_center_from_origin`]) and a zero origin.
//! The span `[t_min, tv_max]` is narrowed to it; the narrowed span carries into the children on
//! PUSH and into siblings on ADVANCE, so ancestors' slabs keep clipping, as in the reference.
//!
//! Deviations from the reference, none of which changes the algorithm:
//! - contour fields are decoded by masking ([`Contour`]) rather than shift-and-convert, and the
//!   slab equation is evaluated un-mirrored as above rather than from the mirrored per-axis
//!   centre t values (algebraically the same; the rounding differs);
//! - rays with a non-finite origin or direction, a NaN `t_max`, an overflowing `coef·origin`,
//!   or an empty `[t_min, t_max]` at the root return a miss before the loop (the reference
//!   loop would reach the same miss, the non-finite cases through NaN and the iteration cap);
//! - the hit position uses the unclamped direction;
//! - un-mirroring computes `(3 − pos) − size`, exact at level 23 where `3 − size − pos` is not.

use glam::Vec3;

use crate::contour::Contour;
use crate::octree::{descriptor, Octree, ROOT_SCALE};

use super::{clamp_direction, Counters, Hit, Ray, TraceOptions, DIR_EPSILON};

/// Stack depth and scale of the root (`CAST_STACK_DEPTH`).
const S_MAX: u32 = ROOT_SCALE;

/// Trace one ray; `None` on a miss, including a ray that reached the iteration cap.
pub fn trace(octree: &Octree, ray: &Ray, opts: &TraceOptions) -> Option<Hit> {
    let mut unused = Counters::default();
    traverse::<false>(octree, ray, opts, &mut unused).0
}

/// [`trace`], adding this ray's step counts to `counters`. The flag is true when the ray
/// reached `opts.max_iterations` (and so missed).
pub fn trace_counted(
    octree: &Octree,
    ray: &Ray,
    opts: &TraceOptions,
    counters: &mut Counters,
) -> (Option<Hit>, bool) {
    traverse::<true>(octree, ray, opts, counters)
}

#[inline(always)]
fn word(octree: &Octree, addr: u32) -> u32 {
    octree.words.get(addr as usize).copied().unwrap_or(0)
}

/// The kernel; `COUNT = false` compiles every counter update away.
#[inline(always)]
fn traverse<const COUNT: bool>(
    octree: &Octree,
    ray: &Ray,
    opts: &TraceOptions,
    counters: &mut Counters,
) -> (Option<Hit>, bool) {
    let Some(root) = octree.root else {
        return (None, false);
    };
    // NaN t_max (or t_min) would vanish in f32::min (max) below: reject it here with the
    // non-finite rays.
    if !(ray.origin.is_finite() && ray.dir.is_finite()) || ray.t_max.is_nan() || ray.t_min.is_nan()
    {
        return (None, false);
    }
    let o = ray.origin;
    let d = clamp_direction(ray.dir);

    // t(x) = x·coef − bias per axis, coef = −1/|d|; an axis with d > 0 is mirrored (x → 3 − x)
    // and its octant bit cleared.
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
        return (None, false);
    }

    // The root span: enter at the 2-planes, leave at the 1-planes.
    let t_root_min = (2.0 * coef - bias).max_element();
    let t_root_max = (coef - bias).min_element();
    let mut h = t_root_max;
    // The segment's start (0, or the beam's distance): the same line from the same origin,
    // so every t below has the bits it has for the ray started at 0.
    let mut t_min = t_root_min.max(ray.start());
    let mut t_max = t_root_max.min(ray.t_max);
    if t_min > t_max {
        return (None, false);
    }

    let mut stack = [(0u32, 0.0f32); S_MAX as usize];
    let mut parent = root;
    // Word 0 of the parent's descriptor, fetched lazily: 0 means "not fetched" (a valid
    // descriptor has a non-empty valid mask).
    let mut desc0 = 0u32;
    let mut desc1 = 0u32;
    let mut idx = 0u32;
    let mut pos = Vec3::ONE;
    let mut scale = S_MAX - 1;
    let mut scale_exp2 = 0.5f32;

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

    let mut iterations = 0u32;
    let mut capped = false;
    let mut hit = false;
    while scale < S_MAX {
        if iterations >= opts.max_iterations {
            capped = true;
            break;
        }
        iterations += 1;
        if COUNT {
            counters.iterations += 1;
        }
        if desc0 == 0 {
            desc0 = word(octree, parent);
            desc1 = word(octree, parent.wrapping_add(1));
        }

        // The child's exit corner.
        let t_corner = pos * coef - bias;
        let tc_max = t_corner.min_element();

        // Shifting by idx ^ octant_mask puts the real child's valid bit at
        // `SHIFTED_VALID_BIT` and its non-leaf bit at `SHIFTED_MASK_BIT` (real child =
        // idx ^ octant_mask ^ 7 = 7 − shift).
        let child_shift = idx ^ octant_mask;
        let child_masks = desc0 << child_shift;
        if child_masks & descriptor::SHIFTED_VALID_BIT != 0 && t_min <= t_max {
            // LOD: the voxel is no larger than the ray's footprint at its exit.
            if tc_max * ray.dir_size + ray.origin_size >= scale_exp2 {
                hit = true;
                break;
            }

            // INTERSECT
            if COUNT {
                counters.intersect += 1;
            }
            let mut tv_max = t_max.min(tc_max);
            let half = scale_exp2 * 0.5;
            let t_center = half * coef + t_corner;

            let contour_mask = desc1 << child_shift;
            if opts.contours && contour_mask & descriptor::SHIFTED_MASK_BIT != 0 {
                let rank = (contour_mask & (descriptor::SHIFTED_MASK_BIT - 1)).count_ones();
                let at = parent.wrapping_add(descriptor::contour_ptr(desc1));
                let value = word(octree, at.wrapping_add(rank));
                let w = voxel_center_from_origin(pos, scale_exp2, half, octant_mask, o);
                let (t_enter, t_exit) =
                    Contour(value).ray_interval_world(w, scale_exp2, Vec3::ZERO, d);
                // Comparisons rather than `f32::max`/`min`, whose result for zeros of
                // opposite sign is unspecified: the packet kernel and the shader do the same.
                if t_enter > t_min {
                    t_min = t_enter;
                }
                if t_exit < tv_max {
                    tv_max = t_exit;
                }
            }

            if t_min <= tv_max {
                // A leaf, or a non-leaf child at scale 0: nothing finer is representable (the
                // words are not validated; a valid octree has no such child), so the voxel is
                // the hit rather than a PUSH whose `scale - 1` would underflow.
                if child_masks & descriptor::SHIFTED_MASK_BIT == 0 || scale == 0 {
                    hit = true;
                    break;
                }

                // PUSH. Store the parent only if leaving the child does not also leave the
                // parent (tc_max < h); otherwise POP never comes back to this level.
                if COUNT {
                    counters.push += 1;
                }
                if tc_max < h {
                    stack[scale as usize] = (parent, t_max);
                    if COUNT {
                        counters.stores += 1;
                    }
                }
                h = tc_max;

                // Child pointer in qwords, through the far slot (an i32 relative to this
                // descriptor) when the far bit is set, plus the rank among non-leaf children.
                let mut ofs = descriptor::child_ptr(desc0);
                if descriptor::is_far(desc0) {
                    ofs = word(octree, parent.wrapping_add(ofs.wrapping_mul(2)));
                }
                ofs = ofs
                    .wrapping_add((child_masks & (descriptor::SHIFTED_MASK_BIT - 1)).count_ones());
                parent = parent.wrapping_add(ofs.wrapping_mul(2));

                idx = 0;
                scale -= 1;
                scale_exp2 = half;
                if t_center.x > t_min {
                    idx ^= 1;
                    pos.x += scale_exp2;
                }
                if t_center.y > t_min {
                    idx ^= 2;
                    pos.y += scale_exp2;
                }
                if t_center.z > t_min {
                    idx ^= 4;
                    pos.z += scale_exp2;
                }
                t_max = tv_max;
                desc0 = 0;
                continue;
            }
        }

        // ADVANCE: step along the axes whose exit plane comes first.
        if COUNT {
            counters.advance += 1;
        }
        let mut step_mask = 0u32;
        if t_corner.x <= tc_max {
            step_mask ^= 1;
            pos.x -= scale_exp2;
        }
        if t_corner.y <= tc_max {
            step_mask ^= 2;
            pos.y -= scale_exp2;
        }
        if t_corner.z <= tc_max {
            step_mask ^= 4;
            pos.z -= scale_exp2;
        }
        t_min = tc_max;
        idx ^= step_mask;

        if idx & step_mask != 0 {
            // POP: the step left the parent. The highest bit in which pos differs from its
            // value before the step is the scale of the first ancestor that still contains it.
            if COUNT {
                counters.pop += 1;
            }
            let mut differing = 0u32;
            if step_mask & 1 != 0 {
                differing |= pos.x.to_bits() ^ (pos.x + scale_exp2).to_bits();
            }
            if step_mask & 2 != 0 {
                differing |= pos.y.to_bits() ^ (pos.y + scale_exp2).to_bits();
            }
            if step_mask & 4 != 0 {
                differing |= pos.z.to_bits() ^ (pos.z + scale_exp2).to_bits();
            }
            // The reference reads the exponent of (float)differing; the same for values < 2^24,
            // and anything larger means the ray left the root.
            scale = 31u32.wrapping_sub(differing.leading_zeros());
            if scale >= S_MAX {
                break;
            }
            scale_exp2 = f32::from_bits((scale + 127 - S_MAX) << 23);

            (parent, t_max) = stack[scale as usize];

            // Round pos down to the voxel of this scale; its lowest kept bit is the child index.
            let shx = pos.x.to_bits() >> scale;
            let shy = pos.y.to_bits() >> scale;
            let shz = pos.z.to_bits() >> scale;
            pos = Vec3::new(
                f32::from_bits(shx << scale),
                f32::from_bits(shy << scale),
                f32::from_bits(shz << scale),
            );
            idx = (shx & 1) | (shy & 1) << 1 | (shz & 1) << 2;

            h = 0.0;
            desc0 = 0;
        }
    }

    if !hit {
        return (None, capped);
    }

    // Un-mirror the voxel's lower corner.
    if octant_mask & 1 == 0 {
        pos.x = unmirror_lower(pos.x, scale_exp2);
    }
    if octant_mask & 2 == 0 {
        pos.y = unmirror_lower(pos.y, scale_exp2);
    }
    if octant_mask & 4 == 0 {
        pos.z = unmirror_lower(pos.z, scale_exp2);
    }
    let p = o + t_min * ray.dir;
    let lo = pos + Vec3::splat(DIR_EPSILON);
    let hi = pos + Vec3::splat(scale_exp2 - DIR_EPSILON);
    let hit_pos = Vec3::new(
        p.x.max(lo.x).min(hi.x),
        p.y.max(lo.y).min(hi.y),
        p.z.max(lo.z).min(hi.z),
    );
    let hit = Hit {
        t: t_min,
        pos: hit_pos,
        node: parent,
        child: idx ^ octant_mask ^ 7,
        level: S_MAX - scale,
        iterations,
    };
    (Some(hit), false)
}

/// Centre of the current child relative to the ray origin, `c − o`, un-mirrored.
///
/// The contour test only depends on that difference, so it goes to
/// [`Contour::ray_interval_world`] as the centre, with a zero origin. Computing it as
/// `(lower corner − o) + half` avoids forming the centre itself, which f32 cannot hold at
/// level 23 (it lies half an ulp off the grid).
#[inline(always)]
pub(super) fn voxel_center_from_origin(
    pos: Vec3,
    size: f32,
    half: f32,
    octant_mask: u32,
    o: Vec3,
) -> Vec3 {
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

/// Lower corner of the voxel `[p, p + size]` of a mirrored axis, in real coordinates:
/// `(3 − p) − size`, exact for every level. The reference's `3 − size − p` rounds `3 − size` at
/// level 23 and lands one voxel off.
#[inline(always)]
fn unmirror_lower(p: f32, size: f32) -> f32 {
    (3.0 - p) - size
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::octree::{AttributeKind, Transform};

    /// Unvalidated words whose every descriptor has eight non-leaf children and a zero child
    /// pointer: every PUSH leads to the same kind of descriptor, down past the finest scale.
    /// The kernel stops at scale 0 with a hit there (it used to underflow `scale`: a panic in
    /// debug builds, a miss in release ones), and never panics.
    #[test]
    fn a_non_leaf_child_at_scale_zero_is_a_hit_not_an_underflow() {
        let d0 = descriptor::masks_word(0xff, 0xff);
        let mut words = Vec::new();
        for _ in 0..2048 {
            words.extend_from_slice(&[d0, 0]);
        }
        let octree = Octree {
            words,
            root: Some(0),
            blocks: Vec::new(),
            levels: 12,
            attributes: AttributeKind::None,
            has_contours: false,
            transform: Transform::default(),
            uniform_color: None,
        };
        let opts = TraceOptions {
            contours: false,
            ..Default::default()
        };
        for (origin, dir) in [
            (Vec3::new(1.3, 1.6, 3.0), Vec3::new(0.01, -0.02, -1.0)),
            (Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 1.1, 1.2)),
            (Vec3::new(2.5, 1.2, 1.7), Vec3::new(-1.0, 0.3, -0.1)),
        ] {
            let hit = trace(&octree, &Ray::new(origin, dir), &opts)
                .unwrap_or_else(|| panic!("ray from {origin} missed"));
            assert_eq!(hit.level, S_MAX, "ray from {origin}");
            let mut c = Counters::default();
            let (counted, capped) = trace_counted(&octree, &Ray::new(origin, dir), &opts, &mut c);
            assert!(!capped && counted.is_some_and(|h| h.level == S_MAX));
        }
    }
}
