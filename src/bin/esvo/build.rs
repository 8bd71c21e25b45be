//! `esvo build`: flags into [`esvo::build::BuildOptions`], a progress bar, the report.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};

use esvo::build::report::{build_file, BuildEvent};
use esvo::build::{stage, BuildOptions, Progress};

use crate::{print_json, Attributes, Failure};

#[derive(clap::Args)]
pub struct Args {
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
}

/// Steps of the build progress bar (the voxel pass's work fraction).
const BAR_STEPS: u64 = 10_000;

pub fn run(a: Args) -> Result<(), Failure> {
    let opts = BuildOptions {
        levels: a.levels,
        contours: !a.no_contours,
        contour_error: a.contour_error,
        color_error: a.color_error / 255.0,
        normal_error: a.normal_error,
        attributes: a.attributes.into(),
    };
    let start = std::time::Instant::now();
    let pool = crate::pool(a.threads)?;
    let bar = progress_bar(a.json);
    let progress = Progress::default();
    let done = AtomicBool::new(false);
    let report = std::thread::scope(|s| {
        s.spawn(|| {
            while !done.load(Relaxed) {
                show_progress(&bar, &progress, start.elapsed().as_secs_f64());
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        });
        let on = |e: BuildEvent| match e {
            BuildEvent::Warning(w) => bar.suspend(|| eprintln!("esvo: warning: {w}")),
            BuildEvent::Writing => bar.set_message("writing the file"),
        };
        let r = pool.install(|| build_file(&a.input, &a.output, &opts, a.strict, &progress, &on));
        done.store(true, Relaxed);
        r
    });
    bar.finish_and_clear();
    let r = report?;
    if a.json {
        print_json(&r);
    } else {
        let color = match r.uniform_color {
            Some([red, g, b, _]) => format!(", one colour #{red:02x}{g:02x}{b:02x}"),
            None => String::new(),
        };
        eprintln!(
            "wrote {}: {} triangles, {} voxels, {} bytes in memory ({:.2} B/voxel), file {} bytes{color}, {:.2} s",
            r.output.display(),
            r.triangles,
            r.voxels,
            r.bytes,
            r.bytes_per_voxel,
            r.file_bytes,
            r.seconds
        );
    }
    Ok(())
}

/// The progress bar of `esvo build` on stderr: hidden with `--json` (and, by indicatif, when
/// stderr is not a terminal).
fn progress_bar(json: bool) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(BAR_STEPS),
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
fn show_progress(bar: &indicatif::ProgressBar, p: &Progress, seconds: f64) {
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
    bar.set_position((p.fraction() * BAR_STEPS as f64) as u64);
    bar.set_message(msg);
}
