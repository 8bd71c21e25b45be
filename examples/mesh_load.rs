//! The mesh reader's own memory: loads one mesh file (OBJ, PLY, glTF) and nothing else, then
//! prints the peak resident set size beside the bytes of the file and of the mesh's arrays, so
//! that a second copy of the vertex data would show as a peak above `file + mesh`.
//!
//! `cargo run --release --example mesh_load -- MESH [--json]`

use std::path::PathBuf;
use std::time::Instant;

use esvo::build::shard::process_usage;
use esvo::mesh::{self, LoadOptions};

fn main() {
    let mut args = std::env::args_os().skip(1);
    let Some(path) = args.next().map(PathBuf::from) else {
        eprintln!("usage: mesh_load MESH [--json]");
        std::process::exit(2);
    };
    let json = args.any(|a| a == "--json");
    let (_, rss_before) = process_usage();
    let start = Instant::now();
    let m = match mesh::load(&path, &LoadOptions::default()) {
        Ok(m) => m,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let seconds = start.elapsed().as_secs_f64();
    let (cpu, peak) = process_usage();
    let file_bytes = std::fs::metadata(&path).map_or(0, |m| m.len());
    let vertices = m.positions.len() as u64;
    let position_bytes = 24 * vertices;
    let mesh_bytes = position_bytes
        + 12 * m.normals.len() as u64
        + 8 * m.uvs.len() as u64
        + m.colors.as_ref().map_or(0, |c| 16 * c.len() as u64)
        + 16 * m.triangles.len() as u64;
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    if json {
        println!(
            "{{\"file\":{:?},\"file_bytes\":{file_bytes},\"vertices\":{vertices},\"triangles\":{},\
             \"position_bytes\":{position_bytes},\"mesh_bytes\":{mesh_bytes},\
             \"rss_before_bytes\":{rss_before},\"peak_rss_bytes\":{peak},\"seconds\":{seconds:.3},\
             \"cpu_seconds\":{cpu:.2}}}",
            path.display().to_string(),
            m.triangles.len()
        );
    } else {
        println!(
            "{}: {vertices} vertices, {} triangles in {seconds:.2} s ({cpu:.2} CPU s)\n\
             file {:.1} MiB, mesh arrays {:.1} MiB (f64 positions {:.1} MiB), \
             RSS before {:.1} MiB, peak {:.1} MiB\n\
             peak - before - file - mesh = {:.1} MiB",
            path.display(),
            m.triangles.len(),
            mib(file_bytes),
            mib(mesh_bytes),
            mib(position_bytes),
            mib(rss_before),
            mib(peak),
            (peak as f64 - rss_before as f64 - file_bytes as f64 - mesh_bytes as f64)
                / (1024.0 * 1024.0)
        );
    }
}
