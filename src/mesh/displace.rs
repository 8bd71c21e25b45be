//! Displacement (paper §7.4): the triangles of materials with a height map ([`HeightMap`]),
//! tessellated finely enough for an octree level and moved along their interpolated normals.
//!
//! [`displace`] makes the whole displaced mesh: the triangle baseline (`esvo render MESH
//! --displacement`, `esvo tessellate`) ray casts it. The builder (`esvo build --displacement`,
//! `build::displaced`) voxelises the very same micro-triangles without ever holding them all:
//! each cube of the octree makes those that reach it (`Tessellator::within`, the same
//! bisection walked with min/max-mip bounds), so `esvo diff` compares like with like. The micro-triangles are the displacement
//! primitives: each is smaller than a voxel of the level asked, so the builder's conservative
//! clipping, contours and attribute filters apply to the displaced surface unchanged (the
//! min/max mips bound each voxel's colours as for any triangle).
//!
//! **Tessellation rule.** With `h` the side of a voxel at `levels` (the mesh's largest extent /
//! 2^levels), an edge of a displaced triangle has level `k = ceil(log2(s))` for `s =
//! ceil(length / h)` segments, but no more than two per texel of the height map that the edge
//! crosses (the bilinear height is close to linear at that spacing) and at most
//! [`MAX_SEGMENTS`]. Triangles are bisected at the midpoint of their edge of highest level, the
//! halves of an edge taking level `k - 1` and the new edge its own level, until every edge has
//! level 0: each micro-triangle's sides are about `h` or shorter, and a long thin triangle
//! makes about `length / h` of them, not the square.
//!
//! **No cracks.** An edge's level and its midpoint depend on its two corners alone (the midpoint
//! is interpolated from the corner first in a canonical order: by position, UV, normal), so two
//! triangles that share an edge (same positions, UVs and normals at its ends) cut it at
//! bit-identical points, sample the same heights and displace
//! them identically. Edges whose two sides differ in UV or normal (UV seams, hard edges) and
//! edges between a displaced and an undisplaced material may open.
//!
//! **Normals** come from the height map's gradient: for a point with interpolated normal `n`,
//! `n' = normalize(n - scale * grad(height))`, the gradient taken on the triangle's plane through
//! its UV parametrisation (central differences one texel apart) — the normal of the displaced
//! surface of a plane.
//!
//! Cost: linear in the triangles made, built in parallel batches and joined in triangle order,
//! so the output is the same for any thread count; more than [`MAX_TRIANGLES`] is an error.

use glam::{DVec2, DVec3, Vec2, Vec3, Vec4};
use rayon::prelude::*;

use super::{HeightMap, Mesh, Texture, Triangle};

/// The default `--displacement-scale`, in world units per unit of height: Sibenik's bump maps
/// (`-bm` 1, heights -0.5..0.5) then carve up to 5 cm into and out of its 40 m wide model.
pub const DEFAULT_SCALE: f64 = 0.1;

/// Most segments per edge.
pub const MAX_SEGMENTS: u32 = 4096;

/// Most triangles [`displace`] makes (the whole tessellation, for the triangle baseline), and
/// most micro-triangles one cube of the builder's displaced build holds: a builder holding a
/// whole tessellation needs about 700 bytes per triangle at its first levels (SIBENIK at level
/// 9: 14.5 million triangles, 10 GB peak), so this is about 23 GB.
pub const MAX_TRIANGLES: u64 = 1 << 25;

/// What [`displace`] does.
#[derive(Clone, Copy, Debug)]
pub struct DisplaceOptions {
    /// World units per unit of height.
    pub scale: f64,
    /// The octree level the tessellation is made for (1..=23).
    pub levels: u32,
    /// Most micro-triangles made at once: by [`displace`] in all, by the builder's displaced
    /// build (`build::displaced`) in one cube ([`MAX_TRIANGLES`] by default).
    pub max_triangles: u64,
}

/// Why a mesh cannot be displaced.
#[derive(Debug, thiserror::Error)]
pub enum DisplaceError {
    #[error("--displacement-scale {0}: expected a finite number")]
    Scale(f64),
    #[error("--levels {0}: expected 1..=23")]
    Levels(u32),
    #[error("material '{material}': height map {texture} does not exist ({count} textures)")]
    Texture {
        material: String,
        texture: u32,
        count: usize,
    },
    #[error("displacing at level {levels} makes more than {max} triangles: use fewer --levels")]
    TooMany { levels: u32, max: u64 },
    #[error("displacing at level {levels} makes more than {max} triangles in one cube of level {cube_level}")]
    TooManyInCube {
        levels: u32,
        max: u64,
        cube_level: u32,
    },
}

