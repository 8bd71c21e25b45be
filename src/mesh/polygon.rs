//! Exact triangulation of polygons with more than three vertices (OBJ faces, PLY
//! `vertex_indices` lists).
//!
//! A polygon is projected onto its best-fit plane (the plane perpendicular to its Newell normal,
//! which is also defined for non-planar polygons) and triangulated there:
//!
//! * **Convex** polygons (every turn in the projection strictly to the same side) keep the fan
//!   from the first vertex: for them the fan is exact and it is what the readers have always
//!   produced, so existing inputs give the same triangles.
//! * Other **simple** polygons get a constrained Delaunay triangulation (`spade`) with the
//!   boundary edges as constraints; only the triangles inside the polygon are kept (even-odd
//!   test of each triangle's centroid). The result covers exactly the polygon: its area equals
//!   the polygon's (checked) and no triangle reaches outside it.
//! * **Self-intersecting** polygons (a boundary edge crosses another, or a vertex repeats in
//!   the projection) and **degenerate** ones (zero Newell normal: all vertices on a line, or a
//!   figure-eight whose halves cancel) cannot be triangulated exactly. They fall back to the fan
//!   from the first vertex, as before, and the reader warns (with the face's number) and counts
//!   them in [`super::LoadReport::polygons_fallback`].
//!
//! Triangles keep the polygon's winding (counter-clockwise seen from the side the Newell normal
//! points to, which is the side the polygon's vertex order is counter-clockwise from).

use glam::{DVec2, DVec3};
use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};

/// How a polygon was triangulated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Outcome {
    /// A triangle, passed through.
    Triangle,
    /// Convex: fan from the first vertex.
    Convex,
    /// Non-convex simple polygon: constrained Delaunay triangulation.
    Exact,
    /// Self-intersecting or degenerate: fan from the first vertex (the documented fallback).
    Fallback(&'static str),
}

/// Newell normal of a polygon (not normalised; its length is twice the projected area).
pub(crate) fn newell_normal(p: &[DVec3]) -> DVec3 {
    let o = p[0];
    let mut n = DVec3::ZERO;
    for i in 0..p.len() {
        let (a, b) = (p[i] - o, p[(i + 1) % p.len()] - o);
        n += DVec3::new(
            (a.y - b.y) * (a.z + b.z),
            (a.z - b.z) * (a.x + b.x),
            (a.x - b.x) * (a.y + b.y),
        );
    }
    n
}

fn fan(idx: &[u32], out: &mut Vec<[u32; 3]>) {
    for k in 1..idx.len() - 1 {
        out.push([idx[0], idx[k], idx[k + 1]]);
    }
}

/// Twice the signed area of a 2D polygon (positive when counter-clockwise).
fn area2(q: &[DVec2]) -> f64 {
    (0..q.len())
        .map(|i| q[i].perp_dot(q[(i + 1) % q.len()]))
        .sum()
}

/// Even-odd point-in-polygon test.
fn inside(q: &[DVec2], p: DVec2) -> bool {
    let mut c = false;
    let mut j = q.len() - 1;
    for i in 0..q.len() {
        let (a, b) = (q[i], q[j]);
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            c = !c;
        }
        j = i;
    }
    c
}

/// Triangulates the polygon `idx` (indices into `positions`, all in range, at least three),
/// appending the triangles to `out`.
pub(crate) fn triangulate(positions: &[DVec3], idx: &[u32], out: &mut Vec<[u32; 3]>) -> Outcome {
    if idx.len() == 3 {
        out.push([idx[0], idx[1], idx[2]]);
        return Outcome::Triangle;
    }
    let p: Vec<DVec3> = idx.iter().map(|&i| positions[i as usize]).collect();
    let n = newell_normal(&p);
    if !(n.length_squared() > 0.0 && n.is_finite()) {
        fan(idx, out);
        return Outcome::Fallback("degenerate (zero area or all vertices on a line)");
    }
    let n = n.normalize();
    let u = n.any_orthonormal_vector();
    let v = n.cross(u);
    let o = p[0];
    let q: Vec<DVec2> = p
        .iter()
        .map(|&x| DVec2::new((x - o).dot(u), (x - o).dot(v)))
        .collect();
    // Strictly convex and counter-clockwise in the plane: the fan is exact.
    let convex = (0..q.len()).all(|i| {
        let (a, b, c) = (q[i], q[(i + 1) % q.len()], q[(i + 2) % q.len()]);
        (b - a).perp_dot(c - b) > 0.0
    });
    let total = area2(&q);
    if convex && total > 0.0 {
        // A convex polygon turns once: the turns' sum tells a star pentagram from a pentagon.
        let mut turning = 0.0;
        for i in 0..q.len() {
            let (a, b, c) = (q[i], q[(i + 1) % q.len()], q[(i + 2) % q.len()]);
            turning += (b - a).angle_to(c - b);
        }
        if (turning - std::f64::consts::TAU).abs() < 1e-6 {
            fan(idx, out);
            return Outcome::Convex;
        }
    }
    match cdt(&q) {
        Some(tris) => {
            out.extend(tris.iter().map(|t| t.map(|k| idx[k])));
            Outcome::Exact
        }
        None => {
            fan(idx, out);
            Outcome::Fallback("self-intersecting")
        }
    }
}

/// Constrained Delaunay triangulation of a simple counter-clockwise-or-clockwise 2D polygon;
/// triangles as corner numbers, counter-clockwise. `None` when the polygon is not simple.
fn cdt(q: &[DVec2]) -> Option<Vec<[usize; 3]>> {
    let total = area2(q);
    if total == 0.0 || !total.is_finite() {
        return None;
    }
    let mut t: ConstrainedDelaunayTriangulation<Point2<f64>> =
        ConstrainedDelaunayTriangulation::new();
    let mut handles = Vec::with_capacity(q.len());
    for c in q {
        let h = t.insert(Point2::new(c.x, c.y)).ok()?;
        handles.push(h);
    }
    if t.num_vertices() != q.len() {
        return None; // two corners at one point
    }
    // No corner was merged, so the vertex handles number the corners in insertion order.
    let corner = |v: spade::handles::FixedVertexHandle| v.index();
    for i in 0..q.len() {
        let (a, b) = (handles[i], handles[(i + 1) % q.len()]);
        if !t.can_add_constraint(a, b) || t.try_add_constraint(a, b).is_empty() {
            return None;
        }
    }
    let mut tris = Vec::new();
    let mut kept = 0.0;
    for f in t.inner_faces() {
        let vs = f.vertices().map(|v| corner(v.fix()));
        let [a, b, c] = vs.map(|k| q[k]);
        if inside(q, (a + b + c) / 3.0) {
            kept += (b - a).perp_dot(c - a);
            // spade's faces are counter-clockwise; a clockwise polygon keeps its winding.
            tris.push(if total > 0.0 {
                vs
            } else {
                [vs[0], vs[2], vs[1]]
            });
        }
    }
    // A boundary edge split by a corner lying on it, or rounding, would show here.
    if (kept - total.abs()).abs() > 1e-9 * total.abs() {
        return None;
    }
    Some(tris)
}
