//! The in-memory octree: blocks of 32-bit words, exactly as the ray casters read them.
//!
//! A block starts on a page boundary. Its node area holds sibling groups of child descriptors,
//! each followed by the far-pointer slots it needs, and a two-dword page header at every 8 KiB
//! boundary (`[offset from the header to the BlockInfo, block index]`). A sibling group never
//! crosses a page. After the node area come the BlockInfo (`[slice id, index in slice, offset
//! back to the block start, attachment count]`), the attachment table (`[type, offset from the
//! BlockInfo]` pairs) and the attachment pools (contours, then colour/normal). See
//! docs/FORMAT.md for every bit.

use crate::dxt::DxtBlock;

use super::descriptor::ChildDescriptor;
use super::transform::Transform;
use super::tree::{AttributeKind, TreeNode, VoxelTree};
use super::{attach, MAX_CONTOUR_PTR, MAX_NEAR_PTR, PAGE_DWORDS};

/// BlockInfo slice id of a block that does not stand for a slice (a fully loaded octree).
pub const NO_SLICE: u32 = u32::MAX;
/// Largest block, in dwords (16 MiB): keeps contour pointers in 24 bits and a block well inside
/// one storage-buffer binding of any Vulkan device.
pub const MAX_BLOCK_DWORDS: usize = 1 << 22;
use super::descriptor::DESCRIPTOR_DWORDS;
use crate::dxt::layout::{
    field, BLOCK_DWORDS, BLOCK_TEXELS, COLOR_HALF_DWORDS, NORMAL_HALF_DWORDS,
};
/// Dwords of BlockInfo, and the DXT line table's geometry and slot codes (in
/// [`crate::interface`], shared with the shader).
pub use crate::interface::{
    block_info, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS, DXT_LINE_ENTRY_DWORDS, DXT_SLOT_BITS,
    DXT_SLOT_GROUP, DXT_SLOT_NEXT, DXT_SLOT_NONE, RAW_VALUE_DWORDS,
};

/// Where one block lies in [`Octree::words`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct BlockRange {
    pub start: u32,
    pub len: u32,
    /// End of the node area (exclusive); the BlockInfo starts here.
    pub node_end: u32,
}

/// A laid-out octree: the words every ray caster reads.
#[derive(Clone, Debug, PartialEq)]
pub struct Octree {
    pub words: Vec<u32>,
    /// Dword index of the root descriptor; `None` for an empty octree.
    pub root: Option<u32>,
    pub blocks: Vec<BlockRange>,
    pub levels: u32,
    pub attributes: AttributeKind,
    pub has_contours: bool,
    pub transform: Transform,
    /// The one colour (sRGB RGBA8) of every voxel when the octree stores no per-voxel colours
    /// (its attachments are then [`attach::NORMAL_DXT`] or [`attach::NORMAL_RAW`]).
    pub uniform_color: Option<[u8; 4]>,
}

/// Dword alignment of sibling groups: 2 (one qword) whatever the attributes (the DXT pool finds
/// a descriptor's texels through its line table, not through its address).
pub fn node_align(_attributes: AttributeKind) -> usize {
    2
}

fn align_up(x: usize, a: usize) -> usize {
    x.div_ceil(a) * a
}

/// Upper bound of a span of node-area words once page headers and page-crossing padding are
/// added (at most 36 dwords lost per 2048-dword page).
fn inflate(raw: usize) -> usize {
    (raw + 36) * PAGE_DWORDS / (PAGE_DWORDS - 36) + 1
}

struct Sizes {
    /// Upper bound of all dwords (node area and attachments) below each node.
    total: Vec<usize>,
    /// Whether the pointer of each node to its children group must be far (inside one block).
    far: Vec<bool>,
}

/// Attachment dwords owned by the descriptors of `n`'s children group.
fn group_attach(tree: &VoxelTree, n: usize) -> usize {
    let node = tree.nodes[n];
    let k = node.nonleaf.count_ones() as usize;
    let mut attach = 0;
    for i in 0..k {
        let ch = tree.nodes[node.first_child as usize + i];
        attach += ch.contour_mask.count_ones() as usize;
        let per_value = 2 - tree.uniform_color.is_some() as usize;
        attach += match tree.attributes {
            AttributeKind::None => 0,
            AttributeKind::Dxt => 1 + per_value + 6 * (i == 0) as usize,
            AttributeKind::Raw => 1 + per_value * ch.valid.count_ones() as usize,
        };
    }
    attach
}

