//! Octrees made in code, without a mesh: from a voxel set or an implicit shape, at any depth up
//! to 23, so that ray casters and the format can be tested on their own.
//!
//! Coordinates: a voxel at `level` with integer coordinates `xyz` covers
//! `[xyz, xyz + 1] * 2^-level` of the unit cube; octree space is `1 + unit`.

use std::collections::HashSet;

use glam::{DVec3, Vec3};

use crate::contour::Contour;
use crate::dxt::{self, Texel};

use crate::octree::tree::{AttributeKind, TreeNode, VoxelTree};
use crate::octree::MAX_LEVELS;

/// A surface or solid that can say which voxels it touches.
pub trait Shape: Sync {
    /// Whether the shape touches the voxel's closed cube.
    fn overlaps(&self, level: u32, xyz: [u32; 3]) -> bool;
    /// Colour of the voxel (sRGB bytes, alpha 255).
    fn color(&self, _level: u32, _xyz: [u32; 3]) -> [u8; 3] {
        [255, 255, 255]
    }
    /// Surface normal of the voxel.
    fn normal(&self, level: u32, xyz: [u32; 3]) -> Vec3;
    /// A slab enclosing the shape's part inside the voxel (voxel-local coordinates), if the
    /// shape can give one.
    fn contour(&self, _level: u32, _xyz: [u32; 3]) -> Option<Contour> {
        None
    }
}

/// What to generate.
#[derive(Clone, Copy, Debug)]
pub struct ShapeOptions {
    pub levels: u32,
    pub attributes: AttributeKind,
    pub contours: bool,
    /// With contours: stop refining a voxel whose slab is thinner than a voxel of this level
    /// (variable resolution). `None` refines everything to `levels`.
    pub stop_level: Option<u32>,
}

impl ShapeOptions {
    pub fn new(levels: u32) -> Self {
        ShapeOptions {
            levels,
            attributes: AttributeKind::Raw,
            contours: false,
            stop_level: None,
        }
    }
}

fn cube(level: u32, xyz: [u32; 3]) -> (DVec3, DVec3) {
    let s = (-(level as f64)).exp2();
    let lo = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * s;
    (lo, lo + DVec3::splat(s))
}

struct Child {
    xyz: [u32; 3],
    contour: Option<Contour>,
    color: [u8; 3],
    normal: Vec3,
    refine: bool,
}

struct Gen<'a> {
    shape: &'a dyn Shape,
    opts: ShapeOptions,
    tree: VoxelTree,
}

