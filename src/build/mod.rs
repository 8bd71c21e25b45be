//! `build`: triangle meshes to octrees with contours and compressed attributes (paper §7.1-7.3).
//!
//! Top-down: each voxel receives the pieces of the triangles that touch it (clipped
//! conservatively, [`clip`]), splits them among its 8 children, gives each child a colour and a
//! normal (area- and alpha-weighted box filter over the pieces, the texture filtered over each
//! piece's UV polygon) and, with contours, a slab ([`shaper`]). A child is refined further
//! while its geometry (with contours) or its *encoded* attributes are outside the tolerances
//! of any input value inside it (the texture over every piece, exactly or by min/max mips; the normals at the
//! pieces' corners), up to `levels`: the attribute test encodes exactly what is stored (DXT: the children of a group of sibling voxels packed into
//! blocks of 16 texels, as the tree stores them), so every voxel that stops refining keeps its
//! tolerances. A mesh with one colour everywhere ([`uniform_color`]) never refines on colour and
//! stores the colour once.
//!
//! The build goes top-down slice by slice ([`build_slice`]): a build slice is a cube and the build data
//! of its root voxels (REFINE flags, position, triangle indices, ancestor contours); building it
//! makes a few levels of voxels, depth first, and the build data of its child slices, which its
//! parent splits from an estimate aiming at about 1 MB of output each and spills to a temporary
//! file (a sibling group, whose children the attribute test encodes together, is never split
//! between slices). Slices are the unit of parallel work; the finished slices are joined in an order given
//! by the mesh alone, so the output is the same for any thread count. [`Progress`] reports how
//! far a build is.

pub mod build_slice;
pub mod clip;
pub mod displaced;
pub mod report;
pub mod shaper;
pub mod shard;

use std::sync::atomic::{AtomicU64, Ordering};

use glam::{DVec2, DVec3, Vec2, Vec3, Vec4};
use rayon::prelude::*;

use crate::dxt::{self, Texel};
use crate::mesh::{AlphaMode, Mesh};
use crate::octree::transform::{mesh_space, Transform};
use crate::octree::tree::group_blocks;
use crate::octree::{AttributeKind, TreeNode, VoxelTree, MAX_LEVELS};

use clip::Piece;
use shaper::Polyhedron;

/// Build parameters, named as on the command line.
#[derive(Clone, Copy, Debug)]
pub struct BuildOptions {
    /// Deepest level (1..=23).
    pub levels: u32,
    pub contours: bool,
    /// Geometry tolerance with contours: the diagonal of a cube voxel at this level.
    pub contour_error: u32,
    /// Largest colour error per channel, 0..1 (of 255 sRGB steps).
    pub color_error: f32,
    /// Largest normal error, as the length of the difference of unit vectors.
    pub normal_error: f32,
    pub attributes: AttributeKind,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            levels: 10,
            contours: true,
            contour_error: 15,
            color_error: 16.0 / 255.0,
            normal_error: 0.15,
            attributes: AttributeKind::Dxt,
        }
    }
}

/// What a build made.
pub struct Built {
    pub tree: VoxelTree,
    pub transform: Transform,
    /// Whether colours vary over the mesh (when not, colour never drives refinement).
    pub color_varies: bool,
    /// The mesh's one colour (sRGB RGBA8) when it has no colour variation; every voxel has it.
    pub uniform_color: Option<[u8; 4]>,
}

/// Why a mesh cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("--levels {0}: expected 1..=23")]
    Levels(u32),
    #[error("the mesh has no extent (all vertices at one point)")]
    ZeroExtent,
    #[error("build data store: {0}")]
    Store(#[from] std::io::Error),
    #[error("build data: {0}")]
    BuildData(String),
    #[error("{0}")]
    Displace(String),
}

/// Build stages, as reported by [`Progress::stage`].
pub mod stage {
    /// Preparing the triangles.
    pub const PREPARE: u64 = 0;
    /// Building slices.
    pub const SLICES: u64 = 1;
    /// DXT encoding of the finished tree.
    pub const ENCODE: u64 = 2;
    /// Finished.
    pub const DONE: u64 = 3;
}

