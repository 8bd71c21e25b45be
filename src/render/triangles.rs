//! The triangle baseline and ground truth: the mesh itself ray cast through a compressed wide
//! BVH (obvhs' CWBVH), with the same cameras, the same [`RayGen`] and the same 8×8 Morton tiles
//! as the voxel renderer, so a triangle render and a voxel render of one mesh frame the same
//! view pixel for pixel.
//!
//! Robustness (the point of a ground truth):
//! - triangles are intersected with the *watertight* test of Woop, Benthin and Wald (2013),
//!   double-sided, with the double-precision fallback for rays exactly on an edge, so rays
//!   cannot slip between triangles sharing an edge;
//! - the BVH's child boxes are tested by our own slab test (not obvhs' `intersect_ray`) that
//!   pads the far distance by a few ulps and starts at `t = 0`, so rounding in the box test
//!   cannot cull a triangle whose edge lies on a box face either;
//! - alpha-masked materials ([`AlphaMode::Mask`]) are cut out during traversal (finest mip),
//!   as the builder cuts them out of the voxels; [`AlphaMode::Blend`] surfaces are opaque.
//!
//! Units: the scene stores the triangles in the octree space of [`fit_transform`] of the mesh
//! bounds (the cube `esvo build` uses). [`TriHit::t`] is in the units of the *render's*
//! transform along the unit octree-space ray from [`RayGen`], exactly like
//! [`crate::cpu_trace::Hit::t`]: `t × TriangleFrame::scale` is the world distance from the eye.

use std::path::Path;
use std::time::{Duration, Instant};

// `UVec2` is named unqualified inside obvhs' `traverse!` macro.
use glam::{DVec3, UVec2, Vec2, Vec3, Vec3A, Vec4};
use obvhs::cwbvh::node::{extract_byte64, CwBvhNode};
use obvhs::cwbvh::CwBvh;
use rayon::prelude::*;

pub use super::shade::shade_triangles;
use super::{Camera, RayGen};
use crate::mesh::{AlphaMode, Mesh};
use crate::octree::transform::{mesh_space, Transform, ZeroExtent};

const TILE: u32 = 8;
/// Background of shaded images (as in [`super::shade`]).
/// Colour of hit pixels in the modes that have no meaning for triangles (iterations, level).
pub const NO_MEANING: [f32; 3] = [0.0, 0.0, 0.0];
/// The box test accepts a child when `t_near <= t_far * BOX_PAD`: a few ulps of slack.
const BOX_PAD: f32 = 1.0 + 4.0e-6;

/// A triangle mesh ready to be ray cast.
pub struct TriangleScene {
    bvh: CwBvh,
    /// Triangle vertices in scene (octree) space, in BVH primitive order.
    tris: Vec<[Vec3; 3]>,
    /// Mesh triangle index of each BVH primitive.
    ids: Vec<u32>,
    /// The cube the triangles are stored in: [`fit_transform`] of the mesh bounds.
    pub transform: Transform,
    /// Seconds the BVH build took (transforming the triangles included).
    pub build_seconds: f64,
}

/// Where a ray hit a triangle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TriHit {
    /// Ray parameter: octree units of the render's transform along the unit ray (see the
    /// module docs); in [`TriangleScene::intersect`], units of the scene's transform.
    pub t: f32,
    /// Index into [`Mesh::triangles`].
    pub triangle: u32,
    /// Barycentric weights of the triangle's vertices `v[0]`, `v[1]`, `v[2]` (sum 1).
    pub bary: [f32; 3],
}

/// One traced frame of triangles.
pub struct TriangleFrame {
    pub width: u32,
    pub height: u32,
    /// Row-major, `None` where the ray missed.
    pub hits: Vec<Option<TriHit>>,
    pub seconds: f64,
    /// CPU seconds of all threads while tracing (`None` off Linux).
    pub cpu_seconds: Option<f64>,
    pub rays: u64,
    /// World units per unit of [`TriHit::t`].
    pub scale: f64,
    pub pixel_angle: f32,
    /// The rays of the frame (for shading and the aux file).
    pub gen: RayGen,
}

