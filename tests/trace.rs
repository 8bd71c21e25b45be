//! The scalar ray caster against a brute-force reference.
//!
//! The reference knows nothing of the kernel: it walks the octree through `Octree::descriptor`,
//! `child_group` and `contour`, intersects the ray with each voxel's cube in f64 (and, with
//! contours, with the voxel's own slab and all its ancestors' slabs through
//! `Contour::ray_interval_world` on the un-mirrored geometry), and takes the leaf with the
//! nearest entry. It follows the direction the kernel follows (`clamp_direction`).
//!
//! f32 traversal and f64 reference may disagree where the ray passes within rounding distance of
//! a voxel boundary. Spans the ray only touches (zero length) do not count for the reference. A
//! traced voxel that differs from the reference's nearest is accepted when both hold, for ε the
//! kernel's rounding bound on t for this ray ([`t_rounding`]):
//! - (A) the traced t lies in the traced voxel's span with every bound widened by ε;
//! - (B) no voxel's span with every bound narrowed by ε starts before the traced t.
//!
//! Anything else fails the test. Accepted mismatches are counted as touches (the traced voxel
//! is only touched) or rounding cases, and bounded per scene.

use esvo::contour::Contour;
use esvo::cpu_trace::{
    clamp_direction, trace, trace_counted, Counters, Hit, Ray, TraceOptions, MAX_ITERATIONS,
};
use esvo::octree::transform::Transform;
use esvo::octree::validate::validate;
use esvo::octree::{layout, AttributeKind, ChildDescriptor, Octree};
use esvo::shapes::{generate, Plane, Shape, ShapeOptions, SolidBox, Sphere, VoxelSet};
use glam::{DVec3, Vec3};

mod common;
use common::Rng;

fn build(shape: &dyn Shape, levels: u32, contours: bool, stop_level: Option<u32>) -> Octree {
    let tree = generate(
        shape,
        ShapeOptions {
            levels,
            attributes: AttributeKind::None,
            contours,
            stop_level,
        },
    );
    let octree = layout(&tree, Transform::default()).expect("layout");
    validate(&octree).expect("validate");
    octree
}

// ---------------------------------------------------------------------------------------------
// The brute-force reference.

/// The ray in f64, with the direction the kernel follows.
struct RefRay {
    o: DVec3,
    d: DVec3,
    d32: Vec3,
    t_max: f64,
}

impl RefRay {
    fn new(ray: &Ray) -> Self {
        let d32 = clamp_direction(ray.dir);
        RefRay {
            o: ray.origin.as_dvec3(),
            d: d32.as_dvec3(),
            d32,
            t_max: ray.t_max as f64,
        }
    }
}

/// A closed t-interval, empty when `a > b`.
#[derive(Clone, Copy, Debug)]
struct Span {
    a: f64,
    b: f64,
}

impl Span {
    fn is_empty(self) -> bool {
        self.a > self.b || self.a.is_nan() || self.b.is_nan()
    }
    /// Met over a positive length: the reference ignores spans that only touch (a ray leaving
    /// a voxel through its origin, a ray along a face or an edge).
    fn is_met(self) -> bool {
        self.a < self.b
    }
    fn and(self, o: Span) -> Span {
        Span {
            a: self.a.max(o.a),
            b: self.b.min(o.b),
        }
    }
}

/// The span of the cube `[lo, lo + size]^3`, each axis' span grown by `grow` in t (shrunk when
/// negative).
fn cube_span(r: &RefRay, lo: DVec3, size: f64, grow: f64) -> Span {
    let mut s = Span {
        a: f64::NEG_INFINITY,
        b: f64::INFINITY,
    };
    for i in 0..3 {
        let (t1, t2) = ((lo[i] - r.o[i]) / r.d[i], (lo[i] + size - r.o[i]) / r.d[i]);
        s = s.and(Span {
            a: t1.min(t2) - grow,
            b: t1.max(t2) + grow,
        });
    }
    s
}

/// The span of a voxel's slab (un-mirrored geometry). A nonzero `grow` grows (or shrinks) it by
/// that much plus the f32 rounding bound of the slab formula.
fn slab_span(r: &RefRay, contour: Contour, level: u32, xyz: [u32; 3], grow: f64) -> Span {
    let size = (-(level as f64)).exp2();
    let c = DVec3::ONE + (DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) + 0.5) * size;
    // The test depends on c − o only: pass it (rounded once) with a zero origin.
    let w = c - r.o;
    let (te, tx) = contour.ray_interval_world(w.as_vec3(), size as f32, Vec3::ZERO, r.d32);
    let (te, tx) = (te as f64, tx as f64);
    if grow == 0.0 {
        return Span { a: te, b: tx };
    }
    let n = contour.normal();
    let n = DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
    let nd = n.dot(r.d);
    let t = te.abs().max(tx.abs());
    if nd == 0.0 || !t.is_finite() {
        return Span { a: te, b: tx };
    }
    let (centre, half) = contour.slab();
    let err = ROUNDING
        * (n.abs().dot(w.abs() + r.d.abs() * t) + (centre.abs() + half) as f64 * size)
        / nd.abs();
    let g = grow.signum() * (grow.abs() + err);
    Span {
        a: te - g,
        b: tx + g,
    }
}

