//! Decoding a slice payload straight into its block: one pass over the payload writes the
//! descriptors, far-pointer slots and page headers of the node area (and, for DXT, the line
//! table), then the pools are copied (contours, raw values and DXT blocks verbatim: the payload
//! stores each sibling group's blocks after its last node, in the order the block lays out its
//! groups, which is the order of the block's packed DXT pool). No intermediate
//! [`VoxelTree`](crate::octree::VoxelTree), no per-node allocation, no sort: the words are the
//! same as [`layout_slice_block`](crate::octree::block::layout_slice_block) lays out from the
//! decoded tree (a test checks it), and the payload is checked as strictly as
//! [`decode_slice_payload`](crate::octree::file::decode_slice_payload) checks it.

use crate::octree::block::{
    node_align, LayoutError, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS, DXT_SLOT_GROUP, DXT_SLOT_NEXT,
    MAX_BLOCK_DWORDS,
};
use crate::octree::file::{FormatError, SliceInfo};
use crate::octree::{attach, AttributeKind, MAX_CONTOUR_PTR, PAGE_DWORDS};

use super::{cmp_morton, NodeRec};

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
    /// Raw: (qword slot, first value).
    attr_refs: Vec<(u32, u32)>,
    /// DXT: the line table (per [`DXT_LINE_DWORDS`] node-area dwords the texel stream position
    /// at the line's start, and a 2-bit code per qword slot).
    dxt_lines: Vec<u32>,
    /// The nodes with a slot (copied to the block's exact-size list at the end).
    nodes: Vec<NodeRec>,
}

/// Set bits of a mask (a table: the default x86-64 target has no popcount instruction).
fn pop(m: u8) -> usize {
    const POP: [u8; 256] = {
        let mut t = [0u8; 256];
        let mut i = 0;
        while i < 256 {
            t[i] = (i as u32).count_ones() as u8;
            i += 1;
        }
        t
    };
    POP[m as usize] as usize
}

/// Child `c` of the voxel at `xyz`.
fn child_xyz(xyz: [u32; 3], c: u32) -> [u32; 3] {
    [
        2 * xyz[0] + (c & 1),
        2 * xyz[1] + (c >> 1 & 1),
        2 * xyz[2] + (c >> 2 & 1),
    ]
}

fn align_up(x: usize, a: usize) -> usize {
    x.div_ceil(a) * a
}