impl TriangleFrame {
    /// Millions of rays per second of the trace.
    pub fn mrays_per_second(&self) -> f64 {
        self.rays as f64 / self.seconds.max(1e-12) / 1e6
    }
}

/// A ray prepared for the watertight test: the axis permutation and shear constants.
#[derive(Clone, Copy)]
struct WatertightRay {
    org: Vec3,
    k: [usize; 3],
    s: Vec3,
}

impl WatertightRay {
    fn new(org: Vec3, dir: Vec3) -> Self {
        let a = dir.abs();
        let kz = if a.x > a.y {
            if a.x > a.z {
                0
            } else {
                2
            }
        } else if a.y > a.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if dir[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        WatertightRay {
            org,
            k: [kx, ky, kz],
            s: Vec3::new(dir[kx] / dir[kz], dir[ky] / dir[kz], 1.0 / dir[kz]),
        }
    }

    /// Double-sided watertight intersection; `Some((t, barycentrics))` for `0 < t < t_max`.
    #[inline]
    fn intersect(&self, v: &[Vec3; 3], t_max: f32) -> Option<(f32, [f32; 3])> {
        let [kx, ky, kz] = self.k;
        let (a, b, c) = (v[0] - self.org, v[1] - self.org, v[2] - self.org);
        let (ax, ay) = (a[kx] - self.s.x * a[kz], a[ky] - self.s.y * a[kz]);
        let (bx, by) = (b[kx] - self.s.x * b[kz], b[ky] - self.s.y * b[kz]);
        let (cx, cy) = (c[kx] - self.s.x * c[kz], c[ky] - self.s.y * c[kz]);
        let mut u = cx * by - cy * bx;
        let mut v_ = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        if u == 0.0 || v_ == 0.0 || w == 0.0 {
            let d = |p: f32, q: f32, r: f32, s: f32| p as f64 * q as f64 - r as f64 * s as f64;
            u = d(cx, by, cy, bx) as f32;
            v_ = d(ax, cy, ay, cx) as f32;
            w = d(bx, ay, by, ax) as f32;
        }
        if (u < 0.0 || v_ < 0.0 || w < 0.0) && (u > 0.0 || v_ > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v_ + w;
        if det == 0.0 {
            return None;
        }
        let (az, bz, cz) = (self.s.z * a[kz], self.s.z * b[kz], self.s.z * c[kz]);
        let t_scaled = u * az + v_ * bz + w * cz;
        let (ts, dabs) = if det < 0.0 {
            (-t_scaled, -det)
        } else {
            (t_scaled, det)
        };
        if ts <= 0.0 || ts > t_max * dabs {
            return None;
        }
        let rcp = 1.0 / det;
        let t = t_scaled * rcp;
        (t > 0.0 && t < t_max).then_some((t, [u * rcp, v_ * rcp, w * rcp]))
    }
}

/// Child mask of the boxes of `n` that the ray `(o, inv)` meets in `[0, t_max]` (padded):
/// obvhs' slab test, 4 children at a time in `Vec4` lanes.
#[inline]
fn node_hits(
    n: &CwBvhNode,
    o: Vec3A,
    inv: Vec3A,
    neg: [bool; 3],
    oct_inv4: u32,
    t_max: f32,
) -> u32 {
    let adj_inv = n.compute_extent() * inv;
    let adj_o = (Vec3A::from(n.p) - o) * inv;
    let (child_bits8, bit_index8) = n.get_child_and_index_bits(oct_inv4);
    let q = |v: &[u8; 8], i: usize| {
        Vec4::new(
            v[4 * i] as f32,
            v[4 * i + 1] as f32,
            v[4 * i + 2] as f32,
            v[4 * i + 3] as f32,
        )
    };
    let slab = |lo: &[u8; 8], hi: &[u8; 8], i: usize, axis: usize| {
        let (lo, hi) = (q(lo, i), q(hi, i));
        let (near, far) = if neg[axis] { (hi, lo) } else { (lo, hi) };
        let (a, b) = (Vec4::splat(adj_inv[axis]), Vec4::splat(adj_o[axis]));
        (near * a + b, far * a + b)
    };
    let mut mask = 0;
    for i in 0..2 {
        let (nx, fx) = slab(&n.child_min_x, &n.child_max_x, i, 0);
        let (ny, fy) = slab(&n.child_min_y, &n.child_max_y, i, 1);
        let (nz, fz) = slab(&n.child_min_z, &n.child_max_z, i, 2);
        let t0 = nx.max(ny).max(nz).max(Vec4::ZERO);
        let t1 = fx.min(fy).min(fz).min(Vec4::splat(t_max)) * BOX_PAD;
        let hit = t0.cmple(t1).bitmask();
        for j in 0..4 {
            if hit & (1 << j) != 0 {
                let c = 4 * i + j;
                mask |= extract_byte64(child_bits8, c) << extract_byte64(bit_index8, c);
            }
        }
    }
    mask
}

impl TriangleScene {
    /// Build the BVH of `mesh` (obvhs' PLOC builder, `medium_build` parameters) in the octree
    /// space of [`fit_transform`] of its bounds.
    pub fn new(mesh: &Mesh) -> Result<TriangleScene, ZeroExtent> {
        let start = Instant::now();
        // The builder's map (origin subtracted in f64 first), so far-away meshes keep their
        // precision and the baseline sees the octree's geometry.
        let (transform, to_unit) = mesh_space(mesh.bounds, mesh.origin())?;
        let pos: Vec<Vec3> = mesh
            .positions
            .par_iter()
            .map(|p| (to_unit(*p) + 1.0).as_vec3())
            .collect();
        let all: Vec<[Vec3; 3]> = mesh
            .triangles
            .par_iter()
            .map(|t| t.v.map(|i| pos[i as usize]))
            .collect();
        let prims: Vec<obvhs::triangle::Triangle> = all
            .iter()
            .map(|t| obvhs::triangle::Triangle {
                v0: t[0].into(),
                v1: t[1].into(),
                v2: t[2].into(),
            })
            .collect();
        let bvh = obvhs::cwbvh::builder::build_cwbvh_from_tris(
            &prims,
            obvhs::BvhBuildParams::medium_build(),
            &mut Duration::default(),
        );
        let ids = bvh.primitive_indices.clone();
        let tris = ids.iter().map(|&i| all[i as usize]).collect();
        Ok(TriangleScene {
            bvh,
            tris,
            ids,
            transform,
            build_seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Number of triangles in the BVH.
    pub fn triangle_count(&self) -> usize {
        self.ids.len()
    }

    /// Whether a candidate hit survives the material's alpha mask.
    fn alpha_passes(&self, mesh: &Mesh, tri: u32, b: [f32; 3]) -> bool {
        let t = &mesh.triangles[tri as usize];
        let Some(m) = mesh.materials.get(t.material as usize) else {
            return true;
        };
        let AlphaMode::Mask(cut) = m.alpha_mode else {
            return true;
        };
        let uv = interp(&mesh.uvs, t.v, b);
        mesh.sample_color(t.material, uv, 0.0).w >= cut
    }

    /// The closest hit along `origin + t·dir` (`t > 0`) in the scene's octree space
    /// ([`TriangleScene::transform`]); `dir` should be a unit vector so `t` is a distance.
    /// `mesh` must be the mesh the scene was built from (for alpha masks).
    pub fn intersect(&self, mesh: &Mesh, origin: Vec3, dir: Vec3) -> Option<TriHit> {
        if self.bvh.nodes.is_empty() {
            return None;
        }
        let wr = WatertightRay::new(origin, dir);
        let o = Vec3A::from(origin);
        let inv = Vec3A::new(
            obvhs::ray::safe_inverse(dir.x),
            obvhs::ray::safe_inverse(dir.y),
            obvhs::ray::safe_inverse(dir.z),
        );
        let neg = [dir.x < 0.0, dir.y < 0.0, dir.z < 0.0];
        let mut t_max = f32::INFINITY;
        let mut best: Option<TriHit> = None;
        let mut state = self.bvh.new_traversal(Vec3A::from(dir));
        let mut node;
        obvhs::traverse!(
            self.bvh,
            node,
            state,
            node_hits(node, o, inv, neg, state.oct_inv4, t_max),
            {
                let i = state.primitive_id as usize;
                if let Some((t, bary)) = wr.intersect(&self.tris[i], t_max) {
                    let triangle = self.ids[i];
                    if self.alpha_passes(mesh, triangle, bary) {
                        t_max = t;
                        best = Some(TriHit { t, triangle, bary });
                    }
                }
            }
        );
        best
    }
}

fn interp<T>(attr: &[T], v: [u32; 3], b: [f32; 3]) -> T
where
    T: Copy + std::ops::Mul<f32, Output = T> + std::ops::Add<Output = T>,
{
    attr[v[0] as usize] * b[0] + attr[v[1] as usize] * b[1] + attr[v[2] as usize] * b[2]
}

/// Trace every pixel of the view `camera` with the rays the voxel renderer would cast for an
/// octree with `transform` (8×8 tiles in Morton order on the rayon pool; the result does not
/// depend on the thread count). `mesh` must be the mesh `scene` was built from.
pub fn render_triangles(
    scene: &TriangleScene,
    mesh: &Mesh,
    camera: &Camera,
    transform: &Transform,
    width: u32,
    height: u32,
) -> TriangleFrame {
    let start = Instant::now();
    let cpu_start = super::process_cpu_seconds();
    let (w, h) = (width, height);
    let gen = RayGen::new(camera, transform, w, h);
    let same = scene.transform == *transform;
    // World distance = t_render · size_render = t_scene · size_scene.
    let to_render = (scene.transform.size / transform.size) as f32;
    // Rows of tiles in parallel, each tile traced and copied straight into the frame (the same
    // frame assembly as the voxel renderer's).
    let (tw, wu) = (w.div_ceil(TILE), w as usize);
    let mut hits = super::frame_buffer(wu * h as usize);
    hits.par_chunks_mut(wu * TILE as usize)
        .enumerate()
        .for_each(|(ty, rows)| {
            let mut px = [None; (TILE * TILE) as usize];
            for tx in 0..tw {
                let (x0, y0) = (tx * TILE, ty as u32 * TILE);
                for y in y0..(y0 + TILE).min(h) {
                    for x in x0..(x0 + TILE).min(w) {
                        let ray = gen.ray(x as f64 + 0.5, y as f64 + 0.5, 0.0);
                        px[((y - y0) * TILE + x - x0) as usize] = if same {
                            scene.intersect(mesh, ray.origin, ray.dir)
                        } else {
                            let world = transform.to_world(ray.origin.as_dvec3().to_array());
                            let o = DVec3::from_array(scene.transform.to_octree(world)).as_vec3();
                            scene.intersect(mesh, o, ray.dir).map(|hit| TriHit {
                                t: hit.t * to_render,
                                ..hit
                            })
                        };
                    }
                }
                for (r, row) in rows.chunks_mut(wu).enumerate() {
                    let n = (TILE as usize).min(wu - x0 as usize);
                    let from = r * TILE as usize;
                    row[x0 as usize..x0 as usize + n].copy_from_slice(&px[from..from + n]);
                }
            }
        });
    TriangleFrame {
        width: w,
        height: h,
        hits,
        seconds: start.elapsed().as_secs_f64(),
        cpu_seconds: super::process_cpu_seconds()
            .zip(cpu_start)
            .map(|(b, a)| b - a),
        rays: w as u64 * h as u64,
        scale: gen.scale,
        pixel_angle: gen.pixel_angle,
        gen,
    }
}

/// World-space geometric unit normal of a mesh triangle (`+Z` if degenerate).
fn face_normal(mesh: &Mesh, tri: u32) -> Vec3 {
    let [a, b, c] = mesh.triangles[tri as usize]
        .v
        .map(|i| mesh.positions[i as usize]);
    (b - a).cross(c - a).normalize_or(DVec3::Z).as_vec3()
}

/// The shading normal of a hit: interpolated vertex normals, normalised (the face normal
/// where they cancel). Not flipped towards the viewer, like the builder's voxel normals.
pub fn hit_normal(mesh: &Mesh, hit: &TriHit) -> Vec3 {
    let t = &mesh.triangles[hit.triangle as usize];
    let n = interp(&mesh.normals, t.v, hit.bary);
    if n.length_squared() > 1e-20 {
        n.normalize()
    } else {
        face_normal(mesh, hit.triangle)
    }
}

/// The surface colour (linear RGB) of a hit: base colour × texture, the texture filtered over
/// the pixel's footprint in UV space (`sqrt` of the UV area the pixel covers, the measure the
/// builder uses for voxels), so its mip level matches a voxel of about one pixel.
pub fn hit_color(mesh: &Mesh, f: &TriangleFrame, hit: &TriHit, dir: Vec3) -> Vec3 {
    let tri = &mesh.triangles[hit.triangle as usize];
    let textured = mesh
        .materials
        .get(tri.material as usize)
        .is_some_and(|m| m.texture.is_some());
    let footprint = if textured {
        let [p0, p1, p2] = tri.v.map(|i| mesh.positions[i as usize]);
        let area = (p1 - p0).cross(p2 - p0).length() * 0.5;
        let [u0, u1, u2] = tri.v.map(|i| mesh.uvs[i as usize]);
        let uv_area = ((u1 - u0).perp_dot(u2 - u0) * 0.5).abs() as f64;
        let cos = (face_normal(mesh, hit.triangle).dot(dir).abs() as f64).max(1e-3);
        let px = f.pixel_angle as f64 * hit.t as f64 * f.scale;
        if area > 0.0 {
            (px * px / cos / area * uv_area).sqrt() as f32
        } else {
            0.0
        }
    } else {
        0.0
    };
    let uv: Vec2 = interp(&mesh.uvs, tri.v, hit.bary);
    let mut c = mesh.sample_color(tri.material, uv, footprint);
    if let Some(vc) = &mesh.colors {
        c *= interp(vc, tri.v, hit.bary);
    }
    c.truncate()
}

/// Write the auxiliary EXR of a triangle frame through a temporary file (one layer `aux`,
/// 32-bit, lossless). Channels, a miss having `Z = +inf`, `triangle = 0xFFFFFFFF` and zero
/// normals:
/// - `Z` (f32): distance from the eye along the ray in world units;
/// - `N.X`, `N.Y`, `N.Z` (f32): the interpolated unit normal ([`hit_normal`], world axes);
/// - `triangle` (u32): index into [`Mesh::triangles`].
pub fn write_triangle_aux(
    path: &Path,
    mesh: &Mesh,
    f: &TriangleFrame,
) -> std::result::Result<(), String> {
    use exr::prelude::*;
    let n = f.hits.len();
    let mut tri = vec![u32::MAX; n];
    let mut channels = super::output::surface_channels(
        n,
        f.hits.iter().enumerate().filter_map(|(i, hit)| {
            let h = hit.as_ref()?;
            tri[i] = h.triangle;
            Some((i, (h.t as f64 * f.scale) as f32, hit_normal(mesh, h)))
        }),
    );
    channels.push(AnyChannel::new("triangle", FlatSamples::U32(tri)));
    super::output::write_exr(path, f.width, f.height, channels)
}