impl Gen<'_> {
    fn children(&self, level: u32, xyz: [u32; 3]) -> Vec<(u32, Child)> {
        let mut out = Vec::new();
        for c in 0..8u32 {
            let cx = [
                2 * xyz[0] + (c & 1),
                2 * xyz[1] + (c >> 1 & 1),
                2 * xyz[2] + (c >> 2 & 1),
            ];
            let l = level + 1;
            if !self.shape.overlaps(l, cx) {
                continue;
            }
            let contour = if self.opts.contours {
                self.shape.contour(l, cx)
            } else {
                None
            };
            let thin = match (contour, self.opts.stop_level) {
                (Some(k), Some(stop)) => {
                    let n = k.normal();
                    let len = ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) as f32).sqrt();
                    let (_, half) = k.slab();
                    2.0 * half / len * (-(l as f32)).exp2() <= (-(stop as f32)).exp2()
                }
                _ => false,
            };
            out.push((
                c,
                Child {
                    xyz: cx,
                    contour,
                    color: self.shape.color(l, cx),
                    normal: self.shape.normal(l, cx),
                    // Refine only where a grandchild exists: overlap tests are conservative
                    // per cube, so a touching voxel may have no touching child.
                    refine: l < self.opts.levels
                        && !thin
                        && (0..8u32).any(|g| {
                            self.shape.overlaps(
                                l + 1,
                                [
                                    2 * cx[0] + (g & 1),
                                    2 * cx[1] + (g >> 1 & 1),
                                    2 * cx[2] + (g >> 2 & 1),
                                ],
                            )
                        }),
                },
            ));
        }
        out
    }

    /// Fill the nodes `first..first + members.len()` (one sibling group) and recurse.
    fn group(&mut self, first: u32, level: u32, members: &[[u32; 3]]) {
        let kids: Vec<Vec<(u32, Child)>> =
            members.iter().map(|&m| self.children(level, m)).collect();
        let mut grandkids = Vec::new();
        // DXT: the group's texel stream starts a block.
        let base = 16 * self.tree.dxt.len() as u32;
        let mut texels = Vec::new();
        for (i, ch) in kids.iter().enumerate() {
            let n = first as usize + i;
            let mut node = TreeNode {
                first_contour: self.tree.contours.len() as u32,
                attr: match self.opts.attributes {
                    AttributeKind::Raw => self.tree.colors.len() as u32,
                    AttributeKind::Dxt => base + texels.len() as u32,
                    AttributeKind::None => 0,
                },
                ..Default::default()
            };
            if self.opts.attributes == AttributeKind::Dxt {
                texels.extend(ch.iter().map(|(_, k)| Texel {
                    color: k.color,
                    normal: k.normal,
                }));
            }
            let mut refine = Vec::new();
            for (c, k) in ch {
                node.valid |= 1 << c;
                if let Some(w) = k.contour {
                    node.contour_mask |= 1 << c;
                    self.tree.contours.push(w.0);
                }
                if self.opts.attributes == AttributeKind::Raw {
                    let [r, g, b] = k.color;
                    self.tree.colors.push(dxt::encode_color([r, g, b, 255]));
                    self.tree.normals.push(dxt::encode_normal(k.normal));
                }
                if k.refine {
                    node.nonleaf |= 1 << c;
                    refine.push(k.xyz);
                }
            }
            self.tree.nodes[n] = node;
            grandkids.push(refine);
        }
        self.tree
            .dxt
            .extend(crate::octree::tree::group_blocks(&texels));
        for (i, refine) in grandkids.into_iter().enumerate() {
            if refine.is_empty() {
                continue;
            }
            let f = self.tree.nodes.len() as u32;
            self.tree.nodes[first as usize + i].first_child = f;
            self.tree
                .nodes
                .resize(f as usize + refine.len(), TreeNode::default());
            self.group(f, level + 1, &refine);
        }
    }
}

/// Voxelise `shape` top-down to `opts.levels`. An empty shape gives an empty tree.
pub fn generate(shape: &dyn Shape, opts: ShapeOptions) -> VoxelTree {
    let levels = opts.levels.clamp(1, MAX_LEVELS);
    let opts = ShapeOptions { levels, ..opts };
    let mut g = Gen {
        shape,
        opts,
        tree: VoxelTree::empty(levels, opts.attributes),
    };
    if !shape.overlaps(0, [0; 3]) || g.children(0, [0; 3]).is_empty() {
        return g.tree;
    }
    g.tree.nodes.push(TreeNode::default());
    g.group(0, 0, &[[0; 3]]);
    g.tree
}

/// The surface of a sphere (a shell one voxel thick at the deepest level).
#[derive(Clone, Copy, Debug)]
pub struct Sphere {
    pub center: DVec3,
    pub radius: f64,
}

impl Shape for Sphere {
    fn overlaps(&self, level: u32, xyz: [u32; 3]) -> bool {
        let (lo, hi) = cube(level, xyz);
        let near = self.center.clamp(lo, hi).distance(self.center);
        let far = (self.center - lo)
            .abs()
            .max((self.center - hi).abs())
            .length();
        near <= self.radius && self.radius <= far
    }
    fn color(&self, level: u32, xyz: [u32; 3]) -> [u8; 3] {
        let n = self.normal(level, xyz);
        let band = ((n.y * 4.0 + 4.0) as i32) % 2;
        [
            (127.5 + 127.0 * n.x) as u8,
            if band == 0 { 200 } else { 60 },
            (127.5 + 127.0 * n.z) as u8,
        ]
    }
    fn normal(&self, level: u32, xyz: [u32; 3]) -> Vec3 {
        let (lo, hi) = cube(level, xyz);
        let d = (lo + hi) * 0.5 - self.center;
        if d.length_squared() > 0.0 {
            d.normalize().as_vec3()
        } else {
            Vec3::Z
        }
    }
    fn contour(&self, level: u32, xyz: [u32; 3]) -> Option<Contour> {
        let (lo, hi) = cube(level, xyz);
        let s = hi.x - lo.x;
        let m = (lo + hi) * 0.5;
        let cl = (self.center - m) / s;
        let rl = self.radius / s;
        let dist = cl.length();
        if dist == 0.0 {
            return None;
        }
        let w = -cl / dist;
        let nq = Contour::quantize_normal(w.as_vec3())?;
        let nv = DVec3::new(nq[0] as f64, nq[1] as f64, nq[2] as f64);
        let len = nv.length();
        let u = nv / len;
        let half_diag = 3f64.sqrt() * 0.5;
        let theta = if dist > half_diag {
            (half_diag / dist).asin()
        } else {
            std::f64::consts::PI
        };
        let alpha = u.dot(w).clamp(-1.0, 1.0).acos();
        let phi = (theta + alpha).min(std::f64::consts::PI);
        let cube_ext = 0.5 * (u.x.abs() + u.y.abs() + u.z.abs());
        let hi_u = (u.dot(cl) + rl).min(cube_ext);
        let lo_u = (u.dot(cl) + rl * phi.cos()).max(-cube_ext);
        let pad = 1e-6;
        Contour::from_extent(nq, ((lo_u - pad) * len) as f32, ((hi_u + pad) * len) as f32)
    }
}

