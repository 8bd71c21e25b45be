//! The `esvo` command: argument parsing and dispatch; one file per subcommand turns its flags
//! into library options and prints the library's report.
//! Exit codes: 0 success, 1 a check failed, 2 error (bad input, bad usage, I/O).

use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

mod bench;
mod build;
mod demo;
mod devices;
mod diff;
mod inspect;
mod render;
mod shape;
mod tessellate;
mod view;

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
    Build(build::Args),
    /// Ray cast an .esvo octree into a PNG (and optionally an EXR of hit data).
    Render(render::Args),
    /// Compare two renders: PNG pairs (FLIP, PSNR, heat map) or aux EXR pairs (hits, depth,
    /// normals, voxel ids). Exit 0 within every threshold, 1 outside one, 2 on error.
    Diff(diff::Args),
    /// Build the bundled default scene (generated: textured floor, sphere, box), render it as
    /// voxels on the CPU and as triangles, diff them and print speeds and errors.
    Demo(demo::Args),
    /// Run time against error: build each scene at each level as cubes and with contours,
    /// render with every CPU backend and Vulkan (when there is a device), beam off and on, and
    /// against the triangle baseline.
    Bench(bench::Args),
    /// List the Vulkan devices (--backend vulkan): name, kind, the limits that matter.
    Devices(devices::Args),
    /// Show what an .esvo file holds: levels, voxels, bytes, slices, checksums.
    Inspect(inspect::Args),
    /// Make an octree from an implicit shape (no mesh needed) and write it as .esvo.
    Shape(shape::Args),
    /// Write the displaced, tessellated mesh that `build --displacement` voxelises as an OBJ.
    Tessellate(tessellate::Args),
    /// Fly through an .esvo octree in a window, ray cast on the GPU every frame, streamed
    /// within a memory budget (controls: docs/VIEWER.md).
    View(view::Args),
}

/// `--attributes` of `build` and `shape`.
#[derive(Clone, Copy, ValueEnum)]
enum Attributes {
    Dxt,
    Raw,
    None,
}

impl From<Attributes> for esvo::octree::AttributeKind {
    fn from(a: Attributes) -> Self {
        use esvo::octree::AttributeKind;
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
pub(crate) use outln;

/// Print a report as one JSON object on stdout.
fn print_json(report: &impl serde::Serialize) {
    outln!(
        "{}",
        serde_json::to_string(report).expect("reports serialise")
    );
}

/// An error for the user: what went wrong, already naming the file.
struct Failure(String);

impl From<String> for Failure {
    fn from(s: String) -> Self {
        Failure(s)
    }
}

/// A rayon pool of `threads` threads (`None`: one per core).
fn pool(threads: Option<usize>) -> Result<rayon::ThreadPool, Failure> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads.unwrap_or(0))
        .build()
        .map_err(|e| Failure(format!("--threads: {e}")))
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

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let result = match cli.command {
        Command::Build(a) => build::run(a),
        Command::Tessellate(a) => tessellate::run(a),
        Command::Render(a) => render::run(a),
        Command::Diff(a) => match diff::run(a) {
            Ok(true) => return ExitCode::SUCCESS,
            Ok(false) => return ExitCode::from(1),
            Err(e) => Err(e),
        },
        Command::Demo(a) => demo::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Devices(a) => devices::run(a),
        Command::Inspect(a) => inspect::run(a),
        Command::Shape(a) => shape::run(a),
        Command::View(a) => view::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(msg)) => {
            eprintln!("esvo: error: {msg}");
            ExitCode::from(2)
        }
    }
}
