//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use glam::DVec3;

/// The repository's root (fixtures/, target/).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `../shared/scenes`, or `None` (with a note) outside CI when it is absent; under CI=true a
/// missing folder fails the test.
pub fn scenes() -> Option<PathBuf> {
    let p = root().join("../shared/scenes");
    if p.is_dir() {
        return Some(p);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{} is missing under CI=true",
        p.display()
    );
    eprintln!(
        "note: {} not found; skipping the shared-scene part",
        p.display()
    );
    None
}

/// Run the `esvo` binary.
pub fn esvo(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
        .args(args)
        .output()
        .unwrap()
}

/// One Xvfb at a time (`xvfb-run -a` picks a display by racing for it).
static DISPLAY: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Run `esvo ARGS` under `xvfb-run`, or `None` (with a note) where it is missing outside CI.
pub fn esvo_in_window(args: &[&str]) -> Option<std::process::Output> {
    let mut all = vec![env!("CARGO_BIN_EXE_esvo")];
    all.extend_from_slice(args);
    in_xvfb(&all)
}

/// Run the program `cmd[0]` with the arguments `cmd[1..]` under `xvfb-run` (one X server at a
/// time), or `None` (with a note) where `xvfb-run` is missing outside CI.
pub fn in_xvfb(cmd: &[&str]) -> Option<std::process::Output> {
    let _one = DISPLAY.lock().unwrap_or_else(|e| e.into_inner());
    if !tool_found("xvfb-run", "xvfb") {
        return None;
    }
    Some(
        std::process::Command::new("xvfb-run")
            .args(["-a", "-s", "-screen 0 1280x1024x24"])
            .args(cmd)
            .output()
            .unwrap(),
    )
}

/// Whether the command-line tool `name` runs (`name --help`); missing under CI=true is an
/// error (`.ci/run` installs the apt package `package`), outside CI a note.
pub fn tool_found(name: &str, package: &str) -> bool {
    let found = std::process::Command::new(name)
        .arg("--help")
        .output()
        .is_ok();
    if !found {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "{name} is missing under CI=true (.ci/run installs {package})"
        );
        eprintln!("note: {name} not found; skipping the window test");
    }
    found
}

#[path = "../../src/test_rng.rs"]
mod test_rng;
#[allow(unused_imports)]
pub use test_rng::Rng;

/// A camera at `eye` looking at `look_at`, +y up, `fov` degrees vertically.
pub fn cam(eye: DVec3, look_at: DVec3, fov: f64) -> esvo::render::Camera {
    esvo::render::Camera {
        eye: eye.to_array(),
        look_at: look_at.to_array(),
        up: [0.0, 1.0, 0.0],
        fov,
    }
}

/// Vertices and triangles.
pub type Shape = (Vec<DVec3>, Vec<[usize; 3]>);

/// A closed icosphere (shared vertices) of `subdiv` subdivisions.
pub fn icosphere(subdiv: u32, centre: DVec3, radius: f64) -> Shape {
    let t = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<DVec3> = [
        (-1.0, t, 0.0),
        (1.0, t, 0.0),
        (-1.0, -t, 0.0),
        (1.0, -t, 0.0),
        (0.0, -1.0, t),
        (0.0, 1.0, t),
        (0.0, -1.0, -t),
        (0.0, 1.0, -t),
        (t, 0.0, -1.0),
        (t, 0.0, 1.0),
        (-t, 0.0, -1.0),
        (-t, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| DVec3::new(x, y, z).normalize())
    .collect();
    let mut f: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdiv {
        let mut mid: HashMap<(usize, usize), usize> = HashMap::new();
        let mut m = |a: usize, b: usize, v: &mut Vec<DVec3>| {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push(((v[a] + v[b]) * 0.5).normalize());
                v.len() - 1
            })
        };
        let mut g = Vec::new();
        for [a, b, c] in f {
            let (ab, bc, ca) = (m(a, b, &mut v), m(b, c, &mut v), m(c, a, &mut v));
            g.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        f = g;
    }
    (v.iter().map(|p| centre + *p * radius).collect(), f)
}

