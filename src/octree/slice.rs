//! File slices: the payload of one slice of an `.esvo` file (paper §7), encoded from and
//! decoded into a [`VoxelTree`] over the voxels of its node level.
//!
//! A slice holds one level of one cubic region: for each voxel of its node level inside its
//! cube (in Morton order, known from the ancestor slices), whether it is split, and for split
//! voxels their children's valid and contour masks, contours and colours/normals. It stores no
//! positions and no pointers. [`super::file`] arranges slices into a file (header, directory,
//! payloads); docs/FORMAT.md documents the payload bytes.

use crate::dxt::DxtBlock;

use super::file::{FormatError, SliceInfo, NONE};
use super::tree::{AttributeKind, TreeNode, VoxelTree};
use super::MAX_LEVELS;

/// A voxel of a slice's node level, as its parents define it.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Voxel {
    /// Tree node of the parent (`NONE` for the root voxel).
    pub(crate) parent: u32,
    pub(crate) slot: u32,
    pub(crate) xyz: [u32; 3],
}

pub(crate) fn morton(level: u32, xyz: [u32; 3]) -> u128 {
    let mut m = 0u128;
    for b in (0..level).rev() {
        for (a, c) in xyz.iter().enumerate() {
            m |= ((*c as u128 >> b) & 1) << (3 * b + a as u32);
        }
    }
    m << (3 * (MAX_LEVELS - level))
}

pub(super) fn child_voxel(v: &Voxel, node: u32, c: u32) -> Voxel {
    Voxel {
        parent: node,
        slot: c,
        xyz: [
            2 * v.xyz[0] + (c & 1),
            2 * v.xyz[1] + (c >> 1 & 1),
            2 * v.xyz[2] + (c >> 2 & 1),
        ],
    }
}

pub(super) fn node_of(tree: &VoxelTree, v: &Voxel) -> Option<u32> {
    if v.parent == NONE {
        (!tree.nodes.is_empty()).then_some(0)
    } else {
        tree.child_node(v.parent, v.slot)
    }
}

/// Payload bytes of the slice over `voxels`.
pub(super) fn payload_bytes(tree: &VoxelTree, voxels: &[Voxel]) -> usize {
    let mut split = 0usize;
    let mut words = 0usize;
    let mut group_parent = NONE - 1;
    let per_value = 2 - tree.uniform_color.is_some() as usize;
    let block = 2 + 2 * per_value;
    // DXT: texels of the current sibling group.
    let mut texels = 0usize;
    for v in voxels {
        if v.parent != group_parent {
            group_parent = v.parent;
            words += block * texels.div_ceil(16);
            texels = 0;
        }
        if let Some(n) = node_of(tree, v) {
            let node = tree.nodes[n as usize];
            split += 1;
            words += node.contour_mask.count_ones() as usize;
            match tree.attributes {
                AttributeKind::None => {}
                AttributeKind::Raw => words += per_value * node.valid.count_ones() as usize,
                AttributeKind::Dxt => texels += node.valid.count_ones() as usize,
            }
        }
    }
    words += block * texels.div_ceil(16);
    4 * (voxels.len().div_ceil(32) + split.div_ceil(2) + words)
}

