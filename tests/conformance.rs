//! Conformance: build → render voxels → render triangles → diff, per scene and level, plus
//! golden images in `fixtures/golden/` that guard the voxel renders against regressions.
//!
//! A failing scene writes its actual image and FLIP heat map to `target/conformance/`. After a
//! deliberate change, `ESVO_BLESS=1 cargo test --release --test conformance` rewrites the golden
//! images (check them by eye before committing).

mod common;
use common::scenes;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use esvo::build::{self, BuildOptions};
use esvo::compare::{diff_aux, diff_png};
use esvo::mesh::{self, LoadOptions};
use esvo::render::{self, output, triangles as tr, Camera, RayGen, RenderOptions, Shade};

/// Issue 5's accuracy targets at the level where a leaf voxel is at most one pixel.
const TARGETS: Limits = Limits {
    hit_mismatch: 0.005,
    depth_voxels_p99: 1.0,
    flip_mean: 0.05,
};

struct Limits {
    hit_mismatch: f64,
    depth_voxels_p99: f64,
    flip_mean: f64,
}

/// Build `obj` to `levels`, render voxels and triangles from `camera` (or the framing view),
/// diff them against the limits and the voxel image against its golden image.
fn conform(name: &str, obj: &Path, levels: u32, camera: Option<Camera>, lim: Limits) {
    let (w, h) = (256, 192);
    let out = common::root().join("target/conformance");
    std::fs::create_dir_all(&out).unwrap();
    let m = mesh::load(obj, &LoadOptions::default()).unwrap();
    let b = build::build(
        &m,
        &BuildOptions {
            levels,
            ..Default::default()
        },
        &AtomicU64::new(0),
    )
    .unwrap();
    let o = esvo::octree::layout(&b.tree, b.transform).unwrap();
    esvo::octree::validate::validate(&o).unwrap();
    let camera = camera.unwrap_or_else(|| Camera::framing(&b.transform));
    let ro = common::leaf_options(camera, w, h);
    let f = common::trace_frame(&o, &ro);
    // The level must be one where a leaf voxel is at most one pixel: on 95% of the hits, the
    // leaf's size over the pixel footprint at the hit distance.
    let leaf_oct = (-(levels as f32)).exp2();
    let hits: Vec<f32> = f.hits.iter().flatten().map(|h| h.t).collect();
    let small = hits
        .iter()
        .filter(|&&t| leaf_oct <= t * f.pixel_angle)
        .count() as f64
        / hits.len().max(1) as f64;
    assert!(
        small >= 0.95,
        "{name} L{levels}: a leaf voxel is at most one pixel on only {:.1}% of the hits",
        small * 100.0
    );
    let cubes = RenderOptions {
        beam: false,
        contours: false,
        ..ro
    };
    let mut vk = common::vulkan(&o);
    if let Some(gpu) = vk.as_mut() {
        common::assert_gpu_matches(name, gpu, &o, &ro, &f);
        common::assert_gpu_matches(name, gpu, &o, &cubes, &common::trace_frame(&o, &cubes));
    }
    // wgpu: the same hits as the CPU and as the Vulkan ray caster, bit for bit.
    if let Some(mut w) = common::wgpu(&o) {
        common::assert_wgpu_bit_exact(name, &mut w, vk.as_mut(), &o, &ro, &f);
        let cpu_cubes = common::trace_frame(&o, &cubes);
        common::assert_wgpu_bit_exact(name, &mut w, vk.as_mut(), &o, &cubes, &cpu_cubes);
    }
    // Colours are compared 4×4 supersampled (as `esvo render --supersample 4`): at one ray per
    // pixel, a third of a pixel's shift of the triangle render against itself already gives a
    // FLIP mean above 0.05 on textured scenes (docs/BENCHMARKS.md); hits and depths at one.
    let ss = 4;
    let sso = RenderOptions {
        width: w * ss,
        height: h * ss,
        ..ro
    };
    let vrgb = render::shade(&o, &common::trace_frame(&o, &sso), &sso, Shade::Color);
    let vpng = out.join(format!("{name}-actual.png"));
    let vexr = out.join(format!("{name}-voxels.exr"));
    output::write_png(
        &vpng,
        w,
        h,
        &render::to_srgb8(&render::downsample(&vrgb, w * ss, h * ss, ss)),
    )
    .unwrap();
    output::write_aux(&vexr, &o, &f, &RayGen::new(&camera, &o.transform, w, h)).unwrap();
    let scene = tr::TriangleScene::new(&m).unwrap();
    let tf = tr::render_triangles(&scene, &m, &camera, &scene.transform, w, h);
    let tss = tr::render_triangles(&scene, &m, &camera, &scene.transform, w * ss, h * ss);
    let trgb = tr::shade_triangles(&m, &tss, Shade::Color);
    let (tpng, texr) = (
        out.join(format!("{name}-triangles.png")),
        out.join(format!("{name}-triangles.exr")),
    );
    output::write_png(
        &tpng,
        w,
        h,
        &render::to_srgb8(&render::downsample(&trgb, w * ss, h * ss, ss)),
    )
    .unwrap();
    tr::write_triangle_aux(&texr, &m, &tf).unwrap();
    let leaf = (b.transform.size * (-(levels as f64)).exp2()) as f32;
    let aux = diff_aux(&vexr, &texr, Some(leaf)).unwrap();
    let png = diff_png(&vpng, &tpng).unwrap();
    let report = format!(
        "{name} L{levels}: leaf at most one pixel on {:.1}% of the hits, hit mismatch {:.4}, depth p99 {:.2} leaf voxels, FLIP mean {:.4} (4x4 samples) against triangles",
        small * 100.0,
        aux.hit_mismatch,
        aux.depth_voxels_p99.unwrap_or(f64::NAN),
        png.flip_mean
    );
    eprintln!("{report}");
    assert!(aux.hit_mismatch <= lim.hit_mismatch, "{report}");
    assert!(
        aux.depth_voxels_p99.unwrap_or(f64::INFINITY) <= lim.depth_voxels_p99,
        "{report}"
    );
    assert!(png.flip_mean <= lim.flip_mean, "{report}");
    let golden = common::root()
        .join("fixtures/golden")
        .join(format!("{name}.png"));
    if std::env::var("ESVO_BLESS").as_deref() == Ok("1") {
        std::fs::copy(&vpng, &golden).unwrap();
        return;
    }
    assert!(
        golden.exists(),
        "{} missing: run with ESVO_BLESS=1 once",
        golden.display()
    );
    let g = diff_png(&vpng, &golden).unwrap();
    if g.flip_mean > 0.005 {
        g.write_heatmap(&out.join(format!("{name}-golden-diff.png")))
            .unwrap();
        panic!(
            "{name}: FLIP mean {:.4} against {} (actual and diff in {})",
            g.flip_mean,
            golden.display(),
            out.display()
        );
    }
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn generated_scenes_conform() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A sphere: the demo scene's sphere alone, through the demo writer's floor-free variant.
    let obj = esvo::demo::write_scene(&d.join("demo")).unwrap();
    conform("demo", &obj, 9, None, TARGETS);
    // A textured cube.
    let mut tex = image::RgbImage::new(16, 16);
    for (x, y, p) in tex.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 16) as u8, (y * 16) as u8, 128]);
    }
    tex.save(d.join("grad.png")).unwrap();
    write(d, "cube.mtl", "newmtl t\nKd 1 1 1\nmap_Kd grad.png\n");
    let (body, _) = esvo::demo::cuboid_obj([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], 1, true);
    let cube = write(
        d,
        "cube.obj",
        &format!("mtllib cube.mtl\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl t\n{body}"),
    );
    conform("textured-cube", &cube, 8, None, TARGETS);
    // A thin sheet: one quad, seen at an angle.
    let sheet = write(
        d,
        "sheet.obj",
        "v -1 0 -1\nv 1 0 -1\nv 1 0.3 1\nv -1 0.3 1\nf 1 2 3\nf 1 3 4\n",
    );
    conform("thin-sheet", &sheet, 9, None, TARGETS);
    // A room like a Cornell box: five walls (open front), coloured side walls, an inner box.
    write(
        d,
        "room.mtl",
        "newmtl white\nKd 0.8 0.8 0.8\nnewmtl red\nKd 0.8 0.1 0.1\nnewmtl green\nKd 0.1 0.7 0.1\n",
    );
    let walls = "v -1 0 -1\nv 1 0 -1\nv 1 2 -1\nv -1 2 -1\nv -1 0 1\nv 1 0 1\nv 1 2 1\nv -1 2 1\n\
                 usemtl white\nf 1 2 6\nf 1 6 5\nf 4 8 7\nf 4 7 3\nf 1 4 3\nf 1 3 2\n\
                 usemtl red\nf 1 5 8\nf 1 8 4\nusemtl green\nf 2 3 7\nf 2 7 6\n";
    let (inner, _) = esvo::demo::cuboid_obj([-0.5, 0.0, -0.4], [0.1, 1.1, 0.2], 9, false);
    let room = write(
        d,
        "room.obj",
        &format!("mtllib room.mtl\n{walls}usemtl white\n{inner}"),
    );
    let inside = Camera {
        eye: [0.0, 1.0, 3.2],
        look_at: [0.0, 1.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 45.0,
    };
    conform("room", &room, 8, Some(inside), TARGETS);
}

