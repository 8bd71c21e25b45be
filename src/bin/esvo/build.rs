//! `esvo build`: flags into [`esvo::build::BuildOptions`], a progress bar, the report; with
//! `--plan`, the steps of a sharded build ([`esvo::build::shard`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering::Relaxed};

use esvo::build::report::{build_file, BuildEvent};
use esvo::build::{shard, stage, BuildOptions, Progress};

use crate::{print_json, Attributes, Failure};

#[derive(clap::Args)]
pub struct Args {
    /// The mesh (not with --shard or --merge: they take it from the plan).
    input: Option<PathBuf>,
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Deepest voxel level (1..=23).
    #[arg(long)]
    levels: Option<u32>,
    /// A plan folder that every machine sees (docs/DISTRIBUTED.md): with MESH, build the top of
    /// the tree and write the plan; with --shard, build one shard; with --merge, write -o.
    #[arg(long)]
    plan: Option<PathBuf>,
    /// Shards of the plan (with MESH and --plan).
    #[arg(long, requires = "plan", conflicts_with_all = ["shard", "merge"], default_value_t = 1)]
    shards: u32,
    /// Build shard I of K of the plan (0 <= I < K).
    #[arg(long, requires = "plan", conflicts_with = "merge")]
    shard: Option<String>,
    /// Check the plan's shards and write the output (-o).
    #[arg(long, requires = "plan", requires = "output")]
    merge: bool,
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
    #[command(flatten)]
    displacement: DisplacementArgs,
    #[arg(long)]
    json: bool,
}

/// The displacement flags of `esvo build` and of the triangle baseline (`esvo render MESH`).
#[derive(clap::Args)]
pub struct DisplacementArgs {
    /// Displace the surfaces of materials with a height map (OBJ disp, bump/map_bump, or
    /// --height-map), tessellated for --levels (docs/CLI.md).
    #[arg(long)]
    displacement: bool,
    /// World units per unit of height.
    #[arg(long, requires = "displacement", default_value_t = esvo::mesh::displace::DEFAULT_SCALE, allow_hyphen_values = true)]
    displacement_scale: f64,
    /// MATERIAL=FILE: the height map (luminance 0..1) of the materials named MATERIAL
    /// (repeatable; glTF has no standard displacement map).
    #[arg(long, requires = "displacement", value_parser = esvo::mesh::displace::parse_height_map)]
    height_map: Vec<(String, PathBuf)>,
}

impl DisplacementArgs {
    /// The library's displacement, or `None` without `--displacement`.
    pub fn get(&self) -> Option<esvo::mesh::displace::Displacement> {
        self.displacement
            .then(|| esvo::mesh::displace::Displacement {
                scale: self.displacement_scale,
                height_maps: self.height_map.clone(),
            })
    }
}

/// Steps of the build progress bar (the voxel pass's work fraction).
const BAR_STEPS: u64 = 10_000;

pub fn run(a: Args) -> Result<(), Failure> {
    let opts = BuildOptions {
        levels: a.levels.unwrap_or(0),
        contours: !a.no_contours,
        contour_error: a.contour_error,
        color_error: a.color_error / 255.0,
        normal_error: a.normal_error,
        attributes: a.attributes.into(),
    };
    if let Some(dir) = &a.plan {
        if a.displacement.displacement {
            return Err(Failure(
                "--displacement does not go with --plan: build displaced meshes in one run".into(),
            ));
        }
        return step(&a, dir, &opts);
    }
    let (Some(input), Some(output)) = (&a.input, &a.output) else {
        return Err(Failure(
            "esvo build needs MESH and -o OUT.esvo (or --plan DIR)".into(),
        ));
    };
    if a.levels.is_none() {
        return Err(Failure("--levels N is required".into()));
    }
    let displacement = a.displacement.get();
    let r = build_with_bar(
        input,
        output,
        &opts,
        a.strict,
        displacement.as_ref(),
        a.threads,
        a.json,
    )?;
    if a.json {
        print_json(&r);
    } else {
        let color = match r.uniform_color {
            Some([red, g, b, _]) => format!(", one colour #{red:02x}{g:02x}{b:02x}"),
            None => String::new(),
        };
        let displaced = match &r.displacement {
            Some(d) => format!(
                " ({} displaced into {} triangles, {:.1} MB)",
                d.displaced,
                d.triangles,
                d.bytes as f64 / 1e6
            ),
            None => String::new(),
        };
        eprintln!(
            "wrote {}: {} triangles{displaced}, {} voxels, {} bytes in memory ({:.2} B/voxel), file {} bytes{color}, {:.2} s",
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

/// Build `input` into `output` on `threads` threads with the build's progress bar on stderr
/// (hidden when `quiet`), warnings printed above it.
pub(crate) fn build_with_bar(
    input: &std::path::Path,
    output: &std::path::Path,
    opts: &BuildOptions,
    strict: bool,
    displacement: Option<&esvo::mesh::displace::Displacement>,
    threads: Option<usize>,
    quiet: bool,
) -> Result<esvo::build::report::BuildReport, Failure> {
    let start = std::time::Instant::now();
    let pool = crate::pool(threads)?;
    let bar = progress_bar(quiet, "building");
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
        let r =
            pool.install(|| build_file(input, output, opts, strict, displacement, &progress, &on));
        done.store(true, Relaxed);
        r
    });
    bar.finish_and_clear();
    Ok(report?)
}

/// The progress bar of `esvo build` on stderr: hidden with `--json` (and, by indicatif, when
/// stderr is not a terminal).
fn progress_bar(json: bool, label: &str) -> indicatif::ProgressBar {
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
            "{prefix} {bar:30} {percent:>3}% {msg} [{elapsed}, eta {eta}]",
        )
        .expect("valid template"),
    );
    bar.set_prefix(label.to_string());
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

