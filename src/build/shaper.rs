//! Contours for the builder (paper §7.2): greedy, one slab per voxel.
//!
//! A voxel's shape is its cube intersected with every ancestor's slab ([`Polyhedron`]; a child
//! receives its parent's shape clipped to its octant). Candidate directions are the geometric
//! normals of (a subset of) the triangles in the voxel and the directions in the surface
//! perpendicular to the boundary edges that cross it (where an open surface ends inside the
//! voxel); each scores the overestimate of the shape along it, `max(poly_hi − geom_hi, geom_lo −
//! poly_lo) / |n|` (edge candidates at half weight, as in the reference builder), and the worst
//! one gets a slab that tightly encloses the clipped surface: whatever the direction, the slab
//! spans the extent of every clipped vertex, conservative after quantisation
//! (`Contour::from_extent`). The vertices of the resulting shape act as probes: if all lie
//! within the threshold of the surface, the voxel needs neither a contour (when the inherited
//! shape is already good) nor refinement.

use std::cell::RefCell;

use glam::DVec3;

use crate::contour::Contour;

use super::clip::Piece;

/// Weight of the boundary-edge candidates' scores against the triangle normals'.
const EDGE_WEIGHT: f64 = 0.5;
/// Margin added around the surface extent, in `n·x` units (about 1e-4 voxel): keeps the slab
/// conservative against the ray caster's f32 round-off.
const MARGIN: f64 = 4e-3;

/// A slab in voxel-local coordinates (cube [-0.5, 0.5]^3): `lo ≤ n·x ≤ hi`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Slab {
    pub n: DVec3,
    pub lo: f64,
    pub hi: f64,
}

impl Slab {
    pub fn from_contour(c: Contour) -> Slab {
        let n = c.normal();
        let (centre, half) = c.slab();
        Slab {
            n: DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64),
            lo: (centre - half) as f64,
            hi: (centre + half) as f64,
        }
    }

    /// Whether the slab cuts anything (more than rounding, 1e-6 in `n·x` units) off the convex
    /// hull of `points`.
    pub fn cuts(&self, points: &[DVec3]) -> bool {
        let (lo, hi) = extent(self.n, points);
        lo < self.lo - 1e-6 || hi > self.hi + 1e-6
    }
}

/// A convex polyhedron in voxel-local coordinates (inside the cube [-0.5, 0.5]^3) as a boundary
/// representation: vertices and faces (convex polygons of vertex indices in cyclic order), cut
/// plane by plane. Empty when nothing is left.
#[derive(Clone, Debug, Default)]
pub struct Polyhedron {
    /// Exactly the vertices of the faces.
    verts: Vec<DVec3>,
    /// The faces' vertex indices, face after face.
    index: Vec<u16>,
    /// Each face's range in `index`.
    faces: Vec<(u16, u16)>,
}

/// Buffers reused by every cut on a thread.
#[derive(Default)]
struct Scratch {
    /// The result of the last cut, swapped with the polyhedron cut.
    out: Polyhedron,
    side: Vec<f64>,
    class: Vec<i8>,
    /// New index of each old vertex (`u16::MAX`: cut away).
    remap: Vec<u16>,
    /// (edge, new vertex) of the edges that cross the plane.
    crossings: Vec<((u16, u16), u16)>,
    /// (pseudo-angle, vertex) around the cut.
    cap: Vec<(f64, u16)>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// The cube's faces; corner c lies at bit 0 → +x, bit 1 → +y, bit 2 → +z.
const CUBE_FACES: [[u16; 4]; 6] = [
    [0, 2, 6, 4],
    [1, 3, 7, 5],
    [0, 1, 5, 4],
    [2, 3, 7, 6],
    [0, 1, 3, 2],
    [4, 5, 7, 6],
];

impl Polyhedron {
    /// The cube [-0.5, 0.5]^3.
    pub fn cube() -> Polyhedron {
        let verts = (0..8)
            .map(|c| DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) - 0.5)
            .collect();
        Polyhedron {
            verts,
            index: CUBE_FACES.concat(),
            faces: (0..6).map(|f| (4 * f, 4)).collect(),
        }
    }

    /// The cube cut by `slabs`.
    pub fn of(slabs: &[Slab]) -> Polyhedron {
        let mut p = Polyhedron::cube();
        for s in slabs {
            p.clip(s);
        }
        p
    }

