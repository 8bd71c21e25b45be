//! The library's tracer interface: `render::Tracer` gives what the frame loop, the shading and
//! the blur give on the CPU, the same voxels on Vulkan, and `stream::path` renders a streamed
//! camera path on every back end alike.

mod common;

use esvo::compare::{diff_frames, diff_png, diff_rgb8};
use esvo::octree::layout;
use esvo::render::{self, Backend, Camera, Shade, Tracer, TracerOptions};
use esvo::shapes::{Builtin, ShapeOptions};
use esvo::stream::path::{render_path, Event, PathOptions, PathOutput, StreamedRenderer};

fn sphere() -> esvo::octree::Octree {
    layout(
        &Builtin::Sphere.generate(ShapeOptions::new(8)),
        Default::default(),
    )
    .unwrap()
}

fn camera() -> Camera {
    Camera {
        eye: [2.6, 1.9, 2.8],
        look_at: [1.5, 1.5, 1.5],
        up: [0.0, 1.0, 0.0],
        fov: 50.0,
    }
}

#[test]
fn the_cpu_tracer_is_the_frame_loop_the_shading_and_the_blur() {
    let o = sphere();
    for backend in [Backend::Cpu, Backend::CpuScalar] {
        for (ss, blur, shade) in [(1, false, Shade::Color), (2, true, Shade::Normal)] {
            let opts = TracerOptions {
                backend,
                blur,
                shade,
                supersample: ss,
                lod: 0.5,
                ..Default::default()
            };
            let mut t = Tracer::new(&o, opts.clone()).unwrap();
            assert!(t.device().is_none());
            let r = t.render(&o, &camera(), 40, 30).unwrap();
            assert_eq!(r.size(), (40, 30));
            let ro = opts.frame(&camera(), 40, 30).unwrap();
            assert_eq!(
                (ro.width, ro.height, ro.lod),
                (40 * ss, 30 * ss, 0.5 * ss as f32)
            );
            let f = render::render(&o, &ro);
            let d = diff_frames(&r.frame, &f);
            assert_eq!(d.same_voxel, 1.0, "{backend:?}");
            assert_eq!(d.hit_mismatch, 0.0);
            let mut rgb = render::shade(&o, &f, &ro, shade);
            if blur {
                rgb = render::blur(&f, &rgb);
            }
            assert_eq!(r.rgb, rgb);
            assert_eq!(r.image().len(), 40 * 30);
            assert!(r.hits() > 0);
            let rep = r.report(3, None);
            assert_eq!(rep.backend, backend.name());
            assert_eq!((rep.width, rep.height, rep.supersample), (40, 30, ss));
            assert_eq!(rep.rays, (40 * 30 * ss * ss) as u64);
            assert_eq!(rep.threads, Some(3));
        }
    }
}

#[test]
fn options_are_checked_and_a_tracer_keeps_its_back_end() {
    let o = sphere();
    let bad = TracerOptions {
        lod: -1.0,
        ..Default::default()
    };
    assert!(Tracer::new(&o, bad).err().unwrap().0.contains("--lod"));
    let mut t = Tracer::new(&o, TracerOptions::default()).unwrap();
    let ss9 = TracerOptions {
        supersample: 9,
        ..Default::default()
    };
    t.set_options(ss9).unwrap();
    assert!(t
        .render(&o, &camera(), 8, 8)
        .err()
        .unwrap()
        .0
        .contains("--supersample 9"));
    let scalar = TracerOptions {
        backend: Backend::CpuScalar,
        ..Default::default()
    };
    assert!(t.set_options(scalar).is_err());
    let no_beam = TracerOptions {
        beam: false,
        ..Default::default()
    };
    t.set_options(no_beam).unwrap();
    let f = t.trace(&o, &camera(), 16, 16).unwrap();
    assert_eq!(f.frame.counters.beam_rays, 0);
    assert!(f.device_rgb.is_none());
}

