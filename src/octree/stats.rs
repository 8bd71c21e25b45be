//! What is in an octree: the numbers of `esvo inspect` (the paper's table 2 and figure 24).

use super::block::{node_align, Octree};
use super::file::EsvoFile;
use super::tree::AttributeKind;
use super::PAGE_DWORDS;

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
    /// The one colour (sRGB RGBA8) of every voxel when no per-voxel colours are stored.
    pub uniform_color: Option<[u8; 4]>,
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
    /// Where the in-memory bytes go.
    pub bytes_breakdown: ByteBreakdown,
}

/// The bytes of a laid-out octree by what they hold; the fields sum to [`Octree::bytes`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ByteBreakdown {
    /// Child descriptors (8 bytes each).
    pub descriptors: u64,
    /// Far-pointer slots (8 bytes each).
    pub far_pointers: u64,
    /// Sibling groups (with their far slots) rounded up to the node alignment.
    pub group_padding: u64,
    /// Page headers (the node alignment at the start of every page of a node area).
    pub page_headers: u64,
    /// Node area left empty where a group did not fit in the rest of a page.
    pub page_padding: u64,
    /// Contours (4 bytes each).
    pub contours: u64,
    /// DXT blocks, 16 texels each, a sibling group's texels packed (their normal halves only in
    /// an octree of one colour).
    pub dxt_blocks: u64,
    /// DXT line tables (2 dwords per 32 dwords of node area).
    pub dxt_line_tables: u64,
    /// Raw attributes: the per-slot offsets and the value pairs.
    pub raw: u64,
    /// BlockInfo, attachment tables, pool alignment and padding between blocks.
    pub block_overhead: u64,
}

