//! What is in an octree: the numbers of `esvo inspect` (the paper's table 2 and figure 24).

use super::block::Octree;
use super::file::EsvoFile;

/// One level of the report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LevelStats {
    pub level: u32,
    pub voxels: u64,
    pub nonleaf: u64,
    pub leaves: u64,
    pub contours: u64,
    /// Slice payload bytes that define this level's voxels (stored in the slices of node level
    /// `level - 1`).
    pub bytes: u64,
    /// log2 of the average branching factor from the level above (the paper's figure 24).
    pub local_dimension: f64,
}

/// Slice sizes.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SliceStats {
    pub count: usize,
    pub min_bytes: u64,
    pub median_bytes: u64,
    pub max_bytes: u64,
}

/// The whole report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub version: u32,
    pub levels: u32,
    pub attributes: &'static str,
    pub contours: bool,
    pub world_min: [f64; 3],
    pub world_size: f64,
    pub voxels: u64,
    pub file_bytes: u64,
    /// Bytes of the fully loaded in-memory octree (all blocks with headers, padding, far
    /// pointers and attachments).
    pub bytes: u64,
    pub bytes_per_voxel: f64,
    pub blocks: usize,
    pub slices: SliceStats,
    pub checksums: &'static str,
    pub per_level: Vec<LevelStats>,
}

/// Gather the report of a decoded file and its laid-out octree.
pub fn report(file: &EsvoFile, octree: &Octree) -> Report {
    let counts = file.tree.level_counts();
    let mut per_level = Vec::new();
    let mut prev = 1u64;
    for c in &counts {
        let bytes = file
            .slices
            .iter()
            .filter(|s| s.node_level + 1 == c.level)
            .map(|s| s.len as u64)
            .sum();
        let local_dimension = if c.voxels > 0 && prev > 0 {
            (c.voxels as f64 / prev as f64).log2()
        } else {
            0.0
        };
        per_level.push(LevelStats {
            level: c.level,
            voxels: c.voxels,
            nonleaf: c.nonleaf,
            leaves: c.leaves,
            contours: c.contours,
            bytes,
            local_dimension,
        });
        prev = c.nonleaf;
    }
    let voxels: u64 = counts.iter().map(|c| c.voxels).sum();
    let mut sizes: Vec<u64> = file.slices.iter().map(|s| s.len as u64).collect();
    sizes.sort_unstable();
    let slices = SliceStats {
        count: sizes.len(),
        min_bytes: sizes.first().copied().unwrap_or(0),
        median_bytes: sizes.get(sizes.len() / 2).copied().unwrap_or(0),
        max_bytes: sizes.last().copied().unwrap_or(0),
    };
    Report {
        version: file.header.version,
        levels: file.header.levels,
        attributes: file.header.attributes.name(),
        contours: file.tree.has_contours(),
        world_min: file.header.transform.min,
        world_size: file.header.transform.size,
        voxels,
        file_bytes: file.file_bytes,
        bytes: octree.bytes(),
        bytes_per_voxel: if voxels > 0 {
            octree.bytes() as f64 / voxels as f64
        } else {
            0.0
        },
        blocks: octree.blocks.len(),
        slices,
        checksums: "ok",
        per_level,
    }
}
