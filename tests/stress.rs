//! Numerical stress: tiny, huge and far-offset scenes, and adversarial rays through a 23-level
//! octree. No panic, no NaN, no runaway loop, no hole where the triangles hit.

use std::sync::atomic::AtomicU64;

mod common;

use esvo::build::{self, BuildOptions};
use esvo::cpu_trace::{self, Ray, TraceOptions};
use esvo::mesh::{self, LoadOptions};
use esvo::render::{triangles as tr, Camera};
use esvo::shapes::{self, ShapeOptions, VoxelSet};
use glam::Vec3;

/// The demo scene with every coordinate mapped through `x * scale + offset`.
fn scaled_scene(dir: &std::path::Path, scale: f64, offset: f64) -> std::path::PathBuf {
    let obj = esvo::demo::write_scene(&dir.join("src")).unwrap();
    let text = std::fs::read_to_string(&obj).unwrap();
    let mut out = String::new();
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("v ") {
            let v: Vec<f64> = rest
                .split_whitespace()
                .map(|x| x.parse().unwrap())
                .collect();
            out += &format!(
                "v {} {} {}\n",
                v[0] * scale + offset,
                v[1] * scale + offset,
                v[2] * scale + offset
            );
        } else {
            out += line;
            out += "\n";
        }
    }
    let p = dir.join("src/scaled.obj");
    std::fs::write(&p, out).unwrap();
    p
}

#[test]
fn tiny_huge_and_offset_scenes_render_without_holes() {
    // Vertices are f32 (ulp 1 at 1e7): offset scenes must be large enough to survive loading.
    for (scale, offset) in [(1e-6, 0.0), (1e6, 0.0), (1e3, 1e7), (2e2, -1e7)] {
        let dir = tempfile::tempdir().unwrap();
        let obj = scaled_scene(dir.path(), scale, offset);
        let m = mesh::load(&obj, &LoadOptions::default()).unwrap();
        let b = build::build(
            &m,
            &BuildOptions {
                levels: 8,
                ..Default::default()
            },
            &AtomicU64::new(0),
        )
        .unwrap();
        let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
        esvo::octree::validate::validate(&o).unwrap();
        let f = |v: [f64; 3]| v.map(|x| x * scale + offset);
        let camera = Camera {
            eye: f([3.0, 2.4, 3.4]),
            look_at: f([0.1, 0.35, 0.1]),
            up: [0.0, 1.0, 0.0],
            fov: 45.0,
        };
        let (w, h) = (96, 72);
        let fr = common::trace_frame(&o, &common::leaf_options(camera, w, h));
        assert_eq!(fr.capped, 0, "scale {scale} offset {offset}: runaway rays");
        assert!(fr
            .hits
            .iter()
            .flatten()
            .all(|h| h.t.is_finite() && h.pos.is_finite()));
        let scene = tr::TriangleScene::new(&m).unwrap();
        let tf = tr::render_triangles(&scene, &m, &camera, &scene.transform, w, h);
        // No hole: a pixel whose triangle ray and all 8 neighbours' hit must hit as voxels too.
        let holes = common::holes(
            &common::hit_mask(&tf.hits),
            &common::hit_mask(&fr.hits),
            w,
            h,
        );
        assert_eq!(holes, 0, "scale {scale} offset {offset}: {holes} holes");
        let hits = fr.hits.iter().filter(|h| h.is_some()).count();
        let tri_hits = tf.hits.iter().filter(|h| h.is_some()).count();
        eprintln!("scale {scale} offset {offset}: {hits} voxel hits, {tri_hits} triangle hits, {} triangles", m.triangles.len());
        assert!(
            tri_hits > 1000,
            "scale {scale} offset {offset}: the camera sees the scene"
        );
        assert!(
            hits.abs_diff(tri_hits) * 100 <= tri_hits,
            "scale {scale} offset {offset}: {hits} voxel hits, {tri_hits} triangle hits"
        );
    }
}

