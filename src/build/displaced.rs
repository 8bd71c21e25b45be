//! Displaced builds (paper §7.4) without a pre-tessellated mesh: memory and time follow the
//! voxels, not the micro-mesh.
//!
//! [`displace`] cuts every displaced triangle into micro-triangles of at most a leaf voxel; at
//! level 13 that is billions of them, more than memory holds. Here the octree is cut at the
//! *cube level* `L = levels − DEPTH` (0 when `levels ≤ DEPTH`): every cube of level `L` that
//! the displaced surface can reach builds its own subtree from a micro-mesh of its own, the
//! micro-triangles of [`displace`] (the same bisection, midpoints and displaced corners, bit
//! for bit: [`Tessellator::within`]) whose bounds touch the cube, found by walking each base
//! triangle's bisection and skipping the parts whose conservative bounds (flat bounds widened
//! by the largest |height × scale| of the material) miss the cube, plus the undisplaced
//! triangles that touch it. Each cube's triangles are clipped to the cube (its root pieces),
//! then the cube is built like a whole mesh (slices, contours, attributes, refinement) for the
//! `DEPTH` levels below it, the geometry tolerance kept in world terms.
//!
//! Above the cubes (levels `0..L`) voxels have no contours and always refine: a voxel exists
//! where one of its cubes exists (has a piece), its colour and normal are the mean of those of
//! its descendants one level below the cubes (each such voxel weighs the same, about the area
//! of surface it holds).
//!
//! **The same bytes for any thread count and slicing:** which cubes exist, their micro-meshes
//! and their order (Morton) depend on the mesh, the options and the level only; each cube's
//! subtree is a build that does not depend on its slices or threads; the subtrees are joined
//! in Morton order below the top levels, laid out level by level.
//!
//! **No cracks:** a cube holds every micro-triangle that reaches it, and its micro-triangles
//! are [`displace`]'s, whose edge cut points depend on the edge's ends alone: neighbouring
//! cubes see the same displaced points, and the triangle baseline (`esvo render
//! --displacement`, `esvo tessellate`) ray casts the same surface.
//!
//! **What differs from a build of the pre-tessellated mesh:** the voxels above the cube level
//! have no contours; below it, the pieces are clipped from the cube's box rather than replayed
//! from the root (other rounding); and the attribute test of a cube's children packs them in
//! their own DXT blocks, while the tree packs the children of sibling cubes together (the
//! level below the cubes may differ from its tolerance by the DXT block's spread).
//!
//! [`displace`]: crate::mesh::displace::displace

use std::sync::atomic::{AtomicU64, Ordering};

use glam::{DVec3, Vec3, Vec4};
use rayon::prelude::*;

use crate::mesh::displace::{mesh_bytes, DisplaceOptions, DisplaceReport, Tessellator};
use crate::mesh::{Mesh, Triangle};
use crate::octree::transform::mesh_space;
use crate::octree::{AttributeKind, TreeNode, MAX_LEVELS};

use super::build_slice::{SliceOptions, SliceReport};
use super::clip::{self, Piece};
use super::{boundary_edges, finish, stage, uniform_color, BuildError, BuildOptions, Built};
use super::{Ctx, Frag, Progress};
use crate::dxt;

/// Levels each cube builds below itself: the cube level is `levels − DEPTH`. A micro-triangle
/// is clipped at about `DEPTH` levels (the build's cost per micro-triangle); a cube holds about
/// `2·4^DEPTH` micro-triangles of a surface crossing it.
pub const DEPTH: u32 = 3;

/// One cube's result.
struct Cube {
    /// Morton key at the cube level.
    key: u64,
    xyz: [u32; 3],
    frag: Frag,
    /// Its attributes' sums, for the voxels above it.
    sums: Sums,
    slices: Vec<SliceReport>,
    triangles: usize,
    bytes: u64,
}

/// Σ weight·colour (linear RGBA), Σ weight·normal, Σ weight, the voxels summed, the normal
/// of a zero sum.
#[derive(Clone, Copy, Default)]
struct Sums {
    color: [f64; 4],
    normal: [f64; 3],
    weight: f64,
    pieces: u64,
    fallback: Vec3,
}

impl Sums {
    fn add(&mut self, o: &Sums) {
        if self.pieces == 0 {
            self.fallback = o.fallback;
        }
        for i in 0..4 {
            self.color[i] += o.color[i];
        }
        for i in 0..3 {
            self.normal[i] += o.normal[i];
        }
        self.weight += o.weight;
        self.pieces += o.pieces;
    }

