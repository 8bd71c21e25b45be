//! Coordinates far from the world origin: positions stay f64 until they are in the octree's
//! own space (the origin is subtracted first), so what is built and rendered depends on the
//! mesh's size, not on where it is.

mod common;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, BuildOptions};
use esvo::mesh::{self, LoadOptions, Mesh};
use esvo::octree::{self, file, AttributeKind};
use esvo::render::triangles as tr;
use esvo::render::{self, Camera};
use glam::DVec3;

/// Rounds to a multiple of 2^-10, which f64 holds exactly next to 1e9.
fn q(x: f64) -> f64 {
    (x * 1024.0).round() / 1024.0
}

/// An octahedron-based sphere of radius 1 around (1, 1, 1): its six axis vertices are exact,
/// so its bounds are exactly [0, 2]^3. Coordinates are multiples of 2^-10, written `+ offset`.
fn sphere_obj(dir: &Path, name: &str, offset: DVec3, subdiv: u32) -> PathBuf {
    let mut v: Vec<DVec3> = vec![
        DVec3::X,
        -DVec3::X,
        DVec3::Y,
        -DVec3::Y,
        DVec3::Z,
        -DVec3::Z,
    ];
    let mut f: Vec<[usize; 3]> = vec![
        [0, 2, 4],
        [2, 1, 4],
        [1, 3, 4],
        [3, 0, 4],
        [2, 0, 5],
        [1, 2, 5],
        [3, 1, 5],
        [0, 3, 5],
    ];
    for _ in 0..subdiv {
        let mut mid = std::collections::HashMap::new();
        let mut g = Vec::new();
        for [a, b, c] in f {
            let mut m = |x: usize, y: usize| {
                *mid.entry((x.min(y), x.max(y))).or_insert_with(|| {
                    v.push(((v[x] + v[y]) * 0.5).normalize());
                    v.len() - 1
                })
            };
            let (ab, bc, ca) = (m(a, b), m(b, c), m(c, a));
            g.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = g;
    }
    let mut s = String::new();
    for p in &v {
        let p = (*p + DVec3::ONE).to_array().map(q);
        s += &format!(
            "v {} {} {}\n",
            p[0] + offset.x,
            p[1] + offset.y,
            p[2] + offset.z
        );
    }
    for t in &f {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    let path = dir.join(name);
    std::fs::write(&path, s).unwrap();
    path
}

fn build(m: &Mesh, levels: u32) -> build::Built {
    let opts = BuildOptions {
        levels,
        contours: true,
        attributes: AttributeKind::Dxt,
        ..Default::default()
    };
    build::build(m, &opts, &AtomicU64::new(0)).unwrap()
}

fn render(o: &octree::Octree, camera: Camera, w: u32, h: u32) -> render::Frame {
    common::trace_frame(o, &common::leaf_options(camera, w, h))
}

#[test]
fn offsets_up_to_1e9_build_the_same_octree_and_render_the_same_hits() {
    let dir = tempfile::tempdir().unwrap();
    let mut base: Option<(Vec<u8>, octree::transform::Transform, render::Frame)> = None;
    for offset in [0.0, 1e4, 1e7, 1e9] {
        let off = DVec3::new(offset, -offset, offset * 0.5);
        let obj = sphere_obj(dir.path(), "s.obj", off, 3);
        let m = mesh::load(&obj, &LoadOptions::default()).unwrap();
        assert_eq!(m.report.offset_removed, m.origin().to_array());
        if offset == 0.0 {
            assert_eq!(
                m.origin(),
                DVec3::ZERO,
                "a mesh at the origin keeps origin 0"
            );
        } else {
            assert_eq!(m.origin(), off, "the bounds' minimum corner is subtracted");
        }
        let b = build(&m, 8);
        // The file without its header's transform: the same bytes at every offset.
        let out = dir.path().join("s.esvo");
        file::write(&out, &b.tree, b.transform).unwrap();
        let neutral = dir.path().join("neutral.esvo");
        file::write(&neutral, &b.tree, Default::default()).unwrap();
        let bytes = std::fs::read(&neutral).unwrap();
        let o = octree::layout(&b.tree, b.transform).unwrap();
        // The same view relative to the mesh.
        let w = |p: [f64; 3]| (DVec3::from_array(p) + off).to_array();
        let camera = Camera {
            eye: w([3.5, 2.75, 4.25]),
            look_at: w([1.0, 1.0, 1.0]),
            up: [0.0, 1.0, 0.0],
            fov: 40.0,
        };
        let fr = render(&o, camera, 64, 48);
        let hits = fr.hits.iter().flatten().count();
        assert!(hits > 500, "offset {offset}: {hits} hits");
        match &base {
            None => base = Some((bytes, b.transform, fr)),
            Some((bytes0, t0, fr0)) => {
                assert!(bytes == *bytes0, "offset {offset}: octree bytes differ");
                assert_eq!(b.transform.size, t0.size, "offset {offset}");
                for i in 0..3 {
                    assert_eq!(b.transform.min[i] - off[i], t0.min[i], "offset {offset}");
                }
                for (k, (a, z)) in fr.hits.iter().zip(&fr0.hits).enumerate() {
                    match (a, z) {
                        (None, None) => {}
                        (Some(a), Some(z)) => {
                            assert_eq!((a.node, a.child, a.level), (z.node, z.child, z.level));
                            assert_eq!(a.t, z.t, "offset {offset}: pixel {k}");
                        }
                        _ => panic!("offset {offset}: pixel {k} hit differs"),
                    }
                }
            }
        }
    }
}

#[test]
fn millimetre_sphere_far_from_the_origin_builds_and_renders_without_holes() {
    // A 1 mm sphere centred at (1e7, -1e7, 3e6) (UTM-like coordinates), 9024 triangles as in
    // the report that found the f32 limit; written with 17 significant digits.
    let dir = tempfile::tempdir().unwrap();
    let centre = DVec3::new(1e7, -1e7, 3e6);
    let (v, f) = common::icosphere(3, DVec3::ZERO, 0.5e-3);
    let mut s = String::new();
    for p in &v {
        let p = centre + *p;
        s += &format!("v {:.17e} {:.17e} {:.17e}\n", p.x, p.y, p.z);
    }
    for t in &f {
        s += &format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1);
    }
    let obj = dir.path().join("mm.obj");
    std::fs::write(&obj, s).unwrap();
    let m = mesh::load(&obj, &LoadOptions::default()).unwrap();
    assert_eq!(m.triangles.len(), f.len());
    assert_eq!(m.report.degenerate_skipped, 0);
    let b = build(&m, 10);
    let o = octree::layout(&b.tree, b.transform).unwrap();
    octree::validate::validate(&o).unwrap();
    assert!((b.transform.size - 1e-3 * (1.0 + 1.0 / 1024.0)).abs() < 1e-9);
    let scene = tr::TriangleScene::new(&m).unwrap();
    for dir_ in [
        DVec3::new(0.3, 0.4, 1.0),
        DVec3::new(-1.0, 0.2, 0.1),
        DVec3::new(0.1, -1.0, -0.4),
    ] {
        let camera = Camera {
            eye: (centre + dir_.normalize() * 2.2e-3).to_array(),
            look_at: centre.to_array(),
            up: [0.0, 0.0, 1.0],
            fov: 45.0,
        };
        let (w, h) = (80, 64);
        let fr = render(&o, camera, w, h);
        assert_eq!(fr.capped, 0);
        let tf = tr::render_triangles(&scene, &m, &camera, &scene.transform, w, h);
        let holes = common::holes(
            &common::hit_mask(&tf.hits),
            &common::hit_mask(&fr.hits),
            w,
            h,
        );
        let hits = fr.hits.iter().flatten().count();
        let tri_hits = tf.hits.iter().flatten().count();
        assert!(
            tri_hits > 1000,
            "{dir_}: the camera sees the sphere ({tri_hits})"
        );
        assert_eq!(holes, 0, "{dir_}: {holes} holes");
        assert!(
            hits.abs_diff(tri_hits) * 50 <= tri_hits,
            "{dir_}: {hits} voxel hits, {tri_hits} triangle hits"
        );
    }
}
