//! Contours for the builder (paper §7.2): greedy, one slab per voxel.
//!
//! The voxel's current shape is its cube intersected with the slabs inherited from its nearest
//! ancestors. Candidate directions are the geometric normals of (a subset of) the triangles in
//! the voxel; each scores the overestimate of the shape along it, `max(poly_hi − geom_hi,
//! geom_lo − poly_lo) / |n|`, and the worst one gets a slab that tightly encloses the clipped
//! surface (conservative after quantisation, see `Contour::from_extent`). The vertices of the
//! resulting polyhedron act as probes: if all lie within the threshold of the surface, the voxel
//! needs neither a contour (when the inherited shape is already good) nor refinement.

use glam::DVec3;

use crate::contour::Contour;

use super::clip::Piece;

/// How many inherited slabs take part in a voxel's polyhedron.
pub const INHERITED: usize = 1;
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

    /// The same slab in the local coordinates of child `c` (x_parent = x_child / 2 + offset).
    pub fn to_child(self, c: u32) -> Slab {
        let s = DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * 2.0 - 1.0;
        let off = 0.25 * self.n.dot(s);
        Slab {
            n: self.n,
            lo: 2.0 * (self.lo - off),
            hi: 2.0 * (self.hi - off),
        }
    }
}

/// Vertices of the cube [-0.5, 0.5]^3 cut by `slabs` (empty if nothing is left).
///
/// Every vertex of the convex polytope lies on three of its planes: three cube faces (a
/// corner), two cube faces and a slab plane (on a cube edge), one cube face and two slab planes,
/// or three slab planes. Each case is enumerated directly and kept if it satisfies every plane.
pub fn polyhedron(slabs: &[Slab]) -> Vec<DVec3> {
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

/// What the shaper decided for one voxel.
pub struct Shaped {
    pub contour: Option<Contour>,
    /// The shape is still farther than the threshold from the surface somewhere.
    pub refine: bool,
}

/// Shape one voxel: `pieces` in unit coordinates, the voxel cube at `lo` with edge `size`,
/// `inherited` slabs in voxel-local coordinates, `threshold` in unit coordinates, `tri` gives a
/// triangle's unit-space corners and geometric normal. `probe_after` asks whether the shape with
/// the new slab still needs refinement (pointless for voxels of the deepest level, which then
/// report `refine` without probing).
pub fn shape(
    pieces: &[Piece],
    lo: DVec3,
    size: f64,
    inherited: &[Slab],
    threshold: f64,
    probe_after: bool,
    tri: &dyn Fn(u32) -> ([DVec3; 3], DVec3),
) -> Shaped {
    let centre = lo + DVec3::splat(size * 0.5);
    let local: Vec<DVec3> = pieces
        .iter()
        .flat_map(|p| p.verts().iter().map(|v| (*v - centre) / size))
        .collect();
    let mut tris: Vec<u32> = pieces.iter().map(|p| p.tri).collect();
    tris.dedup();
    let near = |x: DVec3| {
        let p = centre + x * size;
        tris.iter()
            .any(|&t| point_triangle_distance(p, tri(t).0) <= threshold)
    };
    let poly = polyhedron(inherited);
    if poly.iter().all(|&v| near(v)) {
        return Shaped {
            contour: None,
            refine: false,
        };
    }
    let step = tris.len().div_ceil(16).max(1);
    let mut best: Option<([i32; 3], f64, f64, f64)> = None;
    let mut seen: Vec<[i32; 3]> = Vec::new();
    for &t in tris.iter().step_by(step) {
        let Some(nq) = Contour::quantize_normal(tri(t).1.as_vec3()) else {
            continue;
        };
        if seen.contains(&nq) {
            continue;
        }
        seen.push(nq);
        let n = DVec3::new(nq[0] as f64, nq[1] as f64, nq[2] as f64);
        let (gl, gh) = local
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(n.dot(*v)), h.max(n.dot(*v)))
            });
        let (pl, ph) = poly
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                (l.min(n.dot(*v)), h.max(n.dot(*v)))
            });
        let score = (ph - gh).max(gl - pl) / n.length();
        if best.is_none_or(|b| score > b.1) {
            best = Some((nq, score, gl, gh));
        }
    }
    let Some((nq, _, gl, gh)) = best else {
        return Shaped {
            contour: None,
            refine: true,
        };
    };
    let contour = Contour::from_extent(nq, (gl - MARGIN) as f32, (gh + MARGIN) as f32);
    let Some(contour) = contour else {
        return Shaped {
            contour: None,
            refine: true,
        };
    };
    if !probe_after {
        return Shaped {
            contour: Some(contour),
            refine: true,
        };
    }
    let mut slabs = inherited.to_vec();
    slabs.push(Slab::from_contour(contour));
    let refine = !polyhedron(&slabs).iter().all(|&v| near(v));
    Shaped {
        contour: Some(contour),
        refine,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn to_child_keeps_points_inside() {
        let s = Slab {
            n: DVec3::new(31.0, 7.0, -3.0),
            lo: -4.0,
            hi: 6.0,
        };
        for c in 0..8u32 {
            let k = s.to_child(c);
            let off =
                DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * 0.5 - 0.25;
            for x in [DVec3::new(0.1, -0.3, 0.2), DVec3::new(-0.5, 0.5, 0.0)] {
                let parent = x * 0.5 + off;
                let v = s.n.dot(parent);
                let vc = k.n.dot(x);
                assert_eq!(
                    v >= s.lo && v <= s.hi,
                    vc >= k.lo - 1e-12 && vc <= k.hi + 1e-12
                );
            }
        }
    }

    #[test]
    fn distance_to_triangle() {
        let t = [DVec3::ZERO, DVec3::X, DVec3::Y];
        assert!((point_triangle_distance(DVec3::new(0.2, 0.2, 0.5), t) - 0.5).abs() < 1e-12);
        assert!((point_triangle_distance(DVec3::new(2.0, 0.0, 0.0), t) - 1.0).abs() < 1e-12);
    }
}
