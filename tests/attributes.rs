//! Faithful attributes: texture detail drives refinement (every texel inside a voxel against its
//! encoded colour, paper §7.3), the stored colour is the box filter of the texture over the
//! voxel's surface, and constant texels refine nothing.

mod common;
use common::Rng;
use std::sync::atomic::AtomicU64;

use esvo::build::{self, clip::Piece, BuildOptions};
use esvo::compare::diff_rgb8;
use esvo::mesh::{LoadReport, Material, Mesh, Texture, Triangle, Wrap};
use esvo::octree::{file, AttributeKind, Octree};
use esvo::render::{self, triangles as tr, Camera, RenderOptions, Shade};
use glam::{DVec3, Vec2, Vec3, Vec4};

/// A mesh of `tris` (corner positions, UVs, optional vertex colours) with one material.
fn mesh(
    tris: &[[(DVec3, Vec2, Vec4); 3]],
    material: Material,
    texture: Option<Texture>,
    vertex_colors: bool,
) -> Mesh {
    let mut m = Mesh {
        positions: Vec::new(),
        normals: Vec::new(),
        uvs: Vec::new(),
        colors: vertex_colors.then(Vec::new),
        triangles: Vec::new(),
        materials: vec![Material {
            texture: texture.as_ref().map(|_| 0),
            ..material
        }],
        textures: texture.into_iter().collect(),
        bounds: (DVec3::INFINITY, DVec3::NEG_INFINITY),
        report: LoadReport::default(),
    };
    for t in tris {
        let n = (t[1].0 - t[0].0)
            .cross(t[2].0 - t[0].0)
            .normalize()
            .as_vec3();
        let first = m.positions.len() as u32;
        for (p, uv, c) in t {
            m.positions.push(*p);
            m.normals.push(n);
            m.uvs.push(*uv);
            if let Some(cs) = &mut m.colors {
                cs.push(*c);
            }
            m.bounds = (m.bounds.0.min(*p), m.bounds.1.max(*p));
        }
        m.triangles.push(Triangle {
            v: [first, first + 1, first + 2],
            material: 0,
        });
    }
    m
}

/// The unit square in the XY plane (z = 0) as two triangles, UV `uv_min..uv_max`.
fn quad(uv_min: Vec2, uv_max: Vec2) -> Vec<[(DVec3, Vec2, Vec4); 3]> {
    let p = |x: f64, y: f64| {
        (
            DVec3::new(x, y, 0.0),
            uv_min + Vec2::new(x as f32, y as f32) * (uv_max - uv_min),
            Vec4::ONE,
        )
    };
    vec![
        [p(0.0, 0.0), p(1.0, 0.0), p(1.0, 1.0)],
        [p(0.0, 0.0), p(1.0, 1.0), p(0.0, 1.0)],
    ]
}

fn texture(w: u32, h: u32, texel: impl Fn(u32, u32) -> [u8; 3]) -> Texture {
    let mut rgba = Vec::with_capacity((w * h * 4) as usize);
    for y in 0..h {
        for x in 0..w {
            rgba.extend(texel(x, y));
            rgba.push(255);
        }
    }
    Texture::from_rgba8(w, h, &rgba, true, Wrap::Repeat, Wrap::Repeat).unwrap()
}

fn build(m: &Mesh, opts: BuildOptions) -> build::Built {
    build::build(m, &opts, &AtomicU64::new(0)).unwrap()
}

/// The octree of `b` as its `.esvo` file stores it: encoded, parsed back and laid out.
fn from_file(b: &build::Built) -> Octree {
    let bytes = file::encode(&b.tree, b.transform).unwrap();
    let f = file::parse(&bytes).unwrap();
    let o = esvo::octree::layout(&f.tree, f.header.transform).unwrap();
    esvo::octree::validate::validate(&o).unwrap();
    o
}

/// The 256x256 checker of 16-texel squares in two colours crossed by one-texel dark lines.
fn lined_checker() -> Texture {
    texture(256, 256, |x, y| {
        if x % 16 == 0 || y % 16 == 0 {
            [12, 12, 12]
        } else if (x / 16 + y / 16) % 2 == 0 {
            [210, 70, 40]
        } else {
            [50, 110, 220]
        }
    })
}