    /// The vertices (empty if nothing is left).
    pub fn vertices(&self) -> &[DVec3] {
        &self.verts
    }

    /// Cut by the slab `s.lo ≤ n·x ≤ s.hi`.
    pub fn clip(&mut self, s: &Slab) {
        self.clip_half(s.n, s.hi);
        self.clip_half(-s.n, -s.lo);
    }

    /// The part inside child `c`'s octant, in the child's local coordinates (`x_child = 2·x −
    /// s/2`, with `s_i = ±1` the side of child bit i).
    pub fn octant(&self, c: u32) -> Polyhedron {
        self.octants(1 << c)[c as usize]
            .take()
            .expect("the octant asked for")
    }

    /// [`Polyhedron::octant`] of every child in `mask`, sharing the cuts: the halves along x,
    /// then their halves along y, then z.
    pub fn octants(&self, mask: u8) -> [Option<Polyhedron>; 8] {
        let mut out: [Option<Polyhedron>; 8] = Default::default();
        let wanted = |bits: u32, levels: u32| {
            (0..8).any(|c| mask >> c & 1 != 0 && c & ((1 << levels) - 1) == bits)
        };
        for x in 0..2 {
            if !wanted(x, 1) {
                continue;
            }
            let px = self.half(0, x);
            for y in 0..2 {
                if !wanted(x | y << 1, 2) {
                    continue;
                }
                let py = px.half(1, y);
                for z in 0..2 {
                    let c = x | y << 1 | z << 2;
                    if mask >> c & 1 == 0 {
                        continue;
                    }
                    let mut p = py.half(2, z);
                    let s = DVec3::new(x as f64, y as f64, z as f64) * 2.0 - 1.0;
                    for v in &mut p.verts {
                        *v = *v * 2.0 - s * 0.5;
                    }
                    out[c as usize] = Some(p);
                }
            }
        }
        out
    }

    /// The part with `x[axis] ≥ 0` (`upper` = 1) or `≤ 0` (0).
    fn half(&self, axis: usize, upper: u32) -> Polyhedron {
        let mut n = DVec3::ZERO;
        n[axis] = if upper == 1 { -1.0 } else { 1.0 };
        let mut out = Polyhedron {
            verts: Vec::with_capacity(self.verts.len() + 8),
            index: Vec::with_capacity(self.index.len() + 16),
            faces: Vec::with_capacity(self.faces.len() + 2),
        };
        if SCRATCH.with_borrow_mut(|t| self.clip_half_into(n, 0.0, &mut out, t)) {
            out
        } else {
            self.clone()
        }
    }

    /// Keep the part with `n·x ≤ d` (vertices within a rounding tolerance of the plane count
    /// as inside) and close the cut with a new face.
    fn clip_half(&mut self, n: DVec3, d: f64) {
        SCRATCH.with_borrow_mut(|t| {
            let mut out = std::mem::take(&mut t.out);
            if self.clip_half_into(n, d, &mut out, t) {
                std::mem::swap(self, &mut out);
            }
            t.out = out;
        });
    }

