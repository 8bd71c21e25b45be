//! What the mesh readers give the builder: vertex colours filtered into voxels, and the reader
//! report of `esvo build --json`.

mod common;
use std::sync::atomic::AtomicU64;

#[path = "../fuzz/common/mesh_check.rs"]
mod mesh_check;

use esvo::build::{self, BuildOptions};
use esvo::mesh::{self, LoadOptions};
use esvo::octree::{self, AttributeKind};
use esvo::render::{Backend, Camera, RenderOptions};

#[test]
fn ply_vertex_colours_are_filtered_into_voxels() {
    // A square in the z = 0 plane, red along x = 0 and blue along x = 1 (PLY uchar colours,
    // sRGB-encoded): every voxel's colour is the linear blend at its position.
    let dir = tempfile::tempdir().unwrap();
    let ply = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n\
               property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
               element face 1\nproperty list uchar int vertex_indices\nend_header\n\
               0 0 0 255 0 0\n1 0 0 0 0 255\n1 1 0 0 0 255\n0 1 0 255 0 0\n4 0 1 2 3\n";
    let p = dir.path().join("gradient.ply");
    std::fs::write(&p, ply).unwrap();
    let m = mesh::load(&p, &LoadOptions::default()).unwrap();
    assert!(m.report.vertex_colors);
    assert!(build::uniform_color(&m).is_none());
    let opts = BuildOptions {
        levels: 6,
        attributes: AttributeKind::Raw,
        color_error: 0.0,
        ..Default::default()
    };
    let b = build::build(&m, &opts, &AtomicU64::new(0)).unwrap();
    let o = octree::layout(&b.tree, b.transform).unwrap();
    let camera = Camera {
        eye: [0.5, 0.5, 2.0],
        look_at: [0.5, 0.5, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 30.0,
    };
    let fr = common::trace_frame(
        &o,
        &RenderOptions {
            width: 64,
            height: 64,
            camera,
            backend: Backend::Cpu,
            beam: false,
            contours: false,
            lod: 0.0,
        },
    );
    let mut checked = 0;
    for h in fr.hits.iter().flatten() {
        let (c, _) = o.voxel_attributes(h.node, h.child).unwrap();
        // World x of the voxel's centre: octree space is [1, 2).
        let size = 0.5f64.powi(h.level as i32);
        let ox = ((h.pos.x as f64 - 1.0) / size).floor() * size + size * 0.5;
        let x = (b.transform.min[0] + ox * b.transform.size).clamp(0.0, 1.0) as f32;
        let d = esvo::srgb::decode;
        let (r, g, bl) = (d(c[0]), d(c[1]), d(c[2]));
        assert!((r - (1.0 - x)).abs() < 0.03, "x {x}: red {r} ({c:?})");
        assert!((bl - x).abs() < 0.03, "x {x}: blue {bl} ({c:?})");
        assert!(g < 0.01, "x {x}: green {g}");
        checked += 1;
    }
    assert!(checked > 1000, "{checked} voxels seen");
}

#[test]
fn build_json_reports_what_the_reader_did() {
    let dir = tempfile::tempdir().unwrap();
    // An L-shaped face and a bow tie, 1e7 from the origin, plus one degenerate triangle.
    let o = 1e7;
    let obj = format!(
        "v {o} 0 0\nv {} 0 0\nv {} 1 0\nv {} 1 0\nv {} 2 0\nv {o} 2 0\nf 1 2 3 4 5 6\n\
         v {o} 0 1\nv {} 2 1\nv {} 0 1\nv {o} 1 1\nf 7 8 9 10\nf 1 1 2\n",
        o + 2.0,
        o + 2.0,
        o + 1.0,
        o + 1.0,
        o + 2.0,
        o + 2.0
    );
    let input = dir.path().join("l.obj");
    std::fs::write(&input, obj).unwrap();
    let out = dir.path().join("l.esvo");
    let r = common::esvo(&[
        "build",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--levels",
        "5",
        "--json",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let j: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let reader = &j["reader"];
    assert_eq!(reader["polygons_triangulated"], 2, "{j}");
    assert_eq!(reader["polygons_nonconvex"], 1);
    assert_eq!(reader["polygons_fallback"], 1);
    assert_eq!(reader["degenerate_skipped"], 1);
    assert_eq!(reader["vertex_colors"], false);
    assert_eq!(reader["texture_transforms"], 0);
    assert_eq!(reader["offset_removed"], serde_json::json!([1e7, 0.0, 0.0]));
    let warnings = j["warnings"].as_array().unwrap();
    assert!(
        warnings
            .iter()
            .any(|w| w.as_str().unwrap().contains("self-intersecting")),
        "{warnings:?}"
    );
}

#[test]
fn fuzz_regressions_load_and_keep_the_mesh_invariants() {
    // Every mesh reproducer the fuzz targets found (fuzz/regressions/*.obj, .ply, .gltf, .glb)
    // goes through the same check as the fuzz targets: no panic, every invariant kept.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let ext = p.extension().and_then(|x| x.to_str()).unwrap_or("");
        if !matches!(ext, "obj" | "ply" | "gltf" | "glb") {
            continue;
        }
        let data = std::fs::read(&p).unwrap();
        mesh_check::check(&format!("fuzz.{ext}"), &data);
        n += 1;
    }
    assert!(n >= 1, "no mesh regressions found in {}", dir.display());
}
