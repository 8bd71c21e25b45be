//! The `esvo` command: argument parsing, progress and output over the library.
//! Exit codes: 0 success, 1 a check failed, 2 error (bad input, bad usage, I/O).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use esvo::octree::{self, file, stats, AttributeKind};
use esvo::shapes;

#[derive(Parser)]
#[command(
    name = "esvo",
    version,
    about = "Efficient sparse voxel octrees: make, store and inspect"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Build an octree from a triangle mesh (.gltf, .glb, .obj, .ply).
    Build {
        input: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Deepest voxel level (1..=23).
        #[arg(long)]
        levels: u32,
        /// Attach contours (the default).
        #[arg(long, overrides_with = "no_contours")]
        contours: bool,
        /// Cubes only: no contours, geometry refines to --levels everywhere.
        #[arg(long)]
        no_contours: bool,
        /// Geometry tolerance with contours: the voxel diagonal at this level.
        #[arg(long, default_value_t = 15)]
        contour_error: u32,
        /// Largest colour error per channel, in 8-bit steps.
        #[arg(long, default_value_t = 16.0)]
        color_error: f32,
        /// Largest normal error (length of the difference of unit normals).
        #[arg(long, default_value_t = 0.15)]
        normal_error: f32,
        #[arg(long, value_enum, default_value_t = Attributes::Dxt)]
        attributes: Attributes,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// A missing texture or material file is an error instead of a warning.
        #[arg(long)]
        strict: bool,
        #[arg(long)]
        json: bool,
    },
    /// Ray cast an .esvo octree into a PNG (and optionally an EXR of hit data).
    Render {
        file: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Image size, WIDTHxHEIGHT.
        #[arg(long, default_value = "1024x768")]
        res: String,
        /// Eye position in world coordinates, x,y,z.
        #[arg(long, requires = "look_at", allow_hyphen_values = true)]
        eye: Option<String>,
        #[arg(long, requires = "eye", allow_hyphen_values = true)]
        look_at: Option<String>,
        #[arg(long, default_value = "0,1,0", allow_hyphen_values = true)]
        up: String,
        /// Vertical field of view in degrees.
        #[arg(long, default_value_t = 60.0)]
        fov: f64,
        /// A camera JSON file: {"eye": [x,y,z], "look_at": [x,y,z], "up": [x,y,z], "fov": deg}.
        #[arg(long, conflicts_with_all = ["eye", "look_at"])]
        camera: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = BackendArg::Cpu)]
        backend: BackendArg,
        /// Vulkan device for --backend vulkan: an index or part of a name from `esvo devices`
        /// (default: a discrete GPU, then integrated, then the CPU device lavapipe).
        #[arg(long)]
        device: Option<String>,
        /// Start each ray from the beam pass (default).
        #[arg(long, overrides_with = "no_beam")]
        beam: bool,
        #[arg(long)]
        no_beam: bool,
        /// Post-process blur by projected voxel size.
        #[arg(long)]
        blur: bool,
        #[arg(long, value_enum, default_value_t = ShadeArg::Color)]
        shade: ShadeArg,
        /// Stop at voxels smaller than this many pixels (0: trace to the leaves).
        #[arg(long, default_value_t = 1.0)]
        lod: f32,
        /// N×N samples per pixel, averaged in linear light (1: one ray per pixel).
        #[arg(long, default_value_t = 1)]
        supersample: u32,
        /// Also write hit data as EXR (channels in docs/CLI.md).
        #[arg(long)]
        aux: Option<PathBuf>,
        #[arg(long)]
        threads: Option<usize>,
        /// Stream the file's slices within this much memory (e.g. 64MiB, 1GiB) instead of
        /// loading it whole.
        #[arg(long)]
        memory_budget: Option<String>,
        /// Render a camera path (a JSON list of cameras, or {"keyframes": [...], "frames": N});
        /// -o (and --aux) then take a frame-number pattern such as frames/%04d.png. Streams
        /// within --memory-budget (default 256MiB).
        #[arg(long, conflicts_with_all = ["camera", "eye", "look_at"])]
        path: Option<PathBuf>,
        /// Streaming: wall-time budget of the slice updates per frame, in milliseconds
        /// (default: update until nothing more improves the frame).
        #[arg(long)]
        update_ms: Option<f64>,
        /// Streaming: threads reading slices at once.
        #[arg(long, default_value_t = 4)]
        io_threads: usize,
        #[arg(long)]
        json: bool,
    },
    /// Compare two renders: PNG pairs (FLIP, PSNR, heat map) or aux EXR pairs (hits, depth,
    /// normals, voxel ids). Exit 0 within every threshold, 1 outside one, 2 on error.
    Diff {
        a: PathBuf,
        /// The reference.
        b: PathBuf,
        /// Write the FLIP heat map (magma) of a PNG pair here.
        #[arg(short, long)]
        output: Option<PathBuf>,
        #[arg(long)]
        max_flip_mean: Option<f64>,
        #[arg(long)]
        max_flip_p99: Option<f64>,
        /// Largest fraction of pixels where exactly one side hits.
        #[arg(long)]
        max_hit_mismatch: Option<f64>,
        /// Largest relative depth error (p99 over pixels both hit).
        #[arg(long)]
        max_depth_error: Option<f64>,
        /// World size of a leaf voxel, to report depth errors in voxels.
        #[arg(long)]
        leaf_voxel: Option<f32>,
        #[arg(long)]
        json: bool,
    },
    /// Build the bundled default scene (generated: textured floor, sphere, box), render it as
    /// voxels on the CPU and as triangles, diff them and print speeds and errors.
    Demo {
        /// Folder for the scene, the octree, the images and the diffs.
        #[arg(short, long, default_value = "esvo-demo")]
        output: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Run time against error: build each scene at each level as cubes and with contours,
    /// render with every CPU backend and Vulkan (when there is a device), beam off and on, and
    /// against the triangle baseline.
    Bench {
        /// Meshes (.gltf, .glb, .obj, .ply).
        #[arg(required = true)]
        scenes: Vec<PathBuf>,
        /// Levels, A..B or one level.
        #[arg(long, default_value = "8..10")]
        levels: String,
        #[arg(long, default_value = "1024x768")]
        res: String,
        /// A JSON list of cameras (as in fixtures/cameras/SCENE.json); default: one framing view.
        #[arg(long)]
        cameras: Option<PathBuf>,
        /// Output folder for bench.csv, bench.json, bench.png and the frames.
        #[arg(short, long, default_value = "esvo-bench")]
        output: PathBuf,
        /// Skip the Vulkan backend even where a device exists.
        #[arg(long)]
        no_vulkan: bool,
        /// Frames per camera and variant, triangles included; the fastest counts.
        #[arg(long, default_value_t = 3)]
        repeat: u32,
        #[arg(long)]
        json: bool,
    },
    /// List the Vulkan devices (--backend vulkan): name, kind, the limits that matter.
    Devices {
        #[arg(long)]
        json: bool,
    },
    /// Show what an .esvo file holds: levels, voxels, bytes, slices, checksums.
    Inspect {
        file: PathBuf,
        /// Print one JSON object on stdout.
        #[arg(long)]
        json: bool,
        /// List every slice of the directory.
        #[arg(long)]
        slices: bool,
    },
    /// Make an octree from an implicit shape (no mesh needed) and write it as .esvo.
    Shape {
        #[arg(value_enum)]
        kind: ShapeKind,
        #[arg(short, long)]
        output: PathBuf,
        /// Deepest voxel level (1..=23).
        #[arg(long, default_value_t = 8)]
        levels: u32,
        #[arg(long, value_enum, default_value_t = Attributes::Dxt)]
        attributes: Attributes,
        /// Attach contours (sphere and plane).
        #[arg(long)]
        contours: bool,
        /// With contours, stop refining where the slab is thinner than a voxel of this level.
        #[arg(long)]
        contour_error: Option<u32>,
        /// Target payload of one slice in KiB (smaller slices stream at a finer grain).
        #[arg(long, default_value_t = 1024)]
        slice_kib: usize,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum BackendArg {
    /// 8-ray SIMD packets (AVX2 when present, else a portable path).
    Cpu,
    /// The scalar reference traversal.
    CpuScalar,
    /// The Vulkan compute ray caster (see `esvo devices`).
    Vulkan,
}

#[derive(Clone, Copy, ValueEnum)]
enum ShadeArg {
    Color,
    Normal,
    Depth,
    Iterations,
    Level,
}

#[derive(Clone, Copy, ValueEnum)]
enum ShapeKind {
    Sphere,
    Box,
    Plane,
}

#[derive(Clone, Copy, ValueEnum)]
enum Attributes {
    Dxt,
    Raw,
    None,
}

impl From<Attributes> for AttributeKind {
    fn from(a: Attributes) -> Self {
        match a {
            Attributes::Dxt => AttributeKind::Dxt,
            Attributes::Raw => AttributeKind::Raw,
            Attributes::None => AttributeKind::None,
        }
    }
}

/// `println!` that ignores a closed stdout (a pipe into `head`) instead of panicking.
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write;
        let _ = writeln!(std::io::stdout(), $($t)*);
    }};
}

