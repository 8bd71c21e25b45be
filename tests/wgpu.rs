//! The wgpu ray caster against the CPU reference and the Vulkan (ash) ray caster: on lavapipe
//! the same hits bit for bit and the same device-shaded colours as ash, on generated octrees
//! (attributes DXT, raw and none, one colour; contours on and off; beam on and off; LOD; 23
//! levels), with the words split over several bindings, through wgpu's own translation of the
//! WGSL, from `esvo render --backend wgpu`, and invalid octrees that never reach the device.
//! Without an adapter these tests say so and pass, except under CI=true, where CI installs
//! lavapipe and a missing adapter fails them. tests/conformance.rs checks every conformance
//! scene the same way.

mod common;
use common::{assert_wgpu_bit_exact, differing_hits, esvo, on_device};
use common::{gpu_cameras as cameras, gpu_octrees as shape_octrees, gpu_options as opts};

use esvo::octree::transform::Transform;
use esvo::octree::{file, layout, validate::validate, AttributeKind};
use esvo::render::{self, Camera, RenderOptions, Shade};
use esvo::shapes::{self, ShapeOptions, VoxelSet};
use esvo::wgpu_trace::{WgpuOptions, WgpuTracer};

#[test]
fn wgpu_equals_cpu_and_vulkan_bit_for_bit_on_generated_octrees() {
    for (name, o) in shape_octrees() {
        validate(&o).unwrap();
        let Some(mut gpu) = common::wgpu(&o) else {
            return;
        };
        let mut vk = common::vulkan(&o);
        for cam in cameras(&o.transform) {
            for (beam, contours, lod) in [
                (true, true, 1.0),
                (false, true, 0.0),
                (false, false, 0.0),
                (true, true, 4.0),
            ] {
                let ro = opts(cam, beam, contours, lod);
                let cpu = common::trace_frame(&o, &ro);
                assert_wgpu_bit_exact(name, &mut gpu, vk.as_mut(), &o, &ro, &cpu);
            }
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
fn wgpu_with_words_split_over_several_bindings_renders_the_same() {
    let f = file::read(&common::root().join("fixtures/sphere-10.esvo")).unwrap();
    let o = layout(&f.tree, f.header.transform).unwrap();
    let Some(mut whole) = common::wgpu(&o) else {
        return;
    };
    let limit = ((o.words.len() as u64 * 4 / 4).next_power_of_two() / 2).max(4096);
    let split_opts = WgpuOptions {
        max_binding_bytes: Some(limit),
        ..Default::default()
    };
    let mut split = WgpuTracer::with_options(&o, None, split_opts).unwrap();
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
        assert_eq!(
            differing_hits(&a.frame, &b.frame).0,
            0,
            "split changed hits"
        );
        assert!(a.rgb == b.rgb, "split bindings changed colours");
        assert_wgpu_bit_exact(
            "sphere-10 split",
            &mut split,
            None,
            &o,
            &ro,
            &common::trace_frame(&o, &ro),
        );
    }
    let small = WgpuOptions {
        max_binding_bytes: Some(4096),
        ..Default::default()
    };
    let e = WgpuTracer::with_options(&o, None, small)
        .err()
        .expect("6 x 4 KiB cannot hold the sphere");
    assert!(e.to_string().contains("exceeds"), "{e}");
}

#[test]
fn a_23_level_tree_matches_bit_for_bit() {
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
    let Some(mut gpu) = common::wgpu(&o) else {
        return;
    };
    let mut vk = common::vulkan(&o);
    for eye in [[0.5, 0.5, 0.5 + 1e-5], [0.5 + 6e-6, 0.5 - 4e-6, 0.5 + 7e-6]] {
        let cam = Camera {
            eye,
            look_at: [0.5, 0.5, 0.5],
            up: [0.0, 1.0, 0.0],
            fov: 4.0,
        };
        let ro = opts(cam, true, false, 0.0);
        let cpu = common::trace_frame(&o, &ro);
        assert!(cpu.hits.iter().flatten().filter(|h| h.level == 23).count() > 100);
        assert_wgpu_bit_exact("voxels-23", &mut gpu, vk.as_mut(), &o, &ro, &cpu);
    }
}

/// wgpu's own translation of the WGSL (what Metal, DX12 and GL adapters run) on the Vulkan
/// adapter: without the NoContraction decorations the driver may fuse multiply-adds, so the
/// hits are held to the Vulkan test's tolerance (the same voxel on 99.99% of pixels) rather
/// than to bit equality.
#[test]
fn the_translated_wgsl_agrees_with_the_cpu() {
    let (name, o) = shape_octrees().swap_remove(2);
    let translated = WgpuOptions {
        translated_shader: true,
        ..Default::default()
    };
    let Some(mut gpu) = on_device(WgpuTracer::with_options(&o, None, translated)) else {
        return;
    };
    assert!(!gpu.passthrough());
    for cam in cameras(&o.transform) {
        let ro = opts(cam, true, true, 1.0);
        let cpu = common::trace_frame(&o, &ro);
        let g = gpu.render(&ro, Shade::Color).unwrap();
        let d = esvo::compare::diff_frames(&g.frame, &cpu);
        let (n, _) = differing_hits(&g.frame, &cpu);
        eprintln!(
            "{name}: translated WGSL vs CPU: same voxel {:.6}, {n} of {} hit records differ in some bit",
            d.same_voxel,
            cpu.hits.len()
        );
        assert!(d.same_voxel >= 0.9999, "same voxel {}", d.same_voxel);
        assert!(d.t_rel_max <= 1e-5, "t rel max {}", d.t_rel_max);
    }
}

#[test]
fn invalid_octrees_never_reach_the_adapter() {
    let f = file::read(&common::root().join("fixtures/sphere-10.esvo")).unwrap();
    let good = layout(&f.tree, f.header.transform).unwrap();
    let root_addr = good.root.unwrap() as usize;
    let mut cases = Vec::new();
    let mut o = good.clone();
    o.words[root_addr] |= 0x7fff << 17;
    cases.push(o);
    let mut o = good.clone();
    o.words[root_addr] = 0x0000_0001;
    cases.push(o);
    let mut o = good.clone();
    o.root = Some(o.words.len() as u32 + 8);
    cases.push(o);
    for o in cases {
        // Validation runs before any wgpu call, so this holds with or without an adapter.
        let e = WgpuTracer::new(&o, None).err().expect("rejected");
        assert!(e.to_string().contains("validation"), "{e}");
    }
}

/// Whether wgpu has a usable adapter (none: a note, or a failure under CI=true, as
/// [`on_device`]).
fn wgpu_adapter() -> bool {
    on_device(
        esvo::wgpu_trace::list_adapters()
            .into_iter()
            .find(|a| a.usable)
            .ok_or("wgpu found no usable adapter"),
    )
    .is_some()
}

#[test]
fn render_backend_wgpu_equals_vulkan_and_cpu_images() {
    if !wgpu_adapter() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let fixture = common::root().join("fixtures/sphere-10.esvo");
    let fx = fixture.to_str().unwrap();
    let run = |backend: &str, png: &str, exr: &str| {
        let out = esvo(&[
            "render",
            fx,
            "-o",
            png,
            "--aux",
            exr,
            "--res",
            "200x150",
            "--backend",
            backend,
            "--json",
        ]);
        assert!(
            out.status.success(),
            "{backend}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let j = run("wgpu", &p("w.png"), &p("w.exr"));
    assert_eq!(j["backend"], "wgpu");
    assert!(j["device"].as_str().is_some_and(|s| !s.is_empty()));
    assert!(j["wall_mrays_per_s"].as_f64().is_some_and(|m| m > 0.0));
    assert_eq!(j["kernel_seconds"].is_null(), j["mrays_per_s"].is_null());
    assert!(j["hits"].as_u64().is_some_and(|h| h > 0));
    run("cpu", &p("c.png"), &p("c.exr"));
    // The same hits as the CPU: the aux EXRs agree on every pixel.
    let a = esvo::compare::diff_aux(
        std::path::Path::new(&p("w.exr")),
        std::path::Path::new(&p("c.exr")),
        None,
    )
    .unwrap();
    assert_eq!(a.hit_mismatch, 0.0, "wgpu vs cpu aux");
    let bad = esvo(&[
        "render",
        fx,
        "-o",
        &p("x.png"),
        "--backend",
        "wgpu",
        "--device",
        "no-such-adapter",
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no-such-adapter"));
}

/// `esvo render --backend wgpu` and `vulkan` read back only the image without `--aux`: the
/// PNG has the bytes of the render that read back the hits (and, for the modes the host shaded
/// before, of the CPU render), the report's hits and iterations are the same, and
/// `readback_bytes` is 12 bytes a pixel and 24 of counters (plus 32 a pixel with `--aux`).
#[test]
fn render_reads_back_only_the_image_without_aux() {
    if !wgpu_adapter() {
        return;
    }
    // A missing Vulkan device skips the vulkan half only outside CI (on_device).
    let vulkan = on_device(esvo::gpu_trace::list_devices().and_then(|d| {
        d.into_iter()
            .next()
            .ok_or_else(|| esvo::gpu_trace::GpuError("no Vulkan device".into()))
    }))
    .is_some();
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let fixture = common::root().join("fixtures/sphere-10.esvo");
    let fx = fixture.to_str().unwrap();
    let run = |backend: &str, shade: &str, png: &str, exr: Option<&str>| {
        let mut args = vec![
            "render",
            fx,
            "-o",
            png,
            "--res",
            "200x150",
            "--backend",
            backend,
            "--shade",
            shade,
            "--json",
        ];
        if let Some(exr) = exr {
            args.extend(["--aux", exr]);
        }
        let out = esvo(&args);
        assert!(
            out.status.success(),
            "{backend} {shade}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let j = serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap();
        (std::fs::read(png).unwrap(), j)
    };
    let px = 200 * 150;
    for shade in ["color", "normal", "depth", "iterations", "level"] {
        let (cpu_png, cpu) = run("cpu", shade, &p(&format!("c-{shade}.png")), None);
        let mut backends = vec!["wgpu"];
        if vulkan {
            backends.push("vulkan");
        }
        for backend in backends {
            let (image, ji) = run(backend, shade, &p(&format!("{backend}-{shade}.png")), None);
            let exr = p(&format!("{backend}-{shade}.exr"));
            let (full, jf) = run(
                backend,
                shade,
                &p(&format!("{backend}-{shade}-aux.png")),
                Some(&exr),
            );
            assert!(image == full, "{backend} {shade}: the PNGs differ");
            assert_eq!(ji["readback_bytes"], px * 12 + 24, "{backend}");
            assert_eq!(jf["readback_bytes"], px * (12 + 32) + 24, "{backend}");
            for k in ["hits", "iterations", "capped", "beam_rays", "rays"] {
                assert_eq!(ji[k], jf[k], "{backend} {shade}: {k}");
            }
            // (The CPU's iterations count its beam pass's too.)
            for k in ["hits", "capped", "beam_rays", "rays"] {
                assert_eq!(ji[k], cpu[k], "{backend} {shade}: {k} against the CPU");
            }
            if matches!(shade, "depth" | "iterations" | "level") {
                assert!(
                    image == cpu_png,
                    "{backend} {shade}: the PNG differs from the CPU's"
                );
            }
        }
    }
}

/// Rays made on the device (f64, `shaders/raygen.wgsl`) against rays made on the host and
/// uploaded: the same hits and colours bit for bit, on both GPU back ends; on lavapipe (which
/// has f64) the device makes them.
#[test]
fn rays_made_on_the_device_equal_the_host_rays() {
    let (name, o) = shape_octrees().swap_remove(2);
    let Some(mut dev) = common::wgpu(&o) else {
        return;
    };
    let host_opts = WgpuOptions {
        host_rays: true,
        ..Default::default()
    };
    let mut host = WgpuTracer::with_options(&o, None, host_opts).unwrap();
    assert!(!host.device_rays());
    if dev.adapter().float64 {
        assert!(
            dev.device_rays(),
            "{name}: an adapter with f64 generates the rays"
        );
    }
    let mut vk = common::vulkan(&o);
    let mut vk_host = vk
        .as_ref()
        .map(|_| esvo::gpu_trace::VulkanTracer::with_host_rays(&o, None).unwrap());
    for cam in cameras(&o.transform) {
        for beam in [false, true] {
            let ro = RenderOptions {
                width: 203,
                height: 101,
                ..opts(cam, beam, true, 1.0)
            };
            let a = dev.render(&ro, Shade::Color).unwrap();
            let b = host.render(&ro, Shade::Color).unwrap();
            assert_eq!(a.device_rays, dev.device_rays());
            assert_eq!(
                differing_hits(&a.frame, &b.frame).0,
                0,
                "{name}: wgpu device vs host rays"
            );
            assert!(a.rgb == b.rgb, "{name}: colours");
            let cpu = common::trace_frame(&o, &ro);
            assert_eq!(
                differing_hits(&a.frame, &cpu).0,
                0,
                "{name}: wgpu device rays vs CPU"
            );
            if let (Some(v), Some(vh)) = (vk.as_mut(), vk_host.as_mut()) {
                let c = v.render(&ro, Shade::Color).unwrap();
                let d = vh.render(&ro, Shade::Color).unwrap();
                assert!(c.device_rays && !d.device_rays || !v.device_rays());
                assert_eq!(
                    differing_hits(&c.frame, &d.frame).0,
                    0,
                    "{name}: Vulkan device vs host rays"
                );
                assert_eq!(
                    differing_hits(&c.frame, &cpu).0,
                    0,
                    "{name}: Vulkan device rays vs CPU"
                );
            }
        }
    }
}