/// Bottom up (children are stored after parents): far-pointer needs from upper bounds of where
/// each child group can land in depth-first order, and subtree sizes.
fn subtree_sizes(tree: &VoxelTree, align: usize) -> Sizes {
    let n = tree.nodes.len();
    let mut area = vec![0usize; n];
    let mut total = vec![0usize; n];
    let mut far = vec![false; n];
    for i in (0..n).rev() {
        let node = tree.nodes[i];
        let k = node.nonleaf.count_ones() as usize;
        if k == 0 {
            continue;
        }
        let mut before = align_up(6 * k, align);
        let mut nfar = 0;
        let (mut a, mut t) = (0, 0);
        for c in 0..k {
            let ch = node.first_child as usize + c;
            if tree.nodes[ch].nonleaf != 0 {
                far[ch] = inflate(before) > 2 * MAX_NEAR_PTR as usize;
                nfar += far[ch] as usize;
                before += area[ch];
            }
            a += area[ch];
            t += total[ch];
        }
        let unit = align_up(2 * k + 2 * nfar, align);
        area[i] = a + unit;
        total[i] = t + unit + group_attach(tree, i) + unit / 2;
    }
    Sizes { total, far }
}

/// Error raised when a tree cannot be laid out (it is structurally broken or too large).
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    #[error("invalid voxel tree: {0}")]
    Tree(String),
    #[error("block {block} exceeds {MAX_BLOCK_DWORDS} dwords")]
    BlockTooLarge { block: usize },
    #[error("octree exceeds 2^32 dwords")]
    TooLarge,
}

struct BlockWriter {
    start: usize,
    cursor: usize,
    align: usize,
    contours: Vec<u32>,
    /// (descriptor address, offset in `contours`)
    contour_refs: Vec<(usize, usize)>,
    /// DXT: the blocks of the block's texel stream, group by group in address order.
    dxt: Vec<DxtBlock>,
    /// DXT: (qword slot index, line-table code, valid mask) of each descriptor, in address
    /// order.
    dxt_slots: Vec<(usize, u32, u8)>,
    /// Raw: (qword slot index, offset of the first value pair)
    raw_slots: Vec<(usize, u32)>,
    raw_values: Vec<u32>,
}

struct Layouter<'a> {
    tree: &'a VoxelTree,
    sizes: Sizes,
    words: Vec<u32>,
    blocks: Vec<BlockRange>,
    align: usize,
    /// Nodes whose subtree is too large for one block (only used when the tree needs several).
    trunk: Vec<bool>,
    /// Block roots found while laying out the trunk: (far slot address, referencing descriptor
    /// address, tree node whose children form the group).
    deferred: Vec<(usize, usize, usize)>,
    /// Set when a near pointer did not reach (a bug in the far-pointer estimate).
    overflow: bool,
}

impl BlockWriter {
    fn new(start: usize, align: usize) -> Self {
        BlockWriter {
            start,
            cursor: start + align,
            align,
            contours: Vec::new(),
            contour_refs: Vec::new(),
            dxt: Vec::new(),
            dxt_slots: Vec::new(),
            raw_slots: Vec::new(),
            raw_values: Vec::new(),
        }
    }

    /// Reserve `unit` dwords for a sibling group that must not cross a page boundary.
    fn alloc(&mut self, unit: usize) -> usize {
        if self.cursor.is_multiple_of(PAGE_DWORDS) {
            self.cursor += self.align;
        }
        let page_end = (self.cursor / PAGE_DWORDS + 1) * PAGE_DWORDS;
        if self.cursor + unit > page_end {
            self.cursor = page_end + self.align;
        }
        let addr = self.cursor;
        self.cursor += unit;
        addr
    }
}