#[derive(Clone, Copy, Debug)]
struct Cand {
    span: Span,
    node: u32,
    child: u32,
    level: u32,
}

/// Nearest entry first, then the longer span, then the lower address: a total order so that
/// the pruned search and the full enumeration pick the same voxel.
fn better(x: &Cand, y: &Cand) -> bool {
    let (lx, ly) = (x.span.b - x.span.a, y.span.b - y.span.a);
    (x.span.a, -lx, x.node, x.child) < (y.span.a, -ly, y.node, y.child)
}

fn child_xyz(xyz: [u32; 3], c: u32) -> [u32; 3] {
    [
        2 * xyz[0] + (c & 1),
        2 * xyz[1] + (c >> 1 & 1),
        2 * xyz[2] + (c >> 2 & 1),
    ]
}

fn voxel_lo(level: u32, xyz: [u32; 3]) -> DVec3 {
    DVec3::ONE + DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * (-(level as f64)).exp2()
}

struct Reference<'a> {
    octree: &'a Octree,
    contours: bool,
    /// Voxels at this level count as hits without their own slab (the kernel's LOD stop);
    /// beyond the deepest level for none.
    lod: u32,
}

impl Reference<'_> {
    fn root_span(&self, r: &RefRay, grow: f64) -> Span {
        Span { a: 0.0, b: r.t_max }.and(cube_span(r, DVec3::ONE, 1.0, grow))
    }

    /// The span of child `c` (at `level`, `xyz`) of the descriptor at `addr`, inside the parent
    /// span `parent`; and whether the child ends the descent.
    #[allow(clippy::too_many_arguments)]
    fn child_span(
        &self,
        r: &RefRay,
        addr: u32,
        c: u32,
        level: u32,
        xyz: [u32; 3],
        parent: Span,
        grow: f64,
    ) -> (Span, bool) {
        let d = self.octree.descriptor(addr);
        let mut s = parent.and(cube_span(
            r,
            voxel_lo(level, xyz),
            (-(level as f64)).exp2(),
            grow,
        ));
        let at_lod = level >= self.lod;
        if self.contours && !at_lod {
            if let Some(w) = self.octree.contour(addr, c) {
                s = s.and(slab_span(r, Contour(w), level, xyz, grow));
            }
        }
        (s, at_lod || d.nonleaf_mask() >> c & 1 == 0)
    }

    fn child_addr(&self, addr: u32, c: u32) -> u32 {
        let d = self.octree.descriptor(addr);
        self.octree.child_group(addr) + 2 * ChildDescriptor::rank(d.nonleaf_mask(), c)
    }

    /// The nearest leaf met by the ray with every voxel grown by `grow` (pruned recursion: a
    /// voxel's region holds all its descendants' regions).
    fn nearest(&self, r: &RefRay, grow: f64) -> Option<Cand> {
        let root = self.octree.root?;
        let span = self.root_span(r, grow);
        let mut best = None;
        if span.is_met() {
            self.search(r, root, 0, [0; 3], span, grow, &mut best);
        }
        best
    }

    #[allow(clippy::too_many_arguments)]
    fn search(
        &self,
        r: &RefRay,
        addr: u32,
        level: u32,
        xyz: [u32; 3],
        span: Span,
        grow: f64,
        best: &mut Option<Cand>,
    ) {
        let valid = self.octree.descriptor(addr).valid_mask();
        let mut kids = Vec::with_capacity(8);
        for c in (0..8).filter(|c| valid >> c & 1 != 0) {
            let cx = child_xyz(xyz, c);
            let (s, leaf) = self.child_span(r, addr, c, level + 1, cx, span, grow);
            if s.is_met() {
                kids.push((s, c, cx, leaf));
            }
        }
        kids.sort_by(|x, y| x.0.a.total_cmp(&y.0.a));
        for (s, c, cx, leaf) in kids {
            if best.is_some_and(|b: Cand| s.a > b.span.a) {
                break;
            }
            if leaf {
                let cand = Cand {
                    span: s,
                    node: addr,
                    child: c,
                    level: level + 1,
                };
                if best.is_none_or(|b| better(&cand, &b)) {
                    *best = Some(cand);
                }
            } else {
                self.search(r, self.child_addr(addr, c), level + 1, cx, s, grow, best);
            }
        }
    }

    /// The span of the voxel at (`level`, `xyz`) grown by `grow`, walking down from the root
    /// (its cube, its slab and every ancestor's), and its (node, child); `None` if no such voxel.
    fn voxel_span(
        &self,
        r: &RefRay,
        level: u32,
        xyz: [u32; 3],
        grow: f64,
    ) -> Option<(Span, u32, u32)> {
        let mut addr = self.octree.root?;
        let mut span = self.root_span(r, grow);
        for l in 1..=level {
            let sh = level - l;
            let v = xyz.map(|x| x >> sh);
            let c = (v[0] & 1) | (v[1] & 1) << 1 | (v[2] & 1) << 2;
            if self.octree.descriptor(addr).valid_mask() >> c & 1 == 0 {
                return None;
            }
            let (s, leaf) = self.child_span(r, addr, c, l, v, span, grow);
            span = s;
            if l == level {
                return leaf.then_some((span, addr, c));
            }
            if leaf {
                return None;
            }
            addr = self.child_addr(addr, c);
        }
        None
    }
}

