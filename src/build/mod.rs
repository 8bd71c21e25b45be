//! `build`: triangle meshes to octrees with contours and compressed attributes (paper §7.1-7.3).
//!
//! Top-down: each voxel receives the pieces of the triangles that touch it (clipped
//! conservatively, [`clip`]), splits them among its 8 children, gives each child a colour and a
//! normal (area- and alpha-weighted box filter, one mip-mapped sample per piece) and, with
//! contours, a slab ([`shaper`]). A child is refined further while its geometry (with contours)
//! or its *encoded* attributes are outside the tolerances, up to `levels`. The subtrees below
//! the top levels are built in parallel (rayon) and joined in child order, so the output is the
//! same for any thread count.

pub mod clip;
pub mod shaper;

use std::sync::atomic::{AtomicU64, Ordering};

use glam::{DVec3, Vec2, Vec3, Vec4};
use rayon::prelude::*;

use crate::dxt::{self, Texel};
use crate::mesh::{AlphaMode, Mesh};
use crate::octree::block::Transform;
use crate::octree::{AttributeKind, TreeNode, VoxelTree, MAX_LEVELS};

use clip::Piece;
use shaper::Slab;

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
}

/// Why a mesh cannot be built.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    #[error("--levels {0}: expected 1..=23")]
    Levels(u32),
    #[error("the mesh has no extent (all vertices at one point)")]
    ZeroExtent,
}

/// Children at levels above this are built as parallel tasks.
const PARALLEL_LEVELS: u32 = 3;

struct Ctx<'a> {
    mesh: &'a Mesh,
    opts: BuildOptions,
    tris: Vec<[DVec3; 3]>,
    normals: Vec<DVec3>,
    threshold: f64,
    color_varies: bool,
    voxels: &'a AtomicU64,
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
    slabs: Vec<Slab>,
    contour: Option<u32>,
    color: [u8; 4],
    normal: Vec3,
    refine: bool,
}

fn child_lo(lo: DVec3, size: f64, c: u32) -> DVec3 {
    lo + DVec3::new((c & 1) as f64, (c >> 1 & 1) as f64, (c >> 2 & 1) as f64) * (size * 0.5)
}