#[test]
fn adversarial_rays_in_a_23_level_octree() {
    // A diagonal line of one-ulp voxels and a plane of them.
    let mut vox: Vec<[u32; 3]> = (0..200u32)
        .map(|i| [i * 41_000, i * 41_000, i * 41_000])
        .collect();
    vox.extend(
        (0..64u32).flat_map(|i| (0..64u32).map(move |j| [i * 131_072, 4_194_304, j * 131_072])),
    );
    let t = shapes::generate(&VoxelSet::new(23, vox), ShapeOptions::new(23));
    let o = esvo::octree::layout(&t, Default::default()).unwrap();
    esvo::octree::validate::validate(&o).unwrap();
    let opts = TraceOptions::default();
    let mut s = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let ulp = 1.0 / (1u32 << 23) as f32;
    let mut rays = Vec::new();
    for _ in 0..20_000 {
        let o3 = Vec3::new(1.0 + rnd(), 1.0 + rnd(), 1.0 + rnd());
        // Axis-parallel with signed zeros, grazing the y = 1.5 plane, through voxel corners,
        // from exactly on boundaries, very short and very long.
        let dirs = [
            Vec3::new(0.0, -0.0, 1.0),
            Vec3::new(-0.0, 1.0, 0.0),
            Vec3::new(1.0, 1e-9, -0.0),
            Vec3::new(1.0, ulp, 0.3),
            Vec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5),
        ];
        for d in dirs {
            rays.push(Ray {
                t_max: f32::INFINITY,
                ..Ray::new(o3, d)
            });
            rays.push(Ray {
                t_max: ulp,
                ..Ray::new(o3, d)
            });
            rays.push(Ray::new(Vec3::new(1.5, 1.5, o3.z), d));
            rays.push(Ray::new(o3 * 1e6, -d));
        }
    }
    let mut capped = 0;
    for r in &rays {
        let mut c = cpu_trace::Counters::default();
        let (hit, cap) = cpu_trace::trace_counted(&o, r, &opts, &mut c);
        capped += cap as u32;
        if let Some(h) = hit {
            assert!(
                h.t.is_finite() && h.t >= 0.0 && h.pos.is_finite(),
                "{r:?} gave {h:?}"
            );
            assert!(h.level <= 23);
        }
        let mut out = [None; 8];
        let mut st = Default::default();
        cpu_trace::trace_packet(&o, &[*r; 8], &opts, &mut out, &mut st);
        assert!(
            out.iter().all(|x| *x == hit),
            "packet and scalar differ on {r:?}"
        );
    }
    assert_eq!(capped, 0, "runaway rays");
}

/// A closed mesh as OBJ text: `shape` with every vertex rotated by `rot`, and a closed
/// tetrahedron of side 1e-3 at `(pad, pad, pad)` that widens the octree's cube to about `pad + 1`.
fn closed_obj(
    dir: &std::path::Path,
    name: &str,
    shape: &common::Shape,
    rot: glam::DQuat,
    pad: f64,
) -> std::path::PathBuf {
    let (v, f) = shape;
    let mut s = String::new();
    for p in v {
        let p = rot * *p;
        s += &format!("v {:.17e} {:.17e} {:.17e}\n", p.x, p.y, p.z);
    }
    for t in f {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    for c in [
        [0.0, 0.0, 0.0],
        [1e-3, 0.0, 0.0],
        [0.0, 1e-3, 0.0],
        [0.0, 0.0, 1e-3],
    ] {
        s += &format!("v {} {} {}\n", pad + c[0], pad + c[1], pad + c[2]);
    }
    let k = v.len();
    for t in [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]] {
        s += &format!("f {} {} {}\n", k + t[0] + 1, k + t[1] + 1, k + t[2] + 1);
    }
    let p = dir.join(name);
    std::fs::write(&p, s).unwrap();
    p
}