/// An error for the user: what went wrong, already naming the file.
struct Failure(String);

fn inspect(path: &std::path::Path, json: bool, list: bool) -> Result<(), Failure> {
    let at = |e: &dyn std::fmt::Display| Failure(format!("{}: {e}", path.display()));
    let f = file::read(path).map_err(|e| at(&e))?;
    let o = octree::layout(&f.tree, f.header.transform).map_err(|e| at(&e))?;
    octree::validate::validate(&o).map_err(|e| at(&e))?;
    let r = stats::report(&f, &o);
    if json {
        let mut v = serde_json::to_value(&r).expect("report serialises");
        if list {
            v["slice_list"] = serde_json::to_value(&f.slices).expect("slices serialise");
        }
        outln!("{v}");
        return Ok(());
    }
    outln!(
        "{}: esvo version {}, {} levels, attributes {}{}, contours {}",
        path.display(),
        r.version,
        r.levels,
        r.attributes,
        match r.uniform_color {
            Some([red, g, b, a]) =>
                format!(" (normals only, one colour #{red:02x}{g:02x}{b:02x}{a:02x})"),
            None => String::new(),
        },
        if r.contours { "yes" } else { "no" }
    );
    outln!(
        "world: min ({}, {}, {}), size {}",
        r.world_min[0],
        r.world_min[1],
        r.world_min[2],
        r.world_size
    );
    outln!(
        "{:>5} {:>12} {:>12} {:>12} {:>12} {:>12} {:>9}",
        "level",
        "voxels",
        "non-leaf",
        "leaves",
        "contours",
        "bytes",
        "local dim"
    );
    for l in &r.per_level {
        outln!(
            "{:>5} {:>12} {:>12} {:>12} {:>12} {:>12} {:>9.3}",
            l.level,
            l.voxels,
            l.nonleaf,
            l.leaves,
            l.contours,
            l.bytes,
            l.local_dimension
        );
    }
    outln!(
        "total: {} voxels, file {} bytes, in memory {} bytes in {} blocks, {:.3} bytes/voxel",
        r.voxels,
        r.file_bytes,
        r.bytes,
        r.blocks,
        r.bytes_per_voxel
    );
    outln!(
        "slices: {} (bytes min {}, median {}, max {}), checksums {}",
        r.slices.count,
        r.slices.min_bytes,
        r.slices.median_bytes,
        r.slices.max_bytes,
        r.checksums
    );
    if list {
        outln!(
            "{:>6} {:>5} {:>5} {:>26} {:>6} {:>9} {:>9} {:>10}",
            "slice",
            "level",
            "cube",
            "cube xyz",
            "parent",
            "children",
            "voxels",
            "bytes"
        );
        for (i, s) in f.slices.iter().enumerate() {
            let parent = if s.parent == u32::MAX {
                "-".to_string()
            } else {
                s.parent.to_string()
            };
            outln!(
                "{i:>6} {:>5} {:>5} {:>26} {parent:>6} {:>9} {:>9} {:>10}",
                s.node_level,
                s.cube_level,
                format!("{},{},{}", s.cube[0], s.cube[1], s.cube[2]),
                s.child_count,
                s.node_count,
                s.len
            );
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn shape(
    kind: ShapeKind,
    out: &PathBuf,
    levels: u32,
    attributes: Attributes,
    contours: bool,
    contour_error: Option<u32>,
    slice_kib: usize,
    json: bool,
) -> Result<(), Failure> {
    if !(1..=octree::MAX_LEVELS).contains(&levels) {
        return Err(Failure(format!("--levels {levels}: expected 1..=23")));
    }
    let start = std::time::Instant::now();
    let opts = shapes::ShapeOptions {
        levels,
        attributes: attributes.into(),
        contours,
        stop_level: contour_error,
    };
    let tree = match kind {
        ShapeKind::Sphere => shapes::generate(
            &shapes::Sphere {
                center: glam::DVec3::splat(0.5),
                radius: 0.4,
            },
            opts,
        ),
        ShapeKind::Box => shapes::generate(
            &shapes::SolidBox {
                min: glam::DVec3::splat(0.3),
                max: glam::DVec3::splat(0.7),
            },
            opts,
        ),
        ShapeKind::Plane => shapes::generate(
            &shapes::Plane {
                normal: glam::DVec3::new(0.3, 1.0, 0.2).normalize(),
                offset: 0.5,
            },
            opts,
        ),
    };
    if !(1..=1 << 20).contains(&slice_kib) {
        return Err(Failure(format!(
            "--slice-kib {slice_kib}: expected 1..=1048576"
        )));
    }
    let encoded = file::encode_with_slice_bytes(
        &tree,
        octree::transform::Transform::default(),
        slice_kib << 10,
    )
    .map_err(|e| Failure(format!("{}: {e}", out.display())))?;
    esvo::io::write_atomic(out, &encoded)
        .map_err(|e| Failure(format!("{}: {e}", out.display())))?;
    let bytes = encoded.len() as u64;
    let voxels = tree.voxel_count();
    if json {
        outln!(
            "{}",
            serde_json::json!({"output": out, "levels": levels, "voxels": voxels, "bytes": bytes, "seconds": start.elapsed().as_secs_f64()})
        );
    } else {
        eprintln!(
            "wrote {} ({voxels} voxels, {bytes} bytes) in {:.2} s",
            out.display(),
            start.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn diff(
    a: &std::path::Path,
    b: &std::path::Path,
    output: &Option<PathBuf>,
    t: esvo::compare::Thresholds,
    leaf: Option<f32>,
    json: bool,
) -> Result<bool, Failure> {
    let ext = |p: &std::path::Path| {
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
    };
    let (ea, eb) = (ext(a), ext(b));
    if ea != eb {
        return Err(Failure(format!(
            "{} and {}: both must be PNG or both EXR",
            a.display(),
            b.display()
        )));
    }
    let fail = |e: esvo::compare::CompareError| Failure(e.to_string());
    let (png, aux) = match ea.as_deref() {
        Some("png") => (Some(esvo::compare::diff_png(a, b).map_err(fail)?), None),
        Some("exr") => (
            None,
            Some(esvo::compare::diff_aux(a, b, leaf).map_err(fail)?),
        ),
        _ => {
            return Err(Failure(format!(
                "{}: expected a .png or .exr file",
                a.display()
            )))
        }
    };
    if let (Some(p), Some(out)) = (&png, output) {
        p.write_heatmap(out).map_err(fail)?;
    }
    let failures = t.failures(png.as_ref(), aux.as_ref());
    let pass = failures.is_empty();
    if json {
        let mut v = serde_json::json!({"pass": pass, "failures": failures});
        let null = serde_json::Value::Null;
        let num = |x: f64| {
            serde_json::Number::from_f64(x)
                .map_or(serde_json::Value::Null, serde_json::Value::Number)
        };
        for k in [
            "flip_mean",
            "flip_p99",
            "psnr",
            "hit_mismatch",
            "depth_error_p50",
            "depth_error_p99",
            "same_voxel",
        ] {
            v[k] = null.clone();
        }
        if let Some(p) = &png {
            let pv = serde_json::to_value(p).expect("serialises");
            for (k, x) in pv.as_object().expect("object") {
                v[k] = x.clone();
            }
            v["psnr"] = num(p.psnr);
        }
        if let Some(x) = &aux {
            for (k, val) in serde_json::to_value(x)
                .expect("serialises")
                .as_object()
                .expect("object")
            {
                v[k] = val.clone();
            }
        }
        outln!("{v}");
    } else {
        if let Some(p) = &png {
            outln!(
                "FLIP mean {:.4}, p50 {:.4}, p90 {:.4}, p99 {:.4}, max {:.4}; PSNR {:.2} dB",
                p.flip_mean,
                p.flip_p50,
                p.flip_p90,
                p.flip_p99,
                p.flip_max,
                p.psnr
            );
        }
        if let Some(x) = &aux {
            outln!("hit mismatch {:.5} ({} of {} pixels hit in A, {} in B); relative depth error p50 {:.2e}, p99 {:.2e}, max {:.2e}", x.hit_mismatch, x.hits_a, x.pixels, x.hits_b, x.depth_error_p50, x.depth_error_p99, x.depth_error_max);
            if let (Some(p50), Some(p99)) = (x.depth_voxels_p50, x.depth_voxels_p99) {
                outln!("depth error in leaf voxels: p50 {p50:.3}, p99 {p99:.3}");
            }
            if let Some(n) = x.normal_error_p99 {
                outln!("normal angle error p99 {n:.2} degrees");
            }
            if let Some(sv) = x.same_voxel {
                outln!("same voxel on {:.4}% of pixels both hit", sv * 100.0);
            }
        }
        for f in &failures {
            eprintln!("esvo: check failed: {f}");
        }
    }
    Ok(pass)
}

fn demo(dir: &std::path::Path, json: bool) -> Result<(), Failure> {
    use esvo::render::{self as r, triangles as tr, Camera};
    fn io(p: &std::path::Path) -> impl Fn(String) -> Failure + '_ {
        move |e| Failure(format!("{}: {e}", p.display()))
    }
    let obj =
        esvo::demo::write_scene(dir).map_err(|e| Failure(format!("{}: {e}", dir.display())))?;
    let mesh = esvo::mesh::load(&obj, &Default::default()).map_err(|e| Failure(e.to_string()))?;
    let levels = 9;
    let start = std::time::Instant::now();
    let opts = esvo::build::BuildOptions {
        levels,
        ..Default::default()
    };
    let built = esvo::build::build(&mesh, &opts, &std::sync::atomic::AtomicU64::new(0))
        .map_err(|e| Failure(e.to_string()))?;
    let build_seconds = start.elapsed().as_secs_f64();
    let esvo_path = dir.join("demo.esvo");
    file::write(&esvo_path, &built.tree, built.transform)
        .map_err(|e| Failure(format!("{}: {e}", esvo_path.display())))?;
    let o = octree::layout(&built.tree, built.transform).map_err(|e| Failure(e.to_string()))?;
    octree::validate::validate(&o).map_err(|e| Failure(e.to_string()))?;
    let camera = Camera {
        eye: [3.0, 2.4, 3.4],
        look_at: [0.1, 0.35, 0.1],
        up: [0.0, 1.0, 0.0],
        fov: 45.0,
    };
    let (w, h) = (640, 480);
    let mut rows = Vec::new();
    for backend in [r::Backend::Cpu, r::Backend::CpuScalar] {
        let ro = r::RenderOptions {
            width: w,
            height: h,
            camera,
            backend,
            beam: true,
            contours: true,
            lod: 1.0,
        };
        let f = r::render(&o, &ro);
        let rgb = r::shade(&o, &f, &ro, r::Shade::Color);
        let name = backend.name();
        let png = dir.join(format!("voxels-{name}.png"));
        r::output::write_png(&png, w, h, &r::to_srgb8(&rgb)).map_err(io(&png))?;
        let exr = dir.join(format!("voxels-{name}.exr"));
        r::output::write_aux(&exr, &o, &f, &r::RayGen::new(&camera, &o.transform, w, h))
            .map_err(io(&exr))?;
        rows.push((
            name.to_string(),
            f.counters.rays as f64 / f.seconds / 1e6,
            png,
            Some(exr),
        ));
    }
    // The Vulkan ray caster, where there is a device: the same frame, cross-checked below.
    let vulkan = match esvo::gpu_trace::VulkanTracer::new(&o, None) {
        Ok(mut gpu) => {
            let ro = r::RenderOptions {
                width: w,
                height: h,
                camera,
                backend: r::Backend::Cpu,
                beam: true,
                contours: true,
                lod: 1.0,
            };
            let g = gpu
                .render(&ro, r::Shade::Color)
                .map_err(|e| Failure(e.to_string()))?;
            let png = dir.join("voxels-vulkan.png");
            let rgb = g.rgb.as_ref().expect("device colours");
            r::output::write_png(&png, w, h, &r::to_srgb8(rgb)).map_err(io(&png))?;
            let exr = dir.join("voxels-vulkan.exr");
            r::output::write_aux(
                &exr,
                &o,
                &g.frame,
                &r::RayGen::new(&camera, &o.transform, w, h),
            )
            .map_err(io(&exr))?;
            let secs = g.kernel_seconds.unwrap_or(g.frame.seconds);
            rows.push((
                "vulkan".to_string(),
                g.frame.counters.rays as f64 / secs / 1e6,
                png,
                Some(exr),
            ));
            Some(gpu.device().name.clone())
        }
        Err(e) => {
            eprintln!("note: Vulkan ray caster skipped: {e}");
            None
        }
    };
    let scene = tr::TriangleScene::new(&mesh).map_err(|e| Failure(e.to_string()))?;
    let tf = tr::render_triangles(&scene, &mesh, &camera, &scene.transform, w, h);
    let rgb = tr::shade_triangles(&mesh, &tf, r::Shade::Color);
    let (tpng, texr) = (dir.join("triangles.png"), dir.join("triangles.exr"));
    r::output::write_png(&tpng, w, h, &r::to_srgb8(&rgb)).map_err(io(&tpng))?;
    tr::write_triangle_aux(&texr, &mesh, &tf).map_err(io(&texr))?;
    let leaf = (built.transform.size * (-(levels as f64)).exp2()) as f32;
    let fail = |e: esvo::compare::CompareError| Failure(e.to_string());
    let png = esvo::compare::diff_png(&rows[0].2, &tpng).map_err(fail)?;
    png.write_heatmap(&dir.join("flip.png")).map_err(fail)?;
    let aux = esvo::compare::diff_aux(rows[0].3.as_ref().expect("voxel aux"), &texr, Some(leaf))
        .map_err(fail)?;
    let same = esvo::compare::diff_aux(
        rows[0].3.as_ref().expect("voxel aux"),
        rows[1].3.as_ref().expect("voxel aux"),
        None,
    )
    .map_err(fail)?;
    let gpu_same = match &vulkan {
        Some(_) => Some(
            esvo::compare::diff_aux(
                rows[2].3.as_ref().expect("voxel aux"),
                rows[0].3.as_ref().expect("voxel aux"),
                None,
            )
            .map_err(fail)?,
        ),
        None => None,
    };
    let tri_mrays = tf.mrays_per_second();
    if json {
        outln!(
            "{}",
            serde_json::json!({
                "output": dir, "triangles": mesh.triangles.len(), "levels": levels, "voxels": built.tree.voxel_count(),
                "bytes": o.bytes(), "build_seconds": build_seconds,
                "mrays_per_s": {"cpu": rows[0].1, "cpu-scalar": rows[1].1, "vulkan": rows.get(2).map(|r| r.1), "triangles": tri_mrays},
                "vulkan_device": vulkan, "vulkan_vs_cpu_same_voxel": gpu_same.as_ref().map(|d| d.same_voxel),
                "flip_mean": png.flip_mean, "hit_mismatch": aux.hit_mismatch, "depth_error_p99_voxels": aux.depth_voxels_p99,
                "cpu_vs_scalar_same_voxel": same.same_voxel,
            })
        );
    } else {
        outln!("esvo demo: {} triangles -> {} voxels at level {levels} in {build_seconds:.2} s ({} bytes), images in {}", mesh.triangles.len(), built.tree.voxel_count(), o.bytes(), dir.display());
        outln!("{:<12} {:>10}", "renderer", "Mrays/s");
        for (name, m, _, _) in &rows {
            outln!("{name:<12} {m:>10.2}");
        }
        outln!("{:<12} {tri_mrays:>10.2}", "triangles");
        outln!("voxels (cpu) against triangles: FLIP mean {:.4}, hit mismatch {:.4}, depth error p99 {:.3} leaf voxels", png.flip_mean, aux.hit_mismatch, aux.depth_voxels_p99.unwrap_or(f64::NAN));
        outln!(
            "cpu against cpu-scalar: same voxel on {:.2}% of pixels both hit",
            same.same_voxel.unwrap_or(0.0) * 100.0
        );
        if let (Some(dev), Some(d)) = (&vulkan, &gpu_same) {
            outln!(
                "vulkan ({dev}, Mrays/s from kernel time) against cpu: same voxel on {:.2}% of pixels both hit, hit mismatch {:.4}",
                d.same_voxel.unwrap_or(0.0) * 100.0,
                d.hit_mismatch
            );
        }
    }
    Ok(())
}

fn parse_levels(s: &str) -> Result<Vec<u32>, Failure> {
    let bad = || {
        Failure(format!(
            "--levels {s}: expected A..B or one level, within 1..=23"
        ))
    };
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (
            a.parse::<u32>().map_err(|_| bad())?,
            b.parse::<u32>().map_err(|_| bad())?,
        ),
        None => {
            let a = s.parse::<u32>().map_err(|_| bad())?;
            (a, a)
        }
    };
    if a == 0 || b > 23 || a > b {
        return Err(bad());
    }
    Ok((a..=b).collect())
}

/// `esvo bench`'s flags.
struct BenchArgs<'a> {
    levels: &'a str,
    res: &'a str,
    cameras: &'a Option<PathBuf>,
    out: &'a std::path::Path,
    no_vulkan: bool,
    repeat: u32,
}

fn bench(scenes: &[PathBuf], a: BenchArgs, json: bool) -> Result<(), Failure> {
    let BenchArgs {
        levels,
        res,
        cameras,
        out,
        no_vulkan,
        repeat,
    } = a;
    if !(1..=100).contains(&repeat) {
        return Err(Failure(format!("--repeat {repeat}: expected 1..=100")));
    }
    let levels = parse_levels(levels)?;
    let (width, height) = parse_res(res)?;
    let cameras = match cameras {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).map_err(|e| Failure(format!("{}: {e}", p.display())))?;
            let list: Vec<esvo::render::Camera> = serde_json::from_str(&text).map_err(|e| {
                Failure(format!(
                    "{}: expected a JSON list of cameras: {e}",
                    p.display()
                ))
            })?;
            for c in &list {
                c.check()
                    .map_err(|e| Failure(format!("{}: {e}", p.display())))?;
            }
            if list.is_empty() {
                return Err(Failure(format!("{}: no cameras", p.display())));
            }
            Some(list)
        }
        None => None,
    };
    let vulkan = !no_vulkan
        && match esvo::gpu_trace::list_devices() {
            Ok(d) if d.iter().any(|d| d.compute) => true,
            Ok(_) => {
                eprintln!("note: no Vulkan device; benchmarking the CPU backends only");
                false
            }
            Err(e) => {
                eprintln!("note: {e}; benchmarking the CPU backends only");
                false
            }
        };
    let per_level = if vulkan { 12 } else { 8 };
    let total = scenes.len() as u64 * (1 + levels.len() as u64 * per_level);
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} {msg} [{elapsed}, eta {eta}]",
        )
        .expect("valid template"),
    );
    let opts = esvo::bench::BenchOptions {
        levels,
        width,
        height,
        cameras,
        out: out.to_path_buf(),
        vulkan,
        repeat,
    };
    let rows = esvo::bench::run(scenes, &opts, &|msg| {
        bar.set_message(msg.to_string());
        bar.inc(1);
    })
    .map_err(Failure)?;
    bar.finish_and_clear();
    esvo::bench::write_outputs(out, &rows).map_err(Failure)?;
    if json {
        outln!(
            "{}",
            serde_json::json!({"output": out, "csv": out.join("bench.csv"), "json": out.join("bench.json"), "plot": out.join("bench.png"), "rows": rows})
        );
    } else {
        outln!("{:<14} {:>5} {:<9} {:<11} {:<4} {:>8} {:>10} {:>6} {:>8} {:>8} {:>6} {:>8} {:>7} {:>7}", "scene", "level", "variant", "backend", "beam", "build s", "MB", "B/vox", "Mrays/s", "tri Mr/s", "ratio", "hit mis", "d p99", "FLIP");
        for r in &rows {
            outln!(
                "{:<14} {:>5} {:<9} {:<11} {:<4} {:>8.2} {:>10.1} {:>6.2} {:>8.2} {:>8.2} {:>6.2} {:>8.5} {:>7.2} {:>7.4}",
                r.scene, r.level, r.variant, r.backend, if r.beam { "on" } else { "off" }, r.build_seconds, r.bytes as f64 / 1e6, r.bytes_per_voxel, r.mrays_per_s, r.triangle_mrays_per_s, r.speed_ratio, r.hit_mismatch, r.depth_error_p99_voxels, r.flip_mean
            );
        }
        eprintln!(
            "wrote {}, {}, {}",
            out.join("bench.csv").display(),
            out.join("bench.json").display(),
            out.join("bench.png").display()
        );
    }
    Ok(())
}