/// What [`displace`] made, for reports.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct DisplaceReport {
    /// Input triangles with a height map.
    pub displaced: usize,
    /// Triangles of the output mesh.
    pub triangles: usize,
    /// Memory of the output mesh's vertices and triangles (the builder's displaced build: of
    /// the largest cube's micro-mesh, the most one step holds).
    pub bytes: u64,
    pub scale: f64,
    /// The builder's displaced build (`build::displaced`): the level of the cubes that
    /// tessellate their own part of the surface (0 for [`displace`]).
    pub cube_level: u32,
    /// The builder's displaced build: cubes built (0 for [`displace`]).
    pub cubes: usize,
    /// Most micro-triangles alive at once in one step: the largest cube's micro-mesh (the
    /// whole output for [`displace`]). `triangles` counts a micro-triangle once per cube it
    /// reaches.
    pub largest_step_triangles: usize,
}

/// The height map of triangle `t`'s material, if it has one.
fn height_of<'m>(mesh: &'m Mesh, t: &Triangle) -> Option<(HeightMap, &'m Texture)> {
    let h = mesh.materials.get(t.material as usize)?.height?;
    Some((h, mesh.textures.get(h.texture as usize)?))
}

/// Check the height maps of `mesh` and the options.
pub(crate) fn check(mesh: &Mesh, opts: &DisplaceOptions) -> Result<(), DisplaceError> {
    if !opts.scale.is_finite() {
        return Err(DisplaceError::Scale(opts.scale));
    }
    if !(1..=crate::octree::MAX_LEVELS).contains(&opts.levels) {
        return Err(DisplaceError::Levels(opts.levels));
    }
    for m in &mesh.materials {
        if let Some(h) = m.height {
            if h.texture as usize >= mesh.textures.len() {
                return Err(DisplaceError::Texture {
                    material: m.name.clone(),
                    texture: h.texture,
                    count: mesh.textures.len(),
                });
            }
        }
    }
    Ok(())
}

/// One corner of a triangle: what is interpolated.
#[derive(Clone, Copy)]
pub(crate) struct Corner {
    pub(crate) p: DVec3,
    pub(crate) n: Vec3,
    pub(crate) uv: Vec2,
    pub(crate) c: Vec4,
}

impl Corner {
    fn of(mesh: &Mesh, i: u32) -> Corner {
        let i = i as usize;
        Corner {
            p: mesh.positions[i],
            n: mesh.normals[i],
            uv: mesh.uvs[i],
            c: mesh.colors.as_ref().map_or(Vec4::ONE, |c| c[i]),
        }
    }

    /// A total order on corners: edges are walked from their smaller corner.
    fn key(&self) -> [u64; 8] {
        let f = |x: f32| x.to_bits() as u64;
        let [x, y, z] = self.p.to_array().map(f64::to_bits);
        [
            x,
            y,
            z,
            f(self.uv.x),
            f(self.uv.y),
            f(self.n.x),
            f(self.n.y),
            f(self.n.z),
        ]
    }

    /// `a` + (`b` - `a`) × `k` / `n`.
    fn lerp(a: &Corner, b: &Corner, k: u32, n: u32) -> Corner {
        let t = k as f64 / n as f64;
        let tf = t as f32;
        Corner {
            p: a.p + (b.p - a.p) * t,
            n: a.n + (b.n - a.n) * tf,
            uv: a.uv + (b.uv - a.uv) * tf,
            c: a.c + (b.c - a.c) * tf,
        }
    }
}

/// Segments of the edge `a`-`b` for voxels of side `h` on the height map `tex`; the same for
/// `b`-`a`.
fn segments(a: &Corner, b: &Corner, h: f64, tex: &Texture) -> u32 {
    let by_voxel = ((b.p - a.p).length() / h).ceil();
    let d = (b.uv - a.uv).as_dvec2() * DVec2::new(tex.width as f64, tex.height as f64);
    let by_texel = (2.0 * d.length()).ceil().max(1.0);
    by_voxel.min(by_texel).clamp(1.0, MAX_SEGMENTS as f64) as u32
}