/// Every leaf: (level, xyz, node, child).
fn leaves(octree: &Octree, lod: u32) -> Vec<(u32, [u32; 3], u32, u32)> {
    let mut out = Vec::new();
    let Some(root) = octree.root else { return out };
    let mut stack = vec![(root, 0u32, [0u32; 3])];
    while let Some((addr, level, xyz)) = stack.pop() {
        let d = octree.descriptor(addr);
        for c in (0..8).filter(|c| d.valid_mask() >> c & 1 != 0) {
            let cx = child_xyz(xyz, c);
            if d.nonleaf_mask() >> c & 1 == 0 || level + 1 >= lod {
                out.push((level + 1, cx, addr, c));
            } else {
                let g = octree.child_group(addr) + 2 * ChildDescriptor::rank(d.nonleaf_mask(), c);
                stack.push((g, level + 1, cx));
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Checking one ray.

/// How a traced ray compares with the reference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Verdict {
    /// Same voxel (or both miss).
    Exact,
    /// A voxel the ray only touches (a zero-length span), which the reference ignores: the
    /// kernel's spans are closed (a ray starting on the root's face and leaving it), and from
    /// an origin on a face, rounding of the mirrored bias may pick the voxel behind at t = 0.
    Touch,
    /// Another voxel within the rounding bound: (A) and (B) of the module comment hold.
    Rounding,
}

#[derive(Default, Debug)]
struct Tally {
    rays: u64,
    hits: u64,
    exact: u64,
    touch: u64,
    rounding: u64,
    counters: Counters,
}

impl Tally {
    fn add(&mut self, v: Verdict) {
        match v {
            Verdict::Exact => self.exact += 1,
            Verdict::Touch => self.touch += 1,
            Verdict::Rounding => self.rounding += 1,
        }
    }
}

/// A generous multiple of the f32 unit roundoff 2^-24.
const ROUNDING: f64 = 16.0 / (1u64 << 24) as f64;

/// Rounding bound of the kernel's t values for this ray. Per axis, `t(x) = x·coef − bias` with
/// `|coef| = 1/|d|` and `|bias| = |o'|/|d|` (`o'` the mirrored origin) carries an absolute error
/// of a few ulps of those terms, unless `|d|` is a power of two (then both products are exact
/// and only the subtraction rounds). The kernel compares t values of all axes, so the largest
/// bound applies to every voxel boundary along the ray.
fn t_rounding(r: &RefRay, t_far: f64) -> f64 {
    let mut e: f64 = 0.0;
    for i in 0..3 {
        let d = r.d[i].abs();
        if d.log2().fract() != 0.0 {
            let o = if r.d[i] > 0.0 { 3.0 - r.o[i] } else { r.o[i] };
            e = e.max((2.0 + o.abs()) / d);
        }
    }
    ROUNDING * (e + t_far)
}

/// Trace `ray` (both entry points), check the hit's fields and judge it against the reference;
/// panics when it is wrong beyond rounding.
fn check_ray(reference: &Reference, ray: &Ray, opts: &TraceOptions, tally: &mut Tally) -> Verdict {
    let (hit, capped) = trace_counted(reference.octree, ray, opts, &mut tally.counters);
    assert_eq!(
        hit,
        trace(reference.octree, ray, opts),
        "trace and trace_counted differ for {ray:?}"
    );
    assert!(!capped, "iteration cap reached for {ray:?}");
    tally.rays += 1;
    tally.hits += hit.is_some() as u64;
    let v = judge(reference, ray, hit, opts);
    tally.add(v);
    v
}

fn judge(reference: &Reference, ray: &Ray, hit: Option<Hit>, opts: &TraceOptions) -> Verdict {
    let r = RefRay::new(ray);
    let root = reference.root_span(&r, 0.0);
    let t_far = if root.is_empty() {
        0.0
    } else {
        root.b.min(r.t_max).max(0.0)
    };
    let eps = t_rounding(&r, t_far);
    let exact = reference.nearest(&r, 0.0);
    let robust = reference.nearest(&r, -eps);
    let Some(h) = hit else {
        return match (exact, robust) {
            (None, _) => Verdict::Exact,
            (Some(_), None) => Verdict::Rounding,
            (Some(e), Some(w)) => panic!("missed {ray:?}: reference hits {e:?} (robustly {w:?})"),
        };
    };
    check_hit_fields(reference.octree, ray, &h, opts);
    // The voxel from the hit position, then its span, exact and grown by eps.
    let size = (-(h.level as f32)).exp2();
    let xyz = ((h.pos - Vec3::ONE) / size).floor().as_uvec3().to_array();
    let (grown, node, child) = reference
        .voxel_span(&r, h.level, xyz, eps)
        .unwrap_or_else(|| {
            panic!(
                "hit {h:?} of {ray:?}: no leaf voxel at level {} {xyz:?}",
                h.level
            )
        });
    assert_eq!(
        (node, child),
        (h.node, h.child),
        "hit {h:?}: position and (node, child) disagree"
    );
    let own = reference
        .voxel_span(&r, h.level, xyz, 0.0)
        .expect("same voxel")
        .0;
    let t = h.t as f64;
    let tau = ROUNDING * t.abs();
    let near_traced = !grown.is_empty() && grown.a - tau <= t && t <= grown.b + tau;
    let none_before = robust.is_none_or(|w| w.span.a >= t - tau);
    let verdict = if exact.is_some_and(|e| (e.node, e.child) == (h.node, h.child)) {
        Verdict::Exact
    } else if own.a == own.b {
        Verdict::Touch
    } else {
        Verdict::Rounding
    };
    if std::env::var_os("TRACE_SHOW").is_some() && verdict != Verdict::Exact {
        println!("{verdict:?} {ray:?}\n  traced {h:?}\n  reference {exact:?}\n  traced span {own:?}, grown {grown:?}, eps {eps}");
    }
    assert!(
        near_traced && none_before,
        "{ray:?}: traced {h:?}, reference {exact:?}, robust {robust:?}, traced span grown {grown:?}, eps {eps}"
    );
    verdict
}

fn check_hit_fields(octree: &Octree, ray: &Ray, h: &Hit, opts: &TraceOptions) {
    assert!(
        h.t.is_finite() && h.t >= 0.0 && h.t <= ray.t_max,
        "{ray:?}: t of {h:?}"
    );
    assert!(h.pos.is_finite(), "{ray:?}: pos of {h:?}");
    assert!(
        (1..=octree.levels).contains(&h.level),
        "{ray:?}: level of {h:?}"
    );
    assert!(h.child < 8 && h.iterations >= 1 && h.iterations <= opts.max_iterations);
    let size = (-(h.level as f32)).exp2();
    let lo = (h.pos - Vec3::ONE) / size;
    assert!(
        lo.cmpge(Vec3::ZERO).all() && lo.cmplt(Vec3::splat((1u32 << h.level) as f32)).all(),
        "{ray:?}: {h:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// Rays.

/// Snap a coordinate in [1, 2] to the grid of a random level up to `levels`.
fn snap(rng: &mut Rng, v: f32, levels: u32) -> f32 {
    let l = 1 + rng.below(levels as u64) as i32;
    let g = (l as f32).exp2();
    ((v - 1.0) * g).round() / g + 1.0
}

/// Components ±2^-k or ±0: every t value of the kernel is then exact.
fn pow2_direction(rng: &mut Rng) -> Vec3 {
    let mut c = || {
        let m = [0.0, 1.0, 0.5, 0.25, 0.125][rng.below(5) as usize];
        if rng.chance(0.5) {
            m
        } else {
            -m
        }
    };
    Vec3::new(c(), c(), c())
}

/// A mix: from outside towards the cube or a target, from inside, from voxel boundaries,
/// axis-parallel with ±0 components, short and long segments, far origins, rays going away.
fn random_ray(rng: &mut Rng, levels: u32, targets: &[Vec3]) -> Ray {
    let target = |rng: &mut Rng| {
        if !targets.is_empty() && rng.chance(0.7) {
            targets[rng.below(targets.len() as u64) as usize]
                + rng.direction() * rng.range(0.0, 0.02)
        } else {
            rng.point_in(0.95, 2.05)
        }
    };
    let scale = |rng: &mut Rng| 10f32.powf(rng.range(-1.5, 1.5));
    match rng.below(20) {
        // From outside, aimed.
        0..=8 => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 4.0);
            let t = target(rng);
            Ray::new(o, (t - o).normalize_or(Vec3::X) * scale(rng))
        }
        // From inside.
        9..=11 => Ray::new(rng.point_in(1.0, 2.0), rng.direction() * scale(rng)),
        // From a voxel boundary (corner, edge or face), maybe with a zero component.
        12..=13 => {
            let mut o = rng.point_in(1.0, 2.0);
            for i in 0..3 {
                if rng.chance(0.6) {
                    o[i] = snap(rng, o[i], levels);
                }
            }
            let mut d = if rng.chance(0.3) {
                pow2_direction(rng)
            } else {
                rng.direction()
            };
            if rng.chance(0.4) {
                d[rng.below(3) as usize] = if rng.chance(0.5) { 0.0 } else { -0.0 };
            }
            Ray::new(o, d)
        }
        // Axis-parallel, other components +0.0 or -0.0, from inside or outside, often on a grid.
        14..=15 => {
            let axis = rng.below(3) as usize;
            let mut o = rng.point_in(0.9, 2.1);
            for i in 0..3 {
                if rng.chance(0.5) {
                    o[i] = snap(rng, o[i].clamp(1.0, 2.0), levels);
                }
            }
            let mut d = Vec3::new(
                if rng.chance(0.5) { 0.0 } else { -0.0 },
                if rng.chance(0.5) { 0.0 } else { -0.0 },
                if rng.chance(0.5) { 0.0 } else { -0.0 },
            );
            d[axis] = if rng.chance(0.5) { 1.0 } else { -1.0 } * scale(rng);
            Ray::new(o, d)
        }
        // Short segments from inside (often ending before any voxel).
        16 => {
            let mut ray = Ray::new(rng.point_in(1.0, 2.0), rng.direction());
            ray.t_max = rng.range(0.0, 0.05);
            ray
        }
        // Far origins, huge and tiny direction lengths.
        17 => {
            let dist = 10f32.powf(rng.range(1.0, 4.0));
            let o = Vec3::splat(1.5) + rng.direction() * dist;
            let t = target(rng);
            let len = 10f32.powf(rng.range(-5.0, 6.0));
            Ray::new(o, (t - o).normalize_or(Vec3::X) * len)
        }
        // Segments ending inside the cube (reference convention t_max = 1).
        18 => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 3.0);
            let mut ray = Ray::new(o, target(rng) - o);
            ray.t_max = 1.0;
            ray
        }
        // Going away from the cube.
        _ => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 3.0);
            let away = (o - Vec3::splat(1.5)).normalize() + rng.direction() * 0.3;
            Ray::new(o, away)
        }
    }
}