impl Layouter<'_> {
    fn ensure(&mut self, len: usize) {
        if self.words.len() < len {
            self.words.resize(len, 0);
        }
    }

    /// Lay out the sibling group of `parent`'s non-leaf children in `bw`, depth first, and
    /// return its address. `root` places the root descriptor as a group of one.
    fn place_group(&mut self, bw: &mut BlockWriter, nodes: &[usize], in_trunk: bool) -> usize {
        let tree = self.tree;
        let k = nodes.len();
        // In the trunk every pointer is far (it is small and its targets lie in other blocks);
        // inside a block the bottom-up estimate decides.
        // A sibling group has at most 8 descriptors (the root group 1).
        debug_assert!(k <= 8);
        let mut far = [false; 8];
        for (f, &n) in far.iter_mut().zip(nodes) {
            *f = tree.nodes[n].nonleaf != 0 && (in_trunk || self.sizes.far[n]);
        }
        let nfar = far.iter().filter(|f| **f).count();
        let unit = align_up(2 * k + 2 * nfar, self.align);
        let addr = bw.alloc(unit);
        self.ensure(bw.cursor);
        // Attachments owned by the descriptors of this group.
        for (i, &n) in nodes.iter().enumerate() {
            let node = tree.nodes[n];
            let a = addr + 2 * i;
            if node.contour_mask != 0 {
                bw.contour_refs.push((a, bw.contours.len()));
                let c0 = node.first_contour as usize;
                bw.contours.extend_from_slice(
                    &tree.contours[c0..c0 + node.contour_mask.count_ones() as usize],
                );
            }
            match tree.attributes {
                AttributeKind::None => {}
                AttributeKind::Dxt => {
                    let code = if i == 0 {
                        DXT_SLOT_GROUP
                    } else {
                        DXT_SLOT_NEXT
                    };
                    bw.dxt_slots.push(((a - bw.start) / 2, code, node.valid));
                    if i + 1 == k {
                        // The group's blocks: from its first texel to its last.
                        let first = tree.nodes[nodes[0]].attr as usize / 16;
                        let end =
                            (node.attr as usize + node.valid.count_ones() as usize).div_ceil(16);
                        bw.dxt.extend_from_slice(&tree.dxt[first..end]);
                    }
                }
                AttributeKind::Raw => {
                    // Offsets count values: (colour, normal) pairs, or normals alone.
                    let per_value = 2 - tree.uniform_color.is_some() as usize;
                    bw.raw_slots
                        .push(((a - bw.start) / 2, (bw.raw_values.len() / per_value) as u32));
                    let v0 = node.attr as usize;
                    for j in 0..node.valid.count_ones() as usize {
                        if tree.uniform_color.is_none() {
                            bw.raw_values.push(tree.colors[v0 + j]);
                        }
                        bw.raw_values.push(tree.normals[v0 + j]);
                    }
                }
            }
        }
        // Children, depth first; patch pointers as their groups land.
        let mut slot = addr + 2 * k;
        for (i, &n) in nodes.iter().enumerate() {
            let node = tree.nodes[n];
            let a = addr + 2 * i;
            let mut ptr = 0u32;
            if node.nonleaf != 0 {
                if far[i] {
                    ptr = ((slot - a) / 2) as u32;
                    if in_trunk && !self.trunk[n] {
                        self.deferred.push((slot, a, n));
                    } else {
                        let target = self.place_children(bw, n, in_trunk);
                        self.words[slot] = ((target - a) / 2) as u32;
                    }
                    slot += 2;
                } else {
                    let target = self.place_children(bw, n, in_trunk);
                    ptr = ((target - a) / 2) as u32;
                    if ptr > MAX_NEAR_PTR {
                        self.overflow = true;
                        ptr = 0;
                    }
                }
            }
            let far_bit = far[i] && node.nonleaf != 0;
            if !far_bit && node.nonleaf == 0 && far[i] {
                slot += 2;
            }
            let d =
                ChildDescriptor::new(ptr, far_bit, node.valid, node.nonleaf, 0, node.contour_mask);
            self.words[a] = d.0[0];
            self.words[a + 1] = d.0[1];
        }
        addr
    }

    fn place_children(&mut self, bw: &mut BlockWriter, n: usize, in_trunk: bool) -> usize {
        let node: TreeNode = self.tree.nodes[n];
        let kids: Vec<usize> = (0..node.nonleaf.count_ones() as usize)
            .map(|i| node.first_child as usize + i)
            .collect();
        self.place_group(bw, &kids, in_trunk)
    }

    /// Append the BlockInfo, attachment table and pools; write the page headers; patch contour
    /// pointers. Returns the block's range.
    fn finish(&mut self, bw: BlockWriter, pad_to_page: bool) -> Result<BlockRange, LayoutError> {
        let index = self.blocks.len();
        let node_end = align_up(bw.cursor, 2);
        let info = node_end;
        let mut kinds = Vec::new();
        if !bw.contours.is_empty() || self.tree.has_contours() {
            kinds.push(attach::CONTOUR);
        }
        let uniform = self.tree.uniform_color.is_some();
        match self.tree.attributes {
            AttributeKind::None => {}
            AttributeKind::Dxt => kinds.push(attach::dxt(uniform)),
            AttributeKind::Raw => kinds.push(attach::raw(uniform)),
        }
        let mut pos = align_up(
            info + BLOCK_INFO_DWORDS + block_info::ENTRY_DWORDS as usize * kinds.len(),
            2,
        );
        let mut table = Vec::new();
        let mut body: Vec<(usize, Vec<u32>)> = Vec::new();
        for &kind in &kinds {
            let data: Vec<u32> = match kind {
                attach::CONTOUR => {
                    for &(a, off) in &bw.contour_refs {
                        let ptr = pos + off - a;
                        if ptr > MAX_CONTOUR_PTR as usize {
                            return Err(LayoutError::BlockTooLarge { block: index });
                        }
                        self.words[a + 1] |= (ptr as u32) << 8;
                    }
                    bw.contours.clone()
                }
                attach::COLOR_NORMAL_DXT | attach::NORMAL_DXT => {
                    // The line table: per 16 qword slots, the texel stream position at the
                    // line's start and a 2-bit code per slot.
                    let lines = (node_end - bw.start).div_ceil(DXT_LINE_DWORDS);
                    let mut d = vec![0u32; 2 * lines];
                    let (mut t, mut next_line) = (0u32, 0usize);
                    for &(slot, code, valid) in &bw.dxt_slots {
                        let line = slot / 16;
                        while next_line <= line {
                            d[2 * next_line] = t;
                            next_line += 1;
                        }
                        d[2 * line + 1] |= code << (2 * (slot % 16));
                        if code == DXT_SLOT_GROUP {
                            t = t.next_multiple_of(16);
                        }
                        t += valid.count_ones();
                    }
                    while next_line < lines {
                        d[2 * next_line] = t;
                        next_line += 1;
                    }
                    debug_assert_eq!(t.div_ceil(16) as usize, bw.dxt.len());
                    // Normals only: the blocks without their colour dwords 0 and 1.
                    let skip = if uniform { 2 } else { 0 };
                    for b in &bw.dxt {
                        d.extend_from_slice(&b.0[skip..]);
                    }
                    d
                }
                _ => {
                    let slots = (node_end - bw.start) / 2;
                    let mut d = vec![0u32; slots];
                    for &(s, off) in &bw.raw_slots {
                        d[s] = off;
                    }
                    d.extend_from_slice(&bw.raw_values);
                    d
                }
            };
            table.push((kind, (pos - info) as u32));
            let len = align_up(data.len(), 2);
            body.push((pos, data));
            pos += len;
        }
        let end = if pad_to_page {
            align_up(pos, PAGE_DWORDS)
        } else {
            pos
        };
        if end - bw.start > MAX_BLOCK_DWORDS {
            return Err(LayoutError::BlockTooLarge { block: index });
        }
        if end > u32::MAX as usize {
            return Err(LayoutError::TooLarge);
        }
        self.ensure(end);
        self.words[info..info + BLOCK_INFO_DWORDS].copy_from_slice(&[
            NO_SLICE,
            index as u32,
            (info - bw.start) as u32,
            kinds.len() as u32,
        ]);
        for (j, (kind, off)) in table.iter().enumerate() {
            let e = info + BLOCK_INFO_DWORDS + block_info::ENTRY_DWORDS as usize * j;
            self.words[e] = *kind;
            self.words[e + 1] = *off;
        }
        for (p, data) in body {
            self.words[p..p + data.len()].copy_from_slice(&data);
        }
        let mut page = bw.start;
        while page < node_end {
            self.words[page] = (info - page) as u32;
            self.words[page + 1] = index as u32;
            page += PAGE_DWORDS;
        }
        let range = BlockRange {
            start: bw.start as u32,
            len: (end - bw.start) as u32,
            node_end: node_end as u32,
        };
        self.blocks.push(range);
        Ok(range)
    }
}