/// Voxel side at `levels` for `mesh`.
fn voxel(mesh: &Mesh, levels: u32) -> f64 {
    let (lo, hi) = mesh.bounds;
    (hi - lo).max_element() / (1u64 << levels) as f64
}

/// The displaced mesh: `mesh` with every triangle of a material with a height map replaced by
/// its displaced tessellation (see the module's comment), the others unchanged, in triangle
/// order. A mesh without height maps comes back as it is. The bounds are those of the result.
pub fn displace(
    mesh: &Mesh,
    opts: &DisplaceOptions,
) -> Result<(Mesh, DisplaceReport), DisplaceError> {
    check(mesh, opts)?;
    let mut report = DisplaceReport {
        scale: opts.scale,
        ..Default::default()
    };
    report.displaced = mesh
        .triangles
        .iter()
        .filter(|t| height_of(mesh, t).is_some())
        .count();
    if report.displaced == 0 {
        report.triangles = mesh.triangles.len();
        report.largest_step_triangles = mesh.triangles.len();
        report.bytes = mesh_bytes(mesh);
        return Ok((mesh.clone(), report));
    }
    let h = voxel(mesh, opts.levels);
    let mut out = Mesh {
        positions: mesh.positions.clone(),
        normals: mesh.normals.clone(),
        uvs: mesh.uvs.clone(),
        colors: mesh.colors.clone(),
        triangles: Vec::new(),
        materials: mesh.materials.clone(),
        textures: mesh.textures.clone(),
        bounds: (DVec3::INFINITY, DVec3::NEG_INFINITY),
        report: mesh.report.clone(),
    };
    const BATCH: usize = 1024;
    for batch in mesh.triangles.chunks(BATCH) {
        let parts: Vec<Part> = batch
            .par_iter()
            .map(|t| match height_of(mesh, t) {
                None => Part::Same(*t),
                Some((hm, tex)) => Part::New(tessellate(mesh, t, hm, tex, h, opts.scale)),
            })
            .collect();
        for part in parts {
            match part {
                Part::Same(t) => out.triangles.push(t),
                Part::New(l) => {
                    let base = out.positions.len() as u32;
                    out.positions.extend(l.corners.iter().map(|c| c.p));
                    out.normals.extend(l.corners.iter().map(|c| c.n));
                    out.uvs.extend(l.corners.iter().map(|c| c.uv));
                    if let Some(cs) = &mut out.colors {
                        cs.extend(l.corners.iter().map(|c| c.c));
                    }
                    out.triangles.extend(l.triangles.iter().map(|v| Triangle {
                        v: v.map(|i| base + i),
                        material: l.material,
                    }));
                }
            }
        }
        if out.triangles.len() as u64 > opts.max_triangles {
            return Err(DisplaceError::TooMany {
                levels: opts.levels,
                max: opts.max_triangles,
            });
        }
    }
    let mut lo = DVec3::INFINITY;
    let mut hi = DVec3::NEG_INFINITY;
    for t in &out.triangles {
        for &i in &t.v {
            lo = lo.min(out.positions[i as usize]);
            hi = hi.max(out.positions[i as usize]);
        }
    }
    out.bounds = (lo, hi);
    report.triangles = out.triangles.len();
    report.largest_step_triangles = out.triangles.len();
    report.bytes = mesh_bytes(&out);
    Ok((out, report))
}

/// Bytes of a mesh's vertex and triangle arrays.
pub(crate) fn mesh_bytes(m: &Mesh) -> u64 {
    let per_vertex = 24 + 12 + 8 + if m.colors.is_some() { 16 } else { 0 };
    (m.positions.len() * per_vertex + m.triangles.len() * std::mem::size_of::<Triangle>()) as u64
}

enum Part {
    Same(Triangle),
    New(Local),
}

/// One triangle's tessellation: its own vertices (displaced) and triangles.
struct Local {
    corners: Vec<Corner>,
    triangles: Vec<[u32; 3]>,
    material: u32,
}

