//! The kernel, written once over lane vector types `F` (8 × f32) and `U` (8 × u32; masks live
//! in the sign bit) and expanded per backend with that backend's function attributes.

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
        let mut size = [[0.0f32; LANES]; 4];
        for (l, r) in rays.iter().enumerate() {
            for k in 0..3 {
                o[k][l] = r.origin[k];
                d[k][l] = r.dir[k];
            }
            size[0][l] = r.origin_size;
            size[1][l] = r.dir_size;
            size[2][l] = r.t_max;
            // NaN t_min: the scalar kernel's miss, as a NaN t_max.
            size[3][l] = if r.t_min.is_nan() {
                f32::NAN
            } else {
                r.start()
            };
        }
        let ov = axes!(|k| F::from_array(o[k]));
        let dv = axes!(|k| F::from_array(d[k]));
        let ray_t_max = F::from_array(size[2]);
        let exponent = U::splat(0x7f80_0000);
        let sign = U::splat(0x8000_0000);
        let non_finite = |x: F| x.bits().and(exponent).eq(exponent);
        let ray_start = F::from_array(size[3]);
        // Finite origin and direction, t_max and t_min not NaN.
        let mut ok = ray_t_max.eq(ray_t_max).and(ray_start.eq(ray_start));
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
        // The segment's start is +0.0 or positive (`Ray::start`), never NaN in a live lane.
        let t_min = t_root_min.max(ray_start);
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
        let p = axes!(|k| n[k].mul(w[k]));
        let num = p[0].add(p[1]).add(p[2]).add(centre.mul(size));
        let abs = |x: F| x.bits().and_not(U::splat(0x8000_0000)).as_f32();
        let hw = thickness.mul(size).add(
            F::splat(SLAB_ROUND_OFF).mul(
                abs(p[0])
                    .add(abs(p[1]))
                    .add(abs(p[2]))
                    .add(F::splat(SLAB_ROUND_OFF_SIZES).mul(size)),
            ),
        );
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

            // Shifting the child masks left by VALID_TO_SIGN (MASK_TO_SIGN) puts the child's
            // valid (non-leaf) bit into the sign bit, where masks live.
            let child_shift = idx.xor(octant);
            let child_masks = desc0.shl_var(child_shift);
            // (Idle lanes have desc0 = 0, hence no valid child.)
            let valid = child_masks.shl::<VALID_TO_SIGN>().and(t_min.le(t_max));
            // LOD: with both sizes zero, the footprint `tc_max·0 + 0` is never ≥ scale_exp2.
            let lod = if p.lod {
                valid.and(tc_max.mul(p.dir_size).add(p.origin_size).ge(scale_exp2))
            } else {
                U::splat(0)
            };
            let isect = valid.and_not(lod);
            let nonleaf = child_masks.shl::<MASK_TO_SIGN>();

            // The child pointer (through the far slot where the far bit is set: `ofs =
            // words[parent + 2·ofs]`, as the scalar kernel) and the child's descriptor, fetched
            // now for every lane that may PUSH, so that these gathers overlap the contour test.
            let may_push = isect.and(nonleaf);
            let mut ofs = desc0.shr::<CHILD_PTR_SHIFT>();
            let far = may_push.and(desc0.shl::<FAR_TO_SIGN>());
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
                let with_contour = isect.and(contour_mask.shl::<MASK_TO_SIGN>());
                if with_contour.bitmask() != 0 {
                    let addr = parent
                        .add(desc1.shr::<CONTOUR_PTR_SHIFT>())
                        .add(contour_mask.popcount7());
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