/// Live counters of a running build, for a progress display (read them from another thread).
///
/// Work is the surface area: the root holds [`Progress::WORK`] units, each voxel hands its units
/// to its children in proportion to the area of their pieces, and units count as done when a
/// leaf is made or a small enough subtree is finished (a voxel at a slice's bottom carries its
/// units in its build data). `work_done` reaches `WORK` exactly at the end of the voxel pass;
/// the fraction estimates the part of the build done.
#[derive(Debug, Default)]
pub struct Progress {
    /// Voxels made so far.
    pub voxels: AtomicU64,
    /// Work units done, out of [`Progress::WORK`].
    pub work_done: AtomicU64,
    /// Build slices known so far (a slice's children become known when it is built).
    pub slices: AtomicU64,
    pub slices_done: AtomicU64,
    /// One of the [`stage`] constants.
    pub stage: AtomicU64,
}

impl Progress {
    /// Work units of the whole build.
    pub const WORK: u64 = 1 << 32;
    /// Below this many units a subtree reports its work when it is finished instead of handing
    /// it down (about a millionth of the build).
    const GRAIN: u64 = Self::WORK >> 20;

    /// Part of the voxel pass done, 0..=1.
    pub fn fraction(&self) -> f64 {
        self.work_done.load(Ordering::Relaxed) as f64 / Self::WORK as f64
    }
}

struct Ctx<'a> {
    mesh: &'a Mesh,
    /// The textures of `mesh`'s materials (a displaced build's cubes keep them elsewhere).
    textures: &'a [crate::mesh::Texture],
    /// Whether a root piece is its triangle clipped to the unit cube (a displaced build's
    /// cubes hold triangles that reach beyond them), else the whole triangle.
    clip_root: bool,
    opts: BuildOptions,
    tris: Vec<[DVec3; 3]>,
    normals: Vec<DVec3>,
    /// Per triangle, which of its edges lie on the surface boundary (see [`boundary_edges`]).
    boundary: Vec<u8>,
    threshold: f64,
    uniform_color: Option<[u8; 4]>,
    progress: &'a Progress,
}

/// Colours and normals are built raw (one pair per valid child); DXT is encoded at the end.
#[derive(Default)]
struct Frag {
    nodes: Vec<TreeNode>,
    contours: Vec<u32>,
    colors: Vec<u32>,
    normals: Vec<u32>,
}

struct Child {
    c: u32,
    pieces: Vec<Piece>,
    /// With contours: the voxel's cube cut by its own and its ancestors' slabs.
    shape: Option<Polyhedron>,
    contour: Option<u32>,
    color: [u8; 4],
    normal: Vec3,
    refine: bool,
    /// Whether the geometry asked for refinement (REFINE-GEOMETRY; else attributes did).
    geometry: bool,
    /// Bounds of the input values inside the voxel, for the attribute test; emptied by it.
    inputs: Inputs,
}

/// What the attribute test of a voxel reads of its input: bounds of every value inside it.
#[derive(Default)]
struct Inputs {
    /// Linear RGB minimum and maximum of every colour on the voxel's pieces, conservative;
    /// `None` where colour cannot vary (one colour everywhere) or is not tested.
    color: Option<(Vec3, Vec3)>,
    /// The interpolated normals at the pieces' corners: they bound the normal's variation
    /// over each piece.
    normals: Vec<Vec3>,
}

impl Child {
    /// Integer coordinates at the level below a parent at `xyz`.
    fn xyz(&self, parent: [u32; 3]) -> [u32; 3] {
        [
            2 * parent[0] + (self.c & 1),
            2 * parent[1] + (self.c >> 1 & 1),
            2 * parent[2] + (self.c >> 2 & 1),
        ]
    }
}

fn child_lo(lo: DVec3, size: f64, c: u32) -> DVec3 {
    lo + DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * (size * 0.5)
}