/// A closed box, two triangles per face.
pub fn cuboid(lo: DVec3, hi: DVec3) -> Shape {
    let v = (0..8)
        .map(|i| {
            DVec3::new(
                if i & 1 != 0 { hi.x } else { lo.x },
                if i & 2 != 0 { hi.y } else { lo.y },
                if i & 4 != 0 { hi.z } else { lo.z },
            )
        })
        .collect();
    let quads = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let f = quads
        .iter()
        .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
        .collect();
    (v, f)
}

/// Whether each pixel hit.
pub fn hit_mask<T>(hits: &[Option<T>]) -> Vec<bool> {
    hits.iter().map(Option::is_some).collect()
}

/// Holes: pixels where the triangles hit the pixel and its 8 neighbours but the voxels miss (a
/// pixel at a silhouette is not one). `tri` and `vox` say per pixel, in rows of `w`, whether
/// each hits.
pub fn holes(tri: &[bool], vox: &[bool], w: u32, h: u32) -> usize {
    let (w, h) = (w as i32, h as i32);
    let at = |x: i32, y: i32| tri[(y * w + x) as usize];
    let mut n = 0;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let inner = (-1..=1).all(|dy| (-1..=1).all(|dx| at(x + dx, y + dy)));
            if inner && !vox[(y * w + x) as usize] {
                n += 1;
            }
        }
    }
    n
}

/// Every voxel's (level, xyz) → its parent's descriptor address and its child slot.
pub fn voxel_slots(o: &esvo::octree::Octree) -> HashMap<(u32, [u32; 3]), (u32, u32)> {
    let mut out = HashMap::new();
    let mut stack = vec![(o.root.unwrap(), 0u32, [0u32; 3])];
    while let Some((addr, level, xyz)) = stack.pop() {
        let d = o.descriptor(addr);
        let g = o.child_group(addr);
        let mut rank = 0;
        for c in 0..8u32 {
            if d.valid_mask() >> c & 1 == 0 {
                continue;
            }
            let cx = [0, 1, 2].map(|i| 2 * xyz[i] + (c >> i & 1));
            out.insert((level + 1, cx), (addr, c));
            if d.nonleaf_mask() >> c & 1 != 0 {
                stack.push((g + 2 * rank, level + 1, cx));
                rank += 1;
            }
        }
    }
    out
}

/// [`voxel_slots`] of the leaves only.
pub fn leaf_slots(o: &esvo::octree::Octree) -> HashMap<(u32, [u32; 3]), (u32, u32)> {
    let mut out = voxel_slots(o);
    out.retain(|_, &mut (addr, c)| o.descriptor(addr).nonleaf_mask() >> c & 1 == 0);
    out
}

/// The Vulkan ray caster with `o` uploaded, or `None` (with a note) when this machine has no
/// Vulkan device; under CI=true that fails the test (CI installs lavapipe).
pub fn vulkan(o: &esvo::octree::Octree) -> Option<esvo::gpu_trace::VulkanTracer> {
    on_device(esvo::gpu_trace::VulkanTracer::new(o, None))
}

/// What needed a Vulkan device, or `None` (with a note) when this machine has none; under
/// CI=true that fails the test (CI installs lavapipe).
pub fn on_device<T>(made: Result<T, impl std::fmt::Display>) -> Option<T> {
    match made {
        Ok(t) => Some(t),
        Err(e) => {
            assert!(
                std::env::var("CI").as_deref() != Ok("true"),
                "no usable Vulkan device under CI=true: {e}"
            );
            eprintln!("note: skipping the Vulkan cross-check: {e}");
            None
        }
    }
}