fn is_mesh(p: &std::path::Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("gltf" | "glb" | "obj" | "ply")
    )
}

/// Peak resident set size of this process, from /proc (0 where unavailable).
fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

struct BuildArgs<'a> {
    input: &'a PathBuf,
    output: &'a PathBuf,
    opts: esvo::build::BuildOptions,
    threads: Option<usize>,
    strict: bool,
    json: bool,
}

fn build(a: BuildArgs) -> Result<(), Failure> {
    let start = std::time::Instant::now();
    let mesh = esvo::mesh::load(a.input, &esvo::mesh::LoadOptions { strict: a.strict })
        .map_err(|e| Failure(e.to_string()))?;
    let mut warnings = mesh.report.warnings.clone();
    if mesh.report.degenerate_skipped > 0 {
        warnings.push(format!(
            "{} degenerate triangles skipped",
            mesh.report.degenerate_skipped
        ));
    }
    for w in &warnings {
        eprintln!("esvo: warning: {w}");
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(|e| Failure(format!("--threads: {e}")))?;
    let bar = build_progress_bar(a.json);
    let progress = esvo::build::Progress::default();
    let done = std::sync::atomic::AtomicBool::new(false);
    let built = std::thread::scope(|s| {
        s.spawn(|| {
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                show_build_progress(&bar, &progress, start.elapsed().as_secs_f64());
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        });
        // Build data goes next to the output (an unnamed file: nothing is left behind).
        let slice_opts = esvo::build::build_slice::SliceOptions {
            dir: Some(
                a.output
                    .parent()
                    .filter(|p| !p.as_os_str().is_empty())
                    .map_or_else(|| PathBuf::from("."), PathBuf::from),
            ),
            ..Default::default()
        };
        let r = pool.install(|| esvo::build::build_slices(&mesh, &a.opts, &progress, &slice_opts));
        done.store(true, std::sync::atomic::Ordering::Relaxed);
        r
    });
    let fail = |path: &PathBuf, e: &dyn std::fmt::Display| {
        bar.finish_and_clear();
        Failure(format!("{}: {e}", path.display()))
    };
    let (built, slices) = built.map_err(|e| fail(a.input, &e))?;
    bar.set_message("writing the file");
    let bytes =
        file::write(a.output, &built.tree, built.transform).map_err(|e| fail(a.output, &e))?;
    let octree = octree::layout(&built.tree, built.transform).map_err(|e| fail(a.output, &e))?;
    bar.finish_and_clear();
    let voxels = built.tree.voxel_count();
    let seconds = start.elapsed().as_secs_f64();
    let memory = octree.bytes();
    let bpv = if voxels > 0 {
        memory as f64 / voxels as f64
    } else {
        0.0
    };
    if a.json {
        outln!(
            "{}",
            serde_json::json!({
                "input": a.input, "output": a.output, "triangles": mesh.triangles.len(), "levels": a.opts.levels,
                "contours": a.opts.contours, "attributes": a.opts.attributes.name(), "voxels": voxels,
                "bytes": memory, "file_bytes": bytes, "bytes_per_voxel": bpv, "seconds": seconds,
                "peak_rss_bytes": peak_rss_bytes(), "threads": pool.current_num_threads(), "warnings": warnings,
                "color_varies": built.color_varies, "uniform_color": built.uniform_color,
                "contour_voxels": built.tree.contours.len(), "build_slices": slices.len(),
                "build_data_bytes": slices.iter().map(|s| s.data_bytes as u64).sum::<u64>(),
                "reader": mesh.report,
            })
        );
    } else {
        let color = match built.uniform_color {
            Some([r, g, b, _]) => format!(", one colour #{r:02x}{g:02x}{b:02x}"),
            None => String::new(),
        };
        eprintln!("wrote {}: {} triangles, {voxels} voxels, {memory} bytes in memory ({bpv:.2} B/voxel), file {bytes} bytes{color}, {seconds:.2} s", a.output.display(), mesh.triangles.len());
    }
    Ok(())
}

/// Steps of the build progress bar (the voxel pass's work fraction).
const BUILD_BAR_STEPS: u64 = 10_000;

/// The progress bar of `esvo build` on stderr: hidden with `--json` (and, by indicatif, when
/// stderr is not a terminal).
fn build_progress_bar(json: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(BUILD_BAR_STEPS),
        if json {
            indicatif::ProgressDrawTarget::hidden()
        } else {
            indicatif::ProgressDrawTarget::stderr()
        },
    );
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "building {bar:30} {percent:>3}% {msg} [{elapsed}, eta {eta}]",
        )
        .expect("valid template"),
    );
    bar
}