impl Ctx<'_> {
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

    /// Colour (linear RGBA), normal and filter weight of one piece.
    fn sample(&self, p: &Piece) -> (Vec4, Vec3, f64) {
        let tri = self.mesh.triangles[p.tri as usize];
        let (area, centroid) = p.area_centroid();
        let b = self.bary(p.tri, centroid).as_vec3();
        let [i0, i1, i2] = tri.v.map(|i| i as usize);
        let m = &self.mesh;
        let n = m.normals[i0] * b.x + m.normals[i1] * b.y + m.normals[i2] * b.z;
        let n = if n.length_squared() > 1e-20 {
            n.normalize()
        } else {
            self.normals[p.tri as usize].as_vec3()
        };
        let material = &m.materials[tri.material as usize];
        let textured = material.texture.is_some() || material.alpha_texture.is_some();
        let color = if textured {
            let uv = m.uvs[i0] * b.x + m.uvs[i1] * b.y + m.uvs[i2] * b.z;
            let [t0, t1, t2] = self.tris[p.tri as usize];
            let tri_area = (t1 - t0).cross(t2 - t0).length() * 0.5;
            let (u0, u1, u2) = (m.uvs[i0], m.uvs[i1], m.uvs[i2]);
            let uv_area = ((u1 - u0).perp_dot(u2 - u0) * 0.5).abs() as f64;
            let footprint = if tri_area > 0.0 {
                (area / tri_area * uv_area).sqrt() as f32
            } else {
                0.0
            };
            m.sample_color(tri.material, uv, footprint)
        } else {
            material.base_color
        };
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
        if let Some(t) = material.texture.and_then(|i| m.textures.get(i as usize)) {
            max_alpha *= t.sample_range(lo, hi).1.w;
        }
        if let Some(t) = material
            .alpha_texture
            .and_then(|i| m.textures.get(i as usize))
        {
            max_alpha *= t.sample_range(lo, hi).1.w;
        }
        max_alpha < cut
    }

    fn children(&self, level: u32, xyz: [u32; 3], pieces: &[Piece], slabs: &[Slab]) -> Vec<Child> {
        let size = (-(level as f64)).exp2();
        let lo = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * size;
        let split = clip::split8(pieces, lo, size);
        let mut kids = Vec::new();
        // Alpha masks can cut away every child of a voxel that its parent kept (the parent saw
        // a larger UV rectangle); the voxel then keeps its unmasked pieces.
        let keep_all = split.iter().all(|ps| ps.iter().all(|p| self.masked_out(p)));
        for (c, mut ps) in split.into_iter().enumerate() {
            if !keep_all {
                ps.retain(|p| !self.masked_out(p));
            }
            if ps.is_empty() {
                continue;
            }
            let c = c as u32;
            let mut inherited: Vec<Slab> = slabs.iter().map(|s| s.to_child(c)).collect();
            let (contour, refine_geometry) = if self.opts.contours {
                let s = shaper::shape(
                    &ps,
                    child_lo(lo, size, c),
                    size * 0.5,
                    &inherited,
                    self.threshold,
                    level + 1 < self.opts.levels,
                    &|t| (self.tris[t as usize], self.normals[t as usize]),
                );
                if let Some(k) = s.contour {
                    inherited.push(Slab::from_contour(k));
                }
                (s.contour.map(|k| k.0), s.refine)
            } else {
                (None, true)
            };
            if inherited.len() > shaper::INHERITED {
                inherited.drain(..inherited.len() - shaper::INHERITED);
            }
            let samples: Vec<(Vec4, Vec3, f64)> = ps.iter().map(|p| self.sample(p)).collect();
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
            let color = [
                crate::mesh::srgb::encode(col.x),
                crate::mesh::srgb::encode(col.y),
                crate::mesh::srgb::encode(col.z),
                255,
            ];
            kids.push(Child {
                c,
                pieces: ps,
                slabs: inherited,
                contour,
                color,
                normal,
                refine: refine_geometry,
            });
        }
        // Attribute refinement against the decoded, encoded values (children of the deepest
        // level cannot refine: no test there).
        let last = level + 1 >= self.opts.levels;
        if self.opts.attributes != AttributeKind::None && !last {
            let decoded: Vec<([u8; 4], Vec3)> = match self.opts.attributes {
                AttributeKind::Dxt => {
                    let mut texels = [None; 16];
                    for k in &kids {
                        texels[k.c as usize] = Some(Texel {
                            color: [k.color[0], k.color[1], k.color[2]],
                            normal: k.normal,
                        });
                    }
                    let b = dxt::encode_block(&texels);
                    kids.iter()
                        .map(|k| {
                            (
                                dxt::decode_block_color(&b, k.c as usize),
                                dxt::decode_block_normal(&b, k.c as usize),
                            )
                        })
                        .collect()
                }
                _ => kids
                    .iter()
                    .map(|k| {
                        (
                            dxt::decode_color(dxt::encode_color(k.color)),
                            dxt::decode_normal(dxt::encode_normal(k.normal)),
                        )
                    })
                    .collect(),
            };
            for (k, (dc, dn)) in kids.iter_mut().zip(decoded) {
                if k.refine {
                    continue;
                }
                let bad = k.pieces.iter().any(|p| {
                    let (sc, sn, _) = self.sample(p);
                    let color_bad = self.color_varies
                        && [sc.x, sc.y, sc.z].iter().zip(&dc).any(|(a, b)| {
                            (crate::mesh::srgb::encode(*a) as f32 - *b as f32).abs() / 255.0
                                > self.opts.color_error
                        });
                    color_bad || (sn - dn).length() > self.opts.normal_error
                });
                k.refine = bad;
            }
        }
        for k in &mut kids {
            k.refine &= level + 1 < self.opts.levels;
        }
        kids
    }

    /// Fill `out.nodes[n]` (the voxel at `level`, `xyz`, non-leaf) and everything below it.
    fn build_into(
        &self,
        out: &mut Frag,
        n: usize,
        level: u32,
        xyz: [u32; 3],
        pieces: &[Piece],
        slabs: &[Slab],
    ) {
        let kids = self.children(level, xyz, pieces, slabs);
        self.voxels.fetch_add(kids.len() as u64, Ordering::Relaxed);
        let mut node = TreeNode {
            first_contour: out.contours.len() as u32,
            attr: out.colors.len() as u32,
            ..Default::default()
        };
        for k in &kids {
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
        let refine: Vec<&Child> = kids.iter().filter(|k| k.refine).collect();
        node.first_child = out.nodes.len() as u32;
        out.nodes[n] = node;
        let first = out.nodes.len();
        out.nodes.resize(first + refine.len(), TreeNode::default());
        let cxyz = |k: &Child| {
            [
                2 * xyz[0] + (k.c & 1),
                2 * xyz[1] + (k.c >> 1 & 1),
                2 * xyz[2] + (k.c >> 2 & 1),
            ]
        };
        if level + 1 < PARALLEL_LEVELS {
            let frags: Vec<Frag> = refine
                .par_iter()
                .map(|k| {
                    let mut f = Frag {
                        nodes: vec![TreeNode::default()],
                        ..Default::default()
                    };
                    self.build_into(&mut f, 0, level + 1, cxyz(k), &k.pieces, &k.slabs);
                    f
                })
                .collect();
            for (i, f) in frags.into_iter().enumerate() {
                splice(out, first + i, f);
            }
        } else {
            for (i, k) in refine.iter().enumerate() {
                self.build_into(out, first + i, level + 1, cxyz(k), &k.pieces, &k.slabs);
            }
        }
    }
}

