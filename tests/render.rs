//! `esvo render`: beam on and off agree, outputs are written, bad input fails cleanly.

mod common;
use common::{esvo, scenes};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, BuildOptions};
use esvo::octree::transform::Transform;
use esvo::octree::{file, layout, validate::validate, AttributeKind, Octree};
use esvo::render::{Backend, Camera, RenderOptions};
use esvo::shapes::{self, ShapeOptions, SolidBox, Sphere};
use glam::DVec3;

fn opts(camera: Camera, beam: bool) -> RenderOptions {
    RenderOptions {
        width: 160,
        height: 120,
        camera,
        backend: Backend::CpuScalar,
        beam,
        contours: true,
        lod: 1.0,
    }
}

/// The packet backend gives the scalar backend's hits, pixel for pixel and bit for bit.
fn assert_backends_agree(o: &Octree, camera: Camera, beam: bool) {
    let a = common::trace_frame(o, &opts(camera, beam));
    let b = common::trace_frame(
        o,
        &RenderOptions {
            backend: Backend::Cpu,
            ..opts(camera, beam)
        },
    );
    assert!(a.hits == b.hits, "cpu and cpu-scalar differ");
    assert_eq!(a.counters.iterations, b.counters.iterations);
    let eff = b.simd_efficiency.unwrap();
    assert!(eff > 0.0 && eff <= 1.0);
}

fn assert_beam_agrees(o: &Octree, camera: Camera) -> usize {
    validate(o).unwrap();
    let a = common::trace_frame(o, &opts(camera, false));
    let b = common::trace_frame(o, &opts(camera, true));
    let mut hits = 0;
    for (i, (x, y)) in a.hits.iter().zip(&b.hits).enumerate() {
        match (x, y) {
            (Some(x), Some(y)) => {
                assert_eq!(
                    (x.node, x.child),
                    (y.node, y.child),
                    "pixel {i}: beam changed the hit voxel"
                );
                hits += 1;
            }
            (None, None) => {}
            _ => panic!(
                "pixel {i}: beam on {:?}, off {:?}",
                y.is_some(),
                x.is_some()
            ),
        }
    }
    assert!(b.counters.iterations < a.counters.iterations + b.counters.beam_rays * 50);
    hits
}

fn octree(tree: &esvo::octree::VoxelTree, t: Transform) -> Octree {
    layout(tree, t).unwrap()
}