    /// The stored colour (sRGB RGBA8) and normal, encoded as [`Ctx::children`] encodes them.
    fn attributes(&self, uniform: Option<[u8; 4]>) -> ([u8; 4], Vec3) {
        let w = if self.weight > 0.0 { self.weight } else { 1.0 };
        let col = Vec4::from_array(self.color.map(|c| (c / w) as f32));
        let nrm = Vec3::from_array(self.normal.map(|c| (c / w) as f32));
        let normal = if nrm.length_squared() > 1e-20 {
            nrm.normalize()
        } else {
            self.fallback
        };
        let e = crate::srgb::encode;
        (
            uniform.unwrap_or([e(col.x), e(col.y), e(col.z), 255]),
            normal,
        )
    }
}

/// Interleave the bits of `xyz` (x lowest): sorting by it is depth-first order, siblings in
/// child order.
fn morton(xyz: [u32; 3], level: u32) -> u64 {
    let mut k = 0u64;
    for b in (0..level).rev() {
        for (i, x) in xyz.iter().enumerate() {
            k |= ((x >> b & 1) as u64) << (3 * b + i as u32);
        }
    }
    k
}

/// Build `mesh` displaced as `d` says (see the module's comment), with `opts`, the cubes'
/// slices as `slice_opts` says; the build, every cube's slices (in cube order) and what the
/// displacement made. A mesh without height maps is an ordinary build ([`super::build_slices`]).
pub fn build_displaced(
    mesh: &Mesh,
    opts: &BuildOptions,
    d: &DisplaceOptions,
    progress: &Progress,
    slice_opts: &SliceOptions,
) -> Result<(Built, Vec<SliceReport>, DisplaceReport), BuildError> {
    if !(1..=MAX_LEVELS).contains(&opts.levels) {
        return Err(BuildError::Levels(opts.levels));
    }
    let d = DisplaceOptions {
        levels: opts.levels,
        ..*d
    };
    let tess = Tessellator::new(mesh, &d).map_err(|e| BuildError::Displace(e.to_string()))?;
    let reach: Vec<Option<f64>> = mesh.triangles.iter().map(|t| tess.reach(t)).collect();
    let displaced = reach.iter().filter(|r| r.is_some()).count();
    let mut report = DisplaceReport {
        scale: d.scale,
        displaced,
        ..Default::default()
    };
    if displaced == 0 {
        let (built, slices) = super::build_slices(mesh, opts, progress, slice_opts)?;
        report.triangles = mesh.triangles.len();
        report.largest_step_triangles = mesh.triangles.len();
        report.bytes = mesh_bytes(mesh);
        return Ok((built, slices, report));
    }
    // Bounds: each triangle's, the displaced ones widened by their reach.
    let (mut blo, mut bhi) = (DVec3::INFINITY, DVec3::NEG_INFINITY);
    for (t, r) in mesh.triangles.iter().zip(&reach) {
        let r = r.unwrap_or(0.0);
        for &i in &t.v {
            let p = mesh.positions[i as usize];
            blo = blo.min(p - r);
            bhi = bhi.max(p + r);
        }
    }
    let origin = crate::mesh::origin_of((blo, bhi));
    let (transform, to_unit) =
        mesh_space((blo, bhi), origin).map_err(|_| BuildError::ZeroExtent)?;
    let size = transform.size;
    let cube_level = opts.levels.saturating_sub(DEPTH);
    let cube_size = (-(cube_level as f64)).exp2();
    report.cube_level = cube_level;
    let uniform = uniform_color(mesh);

    // Which cubes each triangle can reach: descend from the root, testing the flat triangle
    // against each box widened by the triangle's reach.
    let unit: Vec<[DVec3; 3]> = mesh
        .triangles
        .iter()
        .map(|t| t.v.map(|i| to_unit(mesh.positions[i as usize])))
        .collect();
    let mut pairs: Vec<(u64, u32)> = (0..mesh.triangles.len())
        .into_par_iter()
        .flat_map_iter(|t| {
            let r = reach[t].unwrap_or(0.0) / size + cube_size * 1e-6;
            let mut out = Vec::new();
            reach_cubes(unit[t], r, 0, [0; 3], cube_level, &mut |xyz| {
                out.push((morton(xyz, cube_level), t as u32))
            });
            out
        })
        .collect();
    pairs.par_sort_unstable();
    let mut cubes: Vec<(u64, std::ops::Range<usize>)> = Vec::new();
    for (i, &(k, _)) in pairs.iter().enumerate() {
        match cubes.last_mut() {
            Some((last, r)) if *last == k => r.end = i + 1,
            _ => cubes.push((k, i..i + 1)),
        }
    }
    progress.stage.store(stage::SLICES, Ordering::Relaxed);
    let done = AtomicU64::new(0);
    let n = cubes.len() as u64;
    let built: Vec<Option<Cube>> = cubes
        .par_iter()
        .map(|(key, range)| {
            let tris: Vec<u32> = pairs[range.clone()].iter().map(|p| p.1).collect();
            let xyz = unmorton(*key, cube_level);
            let c = build_cube(
                mesh, opts, &d, &tess, &reach, &to_unit, size, cube_level, xyz, *key, &tris,
                uniform, slice_opts, progress,
            );
            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress.work_done.fetch_max(
                ((Progress::WORK as u128 * k as u128) / n as u128) as u64,
                Ordering::Relaxed,
            );
            c
        })
        .collect::<Result<_, _>>()?;
    let cubes: Vec<Cube> = built.into_iter().flatten().collect();
    report.cubes = cubes.len();
    report.triangles = cubes.iter().map(|c| c.triangles).sum();
    if let Some(c) = cubes
        .iter()
        .max_by_key(|c| (c.triangles, std::cmp::Reverse(c.key)))
    {
        report.largest_step_triangles = c.triangles;
        report.bytes = c.bytes;
    }
    let (frag, slices) = if cubes.is_empty() {
        (None, Vec::new())
    } else {
        let top = cubes_top(&cubes, cube_level);
        let (f, s) = join(top, cubes, opts, uniform, progress);
        (Some(f), s)
    };
    let tree = finish(opts, uniform, frag, progress);
    Ok((
        Built {
            tree,
            transform,
            color_varies: uniform.is_none(),
            uniform_color: uniform,
        },
        slices,
        report,
    ))
}

