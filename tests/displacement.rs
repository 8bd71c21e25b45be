//! Displacement maps (paper §7.4): a generated plane and sphere with generated height maps,
//! built displaced and compared with the tessellated truth (depth, holes, seams), determinism
//! across thread counts, material parsing and bad input.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, BuildOptions};
use esvo::mesh::displace::{DisplaceOptions, DisplaceReport, Displacement, MAX_TRIANGLES};
use esvo::mesh::Mesh;
use esvo::octree::layout;
use esvo::render::triangles::{render_triangles, TriangleScene};
use esvo::render::{Backend, Camera, RenderOptions};
use glam::DVec3;

mod common;
use common::{cam, esvo, icosphere, Rng};

/// A height map of `n`×`n` texels: smooth bumps, 0..1 (two periods across the map).
fn write_bumps(path: &Path, n: u32) {
    let img = image::GrayImage::from_fn(n, n, |x, y| {
        let (u, v) = ((x as f64 + 0.5) / n as f64, (y as f64 + 0.5) / n as f64);
        let h = 0.5
            + 0.5 * (4.0 * std::f64::consts::PI * u).sin() * (4.0 * std::f64::consts::PI * v).cos();
        image::Luma([(h * 255.0).round() as u8])
    });
    img.save(path).unwrap();
}

/// An OBJ of `verts` (with UVs `uvs`, smooth normals from the shared vertices) and `faces`,
/// its material `stone` with the MTL statement `height` (e.g. `disp bumps.png`).
fn write_obj(
    dir: &Path,
    name: &str,
    verts: &[DVec3],
    uvs: &[[f64; 2]],
    faces: &[[usize; 3]],
    height: &str,
) -> PathBuf {
    let mtl = format!("{name}.mtl");
    std::fs::write(
        dir.join(&mtl),
        format!("newmtl stone\nKd 0.8 0.7 0.6\n{height}\n"),
    )
    .unwrap();
    let mut s = format!("mtllib {mtl}\nusemtl stone\n");
    for v in verts {
        s += &format!("v {} {} {}\n", v.x, v.y, v.z);
    }
    for t in uvs {
        s += &format!("vt {} {}\n", t[0], t[1]);
    }
    for f in faces {
        let [a, b, c] = f.map(|i| i + 1);
        s += &format!("f {a}/{a} {b}/{b} {c}/{c}\n");
    }
    let p = dir.join(format!("{name}.obj"));
    std::fs::write(&p, s).unwrap();
    p
}

/// The plane y = 0 over [-1, 1]² as a grid of `n`×`n` quads with shared vertices, UV = (x, z)
/// mapped onto 0..1, facing +y.
fn plane(dir: &Path, n: usize, height: &str) -> PathBuf {
    let mut v = Vec::new();
    let mut uv = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let (s, t) = (i as f64 / n as f64, j as f64 / n as f64);
            v.push(DVec3::new(2.0 * s - 1.0, 0.0, 2.0 * t - 1.0));
            uv.push([s, 1.0 - t]);
        }
    }
    let at = |i: usize, j: usize| j * (n + 1) + i;
    let mut f = Vec::new();
    for j in 0..n {
        for i in 0..n {
            f.push([at(i, j), at(i, j + 1), at(i + 1, j + 1)]);
            f.push([at(i, j), at(i + 1, j + 1), at(i + 1, j)]);
        }
    }
    write_obj(dir, "plane", &v, &uv, &f, height)
}

fn load(p: &Path) -> Mesh {
    esvo::mesh::load(
        p,
        &esvo::mesh::LoadOptions {
            strict: true,
            height_maps: true,
        },
    )
    .unwrap()
}

fn displaced(mesh: &Mesh, scale: f64, levels: u32) -> Mesh {
    Displacement {
        scale,
        height_maps: Vec::new(),
    }
    .apply(mesh, levels)
    .unwrap()
    .0
}

/// Cameras above the plane looking down at points near its centre, seeded.
fn cameras_above(n: usize, seed: u64) -> Vec<Camera> {
    let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    (0..n)
        .map(|_| {
            let mut r = |a: f64, b: f64| rng.range(a as f32, b as f32) as f64;
            let a = r(0.0, std::f64::consts::TAU);
            let (d, y) = (r(1.2, 2.2), r(0.8, 1.8));
            let eye = DVec3::new(d * a.cos(), y, d * a.sin());
            let at = DVec3::new(r(-0.3, 0.3), 0.0, r(-0.3, 0.3));
            cam(eye, at, 40.0)
        })
        .collect()
}