#[test]
fn beam_never_changes_the_hit_voxel() {
    let t = Transform {
        min: [-2.0, -2.0, -2.0],
        size: 4.0,
    };
    let sphere = shapes::generate(
        &Sphere {
            center: DVec3::splat(0.5),
            radius: 0.35,
        },
        ShapeOptions {
            levels: 9,
            attributes: AttributeKind::Dxt,
            contours: true,
            stop_level: Some(9),
        },
    );
    let solid = shapes::generate(
        &SolidBox {
            min: DVec3::splat(0.2),
            max: DVec3::new(0.7, 0.5, 0.8),
        },
        ShapeOptions::new(7),
    );
    for tree in [&sphere, &solid] {
        let o = octree(tree, t);
        for cam in common::gpu_cameras(&t) {
            assert_beam_agrees(&o, cam);
            assert_backends_agree(&o, cam, true);
            assert_backends_agree(&o, cam, false);
        }
    }
    let Some(dir) = scenes() else { return };
    let m = esvo::mesh::load(&dir.join("sibenik/sibenik.obj"), &Default::default()).unwrap();
    let b = build::build(
        &m,
        &BuildOptions {
            levels: 8,
            ..Default::default()
        },
        &AtomicU64::new(0),
    )
    .unwrap();
    let o = octree(&b.tree, b.transform);
    let cam = Camera {
        eye: [-15.0, -11.0, 0.0],
        look_at: [5.0, -9.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 75.0,
    };
    let hits = assert_beam_agrees(&o, cam);
    assert_backends_agree(&o, cam, true);
    assert!(
        hits > 160 * 120 * 9 / 10,
        "inside the nave almost every pixel hits: {hits}"
    );
}

/// A level-7 sphere with contours and raw attributes, written to `dir/s.esvo` with `t`.
fn sphere_file(dir: &std::path::Path, t: Transform) -> std::path::PathBuf {
    let f = dir.join("s.esvo");
    let tree = shapes::generate(
        &Sphere {
            center: DVec3::splat(0.5),
            radius: 0.4,
        },
        ShapeOptions {
            levels: 7,
            attributes: AttributeKind::Raw,
            contours: true,
            stop_level: None,
        },
    );
    file::write(&f, &tree, t).unwrap();
    f
}

#[test]
fn render_command_writes_png_exr_and_json() {
    let dir = tempfile::tempdir().unwrap();
    let f = sphere_file(
        dir.path(),
        Transform {
            min: [10.0, 0.0, 0.0],
            size: 2.0,
        },
    );
    let (png, exr) = (dir.path().join("s.png"), dir.path().join("s.exr"));
    let cam = dir.path().join("cam.json");
    std::fs::write(
        &cam,
        r#"{"eye": [11, 1, 5], "look_at": [11, 1, 1], "fov": 40}"#,
    )
    .unwrap();
    for shade in ["color", "normal", "depth", "iterations", "level"] {
        let r = esvo(&[
            "render",
            f.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--res",
            "64x48",
            "--camera",
            cam.to_str().unwrap(),
            "--shade",
            shade,
            "--blur",
            "--aux",
            exr.to_str().unwrap(),
            "--json",
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
        for k in [
            "backend",
            "width",
            "height",
            "rays",
            "seconds",
            "mrays_per_s",
            "mrays_per_s_per_core",
            "threads",
            "hits",
            "iterations",
            "intersect",
            "push",
            "stores",
            "advance",
            "pop",
            "simd_efficiency",
        ] {
            assert!(v.get(k).is_some(), "--json lacks {k}");
        }
        assert_eq!(v["rays"], 64 * 48);
        assert!(v["hits"].as_u64().unwrap() > 500);
    }
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (64, 48));
    let aux = exr::prelude::read_all_flat_layers_from_file(&exr).unwrap();
    let names: Vec<String> = aux.layer_data[0]
        .channel_data
        .list
        .iter()
        .map(|c| c.name.to_string())
        .collect();
    for n in [
        "Z",
        "N.X",
        "N.Y",
        "N.Z",
        "voxel.node",
        "voxel.child",
        "level",
        "iterations",
    ] {
        assert!(names.iter().any(|x| x == n), "EXR lacks {n}: {names:?}");
    }
    // The centre pixel looks at the sphere's front from 4 world units: it is 3.2 away.
    let z = aux.layer_data[0]
        .channel_data
        .list
        .iter()
        .find(|c| c.name.to_string() == "Z")
        .unwrap();
    let centre = z.sample_data.value_by_flat_index(24 * 64 + 32).to_f32();
    assert!((centre - 3.2).abs() < 0.05, "depth {centre}");
}

/// `esvo render --aux` writes the same bytes for the same frame: two runs, and one and two
/// threads, give identical EXRs (the tiles are compressed in parallel but written in
/// increasing order, which the header says).
#[test]
fn aux_exr_bytes_are_the_same_for_the_same_frame() {
    let dir = tempfile::tempdir().unwrap();
    let f = sphere_file(dir.path(), Transform::default());
    let run = |name: &str, threads: &str| {
        let exr = dir.path().join(name);
        let r = esvo(&[
            "render",
            f.to_str().unwrap(),
            "-o",
            dir.path().join("a.png").to_str().unwrap(),
            // 12 x 9 tiles of 64 x 64 pixels, compressed on several threads.
            "--res",
            "768x576",
            "--threads",
            threads,
            "--aux",
            exr.to_str().unwrap(),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let meta = exr::meta::MetaData::read_from_file(&exr, false).unwrap();
        assert_eq!(
            meta.headers[0].line_order,
            exr::meta::attribute::LineOrder::Increasing,
            "{name}"
        );
        std::fs::read(&exr).unwrap()
    };
    let first = run("a.exr", "2");
    for (name, threads) in [("b.exr", "2"), ("c.exr", "1"), ("d.exr", "2")] {
        assert!(run(name, threads) == first, "{name} differs from a.exr");
    }
}

#[test]
fn supersampling_averages_the_traced_samples_in_linear_light() {
    let dir = tempfile::tempdir().unwrap();
    let f = sphere_file(dir.path(), Transform::default());
    let run = |res: &str, ss: &str, png: &std::path::Path| {
        let r = esvo(&[
            "render",
            f.to_str().unwrap(),
            "-o",
            png.to_str().unwrap(),
            "--res",
            res,
            "--lod",
            "0",
            "--supersample",
            ss,
            "--json",
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        serde_json::from_slice::<serde_json::Value>(&r.stdout).unwrap()
    };
    let (full, ss) = (dir.path().join("full.png"), dir.path().join("ss.png"));
    run("64x48", "1", &full);
    let v = run("32x24", "2", &ss);
    assert_eq!(
        (v["width"].as_u64(), v["supersample"].as_u64()),
        (Some(32), Some(2))
    );
    assert_eq!(v["rays"], 64 * 48, "every sample is a ray");
    let (a, b) = (
        image::open(&full).unwrap().to_rgb8(),
        image::open(&ss).unwrap().to_rgb8(),
    );
    assert_eq!((b.width(), b.height()), (32, 24));
    let lin = |v: u8| esvo::srgb::decode(v);
    let mut worst = 0i32;
    let mut edge = false;
    for (x, y, p) in b.enumerate_pixels() {
        for c in 0..3 {
            let s: [u8; 4] =
                [(0, 0), (1, 0), (0, 1), (1, 1)].map(|(i, j)| a.get_pixel(2 * x + i, 2 * y + j)[c]);
            let mean = s.iter().map(|&v| lin(v)).sum::<f32>() / 4.0;
            let want = esvo::render::to_srgb8(&[[mean; 3]])[0] as i32;
            worst = worst.max((want - p[c] as i32).abs());
            edge |= s.iter().any(|&v| v != s[0]);
        }
    }
    // The full image was rounded to 8 bits before averaging: a step or two of difference.
    assert!(worst <= 2, "supersampled pixel off by {worst} steps");
    assert!(edge, "the image has edges, so averaging was exercised");
    let r = esvo(&[
        "render",
        f.to_str().unwrap(),
        "-o",
        ss.to_str().unwrap(),
        "--supersample",
        "0",
    ]);
    assert_eq!(r.status.code(), Some(2));
}

#[test]
fn render_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("x.png");
    let p = png.to_str().unwrap();
    let r = esvo(&["render", "/nonexistent.esvo", "-o", p]);
    assert_eq!(r.status.code(), Some(2));
    let f = dir.path().join("s.esvo");
    file::write(
        &f,
        &shapes::generate(
            &Sphere {
                center: DVec3::splat(0.5),
                radius: 0.3,
            },
            ShapeOptions::new(4),
        ),
        Transform::default(),
    )
    .unwrap();
    let fs = f.to_str().unwrap();
    for bad in [
        vec!["--res", "0x10"],
        vec!["--res", "abc"],
        vec!["--eye", "1,2", "--look-at", "0,0,0"],
        vec!["--eye", "1,1,1", "--look-at", "1,1,1"],
        vec!["--lod", "-1"],
        vec!["--camera", "/nonexistent.json"],
    ] {
        let mut args = vec!["render", fs, "-o", p];
        args.extend(bad.iter());
        let r = esvo(&args);
        assert_eq!(
            r.status.code(),
            Some(2),
            "{bad:?}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
    assert!(!png.exists());
}

#[test]
fn diff_command_exit_codes_and_triangle_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    // A closed mesh: voxels and triangles of the same view.
    let obj = dir.path().join("box.obj");
    std::fs::write(&obj, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\nf 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 4 7 3\nf 4 8 7\nf 1 5 8\nf 1 8 4\nf 2 3 7\nf 2 7 6\n").unwrap();
    let vox = p("box.esvo");
    assert!(
        esvo(&["build", obj.to_str().unwrap(), "-o", &vox, "--levels", "7"])
            .status
            .success()
    );
    let cam = [
        "--eye",
        "2.5,1.8,3",
        "--look-at",
        "0.5,0.5,0.5",
        "--res",
        "96x72",
    ];
    let r = esvo(
        &[
            &["render", &vox, "-o", &p("v.png"), "--aux", &p("v.exr")][..],
            &cam[..],
        ]
        .concat(),
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let r = esvo(
        &[
            &[
                "render",
                obj.to_str().unwrap(),
                "-o",
                &p("t.png"),
                "--aux",
                &p("t.exr"),
                "--json",
            ][..],
            &cam[..],
        ]
        .concat(),
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(v["backend"], "triangles");
    // Same PNG: pass; voxels against triangles within loose thresholds: pass; strict: fail (1).
    assert_eq!(
        esvo(&["diff", &p("v.png"), &p("v.png"), "--max-flip-mean", "0"])
            .status
            .code(),
        Some(0)
    );
    let r = esvo(&[
        "diff",
        &p("v.exr"),
        &p("t.exr"),
        "--max-hit-mismatch",
        "0.02",
        "--max-depth-error",
        "0.02",
        "--json",
    ]);
    assert_eq!(
        r.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&r.stdout)
    );
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    for k in common::DIFF_KEYS {
        assert!(v.get(k).is_some(), "diff --json lacks {k}");
    }
    assert_eq!(
        esvo(&[
            "diff",
            &p("v.png"),
            &p("t.png"),
            "--max-flip-mean",
            "0.000001"
        ])
        .status
        .code(),
        Some(1)
    );
    // Different sizes and unreadable files: 2.
    let r = esvo(
        &[
            &["render", &vox, "-o", &p("small.png")][..],
            &cam[..4],
            &["--res", "32x24"][..],
        ]
        .concat(),
    );
    assert!(r.status.success());
    assert_eq!(
        esvo(&["diff", &p("v.png"), &p("small.png")]).status.code(),
        Some(2)
    );
    assert_eq!(
        esvo(&["diff", &p("v.png"), &p("missing.png")])
            .status
            .code(),
        Some(2)
    );
}

#[test]
fn demo_builds_renders_and_diffs_the_default_scene() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let r = esvo(&["demo", "-o", out.to_str().unwrap(), "--json"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert!(v["voxels"].as_u64().unwrap() > 100_000);
    assert!(v["hit_mismatch"].as_f64().unwrap() < 0.005, "{v}");
    assert!(v["flip_mean"].as_f64().unwrap() < 0.05, "{v}");
    assert!(v["depth_error_p99_voxels"].as_f64().unwrap() < 1.0, "{v}");
    assert_eq!(v["cpu_vs_scalar_same_voxel"], 1.0);
    for f in [
        "demo.obj",
        "demo.mtl",
        "checker.png",
        "demo.esvo",
        "voxels-cpu.png",
        "voxels-cpu.exr",
        "triangles.png",
        "triangles.exr",
        "flip.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
}

#[test]
fn bench_writes_csv_json_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let obj = esvo::demo::write_scene(&dir.path().join("scene")).unwrap();
    let out = dir.path().join("bench");
    let cams = dir.path().join("cams.json");
    std::fs::write(&cams, r#"[{"eye": [3, 2.4, 3.4], "look_at": [0, 0.3, 0], "fov": 45}, {"eye": [-3, 1, 2], "look_at": [0, 0.3, 0]}]"#).unwrap();
    let r = esvo(&[
        "bench",
        obj.to_str().unwrap(),
        "--levels",
        "5..6",
        "--res",
        "64x48",
        "--cameras",
        cams.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let rows = v["rows"].as_array().unwrap();
    // cpu-scalar and cpu, plus vulkan where there is a device (always under CI=true).
    let vulkan = rows.iter().any(|r| r["backend"] == "vulkan");
    assert!(
        vulkan || std::env::var("CI").as_deref() != Ok("true"),
        "no vulkan rows under CI=true"
    );
    let backends = if vulkan { 3 } else { 2 };
    assert_eq!(
        rows.len(),
        2 * 2 * backends * 2,
        "levels x variants x backends x beam"
    );
    for r in rows.iter().filter(|r| r["backend"] == "vulkan") {
        assert!(r["mrays_per_s"].as_f64().unwrap() > 0.0);
    }
    for k in [
        "build_seconds",
        "bytes",
        "bytes_per_voxel",
        "mrays_per_s",
        "triangle_mrays_per_s",
        "speed_ratio",
        "hit_mismatch",
        "depth_error_p50_voxels",
        "depth_error_p99_voxels",
        "flip_mean",
    ] {
        assert!(rows[0].get(k).is_some(), "bench row lacks {k}");
    }
    let csv = std::fs::read_to_string(out.join("bench.csv")).unwrap();
    assert_eq!(csv.lines().count(), rows.len() + 1);
    assert!(image::open(out.join("bench.png")).is_ok());
    assert_eq!(
        esvo(&["bench", obj.to_str().unwrap(), "--levels", "9..3"])
            .status
            .code(),
        Some(2)
    );
}
