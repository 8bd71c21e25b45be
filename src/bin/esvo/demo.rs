//! `esvo demo`: [`esvo::demo::run`] and its table.

use std::path::PathBuf;

use crate::{outln, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    /// Folder for the scene, the octree, the images and the diffs.
    #[arg(short, long, default_value = "esvo-demo")]
    output: PathBuf,
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let r = esvo::demo::run(&a.output)?;
    if let Some(e) = &r.vulkan_skipped {
        eprintln!("note: Vulkan ray caster skipped: {e}");
    }
    if a.json {
        print_json(&r);
        return Ok(());
    }
    outln!(
        "esvo demo: {} triangles -> {} voxels at level {} in {:.2} s ({} bytes), images in {}",
        r.triangles,
        r.voxels,
        r.levels,
        r.build_seconds,
        r.bytes,
        r.output.display()
    );
    outln!("{:<12} {:>10}", "renderer", "Mrays/s");
    let m = &r.mrays_per_s;
    for (name, v) in [
        ("cpu", Some(m.cpu)),
        ("cpu-scalar", Some(m.cpu_scalar)),
        ("vulkan", m.vulkan),
    ] {
        if let Some(v) = v {
            outln!("{name:<12} {v:>10.2}");
        }
    }
    outln!("{:<12} {:>10.2}", "triangles", m.triangles);
    outln!(
        "voxels (cpu) against triangles: FLIP mean {:.4}, hit mismatch {:.4}, depth error p99 {:.3} leaf voxels",
        r.flip_mean,
        r.hit_mismatch,
        r.depth_error_p99_voxels.unwrap_or(f64::NAN)
    );
    outln!(
        "cpu against cpu-scalar: same voxel on {:.2}% of pixels both hit",
        r.cpu_vs_scalar_same_voxel.unwrap_or(0.0) * 100.0
    );
    if let (Some(dev), Some(mismatch)) = (&r.vulkan_device, r.vulkan_vs_cpu_hit_mismatch) {
        outln!(
            "vulkan ({dev}, Mrays/s from kernel time) against cpu: same voxel on {:.2}% of pixels both hit, hit mismatch {:.4}",
            r.vulkan_vs_cpu_same_voxel.unwrap_or(0.0) * 100.0,
            mismatch
        );
    }
    Ok(())
}