/// Render `ro` with the Vulkan ray caster and compare it with the CPU frame `cpu` of the same
/// options: the same voxel on at least 99.99% of pixels, t within 1e-5 relative, and the
/// device-shaded colour image within FLIP mean 0.002 of the CPU's.
pub fn assert_gpu_matches(
    name: &str,
    gpu: &mut esvo::gpu_trace::VulkanTracer,
    o: &esvo::octree::Octree,
    ro: &esvo::render::RenderOptions,
    cpu: &esvo::render::Frame,
) {
    use esvo::render::{self, Shade};
    let g = gpu.render(ro, Shade::Color).unwrap();
    let d = esvo::compare::diff_frames(&g.frame, cpu);
    let cpu_rgb = render::to_srgb8(&render::shade(o, cpu, ro, Shade::Color));
    let gpu_rgb = render::to_srgb8(g.rgb.as_ref().expect("device colours"));
    let flip = esvo::compare::diff_rgb8(ro.width, ro.height, &gpu_rgb, &cpu_rgb);
    let report = format!(
        "{name} (beam {}, contours {}): Vulkan vs CPU: same voxel {:.6}, hit mismatch {:.6}, t rel max {:.2e}, FLIP mean {:.5}, differing pixels {:?}",
        ro.beam, ro.contours, d.same_voxel, d.hit_mismatch, d.t_rel_max, flip.flip_mean, d.differing
    );
    eprintln!("{report}");
    assert!(d.same_voxel >= 0.9999, "{report}");
    assert!(d.t_rel_max <= 1e-5, "{report}");
    assert!(flip.flip_mean <= 0.002, "{report}");
}

/// The render options the precision, stress and conformance tests share: CPU packets with the
/// beam pass and contours, traced to the leaves (LOD 0), one ray per pixel.
pub fn leaf_options(
    camera: esvo::render::Camera,
    width: u32,
    height: u32,
) -> esvo::render::RenderOptions {
    esvo::render::RenderOptions {
        width,
        height,
        camera,
        backend: esvo::render::Backend::Cpu,
        beam: true,
        contours: true,
        lod: 0.0,
    }
}

/// The frame of `ro` traced through `render::Tracer` (the library's one way to render), with
/// `ro`'s back end, beam, contours and LOD, one sample per pixel.
pub fn trace_frame(
    o: &esvo::octree::Octree,
    ro: &esvo::render::RenderOptions,
) -> esvo::render::Frame {
    use esvo::render::{Tracer, TracerOptions};
    let opts = TracerOptions {
        backend: ro.backend,
        beam: ro.beam,
        contours: ro.contours,
        lod: ro.lod,
        supersample: 1,
        ..TracerOptions::default()
    };
    let mut t = Tracer::new(o, opts).expect("a CPU tracer");
    let traced = t
        .trace(o, &ro.camera, ro.width, ro.height)
        .expect("the frame's options are valid");
    assert_eq!(
        (traced.options.width, traced.options.height),
        (ro.width, ro.height)
    );
    traced.frame
}

/// The keys `esvo diff --json` always prints (docs/CLI.md), whatever it compares.
pub const DIFF_KEYS: &[&str] = &[
    "pass",
    "failures",
    "flip_mean",
    "flip_p99",
    "psnr",
    "hit_mismatch",
    "depth_error_p50",
    "depth_error_p99",
    "same_voxel",
];

/// The wgpu ray caster with `o` uploaded, or `None` (with a note) when wgpu finds no usable
/// adapter; under CI=true that fails the test (CI installs lavapipe).
pub fn wgpu(o: &esvo::octree::Octree) -> Option<esvo::wgpu_trace::WgpuTracer> {
    on_device(esvo::wgpu_trace::WgpuTracer::new(o, None))
}

/// A hit record's bits (t, pos, node, child, level, iterations), for bit-for-bit comparisons.
pub fn hit_bits(h: &Option<esvo::cpu_trace::Hit>) -> Option<[u32; 8]> {
    h.map(|h| {
        [
            h.t.to_bits(),
            h.pos.x.to_bits(),
            h.pos.y.to_bits(),
            h.pos.z.to_bits(),
            h.node,
            h.child,
            h.level,
            h.iterations,
        ]
    })
}