impl Ctx<'_> {
    /// The piece of triangle `t` that the root holds (`None`: none, only with `clip_root`).
    fn root_piece(&self, t: u32) -> Option<Piece> {
        let p = Piece::triangle(t, self.tris[t as usize]);
        if self.clip_root {
            clip::clip_to_unit_cube(&p)
        } else {
            Some(p)
        }
    }

    /// Barycentric coordinates of `p` in triangle `t` (projected onto its plane).
    fn bary(&self, t: u32, p: DVec3) -> DVec3 {
        let [a, b, c] = self.tris[t as usize];
        let (v0, v1, v2) = (b - a, c - a, p - a);
        let (d00, d01, d11, d20, d21) =
            (v0.dot(v0), v0.dot(v1), v1.dot(v1), v2.dot(v0), v2.dot(v1));
        let den = d00 * d11 - d01 * d01;
        if den <= 0.0 {
            return DVec3::splat(1.0 / 3.0);
        }
        let v = (d11 * d20 - d01 * d21) / den;
        let w = (d00 * d21 - d01 * d20) / den;
        DVec3::new(1.0 - v - w, v, w)
    }

    /// Colour (linear RGBA), normal and filter weight of one piece, and (with `inputs`) the
    /// bounds of its input values added to them.
    ///
    /// The colour is the box filter of the material over the piece: base colour times the
    /// area-weighted average of the texture's bilinear reconstruction (the surface that the
    /// triangles show) over the piece's UV polygon ([`Texture::box_filter`], on the mip level
    /// where the polygon spans a few texels), times the vertex colours' average (their value at the centroid, as they are linear over the triangle). The normal
    /// is the interpolated vertex normal's average (at the centroid). The weight is the area
    /// times the colour's alpha (0 or 1 for alpha masks).
    ///
    /// The bounds are conservative: the colour's range is the base colour times the texture's
    /// range over the piece's UV rectangle ([`Texture::bilinear_range`]) times the range
    /// of the vertex colours at the piece's corners (they vary linearly, so their extremes lie
    /// there); the normals are the interpolated normals at the piece's corners.
    ///
    /// [`Texture::box_filter`]: crate::mesh::Texture::box_filter
    /// [`Texture::bilinear_range`]: crate::mesh::Texture::bilinear_range
    fn sample(&self, p: &Piece, inputs: Option<&mut Inputs>) -> (Vec4, Vec3, f64) {
        let m = self.mesh;
        let tri = m.triangles[p.tri as usize];
        let (area, centroid) = p.area_centroid();
        let [i0, i1, i2] = tri.v.map(|i| i as usize);
        let normal_at = |b: DVec3| {
            let b = b.as_vec3();
            let n = m.normals[i0] * b.x + m.normals[i1] * b.y + m.normals[i2] * b.z;
            if n.length_squared() > 1e-20 {
                n.normalize()
            } else {
                self.normals[p.tri as usize].as_vec3()
            }
        };
        let n = normal_at(self.bary(p.tri, centroid));
        let material = &m.materials[tri.material as usize];
        let texture = material.texture.and_then(|i| self.textures.get(i as usize));
        let alpha_texture = material
            .alpha_texture
            .and_then(|i| self.textures.get(i as usize));
        let textured = texture.is_some() || alpha_texture.is_some();
        let verts = p.verts();
        let mut bary = [DVec3::ZERO; clip::MAX_VERTS];
        if textured || inputs.is_some() {
            for (b, v) in bary.iter_mut().zip(verts) {
                *b = self.bary(p.tri, *v);
            }
        }
        let bary = &bary[..verts.len()];
        let mut uv = [DVec2::ZERO; clip::MAX_VERTS];
        if textured {
            let [u0, u1, u2] = [i0, i1, i2].map(|i| m.uvs[i].as_dvec2());
            for (t, b) in uv.iter_mut().zip(bary) {
                *t = u0 * b.x + u1 * b.y + u2 * b.z;
            }
        }
        let uv = &uv[..verts.len()];
        let mut color = material.base_color;
        if let Some(t) = texture {
            color *= t.box_filter(uv);
        }
        if let Some(t) = alpha_texture {
            color.w *= t.box_filter(uv).w;
        }
        let vertex_color = |b: &DVec3| {
            m.colors.as_ref().map(|vc| {
                let b = b.as_vec3();
                vc[i0] * b.x + vc[i1] * b.y + vc[i2] * b.z
            })
        };
        if let Some(vc) = vertex_color(&self.bary(p.tri, centroid)) {
            // Vertex colours are linear in the triangle: the value at the piece's centroid is
            // their average over the piece, so they filter like texture colours.
            color *= vc;
        }
        if let Some(inputs) = inputs {
            for b in bary {
                let nv = normal_at(*b);
                if inputs.normals.last() != Some(&nv) {
                    inputs.normals.push(nv);
                }
            }
            if self.uniform_color.is_none() {
                let mut lo = material.base_color.truncate().max(Vec3::ZERO);
                let mut hi = lo;
                if let Some(t) = texture {
                    let (a, b) = uv.iter().fold(
                        (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY)),
                        |(a, b), t| (a.min(*t), b.max(*t)),
                    );
                    let (tl, th) = t.bilinear_range(a, b);
                    lo *= tl.truncate();
                    hi *= th.truncate();
                }
                if m.colors.is_some() {
                    let (a, b) = bary
                        .iter()
                        .filter_map(vertex_color)
                        .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(a, b), c| {
                            (a.min(c.truncate()), b.max(c.truncate()))
                        });
                    lo *= a.max(Vec3::ZERO);
                    hi *= b.max(Vec3::ZERO);
                }
                inputs.color = Some(match inputs.color {
                    None => (lo, hi),
                    Some((l, h)) => (l.min(lo), h.max(hi)),
                });
            }
        }
        let alpha = match material.alpha_mode {
            AlphaMode::Opaque => 1.0,
            AlphaMode::Mask(cut) => (color.w >= cut) as u32 as f32,
            AlphaMode::Blend => color.w,
        };
        (color, n, area.max(1e-30) * alpha as f64)
    }

    /// Whether a piece is cut away entirely by its material's alpha mask.
    fn masked_out(&self, p: &Piece) -> bool {
        let tri = self.mesh.triangles[p.tri as usize];
        let material = &self.mesh.materials[tri.material as usize];
        let AlphaMode::Mask(cut) = material.alpha_mode else {
            return false;
        };
        let m = self.mesh;
        let mut lo = Vec2::splat(f32::INFINITY);
        let mut hi = Vec2::splat(f32::NEG_INFINITY);
        for v in p.verts() {
            let b = self.bary(p.tri, *v).as_vec3();
            let uv = m.uvs[tri.v[0] as usize] * b.x
                + m.uvs[tri.v[1] as usize] * b.y
                + m.uvs[tri.v[2] as usize] * b.z;
            lo = lo.min(uv);
            hi = hi.max(uv);
        }
        let mut max_alpha = material.base_color.w;
        if let Some(vc) = &m.colors {
            max_alpha *= tri
                .v
                .map(|i| vc[i as usize].w)
                .into_iter()
                .fold(0.0, f32::max);
        }
        if let Some(t) = material.texture.and_then(|i| self.textures.get(i as usize)) {
            max_alpha *= t.sample_range(lo, hi).1.w;
        }
        if let Some(t) = material
            .alpha_texture
            .and_then(|i| self.textures.get(i as usize))
        {
            max_alpha *= t.sample_range(lo, hi).1.w;
        }
        max_alpha < cut
    }

    /// The children of the non-leaf voxel at `level`, `xyz` with its `pieces` and (with
    /// contours) its `shape`: each child's pieces, shape, contour, attributes and whether its
    /// geometry refines further. The attribute test ([`Ctx::attribute_test`]) comes next, once
    /// the children of the siblings that share their DXT blocks are known.
    fn children(
        &self,
        level: u32,
        xyz: [u32; 3],
        pieces: &[Piece],
        shape: Option<&Polyhedron>,
    ) -> Vec<Child> {
        let size = (-(level as f64)).exp2();
        let lo = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * size;
        let mut split = clip::split8(pieces, lo, size);
        let mut kids = Vec::new();
        // Alpha masks can cut away every child of a voxel that its parent kept (the parent saw
        // a larger UV rectangle); the voxel then keeps its unmasked pieces.
        if !split.iter().all(|ps| ps.iter().all(|p| self.masked_out(p))) {
            for ps in &mut split {
                ps.retain(|p| !self.masked_out(p));
            }
        }
        let mask = (0..8).fold(0u8, |m, c| m | ((!split[c].is_empty()) as u8) << c);
        // Each child inherits the part of this voxel's shape inside its octant.
        let mut octants = shape.map(|s| s.octants(mask));
        for (c, ps) in split.into_iter().enumerate() {
            if ps.is_empty() {
                continue;
            }
            let inherited = octants.as_mut().and_then(|o| o[c].take());
            let c = c as u32;
            let (contour, refine_geometry, shape) = match inherited {
                Some(inherited) => {
                    let s = shaper::shape(
                        &ps,
                        child_lo(lo, size, c),
                        size * 0.5,
                        inherited,
                        self.threshold,
                        level + 1 < self.opts.levels,
                        &|t| shaper::ShaperTriangle {
                            corners: self.tris[t as usize],
                            normal: self.normals[t as usize],
                            boundary: self.boundary[t as usize],
                        },
                    );
                    (s.contour.map(|k| k.0), s.refine, Some(s.shape))
                }
                None => (None, true, None),
            };
            // Only a child that may refine is attribute-tested.
            let tested =
                self.opts.attributes != AttributeKind::None && level + 1 < self.opts.levels;
            let mut inputs = Inputs::default();
            let samples: Vec<(Vec4, Vec3, f64)> = ps
                .iter()
                .map(|p| self.sample(p, tested.then_some(&mut inputs)))
                .collect();
            let wsum: f64 = samples.iter().map(|s| s.2).sum();
            let (mut col, mut nrm) = (Vec4::ZERO, Vec3::ZERO);
            for (sc, sn, w) in &samples {
                let w = if wsum > 0.0 {
                    (*w / wsum) as f32
                } else {
                    1.0 / samples.len() as f32
                };
                col += *sc * w;
                nrm += *sn * w;
            }
            let normal = if nrm.length_squared() > 1e-20 {
                nrm.normalize()
            } else {
                self.normals[ps[0].tri as usize].as_vec3()
            };
            let color = self.uniform_color.unwrap_or([
                crate::srgb::encode(col.x),
                crate::srgb::encode(col.y),
                crate::srgb::encode(col.z),
                255,
            ]);
            kids.push(Child {
                c,
                pieces: ps,
                shape,
                contour,
                color,
                normal,
                refine: refine_geometry && level + 1 < self.opts.levels,
                geometry: refine_geometry && level + 1 < self.opts.levels,
                inputs,
            });
        }
        kids
    }

    /// Attribute refinement of the children of sibling voxels at `level` (`groups[i]` = the
    /// children of the sibling of rank i, in rank order): every child whose *stored* value —
    /// encoded exactly as the tree stores it — differs from any input value inside it by more
    /// than the tolerances refines (paper §7.3): a colour channel whose range over every texel
    /// of the child's pieces ([`Inputs::color`], in sRGB steps as the tolerance is measured)
    /// reaches beyond the stored value by more than `color_error`, or a normal at a piece's
    /// corner farther than `normal_error` from the stored normal. DXT encodes the siblings' children as one texel stream in
    /// blocks of 16 ([`group_blocks`]) from the same quantised colours and normals as
    /// [`encode_dxt`], so the blocks tested are the blocks stored. Children of the deepest
    /// level cannot refine.
    fn attribute_test(&self, level: u32, groups: &mut [&mut Vec<Child>]) {
        let last = level + 1 >= self.opts.levels;
        let open = groups.iter().any(|kids| kids.iter().any(|k| !k.refine));
        if self.opts.attributes == AttributeKind::None || last || !open {
            for k in groups.iter_mut().flat_map(|kids| kids.iter_mut()) {
                k.inputs = Inputs::default();
            }
            return;
        }
        let quantised = |k: &Child| {
            (
                dxt::decode_color(dxt::encode_color(k.color)),
                dxt::decode_normal(dxt::encode_normal(k.normal)),
            )
        };
        let blocks = match self.opts.attributes {
            AttributeKind::Dxt => {
                let texels: Vec<Texel> = groups
                    .iter()
                    .flat_map(|kids| kids.iter())
                    .map(|k| {
                        let (c, normal) = quantised(k);
                        Texel {
                            color: [c[0], c[1], c[2]],
                            normal,
                        }
                    })
                    .collect();
                group_blocks(&texels)
            }
            _ => Vec::new(),
        };
        for (t, k) in groups
            .iter_mut()
            .flat_map(|kids| kids.iter_mut())
            .enumerate()
        {
            let inputs = std::mem::take(&mut k.inputs);
            if k.refine {
                continue;
            }
            let (dc, dn) = match blocks.get(t / 16) {
                Some(b) => (
                    dxt::decode_block_color(b, t % 16),
                    dxt::decode_block_normal(b, t % 16),
                ),
                None => quantised(k),
            };
            let color_bad = inputs.color.is_some_and(|(lo, hi)| {
                (0..3).any(|i| {
                    let (lo, hi) = (crate::srgb::encode(lo[i]), crate::srgb::encode(hi[i]));
                    let d = dc[i] as f32;
                    (hi as f32 - d) / 255.0 > self.opts.color_error
                        || (d - lo as f32) / 255.0 > self.opts.color_error
                })
            });
            k.refine = color_bad
                || inputs
                    .normals
                    .iter()
                    .any(|n| (*n - dn).length() > self.opts.normal_error);
        }
    }

    /// The children of each refined child in `kids` (those of the voxel at `level`, `xyz`),
    /// attribute-tested together: what the slice builder takes for each of them.
    fn grandchildren(&self, level: u32, xyz: [u32; 3], kids: &mut [Child]) -> Vec<Vec<Child>> {
        let mut next: Vec<Vec<Child>> = kids
            .iter_mut()
            .filter(|k| k.refine)
            .map(|k| {
                let g = self.children(level + 1, k.xyz(xyz), &k.pieces, k.shape.as_ref());
                // Everything below this child is in its children now.
                k.pieces = Vec::new();
                k.shape = None;
                g
            })
            .collect();
        self.attribute_test(level + 1, &mut next.iter_mut().collect::<Vec<_>>());
        next
    }

    /// Write node `n` for its children `kids` (masks, contours, raw attributes) and reserve the
    /// slots of its non-leaf children, which follow in child order from the returned index.
    fn store_node(&self, out: &mut Frag, n: usize, kids: &[Child]) -> usize {
        self.progress
            .voxels
            .fetch_add(kids.len() as u64, Ordering::Relaxed);
        let mut node = TreeNode {
            first_contour: out.contours.len() as u32,
            attr: out.colors.len() as u32,
            ..Default::default()
        };
        for k in kids {
            node.valid |= 1 << k.c;
            if let Some(w) = k.contour {
                node.contour_mask |= 1 << k.c;
                out.contours.push(w);
            }
            if self.opts.attributes != AttributeKind::None {
                out.colors.push(dxt::encode_color(k.color));
                out.normals.push(dxt::encode_normal(k.normal));
            }
            if k.refine {
                node.nonleaf |= 1 << k.c;
            }
        }
        let first = out.nodes.len();
        node.first_child = first as u32;
        out.nodes[n] = node;
        out.nodes.resize(
            first + node.nonleaf.count_ones() as usize,
            TreeNode::default(),
        );
        first
    }

    /// Hand `work` progress units down to the children in proportion to the area of their
    /// pieces (the last one takes the rounding rest). Returns the shares of the non-leaf
    /// children and the units that stay with the parent: the leaves' shares, or all of them
    /// below the grain.
    fn split_work(&self, kids: &[Child], work: u64) -> (Vec<u64>, u64) {
        if work < Progress::GRAIN || kids.is_empty() {
            return (vec![0; kids.len()], work);
        }
        let areas: Vec<f64> = kids
            .iter()
            .map(|k| k.pieces.iter().map(|p| p.area_centroid().0).sum())
            .collect();
        let total: f64 = areas.iter().sum();
        let (mut shares, mut left, mut kept) = (Vec::with_capacity(kids.len()), work, 0);
        for (i, (k, a)) in kids.iter().zip(&areas).enumerate() {
            let share = if i + 1 == kids.len() {
                left
            } else if total > 0.0 {
                ((work as f64 * (a / total)) as u64).min(left)
            } else {
                work / kids.len() as u64
            };
            left -= share;
            if k.refine {
                shares.push(share);
            } else {
                shares.push(0);
                kept += share;
            }
        }
        (shares, kept)
    }
}