/// `mesh` built at `levels` without displacement.
fn plain(mesh: &Mesh, levels: u32) -> build::Built {
    build::build(
        mesh,
        &BuildOptions {
            levels,
            ..Default::default()
        },
        &AtomicU64::new(0),
    )
    .unwrap()
}

/// `mesh` built displaced by `scale` at `levels` (the builder's displaced build: each cube
/// tessellates its own part), slices aiming at `target` bytes, and what the displacement made.
fn lazy_with(
    mesh: &Mesh,
    scale: f64,
    levels: u32,
    target: usize,
    max_triangles: u64,
) -> (build::Built, DisplaceReport) {
    let (b, _, r) = build::displaced::build_displaced(
        mesh,
        &BuildOptions {
            levels,
            ..Default::default()
        },
        &DisplaceOptions {
            scale,
            levels,
            max_triangles,
        },
        &build::Progress::default(),
        &build::build_slice::SliceOptions {
            target_bytes: target,
            ..Default::default()
        },
    )
    .unwrap();
    (b, r)
}

fn lazy(mesh: &Mesh, scale: f64, levels: u32) -> build::Built {
    lazy_with(mesh, scale, levels, 1 << 20, MAX_TRIANGLES).0
}

/// World depths of the voxel render of `built` and of the triangles of `truth` (each with its
/// own transform), per pixel.
fn depths(
    built: &build::Built,
    truth: &Mesh,
    camera: &Camera,
    w: u32,
    h: u32,
) -> (Vec<Option<f64>>, Vec<Option<f64>>) {
    let o = layout(&built.tree, built.transform).unwrap();
    let opts = RenderOptions {
        width: w,
        height: h,
        camera: *camera,
        backend: Backend::CpuScalar,
        beam: false,
        contours: true,
        lod: 0.0,
    };
    let vf = common::trace_frame(&o, &opts);
    let scene = TriangleScene::new(truth).unwrap();
    let tf = render_triangles(&scene, truth, camera, &scene.transform, w, h);
    let world = |t: f32, s: f64| t as f64 * s;
    (
        vf.hits
            .iter()
            .map(|x| x.as_ref().map(|x| world(x.t, vf.scale)))
            .collect(),
        tf.hits
            .iter()
            .map(|x| x.as_ref().map(|x| world(x.t, tf.scale)))
            .collect(),
    )
}

/// The share of pixels where both hit whose depths differ by more than `bound`, and the holes.
fn compare(
    v: &[Option<f64>],
    t: &[Option<f64>],
    bound: f64,
    w: u32,
    h: u32,
) -> (f64, usize, usize) {
    let (mut both, mut far) = (0usize, 0usize);
    for (a, b) in v.iter().zip(t) {
        if let (Some(a), Some(b)) = (a, b) {
            both += 1;
            far += ((a - b).abs() > bound) as usize;
        }
    }
    let holes = common::holes(&common::hit_mask(t), &common::hit_mask(v), w, h);
    (far as f64 / both.max(1) as f64, holes, both)
}

const LEVELS: u32 = 7;
const SCALE: f64 = 0.25;

#[test]
fn a_displaced_plane_matches_its_tessellated_truth_and_an_undisplaced_build_does_not() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 64);
    let mesh = load(&plane(dir.path(), 4, "disp bumps.png"));
    assert!(mesh.materials[0].height.is_some());
    let truth = displaced(&mesh, SCALE, LEVELS);
    assert!(truth.triangles.len() > 100 * mesh.triangles.len());
    // Heights 0..1 times 0.25: the displaced plane spans y 0..0.25.
    assert!(
        truth.bounds.1.y > 0.2 && truth.bounds.0.y > -1e-9,
        "{:?}",
        truth.bounds
    );
    let voxel = 2.0 / (1u32 << LEVELS) as f64;
    let (w, h) = (96, 72);
    let built = lazy(&mesh, SCALE, LEVELS);
    let flat = plain(&mesh, LEVELS);
    for camera in cameras_above(4, 19) {
        let (v, t) = depths(&built, &truth, &camera, w, h);
        let (far, holes, both) = compare(&v, &t, 2.0 * voxel, w, h);
        eprintln!(
            "displaced: {both} pixels, {:.2} % beyond 2 voxels, {holes} holes",
            far * 100.0
        );
        assert!(both > (w * h / 3) as usize);
        assert_eq!(holes, 0, "holes from {:?}", camera.eye);
        assert!(
            far < 0.01,
            "{:.2} % of pixels beyond 2 voxels from {:?}",
            far * 100.0,
            camera.eye
        );
        let (v0, _) = depths(&flat, &truth, &camera, w, h);
        let (far0, _, _) = compare(&v0, &t, 2.0 * voxel, w, h);
        eprintln!("undisplaced: {:.2} % beyond 2 voxels", far0 * 100.0);
        assert!(
            far0 > 0.2,
            "the undisplaced build is only {:.2} % off",
            far0 * 100.0
        );
    }
}