    /// [`Polyhedron::clip_half`] of `self` written to `out`; false (and `out` untouched) when
    /// the plane cuts nothing off.
    fn clip_half_into(&self, n: DVec3, d: f64, out: &mut Polyhedron, t: &mut Scratch) -> bool {
        let eps = 1e-9 * (1.0 + n.length());
        // Per vertex: its signed distance and side, −1 inside, 0 on the plane, 1 outside.
        t.side.clear();
        t.class.clear();
        let mut outside = 0;
        for &p in &self.verts {
            let s = n.dot(p) - d;
            let class = (s > eps) as i8 - (s < -eps) as i8;
            outside += (class > 0) as usize;
            t.side.push(s);
            t.class.push(class);
        }
        if outside == 0 {
            return false;
        }
        out.verts.clear();
        out.index.clear();
        out.faces.clear();
        if outside == self.verts.len() {
            return true;
        }
        t.remap.clear();
        t.cap.clear();
        for (&p, &class) in self.verts.iter().zip(&t.class) {
            if class <= 0 {
                let v = out.verts.len() as u16;
                t.remap.push(v);
                out.verts.push(p);
                if class == 0 {
                    t.cap.push((0.0, v));
                }
            } else {
                t.remap.push(u16::MAX);
            }
        }
        t.crossings.clear();
        if self.faces.is_empty() {
            // A segment (or a point): what flat slabs leave. Its vertices are collinear, so
            // the crossings of all pairs are the points where the plane cuts it.
            for a in 0..self.verts.len() {
                for b in a + 1..self.verts.len() {
                    if t.class[a] * t.class[b] < 0 {
                        let (sa, sb) = (t.side[a], t.side[b]);
                        let p = self.verts[a] + (self.verts[b] - self.verts[a]) * (sa / (sa - sb));
                        if !out.verts.iter().any(|q| q.distance_squared(p) < 1e-20) {
                            out.verts.push(p);
                        }
                    }
                }
            }
            return true;
        }
        for &(start, len) in &self.faces {
            let f = &self.index[start as usize..(start + len) as usize];
            let (lo, hi) = f.iter().fold((1i8, -1i8), |(lo, hi), &a| {
                let c = t.class[a as usize];
                (lo.min(c), hi.max(c))
            });
            if lo > 0 {
                continue;
            }
            let first = out.index.len();
            if hi <= 0 {
                out.index.extend(f.iter().map(|&a| t.remap[a as usize]));
                out.faces.push((first as u16, len));
                continue;
            }
            let mut a = f[f.len() - 1];
            for &b in f {
                // The edge from a to b: the crossing point if it crosses, then b if kept.
                let (ca, cb) = (t.class[a as usize], t.class[b as usize]);
                if ca * cb < 0 {
                    let key = (a.min(b), a.max(b));
                    let v = match t.crossings.iter().find(|(e, _)| *e == key) {
                        Some(&(_, v)) => v,
                        None => {
                            let (sa, sb) = (t.side[a as usize], t.side[b as usize]);
                            let (pa, pb) = (self.verts[a as usize], self.verts[b as usize]);
                            let v = out.verts.len() as u16;
                            out.verts.push(pa + (pb - pa) * (sa / (sa - sb)));
                            t.crossings.push((key, v));
                            t.cap.push((0.0, v));
                            v
                        }
                    };
                    out.index.push(v);
                }
                if cb <= 0 {
                    out.index.push(t.remap[b as usize]);
                }
                a = b;
            }
            if out.index.len() - first >= 3 {
                out.faces
                    .push((first as u16, (out.index.len() - first) as u16));
            } else {
                out.index.truncate(first);
            }
        }
        if t.cap.len() >= 3 {
            // Order the cut's vertices around their centroid, in the plane (by pseudo-angle).
            let c = t
                .cap
                .iter()
                .map(|&(_, i)| out.verts[i as usize])
                .sum::<DVec3>()
                / t.cap.len() as f64;
            let u = n.any_orthonormal_vector();
            let w = n.normalize().cross(u);
            for e in t.cap.iter_mut() {
                let p = out.verts[e.1 as usize] - c;
                let (x, y) = (p.dot(u), p.dot(w));
                let r = x / (x.abs() + y.abs()).max(1e-300);
                e.0 = if y >= 0.0 { 1.0 - r } else { 3.0 + r };
            }
            t.cap.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            out.faces.push((out.index.len() as u16, t.cap.len() as u16));
            out.index.extend(t.cap.iter().map(|e| e.1));
        }
        true
    }
}

/// Vertices of the cube [-0.5, 0.5]^3 cut by `slabs` (empty if nothing is left).
pub fn polyhedron(slabs: &[Slab]) -> Vec<DVec3> {
    Polyhedron::of(slabs).vertices().to_vec()
}

