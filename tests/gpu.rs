//! The Vulkan ray caster against the CPU reference: the same hits and images on generated
//! octrees (attributes DXT, raw and none; contours on and off; beam on and off; LOD; 23 levels;
//! words split over several bindings), the `devices` and `render --backend vulkan` commands,
//! and invalid octrees that never reach the device. Without a Vulkan device these tests say so
//! and pass, except under CI=true, where CI installs lavapipe and a missing device fails them.
//! The conformance suite (tests/conformance.rs) cross-checks every conformance scene as well.

mod common;
use common::{assert_gpu_matches, esvo, gpu_cameras as cameras, gpu_octrees as shape_octrees};
use common::{gpu_options as opts, vulkan};

use esvo::gpu_trace::VulkanTracer;
use esvo::octree::transform::Transform;
use esvo::octree::{file, layout, validate::validate, AttributeKind};
use esvo::render::{self, Camera, Shade};
use esvo::shapes::{self, ShapeOptions, VoxelSet};

#[test]
fn vulkan_matches_cpu_on_generated_octrees() {
    for (name, o) in shape_octrees() {
        validate(&o).unwrap();
        let Some(mut gpu) = vulkan(&o) else { return };
        for cam in cameras(&o.transform) {
            for (beam, contours, lod) in [
                (true, true, 1.0),
                (false, true, 0.0),
                (false, false, 0.0),
                (true, true, 4.0),
            ] {
                let ro = opts(cam, beam, contours, lod);
                let cpu = common::trace_frame(&o, &ro);
                assert_gpu_matches(name, &mut gpu, &o, &ro, &cpu);
            }
            // The normal false colour is shaded on the device too.
            let ro = opts(cam, true, true, 1.0);
            let cpu = common::trace_frame(&o, &ro);
            let g = gpu.render(&ro, Shade::Normal).unwrap();
            let a = render::to_srgb8(g.rgb.as_ref().unwrap());
            let b = render::to_srgb8(&render::shade(&o, &cpu, &ro, Shade::Normal));
            let flip = esvo::compare::diff_rgb8(ro.width, ro.height, &a, &b);
            assert!(
                flip.flip_mean <= 0.002,
                "{name} normals: FLIP {}",
                flip.flip_mean
            );
            // Every mode is shaded on the device; the image read back alone is the same.
            common::assert_image_readback_agrees(name, &o, &ro, |ro, shade, rb| {
                gpu.render_with(ro, shade, rb).unwrap()
            });
        }
    }
}

#[test]
fn a_mesh_of_one_colour_renders_that_colour_on_cpu_and_vulkan() {
    let Some(dir) = common::scenes() else { return };
    let m = esvo::mesh::load(
        &dir.join("stanford-bunny/stanford-bunny.obj"),
        &Default::default(),
    )
    .unwrap();
    let b = esvo::build::build(
        &m,
        &esvo::build::BuildOptions {
            levels: 8,
            ..Default::default()
        },
        &Default::default(),
    )
    .unwrap();
    let color = b.uniform_color.expect("the bunny has one colour");
    assert_eq!(b.tree.uniform_color, Some(color));
    let o = layout(&b.tree, b.transform).unwrap();
    let Some(mut gpu) = vulkan(&o) else { return };
    let lin = color.map(esvo::srgb::decode);
    for lod in [0.0, 4.0] {
        let ro = opts(Camera::framing(&o.transform), true, true, lod);
        let cpu = common::trace_frame(&o, &ro);
        assert_gpu_matches("bunny-uniform", &mut gpu, &o, &ro, &cpu);
        let g = gpu.render(&ro, Shade::Color).unwrap();
        let rgb = g.rgb.unwrap();
        let shaded = render::shade(&o, &cpu, &ro, Shade::Color);
        let mut hits = 0;
        for (i, h) in cpu.hits.iter().enumerate() {
            let Some(h) = h else { continue };
            hits += 1;
            // The one colour on both, lit by the Lambert factor of the voxel's normal.
            assert_eq!(o.voxel_attributes(h.node, h.child).unwrap().0, color);
            for (px, name) in [(rgb[i], "Vulkan"), (shaded[i], "CPU")] {
                let l = px[0] / lin[0];
                assert!(
                    (0..3).all(|k| (px[k] / lin[k] - l).abs() < 1e-4),
                    "{name} pixel {i}: {px:?} is not a shade of {color:?}"
                );
            }
            if g.frame.hits[i]
                .as_ref()
                .is_some_and(|gh| gh.node == h.node && gh.child == h.child)
            {
                assert!(
                    (0..3).all(|k| (rgb[i][k] - shaded[i][k]).abs() < 2e-3),
                    "pixel {i}: {:?} vs {:?}",
                    rgb[i],
                    shaded[i]
                );
            }
        }
        assert!(hits > 1000, "{hits} hits");
    }
}