/// The one colour (sRGB RGBA8, opaque) of every surface point when the mesh has no colour
/// variation: every material that its triangles use has the same base colour, times a texture
/// that is constant in RGB where there is one (alpha may vary: it only weights and masks).
/// `None` when colours vary or there are no triangles.
pub fn uniform_color(mesh: &Mesh) -> Option<[u8; 4]> {
    if mesh.vertex_colors_vary() {
        return None;
    }
    let vertex = mesh
        .colors
        .as_ref()
        .and_then(|c| c.first())
        .map_or(Vec3::ONE, |c| c.truncate());
    let mut used = vec![false; mesh.materials.len()];
    for t in &mesh.triangles {
        if let Some(u) = used.get_mut(t.material as usize) {
            *u = true;
        }
    }
    let mut color: Option<Vec3> = None;
    for (m, _) in mesh.materials.iter().zip(&used).filter(|(_, &u)| u) {
        let mut rgb = m.base_color.truncate();
        if let Some(t) = m.texture.and_then(|i| mesh.textures.get(i as usize)) {
            let (lo, hi) = t.sample_range(Vec2::NAN, Vec2::NAN);
            if !lo.truncate().abs_diff_eq(hi.truncate(), 1e-6) {
                return None;
            }
            rgb *= lo.truncate();
        }
        match color {
            None => color = Some(rgb),
            Some(c) if !c.abs_diff_eq(rgb, 1e-6) => return None,
            Some(_) => {}
        }
    }
    let c = color? * vertex;
    let e = crate::srgb::encode;
    Some([e(c.x), e(c.y), e(c.z), 255])
}