/// The pixels where two frames' hits differ in any bit (at most 5 listed), and how many.
pub fn differing_hits(a: &esvo::render::Frame, b: &esvo::render::Frame) -> (usize, Vec<String>) {
    assert_eq!((a.width, a.height), (b.width, b.height));
    let mut n = 0;
    let mut shown = Vec::new();
    for (i, (x, y)) in a.hits.iter().zip(&b.hits).enumerate() {
        if hit_bits(x) != hit_bits(y) {
            n += 1;
            if shown.len() < 5 {
                shown.push(format!(
                    "({}, {}): {x:?} vs {y:?}",
                    i as u32 % a.width,
                    i as u32 / a.width
                ));
            }
        }
    }
    (n, shown)
}

/// Render `ro` with the wgpu ray caster and require its hits to equal the CPU frame `cpu` (and
/// the Vulkan ray caster's, where `vk` is given) bit for bit, and its device-shaded colours to
/// equal the Vulkan ray caster's bit for bit (else to be within FLIP mean 0.002 of the CPU's).
pub fn assert_wgpu_bit_exact(
    name: &str,
    gpu: &mut esvo::wgpu_trace::WgpuTracer,
    vk: Option<&mut esvo::gpu_trace::VulkanTracer>,
    o: &esvo::octree::Octree,
    ro: &esvo::render::RenderOptions,
    cpu: &esvo::render::Frame,
) {
    use esvo::render::{self, Shade};
    let g = gpu.render(ro, Shade::Color).unwrap();
    let (n, shown) = differing_hits(&g.frame, cpu);
    assert!(
        n == 0,
        "{name} (beam {}, contours {}, lod {}): wgpu vs CPU: {n} pixels differ: {shown:?}",
        ro.beam,
        ro.contours,
        ro.lod
    );
    assert_eq!(g.frame.capped, cpu.capped, "{name}: capped rays");
    let g_rgb = g.rgb.as_ref().expect("device colours");
    let with_vk = vk.is_some();
    if let Some(vk) = vk {
        let v = vk.render(ro, Shade::Color).unwrap();
        let (n, shown) = differing_hits(&g.frame, &v.frame);
        assert!(
            n == 0,
            "{name}: wgpu vs Vulkan: {n} pixels differ: {shown:?}"
        );
        let same = g_rgb
            .iter()
            .zip(v.rgb.as_ref().unwrap())
            .all(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits));
        assert!(same, "{name}: wgpu and Vulkan shaded colours differ");
    }
    let cpu_rgb = render::to_srgb8(&render::shade(o, cpu, ro, Shade::Color));
    let flip = esvo::compare::diff_rgb8(ro.width, ro.height, &render::to_srgb8(g_rgb), &cpu_rgb);
    assert!(
        flip.flip_mean <= 0.002,
        "{name}: wgpu colours vs CPU: FLIP {}",
        flip.flip_mean
    );
    eprintln!(
        "{name} (beam {}, contours {}, lod {}): wgpu == CPU{} bit for bit on {} pixels",
        ro.beam,
        ro.contours,
        ro.lod,
        if with_vk { " == Vulkan" } else { "" },
        cpu.hits.len()
    );
}

/// Whether two frames have the same hits: t, position, child, level and iterations (not the
/// descriptor addresses, which depend on where a streamer placed the blocks).
pub fn same_frames(a: &esvo::render::Frame, b: &esvo::render::Frame) -> bool {
    a.hits.len() == b.hits.len()
        && a.hits.iter().zip(&b.hits).all(|(x, y)| match (x, y) {
            (None, None) => true,
            (Some(x), Some(y)) => {
                (x.t, x.pos, x.child, x.level, x.iterations)
                    == (y.t, y.pos, y.child, y.level, y.iterations)
            }
            _ => false,
        })
}

