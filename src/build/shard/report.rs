//! The `--json` reports of the plan, shard and merge steps.

use std::path::PathBuf;

use serde::Serialize;

/// What `esvo build --plan` did (its `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct PlanReport {
    pub plan: PathBuf,
    pub plan_id: String,
    pub triangles: u64,
    pub levels: u32,
    pub shards: u32,
    /// Slices the plan built (the top of the tree).
    pub top_slices: u32,
    /// Slices left to the shards.
    pub planned_slices: u32,
    /// Per shard: its slices, estimated work (part of the whole build, 0..1).
    pub shard_slices: Vec<u32>,
    pub shard_work: Vec<f64>,
    /// Per shard: the triangles in its subset file (what it reads instead of the mesh).
    pub shard_triangles: Vec<u32>,
    /// Largest shard's estimated work over the mean (1 = even).
    pub imbalance: f64,
    /// Bytes written to the plan folder.
    pub bytes: u64,
    pub seconds: f64,
    pub cpu_seconds: f64,
    pub peak_rss_bytes: u64,
}

/// What `esvo build --plan DIR --shard I/K` did (its `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct ShardReport {
    pub plan: PathBuf,
    pub shard: u32,
    pub shards: u32,
    pub output: PathBuf,
    /// Planned slices the shard was given.
    pub planned_slices: u32,
    /// Triangles it read (its subset of the mesh) and the size of that file.
    pub triangles: u32,
    pub triangles_bytes: u64,
    /// Slices built (the planned ones and all below them).
    pub slices: u64,
    pub voxels: u64,
    /// Output bytes of its slices as the file stores them.
    pub output_bytes: u64,
    /// Size of its part file.
    pub bytes: u64,
    /// Build data it spilled (its own temporary file).
    pub build_data_bytes: u64,
    pub seconds: f64,
    pub cpu_seconds: f64,
    pub peak_rss_bytes: u64,
}

/// What `esvo build --plan DIR --merge` did (its `--json`).
#[derive(Clone, Debug, Serialize)]
pub struct MergeReport {
    pub plan: PathBuf,
    pub output: PathBuf,
    pub shards: u32,
    pub voxels: u64,
    /// Size of the file written.
    pub file_bytes: u64,
    /// Slices joined (the plan's and the shards').
    pub slices: u64,
    /// Bytes read from the plan folder's part files.
    pub part_bytes: u64,
    pub seconds: f64,
    pub cpu_seconds: f64,
    pub peak_rss_bytes: u64,
}