#[test]
fn octree_split_over_several_bindings_renders_the_same() {
    let f = file::read(&common::root().join("fixtures/sphere-10.esvo")).unwrap();
    let o = layout(&f.tree, f.header.transform).unwrap();
    let Some(mut whole) = vulkan(&o) else { return };
    // Chunks of a power of two at most a quarter of the words: at least 4 bindings.
    let limit = ((o.words.len() as u64 * 4 / 4).next_power_of_two() / 2).max(4096);
    let mut split = VulkanTracer::with_binding_limit(&o, None, Some(limit)).unwrap();
    assert!(
        split.word_bindings() >= 4,
        "{} bindings for {} words in chunks of {limit} bytes",
        split.word_bindings(),
        o.words.len()
    );
    assert_eq!(whole.word_bindings(), 1);
    for cam in cameras(&o.transform) {
        let ro = opts(cam, true, true, 1.0);
        let a = whole.render(&ro, Shade::Color).unwrap();
        let b = split.render(&ro, Shade::Color).unwrap();
        assert!(a.frame.hits == b.frame.hits, "split bindings changed hits");
        assert!(a.rgb == b.rgb, "split bindings changed colours");
        assert_gpu_matches(
            "sphere-10",
            &mut split,
            &o,
            &ro,
            &common::trace_frame(&o, &ro),
        );
    }
    // Too large for 6 bindings of this size: a clear error, nothing uploaded.
    let e = VulkanTracer::with_binding_limit(&o, None, Some(4096))
        .err()
        .expect("6 x 4 KiB cannot hold the sphere");
    assert!(e.to_string().contains("exceeds"), "{e}");
}

#[test]
fn deep_23_level_tree_matches() {
    // A 3x3x3 block of level-23 voxels (one f32 ulp wide) seen from 1e-5 away.
    let c = 1u32 << 22;
    let voxels: Vec<[u32; 3]> = (0..27)
        .map(|i| [c - 1 + i % 3, c - 1 + i / 3 % 3, c - 1 + i / 9])
        .collect();
    let tree = shapes::generate(
        &VoxelSet::new(23, voxels),
        ShapeOptions {
            attributes: AttributeKind::Dxt,
            ..ShapeOptions::new(23)
        },
    );
    let t = Transform {
        min: [0.0, 0.0, 0.0],
        size: 1.0,
    };
    let o = layout(&tree, t).unwrap();
    validate(&o).unwrap();
    let Some(mut gpu) = vulkan(&o) else { return };
    for eye in [[0.5, 0.5, 0.5 + 1e-5], [0.5 + 6e-6, 0.5 - 4e-6, 0.5 + 7e-6]] {
        let cam = Camera {
            eye,
            look_at: [0.5, 0.5, 0.5],
            up: [0.0, 1.0, 0.0],
            fov: 4.0,
        };
        let ro = opts(cam, true, false, 0.0);
        let cpu = common::trace_frame(&o, &ro);
        let hits = cpu.hits.iter().flatten().filter(|h| h.level == 23).count();
        assert!(
            hits > 100,
            "the level-23 block covers the view centre: {hits} hits"
        );
        assert_gpu_matches("voxels-23", &mut gpu, &o, &ro, &cpu);
    }
}