#[test]
fn a_displaced_closed_sphere_stays_closed_and_has_no_holes() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 32);
    let (v, f) = icosphere(2, DVec3::ZERO, 1.0);
    // UVs from the position (shared by every triangle at a vertex: no seam); the map repeats.
    let uv: Vec<[f64; 2]> = v
        .iter()
        .map(|p| [p.x * 0.7 + 0.5, p.z * 0.7 + p.y * 0.3])
        .collect();
    // Negative heights too: -0.5..0.5 times the scale.
    let mesh = load(&write_obj(
        dir.path(),
        "sphere",
        &v,
        &uv,
        &f,
        "bump -bm 1 bumps.png",
    ));
    let truth = displaced(&mesh, 0.3, 6);
    // Every edge of the displaced sphere is shared: the seams between input triangles, and
    // between the micro-triangles of one, displace to the same points.
    let open = build::boundary_edges(&truth)
        .iter()
        .filter(|m| **m != 0)
        .count();
    assert_eq!(
        open,
        0,
        "{open} of {} triangles have an open edge",
        truth.triangles.len()
    );
    assert!(truth.triangles.len() > 20 * mesh.triangles.len());
    let r = |i: u32| truth.positions[i as usize].length();
    let (lo, hi) = truth
        .triangles
        .iter()
        .flat_map(|t| t.v)
        .fold((f64::MAX, 0f64), |(a, b), i| (a.min(r(i)), b.max(r(i))));
    assert!(lo < 0.9 && hi > 1.1, "radii {lo}..{hi}");
    let mut rng = Rng(0x2545_F491_4F6C_DD1D);
    let (w, h) = (80, 60);
    let built = lazy(&mesh, 0.3, 6);
    for _ in 0..5 {
        let d = rng.direction();
        let camera = cam(d.as_dvec3() * 3.5, DVec3::ZERO, 45.0);
        let (vd, td) = depths(&built, &truth, &camera, w, h);
        let (far, holes, _) = compare(&vd, &td, 2.0 * 2.6 / 64.0, w, h);
        assert_eq!(holes, 0, "holes from {:?}", camera.eye);
        assert!(far < 0.02, "{:.2} % beyond 2 voxels", far * 100.0);
    }
}

#[test]
fn shared_edges_displace_to_identical_points_whichever_way_they_are_walked() {
    // Two triangles sharing the edge a-b (not on a grid of round numbers) with opposite
    // windings.
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 16);
    let v = [
        DVec3::new(0.1, 0.0, 0.3),
        DVec3::new(0.97, 0.0, -0.41),
        DVec3::new(0.3, 0.0, 0.9),
        DVec3::new(0.6, 0.0, -0.9),
    ];
    let uv: Vec<[f64; 2]> = v.iter().map(|p| [p.x, p.z]).collect();
    let mesh = load(&write_obj(
        dir.path(),
        "pair",
        &v,
        &uv,
        &[[0, 2, 1], [0, 1, 3]],
        "disp bumps.png",
    ));
    let truth = displaced(&mesh, 0.2, 6);
    let edges = build::boundary_edges(&truth);
    let open: Vec<usize> = edges
        .iter()
        .enumerate()
        .filter(|(_, m)| **m != 0)
        .map(|(i, _)| i)
        .collect();
    // Open edges only on the outline, none on the shared edge (x and z are kept: the normal
    // is +y).
    let (a, b) = (v[0], v[1]);
    let inside = |p: DVec3| {
        let s = (p - a).dot(b - a) / (b - a).length_squared();
        let off = (p - a - (b - a) * s).length();
        off < 1e-9 && s > 1e-6 && s < 1.0 - 1e-6
    };
    assert!(open.len() > 20);
    for &t in &open {
        let m = edges[t];
        let tri = truth.triangles[t];
        for e in 0..3 {
            if m >> e & 1 == 1 {
                let (a, b) = (tri.v[e] as usize, tri.v[(e + 1) % 3] as usize);
                let flat = |p: DVec3| DVec3::new(p.x, 0.0, p.z);
                let (pa, pb) = (flat(truth.positions[a]), flat(truth.positions[b]));
                assert!(
                    !(inside(pa) && inside(pb)),
                    "open edge on the shared edge: {pa} {pb}"
                );
            }
        }
    }
}