/// The displaced tessellation of `t` (see the module's comment) for voxels of side `h`.
fn tessellate(
    mesh: &Mesh,
    t: &Triangle,
    hm: HeightMap,
    tex: &Texture,
    h: f64,
    scale: f64,
) -> Local {
    let c = t.v.map(|i| Corner::of(mesh, i));
    let grad = uv_gradients(&c);
    let mut b = Bisect {
        corners: c.to_vec(),
        mids: std::collections::HashMap::new(),
        triangles: Vec::new(),
        h,
        tex,
    };
    let k = [0, 1, 2].map(|e| b.level(e as u32, ((e + 1) % 3) as u32));
    b.split([0, 1, 2], k, 0);
    let Bisect {
        mut corners,
        triangles,
        ..
    } = b;
    for c in &mut corners {
        displace_corner(c, hm, tex, scale, grad);
    }
    let triangles = triangles
        .into_iter()
        .filter(|v| {
            let [a, b, d] = v.map(|i| corners[i as usize].p);
            (b - a).cross(d - a).length_squared() > 0.0
        })
        .collect();
    Local {
        corners,
        triangles,
        material: t.material,
    }
}

/// Most bisections from an input triangle to a micro-triangle.
const MAX_DEPTH: u32 = 64;

/// The micro-triangles of [`displace`] one part of space at a time, for the builder's displaced
/// build: [`Tessellator::within`] makes exactly the micro-triangles of a triangle that
/// [`displace`] makes (the same bisection, midpoints and displaced corners, bit for bit, in the
/// same order) whose displaced corners' bounds reach a box, skipping every part of the
/// bisection whose conservative bounds (`Walk::bounds`: the part's flat bounds moved along
/// its normals by the range of heights under it, from the height map's min/max mips) miss it.
pub(crate) struct Tessellator<'m> {
    mesh: &'m Mesh,
    h: f64,
    scale: f64,
    /// Per material: the largest |height × scale| of its height map (`None`: no height map).
    reach: Vec<Option<f64>>,
}

impl<'m> Tessellator<'m> {
    /// For `mesh` and `opts` (checked as [`displace`] checks them).
    pub(crate) fn new(mesh: &'m Mesh, opts: &DisplaceOptions) -> Result<Self, DisplaceError> {
        check(mesh, opts)?;
        let reach = mesh
            .materials
            .iter()
            .map(|m| {
                let h = m.height?;
                let tex = mesh.textures.get(h.texture as usize)?;
                let (lo, hi) = tex.sample_range(Vec2::NAN, Vec2::NAN);
                let a = (h.offset + h.gain * lo.x) as f64;
                let b = (h.offset + h.gain * hi.x) as f64;
                // Rounding of the f32 normal's length and of the f64 sums: a relative margin.
                Some(a.abs().max(b.abs()) * opts.scale.abs() * (1.0 + 1e-5))
            })
            .collect();
        Ok(Tessellator {
            mesh,
            h: voxel(mesh, opts.levels),
            scale: opts.scale,
            reach,
        })
    }

    /// How far the displacement can move a point of triangle `t` (`None`: not displaced).
    pub(crate) fn reach(&self, t: &Triangle) -> Option<f64> {
        height_of(self.mesh, t)?;
        self.reach.get(t.material as usize).copied().flatten()
    }

    /// Call `out` with each micro-triangle of the displaced triangle `t` whose displaced
    /// corners' bounds touch the closed box `lo..hi` (world units), in [`displace`]'s order.
    pub(crate) fn within(
        &self,
        t: &Triangle,
        lo: DVec3,
        hi: DVec3,
        out: &mut dyn FnMut(&[Corner; 3]),
    ) {
        let Some((hm, tex)) = height_of(self.mesh, t) else {
            return;
        };
        let c = t.v.map(|i| Corner::of(self.mesh, i));
        let w = Walk {
            h: self.h,
            scale: self.scale,
            hm,
            tex,
            grad: uv_gradients(&c),
            lo,
            hi,
        };
        let level = |a: &Corner, b: &Corner| {
            let s = segments(a, b, self.h, tex);
            32 - (s - 1).leading_zeros()
        };
        let k = [0, 1, 2].map(|e| level(&c[e], &c[(e + 1) % 3]));
        w.split(c, k, 0, out);
    }
}

/// One triangle's bisection walked without storing it ([`Tessellator::within`]).
struct Walk<'t> {
    h: f64,
    scale: f64,
    hm: HeightMap,
    tex: &'t Texture,
    grad: [DVec3; 2],
    lo: DVec3,
    hi: DVec3,
}

