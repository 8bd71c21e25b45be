//! Conservative clipping of triangles to voxel cubes.
//!
//! A piece is the part of one triangle inside a voxel, a convex polygon of at most 9 vertices
//! in unit-cube coordinates (f64). Splitting a piece at a cube mid-plane keeps every point within
//! `eps` of the plane on both sides, so no voxel that a triangle touches is lost to rounding.

use glam::DVec3;

/// Most vertices a triangle clipped by the 6 faces of a cube can have.
pub const MAX_VERTS: usize = 9;

/// One triangle's part inside a voxel.
#[derive(Clone, Debug)]
pub struct Piece {
    pub tri: u32,
    pub n: u8,
    pub v: [DVec3; MAX_VERTS],
}

impl Piece {
    pub fn triangle(tri: u32, p: [DVec3; 3]) -> Self {
        let mut v = [DVec3::ZERO; MAX_VERTS];
        v[..3].copy_from_slice(&p);
        Piece { tri, n: 3, v }
    }

    pub fn verts(&self) -> &[DVec3] {
        &self.v[..self.n as usize]
    }

    /// Whether the two are the same polygon bit for bit (the triangle, the vertices in order).
    pub fn same_as(&self, other: &Piece) -> bool {
        let bits = |v: &DVec3| v.to_array().map(f64::to_bits);
        self.tri == other.tri
            && self.n == other.n
            && self
                .verts()
                .iter()
                .zip(other.verts())
                .all(|(a, b)| bits(a) == bits(b))
    }

    /// Area and centroid of the polygon (a fan from vertex 0).
    pub fn area_centroid(&self) -> (f64, DVec3) {
        let v = self.verts();
        let mut area = 0.0;
        let mut c = DVec3::ZERO;
        for i in 1..v.len().saturating_sub(1) {
            let a = (v[i] - v[0]).cross(v[i + 1] - v[0]).length() * 0.5;
            area += a;
            c += (v[0] + v[i] + v[i + 1]) * (a / 3.0);
        }
        if area > 0.0 {
            (area, c / area)
        } else {
            let mean = v.iter().copied().sum::<DVec3>() / v.len().max(1) as f64;
            (0.0, mean)
        }
    }

    /// The part with `sign·(p[axis] − at) ≤ eps`, or `None` when nothing is left.
    fn clip(&self, axis: usize, at: f64, sign: f64, eps: f64) -> Option<Piece> {
        let v = self.verts();
        let mut d = [0.0f64; MAX_VERTS];
        for (x, p) in d.iter_mut().zip(v) {
            *x = sign * (p[axis] - at) - eps;
        }
        let d = &d[..v.len()];
        if d.iter().all(|&x| x <= 0.0) {
            return Some(self.clone());
        }
        if d.iter().all(|&x| x > 0.0) {
            return None;
        }
        let mut out = Piece {
            tri: self.tri,
            n: 0,
            v: [DVec3::ZERO; MAX_VERTS],
        };
        let mut push = |p: DVec3| {
            if (out.n as usize) < MAX_VERTS {
                out.v[out.n as usize] = p;
                out.n += 1;
            }
        };
        for i in 0..v.len() {
            let j = (i + 1) % v.len();
            if d[i] <= 0.0 {
                push(v[i]);
            }
            if (d[i] <= 0.0) != (d[j] <= 0.0) {
                let t = d[i] / (d[i] - d[j]);
                let mut p = v[i] + (v[j] - v[i]) * t;
                // Land exactly on the (offset) plane, whatever the rounding of the lerp.
                p[axis] = at + sign * eps;
                push(p);
            }
        }
        (out.n > 0).then_some(out)
    }

    /// Split at `p[axis] = at` into the low and high sides, each widened by `eps`.
    pub fn split(&self, axis: usize, at: f64, eps: f64) -> (Option<Piece>, Option<Piece>) {
        (
            self.clip(axis, at, 1.0, eps),
            self.clip(axis, at, -1.0, eps),
        )
    }
}

/// Distribute pieces among the 8 children of the cube `[lo, lo + size]^3` (child bit 0 = +x,
/// 1 = +y, 2 = +z).
pub fn split8(pieces: &[Piece], lo: DVec3, size: f64) -> [Vec<Piece>; 8] {
    let mid = lo + DVec3::splat(size * 0.5);
    let eps = size * 1e-9;
    let mut out: [Vec<Piece>; 8] = Default::default();
    for p in pieces {
        let (x0, x1) = p.split(0, mid.x, eps);
        for (bx, px) in [(0usize, x0), (1, x1)] {
            let Some(px) = px else { continue };
            let (y0, y1) = px.split(1, mid.y, eps);
            for (by, py) in [(0usize, y0), (2, y1)] {
                let Some(py) = py else { continue };
                let (z0, z1) = py.split(2, mid.z, eps);
                for (bz, pz) in [(0usize, z0), (4, z1)] {
                    if let Some(pz) = pz {
                        out[bx | by | bz].push(pz);
                    }
                }
            }
        }
    }
    out
}