/// The streaming tests' scene: a sphere of `radius` about the centre of the unit cube, 11 levels
/// with contours and `attributes`, placed in the cube of side 2 about the origin.
pub fn stream_sphere(
    radius: f64,
    attributes: esvo::octree::AttributeKind,
) -> (esvo::octree::VoxelTree, esvo::octree::transform::Transform) {
    let tree = esvo::shapes::generate(
        &esvo::shapes::Sphere {
            center: DVec3::splat(0.5),
            radius,
        },
        esvo::shapes::ShapeOptions {
            levels: 11,
            attributes,
            contours: true,
            stop_level: Some(11),
        },
    );
    let t = esvo::octree::transform::Transform {
        min: [-1.0, -1.0, -1.0],
        size: 2.0,
    };
    (tree, t)
}

/// The `.esvo` bytes of [`stream_sphere`], written with 16 KiB slices so that it has many.
pub fn stream_sphere_bytes(radius: f64, attributes: esvo::octree::AttributeKind) -> Vec<u8> {
    let (tree, t) = stream_sphere(radius, attributes);
    esvo::octree::file::encode_with_slice_bytes(&tree, t, 16 << 10).unwrap()
}

/// [`stream_sphere_bytes`] of radius 0.4 with DXT attributes, written to `dir/sphere.esvo`.
pub fn stream_sphere_file(dir: &std::path::Path) -> PathBuf {
    let path = dir.join("sphere.esvo");
    std::fs::write(
        &path,
        stream_sphere_bytes(0.4, esvo::octree::AttributeKind::Dxt),
    )
    .unwrap();
    path
}

/// The device tests' render options: 160 x 120, CPU packets (the reference), `beam`, `contours`
/// and `lod` as given.
pub fn gpu_options(
    camera: esvo::render::Camera,
    beam: bool,
    contours: bool,
    lod: f32,
) -> esvo::render::RenderOptions {
    esvo::render::RenderOptions {
        width: 160,
        height: 120,
        camera,
        backend: esvo::render::Backend::Cpu,
        beam,
        contours,
        lod,
    }
}