/// Trace `rays` random rays through `octree`; every ray must pass [`judge`], and at most
/// `rounding_max` of them may be rounding cases.
fn run_scene(
    name: &str,
    octree: &Octree,
    contours: bool,
    rays: usize,
    seed: u64,
    rounding_max: f64,
) -> Tally {
    let reference = Reference {
        octree,
        contours,
        lod: u32::MAX,
    };
    let opts = TraceOptions {
        contours,
        ..Default::default()
    };
    let leaves = leaves(octree, u32::MAX);
    assert!(!leaves.is_empty(), "{name}: empty");
    let mut rng = Rng(seed);
    let targets: Vec<Vec3> = (0..256)
        .map(|_| {
            let (level, xyz, _, _) = leaves[rng.below(leaves.len() as u64) as usize];
            (voxel_lo(level, xyz) + 0.5 * (-(level as f64)).exp2()).as_vec3()
        })
        .collect();
    let mut tally = Tally::default();
    for _ in 0..rays {
        let ray = random_ray(&mut rng, octree.levels, &targets);
        check_ray(&reference, &ray, &opts, &mut tally);
    }
    let c = tally.counters;
    let n = tally.rays as f64;
    println!(
        "{name}: {} leaves, {} rays, {} hits; {} exact, {} touch, {} rounding; per ray {:.1} iterations, {:.1} intersect, {:.1} push, {:.1} stores, {:.1} advance, {:.1} pop",
        leaves.len(),
        tally.rays,
        tally.hits,
        tally.exact,
        tally.touch,
        tally.rounding,
        c.iterations as f64 / n,
        c.intersect as f64 / n,
        c.push as f64 / n,
        c.stores as f64 / n,
        c.advance as f64 / n,
        c.pop as f64 / n,
    );
    assert_eq!(
        c.iterations as u64,
        c.push as u64 + c.advance as u64 + tally.hits,
        "{name}: every iteration ends in a hit, a PUSH or an ADVANCE"
    );
    assert!(c.stores <= c.push && c.pop <= c.advance && c.push <= c.intersect);
    assert!(
        tally.hits > tally.rays / 10,
        "{name}: too few hits to mean anything"
    );
    assert!(
        tally.rounding as f64 <= rounding_max * n,
        "{name}: too many rounding cases: {tally:?}"
    );
    assert!(
        tally.touch as f64 <= 0.02 * n,
        "{name}: too many touching hits: {tally:?}"
    );
    tally
}