/// Per triangle, a 3-bit mask of its boundary edges (bit i: the edge from corner i to corner
/// (i + 1) % 3): edges that no other triangle shares once vertices at the same position are
/// welded. Edges shared by three or more triangles are not boundary edges.
pub fn boundary_edges(mesh: &Mesh) -> Vec<u8> {
    use std::collections::HashMap;
    let mut weld: HashMap<[u64; 3], u32> = HashMap::with_capacity(mesh.positions.len());
    let ids: Vec<u32> = mesh
        .positions
        .iter()
        .map(|p| {
            // Adding +0.0 turns -0.0 into 0.0: one position, one key.
            let key = (*p + DVec3::ZERO).to_array().map(f64::to_bits);
            let next = weld.len() as u32;
            *weld.entry(key).or_insert(next)
        })
        .collect();
    let edge = |t: &crate::mesh::Triangle, i: usize| {
        let (a, b) = (ids[t.v[i] as usize], ids[t.v[(i + 1) % 3] as usize]);
        (a.min(b), a.max(b))
    };
    let mut uses: HashMap<(u32, u32), u32> = HashMap::with_capacity(mesh.triangles.len() * 2);
    for t in &mesh.triangles {
        for i in 0..3 {
            *uses.entry(edge(t, i)).or_insert(0) += 1;
        }
    }
    mesh.triangles
        .iter()
        .map(|t| (0..3).fold(0u8, |m, i| m | ((uses[&edge(t, i)] == 1) as u8) << i))
        .collect()
}