/// Lay out a voxel tree into blocks: depth-first sibling groups, near pointers where they
/// reach, far pointers otherwise; one block when the tree fits [`MAX_BLOCK_DWORDS`], else a
/// trunk block with the top levels and leaf blocks packed with whole subtrees in depth-first
/// order. Deterministic: the words depend only on the tree's structure and data.
pub fn layout(tree: &VoxelTree, transform: Transform) -> Result<Octree, LayoutError> {
    tree.check().map_err(LayoutError::Tree)?;
    let align = node_align(tree.attributes);
    let mut octree = Octree {
        words: Vec::new(),
        root: None,
        blocks: Vec::new(),
        levels: tree.levels,
        attributes: tree.attributes,
        has_contours: tree.has_contours(),
        transform,
        uniform_color: tree
            .uniform_color
            .filter(|_| tree.attributes != AttributeKind::None),
    };
    if tree.nodes.is_empty() {
        return Ok(octree);
    }
    let sizes = subtree_sizes(tree, align);
    // Margin for the root group, BlockInfo, table and padding.
    let budget = MAX_BLOCK_DWORDS - 4 * PAGE_DWORDS;
    let split = inflate(sizes.total[0] + 16) > budget;
    let trunk = if split {
        sizes.total.iter().map(|&t| inflate(t) > budget).collect()
    } else {
        vec![false; tree.nodes.len()]
    };
    let mut lay = Layouter {
        tree,
        sizes,
        words: Vec::new(),
        blocks: Vec::new(),
        align,
        trunk,
        deferred: Vec::new(),
        overflow: false,
    };
    let mut bw = BlockWriter::new(0, align);
    let root = lay.place_group(&mut bw, &[0], split);
    let last = !split || lay.deferred.is_empty();
    lay.finish(bw, !last)?;
    // Leaf blocks: pack deferred subtrees in order.
    let deferred = std::mem::take(&mut lay.deferred);
    let mut i = 0;
    while i < deferred.len() {
        let start = lay.words.len();
        let mut bw = BlockWriter::new(start, align);
        let mut used = 0usize;
        while i < deferred.len() {
            let (slot, a, n) = deferred[i];
            let need = inflate(lay.sizes.total[n]);
            if used > 0 && used + need > budget {
                break;
            }
            used += need;
            let target = lay.place_children(&mut bw, n, false);
            lay.words[slot] = ((target - a) / 2) as u32;
            i += 1;
        }
        lay.finish(bw, i < deferred.len())?;
    }
    if lay.overflow {
        return Err(LayoutError::Tree(
            "internal: a near child pointer does not reach".into(),
        ));
    }
    octree.words = lay.words;
    octree.blocks = lay.blocks;
    octree.root = Some(root as u32);
    Ok(octree)
}