#[test]
fn closed_meshes_at_levels_14_to_16_have_no_holes_from_random_cameras() {
    // Flat-faced closed meshes (a randomly rotated cube and icosahedron) refine only along their
    // edges; their faces end in coarse voxels whose contour slabs are hit by rays from every
    // distance, their edges in leaf voxels. A tiny tetrahedron far off widens the octree's cube
    // 2^(levels - 12) times, so a level-16 tree has leaf voxels of 2^-16 of its cube (the
    // caster's round-off is that of a level-16 tree) while the mesh spans 2^12 of them and
    // builds in seconds. Cameras: close to the
    // surface (a leaf voxel spans pixels), at middle distance and outside, in random directions,
    // traced to the leaves (LOD 0) by the scalar reference and the packets. No pixel may miss
    // where the triangles hit it and its 8 neighbours.
    let dir = tempfile::tempdir().unwrap();
    let mut rng = common::Rng(0x5eed_0014_0016);
    let shapes = [
        (
            "cube",
            common::cuboid(glam::DVec3::splat(-1.0), glam::DVec3::splat(1.0)),
        ),
        ("icosahedron", common::icosphere(0, glam::DVec3::ZERO, 1.0)),
    ];
    let (w, h) = (96, 72);
    let mut report = Vec::new();
    let mut total_holes = 0;
    for (name, shape) in &shapes {
        let axis = rng.direction().as_dvec3();
        let rot = glam::DQuat::from_axis_angle(axis, rng.range(0.1, 3.0) as f64);
        for levels in [14, 15, 16] {
            let pad = 2f64.powi(levels - 11) - 1.0;
            let obj = closed_obj(dir.path(), &format!("{name}.obj"), shape, rot, pad);
            let m = mesh::load(&obj, &LoadOptions::default()).unwrap();
            let scene = tr::TriangleScene::new(&m).unwrap();
            let started = std::time::Instant::now();
            let b = build::build(
                &m,
                &BuildOptions {
                    levels: levels as u32,
                    ..Default::default()
                },
                &AtomicU64::new(0),
            )
            .unwrap();
            let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
            esvo::octree::validate::validate(&o).unwrap();
            eprintln!("{name} L{levels}: built in {:?}", started.elapsed());
            for k in 0..8 {
                // A point on the surface: a random vertex's neighbourhood, pushed out to a distance
                // from close (1e-3 of the mesh) to outside.
                let (v, f) = shape;
                let tri = f[rng.index(f.len())];
                let (a, bb) = (rng.unit() as f64, rng.unit() as f64);
                let (a, bb) = if a + bb > 1.0 {
                    (1.0 - a, 1.0 - bb)
                } else {
                    (a, bb)
                };
                let p =
                    rot * (v[tri[0]] + (v[tri[1]] - v[tri[0]]) * a + (v[tri[2]] - v[tri[0]]) * bb);
                let dist = [2e-3, 2e-2, 0.2, 1.0, 3.0][k % 5] * (0.5 + rng.unit() as f64);
                let out = (p.normalize() + rng.direction().as_dvec3() * 0.6).normalize();
                let eye = p + out * dist;
                let look = p + rng.direction().as_dvec3() * dist * 0.3;
                let camera = Camera {
                    eye: eye.to_array(),
                    look_at: look.to_array(),
                    up: [0.0, 1.0, 0.0],
                    fov: rng.range(20.0, 70.0) as f64,
                };
                let tf = tr::render_triangles(&scene, &m, &camera, &scene.transform, w, h);
                let tri_hits = common::hit_mask(&tf.hits);
                for backend in [esvo::render::Backend::CpuScalar, esvo::render::Backend::Cpu] {
                    let ro = esvo::render::RenderOptions {
                        backend,
                        ..common::leaf_options(camera, w, h)
                    };
                    let fr = common::trace_frame(&o, &ro);
                    assert_eq!(fr.capped, 0, "{name} L{levels} camera {k}: runaway rays");
                    let holes = common::holes(&tri_hits, &common::hit_mask(&fr.hits), w, h);
                    if holes > 0 {
                        report.push(format!(
                            "{name} L{levels} camera {k} ({backend:?}, dist {dist:.3}, {camera:?}): {holes} holes"
                        ));
                    }
                    total_holes += holes;
                }
            }
        }
    }
    assert_eq!(total_holes, 0, "holes:\n{}", report.join("\n"));
}