/// FLIP mean of the voxel render of `b` against the triangles of `m`, looking straight at the
/// unit quad, 128x128 pixels (two texels each), both 4x4 supersampled.
fn quad_flip(m: &Mesh, b: &build::Built, w: u32) -> f64 {
    let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
    let camera = Camera {
        eye: [0.5, 0.5, 1.25],
        look_at: [0.5, 0.5, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 42.0,
    };
    let (h, ss) = (w, 4);
    let ro = RenderOptions {
        width: w * ss,
        height: h * ss,
        ..common::leaf_options(camera, w * ss, h * ss)
    };
    let vrgb = render::shade(&o, &common::trace_frame(&o, &ro), &ro, Shade::Color);
    let v = render::to_srgb8(&render::downsample(&vrgb, w * ss, h * ss, ss));
    let scene = tr::TriangleScene::new(m).unwrap();
    let tf = tr::render_triangles(&scene, m, &camera, &scene.transform, w * ss, h * ss);
    let trgb = tr::shade_triangles(m, &tf, Shade::Color);
    let t = render::to_srgb8(&render::downsample(&trgb, w * ss, h * ss, ss));
    let out = common::root().join("target/attributes");
    std::fs::create_dir_all(&out).unwrap();
    render::output::write_png(&out.join(format!("quad-voxels-{w}.png")), w, h, &v).unwrap();
    render::output::write_png(&out.join(format!("quad-triangles-{w}.png")), w, h, &t).unwrap();
    diff_rgb8(w, h, &v, &t).flip_mean
}

/// A large flat quad carries a high-frequency texture: with a coarse contour tolerance its
/// geometry is done a few levels below the root (one plane), so only the texels can make it
/// refine. Built to the level where a voxel is smaller than a texel, the voxels reproduce the
/// texture.
///
/// Measured (FLIP mean against the triangles, 4x4 supersampled, 64x64 pixels of 4 texels
/// and 128x128 of 2; voxels; leaves per level 1..9):
/// - before (one mip sample per piece, at its centroid, as the only input value):
///   0.1470 and 0.3014, 136 voxels, leaves `[4, 12, 12, 12, 12, 12, 12, 12, 16]`: a few voxels
///   per level along the quad's border, the squares and lines averaged away;
/// - after (the texture's range over every piece against the encoded colour, box filter of
///   the texture's bilinear reconstruction per piece): 0.0294 and 0.0446, 271,016 voxels,
///   leaves `[0, 0, 0, 0, 0, 2048, 10240, 12800, 178176]`. What is left is the colour tolerance
///   (16 steps) and the deepest leaves, which cannot refine.
///
/// Raw attributes: with DXT those deepest leaves keep the block codec's error on top (before
/// 0.1469 and 0.3015, after 0.0448 and 0.0603).
#[test]
fn a_textured_quad_refines_until_it_reproduces_the_texture() {
    let m = mesh(
        &quad(Vec2::ZERO, Vec2::ONE),
        Material::default(),
        Some(lined_checker()),
        false,
    );
    assert!(build::uniform_color(&m).is_none());
    let levels = 9;
    let mut flips = Vec::new();
    for attributes in [AttributeKind::Raw, AttributeKind::Dxt] {
        let b = build(
            &m,
            BuildOptions {
                levels,
                contour_error: 8,
                attributes,
                ..Default::default()
            },
        );
        // The voxel is smaller than a texel: 256 texels over the quad, 2^9 voxels over the cube.
        assert!(b.transform.size / (1u64 << levels) as f64 <= 1.0 / 256.0);
        let (flip, flip128) = (quad_flip(&m, &b, 64), quad_flip(&m, &b, 128));
        eprintln!(
            "lined checker L{levels} {attributes:?}: {} voxels, leaves per level {:?}, FLIP mean {flip:.4} (64x64), {flip128:.4} (128x128)",
            b.tree.voxel_count(),
            b.tree.level_counts().iter().map(|c| c.leaves).collect::<Vec<_>>()
        );
        flips.push(flip);
    }
    assert!(
        flips[0] <= 0.04,
        "FLIP mean {:.4} against the triangles",
        flips[0]
    );
    assert!(
        flips[1] <= 0.055,
        "DXT: FLIP mean {:.4} against the triangles",
        flips[1]
    );
}

/// A texture that is constant over the quad (it varies elsewhere, so the mesh has no one
/// colour) refines nothing: the tree is the one of the same quad in a flat colour, whose
/// geometry alone decides the levels. The quad's UVs span exactly the centres of the constant
/// texels: the texels beyond (which a footprint of whole texels would touch; the first one
/// wraps to the last column) have no weight there.
#[test]
fn texels_constant_over_the_surface_do_not_refine() {
    let tex = texture(64, 64, |x, y| {
        if x < 32 {
            [120, 80, 60]
        } else {
            [
                (x * 37 % 256) as u8,
                (y * 91 % 256) as u8,
                ((x ^ y) * 13 % 256) as u8,
            ]
        }
    });
    let textured = mesh(
        &quad(Vec2::new(0.5 / 64.0, 0.0), Vec2::new(31.5 / 64.0, 1.0)),
        Material::default(),
        Some(tex),
        false,
    );
    assert!(build::uniform_color(&textured).is_none());
    let flat = mesh(
        &quad(Vec2::new(0.5 / 64.0, 0.0), Vec2::new(31.5 / 64.0, 1.0)),
        Material::default(),
        None,
        false,
    );
    let opts = BuildOptions {
        levels: 9,
        color_error: 1.0 / 255.0,
        ..Default::default()
    };
    let (a, b) = (build(&textured, opts), build(&flat, opts));
    assert_eq!(a.tree.level_counts(), b.tree.level_counts());
    // The colour stored everywhere is the constant texel's.
    let o = from_file(&a);
    for (addr, c) in common::leaf_slots(&o).values() {
        assert_eq!(o.voxel_attributes(*addr, *c).unwrap().0[..3], [120, 80, 60]);
    }
}

/// The part of triangle `t` (unit-cube corners) inside the closed cube `[lo, lo + size]^3`.
fn clip_to_cube(tri: u32, t: [DVec3; 3], lo: DVec3, size: f64) -> Option<Piece> {
    let mut p = Piece::triangle(tri, t);
    for axis in 0..3 {
        p = p.split(axis, lo[axis], 0.0).1?;
        p = p.split(axis, lo[axis] + size, 0.0).0?;
    }
    Some(p)
}

/// Barycentric coordinates of `p` in `t` (projected onto its plane).
fn bary(t: [DVec3; 3], p: DVec3) -> DVec3 {
    let (v0, v1, v2) = (t[1] - t[0], t[2] - t[0], p - t[0]);
    let (d00, d01, d11, d20, d21) = (v0.dot(v0), v0.dot(v1), v1.dot(v1), v2.dot(v0), v2.dot(v1));
    let den = d00 * d11 - d01 * d01;
    let v = (d11 * d20 - d01 * d21) / den;
    let w = (d00 * d21 - d01 * d20) / den;
    DVec3::new(1.0 - v - w, v, w)
}

/// The input values on `piece` of triangle `tri` of `m` (unit-cube corners `t`) at points
/// spread over it (corners, points along the edges, points inside): the colour (base colour ×
/// the texture as the triangles show it magnified, `sample(uv, 0.0)`, × vertex colour, linear
/// RGB) and the interpolated unit normal.
fn piece_inputs(m: &Mesh, t: [DVec3; 3], piece: &Piece) -> Vec<(Vec3, Vec3)> {
    let tri = m.triangles[piece.tri as usize];
    let mat = &m.materials[tri.material as usize];
    let v = piece.verts();
    let c = v.iter().copied().sum::<DVec3>() / v.len() as f64;
    let mut points = Vec::new();
    for i in 0..v.len() {
        let (a, b) = (v[i], v[(i + 1) % v.len()]);
        for k in 0..8 {
            let e = a + (b - a) * (k as f64 / 8.0);
            for f in [0.0, 0.3, 0.7] {
                points.push(e + (c - e) * f);
            }
        }
    }
    points.push(c);
    points
        .iter()
        .map(|p| {
            let b = bary(t, *p);
            let uv = {
                let [a, c, d] = tri.v.map(|i| m.uvs[i as usize].as_dvec2());
                a * b.x + c * b.y + d * b.z
            };
            let b = b.as_vec3();
            let mut color = mat.base_color.truncate();
            if let Some(tex) = mat.texture.map(|i| &m.textures[i as usize]) {
                color *= tex.sample(uv.as_vec2(), 0.0).truncate();
            }
            if let Some(vc) = &m.colors {
                let [p, q, r] = tri.v.map(|i| vc[i as usize]);
                color *= (p * b.x + q * b.y + r * b.z).truncate();
            }
            let [a, c, d] = tri.v.map(|i| m.normals[i as usize]);
            (color, (a * b.x + c * b.y + d * b.z).normalize())
        })
        .collect()
}

/// A random textured scene: a few triangles across the unit cube with a random texture of
/// random feature size (UVs sometimes beyond 0..1, repeating) and sometimes vertex colours.
fn random_scene(rng: &mut Rng) -> Mesh {
    let (w, h) = (4u32 << rng.below(5), 4u32 << rng.below(5));
    let cell = 1 + rng.below(8) as u32;
    // Colours around one colour, by up to `spread` steps: some within the tolerance.
    let (centre, spread) = (rng.color(), 2 + rng.below(60) as i32);
    let palette: Vec<[u8; 3]> = (0..2 + rng.below(4))
        .map(|_| {
            centre.map(|c| {
                (c as i32 + rng.below(2 * spread as u64) as i32 - spread).clamp(0, 255) as u8
            })
        })
        .collect();
    let pick: Vec<usize> = (0..w * h).map(|_| rng.index(palette.len())).collect();
    let tex = texture(w, h, |x, y| {
        let (cx, cy) = (x / cell, y / cell);
        palette[pick[((cy * w + cx) % (w * h)) as usize]]
    });
    let uv_scale = if rng.chance(0.3) { 2.0 } else { 1.0 };
    let colors = rng.chance(0.3);
    let mut tris = Vec::new();
    for _ in 0..1 + rng.below(3) {
        let corner = |rng: &mut Rng| {
            let p = rng.point_in(0.0, 1.0).as_dvec3();
            let uv = Vec2::new(rng.unit(), rng.unit()) * uv_scale - (uv_scale - 1.0) * 0.5;
            let c = Vec4::new(
                rng.range(0.3, 1.0),
                rng.range(0.3, 1.0),
                rng.range(0.3, 1.0),
                1.0,
            );
            (p, uv, c)
        };
        tris.push([corner(rng), corner(rng), corner(rng)]);
    }
    let material = Material {
        base_color: Vec4::new(rng.range(0.5, 1.0), rng.range(0.5, 1.0), 1.0, 1.0),
        ..Material::default()
    };
    let mut m = mesh(&tris, material, Some(tex), colors);
    // Vertex normals off the face normal: the normal varies over each triangle.
    for n in &mut m.normals {
        *n = (*n + rng.direction() * rng.range(0.0, 0.3)).normalize();
    }
    m
}

/// Property: every leaf voxel above the deepest level holds, as decoded from the file, a
/// colour within `--color-error` of every input colour inside it (the texture as the triangles
/// show it, times base and vertex colours, at points all over each of its pieces, clipped here
/// to the leaf's exact cube) and a normal within `--normal-error` of the normals there: the
/// builder's ranges are conservative and its refinement test is the paper's.
#[test]
fn every_leaf_holds_its_inputs_within_the_tolerances() {
    let mut rng = Rng(0x7e57_c0de);
    let (mut checked, mut cases) = (0, 0);
    while cases < 24 {
        let m = random_scene(&mut rng);
        if build::uniform_color(&m).is_some() {
            continue;
        }
        cases += 1;
        let levels = 6 + rng.below(3) as u32;
        // Coarse contours: the geometry stops early, so colours and normals decide the leaves.
        let opts = BuildOptions {
            levels,
            contours: true,
            contour_error: 3 + rng.below(3) as u32,
            color_error: (4 + rng.below(28)) as f32 / 255.0,
            normal_error: 0.1 + rng.unit() * 0.3,
            attributes: if rng.chance(0.5) {
                AttributeKind::Dxt
            } else {
                AttributeKind::Raw
            },
        };
        let b = build(&m, opts);
        let o = from_file(&b);
        let min = DVec3::from_array(b.transform.min);
        let tris: Vec<[DVec3; 3]> = m
            .triangles
            .iter()
            .map(|t| {
                t.v.map(|i| (m.positions[i as usize] - min) / b.transform.size)
            })
            .collect();
        for ((level, xyz), (addr, c)) in common::leaf_slots(&o) {
            if level >= levels {
                continue;
            }
            let size = (-(level as f64)).exp2();
            let lo = DVec3::new(xyz[0] as f64, xyz[1] as f64, xyz[2] as f64) * size;
            let (dc, dn) = o.voxel_attributes(addr, c).unwrap();
            for (i, t) in tris.iter().enumerate() {
                let Some(piece) = clip_to_cube(i as u32, *t, lo, size) else {
                    continue;
                };
                if piece.area_centroid().0 <= 0.0 {
                    continue;
                }
                for (color, n) in piece_inputs(&m, *t, &piece) {
                    // One step of slack: the builder bounds these values in f64 UVs, the
                    // samples here round them to f32.
                    let enc = color.to_array().map(esvo::srgb::encode);
                    for i in 0..3 {
                        assert!(
                            enc[i].abs_diff(dc[i]) as f32 <= opts.color_error * 255.0 + 1.0,
                            "{opts:?}: leaf L{level} {xyz:?} stores {dc:?}, its surface has {enc:?}"
                        );
                    }
                    assert!(
                        (n - dn).length() <= opts.normal_error + 1e-4,
                        "{opts:?}: leaf L{level} {xyz:?} stores normal {dn}, its surface has {n}"
                    );
                }
                checked += 1;
            }
        }
    }
    assert!(checked > 1000, "{checked} leaf pieces checked");
}