/// Node-area dwords of the block whose BlockInfo is at `info`.
fn start_to_info(o: &Octree, info: u32) -> u32 {
    o.words[(info + block_info::BACK) as usize]
}

impl Octree {
    pub fn descriptor(&self, addr: u32) -> ChildDescriptor {
        let a = addr as usize;
        ChildDescriptor([self.words[a], self.words[a + 1]])
    }

    /// Address of the first non-leaf child descriptor of the descriptor at `addr`
    /// (resolving a far pointer through its slot).
    pub fn child_group(&self, addr: u32) -> u32 {
        let d = self.descriptor(addr);
        let p = addr.wrapping_add(2 * d.child_ptr());
        if d.far() {
            addr.wrapping_add((self.words[p as usize] as i32 as u32).wrapping_mul(2))
        } else {
            p
        }
    }

    /// BlockInfo address of the block holding the descriptor at `addr`, via its page header.
    pub fn block_info(&self, addr: u32) -> u32 {
        let page = addr & !(PAGE_DWORDS as u32 - 1);
        page.wrapping_add(self.words[page as usize])
    }

    /// Start of the pool of attachment `kind` for the block whose BlockInfo is at `info`.
    pub fn attachment(&self, info: u32, kind: u32) -> Option<u32> {
        let n = self.words[(info + block_info::ATTACHMENTS) as usize];
        (0..n).find_map(|j| {
            let e = (info + BLOCK_INFO_DWORDS as u32 + block_info::ENTRY_DWORDS * j) as usize;
            (self.words[e] == kind).then(|| info + self.words[e + 1])
        })
    }

