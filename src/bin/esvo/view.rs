//! `esvo view`: flags into [`esvo::view::ViewOptions`]; the library opens the window, streams
//! and flies ([`esvo::view::run`]); the report printed.

use std::path::PathBuf;

use esvo::render::{Camera, TracerOptions};
use esvo::stream::path::PathOptions;
use esvo::view::{self, controls, ViewOptions};

use crate::render::{BackendArg, ShadeArg};
use crate::{outln, parse_res, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    /// An .esvo file, or a mesh (.obj, .gltf, .glb, .ply) to build first (with --levels).
    file: PathBuf,
    /// With a mesh: build it to this level first (default build options, the build's
    /// progress bar), into a temporary file that is removed when the viewer exits.
    #[arg(long)]
    levels: Option<u32>,
    /// Window (and frame) size, WIDTHxHEIGHT.
    #[arg(long, default_value = "1024x768")]
    res: String,
    /// The camera at the start, a JSON file as `esvo render --camera` takes (default: a view
    /// framing the octree).
    #[arg(long)]
    camera: Option<PathBuf>,
    #[arg(long, value_enum, default_value_t = BackendArg::Wgpu)]
    backend: BackendArg,
    /// Device for --backend vulkan or wgpu (see `esvo devices`).
    #[arg(long)]
    device: Option<String>,
    /// Start without the beam pass (B toggles it).
    #[arg(long)]
    no_beam: bool,
    /// Start with the blur on (L toggles it).
    #[arg(long)]
    blur: bool,
    #[arg(long, value_enum, default_value_t = ShadeArg::Color)]
    shade: ShadeArg,
    /// Stop at voxels smaller than this many pixels ([ and ] step it).
    #[arg(long, default_value_t = 1.0)]
    lod: f32,
    /// Stream within this much memory (e.g. 64MiB, 1GiB).
    #[arg(long, default_value = "512MiB")]
    memory_budget: String,
    /// Wall-time budget of the slice updates per frame, in milliseconds (the frame does not
    /// wait longer for slices; they keep loading in the next frames).
    #[arg(long, default_value_t = 8.0)]
    update_ms: f64,
    /// Threads reading slices at once.
    #[arg(long, default_value_t = 4)]
    io_threads: usize,
    /// Flying speed in world units per second (default: a quarter of the octree's side; the
    /// wheel changes it).
    #[arg(long)]
    speed: Option<f64>,
    /// Render this many frames (fixed 1/60 s time steps) and exit.
    #[arg(long)]
    frames: Option<u32>,
    /// After the last frame (with --frames), save it as PNG (as `esvo render -o` would).
    #[arg(long, requires = "frames")]
    screenshot: Option<PathBuf>,
    /// Input events applied at their frames (docs/VIEWER.md: keys, drags, wheel).
    #[arg(long)]
    input: Option<PathBuf>,
    /// Where the C (camera) and P (screenshot) keys write their files.
    #[arg(long, default_value = ".")]
    save_dir: PathBuf,
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let (width, height) = parse_res(&a.res)?;
    let budget_bytes = esvo::stream::parse_bytes(&a.memory_budget).ok_or_else(|| {
        Failure(format!(
            "--memory-budget {}: expected a size such as 64MiB or 1GiB",
            a.memory_budget
        ))
    })?;
    let tracer = TracerOptions {
        backend: a.backend.into(),
        device: a.device.clone(),
        beam: !a.no_beam,
        blur: a.blur,
        shade: a.shade.into(),
        lod: a.lod,
        supersample: 1,
        contours: true,
        // The screenshots need the image alone.
        read_hits: false,
        wgpu_device: None,
    };
    let camera = a.camera.as_deref().map(Camera::from_json).transpose()?;
    let script = match &a.input {
        Some(p) => controls::read_script(p)?,
        None => Vec::new(),
    };
    if a.frames == Some(0) {
        return Err(Failure("--frames 0: expected at least 1".into()));
    }
    // A mesh is built first, into a temporary file.
    let built = tempfile::tempdir().map_err(|e| Failure(format!("a temporary folder: {e}")))?;
    let file = if crate::render::is_mesh(&a.file) {
        let Some(levels) = a.levels else {
            return Err(Failure(format!(
                "{}: a mesh: --levels N builds it first",
                a.file.display()
            )));
        };
        let out = built.path().join("view.esvo");
        let opts = esvo::build::BuildOptions {
            levels,
            ..Default::default()
        };
        crate::build::build_with_bar(&a.file, &out, &opts, false, None, None, a.json)?;
        out
    } else {
        if a.levels.is_some() {
            return Err(Failure(format!(
                "{}: --levels builds a mesh, not an .esvo file",
                a.file.display()
            )));
        }
        a.file.clone()
    };
    let report = view::run(ViewOptions {
        file,
        stream: PathOptions {
            budget_bytes,
            io_threads: a.io_threads,
            update_seconds: Some(a.update_ms * 1e-3),
            tracer,
            width,
            height,
        },
        camera,
        frames: a.frames,
        screenshot: a.screenshot.clone(),
        script,
        save_dir: a.save_dir.clone(),
        speed: a.speed,
    })?;
    if a.json {
        print_json(&report);
    } else {
        outln!(
            "{} frames {}x{} ({}, presented on {}): {:.1} ms a frame, {:.1} Mrays/s, {:.1} MiB resident of {:.1}",
            report.frames,
            report.width,
            report.height,
            report.backend,
            report.presenter,
            report.frame_seconds_mean * 1e3,
            report.mrays_per_s,
            report.resident_bytes as f64 / 1048576.0,
            report.budget_bytes as f64 / 1048576.0
        );
        if let Some(p) = &report.screenshot {
            outln!("wrote {}", p.display());
        }
    }
    Ok(())
}