fn unmorton(k: u64, level: u32) -> [u32; 3] {
    let mut xyz = [0u32; 3];
    for b in 0..level {
        for (i, x) in xyz.iter_mut().enumerate() {
            *x |= ((k >> (3 * b + i as u32) & 1) as u32) << b;
        }
    }
    xyz
}

/// Call `out` with each cube of level `bottom` below the cube `xyz` of `level` that the
/// triangle `t` (unit space) touches when the boxes are widened by `r`.
fn reach_cubes(
    t: [DVec3; 3],
    r: f64,
    level: u32,
    xyz: [u32; 3],
    bottom: u32,
    out: &mut dyn FnMut([u32; 3]),
) {
    let s = (-(level as f64)).exp2();
    let lo = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * s;
    if !clip::triangle_overlaps_box(t, lo - r, lo + s + r) {
        return;
    }
    if level == bottom {
        out(xyz);
        return;
    }
    for c in 0..8u32 {
        let x = [
            2 * xyz[0] + (c & 1),
            2 * xyz[1] + (c >> 1 & 1),
            2 * xyz[2] + (c >> 2 & 1),
        ];
        reach_cubes(t, r, level + 1, x, bottom, out);
    }
}

/// Build one cube (`None` when nothing of the surface is inside it).
#[allow(clippy::too_many_arguments)]
fn build_cube(
    mesh: &Mesh,
    opts: &BuildOptions,
    d: &DisplaceOptions,
    tess: &Tessellator,
    reach: &[Option<f64>],
    to_unit: &dyn Fn(DVec3) -> DVec3,
    size: f64,
    cube_level: u32,
    xyz: [u32; 3],
    key: u64,
    tris: &[u32],
    uniform: Option<[u8; 4]>,
    slice_opts: &SliceOptions,
    progress: &Progress,
) -> Result<Option<Cube>, BuildError> {
    let scale = (cube_level as f64).exp2();
    let cs = 1.0 / scale;
    let lo_unit = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * cs;
    // The cube in world units, with a margin for the rounding of the maps.
    let tr = to_unit(DVec3::ZERO);
    let margin = cs * size * 1e-6;
    let lo_w = (lo_unit - tr) * size - margin;
    let hi_w = (lo_unit + cs - tr) * size + margin;
    let local = |p: DVec3| (to_unit(p) - lo_unit) * scale;
    let mut m = Mesh {
        positions: Vec::new(),
        normals: Vec::new(),
        uvs: Vec::new(),
        colors: mesh.colors.as_ref().map(|_| Vec::new()),
        triangles: Vec::new(),
        materials: mesh.materials.clone(),
        textures: Vec::new(),
        bounds: (DVec3::ZERO, DVec3::ONE),
        report: Default::default(),
    };
    let mut corners: Vec<[DVec3; 3]> = Vec::new();
    let mut too_many = false;
    let max = d.max_triangles;
    let mut push = |m: &mut Mesh,
                    p: [DVec3; 3],
                    n: [Vec3; 3],
                    uv: [glam::Vec2; 3],
                    c: [Vec4; 3],
                    material: u32| {
        let q = p.map(local);
        // Only triangles with a piece inside the cube: the cube's root pieces.
        if clip::clip_to_unit_cube(&Piece::triangle(0, q)).is_none() {
            return;
        }
        let base = m.positions.len() as u32;
        m.positions.extend(p);
        m.normals.extend(n);
        m.uvs.extend(uv);
        if let Some(cs) = &mut m.colors {
            cs.extend(c);
        }
        m.triangles.push(Triangle {
            v: [base, base + 1, base + 2],
            material,
        });
        corners.push(q);
    };
    for &t in tris {
        let tri = &mesh.triangles[t as usize];
        if reach[t as usize].is_some() {
            tess.within(tri, lo_w, hi_w, &mut |c| {
                if too_many {
                    return;
                }
                push(
                    &mut m,
                    c.map(|c| c.p),
                    c.map(|c| c.n),
                    c.map(|c| c.uv),
                    c.map(|c| c.c),
                    tri.material,
                );
                too_many = m.triangles.len() as u64 > max;
            });
        } else {
            let i = tri.v.map(|i| i as usize);
            push(
                &mut m,
                i.map(|i| mesh.positions[i]),
                i.map(|i| mesh.normals[i]),
                i.map(|i| mesh.uvs[i]),
                i.map(|i| mesh.colors.as_ref().map_or(Vec4::ONE, |c| c[i])),
                tri.material,
            );
        }
        if too_many {
            return Err(BuildError::Displace(
                crate::mesh::displace::DisplaceError::TooManyInCube {
                    levels: opts.levels,
                    max,
                    cube_level,
                }
                .to_string(),
            ));
        }
    }
    let sub_opts = BuildOptions {
        levels: opts.levels - cube_level,
        ..*opts
    };
    let boundary = if opts.contours {
        boundary_edges(&m)
    } else {
        Vec::new()
    };
    let sub_progress = Progress::default();
    let mut ctx = Ctx::from_parts(&m, &sub_opts, corners, boundary, uniform, &sub_progress);
    if ctx.tris.is_empty() {
        return Ok(None);
    }
    ctx.textures = &mesh.textures;
    ctx.clip_root = true;
    // The geometry tolerance in world terms: a cube voxel of `contour_error` of the whole tree.
    ctx.threshold = (-(opts.contour_error as f64)).exp2() * 3f64.sqrt() * scale;
    let (frag, slices) = ctx.build_slices(slice_opts)?;
    progress.voxels.fetch_add(
        sub_progress.voxels.load(Ordering::Relaxed),
        Ordering::Relaxed,
    );
    progress
        .slices
        .fetch_add(slices.len() as u64, Ordering::Relaxed);
    progress
        .slices_done
        .fetch_add(slices.len() as u64, Ordering::Relaxed);
    let root = frag.nodes[0];
    if root.valid == 0 {
        return Ok(None);
    }
    // The cube's own attributes: the mean of its children's (each child voxel weighs the
    // same: about the area of surface in it).
    let mut sums = Sums {
        weight: root.valid.count_ones() as f64,
        pieces: root.valid.count_ones() as u64,
        fallback: ctx.normals[0].as_vec3(),
        ..Default::default()
    };
    for j in 0..root.valid.count_ones() as usize {
        let a = root.attr as usize + j;
        if let (Some(&c), Some(&n)) = (frag.colors.get(a), frag.normals.get(a)) {
            let c = dxt::decode_color(c);
            for (s, c) in sums.color.iter_mut().zip(c).take(3) {
                *s += crate::srgb::decode(c) as f64;
            }
            sums.color[3] += 1.0;
            let n = dxt::decode_normal(n).to_array();
            for (s, n) in sums.normal.iter_mut().zip(n) {
                *s += n as f64;
            }
        }
    }
    let triangles = m.triangles.len();
    let bytes = mesh_bytes(&m);
    Ok(Some(Cube {
        key,
        xyz,
        frag,
        sums,
        slices,
        triangles,
        bytes,
    }))
}

