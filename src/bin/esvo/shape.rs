//! `esvo shape`: flags into [`esvo::shapes::ShapeOptions`], the report printed.

use std::path::PathBuf;

use clap::ValueEnum;
use esvo::shapes::{Builtin, ShapeOptions};

use crate::{print_json, Attributes, Failure};

#[derive(clap::Args)]
pub struct Args {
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
}

#[derive(Clone, Copy, ValueEnum)]
enum ShapeKind {
    Sphere,
    Box,
    Plane,
}

pub fn run(a: Args) -> Result<(), Failure> {
    if !(1..=esvo::octree::MAX_LEVELS).contains(&a.levels) {
        return Err(Failure(format!("--levels {}: expected 1..=23", a.levels)));
    }
    if !(1..=1 << 20).contains(&a.slice_kib) {
        return Err(Failure(format!(
            "--slice-kib {}: expected 1..=1048576",
            a.slice_kib
        )));
    }
    let opts = ShapeOptions {
        levels: a.levels,
        attributes: a.attributes.into(),
        contours: a.contours,
        stop_level: a.contour_error,
    };
    let shape = match a.kind {
        ShapeKind::Sphere => Builtin::Sphere,
        ShapeKind::Box => Builtin::Box,
        ShapeKind::Plane => Builtin::Plane,
    };
    let r = shape.write(opts, a.slice_kib << 10, &a.output)?;
    if a.json {
        print_json(&r);
    } else {
        eprintln!(
            "wrote {} ({} voxels, {} bytes) in {:.2} s",
            r.output.display(),
            r.voxels,
            r.bytes,
            r.seconds
        );
    }
    Ok(())
}