// ---------------------------------------------------------------------------------------------
// Scenes.

fn far_pointers(octree: &Octree) -> usize {
    let mut far = 0;
    let mut stack: Vec<u32> = octree.root.into_iter().collect();
    while let Some(addr) = stack.pop() {
        let d = octree.descriptor(addr);
        far += d.far() as usize;
        let g = octree.child_group(addr);
        stack.extend((0..d.nonleaf_mask().count_ones()).map(|i| g + 2 * i));
    }
    far
}

const SPHERE: Sphere = Sphere {
    center: DVec3::new(0.5, 0.5, 0.5),
    radius: 0.4,
};

#[test]
fn spheres_match_reference() {
    let o = build(&SPHERE, 8, false, None);
    assert!(far_pointers(&o) > 0, "the far-pointer path goes untested");
    run_scene("sphere L8", &o, false, 20_000, 1, 0.002);
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    let o = build(&off, 7, true, None);
    run_scene("sphere L7 contours", &o, true, 20_000, 2, 0.002);
    // The same octree traced as cubes.
    run_scene("sphere L7 contours ignored", &o, false, 4_000, 3, 0.002);
    let o = build(&off, 12, true, Some(12));
    run_scene("sphere L12 contours, stop 12", &o, true, 20_000, 4, 0.002);
}