/// Show a running build's progress: build slices and voxels done, the voxel rate; the bar's ETA
/// follows the surface area done.
fn show_build_progress(bar: &indicatif::ProgressBar, p: &esvo::build::Progress, seconds: f64) {
    use esvo::build::stage;
    use std::sync::atomic::Ordering::Relaxed;
    let voxels = p.voxels.load(Relaxed);
    let rate = voxels as f64 / seconds.max(1e-3) / 1e6;
    let msg = match p.stage.load(Relaxed) {
        stage::PREPARE => "preparing the triangles".to_string(),
        stage::SLICES => format!(
            "slices {}/{}, {voxels} voxels, {rate:.2} M voxels/s",
            p.slices_done.load(Relaxed),
            p.slices.load(Relaxed)
        ),
        _ => format!("{voxels} voxels, encoding DXT blocks"),
    };
    bar.set_position((p.fraction() * BUILD_BAR_STEPS as f64) as u64);
    bar.set_message(msg);
}

fn parse_vec3(flag: &str, s: &str) -> Result<[f64; 3], Failure> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| Failure(format!("{flag} {s}: expected x,y,z")))?;
    <[f64; 3]>::try_from(v)
        .map_err(|_| Failure(format!("{flag} {s}: expected three numbers x,y,z")))
}