    /// Texel stream position of the first texel of the descriptor at `addr`, `rel` dwords
    /// from its block's start, from the DXT pool at `pool`: the line table's position at the
    /// start of the descriptor's line (16 qword slots), advanced over the line's descriptors
    /// before it (a group's first descriptor starts a block). Wrapping arithmetic: the
    /// validator bounds the result for every reachable descriptor.
    pub fn dxt_texel(&self, pool: u32, addr: u32, rel: u32) -> u32 {
        let dd = DESCRIPTOR_DWORDS;
        let line = rel / DXT_LINE_DWORDS as u32;
        let slot = (rel % DXT_LINE_DWORDS as u32) / dd;
        let e = pool.wrapping_add(DXT_LINE_ENTRY_DWORDS as u32 * line) as usize;
        let (mut t, codes) = (self.words[e], self.words[e + 1]);
        let line_addr = addr - dd * slot;
        for s in 0..=slot {
            let code = field(codes, DXT_SLOT_BITS * s, DXT_SLOT_BITS);
            if code == DXT_SLOT_GROUP {
                t = t.wrapping_add(BLOCK_TEXELS - 1) & !(BLOCK_TEXELS - 1);
            }
            if s < slot && code != DXT_SLOT_NONE {
                let valid = ChildDescriptor([self.words[(line_addr + dd * s) as usize], 0]);
                t = t.wrapping_add(valid.valid_mask().count_ones());
            }
        }
        t
    }

    /// Dwords of the DXT line table of the block whose node area spans `node_dwords`.
    pub fn dxt_table_dwords(node_dwords: u32) -> u32 {
        DXT_LINE_ENTRY_DWORDS as u32 * node_dwords.div_ceil(DXT_LINE_DWORDS as u32)
    }

    /// Colour (RGBA8) and unit normal of child `c` of the descriptor at `addr`, read through
    /// page header → BlockInfo → attachment table → pool.
    pub fn voxel_attributes(&self, addr: u32, c: u32) -> Option<([u8; 4], glam::Vec3)> {
        let info = self.block_info(addr);
        let node_dwords = self.words[(info + block_info::BACK) as usize];
        let start = info - node_dwords;
        match (self.attributes, self.uniform_color) {
            (AttributeKind::None, _) => None,
            (AttributeKind::Dxt, uniform) => {
                let kind = attach::dxt(uniform.is_some());
                let pool = self.attachment(info, kind)?;
                let rel = addr - start;
                let d = self.descriptor(addr);
                let t = self
                    .dxt_texel(pool, addr, rel)
                    .wrapping_add(ChildDescriptor::rank(d.valid_mask(), c));
                let blocks = pool + Self::dxt_table_dwords(node_dwords);
                let texel = (t % BLOCK_TEXELS) as usize;
                let first = (t / BLOCK_TEXELS) as usize;
                Some(match uniform {
                    None => {
                        let n = BLOCK_DWORDS as usize;
                        let b = (blocks as usize).checked_add(first * n)?;
                        let block = DxtBlock(self.words.get(b..b + n)?.try_into().ok()?);
                        (
                            crate::dxt::decode_block_color(&block, texel),
                            crate::dxt::decode_block_normal(&block, texel),
                        )
                    }
                    Some(color) => {
                        let n = NORMAL_HALF_DWORDS as usize;
                        let b = (blocks as usize).checked_add(first * n)?;
                        let mut block = DxtBlock::default();
                        block.0[COLOR_HALF_DWORDS as usize..]
                            .copy_from_slice(self.words.get(b..b + n)?);
                        (color, crate::dxt::decode_block_normal(&block, texel))
                    }
                })
            }
            (AttributeKind::Raw, uniform) => {
                let kind = attach::raw(uniform.is_some());
                let pool = self.attachment(info, kind)?;
                let slots = node_dwords / DESCRIPTOR_DWORDS;
                let off = self.words[(pool + (addr - start) / DESCRIPTOR_DWORDS) as usize];
                let d = self.descriptor(addr);
                let rank = off + ChildDescriptor::rank(d.valid_mask(), c);
                Some(match uniform {
                    None => {
                        let v = (pool + slots + RAW_VALUE_DWORDS as u32 * rank) as usize;
                        (
                            crate::dxt::decode_color(self.words[v]),
                            crate::dxt::decode_normal(self.words[v + 1]),
                        )
                    }
                    Some(color) => {
                        let v = (pool + slots + rank) as usize;
                        (color, crate::dxt::decode_normal(self.words[v]))
                    }
                })
            }
        }
    }

