//! Decoding a slice payload straight into its block: one pass over the payload writes the
//! descriptors, far-pointer slots and page headers of the node area, then the pools are copied
//! (contours and raw values verbatim, DXT blocks to their node-area units). No intermediate
//! [`VoxelTree`](crate::octree::VoxelTree), no per-node allocation, no sort: the words are the
//! same as [`layout_slice_block`](crate::octree::block::layout_slice_block) lays out from the
//! decoded tree (a test checks it), and the payload is checked as strictly as
//! [`decode_slice_payload`](crate::octree::file::decode_slice_payload) checks it.

use crate::octree::block::{node_align, LayoutError, BLOCK_INFO_DWORDS, MAX_BLOCK_DWORDS};
use crate::octree::file::{FormatError, SliceInfo};
use crate::octree::{attach, AttributeKind, MAX_CONTOUR_PTR, PAGE_DWORDS};

use super::{cmp_morton, NodeRec, NONE};

/// A slice's block laid out at address 0 (everything in it is block-relative, so it can be
/// copied to any page-aligned address), and what linking it into its parent needs.
#[derive(Default)]
pub(super) struct SliceBlock {
    pub(super) words: Vec<u32>,
    /// End of the node area (the BlockInfo's address).
    pub(super) node_end: u32,
    /// The first descriptor (the root's, for the root slice).
    pub(super) first_desc: Option<u32>,
    /// The nodes with a far-pointer slot (whose children can come from a child slice), in
    /// Morton order, with block-relative addresses.
    pub(super) nodes: Vec<NodeRec>,
    /// Per sibling group: the parent node (index in the parent run), the group's address and
    /// the parent's new non-leaf mask.
    pub(super) links: Vec<(u32, u32, u8)>,
}

/// Reusable buffers of one decoder.
#[derive(Default)]
pub(super) struct Scratch {
    /// (descriptor address, offset in the contour pool)
    contour_refs: Vec<(u32, u32)>,
    /// DXT: (node-area unit, payload word of the block); raw: (qword slot, first value pair).
    attr_refs: Vec<(u32, u32)>,
}

fn align_up(x: usize, a: usize) -> usize {
    x.div_ceil(a) * a
}

