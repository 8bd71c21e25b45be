//! The triangle ground truth: watertight, exact depths, agrees with the voxel renderer,
//! deterministic, and its aux file reads back through `esvo::compare`.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, BuildOptions};
use esvo::compare;
use esvo::mesh::Mesh;
use esvo::octree::layout;
use esvo::octree::transform::fit_transform;
use esvo::render::triangles::{
    render_triangles, shade_triangles, write_triangle_aux, TriangleFrame, TriangleScene,
};
use esvo::render::{self, output, Backend, Camera, RayGen, RenderOptions, Shade};
use glam::DVec3;

mod common;
use common::{cam, cuboid, icosphere, Shape};

fn write_obj(dir: &Path, name: &str, verts: &[DVec3], faces: &[[usize; 3]]) -> PathBuf {
    let mut s = String::new();
    for v in verts {
        s += &format!("v {} {} {}\n", v.x, v.y, v.z);
    }
    for f in faces {
        s += &format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1);
    }
    let p = dir.join(name);
    std::fs::write(&p, s).unwrap();
    p
}

fn load(p: &Path) -> Mesh {
    esvo::mesh::load(p, &Default::default()).unwrap()
}

/// Cameras all around `centre` at `dist`, including views straight at vertices and edges.
fn cameras_around(centre: DVec3, dist: f64) -> Vec<Camera> {
    let mut out = Vec::new();
    for i in 0..14 {
        let a = i as f64 * 2.399_963;
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / 14.0;
        let r = (1.0 - z * z).sqrt();
        let d = DVec3::new(r * a.cos(), z, r * a.sin());
        out.push(cam(centre + d * dist, centre, 40.0));
    }
    for d in [
        DVec3::new(1.0, 1.0, 1.0),
        DVec3::new(-1.0, 1.0, 0.0),
        DVec3::new(0.0, 0.3, 1.0),
        DVec3::new(1.0, 0.0, 0.0),
    ] {
        out.push(cam(centre + d.normalize() * dist, centre, 40.0));
    }
    out
}

fn render(mesh: &Mesh, scene: &TriangleScene, camera: &Camera, w: u32, h: u32) -> TriangleFrame {
    render_triangles(scene, mesh, camera, &scene.transform, w, h)
}

/// Pixels that miss although all 8 neighbours hit.
fn holes(f: &TriangleFrame) -> Vec<(u32, u32)> {
    let hit = |x: i64, y: i64| f.hits[(y * f.width as i64 + x) as usize].is_some();
    let mut out = Vec::new();
    for y in 1..f.height as i64 - 1 {
        for x in 1..f.width as i64 - 1 {
            if !hit(x, y)
                && (-1..=1).all(|dy| (-1..=1).all(|dx| (dx, dy) == (0, 0) || hit(x + dx, y + dy)))
            {
                out.push((x as u32, y as u32));
            }
        }
    }
    out
}

#[test]
fn closed_meshes_have_no_holes_outside_or_inside() {
    let dir = tempfile::tempdir().unwrap();
    for (name, (v, f)) in closed_meshes() {
        let mesh = load(&write_obj(dir.path(), name, &v, &f));
        let scene = TriangleScene::new(&mesh).unwrap();
        assert_eq!(scene.triangle_count(), f.len());
        let centre = (mesh.bounds.0 + mesh.bounds.1) * 0.5;
        let mut hits = 0;
        let (w, h) = (241, 181);
        for camera in &hole_cameras(&v, centre) {
            let fr = render(&mesh, &scene, camera, w, h);
            let found = holes(&fr);
            assert!(
                found.is_empty(),
                "{name}: holes {found:?} from {:?}",
                camera.eye
            );
            hits += fr.hits.iter().flatten().count();
        }
        assert!(hits > (w * h) as usize, "{name}: only {hits} hits");
        for camera in &inside_cameras(&v, centre) {
            let fr = render(&mesh, &scene, camera, 201, 151);
            let misses = fr.hits.iter().filter(|h| h.is_none()).count();
            assert_eq!(
                misses, 0,
                "{name}: {misses} misses from inside at {:?}",
                camera.eye
            );
        }
    }
}