#[test]
fn boxes_and_planes_match_reference() {
    let b = SolidBox {
        min: DVec3::new(0.21, 0.3, 0.1),
        max: DVec3::new(0.7, 0.93, 0.6),
    };
    run_scene(
        "solid box L6",
        &build(&b, 6, false, None),
        false,
        15_000,
        5,
        0.002,
    );
    let p = Plane {
        normal: DVec3::new(0.3, 0.8, -0.45),
        offset: 0.23,
    };
    run_scene(
        "plane L8",
        &build(&p, 8, false, None),
        false,
        15_000,
        6,
        0.002,
    );
    let p = Plane {
        normal: DVec3::new(-0.6, 0.25, 0.7),
        offset: 0.31,
    };
    run_scene(
        "plane L7 contours",
        &build(&p, 7, true, None),
        true,
        15_000,
        7,
        0.002,
    );
    run_scene(
        "plane L12 contours, stop 8",
        &build(&p, 12, true, Some(8)),
        true,
        15_000,
        8,
        0.002,
    );
}

fn random_voxels(rng: &mut Rng, level: u32, count: usize) -> Vec<[u32; 3]> {
    let n = 1u64 << level;
    let mut v = Vec::new();
    // Scattered voxels and a random walk (connected blobs with shared faces).
    for _ in 0..count / 2 {
        v.push([
            rng.below(n) as u32,
            rng.below(n) as u32,
            rng.below(n) as u32,
        ]);
    }
    let mut p = [n as u32 / 2; 3];
    for _ in 0..count - count / 2 {
        let a = rng.below(3) as usize;
        p[a] = if rng.chance(0.5) {
            p[a].saturating_add(1).min(n as u32 - 1)
        } else {
            p[a].saturating_sub(1)
        };
        v.push(p);
    }
    v
}

#[test]
fn voxel_sets_match_reference() {
    let mut rng = Rng(0x5eed);
    for (level, count, rays) in [
        (3, 40, 8_000),
        (4, 300, 8_000),
        (5, 1_500, 8_000),
        (6, 4_000, 10_000),
        (8, 6_000, 16_000),
    ] {
        let set = VoxelSet::new(level, random_voxels(&mut rng, level, count));
        let o = build(&set, level, false, None);
        run_scene(
            &format!("voxel set L{level}"),
            &o,
            false,
            rays,
            10 + level as u64,
            0.002,
        );
    }
}

/// A thin 23-level set: a 24×24 sheet one voxel thick and a diagonal line, near the centre.
///
/// At level 23 a voxel is one ulp. With a generic direction, `t(x) = x·coef − bias` rounds to
/// ulps of `|o|/|d|` per axis, so the kernel's path may run a few voxels beside the ray: many
/// rays land in the rounding class, all within the bound. With directions whose components are
/// powers of two (or zero) every t value is exact, and those rays must match exactly.
#[test]
fn deepest_level_set() {
    let c = 1u32 << 22;
    let mut v = Vec::new();
    for x in 0..24 {
        for y in 0..24 {
            v.push([c - 12 + x, c - 12 + y, c + 3]);
        }
    }
    for i in 0..64 {
        v.push([c - 32 + i, c - 40 + i, c - 20 + i]);
    }
    let o = build(&VoxelSet::new(23, v.iter().copied()), 23, false, None);
    let reference = Reference {
        octree: &o,
        contours: false,
        lod: u32::MAX,
    };
    let opts = TraceOptions::default();
    let mut rng = Rng(23);
    let (mut generic, mut exact_arith) = (Tally::default(), Tally::default());
    let ulp = (-23f32).exp2();
    for i in 0..20_000 {
        let vox = v[rng.below(v.len() as u64) as usize];
        let target = Vec3::new(vox[0] as f32, vox[1] as f32, vox[2] as f32) * ulp + Vec3::ONE;
        let target = target
            + Vec3::new(
                rng.range(-2.0, 3.0),
                rng.range(-2.0, 3.0),
                rng.range(-2.0, 3.0),
            ) * ulp;
        let dist = 10f32.powf(rng.range(-6.0, 0.0));
        if i % 2 == 0 {
            let dir = rng.direction();
            check_ray(
                &reference,
                &Ray::new(target - dir * dist, dir),
                &opts,
                &mut generic,
            );
        } else {
            // Axis-parallel with signed zeros, or power-of-two components; the origin on the
            // grid (every f32 near 1.5 is a level-23 corner), at a power-of-two distance.
            let dir = if i % 4 == 1 {
                let axis = rng.below(3) as usize;
                let mut d = Vec3::new(0.0, -0.0, if rng.chance(0.5) { 0.0 } else { -0.0 });
                d[axis] = if rng.chance(0.5) { 1.0 } else { -1.0 };
                d
            } else {
                pow2_direction(&mut rng)
            };
            let dist = dist.log2().floor().exp2();
            check_ray(
                &reference,
                &Ray::new(target - dir * dist, dir),
                &opts,
                &mut exact_arith,
            );
        }
    }
    for (name, t) in [
        ("generic directions", &generic),
        ("power-of-two directions", &exact_arith),
    ] {
        println!(
            "level-23 set, {name}: {} rays, {} hits; {} exact, {} touch, {} rounding",
            t.rays, t.hits, t.exact, t.touch, t.rounding
        );
    }
    assert!(generic.hits > 5_000 && exact_arith.hits > 2_000);
    assert!(
        generic.exact as f64 > 0.25 * generic.rays as f64,
        "{generic:?}"
    );
    assert!(
        exact_arith.rounding == 0 && exact_arith.touch * 50 <= exact_arith.rays,
        "{exact_arith:?}"
    );
}