fn parse_res(s: &str) -> Result<(u32, u32), Failure> {
    let bad = || Failure(format!("--res {s}: expected WIDTHxHEIGHT, each 1..=16384"));
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let (w, h) = (
        w.parse::<u32>().map_err(|_| bad())?,
        h.parse::<u32>().map_err(|_| bad())?,
    );
    if !(1..=16384).contains(&w) || !(1..=16384).contains(&h) {
        return Err(bad());
    }
    Ok((w, h))
}

/// The traced size of a `width`×`height` image with `--supersample n`: `n` in 1..=8 and each
/// traced side at most 16384.
fn traced_res(n: u32, width: u32, height: u32) -> Result<(u32, u32), Failure> {
    let (tw, th) = (width.saturating_mul(n), height.saturating_mul(n));
    if !(1..=8).contains(&n) || tw > 16384 || th > 16384 {
        return Err(Failure(format!(
            "--supersample {n}: expected 1..=8 with {width}x{height} times it at most 16384 a side"
        )));
    }
    Ok((tw, th))
}

struct RenderArgs<'a> {
    file: &'a PathBuf,
    output: &'a PathBuf,
    res: &'a str,
    eye: &'a Option<String>,
    look_at: &'a Option<String>,
    up: &'a str,
    fov: f64,
    camera: &'a Option<PathBuf>,
    backend: BackendArg,
    device: &'a Option<String>,
    beam: bool,
    blur: bool,
    shade: ShadeArg,
    lod: f32,
    supersample: u32,
    aux: &'a Option<PathBuf>,
    threads: Option<usize>,
    memory_budget: &'a Option<String>,
    path: &'a Option<PathBuf>,
    update_ms: Option<f64>,
    io_threads: usize,
    json: bool,
}

fn camera_of(
    a: &RenderArgs,
    t: &octree::transform::Transform,
) -> Result<esvo::render::Camera, Failure> {
    use esvo::render::Camera;
    Ok(match (a.camera, a.eye, a.look_at) {
        (Some(p), _, _) => Camera::from_json(p).map_err(Failure)?,
        (None, Some(e), Some(l)) => {
            let c = Camera {
                eye: parse_vec3("--eye", e)?,
                look_at: parse_vec3("--look-at", l)?,
                up: parse_vec3("--up", a.up)?,
                fov: a.fov,
            };
            c.check().map_err(|e| Failure(format!("camera: {e}")))?;
            c
        }
        _ => Camera::framing(t),
    })
}