/// Distance from `p` to the triangle `t` (Ericson's closest point).
pub fn point_triangle_distance(p: DVec3, t: [DVec3; 3]) -> f64 {
    let [a, b, c] = t;
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return p.distance(a);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return p.distance(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return p.distance(a + ab * (d1 / (d1 - d3)));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return p.distance(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return p.distance(a + ac * (d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return p.distance(b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = 1.0 / (va + vb + vc);
    p.distance(a + ab * (vb * denom) + ac * (vc * denom))
}

/// What the shaper needs to know of one input triangle (unit coordinates).
#[derive(Clone, Copy, Debug)]
pub struct ShaperTriangle {
    pub corners: [DVec3; 3],
    /// Unit geometric normal (zero for a degenerate triangle).
    pub normal: DVec3,
    /// Bit i: the edge from corner i to corner (i + 1) % 3 is a boundary edge of the surface
    /// (no other triangle shares it).
    pub boundary: u8,
}

/// What the shaper decided for one voxel.
pub struct Shaped {
    pub contour: Option<Contour>,
    /// The shape is still farther than the threshold from the surface somewhere.
    pub refine: bool,
    /// The voxel's shape: the inherited one cut by the contour (left uncut for voxels of the
    /// deepest level, which have no children to inherit it).
    pub shape: Polyhedron,
}

/// Most triangles whose normals are tried as candidate directions per voxel.
const NORMAL_CANDIDATES: usize = 16;
/// Most boundary edges whose in-surface perpendiculars are tried per voxel.
const EDGE_CANDIDATES: usize = 8;

/// Whether the segment `a..b` meets the cube `[lo − eps, hi + eps]^3`.
fn segment_meets_box(a: DVec3, b: DVec3, lo: DVec3, hi: DVec3) -> bool {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for i in 0..3 {
        if d[i].abs() < 1e-300 {
            if a[i] < lo[i] || a[i] > hi[i] {
                return false;
            }
            continue;
        }
        let (mut u, mut v) = ((lo[i] - a[i]) / d[i], (hi[i] - a[i]) / d[i]);
        if u > v {
            std::mem::swap(&mut u, &mut v);
        }
        t0 = t0.max(u);
        t1 = t1.min(v);
        if t0 > t1 {
            return false;
        }
    }
    true
}

/// Candidate slab directions of a voxel, quantised, each with its score weight: the geometric
/// normals of (a subset of) its triangles, weight 1, and the directions in the surface
/// perpendicular to the boundary edges that pass through the voxel (normal × edge), weight
/// `EDGE_WEIGHT`. A slab is the same for `n` and `−n`, so one sign of each stands for both.
fn candidates(
    tris: &[u32],
    lo: DVec3,
    size: f64,
    tri: &dyn Fn(u32) -> ShaperTriangle,
) -> Vec<([i32; 3], f64)> {
    let mut out: Vec<([i32; 3], f64)> = Vec::new();
    let add = |d: DVec3, w: f64, out: &mut Vec<([i32; 3], f64)>| {
        let Some(q) = Contour::quantize_normal(d.as_vec3()) else {
            return;
        };
        let neg = q.map(|c| -c);
        if !out.iter().any(|(c, _)| *c == q || *c == neg) {
            out.push((q, w));
        }
    };
    let step = tris.len().div_ceil(NORMAL_CANDIDATES).max(1);
    for &t in tris.iter().step_by(step) {
        add(tri(t).normal, 1.0, &mut out);
    }
    let eps = size * 1e-6;
    let (blo, bhi) = (lo - eps, lo + DVec3::splat(size + eps));
    let mut edges = 0;
    for &t in tris {
        let info = tri(t);
        if info.boundary == 0 {
            continue;
        }
        for i in 0..3 {
            if info.boundary >> i & 1 == 0 {
                continue;
            }
            let (a, b) = (info.corners[i], info.corners[(i + 1) % 3]);
            if !segment_meets_box(a, b, blo, bhi) {
                continue;
            }
            add(info.normal.cross(b - a), EDGE_WEIGHT, &mut out);
            edges += 1;
            if edges == EDGE_CANDIDATES {
                return out;
            }
        }
    }
    out
}

/// Extent `(min, max)` of `n·v` over `points`.
fn extent(n: DVec3, points: &[DVec3]) -> (f64, f64) {
    points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(n.dot(*v)), h.max(n.dot(*v)))
        })
}

/// Shape one voxel: `pieces` in unit coordinates, the voxel cube at `lo` with edge `size`,
/// `inherited` its shape so far (its cube cut by every ancestor's slab, in voxel-local
/// coordinates), `threshold` in unit coordinates; `tri` describes an input triangle.
/// `probe_after` asks whether the shape with the new slab still needs refinement (pointless for
/// voxels of the deepest level, which then report `refine` without probing).
///
/// The contour is omitted when the inherited shape is already within the threshold (no
/// refinement either) and when the best slab, once quantised, would cut nothing off the
/// inherited shape (refinement then decides alone): the voxel's shape stays the same without
/// its 4 bytes.
pub fn shape(
    pieces: &[Piece],
    lo: DVec3,
    size: f64,
    inherited: Polyhedron,
    threshold: f64,
    probe_after: bool,
    tri: &dyn Fn(u32) -> ShaperTriangle,
) -> Shaped {
    let centre = lo + DVec3::splat(size * 0.5);
    let local: Vec<DVec3> = pieces
        .iter()
        .flat_map(|p| p.verts().iter().map(|v| (*v - centre) / size))
        .collect();
    let mut tris: Vec<u32> = pieces.iter().map(|p| p.tri).collect();
    tris.dedup();
    let corners: Vec<[DVec3; 3]> = tris.iter().map(|&t| tri(t).corners).collect();
    let near = |x: &DVec3| {
        let p = centre + *x * size;
        corners
            .iter()
            .any(|&t| point_triangle_distance(p, t) <= threshold)
    };
    let mut shape = inherited;
    let poly = shape.vertices();
    if poly.iter().all(near) {
        return Shaped {
            contour: None,
            refine: false,
            shape,
        };
    }
    let mut best: Option<([i32; 3], f64, f64, f64)> = None;
    for (nq, weight) in candidates(&tris, lo, size, tri) {
        let n = DVec3::new(nq[0] as f64, nq[1] as f64, nq[2] as f64);
        let (gl, gh) = extent(n, &local);
        let (pl, ph) = extent(n, poly);
        let score = (ph - gh).max(gl - pl) / n.length() * weight;
        if best.is_none_or(|b| score > b.1) {
            best = Some((nq, score, gl, gh));
        }
    }
    let slab = best
        .and_then(|(nq, _, gl, gh)| {
            Contour::from_extent(nq, (gl - MARGIN) as f32, (gh + MARGIN) as f32)
        })
        .map(|k| (k, Slab::from_contour(k)))
        .filter(|(_, s)| s.cuts(poly));
    let Some((contour, slab)) = slab else {
        return Shaped {
            contour: None,
            refine: true,
            shape,
        };
    };
    if !probe_after {
        // No child will inherit the shape: leave it uncut.
        return Shaped {
            contour: Some(contour),
            refine: true,
            shape,
        };
    }
    shape.clip(&slab);
    let refine = !shape.vertices().iter().all(near);
    Shaped {
        contour: Some(contour),
        refine,
        shape,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Vertices of the cube [-0.5, 0.5]^3 cut by `slabs` (empty if nothing is left).
    ///
    /// Every vertex of the convex polytope lies on three of its planes: three cube faces (a
    /// corner), two cube faces and a slab plane (on a cube edge), one cube face and two slab planes,
    /// or three slab planes. Each case is enumerated directly and kept if it satisfies every plane.
    fn polyhedron_by_enumeration(slabs: &[Slab]) -> Vec<DVec3> {
        // Slab planes as n·x = d.
        let planes: Vec<(DVec3, f64)> = slabs
            .iter()
            .flat_map(|s| [(s.n, s.lo), (s.n, s.hi)])
            .collect();
        let tol = |n: DVec3| 1e-9 * (1.0 + n.length());
        let inside = |p: DVec3| {
            p.abs().max_element() <= 0.5 + 1e-9
                && slabs.iter().all(|s| {
                    let v = s.n.dot(p);
                    let t = tol(s.n);
                    v >= s.lo - t && v <= s.hi + t
                })
        };
        let mut out: Vec<DVec3> = Vec::with_capacity(16);
        let push = |p: DVec3, out: &mut Vec<DVec3>| {
            if p.is_finite() && inside(p) && !out.iter().any(|q| q.distance_squared(p) < 1e-20) {
                out.push(p);
            }
        };
        // Corners.
        for c in 0..8 {
            let p = DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) - 0.5;
            push(p, &mut out);
        }
        for (i, &(n, d)) in planes.iter().enumerate() {
            // On a cube edge: axis a free, the other two at ±0.5.
            for a in 0..3 {
                if n[a].abs() < 1e-12 {
                    continue;
                }
                let (b, c) = ((a + 1) % 3, (a + 2) % 3);
                for e in 0..4 {
                    let mut p = DVec3::ZERO;
                    p[b] = if e & 1 == 0 { -0.5 } else { 0.5 };
                    p[c] = if e & 2 == 0 { -0.5 } else { 0.5 };
                    p[a] = (d - n[b] * p[b] - n[c] * p[c]) / n[a];
                    push(p, &mut out);
                }
            }
            for (j, &(m, e)) in planes.iter().enumerate().skip(i + 1) {
                // On a cube face: axis a fixed at ±0.5, two slab planes.
                let line = n.cross(m);
                if line.length_squared() < 1e-18 {
                    continue;
                }
                for a in 0..3 {
                    let (b, c) = ((a + 1) % 3, (a + 2) % 3);
                    let det = n[b] * m[c] - n[c] * m[b];
                    if det.abs() < 1e-12 {
                        continue;
                    }
                    for side in [-0.5, 0.5] {
                        let (r1, r2) = (d - n[a] * side, e - m[a] * side);
                        let mut p = DVec3::ZERO;
                        p[a] = side;
                        p[b] = (r1 * m[c] - r2 * n[c]) / det;
                        p[c] = (n[b] * r2 - m[b] * r1) / det;
                        push(p, &mut out);
                    }
                }
                // Three slab planes.
                for &(k, f) in planes.iter().skip(j + 1) {
                    let det = n.dot(m.cross(k));
                    if det.abs() < 1e-12 {
                        continue;
                    }
                    let p = (m.cross(k) * d + k.cross(n) * e + n.cross(m) * f) / det;
                    push(p, &mut out);
                }
            }
        }
        out
    }

    #[test]
    fn clipping_finds_the_vertices_that_enumeration_finds() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut nonempty = 0;
        for case in 0..2000 {
            let count = 1 + case % 5;
            let slabs: Vec<Slab> = (0..count)
                .map(|_| {
                    let mut n = DVec3::new(rnd(), rnd(), rnd()) * 62.0 - 31.0;
                    n = n.round();
                    // Axis-aligned and diagonal normals now and then: the degenerate cases.
                    if rnd() < 0.2 {
                        n = DVec3::new(31.0, 0.0, 0.0);
                    } else if rnd() < 0.1 {
                        n = DVec3::splat(31.0);
                    }
                    let r = 0.5 * n.abs().element_sum();
                    let (a, mut b) = ((rnd() * 2.0 - 1.0) * r, (rnd() * 2.0 - 1.0) * r);
                    if rnd() < 0.1 {
                        // A flat slab (T = 0): the shape is a polygon.
                        b = a;
                    }
                    Slab {
                        n,
                        lo: a.min(b),
                        hi: a.max(b),
                    }
                })
                .collect();
            let got = polyhedron(&slabs);
            let want = polyhedron_by_enumeration(&slabs);
            let covers = |a: &[DVec3], b: &[DVec3]| {
                a.iter()
                    .all(|p| b.iter().any(|q| q.distance_squared(*p) < 1e-12))
            };
            assert!(
                covers(&got, &want) && covers(&want, &got),
                "case {case}: {slabs:?}\nclipped {got:?}\nenumerated {want:?}"
            );
            nonempty += !got.is_empty() as usize;
        }
        assert!(nonempty > 500, "{nonempty} non-empty cases");
    }

    #[test]
    fn cube_has_eight_vertices_and_a_slab_cuts_it() {
        assert_eq!(polyhedron(&[]).len(), 8);
        let s = Slab {
            n: DVec3::Z * 31.0,
            lo: -1.0,
            hi: 1.0,
        };
        let p = polyhedron(&[s]);
        assert_eq!(p.len(), 8);
        assert!(p.iter().all(|v| v.z.abs() <= 1.0 / 31.0 + 1e-12));
    }

    #[test]
    fn a_diagonal_slab_cuts_corners() {
        let n = DVec3::new(31.0, 31.0, 31.0);
        let p = polyhedron(&[Slab {
            n,
            lo: -10.0,
            hi: 10.0,
        }]);
        assert!(p
            .iter()
            .all(|v| n.dot(*v) >= -10.0 - 1e-9 && n.dot(*v) <= 10.0 + 1e-9));
        assert!(p.iter().all(|v| v.abs().max_element() <= 0.5 + 1e-12));
        // Every cube corner is cut away: two hexagons, one on each plane.
        assert_eq!(p.len(), 12);
        assert!(polyhedron(&[Slab {
            n: DVec3::X * 31.0,
            lo: 20.0,
            hi: 30.0
        }])
        .is_empty());
    }

    /// The slab of a parent in child `c`'s local coordinates.
    fn slab_in_child(s: Slab, c: u32) -> Slab {
        let side = DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * 2.0 - 1.0;
        let off = 0.25 * s.n.dot(side);
        Slab {
            n: s.n,
            lo: 2.0 * (s.lo - off),
            hi: 2.0 * (s.hi - off),
        }
    }

    #[test]
    fn an_octant_is_the_childs_cube_cut_by_the_parents_slabs() {
        let slabs = [
            Slab {
                n: DVec3::new(31.0, 7.0, -3.0),
                lo: -4.0,
                hi: 6.0,
            },
            Slab {
                n: DVec3::new(-5.0, 31.0, 12.0),
                lo: -20.0,
                hi: 1.5,
            },
        ];
        let parent = Polyhedron::of(&slabs);
        for c in 0..8 {
            let got = parent.octant(c);
            let child: Vec<Slab> = slabs.iter().map(|s| slab_in_child(*s, c)).collect();
            let want = polyhedron_by_enumeration(&child);
            assert_eq!(got.vertices().len(), want.len(), "child {c}");
            for v in got.vertices() {
                assert!(
                    want.iter().any(|w| w.distance_squared(*v) < 1e-12),
                    "child {c}: {v}"
                );
            }
            // Grandchildren too: the cut goes on level after level.
            let grand: Vec<Slab> = child.iter().map(|s| slab_in_child(*s, 7 - c)).collect();
            let want = polyhedron_by_enumeration(&grand);
            assert_eq!(
                got.octant(7 - c).vertices().len(),
                want.len(),
                "grandchild {c}"
            );
        }
    }

    /// One triangle of the plane z = 0.1 (voxel-local: the voxel is the cube [-0.5, 0.5]^3 of
    /// size 1) whose edge x = 0.15 crosses the voxel and is a boundary edge; the rest of the
    /// voxel holds no surface.
    fn half_plane() -> (Piece, ShaperTriangle) {
        let corners = [
            DVec3::new(0.15, -3.0, 0.1),
            DVec3::new(0.15, 3.0, 0.1),
            DVec3::new(-5.0, 0.0, 0.1),
        ];
        let info = ShaperTriangle {
            corners,
            normal: DVec3::Z,
            boundary: 0b001,
        };
        // The part inside the cube [-0.5, 0.5]^3.
        let mut piece = Piece::triangle(0, corners);
        for axis in 0..3 {
            for (at, keep_high) in [(-0.5, true), (0.5, false)] {
                let (lo, hi) = piece.split(axis, at, 0.0);
                piece = if keep_high { hi } else { lo }.unwrap();
            }
        }
        (piece, info)
    }

    #[test]
    fn a_boundary_edge_gives_a_slab_across_the_surface() {
        let (piece, info) = half_plane();
        // The inherited shape already hugs the plane (a thin z slab), but reaches past the edge.
        let inherited = Polyhedron::of(&[Slab {
            n: DVec3::new(0.0, 0.0, 31.0),
            lo: 31.0 * 0.1 - 0.01,
            hi: 31.0 * 0.1 + 0.01,
        }]);
        let s = shape(
            std::slice::from_ref(&piece),
            DVec3::splat(-0.5),
            1.0,
            inherited.clone(),
            0.05,
            true,
            &|_| info,
        );
        let k = s.contour.expect("a contour");
        let n = k.normal();
        assert_eq!((n[0].abs(), n[1], n[2]), (31, 0, 0), "{n:?}");
        // It encloses the surface and cuts the shape off at the edge: no refinement needed.
        for v in piece.verts() {
            assert!(k.contains(v.as_vec3(), 0.0), "{v}");
        }
        assert!(!s.refine);
        assert!(s.shape.vertices().iter().all(|v| v.x <= 0.15 + 0.02));
        // Without the boundary flag only the plane's normal is a candidate: its slab cuts
        // nothing off the inherited shape, so there is no contour, and the voxel refines.
        let interior = ShaperTriangle {
            boundary: 0,
            ..info
        };
        let s = shape(
            &[piece],
            DVec3::splat(-0.5),
            1.0,
            inherited,
            0.05,
            true,
            &|_| interior,
        );
        assert!(s.contour.is_none() && s.refine);
    }

    #[test]
    fn distance_to_triangle() {
        let t = [DVec3::ZERO, DVec3::X, DVec3::Y];
        assert!((point_triangle_distance(DVec3::new(0.2, 0.2, 0.5), t) - 0.5).abs() < 1e-12);
        assert!((point_triangle_distance(DVec3::new(2.0, 0.0, 0.0), t) - 1.0).abs() < 1e-12);
    }
}