impl Walk<'_> {
    /// Conservative bounds of the displaced surface of the part `v` of the triangle: each
    /// point moves by `t·n` with `t` = height × scale within the range of the height map's
    /// texels under the part's UV rectangle (min/max mips, [`Texture::sample_range`]) and `n`
    /// its unit normal, which lies within `δ` of corner 0's unit normal `n0` (the normals are
    /// interpolated from the corners', and the geodesic ball around `n0` that holds the
    /// corners holds their spherical triangle while its radius is under 90°; else `δ = 2`,
    /// any unit vector). So the move lies within `n0·t` widened by `|t|·δ`.
    fn bounds(&self, v: &[Corner; 3]) -> (DVec3, DVec3) {
        let (mut mn, mut mx) = (v[0].p, v[0].p);
        let (mut uv_lo, mut uv_hi) = (v[0].uv, v[0].uv);
        for c in &v[1..] {
            mn = mn.min(c.p);
            mx = mx.max(c.p);
            uv_lo = uv_lo.min(c.uv);
            uv_hi = uv_hi.max(c.uv);
        }
        let (tl, th) = self.tex.sample_range(uv_lo, uv_hi);
        let h = |x: f32| (self.hm.offset + self.hm.gain * x) as f64 * self.scale;
        let (a, b) = (h(tl.x), h(th.x));
        let (a, b) = (a.min(b), a.max(b));
        let r = a.abs().max(b.abs());
        let n0 = super::unit_or_z(v[0].n).as_dvec3();
        let mut delta = v[1..]
            .iter()
            .map(|c| (super::unit_or_z(c.n).as_dvec3() - n0).length())
            .fold(0.0, f64::max);
        if delta.is_nan() || delta >= 1.0 {
            delta = 2.0;
        }
        // Rounding: of the f32 normals and UVs, of the f64 corners.
        let pad = r * (delta + 1e-4) + (mx - mn).max_element() * 1e-9 + 1e-300;
        let (da, db) = (n0 * a, n0 * b);
        (mn + da.min(db) - pad, mx + da.max(db) + pad)
    }

    fn level(&self, a: &Corner, b: &Corner) -> u32 {
        let s = segments(a, b, self.h, self.tex);
        32 - (s - 1).leading_zeros()
    }

    /// [`Bisect::split`] on corner values: the same choice of edge, the same midpoint (from
    /// the edge's smaller corner), the same levels and order.
    fn split(&self, v: [Corner; 3], k: [u32; 3], depth: u32, out: &mut dyn FnMut(&[Corner; 3])) {
        let (lo, hi) = self.bounds(&v);
        if lo.cmpgt(self.hi).any() || hi.cmplt(self.lo).any() {
            return;
        }
        let e = (0..3)
            .max_by_key(|&e| (k[e], std::cmp::Reverse(e)))
            .unwrap_or(0);
        if k[e] == 0 || depth >= MAX_DEPTH {
            let mut d = v;
            for c in &mut d {
                displace_corner(c, self.hm, self.tex, self.scale, self.grad);
            }
            let [a, b, c] = d.map(|c| c.p);
            if (b - a).cross(c - a).length_squared() <= 0.0 {
                return;
            }
            let (mn, mx) = (a.min(b).min(c), a.max(b).max(c));
            if mn.cmpgt(self.hi).any() || mx.cmplt(self.lo).any() {
                return;
            }
            out(&d);
            return;
        }
        let (a, b, c) = (v[e], v[(e + 1) % 3], v[(e + 2) % 3]);
        let m = if a.key() <= b.key() {
            Corner::lerp(&a, &b, 1, 2)
        } else {
            Corner::lerp(&b, &a, 1, 2)
        };
        let kmc = self.level(&m, &c);
        let (kbc, kca) = (k[(e + 1) % 3], k[(e + 2) % 3]);
        self.split([a, m, c], [k[e] - 1, kmc, kca], depth + 1, out);
        self.split([m, b, c], [k[e] - 1, kbc, kmc], depth + 1, out);
    }
}