/// The part of `piece` that [`split8`] of the cube `[lo, lo + size]^3` gives child `c`: the same
/// three clips with the same planes and widening, so the result is bit for bit the piece that
/// `split8(..)[c]` holds (`None` where it holds none). The slice builder uses it to rebuild a
/// voxel's pieces from its triangle indices, level by level from the root.
pub fn child_piece(piece: &Piece, lo: DVec3, size: f64, c: u32) -> Option<Piece> {
    let mid = lo + DVec3::splat(size * 0.5);
    let eps = size * 1e-9;
    let sign = |bit: u32| if c >> bit & 1 == 0 { 1.0 } else { -1.0 };
    piece
        .clip(0, mid.x, sign(0), eps)?
        .clip(1, mid.y, sign(1), eps)?
        .clip(2, mid.z, sign(2), eps)
}

/// The part of `piece` inside the unit cube, each face widened by `1e-9` as [`split8`] widens
/// the root's mid-planes (`None` where nothing is left): the root piece of a triangle that
/// reaches beyond the cube (a displaced build's cubes, `build::displaced`).
pub fn clip_to_unit_cube(piece: &Piece) -> Option<Piece> {
    let eps = 1e-9;
    let mut p = piece.clone();
    for axis in 0..3 {
        p = p.clip(axis, 1.0, 1.0, eps)?.clip(axis, 0.0, -1.0, eps)?;
    }
    Some(p)
}

/// Whether the triangle touches the closed box (separating axis test), used to seed the root.
pub fn triangle_overlaps_box(t: [DVec3; 3], lo: DVec3, hi: DVec3) -> bool {
    let c = (lo + hi) * 0.5;
    let h = (hi - lo) * 0.5;
    let v = t.map(|p| p - c);
    let e = [v[1] - v[0], v[2] - v[1], v[0] - v[2]];
    let axes_ok = |a: DVec3| {
        let p = v.map(|x| x.dot(a));
        let r = h.x * a.x.abs() + h.y * a.y.abs() + h.z * a.z.abs();
        let (mn, mx) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
        !(mn > r || mx < -r)
    };
    for ei in e {
        for u in [DVec3::X, DVec3::Y, DVec3::Z] {
            let a = u.cross(ei);
            if a.length_squared() > 0.0 && !axes_ok(a) {
                return false;
            }
        }
    }
    for u in [DVec3::X, DVec3::Y, DVec3::Z] {
        if !axes_ok(u) {
            return false;
        }
    }
    let n = e[0].cross(e[1]);
    n.length_squared() == 0.0 || axes_ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_is_conservative_and_complete() {
        let t = Piece::triangle(
            0,
            [
                DVec3::new(0.1, 0.2, 0.3),
                DVec3::new(0.9, 0.4, 0.6),
                DVec3::new(0.3, 0.95, 0.7),
            ],
        );
        let kids = split8(std::slice::from_ref(&t), DVec3::ZERO, 1.0);
        let total: f64 = kids.iter().flatten().map(|p| p.area_centroid().0).sum();
        assert!((total - t.area_centroid().0).abs() < 1e-7);
        // Every point of the triangle lies in some child piece's cube.
        for (c, kid) in kids.iter().enumerate() {
            let lo = DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * 0.5;
            for p in kid {
                for v in p.verts() {
                    assert!(v.cmpge(lo - 1e-8).all() && v.cmple(lo + 0.5 + 1e-8).all());
                }
            }
        }
    }

    #[test]
    fn child_piece_is_split8_bit_for_bit() {
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..200 {
            let t = Piece::triangle(3, [(); 3].map(|_| DVec3::new(rnd(), rnd(), rnd())));
            let (lo, size) = (DVec3::new(0.25, 0.5, 0.0), 0.25);
            let kids = split8(std::slice::from_ref(&t), lo, size);
            for (c, kid) in kids.iter().enumerate() {
                let p = child_piece(&t, lo, size, c as u32);
                assert_eq!(p.is_some(), !kid.is_empty());
                if let Some(p) = p {
                    assert_eq!(p.verts(), kid[0].verts());
                }
            }
        }
    }

    #[test]
    fn a_triangle_on_a_mid_plane_goes_to_both_sides() {
        let t = Piece::triangle(
            0,
            [
                DVec3::new(0.5, 0.1, 0.1),
                DVec3::new(0.5, 0.2, 0.1),
                DVec3::new(0.5, 0.1, 0.2),
            ],
        );
        let kids = split8(&[t], DVec3::ZERO, 1.0);
        assert!(!kids[0].is_empty() && !kids[1].is_empty());
    }

    #[test]
    fn box_overlap() {
        let t = [
            DVec3::new(0.0, 0.0, 0.0),
            DVec3::new(1.0, 0.0, 0.0),
            DVec3::new(0.0, 1.0, 0.0),
        ];
        assert!(triangle_overlaps_box(
            t,
            DVec3::splat(-0.1),
            DVec3::splat(0.1)
        ));
        assert!(!triangle_overlaps_box(
            t,
            DVec3::new(0.8, 0.8, -0.1),
            DVec3::new(0.9, 0.9, 0.1)
        ));
    }
}