/// The triangle baseline: the same camera, resolution, shading and outputs as a voxel render.
fn render_triangles(a: &RenderArgs, width: u32, height: u32) -> Result<(), Failure> {
    use esvo::render::{self as r, triangles as tr};
    let mesh = esvo::mesh::load(a.file, &Default::default()).map_err(|e| Failure(e.to_string()))?;
    let scene =
        tr::TriangleScene::new(&mesh).map_err(|e| Failure(format!("{}: {e}", a.file.display())))?;
    let camera = camera_of(a, &scene.transform)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(|e| Failure(format!("--threads: {e}")))?;
    let threads = pool.current_num_threads();
    let shade = shade_mode(a.shade);
    let ss = a.supersample;
    let (tw, th) = traced_res(ss, width, height)?;
    let (frame, shaded) = pool.install(|| {
        let f = tr::render_triangles(&scene, &mesh, &camera, &scene.transform, tw, th);
        let rgb = tr::shade_triangles(&mesh, &f, shade);
        (f, rgb)
    });
    let rgb = pool.install(|| r::downsample(&shaded, tw, th, ss));
    r::output::write_png(a.output, width, height, &r::to_srgb8(&rgb))
        .map_err(|e| Failure(format!("{}: {e}", a.output.display())))?;
    if let Some(aux) = a.aux {
        tr::write_triangle_aux(aux, &mesh, &frame)
            .map_err(|e| Failure(format!("{}: {e}", aux.display())))?;
    }
    let mrays = frame.mrays_per_second();
    let hits = frame.hits.iter().filter(|h| h.is_some()).count();
    if a.json {
        outln!(
            "{}",
            serde_json::json!({
                "backend": "triangles", "width": width, "height": height, "supersample": ss, "rays": frame.rays, "seconds": frame.seconds,
                "mrays_per_s": mrays, "mrays_per_s_per_core": mrays / threads as f64, "threads": threads, "hits": hits,
                "cpu_seconds": frame.cpu_seconds, "mrays_per_cpu_s": frame.cpu_seconds.map(|c| frame.rays as f64 / c.max(1e-12) / 1e6),
                "triangles": scene.triangle_count(), "bvh_build_seconds": scene.build_seconds,
                "iterations": null, "intersect": null, "push": null, "stores": null, "advance": null, "pop": null, "simd_efficiency": null,
            })
        );
    } else {
        eprintln!("wrote {}: {width}x{height}, {hits} hits, {:.3} s, {mrays:.2} Mrays/s on {threads} threads (triangles)", a.output.display(), frame.seconds);
    }
    Ok(())
}

fn shade_mode(s: ShadeArg) -> esvo::render::Shade {
    use esvo::render::Shade;
    match s {
        ShadeArg::Color => Shade::Color,
        ShadeArg::Normal => Shade::Normal,
        ShadeArg::Depth => Shade::Depth,
        ShadeArg::Iterations => Shade::Iterations,
        ShadeArg::Level => Shade::Level,
    }
}

fn render(a: RenderArgs) -> Result<(), Failure> {
    use esvo::render as r;
    let (width, height) = parse_res(a.res)?;
    if !(a.lod >= 0.0 && a.lod.is_finite()) {
        return Err(Failure(format!(
            "--lod {}: expected a number of pixels >= 0",
            a.lod
        )));
    }
    let at = |e: &dyn std::fmt::Display| Failure(format!("{}: {e}", a.file.display()));
    if is_mesh(a.file) {
        if a.memory_budget.is_some() || a.path.is_some() {
            return Err(Failure(
                "--memory-budget and --path stream .esvo files, not meshes".into(),
            ));
        }
        return render_triangles(&a, width, height);
    }
    if a.memory_budget.is_some() || a.path.is_some() {
        return render_streamed(&a, width, height);
    }
    let f = file::read(a.file).map_err(|e| at(&e))?;
    let o = octree::layout(&f.tree, f.header.transform).map_err(|e| at(&e))?;
    octree::validate::validate(&o).map_err(|e| at(&e))?;
    // The decoded tree is not needed any more: its memory goes back before the frame is made.
    drop(f);
    let camera = camera_of(&a, &o.transform)?;
    let ss = a.supersample;
    let (tw, th) = traced_res(ss, width, height)?;
    let opts = r::RenderOptions {
        width: tw,
        height: th,
        camera,
        backend: match a.backend {
            BackendArg::Cpu | BackendArg::Vulkan => r::Backend::Cpu,
            BackendArg::CpuScalar => r::Backend::CpuScalar,
        },
        beam: a.beam,
        contours: true,
        lod: a.lod * ss as f32,
    };
    let shade = shade_mode(a.shade);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(|e| Failure(format!("--threads: {e}")))?;
    let threads = pool.current_num_threads();
    let vulkan = matches!(a.backend, BackendArg::Vulkan);
    let mut tracer = if vulkan {
        Some(
            esvo::gpu_trace::VulkanTracer::new(&o, a.device.as_deref())
                .map_err(|e| Failure(e.to_string()))?,
        )
    } else {
        None
    };
    let (frame, rgb, kernel) =
        pool.install(|| trace_and_shade(&o, &opts, shade, a.blur, tracer.as_mut()))?;
    let gpu = tracer.map(|t| (t.device().clone(), kernel));
    write_frame(a.output, a.aux.as_deref(), &o, &opts, ss, &frame, &rgb)?;
    let rays = frame.counters.rays;
    let hits = frame.hits.iter().filter(|h| h.is_some()).count();
    let c = frame.counters;
    let mean = |v: u64| v as f64 / rays.max(1) as f64;
    let wall_mrays = rays as f64 / frame.seconds / 1e6;
    let backend = if vulkan {
        "vulkan"
    } else {
        opts.backend.name()
    };
    if let Some((device, kernel)) = &gpu {
        let mrays = kernel.map(|k| rays as f64 / k / 1e6);
        if a.json {
            outln!(
                "{}",
                serde_json::json!({
                    "backend": backend, "device": device.name, "device_kind": device.kind, "width": width, "height": height, "supersample": ss,
                    "rays": rays, "seconds": frame.seconds, "kernel_seconds": kernel, "mrays_per_s": mrays,
                    "wall_mrays_per_s": wall_mrays, "hits": hits, "beam": opts.beam, "beam_rays": c.beam_rays,
                    "capped": frame.capped, "iterations": mean(c.iterations), "intersect": null, "push": null,
                    "stores": null, "advance": null, "pop": null, "simd_efficiency": null,
                })
            );
        } else {
            let k = match (kernel, mrays) {
                (Some(k), Some(m)) => format!("kernel {:.2} ms, {m:.1} Mrays/s", k * 1e3),
                _ => "no timestamps".into(),
            };
            eprintln!("wrote {}: {width}x{height}, {hits} hits, {:.3} s wall, {k} on {} ({}), {:.1} iterations/ray", a.output.display(), frame.seconds, device.name, device.kind, mean(c.iterations));
        }
        return Ok(());
    }
    if a.json {
        outln!(
            "{}",
            serde_json::json!({
                "backend": backend, "width": width, "height": height, "supersample": ss, "rays": rays, "seconds": frame.seconds,
                "mrays_per_s": wall_mrays, "mrays_per_s_per_core": wall_mrays / threads as f64, "threads": threads, "hits": hits,
                "cpu_seconds": frame.cpu_seconds, "mrays_per_cpu_s": frame.cpu_seconds.map(|c| rays as f64 / c.max(1e-12) / 1e6),
                "beam": opts.beam, "beam_rays": c.beam_rays, "capped": frame.capped,
                "iterations": mean(c.iterations), "intersect": mean(c.intersect), "push": mean(c.push), "stores": mean(c.stores),
                "advance": mean(c.advance), "pop": mean(c.pop), "simd_efficiency": frame.simd_efficiency,
            })
        );
    } else {
        eprintln!("wrote {}: {width}x{height}, {hits} hits, {:.3} s, {wall_mrays:.2} Mrays/s on {threads} threads, {:.1} iterations/ray", a.output.display(), frame.seconds, mean(c.iterations));
    }
    Ok(())
}