/// Build an octree from a mesh. `voxels` is incremented by the number of voxels made (the
/// total once this returns); [`build_with_progress`] reports progress while it runs.
pub fn build(mesh: &Mesh, opts: &BuildOptions, voxels: &AtomicU64) -> Result<Built, BuildError> {
    let progress = Progress::default();
    let built = build_with_progress(mesh, opts, &progress);
    voxels.fetch_add(progress.voxels.load(Ordering::Relaxed), Ordering::Relaxed);
    built
}

/// Build an octree from a mesh, updating `progress` as it goes (build data in the system's
/// temporary folder, slices of the default size).
pub fn build_with_progress(
    mesh: &Mesh,
    opts: &BuildOptions,
    progress: &Progress,
) -> Result<Built, BuildError> {
    build_slices(mesh, opts, progress, &build_slice::SliceOptions::default()).map(|(b, _)| b)
}

/// [`build_with_progress`] with the build slices' size and the folder of their build data;
/// also reports every build slice, in the order they were joined.
pub fn build_slices(
    mesh: &Mesh,
    opts: &BuildOptions,
    progress: &Progress,
    slice_opts: &build_slice::SliceOptions,
) -> Result<(Built, Vec<build_slice::SliceReport>), BuildError> {
    let (ctx, transform) = Ctx::new(mesh, opts, progress)?;
    let mut reports = Vec::new();
    let mut frag = None;
    if !ctx.tris.is_empty() {
        let (f, r) = ctx.build_slices(slice_opts)?;
        reports = r;
        frag = Some(f);
    }
    let tree = finish(opts, ctx.uniform_color, frag, progress);
    Ok((
        Built {
            tree,
            transform,
            color_varies: ctx.uniform_color.is_none(),
            uniform_color: ctx.uniform_color,
        },
        reports,
    ))
}