/// The voxels above the cubes, level by level (level 0 first): per level, each voxel's
/// position, attribute sums and the range of its children in the next level (the cubes for
/// the last).
type Top = Vec<Vec<([u32; 3], Sums, std::ops::Range<usize>)>>;

fn cubes_top(cubes: &[Cube], cube_level: u32) -> Top {
    let mut levels: Top = Vec::new();
    let mut below: Vec<([u32; 3], Sums)> = cubes.iter().map(|c| (c.xyz, c.sums)).collect();
    for _ in 0..cube_level {
        let mut up: Vec<([u32; 3], Sums, std::ops::Range<usize>)> = Vec::new();
        for (i, (xyz, s)) in below.iter().enumerate() {
            let p = xyz.map(|x| x >> 1);
            match up.last_mut() {
                Some((q, sums, r)) if *q == p => {
                    sums.add(s);
                    r.end = i + 1;
                }
                _ => {
                    let mut sums = Sums::default();
                    sums.add(s);
                    up.push((p, sums, i..i + 1));
                }
            }
        }
        below = up.iter().map(|(x, s, _)| (*x, *s)).collect();
        levels.push(up);
    }
    levels.reverse();
    levels
}

/// The tree's fragment: the top levels (no contours, every voxel refined), then each cube's
/// subtree in cube order, and the cubes' slices in the same order.
fn join(
    top: Top,
    cubes: Vec<Cube>,
    opts: &BuildOptions,
    uniform: Option<[u8; 4]>,
    progress: &Progress,
) -> (Frag, Vec<SliceReport>) {
    let mut out = Frag::default();
    // Node indices: the top levels one after the other, then the cubes.
    let mut first = 0usize;
    let mut starts = Vec::new();
    for lv in &top {
        starts.push(first);
        first += lv.len();
    }
    let cubes_at = first;
    out.nodes = vec![TreeNode::default(); cubes_at + cubes.len()];
    let attributes = opts.attributes != AttributeKind::None;
    let sums_of = |l: usize, i: usize| -> Sums {
        if l + 1 < top.len() {
            top[l + 1][i].1
        } else {
            cubes[i].sums
        }
    };
    let xyz_of = |l: usize, i: usize| -> [u32; 3] {
        if l + 1 < top.len() {
            top[l + 1][i].0
        } else {
            cubes[i].xyz
        }
    };
    let mut voxels = 0u64;
    for (l, lv) in top.iter().enumerate() {
        let child_start = if l + 1 < top.len() {
            starts[l + 1]
        } else {
            cubes_at
        };
        for (j, (_, _, r)) in lv.iter().enumerate() {
            let mut node = TreeNode {
                first_contour: out.contours.len() as u32,
                attr: out.colors.len() as u32,
                first_child: (child_start + r.start) as u32,
                ..Default::default()
            };
            for i in r.clone() {
                let x = xyz_of(l, i);
                let c = (x[0] & 1) | (x[1] & 1) << 1 | (x[2] & 1) << 2;
                node.valid |= 1 << c;
                node.nonleaf |= 1 << c;
                if attributes {
                    let (color, normal) = sums_of(l, i).attributes(uniform);
                    out.colors.push(dxt::encode_color(color));
                    out.normals.push(dxt::encode_normal(normal));
                }
                voxels += 1;
            }
            out.nodes[starts[l] + j] = node;
        }
    }
    progress.voxels.fetch_add(voxels, Ordering::Relaxed);
    let mut slices = Vec::new();
    for (i, c) in cubes.into_iter().enumerate() {
        let f = c.frag;
        let b = out.nodes.len() as u32;
        let (cb, ab) = (out.contours.len() as u32, out.colors.len() as u32);
        let fix = |mut node: TreeNode| {
            if node.nonleaf != 0 {
                node.first_child = node.first_child - 1 + b;
            }
            node.first_contour += cb;
            node.attr += ab;
            node
        };
        out.nodes[cubes_at + i] = fix(f.nodes[0]);
        out.nodes.extend(f.nodes[1..].iter().map(|n| fix(*n)));
        out.contours.extend(f.contours);
        out.colors.extend(f.colors);
        out.normals.extend(f.normals);
        slices.extend(c.slices);
    }
    (out, slices)
}