/// Cameras around a closed mesh with vertices `v`, some straight at vertices where many edges
/// meet (obvhs' own triangle test leaks there). Odd image sizes put the centre pixel's ray
/// straight through the look-at point.
fn hole_cameras(v: &[DVec3], centre: DVec3) -> Vec<Camera> {
    let mut cameras = cameras_around(centre, 5.0);
    for p in v.iter().take(8) {
        cameras.push(cam(centre + (*p - centre) * 3.0, *p, 30.0));
    }
    cameras
}

/// Cameras inside a closed mesh looking at vertices, edges and faces.
fn inside_cameras(v: &[DVec3], centre: DVec3) -> Vec<Camera> {
    let mut cameras = Vec::new();
    for eye in [centre, centre + DVec3::new(0.2, 0.1, -0.15)] {
        for target in v.iter().take(12).chain([&(centre + DVec3::X)]) {
            cameras.push(cam(eye, *target, 100.0));
        }
    }
    cameras
}

/// The two closed test meshes: a sphere and a box.
fn closed_meshes() -> Vec<(&'static str, Shape)> {
    let c = DVec3::new(0.3, -0.2, 0.1);
    let (sv, sf) = icosphere(3, c, 1.0);
    let (cv, cf) = cuboid(DVec3::new(-1.0, -0.5, -2.0), DVec3::new(1.5, 0.5, 0.25));
    vec![("sphere.obj", (sv, sf)), ("box.obj", (cv, cf))]
}

#[test]
fn depth_of_planes_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    // A quad at z = 0.5 and a tilted quad; t along the unit ray is checked analytically.
    let quad = [
        DVec3::new(-1.0, -1.0, 0.5),
        DVec3::new(1.0, -1.0, 0.5),
        DVec3::new(1.0, 1.0, 0.5),
        DVec3::new(-1.0, 1.0, 0.5),
    ];
    let tilt = DVec3::new(0.3, -0.6, 0.74).normalize();
    let tilted: Vec<DVec3> = quad
        .iter()
        .map(|p| {
            let q = DVec3::new(p.x, p.y, 0.0);
            // Rotate the plane z = 0 to have normal `tilt`, shifted by 0.2 along it.
            let u = DVec3::Y.cross(tilt).normalize();
            let w = tilt.cross(u);
            u * q.x + w * q.y + tilt * 0.2
        })
        .collect();
    let faces = [[0, 1, 2], [0, 2, 3]];
    for (name, v, normal, offset) in [
        ("plane.obj", quad.to_vec(), DVec3::Z, 0.5),
        ("tilted.obj", tilted, tilt, 0.2),
    ] {
        let mesh = load(&write_obj(dir.path(), name, &v, &faces));
        let scene = TriangleScene::new(&mesh).unwrap();
        let camera = cam(DVec3::new(0.4, 0.3, 3.0), DVec3::new(0.1, -0.1, 0.0), 45.0);
        let eye = DVec3::from_array(camera.eye);
        let (w, h) = (64, 48);
        let fr = render(&mesh, &scene, &camera, w, h);
        let gen = RayGen::new(&camera, &scene.transform, w, h);
        let mut checked = 0;
        for (i, hit) in fr.hits.iter().enumerate() {
            let Some(hit) = hit else { continue };
            let (x, y) = (i as u32 % w, i as u32 / w);
            let d = gen.ray(x as f64 + 0.5, y as f64 + 0.5, 0.0).dir.as_dvec3();
            let expected = (offset - eye.dot(normal)) / d.dot(normal);
            let got = hit.t as f64 * fr.scale;
            assert!(
                ((got - expected) / expected).abs() < 1e-4,
                "{name} pixel ({x}, {y}): depth {got}, expected {expected}"
            );
            let b = hit.bary;
            assert!((b[0] + b[1] + b[2] - 1.0).abs() < 1e-5);
            let tri = mesh.triangles[hit.triangle as usize].v;
            let p: DVec3 = (0..3)
                .map(|k| mesh.positions[tri[k] as usize] * b[k] as f64)
                .sum();
            assert!((p - (eye + d * expected)).length() < 1e-4);
            checked += 1;
        }
        assert!(checked > (w * h / 4) as usize, "{name}: {checked} hits");
    }
}