/// Decode slice `id` (directory entry `si`) from its payload words `w` (checksum already
/// checked) into `out`. `parents` is the parent slice's run of nodes inside `si`'s cube (their
/// valid children are this slice's voxels, in Morton order; ignored for the root slice), `kids`
/// the slice's child slices (their cubes decide which nodes get a far-pointer slot); `uniform`:
/// the octree has one colour (its attributes are normals only).
#[allow(clippy::too_many_arguments)]
pub(super) fn decode_block(
    id: u32,
    si: &SliceInfo,
    w: &[u32],
    parents: &[NodeRec],
    kids: &[SliceInfo],
    attributes: AttributeKind,
    uniform: bool,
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
    let root = [NodeRec::new([0; 3], 1, 0, 2)];
    let groups: &[NodeRec] = if id == 0 { &root } else { parents };
    let voxels: u64 = groups.iter().map(|p| pop(p.valid()) as u64).sum();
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
        .map(|m| pop((m >> 8) as u8) + pop((m >> 24) as u8))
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
    scratch.nodes.clear();
    scratch.attr_refs.clear();
    scratch.dxt_lines.clear();
    // Dwords of a DXT block in the payload and the pool (the normal half alone with one
    // colour) and of a raw value (colour and normal, or the normal alone).
    let (dxt_size, raw_size) = if uniform { (4usize, 1usize) } else { (6, 2) };
    // DXT: the texel stream position (as the line table counts it), the next line whose start
    // is not written yet, the texels of the current group.
    let (mut texel, mut next_line, mut group_start) = (0u32, 0usize, 0u32);
    let words = &mut out.words;
    let mut cursor = align;
    let mut j = 0usize; // voxel index
    let mut k = 0usize; // split voxel index
    let mut contour_off = 0u32;
    let mut pairs = 0u32;
    let mut kid = 0usize;
    let has_kids = !kids.is_empty();
    for (pi, p) in groups.iter().enumerate() {
        let valid = p.valid() as u32;
        let xyz = p.xyz();
        let nvalid = pop(p.valid());
        if nvalid == 0 {
            continue;
        }
        let (lo, sh) = (j / 32, j % 32);
        let mut x = w[lo] as u64 >> sh;
        if sh + nvalid > 32 && lo + 1 < nbits {
            x |= (w[lo + 1] as u64) << (32 - sh);
        }
        let bits = (x & ((1u64 << nvalid) - 1)) as u32;
        let first_voxel = j;
        j += nvalid;
        if bits == 0 {
            continue;
        }
        // The split children: the split bits deposited onto the valid children.
        let mut nonleaf = 0u32;
        let (mut v, mut b) = (valid, bits);
        while b != 0 {
            let low = v & v.wrapping_neg();
            nonleaf |= low & (b & 1).wrapping_neg();
            b >>= 1;
            v ^= low;
        }
        let n = pop(nonleaf as u8);
        // Which of them get a far-pointer slot: those in a child slice's cube (nodes and
        // child slices are both in Morton order, so a merge finds the cubes).
        let mut slots = 0u32;
        if has_kids {
            let mut m = nonleaf;
            for i in 0..n {
                let c = m.trailing_zeros();
                m &= m - 1;
                let cube = child_xyz(xyz, c).map(|v| v >> shift);
                while kid < kids.len()
                    && cmp_morton(kids[kid].cube, cube) == std::cmp::Ordering::Less
                {
                    kid += 1;
                }
                if kid < kids.len() && kids[kid].cube == cube {
                    slots |= 1 << i;
                }
            }
        }
        let nfar = pop(slots as u8);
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
            let len = (2 * words.len()).max(cursor + 4096);
            words.resize(len, 0);
        }
        let mut slot = addr + 2 * n;
        let mut m = nonleaf;
        for i in 0..n {
            let c = m.trailing_zeros();
            m &= m - 1;
            let m = (w[masks + k / 2] >> (16 * (k % 2))) as u16;
            k += 1;
            let (valid, cmask) = (m as u8, (m >> 8) as u8);
            if valid == 0 || cmask & !valid != 0 {
                let voxel = first_voxel + pop(p.valid() & ((1u8 << c) - 1));
                return Err(fail(format!(
                    "voxel {voxel}: valid mask {valid:#04x}, contour mask {cmask:#04x} inconsistent"
                )));
            }
            let a = addr + 2 * i;
            words[a] = (valid as u32) << 8;
            words[a + 1] = cmask as u32;
            if cmask != 0 {
                scratch.contour_refs.push((a as u32, contour_off));
                contour_off += pop(cmask) as u32;
            }
            match attributes {
                AttributeKind::None => {}
                AttributeKind::Dxt => {
                    // The line table, as the block writer computes it.
                    let (slot, line) = (a / 2, a / DXT_LINE_DWORDS);
                    while next_line <= line {
                        scratch.dxt_lines.extend_from_slice(&[texel, 0]);
                        next_line += 1;
                    }
                    let code = if i == 0 {
                        texel = texel.next_multiple_of(16);
                        group_start = texel;
                        DXT_SLOT_GROUP
                    } else {
                        DXT_SLOT_NEXT
                    };
                    scratch.dxt_lines[2 * line + 1] |= code << (2 * (slot % 16));
                    texel += pop(valid) as u32;
                }
                AttributeKind::Raw => {
                    let nv = pop(valid) as u32;
                    if pos + raw_size * nv as usize > w.len() {
                        return Err(fail(format!(
                            "payload ends inside its data (needs word {})",
                            pos + raw_size * nv as usize
                        )));
                    }
                    scratch.attr_refs.push(((a / 2) as u32, pairs));
                    pairs += nv;
                    pos += raw_size * nv as usize;
                }
            }
            if slots >> i & 1 != 0 {
                scratch.nodes.push(NodeRec::new(
                    child_xyz(xyz, c),
                    valid,
                    a as u32,
                    slot as u32,
                ));
                slot += 2;
            }
        }
        if attributes == AttributeKind::Dxt {
            // The group's blocks follow its last node in the payload.
            let blocks = ((texel - group_start) as usize).div_ceil(16);
            if pos + dxt_size * blocks > w.len() {
                // (The first block that does not fit, as decode_slice_payload reports it.)
                let end = pos + dxt_size * ((w.len() - pos) / dxt_size + 1);
                return Err(fail(format!(
                    "payload ends inside its data (needs word {end})"
                )));
            }
            pos += dxt_size * blocks;
        }
        if id != 0 {
            // (Every node of the parent run has a slot: it lies in this slice's cube.)
            out.links.push((pi as u32, addr as u32, nonleaf as u8));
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
            let lines = node_end.div_ceil(DXT_LINE_DWORDS);
            while next_line < lines {
                scratch.dxt_lines.extend_from_slice(&[texel, 0]);
                next_line += 1;
            }
            table[kinds] = (attach::dxt(uniform), at);
            kinds += 1;
            at += align_up(2 * lines + (pos - attrs_at), 2);
        }
        AttributeKind::Raw => {
            table[kinds] = (attach::raw(uniform), at);
            kinds += 1;
            at += align_up(node_end / 2 + raw_size * pairs as usize, 2);
        }
    }
    let end = at;
    if end > MAX_BLOCK_DWORDS {
        return Err(too_large());
    }
    words.truncate(cursor);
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
            attach::COLOR_NORMAL_DXT | attach::NORMAL_DXT => {
                let t = scratch.dxt_lines.len();
                words[pool..pool + t].copy_from_slice(&scratch.dxt_lines);
                words[pool + t..pool + t + (pos - attrs_at)].copy_from_slice(&w[attrs_at..pos]);
            }
            _ => {
                for &(s, off) in &scratch.attr_refs {
                    words[pool + s as usize] = off;
                }
                let values = pool + node_end / 2;
                words[values..values + raw_size * pairs as usize]
                    .copy_from_slice(&w[attrs_at..pos]);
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
    out.nodes = scratch.nodes.to_vec();
    Ok(())
}