/// A solid axis-aligned box: every voxel that touches it.
#[derive(Clone, Copy, Debug)]
pub struct SolidBox {
    pub min: DVec3,
    pub max: DVec3,
}

impl Shape for SolidBox {
    fn overlaps(&self, level: u32, xyz: [u32; 3]) -> bool {
        let (lo, hi) = cube(level, xyz);
        lo.cmple(self.max).all() && hi.cmpge(self.min).all()
    }
    fn color(&self, level: u32, xyz: [u32; 3]) -> [u8; 3] {
        let c = (xyz[0] ^ xyz[1] ^ xyz[2]) >> level.saturating_sub(3) & 1;
        if c == 0 {
            [230, 90, 40]
        } else {
            [40, 90, 230]
        }
    }
    fn normal(&self, level: u32, xyz: [u32; 3]) -> Vec3 {
        let (lo, hi) = cube(level, xyz);
        let d = ((lo + hi) * 0.5 - (self.min + self.max) * 0.5)
            / (self.max - self.min).max(DVec3::splat(1e-12));
        let a = d.abs();
        if a.x >= a.y && a.x >= a.z {
            Vec3::X * d.x.signum() as f32
        } else if a.y >= a.z {
            Vec3::Y * d.y.signum() as f32
        } else {
            Vec3::Z * d.z.signum() as f32
        }
    }
}

/// The plane `normal · p = offset` (unit coordinates), with contours when asked.
#[derive(Clone, Copy, Debug)]
pub struct Plane {
    pub normal: DVec3,
    pub offset: f64,
}

impl Shape for Plane {
    fn overlaps(&self, level: u32, xyz: [u32; 3]) -> bool {
        let (lo, hi) = cube(level, xyz);
        let c = (lo + hi) * 0.5;
        let r = (hi - lo).x * 0.5 * self.normal.abs().element_sum();
        (self.normal.dot(c) - self.offset).abs() <= r
    }
    fn normal(&self, _: u32, _: [u32; 3]) -> Vec3 {
        self.normal.normalize_or(DVec3::Z).as_vec3()
    }
    fn color(&self, level: u32, xyz: [u32; 3]) -> [u8; 3] {
        let c = (xyz[0] + xyz[1] + xyz[2]) >> level.saturating_sub(4) & 1;
        [200, if c == 0 { 200 } else { 80 }, 80]
    }
    fn contour(&self, level: u32, xyz: [u32; 3]) -> Option<Contour> {
        let (lo, hi) = cube(level, xyz);
        let s = hi.x - lo.x;
        let m = (lo + hi) * 0.5;
        let nq = Contour::quantize_normal(self.normal.as_vec3())?;
        // The plane only approximates a quantised normal: enclose its part inside the cube by
        // the extent of nq·x over the polygon's bounding corners, computed from the cube edges.
        let nv = DVec3::new(nq[0] as f64, nq[1] as f64, nq[2] as f64);
        let mut ext = (f64::INFINITY, f64::NEG_INFINITY);
        for e in 0..12 {
            let axis = e / 4;
            let (a1, a2) = ((axis + 1) % 3, (axis + 2) % 3);
            let mut p = DVec3::ZERO;
            p[a1] = if e & 1 == 0 { -0.5 } else { 0.5 };
            p[a2] = if e & 2 == 0 { -0.5 } else { 0.5 };
            let n = self.normal;
            let rest = self.offset - n.dot(m) - (n[a1] * p[a1] + n[a2] * p[a2]) * s;
            if n[axis].abs() < 1e-300 {
                continue;
            }
            let t = rest / (n[axis] * s);
            if (-0.5..=0.5).contains(&t) {
                p[axis] = t;
                let v = nv.dot(p);
                ext = (ext.0.min(v), ext.1.max(v));
            }
        }
        if ext.0 > ext.1 {
            return None;
        }
        Contour::from_extent(nq, (ext.0 - 1e-6) as f32, (ext.1 + 1e-6) as f32)
    }
}