/// Edge bisection of one triangle: an edge of level `k` is cut at its midpoint into two of
/// level `k - 1` until every edge has level 0 (the longest-level edge first).
struct Bisect<'t> {
    corners: Vec<Corner>,
    /// Midpoints made, by edge (smaller corner index first).
    mids: std::collections::HashMap<(u32, u32), u32>,
    triangles: Vec<[u32; 3]>,
    h: f64,
    tex: &'t Texture,
}

impl Bisect<'_> {
    /// The level of the edge between corners `a` and `b`: `ceil(log2(segments))`.
    fn level(&self, a: u32, b: u32) -> u32 {
        let s = segments(
            &self.corners[a as usize],
            &self.corners[b as usize],
            self.h,
            self.tex,
        );
        32 - (s - 1).leading_zeros()
    }

    /// The midpoint of the edge `a`-`b`, made from the edge's smaller corner (see [`Corner::key`]).
    fn mid(&mut self, a: u32, b: u32) -> u32 {
        let key = (a.min(b), a.max(b));
        if let Some(&m) = self.mids.get(&key) {
            return m;
        }
        let (ca, cb) = (&self.corners[a as usize], &self.corners[b as usize]);
        let m = if ca.key() <= cb.key() {
            Corner::lerp(ca, cb, 1, 2)
        } else {
            Corner::lerp(cb, ca, 1, 2)
        };
        let id = self.corners.len() as u32;
        self.corners.push(m);
        self.mids.insert(key, id);
        id
    }

    /// Split triangle `v` (edge `e` from `v[e]` to `v[e + 1]` of level `k[e]`).
    fn split(&mut self, v: [u32; 3], k: [u32; 3], depth: u32) {
        let e = (0..3)
            .max_by_key(|&e| (k[e], std::cmp::Reverse(e)))
            .unwrap_or(0);
        if k[e] == 0 || depth >= MAX_DEPTH {
            self.triangles.push(v);
            return;
        }
        // Corners a, b of the edge, c opposite; the edge's halves keep level k - 1.
        let (a, b, c) = (v[e], v[(e + 1) % 3], v[(e + 2) % 3]);
        let m = self.mid(a, b);
        let kmc = self.level(m, c);
        let (kbc, kca) = (k[(e + 1) % 3], k[(e + 2) % 3]);
        self.split([a, m, c], [k[e] - 1, kmc, kca], depth + 1);
        self.split([m, b, c], [k[e] - 1, kbc, kmc], depth + 1);
    }
}

/// The gradients of `u` and of `v` on the plane of the triangle `c` (world vectors in its
/// plane); zero when its UVs are degenerate.
fn uv_gradients(c: &[Corner; 3]) -> [DVec3; 2] {
    let (e1, e2) = (c[1].p - c[0].p, c[2].p - c[0].p);
    let (d1, d2) = (
        (c[1].uv - c[0].uv).as_dvec2(),
        (c[2].uv - c[0].uv).as_dvec2(),
    );
    // grad(f) = a e1 + b e2 with grad(f).e1 = df1, grad(f).e2 = df2.
    let (g11, g12, g22) = (e1.dot(e1), e1.dot(e2), e2.dot(e2));
    let det = g11 * g22 - g12 * g12;
    if det.abs() <= 1e-300 || !det.is_finite() {
        return [DVec3::ZERO; 2];
    }
    let grad = |f1: f64, f2: f64| {
        let a = (g22 * f1 - g12 * f2) / det;
        let b = (g11 * f2 - g12 * f1) / det;
        e1 * a + e2 * b
    };
    [grad(d1.x, d2.x), grad(d1.y, d2.y)]
}

/// Height (map units) at `uv`.
fn height(hm: HeightMap, tex: &Texture, uv: Vec2) -> f64 {
    (hm.offset + hm.gain * tex.sample(uv, 0.0).x) as f64
}

/// Move `c` along its normal by its height × `scale` and give it the displaced surface's normal.
fn displace_corner(c: &mut Corner, hm: HeightMap, tex: &Texture, scale: f64, grad: [DVec3; 2]) {
    let n = super::unit_or_z(c.n);
    c.p += n.as_dvec3() * (height(hm, tex, c.uv) * scale);
    let (du, dv) = (1.0 / tex.width as f32, 1.0 / tex.height as f32);
    let hu = (height(hm, tex, c.uv + Vec2::new(du, 0.0))
        - height(hm, tex, c.uv - Vec2::new(du, 0.0)))
        / (2.0 * du as f64);
    let hv = (height(hm, tex, c.uv + Vec2::new(0.0, dv))
        - height(hm, tex, c.uv - Vec2::new(0.0, dv)))
        / (2.0 * dv as f64);
    let g = (grad[0] * hu + grad[1] * hv) * scale;
    let g = g - n.as_dvec3() * g.dot(n.as_dvec3());
    c.n = super::unit_or_z((n.as_dvec3() - g).as_vec3());
}