/// The pruned reference search agrees with enumerating every leaf.
#[test]
fn reference_search_equals_full_enumeration() {
    let mut rng = Rng(77);
    let set = VoxelSet::new(4, random_voxels(&mut rng, 4, 200));
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    for (octree, contours) in [
        (build(&set, 4, false, None), false),
        (build(&off, 5, true, None), true),
    ] {
        let reference = Reference {
            octree: &octree,
            contours,
            lod: u32::MAX,
        };
        let all = leaves(&octree, u32::MAX);
        for _ in 0..300 {
            let ray = random_ray(&mut rng, octree.levels, &[]);
            let r = RefRay::new(&ray);
            for grow in [0.0, -1e-6, 1e-6] {
                let mut best: Option<Cand> = None;
                for &(level, xyz, _, _) in &all {
                    let (span, node, child) =
                        reference.voxel_span(&r, level, xyz, grow).expect("leaf");
                    let cand = Cand {
                        span,
                        node,
                        child,
                        level,
                    };
                    if span.is_met() && best.is_none_or(|b| better(&cand, &b)) {
                        best = Some(cand);
                    }
                }
                let found = reference.nearest(&r, grow);
                assert_eq!(
                    found.map(|c| (c.node, c.child, c.level, c.span.a)),
                    best.map(|c| (c.node, c.child, c.level, c.span.a)),
                    "{ray:?} grow {grow}"
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Level of detail, cap, degenerate input.

/// With `origin_size = 2^-k` and `dir_size = 0` the ray stops at the first level-k voxel met
/// (clipped by its ancestors' slabs, not its own).
#[test]
fn lod_stops_at_footprint_level() {
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    for (octree, contours) in [
        (build(&SPHERE, 7, false, None), false),
        (build(&off, 7, true, None), true),
    ] {
        for k in [2u32, 4, 6] {
            let reference = Reference {
                octree: &octree,
                contours,
                lod: k,
            };
            let opts = TraceOptions {
                contours,
                ..Default::default()
            };
            let mut rng = Rng(100 + k as u64);
            let mut tally = Tally::default();
            for _ in 0..3_000 {
                let mut ray = random_ray(&mut rng, k, &[]);
                ray.origin_size = (-(k as f32)).exp2();
                check_ray(&reference, &ray, &opts, &mut tally);
            }
            // Origins snapped to the level-k grid often lie on the root's faces: many touches.
            assert!(
                tally.rounding * 500 <= tally.rays && tally.touch * 10 <= tally.rays,
                "{tally:?}"
            );
            assert!(tally.hits > 0);
        }
        // A growing footprint: every hit voxel is no larger than the footprint at its exit,
        // and its parent was larger than the footprint where it was entered.
        let opts = TraceOptions {
            contours,
            ..Default::default()
        };
        let mut rng = Rng(7);
        for _ in 0..3_000 {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(1.0, 3.0);
            let mut ray = Ray::new(o, (rng.point_in(1.1, 1.9) - o).normalize());
            ray.dir_size = rng.range(0.0, 0.05);
            if let Some(h) = trace(&octree, &ray, &opts) {
                let size = (-(h.level as f32)).exp2();
                let footprint = h.t * ray.dir_size;
                assert!(footprint < 2.0 * size * 1.0001 + 1e-6, "{h:?} {ray:?}");
            }
        }
    }
}

#[test]
fn iteration_cap_counts_as_miss() {
    let o = build(&SPHERE, 8, false, None);
    let ray = Ray::new(Vec3::new(0.0, 1.52, 1.47), Vec3::new(1.0, 0.01, 0.02));
    let opts = TraceOptions::default();
    let mut c = Counters::default();
    let (hit, capped) = trace_counted(&o, &ray, &opts, &mut c);
    let h = hit.expect("the ray hits the sphere");
    assert!(!capped && h.iterations > 3 && h.iterations == c.iterations);
    for cap in [1, h.iterations - 1] {
        let opts = TraceOptions {
            max_iterations: cap,
            ..opts
        };
        let mut c = Counters::default();
        assert_eq!(trace_counted(&o, &ray, &opts, &mut c), (None, true));
        assert_eq!(c.iterations, cap);
        assert_eq!(trace(&o, &ray, &opts), None);
    }
    let opts = TraceOptions {
        max_iterations: h.iterations,
        ..opts
    };
    assert_eq!(trace(&o, &ray, &opts), Some(h));
    assert_eq!(TraceOptions::default().max_iterations, MAX_ITERATIONS);
}

#[test]
fn empty_octree_always_misses() {
    let tree = generate(&VoxelSet::new(3, []), ShapeOptions::new(3));
    let o = layout(&tree, Transform::default()).unwrap();
    assert!(o.root.is_none());
    validate(&o).unwrap();
    let mut rng = Rng(9);
    let mut c = Counters::default();
    for _ in 0..1000 {
        let ray = random_ray(&mut rng, 3, &[]);
        assert_eq!(
            trace_counted(&o, &ray, &TraceOptions::default(), &mut c),
            (None, false)
        );
    }
    assert_eq!(c, Counters::default());
}

#[test]
fn degenerate_rays_never_nan_or_panic() {
    let o = build(&SPHERE, 6, false, None);
    let opts = TraceOptions::default();
    let specials = [
        0.0,
        -0.0,
        1.0,
        -1.0,
        1.5,
        2.0,
        1e-30,
        -1e-30,
        1e30,
        -1e30,
        3e38,
        -3e38,
        f32::MIN_POSITIVE,
        1e-7,
    ];
    let odd = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
    let mut rng = Rng(31);
    let pick = |rng: &mut Rng| specials[rng.below(specials.len() as u64) as usize];
    for i in 0..20_000 {
        let mut ray = Ray::new(
            Vec3::new(pick(&mut rng), pick(&mut rng), pick(&mut rng)),
            Vec3::new(pick(&mut rng), pick(&mut rng), pick(&mut rng)),
        );
        if i % 3 == 0 {
            ray.origin = rng.point_in(0.5, 2.5);
        }
        if i % 7 == 0 {
            ray.origin[rng.below(3) as usize] = odd[rng.below(3) as usize];
        }
        if i % 11 == 0 {
            ray.dir[rng.below(3) as usize] = odd[rng.below(3) as usize];
        }
        if i % 13 == 0 {
            ray.t_max = [f32::NAN, -1.0, 0.0, 1e-30][rng.below(4) as usize];
        }
        if i % 17 == 0 {
            ray.origin_size = pick(&mut rng);
            ray.dir_size = pick(&mut rng);
        }
        let mut c = Counters::default();
        let (hit, capped) = trace_counted(&o, &ray, &opts, &mut c);
        assert!(!capped, "{ray:?}");
        if let Some(h) = hit {
            assert!(
                h.t.is_finite() && h.t >= 0.0 && h.pos.is_finite(),
                "{ray:?} {h:?}"
            );
        }
    }
    // The zero direction: clamped to (±2^-23)^3, a legal ray.
    let ray = Ray::new(Vec3::splat(1.5), Vec3::ZERO);
    assert!(trace(&o, &ray, &opts).is_none_or(|h| h.t.is_finite()));
}

/// +0.0 and -0.0 pick opposite sides of a plane the origin lies on.
#[test]
fn signed_zero_picks_the_side() {
    // Two voxels at level 1: the -x half at (0,0,0) and the +x half at (1,0,0).
    let o = build(&VoxelSet::new(1, [[0, 0, 0], [1, 0, 0]]), 1, false, None);
    let opts = TraceOptions::default();
    for (dx, child) in [(0.0f32, 1u32), (-0.0, 0)] {
        let ray = Ray::new(Vec3::new(1.5, 1.25, 2.5), Vec3::new(dx, 0.0, -1.0));
        let h = trace(&o, &ray, &opts).expect("hit");
        assert_eq!((h.child, h.level, h.t), (child, 1, 1.0), "dx = {dx:?}");
    }
    // Starting inside a voxel: t = 0.
    let ray = Ray::new(Vec3::new(1.2, 1.3, 1.4), Vec3::new(0.3, -0.2, 0.1));
    let h = trace(&o, &ray, &opts).expect("hit");
    assert_eq!((h.t, h.child), (0.0, 0));
}

// ---------------------------------------------------------------------------------------------

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 256, failure_persistence: None, ..Default::default() })]

    /// Random small octrees (voxel sets, optionally a sphere with contours) and random rays:
    /// the traversal's first hit is the brute-force reference's voxel (or a tie within rounding).
    #[test]
    fn random_octrees_first_hit_matches_brute_force(
        level in 2u32..=6,
        coords in proptest::collection::vec((0u32..64, 0u32..64, 0u32..64), 1..48),
        with_sphere in proptest::bool::ANY,
        rays in proptest::collection::vec(((-1.0f32..4.0, -1.0f32..4.0, -1.0f32..4.0), (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0)), 1..32),
    ) {
        let octree = if with_sphere {
            build(&Sphere { center: DVec3::splat(0.5), radius: 0.1 + coords.len() as f64 / 120.0 }, level, true, None)
        } else {
            let n = 1u32 << level;
            build(&VoxelSet::new(level, coords.iter().map(|&(x, y, z)| [x % n, y % n, z % n])), level, false, None)
        };
        let reference = Reference { octree: &octree, contours: with_sphere, lod: u32::MAX };
        let opts = TraceOptions::default();
        let mut tally = Tally::default();
        for ((ox, oy, oz), (dx, dy, dz)) in rays {
            let d = Vec3::new(dx, dy, dz);
            if d.length_squared() < 1e-6 {
                continue;
            }
            check_ray(&reference, &Ray::new(Vec3::new(ox, oy, oz), d), &opts, &mut tally);
        }
    }
}