/// Account for every byte of `octree` (which must be valid).
pub fn byte_breakdown(octree: &Octree) -> ByteBreakdown {
    let mut b = ByteBreakdown::default();
    let Some(root) = octree.root else {
        b.block_overhead = octree.bytes();
        return b;
    };
    let align = node_align(octree.attributes) as u64;
    // Dwords per DXT unit and per raw value: normals only in an octree of one colour.
    let (dxt_size, raw_size) = if octree.uniform_color.is_some() {
        (4, 1)
    } else {
        (6, 2)
    };
    let (mut descriptors, mut far, mut padding, mut contours) = (0u64, 0u64, 0u64, 0u64);
    let (mut texel_units, mut valid) = (0u64, 0u64);
    // Sibling groups: the root alone, then each descriptor's non-leaf children.
    let mut groups = vec![(root, 1u32)];
    while let Some((group, k)) = groups.pop() {
        let mut nfar = 0;
        for i in 0..k {
            let addr = group + 2 * i;
            let d = octree.descriptor(addr);
            descriptors += 1;
            contours += d.contour_mask().count_ones() as u64;
            valid += d.valid_mask().count_ones() as u64;
            if d.nonleaf_mask() != 0 {
                nfar += d.far() as u64;
                groups.push((octree.child_group(addr), d.nonleaf_mask().count_ones()));
            }
        }
        let used = 2 * k as u64 + 2 * nfar;
        far += nfar;
        padding += used.div_ceil(align) * align - used;
        let texels: u64 = (0..k)
            .map(|i| octree.descriptor(group + 2 * i).valid_mask().count_ones() as u64)
            .sum();
        texel_units += texels.div_ceil(16);
    }
    let mut node_area = 0;
    let mut headers = 0;
    let mut dxt_pool = 0;
    let mut raw_slots = 0;
    for block in &octree.blocks {
        let area = (block.node_end - block.start) as u64;
        node_area += area;
        headers += area.div_ceil(PAGE_DWORDS as u64) * align;
        dxt_pool += 2 * area.div_ceil(super::block::DXT_LINE_DWORDS as u64);
        raw_slots += area / 2;
    }
    b.descriptors = 8 * descriptors;
    b.far_pointers = 8 * far;
    b.group_padding = 4 * padding;
    b.page_headers = 4 * headers;
    b.page_padding =
        4 * node_area - b.descriptors - b.far_pointers - b.group_padding - b.page_headers;
    b.contours = 4 * contours;
    match octree.attributes {
        AttributeKind::None => {}
        AttributeKind::Dxt => {
            b.dxt_blocks = 4 * dxt_size * texel_units;
            b.dxt_line_tables = 4 * dxt_pool;
        }
        AttributeKind::Raw => {
            b.raw = 4 * (raw_slots + raw_size * valid);
        }
    }
    let counted = b.descriptors
        + b.far_pointers
        + b.group_padding
        + b.page_headers
        + b.page_padding
        + b.contours
        + b.dxt_blocks
        + b.dxt_line_tables
        + b.raw;
    b.block_overhead = octree.bytes() - counted;
    b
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
        uniform_color: file.header.uniform_color,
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
        bytes_breakdown: byte_breakdown(octree),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{generate, ShapeOptions, Sphere};
    use glam::DVec3;

    #[test]
    fn the_breakdown_accounts_for_every_byte() {
        let sphere = Sphere {
            center: DVec3::splat(0.5),
            radius: 0.3,
        };
        for attributes in [AttributeKind::None, AttributeKind::Dxt, AttributeKind::Raw] {
            for (contours, uniform) in [(false, false), (true, false), (true, true)] {
                let mut tree = generate(
                    &sphere,
                    ShapeOptions {
                        attributes,
                        contours,
                        ..ShapeOptions::new(7)
                    },
                );
                if uniform {
                    tree.make_uniform([1, 2, 3, 255]);
                }
                let o = crate::octree::layout(&tree, Default::default()).unwrap();
                let b = byte_breakdown(&o);
                let what = format!("{attributes:?} contours {contours} uniform {uniform}");
                assert_eq!(b.descriptors, 8 * tree.nodes.len() as u64);
                assert_eq!(b.contours, 4 * tree.contours.len() as u64);
                // Independently of the breakdown: each block's BlockInfo and attachment table
                // (what `block_overhead` must hold besides alignment), and the extent of each
                // attachment pool, from the table's offsets to the next pool or the block end
                // (what the counted attachment bytes must fill up to alignment).
                let (mut meta, mut slack) = (0u64, 0u64);
                let mut extent = std::collections::BTreeMap::<u32, u64>::new();
                for blk in &o.blocks {
                    let info = blk.node_end as usize;
                    let n = o.words[info + 3] as usize;
                    meta += 4 * (4 + 2 * n as u64);
                    slack += 4 * 8 * (n as u64 + 1);
                    let mut pools: Vec<(u32, usize)> = (0..n)
                        .map(|j| {
                            (
                                o.words[info + 4 + 2 * j],
                                info + o.words[info + 5 + 2 * j] as usize,
                            )
                        })
                        .collect();
                    pools.sort_by_key(|p| p.1);
                    let end = (blk.start + blk.len) as usize;
                    for (k, &(kind, at)) in pools.iter().enumerate() {
                        let to = pools.get(k + 1).map_or(end, |p| p.1);
                        *extent.entry(kind).or_default() += 4 * (to - at) as u64;
                    }
                }
                let near = |pool: u64, counted: u64| counted <= pool && pool - counted <= slack;
                let ext = |kinds: &[u32]| {
                    kinds
                        .iter()
                        .map(|k| extent.get(k).copied().unwrap_or(0))
                        .sum::<u64>()
                };
                assert!(
                    near(ext(&[6]), b.contours),
                    "{what}: contour pool {} for {}",
                    ext(&[6]),
                    b.contours
                );
                assert!(
                    near(ext(&[1, 2]), b.dxt_blocks + b.dxt_line_tables),
                    "{what}: DXT pool {} for {}",
                    ext(&[1, 2]),
                    b.dxt_blocks + b.dxt_line_tables
                );
                assert!(
                    near(ext(&[3, 5]), b.raw),
                    "{what}: raw pool {} for {}",
                    ext(&[3, 5]),
                    b.raw
                );
                assert!(
                    b.block_overhead >= meta && b.block_overhead - meta <= slack,
                    "{what}: block overhead {} for {meta} bytes of BlockInfo and tables",
                    b.block_overhead
                );
                let block_bytes = if uniform { 16 } else { 24 };
                assert_eq!(b.dxt_blocks, block_bytes * tree.dxt.len() as u64);
            }
        }
    }
}

/// The `--json` object of `esvo inspect` (docs/CLI.md): the [`Report`], and with `--slices`
/// the slice directory.
#[derive(Clone, Debug, serde::Serialize)]
pub struct InspectReport {
    #[serde(flatten)]
    pub report: Report,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub slice_list: Option<Vec<crate::octree::file::SliceInfo>>,
}
