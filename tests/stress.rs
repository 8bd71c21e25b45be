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
        let at = |x: i32, y: i32| tf.hits[(y * w as i32 + x) as usize].is_some();
        let mut holes = 0;
        for y in 1..h as i32 - 1 {
            for x in 1..w as i32 - 1 {
                let inner = (-1..=1).all(|dy| (-1..=1).all(|dx| at(x + dx, y + dy)));
                if inner && fr.hits[(y * w as i32 + x) as usize].is_none() {
                    holes += 1;
                }
            }
        }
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