fn sphere_mesh(dir: &Path) -> Mesh {
    let (v, f) = icosphere(5, DVec3::new(0.0, 0.0, 0.0), 1.0);
    load(&write_obj(dir, "fine-sphere.obj", &v, &f))
}

#[test]
fn agrees_with_the_voxel_renderer() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = sphere_mesh(dir.path());
    let scene = TriangleScene::new(&mesh).unwrap();
    let b = build::build(
        &mesh,
        &BuildOptions {
            levels: 8,
            ..Default::default()
        },
        &AtomicU64::new(0),
    )
    .unwrap();
    assert_eq!(b.transform, scene.transform);
    assert_eq!(
        b.transform,
        fit_transform(mesh.bounds.0, mesh.bounds.1).unwrap()
    );
    let o = layout(&b.tree, b.transform).unwrap();
    let voxel = 2f32.powi(-8);
    for camera in [
        cam(DVec3::new(0.5, 0.8, 3.0), DVec3::ZERO, 50.0),
        cam(
            DVec3::new(-2.5, -0.4, -1.0),
            DVec3::new(0.1, 0.0, 0.0),
            40.0,
        ),
    ] {
        let opts = RenderOptions {
            width: 160,
            height: 120,
            camera,
            backend: Backend::CpuScalar,
            beam: false,
            contours: true,
            lod: 0.0,
        };
        let vf = common::trace_frame(&o, &opts);
        let tf = render_triangles(&scene, &mesh, &camera, &o.transform, 160, 120);
        assert_eq!(vf.scale, tf.scale);
        let (mut both, mut mismatch, mut far) = (0, 0, 0);
        let mut worst = 0f32;
        for (v, t) in vf.hits.iter().zip(&tf.hits) {
            match (v, t) {
                (Some(v), Some(t)) => {
                    both += 1;
                    let d = (v.t - t.t).abs() / voxel;
                    worst = worst.max(d);
                    far += (d > 2.0) as usize;
                }
                (None, None) => {}
                _ => mismatch += 1,
            }
        }
        eprintln!("both {both} mismatch {mismatch} beyond 2 voxels {far} worst {worst} voxels");
        assert!(both > 3000);
        assert!(mismatch * 100 < both * 2, "{mismatch} hit mismatches");
        assert!(far * 100 <= both, "{far} of {both} pixels beyond 2 voxels");
        assert!(worst < 6.0, "worst depth difference {worst} voxels");
    }
}