pub(super) fn encode_slice(tree: &VoxelTree, voxels: &[Voxel], next: &mut Vec<Voxel>) -> Vec<u32> {
    let mut split_bits = vec![0u32; voxels.len().div_ceil(32)];
    let mut masks = Vec::new();
    let mut contours = Vec::new();
    let mut attrs = Vec::new();
    let mut group_parent = NONE - 1;
    // DXT: the current sibling group's texels in the tree's stream.
    let mut group_texels: Option<(usize, usize)> = None;
    let skip = 2 * tree.uniform_color.is_some() as usize;
    let flush = |group: &mut Option<(usize, usize)>, attrs: &mut Vec<u32>| {
        if let Some((first, end)) = group.take() {
            for b in &tree.dxt[first / 16..end.div_ceil(16)] {
                // Normals only (dwords 2..6) in a tree of one colour.
                attrs.extend_from_slice(&b.0[skip..]);
            }
        }
    };
    for (j, v) in voxels.iter().enumerate() {
        if v.parent != group_parent {
            group_parent = v.parent;
            flush(&mut group_texels, &mut attrs);
        }
        let Some(n) = node_of(tree, v) else { continue };
        let node = tree.nodes[n as usize];
        split_bits[j / 32] |= 1 << (j % 32);
        masks.push(node.valid as u16 | (node.contour_mask as u16) << 8);
        let c0 = node.first_contour as usize;
        contours
            .extend_from_slice(&tree.contours[c0..c0 + node.contour_mask.count_ones() as usize]);
        match tree.attributes {
            AttributeKind::None => {}
            AttributeKind::Raw => {
                for i in 0..node.valid.count_ones() as usize {
                    if tree.uniform_color.is_none() {
                        attrs.push(tree.colors[node.attr as usize + i]);
                    }
                    attrs.push(tree.normals[node.attr as usize + i]);
                }
            }
            AttributeKind::Dxt => {
                let end = node.attr as usize + node.valid.count_ones() as usize;
                let first = group_texels.map_or(node.attr as usize, |g| g.0);
                group_texels = Some((first, end));
            }
        }
        for c in 0..8 {
            if node.valid >> c & 1 != 0 {
                next.push(child_voxel(v, n, c));
            }
        }
    }
    flush(&mut group_texels, &mut attrs);
    let mut out = split_bits;
    out.extend(
        masks
            .chunks(2)
            .map(|p| p[0] as u32 | (*p.get(1).unwrap_or(&0) as u32) << 16),
    );
    out.extend(contours);
    out.extend(attrs);
    out
}

pub(super) fn has_split(tree: &VoxelTree, voxels: &[Voxel]) -> bool {
    voxels.iter().any(|v| node_of(tree, v).is_some())
}

/// The error of slice `id`: `what` is wrong with it.
pub(crate) fn slice_error(id: u32, si: &SliceInfo, what: String) -> FormatError {
    FormatError::Slice {
        id,
        level: si.node_level,
        offset: si.offset,
        what,
    }
}

/// Decode one slice over its voxels into `tree`, appending the next level's voxels.
pub(super) fn decode_slice(
    b: &[u8],
    id: u32,
    si: &SliceInfo,
    voxels: &[Voxel],
    tree: &mut VoxelTree,
    next: &mut Vec<Voxel>,
) -> Result<(), FormatError> {
    let fail = |what: String| slice_error(id, si, what);
    // The directory check guarantees offset + len ≤ file length (no overflow).
    let bytes = b
        .get(si.offset as usize..si.offset as usize + si.len as usize)
        .ok_or_else(|| fail("payload outside the file".into()))?;
    decode_slice_payload(bytes, id, si, voxels, tree, Some(next))
}