impl<'a> Ctx<'a> {
    /// What building `mesh` needs: its triangles in the unit cube of the returned transform,
    /// their normals and boundary edges, the geometry threshold, the one colour if any.
    fn new(
        mesh: &'a Mesh,
        opts: &BuildOptions,
        progress: &'a Progress,
    ) -> Result<(Ctx<'a>, Transform), BuildError> {
        if !(1..=MAX_LEVELS).contains(&opts.levels) {
            return Err(BuildError::Levels(opts.levels));
        }
        let (transform, to_unit) =
            mesh_space(mesh.bounds, mesh.origin()).map_err(|_| BuildError::ZeroExtent)?;
        let tris: Vec<[DVec3; 3]> = mesh
            .triangles
            .iter()
            .map(|t| t.v.map(|i| to_unit(mesh.positions[i as usize])))
            .collect();
        let boundary = if opts.contours {
            boundary_edges(mesh)
        } else {
            Vec::new()
        };
        let ctx = Ctx::from_parts(mesh, opts, tris, boundary, uniform_color(mesh), progress);
        Ok((ctx, transform))
    }

    /// What building needs, from parts made elsewhere (a shard's triangle subset): `mesh`'s
    /// triangles (their attributes, materials and textures) with `tris`, their corners in the
    /// unit cube, and `boundary`, their boundary edges (empty without contours).
    fn from_parts(
        mesh: &'a Mesh,
        opts: &BuildOptions,
        tris: Vec<[DVec3; 3]>,
        boundary: Vec<u8>,
        uniform_color: Option<[u8; 4]>,
        progress: &'a Progress,
    ) -> Ctx<'a> {
        let normals = tris
            .iter()
            .map(|[a, b, c]| (*b - *a).cross(*c - *a).normalize_or_zero())
            .collect();
        Ctx {
            mesh,
            textures: &mesh.textures,
            clip_root: false,
            opts: *opts,
            tris,
            normals,
            boundary,
            threshold: (-(opts.contour_error as f64)).exp2() * 3f64.sqrt(),
            uniform_color,
            progress,
        }
    }
}