/// A traced frame, its shaded linear RGB and the device's kernel seconds (Vulkan).
type TracedFrame = (esvo::render::Frame, Vec<[f32; 3]>, Option<f64>);

/// Trace one frame on the CPU, or on `gpu` when given; shade it (on the device for the modes it
/// shades, on the host otherwise) and blur it when asked. Returns the device's kernel seconds.
fn trace_and_shade(
    o: &octree::Octree,
    ro: &esvo::render::RenderOptions,
    shade: esvo::render::Shade,
    blur: bool,
    gpu: Option<&mut esvo::gpu_trace::VulkanTracer>,
) -> Result<TracedFrame, Failure> {
    use esvo::render as r;
    let (frame, rgb, kernel) = match gpu {
        Some(g) => {
            let gf = g.render(ro, shade).map_err(|e| Failure(e.to_string()))?;
            let rgb = match gf.rgb {
                Some(rgb) => rgb,
                None => r::shade(o, &gf.frame, ro, shade),
            };
            (gf.frame, rgb, gf.kernel_seconds)
        }
        None => {
            let f = r::render(o, ro);
            let rgb = r::shade(o, &f, ro, shade);
            (f, rgb, None)
        }
    };
    let rgb = if blur { r::blur(&frame, &rgb) } else { rgb };
    Ok((frame, rgb, kernel))
}

/// Write a frame's PNG (`ss`×`ss` samples averaged into a pixel) and, when asked, its aux EXR
/// (one pixel per traced sample).
fn write_frame(
    png: &std::path::Path,
    aux: Option<&std::path::Path>,
    o: &octree::Octree,
    ro: &esvo::render::RenderOptions,
    ss: u32,
    frame: &esvo::render::Frame,
    rgb: &[[f32; 3]],
) -> Result<(), Failure> {
    use esvo::render as r;
    let rgb = r::downsample(rgb, ro.width, ro.height, ss);
    r::output::write_png(png, ro.width / ss, ro.height / ss, &r::to_srgb8(&rgb))
        .map_err(|e| Failure(format!("{}: {e}", png.display())))?;
    if let Some(aux) = aux {
        let gen = r::RayGen::new(&ro.camera, &o.transform, ro.width, ro.height);
        r::output::write_aux(aux, o, frame, &gen)
            .map_err(|e| Failure(format!("{}: {e}", aux.display())))?;
    }
    Ok(())
}

/// `frames/%04d.png` with frame `i`: the first `%d` or `%0Nd` replaced by the number.
fn frame_path(pattern: &std::path::Path, i: usize) -> Option<PathBuf> {
    let s = pattern.to_str()?;
    let at = s.find('%')?;
    let rest = &s[at + 1..];
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    if !rest[digits.len()..].starts_with('d') {
        return None;
    }
    let width: usize = digits.parse().unwrap_or(0);
    Some(PathBuf::from(format!(
        "{}{i:0width$}{}",
        &s[..at],
        &rest[digits.len() + 1..]
    )))
}

/// `esvo render FILE.esvo --memory-budget B [--path PATH.json]`: frames from the slices that
/// each view needs, within the budget.
fn render_streamed(a: &RenderArgs, width: u32, height: u32) -> Result<(), Failure> {
    use esvo::render as r;
    use esvo::stream::{StreamOptions, Streamer, UpdateStats, View};
    let budget = match a.memory_budget {
        Some(b) => esvo::stream::parse_bytes(b).ok_or_else(|| {
            Failure(format!(
                "--memory-budget {b}: expected a size such as 64MiB, 512KiB or 1GiB"
            ))
        })?,
        None => 256 << 20,
    };
    if let Some(ms) = a.update_ms {
        if !(ms > 0.0 && ms.is_finite()) {
            return Err(Failure(format!(
                "--update-ms {ms}: expected a positive number"
            )));
        }
    }
    let ss = a.supersample;
    let (tw, th) = traced_res(ss, width, height)?;
    let opts = StreamOptions {
        budget_bytes: budget,
        io_threads: a.io_threads.clamp(1, 64),
        update_seconds: a.update_ms.map(|ms| ms / 1e3),
        lod: a.lod * ss as f32,
    };
    let mut streamer = Streamer::open(a.file, opts).map_err(|e| Failure(e.to_string()))?;
    let transform = streamer.header.transform;
    let cams = match a.path {
        Some(p) => esvo::stream::read_path(p).map_err(Failure)?,
        None => vec![camera_of(a, &transform)?],
    };
    let multi = a.path.is_some();
    let out_at = |pattern: &std::path::Path, i: usize, flag: &str| -> Result<PathBuf, Failure> {
        if !multi {
            return Ok(pattern.to_path_buf());
        }
        frame_path(pattern, i).ok_or_else(|| {
            Failure(format!(
                "{flag} {}: a camera path needs a frame-number pattern such as frames/%04d.png",
                pattern.display()
            ))
        })
    };
    out_at(a.output, 0, "-o")?;
    if let Some(aux) = a.aux {
        out_at(aux, 0, "--aux")?;
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads.unwrap_or(0))
        .build()
        .map_err(|e| Failure(format!("--threads: {e}")))?;
    let vulkan = matches!(a.backend, BackendArg::Vulkan);
    let mut gpu = if vulkan {
        streamer.take_dirty_pages();
        Some(
            esvo::gpu_trace::VulkanTracer::new(streamer.octree(), a.device.as_deref())
                .map_err(|e| Failure(e.to_string()))?,
        )
    } else {
        None
    };
    let shade = shade_mode(a.shade);
    let bar = if a.json || cams.len() < 2 {
        indicatif::ProgressBar::hidden()
    } else {
        let b = indicatif::ProgressBar::new(cams.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} frames, {msg} [{elapsed}, eta {eta}]",
            )
            .expect("valid template"),
        );
        b
    };
    let mut frames = Vec::new();
    let mut total = UpdateStats::default();
    let start = std::time::Instant::now();
    for (i, cam) in cams.iter().enumerate() {
        let frame_start = std::time::Instant::now();
        let mut views = vec![View::new(cam, &transform, tw, th)];
        if let Some(next) = cams.get(i + 1) {
            views.push(View::new(next, &transform, tw, th));
        }
        let st = pool.install(|| streamer.update(&views));
        for w in streamer.take_warnings() {
            bar.suspend(|| eprintln!("esvo: warning: {w}"));
        }
        total += st;
        let ro = r::RenderOptions {
            width: tw,
            height: th,
            camera: *cam,
            backend: match a.backend {
                BackendArg::Cpu | BackendArg::Vulkan => r::Backend::Cpu,
                BackendArg::CpuScalar => r::Backend::CpuScalar,
            },
            beam: a.beam,
            contours: true,
            lod: a.lod * ss as f32,
        };
        let dirty = streamer.take_dirty_pages();
        let o = streamer.octree();
        if let Some(g) = gpu.as_mut() {
            g.update(o, &dirty).map_err(|e| Failure(e.to_string()))?;
        }
        let (frame, rgb, kernel) =
            pool.install(|| trace_and_shade(o, &ro, shade, a.blur, gpu.as_mut()))?;
        let png = out_at(a.output, i, "-o")?;
        if let Some(dir) = png.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Failure(format!("{}: {e}", dir.display())))?;
        }
        let aux = a.aux.as_ref().map(|p| out_at(p, i, "--aux")).transpose()?;
        write_frame(&png, aux.as_deref(), o, &ro, ss, &frame, &rgb)?;
        let hits = frame.hits.iter().filter(|h| h.is_some()).count();
        frames.push(serde_json::json!({
            "frame": i, "output": png, "seconds": frame_start.elapsed().as_secs_f64(),
            "render_seconds": frame.seconds, "kernel_seconds": kernel, "update_seconds": st.seconds,
            "resident_bytes": streamer.resident_bytes(), "peak_resident_bytes": streamer.peak_bytes(),
            "budget_bytes": budget, "slices_resident": streamer.resident_slices().len(),
            "slices_loaded": st.slices_loaded, "slices_evicted": st.slices_evicted,
            "io_bytes": st.io_bytes, "loaded_bytes": st.loaded_bytes, "io_seconds": st.io_seconds, "place_seconds": st.place_seconds, "load_cpu_seconds": st.load_cpu_seconds,
            "feedback_seconds": st.feedback_seconds, "blocks_moved": st.blocks_moved,
            "converged": st.converged, "hits": hits,
        }));
        bar.set_message(format!(
            "{} MiB resident of {} MiB, {} slices",
            streamer.resident_bytes() >> 20,
            budget >> 20,
            streamer.resident_slices().len()
        ));
        bar.inc(1);
    }
    bar.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let failed: Vec<String> = streamer.failed_slices().into_iter().map(|f| f.1).collect();
    let summary = serde_json::json!({
        "backend": if vulkan { "vulkan" } else { match a.backend { BackendArg::CpuScalar => "cpu-scalar", _ => "cpu" } },
        "width": width, "height": height, "supersample": ss, "frames": cams.len(), "seconds": seconds,
        "resident_bytes": streamer.peak_bytes(), "budget_bytes": budget, "arena_bytes": streamer.arena_bytes(),
        "slices": streamer.slice_count(), "slices_loaded": total.slices_loaded,
        "slices_evicted": total.slices_evicted, "io_bytes": total.io_bytes, "io_seconds": total.io_seconds,
        "io_mb_per_s": if total.io_seconds > 0.0 { total.io_bytes as f64 / total.io_seconds / 1e6 } else { 0.0 },
        "place_seconds": total.place_seconds, "feedback_seconds": total.feedback_seconds,
        "loaded_bytes": total.loaded_bytes,
        "load_mb_per_s": if total.io_seconds + total.place_seconds > 0.0 { total.loaded_bytes as f64 / (total.io_seconds + total.place_seconds) / 1e6 } else { 0.0 },
        "load_cpu_seconds": total.load_cpu_seconds,
        "load_mb_per_cpu_s": if total.load_cpu_seconds > 0.0 { total.loaded_bytes as f64 / total.load_cpu_seconds / 1e6 } else { 0.0 },
        "update_seconds": total.seconds, "blocks_moved": total.blocks_moved, "failed_slices": failed,
        "merges": total.merges, "splits": total.splits, "unmerges": total.unmerges, "trunk_bytes": streamer.trunk_bytes(),
        "device": gpu.as_ref().map(|g| g.device().name.clone()),
    });
    if a.json {
        let mut v = summary;
        if multi {
            v["per_frame"] = serde_json::Value::Array(frames);
        } else if let Some(f) = frames.pop() {
            for (k, x) in f.as_object().expect("object") {
                v.as_object_mut()
                    .expect("object")
                    .entry(k.clone())
                    .or_insert(x.clone());
            }
        }
        outln!("{v}");
    } else {
        eprintln!(
            "wrote {} frame(s) in {seconds:.2} s: peak resident {:.1} MiB of {:.1} MiB, {} slices loaded, {} evicted, {:.1} MB read",
            cams.len(),
            streamer.peak_bytes() as f64 / (1 << 20) as f64,
            budget as f64 / (1 << 20) as f64,
            total.slices_loaded,
            total.slices_evicted,
            total.io_bytes as f64 / 1e6
        );
    }
    Ok(())
}