/// The device tests' cameras: framing `t`, inside the volume looking out, and an axis-aligned
/// view.
pub fn gpu_cameras(t: &esvo::octree::transform::Transform) -> Vec<esvo::render::Camera> {
    use esvo::render::Camera;
    vec![
        Camera::framing(t),
        // Inside the volume, looking out.
        Camera {
            eye: [0.1, 0.2, 0.3],
            look_at: [1.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 90.0,
        },
        // Axis-aligned view: many zero direction components along the centre row and column.
        Camera {
            eye: [0.0, 0.0, 9.0],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 30.0,
        },
    ]
}

/// The device tests' generated octrees: a sphere of 9 levels with contours (DXT, no attributes,
/// DXT of one colour) and a box of 7 levels (raw, raw of one colour), named.
pub fn gpu_octrees() -> Vec<(&'static str, esvo::octree::Octree)> {
    use esvo::octree::{layout, AttributeKind};
    use esvo::shapes::{self, ShapeOptions, SolidBox, Sphere};
    let t = esvo::octree::transform::Transform {
        min: [-2.0, -2.0, -2.0],
        size: 4.0,
    };
    let sphere = |attributes| {
        shapes::generate(
            &Sphere {
                center: DVec3::splat(0.5),
                radius: 0.35,
            },
            ShapeOptions {
                levels: 9,
                attributes,
                contours: true,
                stop_level: Some(9),
            },
        )
    };
    let solid = shapes::generate(
        &SolidBox {
            min: DVec3::splat(0.2),
            max: DVec3::new(0.7, 0.5, 0.8),
        },
        ShapeOptions::new(7),
    );
    // One colour for every voxel: the attachments hold normals only.
    let mut sphere_uniform = sphere(AttributeKind::Dxt);
    sphere_uniform.make_uniform([200, 120, 40, 255]);
    let mut solid_uniform = solid.clone();
    solid_uniform.make_uniform([30, 160, 220, 255]);
    vec![
        ("sphere-dxt-uniform", layout(&sphere_uniform, t).unwrap()),
        ("box-raw-uniform", layout(&solid_uniform, t).unwrap()),
        (
            "sphere-dxt",
            layout(&sphere(AttributeKind::Dxt), t).unwrap(),
        ),
        (
            "sphere-none",
            layout(&sphere(AttributeKind::None), t).unwrap(),
        ),
        ("box-raw", layout(&solid, t).unwrap()),
    ]
}

/// Every shading mode of `ro` on a device through `render` (a tracer's `render_with`): the
/// image read back alone has the bits of the image read back with the hits; the device's
/// counters are the counters decoded from its hits; the colours are the host's shading of the
/// device's hits, bit for bit; and the bytes read back are the formula's (12 per pixel, 24 of
/// counters, 32 per pixel of hits).
pub fn assert_image_readback_agrees(
    name: &str,
    o: &esvo::octree::Octree,
    ro: &esvo::render::RenderOptions,
    mut render: impl FnMut(
        &esvo::render::RenderOptions,
        esvo::render::Shade,
        esvo::gpu_trace::Readback,
    ) -> esvo::gpu_trace::GpuFrame,
) {
    use esvo::gpu_trace::Readback;
    use esvo::render::{self, Shade};
    let px = ro.width as u64 * ro.height as u64;
    for shade in [
        Shade::Color,
        Shade::Normal,
        Shade::Depth,
        Shade::Iterations,
        Shade::Level,
    ] {
        let full = render(ro, shade, Readback::Hits);
        let image = render(ro, shade, Readback::Image);
        let bits = |g: &esvo::gpu_trace::GpuFrame| -> Vec<[u32; 3]> {
            let rgb = g.rgb.as_ref().expect("device colours");
            assert_eq!(
                rgb.len() as u64,
                px,
                "{name} {shade:?}: one colour per pixel"
            );
            rgb.iter().map(|c| c.map(f32::to_bits)).collect()
        };
        assert!(
            bits(&full) == bits(&image),
            "{name} {shade:?}: the image read back alone differs from the full read-back's"
        );
        assert!(image.frame.hits.is_empty(), "{name}: hits read back");
        assert_eq!(full.frame.hits.len() as u64, px);
        let hits = full.frame.hits.iter().filter(|h| h.is_some()).count() as u64;
        for g in [&full, &image] {
            assert_eq!(g.counts.hits, hits, "{name} {shade:?}: device hit count");
            assert_eq!(
                g.counts.iterations, full.frame.counters.iterations,
                "{name} {shade:?}: device iteration sum"
            );
            assert_eq!(g.counts.capped, full.frame.capped, "{name}: capped");
            assert_eq!(g.frame.capped, full.frame.capped, "{name}: frame capped");
            let (a, b) = (g.frame.counters, full.frame.counters);
            assert_eq!(
                (a.rays, a.iterations, a.beam_rays),
                (b.rays, b.iterations, b.beam_rays),
                "{name} {shade:?}: frame counters"
            );
        }
        assert_eq!(image.readback_bytes, px * 12 + 24, "{name}: image bytes");
        assert_eq!(
            full.readback_bytes,
            px * (12 + 32) + 24,
            "{name}: full bytes"
        );
        let host = render::shade(o, &full.frame, ro, shade);
        let host_bits: Vec<[u32; 3]> = host.iter().map(|c| c.map(f32::to_bits)).collect();
        if matches!(shade, Shade::Depth | Shade::Iterations | Shade::Level) {
            let n = bits(&image)
                .iter()
                .zip(&host_bits)
                .filter(|(a, b)| a != b)
                .count();
            assert!(
                n == 0,
                "{name} {shade:?}: {n} device colours differ from the host's shading"
            );
        }
    }
}