/// An explicit set of leaf voxels at one level; coarser voxels exist where a leaf lies below.
#[derive(Clone, Debug)]
pub struct VoxelSet {
    level: u32,
    /// `levels[l]` holds the occupied voxels of level l (0..=level).
    occupied: Vec<HashSet<[u32; 3]>>,
}

impl VoxelSet {
    pub fn new(level: u32, voxels: impl IntoIterator<Item = [u32; 3]>) -> Self {
        let mut occupied = vec![HashSet::new(); level as usize + 1];
        occupied[level as usize] = voxels.into_iter().collect();
        for l in (0..level as usize).rev() {
            let up: HashSet<[u32; 3]> = occupied[l + 1].iter().map(|v| v.map(|c| c >> 1)).collect();
            occupied[l] = up;
        }
        VoxelSet { level, occupied }
    }
}

impl Shape for VoxelSet {
    fn overlaps(&self, level: u32, xyz: [u32; 3]) -> bool {
        level <= self.level && self.occupied[level as usize].contains(&xyz)
    }
    fn normal(&self, _: u32, xyz: [u32; 3]) -> Vec3 {
        [Vec3::X, Vec3::Y, Vec3::Z][(xyz[0] + xyz[1] + xyz[2]) as usize % 3]
    }
    fn color(&self, _: u32, xyz: [u32; 3]) -> [u8; 3] {
        [
            (xyz[0] * 37) as u8,
            (xyz[1] * 59) as u8,
            (xyz[2] * 83) as u8,
        ]
    }
}

/// The shapes of `esvo shape`, in the unit cube.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Builtin {
    /// A sphere surface of radius 0.4 at the centre.
    Sphere,
    /// A solid box from 0.3 to 0.7.
    Box,
    /// A plane through the centre, tilted.
    Plane,
}

impl Builtin {
    /// The octree of this shape.
    pub fn generate(self, opts: ShapeOptions) -> VoxelTree {
        match self {
            Builtin::Sphere => generate(
                &Sphere {
                    center: DVec3::splat(0.5),
                    radius: 0.4,
                },
                opts,
            ),
            Builtin::Box => generate(
                &SolidBox {
                    min: DVec3::splat(0.3),
                    max: DVec3::splat(0.7),
                },
                opts,
            ),
            Builtin::Plane => generate(
                &Plane {
                    normal: DVec3::new(0.3, 1.0, 0.2).normalize(),
                    offset: 0.5,
                },
                opts,
            ),
        }
    }

    /// `esvo shape`: generate the shape and write it to `output` atomically in slices of about
    /// `slice_bytes` payload. Errors name the file.
    pub fn write(
        self,
        opts: ShapeOptions,
        slice_bytes: usize,
        output: &std::path::Path,
    ) -> Result<ShapeReport, String> {
        let start = std::time::Instant::now();
        let tree = self.generate(opts);
        let at = |e: &dyn std::fmt::Display| format!("{}: {e}", output.display());
        let encoded = crate::octree::file::encode_with_slice_bytes(
            &tree,
            crate::octree::Transform::default(),
            slice_bytes,
        )
        .map_err(|e| at(&e))?;
        crate::io::write_atomic(output, &encoded).map_err(|e| at(&e))?;
        Ok(ShapeReport {
            output: output.to_path_buf(),
            levels: opts.levels,
            voxels: tree.voxel_count(),
            bytes: encoded.len() as u64,
            seconds: start.elapsed().as_secs_f64(),
        })
    }
}

/// The `--json` object of `esvo shape` (docs/CLI.md).
#[derive(Clone, Debug, serde::Serialize)]
pub struct ShapeReport {
    pub output: std::path::PathBuf,
    pub levels: u32,
    pub voxels: u64,
    /// File size.
    pub bytes: u64,
    pub seconds: f64,
}