/// Decode slice `id` (directory entry `si`) from its payload words `w` (checksum already
/// checked) into `out`. `parents` is the parent slice's run of nodes inside `si`'s cube (their
/// valid children are this slice's voxels, in Morton order; ignored for the root slice), `kids`
/// the slice's child slices (their cubes decide which nodes get a far-pointer slot).
#[allow(clippy::too_many_arguments)]
pub(super) fn decode_block(
    id: u32,
    si: &SliceInfo,
    w: &[u32],
    parents: &[NodeRec],
    kids: &[SliceInfo],
    attributes: AttributeKind,
    scratch: &mut Scratch,
    out: &mut SliceBlock,
) -> Result<(), String> {
    let fail = |what: String| {
        FormatError::Slice {
            id,
            level: si.node_level,
            offset: si.offset,
            what,
        }
        .to_string()
    };
    // The voxels: the root voxel, or the valid children of the parent nodes.
    let root = [NodeRec {
        xyz: [0; 3],
        valid: 1,
        desc: NONE,
        slot: NONE,
    }];
    let groups: &[NodeRec] = if id == 0 { &root } else { parents };
    let voxels: u64 = groups.iter().map(|p| p.valid.count_ones() as u64).sum();
    if voxels != si.node_count as u64 {
        return Err(fail(format!(
            "directory says {} voxels, its parents define {voxels}",
            si.node_count
        )));
    }
    let voxels = voxels as usize;
    let nbits = voxels.div_ceil(32);
    if w.len() < nbits {
        return Err(fail("payload shorter than its split bits".into()));
    }
    if !voxels.is_multiple_of(32) && w[nbits - 1] >> (voxels % 32) != 0 {
        return Err(fail("split bits set past the last voxel".into()));
    }
    let nsplit: usize = w[..nbits].iter().map(|x| x.count_ones() as usize).sum();
    let masks = nbits;
    let mut pos = nbits + nsplit.div_ceil(2);
    if w.len() < pos {
        return Err(fail("payload shorter than its masks".into()));
    }
    if nsplit % 2 == 1 && w[pos - 1] >> 16 != 0 {
        return Err(fail("padding of the mask words not zero".into()));
    }
    // Contours of all split voxels come first, then their attributes.
    let contour_words: usize = w[masks..pos]
        .iter()
        .map(|m| (m & 0xff00_ff00).count_ones() as usize)
        .sum();
    let contours_at = pos;
    pos += contour_words;
    if pos > w.len() {
        return Err(fail("payload ends inside its contours".into()));
    }
    let attrs_at = pos;

    let align = node_align(attributes);
    let child_cube_level = kids.first().map_or(0, |k| k.cube_level);
    let shift = si.node_level - child_cube_level.min(si.node_level);
    out.words.clear();
    out.nodes.clear();
    out.links.clear();
    out.first_desc = None;
    scratch.contour_refs.clear();
    scratch.attr_refs.clear();
    let words = &mut out.words;
    let mut cursor = align;
    let mut j = 0usize; // voxel index
    let mut k = 0usize; // split voxel index
    let mut contour_off = 0u32;
    let mut pairs = 0u32;
    let mut kid = 0usize;
    for (pi, p) in groups.iter().enumerate() {
        let nvalid = p.valid.count_ones() as usize;
        if nvalid == 0 {
            continue;
        }
        let (lo, sh) = (j / 32, j % 32);
        let mut x = w[lo] as u64 >> sh;
        if sh + nvalid > 32 && lo + 1 < nbits {
            x |= (w[lo + 1] as u64) << (32 - sh);
        }
        let bits = x & ((1u64 << nvalid) - 1);
        let first_voxel = j;
        j += nvalid;
        if bits == 0 {
            continue;
        }
        // The split children: child index, voxel index, position, far-pointer slot.
        let mut split = [(0u32, 0usize, [0u32; 3], false); 8];
        let mut n = 0;
        let mut nonleaf = 0u8;
        let mut r = 0;
        for c in 0..8u32 {
            if p.valid >> c & 1 == 0 {
                continue;
            }
            if bits >> r & 1 != 0 {
                let xyz = [
                    2 * p.xyz[0] + (c & 1),
                    2 * p.xyz[1] + (c >> 1 & 1),
                    2 * p.xyz[2] + (c >> 2 & 1),
                ];
                // Nodes and child slices are both in Morton order: a merge finds the cube.
                let cube = xyz.map(|v| v >> shift);
                while kid < kids.len()
                    && cmp_morton(kids[kid].cube, cube) == std::cmp::Ordering::Less
                {
                    kid += 1;
                }
                let slot = kid < kids.len() && kids[kid].cube == cube;
                split[n] = (c, first_voxel + r, xyz, slot);
                n += 1;
                nonleaf |= 1 << c;
            }
            r += 1;
        }
        let nfar = split[..n].iter().filter(|s| s.3).count();
        // Place the group (as the block writer does: never across a page, clear of headers).
        let unit = align_up(2 * n + 2 * nfar, align);
        if cursor.is_multiple_of(PAGE_DWORDS) {
            cursor += align;
        }
        let page_end = (cursor / PAGE_DWORDS + 1) * PAGE_DWORDS;
        if cursor + unit > page_end {
            cursor = page_end + align;
        }
        let addr = cursor;
        cursor += unit;
        if words.len() < cursor {
            words.resize(cursor, 0);
        }
        let mut slot = addr + 2 * n;
        for (i, &(_, voxel, xyz, has_slot)) in split[..n].iter().enumerate() {
            let m = (w[masks + k / 2] >> (16 * (k % 2))) as u16;
            k += 1;
            let (valid, cmask) = (m as u8, (m >> 8) as u8);
            if valid == 0 || cmask & !valid != 0 {
                return Err(fail(format!(
                    "voxel {voxel}: valid mask {valid:#04x}, contour mask {cmask:#04x} inconsistent"
                )));
            }
            let a = addr + 2 * i;
            words[a] = (valid as u32) << 8;
            words[a + 1] = cmask as u32;
            if cmask != 0 {
                scratch.contour_refs.push((a as u32, contour_off));
                contour_off += cmask.count_ones();
            }
            match attributes {
                AttributeKind::None => {}
                AttributeKind::Dxt => {
                    if i % 2 == 0 {
                        if pos + 6 > w.len() {
                            return Err(fail(format!(
                                "payload ends inside its data (needs word {})",
                                pos + 6
                            )));
                        }
                        scratch.attr_refs.push(((a / 4) as u32, pos as u32));
                        pos += 6;
                    }
                }
                AttributeKind::Raw => {
                    let nv = valid.count_ones();
                    if pos + 2 * nv as usize > w.len() {
                        return Err(fail(format!(
                            "payload ends inside its data (needs word {})",
                            pos + 2 * nv as usize
                        )));
                    }
                    scratch.attr_refs.push(((a / 2) as u32, pairs));
                    pairs += nv;
                    pos += 2 * nv as usize;
                }
            }
            if has_slot {
                out.nodes.push(NodeRec {
                    xyz,
                    valid,
                    desc: a as u32,
                    slot: slot as u32,
                });
                slot += 2;
            }
        }
        if id != 0 {
            if p.slot == NONE {
                return Err(format!(
                    "internal: slice {id} has children for a node without a far-pointer slot"
                ));
            }
            out.links.push((pi as u32, addr as u32, nonleaf));
        }
        out.first_desc.get_or_insert(addr as u32);
    }
    if pos != w.len() {
        return Err(fail(format!(
            "{} bytes of payload left over",
            4 * (w.len() - pos)
        )));
    }
    // BlockInfo, attachment table, pools.
    let too_large = || LayoutError::BlockTooLarge { block: 0 }.to_string();
    let node_end = align_up(cursor, 2);
    let info = node_end;
    let mut table: [(u32, usize); 2] = [(0, 0); 2];
    let mut kinds = 0;
    let mut at = align_up(
        info + BLOCK_INFO_DWORDS
            + 2 * ((contour_words > 0) as usize + (attributes != AttributeKind::None) as usize),
        2,
    );
    if contour_words > 0 {
        table[kinds] = (attach::CONTOUR, at);
        kinds += 1;
        at += align_up(contour_words, 2);
    }
    match attributes {
        AttributeKind::None => {}
        AttributeKind::Dxt => {
            table[kinds] = (attach::COLOR_NORMAL_DXT, at);
            kinds += 1;
            at += node_end.div_ceil(4) * 6;
        }
        AttributeKind::Raw => {
            table[kinds] = (attach::COLOR_NORMAL_RAW, at);
            kinds += 1;
            at += align_up(node_end / 2 + 2 * pairs as usize, 2);
        }
    }
    let end = at;
    if end > MAX_BLOCK_DWORDS {
        return Err(too_large());
    }
    words.resize(end, 0);
    for &(kind, pool) in &table[..kinds] {
        match kind {
            attach::CONTOUR => {
                for &(a, off) in &scratch.contour_refs {
                    let ptr = pool + off as usize - a as usize;
                    if ptr > MAX_CONTOUR_PTR as usize {
                        return Err(too_large());
                    }
                    words[a as usize + 1] |= (ptr as u32) << 8;
                }
                words[pool..pool + contour_words]
                    .copy_from_slice(&w[contours_at..contours_at + contour_words]);
            }
            attach::COLOR_NORMAL_DXT => {
                for &(u, src) in &scratch.attr_refs {
                    let (d, s) = (pool + 6 * u as usize, src as usize);
                    words[d..d + 6].copy_from_slice(&w[s..s + 6]);
                }
            }
            _ => {
                for &(s, off) in &scratch.attr_refs {
                    words[pool + s as usize] = off;
                }
                let values = pool + node_end / 2;
                words[values..values + 2 * pairs as usize].copy_from_slice(&w[attrs_at..pos]);
            }
        }
    }
    words[info..info + BLOCK_INFO_DWORDS].copy_from_slice(&[id, id, info as u32, kinds as u32]);
    for (i, &(kind, pool)) in table[..kinds].iter().enumerate() {
        words[info + BLOCK_INFO_DWORDS + 2 * i] = kind;
        words[info + BLOCK_INFO_DWORDS + 2 * i + 1] = (pool - info) as u32;
    }
    let mut page = 0;
    while page < node_end {
        words[page] = (info - page) as u32;
        words[page + 1] = id;
        page += PAGE_DWORDS;
    }
    out.node_end = node_end as u32;
    Ok(())
}