/// The tree of the joined fragment (`None`: no triangles): attributes encoded as `opts` asks,
/// one colour stored once.
fn finish(
    opts: &BuildOptions,
    uniform_color: Option<[u8; 4]>,
    frag: Option<Frag>,
    progress: &Progress,
) -> VoxelTree {
    let mut tree = VoxelTree::empty(opts.levels, opts.attributes);
    if let Some(frag) = frag {
        progress.stage.store(stage::ENCODE, Ordering::Relaxed);
        if frag.nodes[0].valid != 0 {
            tree.nodes = frag.nodes;
            tree.contours = frag.contours;
            match opts.attributes {
                AttributeKind::None => {}
                AttributeKind::Raw => {
                    tree.colors = frag.colors;
                    tree.normals = frag.normals;
                }
                AttributeKind::Dxt => encode_dxt(&mut tree, &frag.colors, &frag.normals),
            }
            // One colour everywhere: stored once, not per voxel.
            if let Some(color) = uniform_color {
                tree.make_uniform(color);
            }
        }
    }
    progress.work_done.store(Progress::WORK, Ordering::Relaxed);
    progress.stage.store(stage::DONE, Ordering::Relaxed);
    tree
}

/// Replace raw per-child attributes by DXT blocks: each sibling group's texel stream in blocks
/// of 16 ([`group_blocks`]), exactly as the attribute test encoded it.
fn encode_dxt(tree: &mut VoxelTree, colors: &[u32], normals: &[u32]) {
    let texel = |j: usize| {
        let [r, g, b, _] = dxt::decode_color(colors[j]);
        Texel {
            color: [r, g, b],
            normal: dxt::decode_normal(normals[j]),
        }
    };
    // Groups: the root alone, then each node's non-leaf children.
    let mut groups: Vec<(usize, usize)> = vec![(0, 1)];
    for n in &tree.nodes {
        if n.nonleaf != 0 {
            groups.push((n.first_child as usize, n.nonleaf.count_ones() as usize));
        }
    }
    let blocks: Vec<Vec<dxt::DxtBlock>> = groups
        .par_iter()
        .map(|&(first, k)| {
            let texels: Vec<Texel> = tree.nodes[first..first + k]
                .iter()
                .flat_map(|n| {
                    (0..n.valid.count_ones() as usize).map(|j| texel(n.attr as usize + j))
                })
                .collect();
            group_blocks(&texels)
        })
        .collect();
    let mut all = Vec::with_capacity(blocks.iter().map(Vec::len).sum());
    for (&(first, k), b) in groups.iter().zip(blocks) {
        let mut t = 16 * all.len() as u32;
        for node in &mut tree.nodes[first..first + k] {
            node.attr = t;
            t += node.valid.count_ones();
        }
        all.extend(b);
    }
    tree.dxt = all;
}