/// Decode slice `id` from its payload `bytes` (checksum first) over its `voxels` (its node
/// level's voxels in Morton order, as its ancestors define them) into `tree`, appending the next
/// level's voxels (unless `next` is `None`): the reader of whole files and of streamed slices.
pub(crate) fn decode_slice_payload(
    bytes: &[u8],
    id: u32,
    si: &SliceInfo,
    voxels: &[Voxel],
    tree: &mut VoxelTree,
    mut next: Option<&mut Vec<Voxel>>,
) -> Result<(), FormatError> {
    let fail = |what: String| slice_error(id, si, what);
    if crc32fast::hash(bytes) != si.crc {
        return Err(fail("checksum mismatch".into()));
    }
    if voxels.len() != si.node_count as usize {
        return Err(fail(format!(
            "directory says {} voxels, its parents define {}",
            si.node_count,
            voxels.len()
        )));
    }
    let words: Vec<u32> = bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let nbits = voxels.len().div_ceil(32);
    if words.len() < nbits {
        return Err(fail("payload shorter than its split bits".into()));
    }
    let split: Vec<usize> = (0..voxels.len())
        .filter(|&j| words[j / 32] >> (j % 32) & 1 != 0)
        .collect();
    if !voxels.len().is_multiple_of(32) && words[nbits - 1] >> (voxels.len() % 32) != 0 {
        return Err(fail("split bits set past the last voxel".into()));
    }
    let mut pos = nbits + split.len().div_ceil(2);
    if words.len() < pos {
        return Err(fail("payload shorter than its masks".into()));
    }
    let mask_of = |k: usize| (words[nbits + k / 2] >> (16 * (k % 2))) as u16;
    if split.len() % 2 == 1 && words[pos - 1] >> 16 != 0 {
        return Err(fail("padding of the mask words not zero".into()));
    }
    let take = |pos: &mut usize, n: usize| -> Result<std::ops::Range<usize>, FormatError> {
        let r = *pos..*pos + n;
        if r.end > words.len() {
            return Err(fail(format!(
                "payload ends inside its data (needs word {})",
                r.end
            )));
        }
        *pos = r.end;
        Ok(r)
    };
    // Contours of all split voxels come first, then their attributes.
    let contour_words: usize = (0..split.len())
        .map(|k| (mask_of(k) >> 8).count_ones() as usize)
        .sum();
    let mut cpos = pos;
    pos += contour_words;
    if pos > words.len() {
        return Err(fail("payload ends inside its contours".into()));
    }
    let mut group_parent = NONE - 1;
    // DXT: the texels of the current sibling group so far; its blocks follow its last node.
    let mut group_texels = 0usize;
    let size = if tree.uniform_color.is_some() { 4 } else { 6 };
    let read_blocks =
        |pos: &mut usize, texels: usize, tree: &mut VoxelTree| -> Result<(), FormatError> {
            if tree.attributes != AttributeKind::Dxt {
                return Ok(());
            }
            for _ in 0..texels.div_ceil(16) {
                let mut block = DxtBlock::default();
                block.0[6 - size..].copy_from_slice(&words[take(pos, size)?]);
                tree.dxt.push(block);
            }
            Ok(())
        };
    for (k, &j) in split.iter().enumerate() {
        let v = voxels[j];
        let m = mask_of(k);
        let (valid, cmask) = (m as u8, (m >> 8) as u8);
        if valid == 0 || cmask & !valid != 0 {
            return Err(fail(format!(
                "voxel {j}: valid mask {valid:#04x}, contour mask {cmask:#04x} inconsistent"
            )));
        }
        if v.parent != group_parent {
            group_parent = v.parent;
            read_blocks(&mut pos, group_texels, tree)?;
            group_texels = 0;
        }
        let n = tree.nodes.len() as u32;
        if v.parent != NONE {
            let p = &mut tree.nodes[v.parent as usize];
            if p.nonleaf == 0 {
                p.first_child = n;
            }
            p.nonleaf |= 1 << v.slot;
        }
        let mut node = TreeNode {
            valid,
            nonleaf: 0,
            contour_mask: cmask,
            first_child: 0,
            first_contour: tree.contours.len() as u32,
            attr: 0,
        };
        let r = take(&mut cpos, cmask.count_ones() as usize)?;
        tree.contours.extend_from_slice(&words[r]);
        match tree.attributes {
            AttributeKind::None => {}
            AttributeKind::Raw if tree.uniform_color.is_some() => {
                node.attr = tree.normals.len() as u32;
                let r = take(&mut pos, valid.count_ones() as usize)?;
                tree.normals.extend_from_slice(&words[r]);
            }
            AttributeKind::Raw => {
                node.attr = tree.normals.len() as u32;
                let r = take(&mut pos, 2 * valid.count_ones() as usize)?;
                for pair in words[r].chunks_exact(2) {
                    tree.colors.push(pair[0]);
                    tree.normals.push(pair[1]);
                }
            }
            AttributeKind::Dxt => {
                node.attr = (16 * tree.dxt.len() + group_texels) as u32;
                group_texels += valid.count_ones() as usize;
            }
        }
        tree.nodes.push(node);
        if let Some(next) = next.as_deref_mut() {
            for c in 0..8 {
                if valid >> c & 1 != 0 {
                    next.push(child_voxel(&v, n, c));
                }
            }
        }
    }
    read_blocks(&mut pos, group_texels, tree)?;
    if pos != words.len() {
        return Err(fail(format!(
            "{} bytes of payload left over",
            4 * (words.len() - pos)
        )));
    }
    Ok(())
}