/// `--displacement`: the scale and the height maps given on the command line (material name,
/// image file), which replace those of the materials.
#[derive(Clone, Debug)]
pub struct Displacement {
    pub scale: f64,
    /// Each as OBJ `disp` with no options (height = the image's luminance, 0..1).
    pub height_maps: Vec<(String, std::path::PathBuf)>,
}

impl Displacement {
    /// The height maps set on `mesh`'s materials, then [`displace`] for `levels`. Errors name
    /// the flag, the material or the file.
    pub fn apply(&self, mesh: &Mesh, levels: u32) -> Result<(Mesh, DisplaceReport), String> {
        let mesh = self.with_maps(mesh)?;
        displace(&mesh, &self.options(levels)).map_err(|e| e.to_string())
    }

    /// What [`displace`] (or the builder's displaced build) is given for `levels`.
    pub fn options(&self, levels: u32) -> DisplaceOptions {
        DisplaceOptions {
            scale: self.scale,
            levels,
            max_triangles: MAX_TRIANGLES,
        }
    }

    /// `mesh` with the height maps of `--height-map` set on its materials (borrowed as it is
    /// without any). Errors name the flag, the material or the file.
    pub fn with_maps<'m>(&self, mesh: &'m Mesh) -> Result<std::borrow::Cow<'m, Mesh>, String> {
        if self.height_maps.is_empty() {
            Ok(std::borrow::Cow::Borrowed(mesh))
        } else {
            let mut with_maps = mesh.clone();
            for (name, file) in &self.height_maps {
                let names = || {
                    with_maps
                        .materials
                        .iter()
                        .map(|m| format!("'{}'", m.name))
                        .collect::<Vec<_>>()
                        .join(", ")
                };
                if !with_maps.materials.iter().any(|m| &m.name == name) {
                    return Err(format!(
                        "--height-map {name}={}: no material named '{name}' (the mesh has {})",
                        file.display(),
                        names()
                    ));
                }
                let tex = Texture::load_height(file)
                    .map_err(|e| format!("--height-map {name}={}: {e}", file.display()))?;
                let texture = with_maps.textures.len() as u32;
                with_maps.textures.push(tex);
                for m in with_maps.materials.iter_mut().filter(|m| &m.name == name) {
                    m.height = Some(HeightMap {
                        texture,
                        offset: 0.0,
                        gain: 1.0,
                    });
                }
            }
            Ok(std::borrow::Cow::Owned(with_maps))
        }
    }
}

/// Parse `--height-map MATERIAL=FILE`.
pub fn parse_height_map(s: &str) -> Result<(String, std::path::PathBuf), String> {
    match s.rsplit_once('=') {
        Some((m, f)) if !m.is_empty() && !f.is_empty() => Ok((m.to_string(), f.into())),
        _ => Err(format!("--height-map {s}: expected MATERIAL=FILE")),
    }
}