#[test]
fn invalid_octrees_never_reach_the_device() {
    let f = file::read(&common::root().join("fixtures/sphere-10.esvo")).unwrap();
    let good = layout(&f.tree, f.header.transform).unwrap();
    let root_addr = good.root.unwrap() as usize;
    let mut cases = Vec::new();
    // A child pointer far past the words.
    let mut o = good.clone();
    o.words[root_addr] |= 0x7fff << 17;
    cases.push(o);
    // An empty valid mask with a non-leaf bit.
    let mut o = good.clone();
    o.words[root_addr] = 0x0000_0001;
    cases.push(o);
    // A root outside the words.
    let mut o = good.clone();
    o.root = Some(o.words.len() as u32 + 8);
    cases.push(o);
    for o in cases {
        // Validation runs before any Vulkan call, so this holds with or without a device.
        let e = VulkanTracer::new(&o, None).err().expect("rejected");
        assert!(e.to_string().contains("validation"), "{e}");
    }
}

#[test]
fn devices_and_render_commands() {
    let out = esvo(&["devices", "--json"]);
    let text = String::from_utf8_lossy(&out.stdout);
    let have = out.status.success()
        && serde_json::from_str::<serde_json::Value>(&text).unwrap()["devices"]
            .as_array()
            .is_some_and(|d| !d.is_empty());
    if !have {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "esvo devices found no Vulkan device under CI=true: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        eprintln!("note: no Vulkan device; skipping the vulkan commands");
        return;
    }
    let list = esvo(&["devices"]);
    assert!(list.status.success());
    assert!(String::from_utf8_lossy(&list.stdout).contains("storage binding"));

    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let fixture = common::root().join("fixtures/sphere-10.esvo");
    let fx = fixture.to_str().unwrap();
    let p = |n: &str| d.join(n).to_str().unwrap().to_string();
    let common = ["--res", "200x150", "--json"];
    let gpu = esvo(
        &[
            &["render", fx, "-o", &p("g.png"), "--aux", &p("g.exr")],
            &common[..],
            &["--backend", "vulkan", "--device", "0"],
        ]
        .concat(),
    );
    assert!(
        gpu.status.success(),
        "{}",
        String::from_utf8_lossy(&gpu.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&gpu.stdout).unwrap();
    assert_eq!(j["backend"], "vulkan");
    assert!(j["device"].as_str().is_some_and(|s| !s.is_empty()));
    assert!(j["kernel_seconds"].as_f64().is_some_and(|k| k > 0.0));
    assert!(j["mrays_per_s"].as_f64().is_some_and(|m| m > 0.0));
    assert!(j["seconds"]
        .as_f64()
        .is_some_and(|s| s >= j["kernel_seconds"].as_f64().unwrap()));
    assert_eq!(j["rays"], 200 * 150);
    let cpu = esvo(
        &[
            &["render", fx, "-o", &p("c.png"), "--aux", &p("c.exr")],
            &common[..],
        ]
        .concat(),
    );
    assert!(cpu.status.success());
    let diff = esvo(&[
        "diff",
        &p("g.exr"),
        &p("c.exr"),
        "--json",
        "--max-hit-mismatch",
        "0",
    ]);
    assert!(
        diff.status.success(),
        "{}",
        String::from_utf8_lossy(&diff.stdout)
    );
    let dj: serde_json::Value = serde_json::from_slice(&diff.stdout).unwrap();
    assert!(dj["same_voxel"].as_f64().unwrap() >= 0.9999, "{dj}");
    let diff = esvo(&["diff", &p("g.png"), &p("c.png"), "--max-flip-mean", "0.002"]);
    assert!(diff.status.success());
    // --blur and the host-shaded modes work on the device's hits.
    for extra in [&["--blur"][..], &["--shade", "iterations"][..]] {
        let r = esvo(
            &[
                &["render", fx, "-o", &p("x.png"), "--backend", "vulkan"],
                &common[..],
                extra,
            ]
            .concat(),
        );
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    // A device that does not exist: exit 2 naming the devices there are.
    let bad = esvo(&[
        "render",
        fx,
        "-o",
        &p("b.png"),
        "--backend",
        "vulkan",
        "--device",
        "no-such-gpu",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(
        msg.contains("no-such-gpu") && msg.contains("there are"),
        "{msg}"
    );
    assert!(!d.join("b.png").exists());
    // A corrupted file fails before the device: exit 2, no output.
    let mut bytes = std::fs::read(&fixture).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0x40;
    std::fs::write(d.join("bad.esvo"), &bytes).unwrap();
    let bad = esvo(&[
        "render",
        &p("bad.esvo"),
        "-o",
        &p("c2.png"),
        "--backend",
        "vulkan",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(!d.join("c2.png").exists());
}
