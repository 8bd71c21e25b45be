//! `esvo tessellate`: the displaced mesh of `esvo build --displacement` written as an OBJ
//! ([`esvo::mesh::displace`]), for renderers outside esvo (Embree reads OBJ).

use std::path::PathBuf;

use crate::{print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    input: PathBuf,
    /// The OBJ to write (atomically).
    #[arg(short, long)]
    output: PathBuf,
    /// The octree level the tessellation is for (1..=23).
    #[arg(long)]
    levels: u32,
    /// World units per unit of height (as for `esvo build --displacement`).
    #[arg(long, default_value_t = esvo::mesh::displace::DEFAULT_SCALE, allow_hyphen_values = true)]
    displacement_scale: f64,
    /// MATERIAL=FILE: the height map of the materials named MATERIAL (repeatable).
    #[arg(long, value_parser = esvo::mesh::displace::parse_height_map)]
    height_map: Vec<(String, PathBuf)>,
    #[arg(long)]
    json: bool,
}

/// The `--json` object of `esvo tessellate`.
#[derive(serde::Serialize)]
struct Report {
    input: PathBuf,
    output: PathBuf,
    triangles: usize,
    vertices: usize,
    file_bytes: u64,
    seconds: f64,
    displacement: esvo::mesh::displace::DisplaceReport,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let start = std::time::Instant::now();
    let load = esvo::mesh::LoadOptions {
        strict: false,
        height_maps: true,
    };
    let mesh = esvo::mesh::load(&a.input, &load).map_err(|e| Failure(e.to_string()))?;
    for w in &mesh.report.warnings {
        eprintln!("esvo: warning: {w}");
    }
    let d = esvo::mesh::displace::Displacement {
        scale: a.displacement_scale,
        height_maps: a.height_map.clone(),
    };
    let (mesh, displaced) = d
        .apply(&mesh, a.levels)
        .map_err(|e| Failure(format!("{}: {e}", a.input.display())))?;
    esvo::io::write_atomic_with(&a.output, &mut |w| {
        esvo::mesh::displace::write_obj(&mesh, w)
    })
    .map_err(|e| Failure(format!("{}: {e}", a.output.display())))?;
    let r = Report {
        input: a.input.clone(),
        output: a.output.clone(),
        triangles: mesh.triangles.len(),
        vertices: mesh.positions.len(),
        file_bytes: std::fs::metadata(&a.output).map_or(0, |m| m.len()),
        seconds: start.elapsed().as_secs_f64(),
        displacement: displaced,
    };
    if a.json {
        print_json(&r);
    } else {
        eprintln!(
            "wrote {}: {} triangles ({} displaced into {}), {} bytes, {:.2} s",
            r.output.display(),
            r.triangles,
            displaced.displaced,
            displaced.triangles,
            r.file_bytes,
            r.seconds
        );
    }
    Ok(())
}