/// Write `mesh` as a Wavefront OBJ through `w`: positions (f64, shortest round-trip digits),
/// normals, UVs (`v` from the bottom again) and faces `f a/a/a`, one `usemtl` per run of a
/// material, no MTL (a renderer that reads OBJ gets the geometry; esvo reading it back gets the
/// same positions bit for bit).
pub fn write_obj(mesh: &Mesh, w: &mut dyn std::io::Write) -> std::io::Result<()> {
    writeln!(
        w,
        "# {} triangles written by esvo tessellate",
        mesh.triangles.len()
    )?;
    for p in &mesh.positions {
        writeln!(w, "v {} {} {}", p.x, p.y, p.z)?;
    }
    for n in &mesh.normals {
        writeln!(w, "vn {} {} {}", n.x, n.y, n.z)?;
    }
    for t in &mesh.uvs {
        writeln!(w, "vt {} {}", t.x, 1.0 - t.y)?;
    }
    let mut material = None;
    for t in &mesh.triangles {
        if material != Some(t.material) {
            material = Some(t.material);
            if let Some(m) = mesh.materials.get(t.material as usize) {
                writeln!(w, "usemtl {}", m.name)?;
            }
        }
        let [a, b, c] = t.v.map(|i| i + 1);
        writeln!(w, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}")?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Material, Triangle};

    /// Two triangles sharing an edge, UVs over a 16×16 map of bumps, one material displaced.
    fn pair() -> Mesh {
        let n = 16u32;
        let texels: Vec<u8> = (0..n * n)
            .flat_map(|i| {
                let v = ((i * 37 + (i / n) * 11) % 251) as u8;
                [v, v, v, 255]
            })
            .collect();
        let wrap = crate::mesh::Wrap::Repeat;
        let tex = Texture::from_rgba8(n, n, &texels, false, wrap, wrap).unwrap();
        let positions = vec![
            DVec3::new(0.1, 0.0, 0.3),
            DVec3::new(0.97, 0.05, -0.41),
            DVec3::new(0.3, -0.02, 0.9),
            DVec3::new(0.6, 0.0, -0.9),
        ];
        let uvs = positions
            .iter()
            .map(|p| Vec2::new(p.x as f32, p.z as f32))
            .collect();
        Mesh {
            normals: vec![
                Vec3::Y,
                Vec3::new(0.1, 1.0, 0.0).normalize(),
                Vec3::Y,
                Vec3::Y,
            ],
            uvs,
            colors: None,
            triangles: vec![
                Triangle {
                    v: [0, 2, 1],
                    material: 0,
                },
                Triangle {
                    v: [0, 1, 3],
                    material: 0,
                },
            ],
            materials: vec![Material {
                height: Some(HeightMap {
                    texture: 0,
                    offset: -0.5,
                    gain: 1.0,
                }),
                ..Default::default()
            }],
            textures: vec![tex],
            bounds: (DVec3::new(0.1, -0.02, -0.9), DVec3::new(0.97, 0.05, 0.9)),
            report: Default::default(),
            positions,
        }
    }

    #[test]
    fn the_micro_triangles_within_a_box_are_those_of_displace_bit_for_bit() {
        let mesh = pair();
        let opts = DisplaceOptions {
            scale: 0.2,
            levels: 6,
            max_triangles: MAX_TRIANGLES,
        };
        let (whole, _) = displace(&mesh, &opts).unwrap();
        let key = |c: [DVec3; 3]| c.map(|p| p.to_array().map(f64::to_bits));
        let all: Vec<_> = whole
            .triangles
            .iter()
            .map(|t| key(t.v.map(|i| whole.positions[i as usize])))
            .collect();
        let t = Tessellator::new(&mesh, &opts).unwrap();
        // Everything: the same triangles, in the same order, normals and UVs too.
        let mut got = Vec::new();
        for tri in &mesh.triangles {
            t.within(tri, DVec3::splat(-9.0), DVec3::splat(9.0), &mut |c| {
                got.push(*c)
            });
        }
        assert_eq!(got.len(), all.len());
        for (c, t) in got.iter().zip(&whole.triangles) {
            assert_eq!(
                key(c.map(|c| c.p)),
                key(t.v.map(|i| whole.positions[i as usize]))
            );
            for (c, &i) in c.iter().zip(&t.v) {
                assert_eq!(c.n, whole.normals[i as usize]);
                assert_eq!(c.uv, whole.uvs[i as usize]);
            }
        }
        // A box: exactly the triangles of the whole whose bounds touch it.
        let (lo, hi) = (DVec3::new(0.3, -1.0, -0.2), DVec3::new(0.6, 1.0, 0.1));
        let expect: Vec<_> = all
            .iter()
            .filter(|k| {
                let p = k.map(|a| DVec3::from_array(a.map(f64::from_bits)));
                let (a, b) = (p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]));
                !(a.cmpgt(hi).any() || b.cmplt(lo).any())
            })
            .cloned()
            .collect();
        let mut part = Vec::new();
        for tri in &mesh.triangles {
            t.within(tri, lo, hi, &mut |c| part.push(key(c.map(|c| c.p))));
        }
        assert!(
            part.len() > 10 && part.len() * 3 < all.len(),
            "{} of {}",
            part.len(),
            all.len()
        );
        assert_eq!(part, expect);
    }
}