/// Put fragment `f` (its root at `f.nodes[0]`) into `out` with its root at `slot`.
fn splice(out: &mut Frag, slot: usize, f: Frag) {
    let base = out.nodes.len() as u32;
    let (cb, ab) = (out.contours.len() as u32, out.colors.len() as u32);
    let fix = |mut node: TreeNode| {
        if node.nonleaf != 0 {
            node.first_child = base + node.first_child - 1;
        }
        node.first_contour += cb;
        node.attr += ab;
        node
    };
    out.nodes[slot] = fix(f.nodes[0]);
    out.nodes.extend(f.nodes[1..].iter().map(|n| fix(*n)));
    out.contours.extend(f.contours);
    out.colors.extend(f.colors);
    out.normals.extend(f.normals);
}

/// The cube that holds the mesh: its largest extent, centred, with a small margin so that no
/// vertex lies on the octree boundary.
pub fn fit_transform(min: Vec3, max: Vec3) -> Result<Transform, BuildError> {
    let (min, max) = (min.as_dvec3(), max.as_dvec3());
    let extent = (max - min).max_element();
    if !(extent > 0.0 && extent.is_finite()) {
        return Err(BuildError::ZeroExtent);
    }
    let size = extent * (1.0 + 1.0 / 1024.0);
    let centre = (min + max) * 0.5;
    Ok(Transform {
        min: (centre - DVec3::splat(size * 0.5)).to_array(),
        size,
    })
}

/// Build an octree from a mesh. `voxels` counts voxels made so far (for progress display).
pub fn build(mesh: &Mesh, opts: &BuildOptions, voxels: &AtomicU64) -> Result<Built, BuildError> {
    if !(1..=MAX_LEVELS).contains(&opts.levels) {
        return Err(BuildError::Levels(opts.levels));
    }
    let transform = fit_transform(mesh.bounds.0, mesh.bounds.1)?;
    let min = DVec3::from_array(transform.min);
    let to_unit = |p: Vec3| (p.as_dvec3() - min) / transform.size;
    let tris: Vec<[DVec3; 3]> = mesh
        .triangles
        .iter()
        .map(|t| t.v.map(|i| to_unit(mesh.positions[i as usize])))
        .collect();
    let normals = tris
        .iter()
        .map(|[a, b, c]| (*b - *a).cross(*c - *a).normalize_or_zero())
        .collect();
    let ctx = Ctx {
        mesh,
        opts: *opts,
        tris,
        normals,
        threshold: (-(opts.contour_error as f64)).exp2() * 3f64.sqrt(),
        color_varies: mesh.has_color_variation(),
        voxels,
    };
    let pieces: Vec<Piece> = ctx
        .tris
        .iter()
        .enumerate()
        .map(|(i, t)| Piece::triangle(i as u32, *t))
        .collect();
    let mut frag = Frag {
        nodes: vec![TreeNode::default()],
        ..Default::default()
    };
    let mut tree = VoxelTree::empty(opts.levels, opts.attributes);
    if !pieces.is_empty() {
        ctx.build_into(&mut frag, 0, 0, [0; 3], &pieces, &[]);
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
        }
    }
    Ok(Built {
        tree,
        transform,
        color_varies: ctx.color_varies,
    })
}

/// Replace raw per-child attributes by DXT blocks, one per pair of sibling descriptors.
fn encode_dxt(tree: &mut VoxelTree, colors: &[u32], normals: &[u32]) {
    let texels_of = |node: &TreeNode, base: usize, texels: &mut [Option<Texel>; 16]| {
        let mut j = node.attr as usize;
        for c in 0..8 {
            if node.valid >> c & 1 != 0 {
                let [r, g, b, _] = dxt::decode_color(colors[j]);
                texels[base + c] = Some(Texel {
                    color: [r, g, b],
                    normal: dxt::decode_normal(normals[j]),
                });
                j += 1;
            }
        }
    };
    // Groups: the root alone, then each node's non-leaf children.
    let mut groups: Vec<(usize, usize)> = vec![(0, 1)];
    for n in &tree.nodes {
        if n.nonleaf != 0 {
            groups.push((n.first_child as usize, n.nonleaf.count_ones() as usize));
        }
    }
    let jobs: Vec<(usize, usize)> = groups
        .iter()
        .flat_map(|&(f, k)| (0..k).step_by(2).map(move |i| (f + i, (k - i).min(2))))
        .collect();
    let blocks: Vec<dxt::DxtBlock> = jobs
        .par_iter()
        .map(|&(first, count)| {
            let mut texels = [None; 16];
            for i in 0..count {
                texels_of(&tree.nodes[first + i], 8 * i, &mut texels);
            }
            dxt::encode_block(&texels)
        })
        .collect();
    for (b, &(first, count)) in jobs.iter().enumerate() {
        for i in 0..count {
            tree.nodes[first + i].attr = b as u32;
        }
    }
    tree.dxt = blocks;
}
