//! `esvo bench`: flags into [`esvo::bench::BenchOptions`], a progress bar, the table.

use std::path::PathBuf;

use crate::{outln, parse_res, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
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

pub fn run(a: Args) -> Result<(), Failure> {
    let Args {
        scenes,
        levels,
        res,
        cameras,
        output: out,
        no_vulkan,
        repeat,
        json,
    } = a;
    let out = out.as_path();
    if !(1..=100).contains(&repeat) {
        return Err(Failure(format!("--repeat {repeat}: expected 1..=100")));
    }
    let levels = parse_levels(&levels)?;
    let (width, height) = parse_res(&res)?;
    let cameras = match &cameras {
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
    let rows = esvo::bench::run(&scenes, &opts, &|msg| {
        bar.set_message(msg.to_string());
        bar.inc(1);
    })
    .map_err(Failure)?;
    bar.finish_and_clear();
    esvo::bench::write_outputs(out, &rows).map_err(Failure)?;
    if json {
        print_json(&esvo::bench::BenchReport::new(out, rows));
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
