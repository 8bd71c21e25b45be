//! `esvo render`: flags into [`esvo::render::TracerOptions`] (and streaming options), the
//! library renders ([`esvo::render::Tracer`], [`esvo::stream::path`]), the report printed.

use std::path::{Path, PathBuf};

use clap::ValueEnum;
use esvo::octree::Transform;
use esvo::render::{self as r, tracer, Backend, Camera, Shade, Tracer, TracerOptions};
use esvo::stream::path::{self as sp, PathOptions, PathOutput, StreamedRenderer};

use crate::{parse_res, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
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
    /// Device for --backend vulkan or wgpu: an index or part of a name from `esvo devices`
    /// (default: a discrete GPU, then integrated, then a CPU device such as lavapipe).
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
    /// The triangle baseline of a displaced build: the octree level its tessellation is made
    /// for (with --displacement).
    #[arg(long, requires = "displacement")]
    levels: Option<u32>,
    #[command(flatten)]
    displacement: crate::build::DisplacementArgs,
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum BackendArg {
    /// 8-ray SIMD packets (AVX2 when present, else a portable path).
    Cpu,
    /// The scalar reference traversal.
    CpuScalar,
    /// The Vulkan compute ray caster (see `esvo devices`).
    Vulkan,
    /// The same shader through wgpu, on any adapter (Vulkan, Metal, DX12, GL; see `esvo devices`).
    Wgpu,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum ShadeArg {
    Color,
    Normal,
    Depth,
    Iterations,
    Level,
}

impl From<BackendArg> for Backend {
    fn from(b: BackendArg) -> Backend {
        match b {
            BackendArg::Cpu => Backend::Cpu,
            BackendArg::CpuScalar => Backend::CpuScalar,
            BackendArg::Vulkan => Backend::Vulkan,
            BackendArg::Wgpu => Backend::Wgpu,
        }
    }
}

impl From<ShadeArg> for Shade {
    fn from(s: ShadeArg) -> Shade {
        match s {
            ShadeArg::Color => Shade::Color,
            ShadeArg::Normal => Shade::Normal,
            ShadeArg::Depth => Shade::Depth,
            ShadeArg::Iterations => Shade::Iterations,
            ShadeArg::Level => Shade::Level,
        }
    }
}

impl Args {
    fn tracer_options(&self) -> TracerOptions {
        TracerOptions {
            backend: self.backend.into(),
            device: self.device.clone(),
            beam: !self.no_beam,
            blur: self.blur,
            shade: self.shade.into(),
            lod: self.lod,
            supersample: self.supersample,
            contours: true,
            // A device reads back the hit records only for the aux EXR (and the blur).
            read_hits: self.aux.is_some(),
            wgpu_device: None,
        }
    }

    /// The camera of the flags; without one, a view framing `t`'s cube.
    fn camera(&self, t: &Transform) -> Result<Camera, Failure> {
        Ok(match (&self.camera, &self.eye, &self.look_at) {
            (Some(p), _, _) => Camera::from_json(p)?,
            (None, Some(e), Some(l)) => {
                let c = Camera {
                    eye: parse_vec3("--eye", e)?,
                    look_at: parse_vec3("--look-at", l)?,
                    up: parse_vec3("--up", &self.up)?,
                    fov: self.fov,
                };
                c.check().map_err(|e| Failure(format!("camera: {e}")))?;
                c
            }
            _ => Camera::framing(t),
        })
    }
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

pub(crate) fn is_mesh(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("gltf" | "glb" | "obj" | "ply")
    )
}

fn fail(e: impl std::fmt::Display) -> Failure {
    Failure(e.to_string())
}

pub fn run(a: Args) -> Result<(), Failure> {
    let (width, height) = parse_res(&a.res)?;
    let opts = a.tracer_options();
    opts.check().map_err(fail)?;
    let streamed = a.memory_budget.is_some() || a.path.is_some();
    if is_mesh(&a.file) {
        if streamed {
            return Err(Failure(
                "--memory-budget and --path stream .esvo files, not meshes".into(),
            ));
        }
        return triangles(&a, &opts, width, height);
    }
    if a.displacement.get().is_some() {
        return Err(Failure(
            "--displacement renders a mesh's triangles: an octree is displaced when it is built"
                .into(),
        ));
    }
    if streamed {
        return streamed_path(&a, opts, width, height);
    }
    let o = r::load_octree(&a.file)?;
    let camera = a.camera(&o.transform)?;
    opts.traced_size(width, height).map_err(fail)?;
    let pool = crate::pool(a.threads)?;
    let threads = pool.current_num_threads();
    let mut tracer = Tracer::new(&o, opts).map_err(fail)?;
    let frame = pool
        .install(|| tracer.render(&o, &camera, width, height))
        .map_err(fail)?;
    frame.write(&o, &a.output, a.aux.as_deref())?;
    let report = frame.report(threads, tracer.device());
    if a.json {
        print_json(&report);
        return Ok(());
    }
    let mean_iterations = report.steps.iterations.unwrap_or(0.0);
    match &report.device {
        Some(d) => {
            let k = match (d.kernel_seconds, report.mrays_per_s) {
                (Some(k), Some(m)) => format!("kernel {:.2} ms, {m:.1} Mrays/s", k * 1e3),
                _ => "no timestamps".into(),
            };
            eprintln!(
                "wrote {}: {width}x{height}, {} hits, {:.3} s wall, {k} on {} ({}), {mean_iterations:.1} iterations/ray",
                a.output.display(),
                report.hits,
                report.seconds,
                d.device,
                d.device_kind
            );
        }
        None => eprintln!(
            "wrote {}: {width}x{height}, {} hits, {:.3} s, {:.2} Mrays/s on {threads} threads, {mean_iterations:.1} iterations/ray",
            a.output.display(),
            report.hits,
            report.seconds,
            report.mrays_per_s.unwrap_or(0.0)
        ),
    }
    Ok(())
}

/// The triangle baseline: the same camera, resolution, shading and outputs as a voxel render.
fn triangles(a: &Args, opts: &TracerOptions, width: u32, height: u32) -> Result<(), Failure> {
    let load = esvo::mesh::LoadOptions {
        strict: false,
        height_maps: a.displacement.get().is_some(),
    };
    let mesh = esvo::mesh::load(&a.file, &load).map_err(fail)?;
    let (mesh, displaced) = match a.displacement.get() {
        None => (mesh, None),
        Some(d) => {
            let levels = a.levels.ok_or_else(|| {
                Failure("--displacement needs --levels N: the level the tessellation is for".into())
            })?;
            let (m, r) = d
                .apply(&mesh, levels)
                .map_err(|e| Failure(format!("{}: {e}", a.file.display())))?;
            (m, Some(r))
        }
    };
    let scene = r::triangles::TriangleScene::new(&mesh)
        .map_err(|e| Failure(format!("{}: {e}", a.file.display())))?;
    let camera = a.camera(&scene.transform)?;
    let pool = crate::pool(a.threads)?;
    let threads = pool.current_num_threads();
    let f = pool
        .install(|| tracer::render_triangles(&scene, &mesh, &camera, width, height, opts))
        .map_err(fail)?;
    pool.install(|| f.write(&mesh, &a.output, a.aux.as_deref()))?;
    let report = f.report(&scene, threads);
    if a.json {
        let mut v = serde_json::to_value(&report).expect("reports serialise");
        v["displacement"] = serde_json::to_value(displaced).expect("reports serialise");
        print_json(&v);
    } else {
        if let Some(d) = &displaced {
            eprintln!(
                "displaced {} triangles into {} ({:.1} MB)",
                d.displaced,
                d.triangles,
                d.bytes as f64 / 1e6
            );
        }
        eprintln!(
            "wrote {}: {width}x{height}, {} hits, {:.3} s, {:.2} Mrays/s on {threads} threads (triangles)",
            a.output.display(),
            report.hits,
            report.seconds,
            report.mrays_per_s.unwrap_or(0.0)
        );
    }
    Ok(())
}

/// `esvo render FILE.esvo --memory-budget B [--path PATH.json]`: frames from the slices that
/// each view needs, within the budget.
fn streamed_path(a: &Args, tracer: TracerOptions, width: u32, height: u32) -> Result<(), Failure> {
    let budget = match &a.memory_budget {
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
    tracer.traced_size(width, height).map_err(fail)?;
    let opts = PathOptions {
        budget_bytes: budget,
        io_threads: a.io_threads,
        update_seconds: a.update_ms.map(|ms| ms / 1e3),
        tracer,
        width,
        height,
    };
    let mut renderer = StreamedRenderer::open(&a.file, opts)?;
    let (cams, out) = match &a.path {
        Some(p) => (
            esvo::stream::read_path(p)?,
            PathOutput::numbered(a.output.clone(), a.aux.clone())?,
        ),
        None => (
            vec![a.camera(&renderer.transform())?],
            PathOutput::single(a.output.clone(), a.aux.clone()),
        ),
    };
    let pool = crate::pool(a.threads)?;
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
    let report = pool.install(|| {
        sp::render_path(&mut renderer, &cams, &out, &mut |e| match e {
            sp::Event::Warning(w) => bar.suspend(|| eprintln!("esvo: warning: {w}")),
            sp::Event::Frame(f) => {
                bar.set_message(format!(
                    "{} MiB resident of {} MiB, {} slices",
                    f.resident_bytes >> 20,
                    f.budget_bytes >> 20,
                    f.slices_resident
                ));
                bar.inc(1);
            }
        })
    })?;
    bar.finish_and_clear();
    if a.json {
        print_json(&report);
    } else {
        eprintln!(
            "wrote {} frame(s) in {:.2} s: peak resident {:.1} MiB of {:.1} MiB, {} slices loaded, {} evicted, {:.1} MB read",
            report.frames,
            report.seconds,
            report.resident_bytes as f64 / (1 << 20) as f64,
            budget as f64 / (1 << 20) as f64,
            report.slices_loaded,
            report.slices_evicted,
            report.io_bytes as f64 / 1e6
        );
    }
    Ok(())
}