#[test]
fn deterministic_shaded_and_aux_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = sphere_mesh(dir.path());
    let scene = TriangleScene::new(&mesh).unwrap();
    let camera = cam(DVec3::new(0.0, 0.0, 3.0), DVec3::ZERO, 50.0);
    let (w, h) = (97, 75);
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let f1 = pool(1).install(|| render(&mesh, &scene, &camera, w, h));
    let f2 = pool(2).install(|| render(&mesh, &scene, &camera, w, h));
    assert_eq!(f1.hits, f2.hits);
    assert_eq!(f1.rays, (w * h) as u64);
    assert!(f1.mrays_per_second() > 0.0);

    // The centre pixel looks straight at the sphere: world depth 2, normal +Z, full Lambert.
    let c = (h / 2 * w + w / 2) as usize;
    let hit = f1.hits[c].unwrap();
    assert!((hit.t as f64 * f1.scale - 2.0).abs() < 2e-3);
    let color = shade_triangles(&mesh, &f1, Shade::Color);
    assert!(
        color[c].iter().all(|&v| (v - 1.0).abs() < 1e-2),
        "{:?}",
        color[c]
    );
    assert_eq!(color[0], [0.05, 0.06, 0.09]);
    let normal = shade_triangles(&mesh, &f1, Shade::Normal);
    assert!(normal[c][2] > 0.95 && normal[c][0] < 0.3);
    let depth = shade_triangles(&mesh, &f1, Shade::Depth);
    assert!(depth[c][0] > 0.9);
    assert!(shade_triangles(&mesh, &f1, Shade::Level)[c] == [0.0; 3]);
    let png = dir.path().join("tri.png");
    output::write_png(&png, w, h, &render::to_srgb8(&color)).unwrap();

    let aux = dir.path().join("tri.exr");
    write_triangle_aux(&aux, &mesh, &f1).unwrap();
    let d = compare::diff_aux(&aux, &aux, Some(0.01)).unwrap();
    assert_eq!(d.kind_a, compare::AuxKind::Triangle);
    assert_eq!(d.hit_mismatch, 0.0);
    assert_eq!(d.depth_error_max, 0.0);
    assert_eq!(d.same_triangle, Some(1.0));
    assert_eq!(d.same_voxel, None);
    assert_eq!(d.hits_a, f1.hits.iter().flatten().count() as u64);

    // Against the voxel aux of the same view.
    let b = build::build(
        &mesh,
        &BuildOptions {
            levels: 8,
            ..Default::default()
        },
        &AtomicU64::new(0),
    )
    .unwrap();
    let o = layout(&b.tree, b.transform).unwrap();
    let opts = RenderOptions {
        width: w,
        height: h,
        camera,
        backend: Backend::CpuScalar,
        beam: false,
        contours: true,
        lod: 0.0,
    };
    let vf = common::trace_frame(&o, &opts);
    let vaux = dir.path().join("vox.exr");
    output::write_aux(&vaux, &o, &vf, &RayGen::new(&camera, &o.transform, w, h)).unwrap();
    let leaf = (b.transform.size / 256.0) as f32;
    let d = compare::diff_aux(&vaux, &aux, Some(leaf)).unwrap();
    eprintln!("{}", serde_json::to_string(&d).unwrap());
    assert_eq!(d.kind_a, compare::AuxKind::Voxel);
    assert!(d.hit_mismatch < 0.02);
    assert!(d.depth_voxels_p99.unwrap() < 2.0);
    assert!(d.normal_error_p50.unwrap() < 5.0);
    let vpng = dir.path().join("vox.png");
    let vrgb = render::shade(&o, &vf, &opts, Shade::Color);
    output::write_png(&vpng, w, h, &render::to_srgb8(&vrgb)).unwrap();
    let p = compare::diff_png(&vpng, &png).unwrap();
    eprintln!("{}", serde_json::to_string(&p).unwrap());
    assert!(p.flip_mean < 0.2);
}

/// Mrays/s of the triangle baseline on sibenik at 1024×768 over the five benchmark cameras,
/// on 1 and 2 threads. `cargo test --release --test triangles -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_sibenik() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("../shared/scenes/sibenik/sibenik.obj");
    if !path.exists() {
        eprintln!("{} not found", path.display());
        return;
    }
    let mesh = load(&path);
    let scene = TriangleScene::new(&mesh).unwrap();
    eprintln!(
        "{} triangles, BVH build {:.2} s",
        scene.triangle_count(),
        scene.build_seconds
    );
    let cams: Vec<Camera> = (0..5)
        .map(|i| {
            Camera::from_json(&root.join(format!("fixtures/cameras/sibenik-{i}.json"))).unwrap()
        })
        .collect();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let (mut rays, mut secs) = (0u64, 0f64);
        for c in &cams {
            let f = pool.install(|| render(&mesh, &scene, c, 1024, 768));
            eprintln!(
                "  camera {:?}: {:.2} Mrays/s, {} hits",
                c.eye,
                f.mrays_per_second(),
                f.hits.iter().flatten().count()
            );
            rays += f.rays;
            secs += f.seconds;
        }
        eprintln!(
            "sibenik 1024x768, {threads} thread(s): {:.2} Mrays/s",
            rays as f64 / secs / 1e6
        );
    }
}