#[test]
fn the_same_bytes_for_any_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 64);
    let obj = plane(dir.path(), 3, "bump -bm 2 bumps.png");
    let one = dir.path().join("one.esvo");
    let two = dir.path().join("two.esvo");
    for (threads, out) in [("1", &one), ("2", &two)] {
        let o = esvo(&[
            "build",
            obj.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--levels",
            "6",
            "--displacement",
            "--displacement-scale",
            "0.2",
            "--threads",
            threads,
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(std::fs::read(&one).unwrap(), std::fs::read(&two).unwrap());
    let mesh = load(&obj);
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let a = pool(1).install(|| displaced(&mesh, 0.2, 7));
    let b = pool(2).install(|| displaced(&mesh, 0.2, 7));
    assert_eq!(a.positions, b.positions);
    assert_eq!(a.triangles, b.triangles);
    // The builder's displaced build: the same bytes on 1 and 2 threads, with 1 KiB slices
    // (many per cube) and with whole cubes.
    let bytes = |threads, target| {
        let (b, r) = pool(threads).install(|| lazy_with(&mesh, 0.2, 8, target, MAX_TRIANGLES));
        (esvo::octree::file::encode(&b.tree, b.transform).unwrap(), r)
    };
    let (whole, r) = bytes(2, 1 << 30);
    assert!(r.cubes > 8 && r.cube_level > 0, "{r:?}");
    for (threads, target) in [(1, 1024), (2, 1024), (1, 1 << 30)] {
        assert!(
            bytes(threads, target).0 == whole,
            "{threads} threads, slices of {target} bytes"
        );
    }
}

#[test]
fn a_displaced_build_holds_one_cube_of_micro_triangles_at_a_time() {
    // At level 9 the displaced plane is more micro-triangles than the cap allows at once:
    // tessellating it whole fails, the builder's displaced build holds one cube's at a time.
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 64);
    let mesh = load(&plane(dir.path(), 2, "disp bumps.png"));
    let cap = 20_000;
    let whole = esvo::mesh::displace::displace(
        &mesh,
        &DisplaceOptions {
            scale: SCALE,
            levels: 9,
            max_triangles: cap,
        },
    );
    assert!(
        whole
            .as_ref()
            .err()
            .is_some_and(|e| e.to_string().contains("more than 20000")),
        "{:?}",
        whole.map(|w| w.1)
    );
    let (b, r) = lazy_with(&mesh, SCALE, 9, 1 << 20, cap);
    eprintln!("{r:?}");
    assert!(r.triangles as u64 > 4 * cap, "{r:?}");
    assert!(r.largest_step_triangles as u64 <= cap, "{r:?}");
    assert!(
        r.cubes > 30 && r.cube_level == 9 - build::displaced::DEPTH,
        "{r:?}"
    );
    // The surface is all there: no holes against the whole tessellation, depths within 2 voxels.
    let truth = displaced(&mesh, SCALE, 9);
    let (w, h) = (96, 72);
    for camera in cameras_above(2, 5) {
        let (v, t) = depths(&b, &truth, &camera, w, h);
        let (far, holes, both) = compare(&v, &t, 2.0 * 2.0 / 512.0, w, h);
        assert!(both > (w * h / 3) as usize);
        assert_eq!(holes, 0, "holes from {:?}", camera.eye);
        assert!(far < 0.01, "{:.2} % beyond 2 voxels", far * 100.0);
    }
}

#[test]
fn a_mesh_without_height_maps_builds_the_same_bytes_displaced() {
    let dir = tempfile::tempdir().unwrap();
    let obj = plane(dir.path(), 3, "");
    let plain = dir.path().join("plain.esvo");
    let disp = dir.path().join("disp.esvo");
    for (out, extra) in [(&plain, None), (&disp, Some("--displacement"))] {
        let mut args = vec![
            "build",
            obj.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--levels",
            "6",
        ];
        args.extend(extra);
        let o = esvo(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert_eq!(
        std::fs::read(&plain).unwrap(),
        std::fs::read(&disp).unwrap()
    );
}

#[test]
fn materials_read_disp_before_bump_with_their_options() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("b.png"), 8);
    write_bumps(&dir.path().join("d.png"), 4);
    let bump = load(&plane(dir.path(), 1, "map_bump -bm 0.5 b.png"));
    let h = bump.materials[0].height.unwrap();
    assert_eq!((h.offset, h.gain), (-0.25, 0.5));
    assert_eq!(bump.textures[h.texture as usize].width, 8);
    let obj = plane(dir.path(), 1, "bump b.png\ndisp -mm 0.1 2 d.png");
    // Height maps are read only when asked.
    let plain = esvo::mesh::load(&obj, &Default::default()).unwrap();
    assert!(plain.materials[0].height.is_none() && plain.textures.is_empty());
    let both = load(&obj);
    let h = both.materials[0].height.unwrap();
    assert_eq!((h.offset, h.gain), (0.1, 2.0));
    assert_eq!(both.textures[h.texture as usize].width, 4);
    // The luminance, linear (byte / 255), in every colour channel, opaque.
    let t = &bump.textures[bump.materials[0].height.unwrap().texture as usize];
    let (lo, hi) = t.sample_range(glam::Vec2::NAN, glam::Vec2::NAN);
    assert!(lo.x < 0.3 && hi.x > 0.7 && hi.x == hi.y && hi.y == hi.z && lo.w == 1.0);
}

fn fails<S: AsRef<str>>(args: &[S], expect: &str) {
    let args: Vec<&str> = args.iter().map(AsRef::as_ref).collect();
    let o = esvo(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "esvo {args:?} succeeded");
    assert!(err.contains(expect), "esvo {args:?}: {err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn bad_height_maps_and_flags_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let missing = plane(dir.path(), 1, "disp nowhere.png");
    let out = d("o.esvo");
    let m = missing.to_str().unwrap();
    fails(
        &[
            "build",
            m,
            "-o",
            &out,
            "--levels",
            "5",
            "--displacement",
            "--strict",
        ],
        "nowhere.png",
    );
    std::fs::write(d("broken.png"), b"not a png").unwrap();
    let base = ["build", m, "-o", &out, "--levels", "5", "--displacement"];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|s| s.to_string()).collect()
    };
    fails(
        &with(&["--height-map", &format!("stone={}", d("broken.png"))]),
        "broken.png",
    );
    fails(
        &with(&["--height-map", "marble=x.png"]),
        "no material named 'marble'",
    );
    fails(&with(&["--height-map", "stone"]), "expected MATERIAL=FILE");
    fails(
        &with(&["--displacement-scale", "nan"]),
        "--displacement-scale NaN",
    );
    fails(
        &[
            "build",
            m,
            "--levels",
            "5",
            "--plan",
            &d("plan"),
            "--displacement",
        ],
        "--displacement does not go with --plan",
    );
    fails(
        &["render", m, "-o", &d("t.png"), "--displacement"],
        "--displacement needs --levels",
    );
    // Without --strict a missing height map is a warning and the build is ordinary.
    let o = esvo(&base);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("nowhere.png"));
}