    /// Contour word of child `c` of the descriptor at `addr`, if it has one.
    pub fn contour(&self, addr: u32, c: u32) -> Option<u32> {
        let d = self.descriptor(addr);
        (d.contour_mask() >> c & 1 != 0).then(|| {
            self.words
                [(addr + d.contour_ptr() + ChildDescriptor::rank(d.contour_mask(), c)) as usize]
        })
    }

    /// Bytes of all blocks, headers, padding and attachments included.
    pub fn bytes(&self) -> u64 {
        self.words.len() as u64 * 4
    }

    /// Rebuild the layout-free tree (nodes in breadth-first order). The octree must be valid.
    pub fn to_tree(&self) -> VoxelTree {
        let mut tree = VoxelTree::empty(self.levels, self.attributes);
        tree.uniform_color = self.uniform_color;
        let uniform = self.uniform_color.is_some();
        let Some(root) = self.root else { return tree };
        let mut queue = std::collections::VecDeque::new();
        tree.nodes.push(TreeNode::default());
        // (descriptor, node, rank in its sibling group, group size)
        queue.push_back((root, 0usize, 0u32, 1u32));
        // DXT: the current group's first texel in its block's stream and in the tree's.
        let mut group_base = (0u32, 0u32);
        while let Some((addr, n, rank, k_group)) = queue.pop_front() {
            let d = self.descriptor(addr);
            let mut node = TreeNode {
                valid: d.valid_mask(),
                nonleaf: d.nonleaf_mask(),
                contour_mask: d.contour_mask(),
                first_child: tree.nodes.len() as u32,
                first_contour: tree.contours.len() as u32,
                attr: 0,
            };
            for c in 0..8 {
                if let Some(w) = self.contour(addr, c) {
                    tree.contours.push(w);
                }
            }
            match self.attributes {
                AttributeKind::None => {}
                AttributeKind::Raw => {
                    node.attr = tree.normals.len() as u32;
                    let info = self.block_info(addr);
                    let start = info - self.words[info as usize + 2];
                    let kind = attach::raw(uniform);
                    let pool = self.attachment(info, kind).unwrap_or(0);
                    let slots = self.words[info as usize + 2] / 2;
                    let off = self.words[(pool + (addr - start) / 2) as usize];
                    for j in 0..d.valid_mask().count_ones() {
                        if uniform {
                            tree.normals
                                .push(self.words[(pool + slots + off + j) as usize]);
                        } else {
                            let v = (pool + slots + 2 * (off + j)) as usize;
                            tree.colors.push(self.words[v]);
                            tree.normals.push(self.words[v + 1]);
                        }
                    }
                }
                AttributeKind::Dxt => {
                    let info = self.block_info(addr);
                    let start = info - self.words[info as usize + 2];
                    let kind = attach::dxt(uniform);
                    let pool = self.attachment(info, kind).unwrap_or(0);
                    let t = self.dxt_texel(pool, addr, addr - start);
                    if rank == 0 {
                        // Copy the group's blocks, from its first texel to its last.
                        let texels: u32 = (0..k_group)
                            .map(|i| self.descriptor(addr + 2 * i).valid_mask().count_ones())
                            .sum();
                        let blocks = pool + Self::dxt_table_dwords(start_to_info(self, info));
                        let size = if uniform { 4 } else { 6 };
                        group_base = (t & !15, 16 * tree.dxt.len() as u32);
                        for b in t / 16..(t + texels).div_ceil(16) {
                            let w = (blocks + b * size) as usize;
                            let mut block = DxtBlock::default();
                            block.0[6 - size as usize..]
                                .copy_from_slice(&self.words[w..w + size as usize]);
                            tree.dxt.push(block);
                        }
                    }
                    node.attr = group_base.1 + (t - group_base.0);
                }
            }
            tree.nodes[n] = node;
            let k = d.nonleaf_mask().count_ones();
            if k > 0 {
                let g = self.child_group(addr);
                for i in 0..k {
                    let idx = tree.nodes.len();
                    tree.nodes.push(TreeNode::default());
                    queue.push_back((g + 2 * i, idx, i, k));
                }
            }
        }
        tree
    }
}
