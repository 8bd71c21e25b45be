//! `esvo inspect`: what an `.esvo` file holds ([`esvo::octree::stats`]), printed.

use std::path::PathBuf;

use esvo::octree::{self, file, stats, stats::InspectReport};

use crate::{outln, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    file: PathBuf,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// List every slice of the directory.
    #[arg(long)]
    slices: bool,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let (path, json, list) = (a.file.as_path(), a.json, a.slices);
    let at = |e: &dyn std::fmt::Display| Failure(format!("{}: {e}", path.display()));
    let f = file::read(path).map_err(|e| at(&e))?;
    let o = octree::layout(&f.tree, f.header.transform).map_err(|e| at(&e))?;
    octree::validate::validate(&o).map_err(|e| at(&e))?;
    let r = stats::report(&f, &o);
    if json {
        print_json(&InspectReport {
            report: r,
            slice_list: list.then(|| f.slices.clone()),
        });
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
