//! `esvo diff`: flags into [`esvo::compare::Thresholds`], the report printed.

use std::path::PathBuf;

use esvo::compare::{diff_files, Thresholds};

use crate::{outln, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    a: PathBuf,
    /// The reference.
    b: PathBuf,
    /// Write the FLIP heat map (magma) of a PNG pair here.
    #[arg(short, long)]
    output: Option<PathBuf>,
    #[arg(long)]
    max_flip_mean: Option<f64>,
    #[arg(long)]
    max_flip_p99: Option<f64>,
    /// Largest fraction of pixels where exactly one side hits.
    #[arg(long)]
    max_hit_mismatch: Option<f64>,
    /// Largest relative depth error (p99 over pixels both hit).
    #[arg(long)]
    max_depth_error: Option<f64>,
    /// World size of a leaf voxel, to report depth errors in voxels.
    #[arg(long)]
    leaf_voxel: Option<f32>,
    #[arg(long)]
    json: bool,
}

/// Whether every threshold holds.
pub fn run(a: Args) -> Result<bool, Failure> {
    let t = Thresholds {
        max_flip_mean: a.max_flip_mean,
        max_flip_p99: a.max_flip_p99,
        max_hit_mismatch: a.max_hit_mismatch,
        max_depth_error: a.max_depth_error,
    };
    let r = diff_files(&a.a, &a.b, a.output.as_deref(), &t, a.leaf_voxel)
        .map_err(|e| Failure(e.to_string()))?;
    if a.json {
        print_json(&r);
        return Ok(r.pass);
    }
    if let Some(p) = &r.png {
        let p = &p.diff;
        outln!(
            "FLIP mean {:.4}, p50 {:.4}, p90 {:.4}, p99 {:.4}, max {:.4}; PSNR {:.2} dB",
            p.flip_mean,
            p.flip_p50,
            p.flip_p90,
            p.flip_p99,
            p.flip_max,
            p.psnr
        );
    }
    if let Some(x) = &r.aux {
        let x = &x.diff;
        outln!("hit mismatch {:.5} ({} of {} pixels hit in A, {} in B); relative depth error p50 {:.2e}, p99 {:.2e}, max {:.2e}", x.hit_mismatch, x.hits_a, x.pixels, x.hits_b, x.depth_error_p50, x.depth_error_p99, x.depth_error_max);
        if let (Some(p50), Some(p99)) = (x.depth_voxels_p50, x.depth_voxels_p99) {
            outln!("depth error in leaf voxels: p50 {p50:.3}, p99 {p99:.3}");
        }
        if let Some(n) = x.normal_error_p99 {
            outln!("normal angle error p99 {n:.2} degrees");
        }
        if let Some(sv) = x.same_voxel {
            outln!("same voxel on {:.4}% of pixels both hit", sv * 100.0);
        }
    }
    for f in &r.failures {
        eprintln!("esvo: check failed: {f}");
    }
    Ok(r.pass)
}