#[test]
fn the_triangle_baseline_renders_the_displaced_mesh_and_reports_it() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 32);
    let obj = plane(dir.path(), 2, "disp bumps.png");
    let png = dir.path().join("t.png");
    let o = esvo(&[
        "render",
        obj.to_str().unwrap(),
        "-o",
        png.to_str().unwrap(),
        "--res",
        "32x24",
        "--displacement",
        "--levels",
        "6",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let d = &v["displacement"];
    assert_eq!(d["displaced"], 8);
    let n = d["triangles"].as_u64().unwrap();
    assert_eq!(v["triangles"].as_u64(), Some(n), "{v}");
    assert!(n > 8 * 50 && d["bytes"].as_u64().unwrap() > n * 16);
}

#[test]
fn esvo_tessellate_writes_the_displaced_triangles_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    write_bumps(&dir.path().join("bumps.png"), 32);
    let obj = plane(dir.path(), 2, "disp bumps.png");
    let out = dir.path().join("tess.obj");
    let o = esvo(&[
        "tessellate",
        obj.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--levels",
        "6",
        "--displacement-scale",
        "0.3",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let want = displaced(&load(&obj), 0.3, 6);
    assert_eq!(v["triangles"].as_u64(), Some(want.triangles.len() as u64));
    let got = esvo::mesh::load(&out, &Default::default()).unwrap();
    assert_eq!(got.triangles.len(), want.triangles.len());
    let corners = |m: &Mesh| -> Vec<[DVec3; 3]> {
        m.triangles
            .iter()
            .map(|t| t.v.map(|i| m.positions[i as usize]))
            .collect()
    };
    assert!(corners(&got) == corners(&want), "positions differ");
}