/// `esvo devices`: every Vulkan device the loader sees.
fn devices(json: bool) -> Result<(), Failure> {
    let list = esvo::gpu_trace::list_devices().map_err(|e| Failure(e.to_string()))?;
    if json {
        outln!("{}", serde_json::json!({ "devices": list }));
        return Ok(());
    }
    if list.is_empty() {
        outln!("no Vulkan devices");
    }
    for d in &list {
        outln!(
            "{}: {} ({}, Vulkan {}), storage binding {} MiB, {} storage buffers/stage, {} MiB device-local, timestamps {}{}",
            d.index,
            d.name,
            d.kind,
            d.api_version,
            d.max_storage_buffer_range >> 20,
            d.max_storage_buffers_per_stage,
            d.device_local_bytes >> 20,
            match d.timestamp_period_ns {
                Some(p) => format!("{p} ns/tick"),
                None => "no".into(),
            },
            if d.compute { "" } else { ", no compute queue" }
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = match &cli.command {
        Command::Render {
            file,
            output,
            res,
            eye,
            look_at,
            up,
            fov,
            camera,
            backend,
            device,
            beam: _,
            no_beam,
            blur,
            shade,
            lod,
            supersample,
            aux,
            threads,
            memory_budget,
            path,
            update_ms,
            io_threads,
            json,
        } => render(RenderArgs {
            file,
            output,
            res,
            eye,
            look_at,
            up,
            fov: *fov,
            camera,
            backend: *backend,
            device,
            beam: !*no_beam,
            blur: *blur,
            shade: *shade,
            lod: *lod,
            supersample: *supersample,
            aux,
            threads: *threads,
            memory_budget,
            path,
            update_ms: *update_ms,
            io_threads: *io_threads,
            json: *json,
        }),
        Command::Build {
            input,
            output,
            levels,
            contours: _,
            no_contours,
            contour_error,
            color_error,
            normal_error,
            attributes,
            threads,
            strict,
            json,
        } => build(BuildArgs {
            input,
            output,
            opts: esvo::build::BuildOptions {
                levels: *levels,
                contours: !*no_contours,
                contour_error: *contour_error,
                color_error: *color_error / 255.0,
                normal_error: *normal_error,
                attributes: (*attributes).into(),
            },
            threads: *threads,
            strict: *strict,
            json: *json,
        }),
        Command::Inspect { file, json, slices } => inspect(file, *json, *slices),
        Command::Devices { json } => devices(*json),
        Command::Diff { .. } => Ok(()),
        Command::Demo { output, json } => demo(output, *json),
        Command::Bench {
            scenes,
            levels,
            res,
            cameras,
            output,
            no_vulkan,
            repeat,
            json,
        } => bench(
            scenes,
            BenchArgs {
                levels,
                res,
                cameras,
                out: output,
                no_vulkan: *no_vulkan,
                repeat: *repeat,
            },
            *json,
        ),
        Command::Shape {
            kind,
            output,
            levels,
            attributes,
            contours,
            contour_error,
            slice_kib,
            json,
        } => shape(
            *kind,
            output,
            *levels,
            *attributes,
            *contours,
            *contour_error,
            *slice_kib,
            *json,
        ),
    };
    let result = match &cli.command {
        Command::Diff {
            a,
            b,
            output,
            max_flip_mean,
            max_flip_p99,
            max_hit_mismatch,
            max_depth_error,
            leaf_voxel,
            json,
        } => {
            let t = esvo::compare::Thresholds {
                max_flip_mean: *max_flip_mean,
                max_flip_p99: *max_flip_p99,
                max_hit_mismatch: *max_hit_mismatch,
                max_depth_error: *max_depth_error,
            };
            match diff(a, b, output, t, *leaf_voxel, *json) {
                Ok(true) => return ExitCode::SUCCESS,
                Ok(false) => return ExitCode::from(1),
                Err(e) => Err(e),
            }
        }
        _ => result,
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(msg)) => {
            eprintln!("esvo: error: {msg}");
            ExitCode::from(2)
        }
    }
}