/// Load a mesh, printing its warnings.
fn load_mesh(path: &Path, strict: bool) -> Result<esvo::mesh::Mesh, Failure> {
    let mesh = esvo::mesh::load(
        path,
        &esvo::mesh::LoadOptions {
            strict,
            height_maps: false,
        },
    )
    .map_err(|e| Failure(e.to_string()))?;
    for w in &mesh.report.warnings {
        eprintln!("esvo: warning: {w}");
    }
    if mesh.report.degenerate_skipped > 0 {
        let n = mesh.report.degenerate_skipped;
        eprintln!("esvo: warning: {n} degenerate triangles skipped");
    }
    Ok(mesh)
}

/// `esvo build --plan DIR`: the plan (with MESH), one shard (`--shard I/K`) or the merge
/// (`--merge -o OUT`).
fn step(a: &Args, dir: &Path, opts: &BuildOptions) -> Result<(), Failure> {
    let pool = crate::pool(a.threads)?;
    let fail = |e: shard::PlanError| Failure(e.to_string());
    if a.merge {
        if a.input.is_some() {
            return Err(Failure(
                "--merge takes the mesh from the plan: no MESH".into(),
            ));
        }
        let out = a.output.as_deref().expect("clap requires -o with --merge");
        let slices = |p: &Progress| (p.slices_done.load(Relaxed), p.slices.load(Relaxed));
        let r = with_bar(a.json, "merging", slices, |p| {
            pool.install(|| shard::merge(dir, out, p))
        })
        .map_err(fail)?;
        if a.json {
            print_json(&r);
        } else {
            eprintln!(
                "wrote {}: {} slices of {} shards, {} voxels, file {} bytes, {:.2} s",
                out.display(),
                r.slices,
                r.shards,
                r.voxels,
                r.file_bytes,
                r.seconds
            );
        }
        return Ok(());
    }
    if let Some(s) = &a.shard {
        if a.input.is_some() || a.output.is_some() {
            return Err(Failure(
                "--shard takes the mesh from the plan and writes into it: no MESH, no -o".into(),
            ));
        }
        let (i, k) = shard::parse_shard(s).map_err(Failure)?;
        let m = shard::Manifest::read(dir).map_err(fail)?;
        let work = m.shards.get(i as usize).map_or(0, |s| s.work).max(1);
        let r = with_bar(
            a.json,
            "shard",
            |p| (p.work_done.load(Relaxed), work),
            |p| pool.install(|| shard::build_shard(&m, dir, i, k, p)),
        )
        .map_err(fail)?;
        if a.json {
            print_json(&r);
        } else {
            eprintln!(
                "wrote {}: shard {i}/{k}, {} slices, {} voxels, {} bytes, {:.2} s",
                r.output.display(),
                r.slices,
                r.voxels,
                r.bytes,
                r.seconds
            );
        }
        return Ok(());
    }
    let Some(input) = &a.input else {
        return Err(Failure(
            "--plan needs MESH (to plan), --shard I/K or --merge".into(),
        ));
    };
    if a.output.is_some() {
        return Err(Failure(
            "--plan with MESH writes the plan only: -o goes with --merge".into(),
        ));
    }
    if a.levels.is_none() {
        return Err(Failure("--levels N is required".into()));
    }
    let mesh = load_mesh(input, a.strict)?;
    let slice_opts = esvo::build::build_slice::SliceOptions {
        dir: Some(dir.to_path_buf()),
        ..Default::default()
    };
    std::fs::create_dir_all(dir).map_err(|e| Failure(format!("{}: {e}", dir.display())))?;
    let r = with_bar(
        a.json,
        "planning",
        |p| (p.work_done.load(Relaxed), Progress::WORK),
        |p| {
            pool.install(|| {
                shard::plan(&mesh, input, a.strict, opts, &slice_opts, dir, a.shards, p)
            })
        },
    )
    .map_err(fail)?;
    if a.json {
        print_json(&r);
    } else {
        eprintln!(
            "wrote the plan {} ({}): {} slices built, {} left to {} shards (the largest {:.2}x the mean), {} bytes, {:.2} s",
            dir.display(),
            r.plan_id,
            r.top_slices,
            r.planned_slices,
            r.shards,
            r.imbalance,
            r.bytes,
            r.seconds
        );
    }
    Ok(())
}

/// Run `f` with a progress bar on stderr (hidden with `--json`) at `done(p)` = (done, total).
fn with_bar<T>(
    json: bool,
    label: &str,
    done: impl Fn(&Progress) -> (u64, u64) + Sync,
    f: impl FnOnce(&Progress) -> T,
) -> T {
    let bar = progress_bar(json, label);
    let progress = Progress::default();
    let finished = AtomicBool::new(false);
    let start = std::time::Instant::now();
    let r = std::thread::scope(|s| {
        s.spawn(|| {
            while !finished.load(Relaxed) {
                show_progress(&bar, &progress, start.elapsed().as_secs_f64());
                let (d, t) = done(&progress);
                if t > 0 {
                    bar.set_position(
                        (d as f64 / t as f64)
                            .min(1.0)
                            .mul_add(BAR_STEPS as f64, 0.0) as u64,
                    );
                }
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        });
        let r = f(&progress);
        finished.store(true, Relaxed);
        r
    });
    bar.finish_and_clear();
    r
}