#[test]
fn shared_scenes_conform() {
    let Some(s) = scenes() else { return };
    conform(
        "bunny",
        &s.join("stanford-bunny/stanford-bunny.obj"),
        8,
        None,
        TARGETS,
    );
    let nave = Camera {
        eye: [-15.0, -11.0, 0.0],
        look_at: [5.0, -9.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 75.0,
    };
    conform(
        "sibenik",
        &s.join("sibenik/sibenik.obj"),
        11,
        Some(nave),
        TARGETS,
    );
    conform(
        "damaged-helmet",
        &s.join("damaged-helmet/DamagedHelmet.gltf"),
        9,
        None,
        TARGETS,
    );
    // Spot ships its texture without an MTL: a temporary OBJ/MTL pair applies it.
    let dir = tempfile::tempdir().unwrap();
    let tex = s.join("spot/spot_texture.png");
    write(
        dir.path(),
        "spot.mtl",
        &format!("newmtl spot\nKd 1 1 1\nmap_Kd {}\n", tex.display()),
    );
    let body = std::fs::read_to_string(s.join("spot/spot_triangulated.obj")).unwrap();
    let spot = write(
        dir.path(),
        "spot.obj",
        &format!("mtllib spot.mtl\nusemtl spot\n{body}"),
    );
    conform("spot", &spot, 8, None, TARGETS);
}