#[test]
fn the_vulkan_tracer_hits_the_cpu_voxels() {
    let o = sphere();
    let opts = TracerOptions {
        backend: Backend::Vulkan,
        ..Default::default()
    };
    let Some(mut gpu) = common::on_device(Tracer::new(&o, opts)) else {
        return;
    };
    assert!(gpu.device().is_some());
    let mut cpu = Tracer::new(&o, TracerOptions::default()).unwrap();
    let (w, h) = (96, 64);
    let g = gpu.render(&o, &camera(), w, h).unwrap();
    let c = cpu.render(&o, &camera(), w, h).unwrap();
    let d = diff_frames(&g.frame, &c.frame);
    assert!(d.same_voxel >= 0.9999, "same voxel {}", d.same_voxel);
    let flip = diff_rgb8(
        w,
        h,
        &render::to_srgb8(&g.image()),
        &render::to_srgb8(&c.image()),
    );
    assert!(flip.flip_mean <= 0.002, "FLIP mean {}", flip.flip_mean);
    let rep = g.report(1, gpu.device());
    assert_eq!(rep.backend, "vulkan");
    assert!(rep.device.is_some() && rep.threads.is_none());
}

#[test]
fn a_streamed_path_renders_alike_on_every_back_end() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sphere.esvo");
    let tree = Builtin::Sphere.generate(ShapeOptions::new(8));
    let bytes =
        esvo::octree::file::encode_with_slice_bytes(&tree, Default::default(), 8 << 10).unwrap();
    esvo::io::write_atomic(&file, &bytes).unwrap();
    let cameras: Vec<Camera> = (0..3)
        .map(|i| Camera {
            eye: [2.6 - 0.3 * i as f64, 1.9, 2.8],
            ..camera()
        })
        .collect();
    let mut frames = Vec::new();
    for backend in [Backend::Cpu, Backend::CpuScalar, Backend::Vulkan] {
        let opts = PathOptions {
            budget_bytes: 2 << 20,
            tracer: TracerOptions {
                backend,
                ..Default::default()
            },
            ..PathOptions::new(64, 48)
        };
        let opened = StreamedRenderer::open(&file, opts);
        let mut r = match backend {
            Backend::Vulkan => match common::on_device(opened) {
                Some(r) => r,
                None => continue,
            },
            _ => opened.unwrap(),
        };
        let out = PathOutput::numbered(dir.path().join(format!("{}-%d.png", backend.name())), None)
            .unwrap();
        let mut seen = 0;
        let report = render_path(&mut r, &cameras, &out, &mut |e| {
            if let Event::Frame(f) = e {
                assert_eq!(f.frame, seen);
                seen += 1;
            }
        })
        .unwrap();
        assert_eq!((seen, report.frames), (3, 3));
        assert!(report.slices_loaded > 0);
        assert!(report.resident_bytes <= 2 << 20);
        assert_eq!(report.device.is_some(), backend == Backend::Vulkan);
        let per_frame = report.per_frame.unwrap();
        assert!(per_frame.iter().all(|f| f.hits > 0));
        frames.push(per_frame);
    }
    // Every back end's frames against the packet traversal's.
    for other in &frames[1..] {
        for (a, b) in other.iter().zip(&frames[0]) {
            let d = diff_png(&a.output, &b.output).unwrap();
            assert!(
                d.flip_mean <= 0.002,
                "{} against {}: FLIP mean {}",
                a.output.display(),
                b.output.display(),
                d.flip_mean
            );
        }
    }
    assert!(PathOutput::numbered("frames.png".into(), None).is_err());
}

#[test]
fn sides_of_4_mod_8_render_on_the_packet_backend() {
    // A tile's last 4x4 block lies wholly outside such an image; its beam corners do not exist
    // (this indexed past the beam's corner grid).
    let o = sphere();
    for (w, h) in [(80, 60), (60, 80), (100, 44), (4, 4)] {
        let mut t = Tracer::new(&o, TracerOptions::default()).unwrap();
        let r = t.render(&o, &camera(), w, h).unwrap();
        let scalar = render::render(
            &o,
            &render::RenderOptions {
                backend: Backend::CpuScalar,
                ..r.options
            },
        );
        let d = diff_frames(&r.frame, &scalar);
        assert_eq!(d.same_voxel, 1.0, "{w}x{h}");
        assert_eq!(d.hit_mismatch, 0.0, "{w}x{h}");
    }
}
