//! Re-laying the blocks of a cube when a slice loads or unloads (paper §7: a slice's level
//! merges into its block, a block splits where the file's slices split, the voxels near a split
//! move into the trunk; unloading reverses it).
//!
//! Both directions are one depth-first walk from the cube voxel's descriptor in the trunk,
//! which lists the cube's sibling groups in depth-first order (a [`Group`] per sibling group:
//! its descriptors' masks and where its contours and colours/normals lie, in the arena or in the
//! payload). Loading walks the arena block of the slice and, below its deepest level, takes the
//! new level's groups from the payload (split bits, masks, contours and attributes are read in
//! order: the payload lists the nodes in Morton order, which is the walk's order); unloading walks
//! the blocks and trunk groups of the cube and stops above the slice's level. Each group goes to
//! the trunk (the levels down to the child slices' cube level, when they split the cube), or to
//! the block of the child slice whose cube holds it, or to the final block (regions no child slice
//! refines). [`super::writer::write_block`] lays one destination out as an ordinary compact block: depth first,
//! near pointers where an upper bound of the distance fits 15 bits, far-pointer slots otherwise,
//! contours, raw values and each group's packed DXT blocks copied verbatim, the DXT line table and
//! the raw slot table written as the block writer of `octree::block` writes them. No per-voxel
//! tree, no sort: the walk reads every word once (and, returning from each group's subtrees,
//! finds which of its pointers must be far from their sizes) and the writer (two passes over the
//! groups: addresses, then words) writes it once. [`super::trunk::TrunkLayout`] places groups in trunk
//! slots.

use crate::octree::block::{block_info, Octree, DXT_LINE_DWORDS};
use crate::octree::file::SliceInfo;
use crate::octree::slice::slice_error;
use crate::octree::{attach, AttributeKind};

use super::cmp_morton;
use super::trunk::TRUNK_NODE_DWORDS;
use super::writer::NEAR_SPAN;

/// No index / no address.
pub(super) const NONE: u32 = u32::MAX;
/// The destination of a group that goes into the trunk.
pub(super) const TRUNK: u32 = u32::MAX - 1;

/// What the file stores per voxel.
#[derive(Clone, Copy, Debug)]
pub(super) struct Kinds {
    pub attributes: AttributeKind,
    pub uniform: bool,
    pub contours: bool,
}

impl Kinds {
    /// Dwords of a DXT block (its normal half with one colour).
    pub fn dxt_size(&self) -> usize {
        if self.uniform {
            4
        } else {
            6
        }
    }
    /// Dwords of a raw value (colour and normal, or the normal alone).
    pub fn raw_size(&self) -> usize {
        if self.uniform {
            1
        } else {
            2
        }
    }
    /// The attachment types of a block, in pool order, and their pool sizes in a trunk block.
    pub(super) fn table(&self) -> ([(u32, usize); 2], usize) {
        let mut t = [(0, 0); 2];
        let mut n = 0;
        let lines = TRUNK_NODE_DWORDS / DXT_LINE_DWORDS;
        if self.contours {
            t[n] = (attach::CONTOUR, 64 * lines);
            n += 1;
        }
        match self.attributes {
            AttributeKind::None => {}
            AttributeKind::Dxt => {
                t[n] = (
                    attach::dxt(self.uniform),
                    2 * lines + 4 * self.dxt_size() * lines,
                );
                n += 1;
            }
            AttributeKind::Raw => {
                t[n] = (
                    attach::raw(self.uniform),
                    TRUNK_NODE_DWORDS / 2 + 64 * self.raw_size() * lines,
                );
                n += 1;
            }
        }
        (t, n)
    }
}

/// One sibling group of the walk.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Group {
    /// Per descriptor: valid mask | non-leaf mask << 8 | contour mask << 16.
    pub desc: [u32; 8],
    /// Offset of the first descriptor's contours in the source words (in descriptor order, or
    /// `strided`: 8 words per descriptor).
    pub contours: u32,
    /// Raw: offset of the first descriptor's values (in descriptor order, or `strided`: 8 values
    /// per descriptor); DXT: the group's first block.
    pub attrs: u32,
    pub k: u8,
    /// The source words: the payload (or, in a prepared load, its trunk words) or the arena.
    pub from_payload: bool,
    /// The group lies in a trunk slot (its contours and values at fixed places per descriptor).
    pub strided: bool,
    /// Rank of the parent descriptor in its group.
    pub rank: u8,
    /// In a block: the descriptors whose child group needs a far pointer (an upper bound of
    /// the distance, as `octree::block` bounds it, exceeds a near pointer's reach). The walk
    /// finds them bottom up from the subtree sizes; meaningless for groups going to the trunk.
    pub far: u8,
    /// Walk index of the parent group, or [`NONE`]: the cube voxel's descriptor.
    pub parent: u32,
    /// [`TRUNK`] or the output block.
    pub dest: u32,
}

pub(super) fn valid(d: u32) -> u8 {
    d as u8
}
pub(super) fn nonleaf(d: u32) -> u8 {
    (d >> 8) as u8
}
pub(super) fn cmask(d: u32) -> u8 {
    (d >> 16) as u8
}

/// Set bits of a mask (a table: the default x86-64 target has no popcount instruction).
pub(super) fn pop(m: u8) -> usize {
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

pub(super) fn align_up(x: usize, a: usize) -> usize {
    x.div_ceil(a) * a
}

/// Child `c` of the voxel at `xyz`.
pub(super) fn child_xyz(xyz: [u32; 3], c: u32) -> [u32; 3] {
    [
        2 * xyz[0] + (c & 1),
        2 * xyz[1] + (c >> 1 & 1),
        2 * xyz[2] + (c >> 2 & 1),
    ]
}

/// The `r`-th set bit of `m`.
pub(super) fn nth_bit(m: u8, r: usize) -> u32 {
    let mut m = m as u32;
    for _ in 0..r {
        m &= m - 1;
    }
    m.trailing_zeros()
}

/// Where a group's contours and attributes lie in its arena block.
#[derive(Clone, Copy)]
pub(super) struct View {
    info: u32,
    trunk: bool,
    start: u32,
    node_end: u32,
    contours: bool,
    pool: u32,
}

pub(super) fn view(o: &Octree, addr: u32, kinds: &Kinds) -> View {
    let info = o.block_info(addr);
    let node = o.words[(info + block_info::BACK) as usize];
    let kind = match kinds.attributes {
        AttributeKind::None => 0,
        AttributeKind::Dxt => attach::dxt(kinds.uniform),
        AttributeKind::Raw => attach::raw(kinds.uniform),
    };
    View {
        info,
        trunk: o.words[info as usize] == crate::octree::block::NO_SLICE,
        start: info - node,
        node_end: info,
        contours: kinds.contours,
        pool: if kind == 0 {
            0
        } else {
            o.attachment(info, kind).unwrap_or(0)
        },
    }
}

/// The walk of one cube.
pub(super) struct Walk<'a> {
    o: &'a Octree,
    w: &'a [u32],
    kinds: Kinds,
    /// Loading: the level the payload adds; unloading: the level dropped.
    n: u32,
    merge: bool,
    id: u32,
    si: SliceInfo,
    // Payload cursors: voxels, split voxels, the masks, contours and attributes.
    nvox: usize,
    j: usize,
    k: usize,
    nsplit: usize,
    masks: usize,
    cpos: usize,
    cend: usize,
    apos: usize,
    /// The child slices' cube level when they split the cube (below the slice's cube level).
    split: Option<u32>,
    kids: &'a [SliceInfo],
    kid: usize,
    pub groups: &'a mut Vec<Group>,
    /// Per child slice: the walk index and rank of its cube voxel's descriptor when it lies in
    /// a new trunk group, else `(NONE, 0)`.
    pub kid_desc: Vec<(u32, u8)>,
    /// The block of the last arena group (loading: the one block of the slice).
    last: Option<View>,
    /// Loading: where the next group's DXT blocks start (the walk visits the groups of the
    /// slice's block in address order, so their DXT blocks follow each other).
    next_dxt: u32,
}

impl<'a> Walk<'a> {
    fn fail(&self, what: String) -> String {
        slice_error(self.id, &self.si, what).to_string()
    }

    /// A walk of slice `id`'s cube in `o` that reads no payload and splits nothing (what an
    /// unload is; a load sets its payload and child slices).
    fn new(
        o: &'a Octree,
        kinds: Kinds,
        id: u32,
        si: SliceInfo,
        groups: &'a mut Vec<Group>,
    ) -> Walk<'a> {
        groups.clear();
        Walk {
            o,
            w: &[],
            kinds,
            n: si.node_level,
            merge: false,
            id,
            si,
            nvox: 0,
            j: 0,
            k: 0,
            nsplit: 0,
            masks: 0,
            cpos: 0,
            cend: 0,
            apos: 0,
            split: None,
            kids: &[],
            kid: 0,
            groups,
            kid_desc: Vec::new(),
            last: None,
            next_dxt: NONE,
        }
    }

    /// Loading slice `id` (`si`, payload words `w`, checksum checked) into the block of its
    /// cube in `o`, whose voxel has the valid and non-leaf masks and the child group address
    /// `root` (ignored for the root slice; the address is [`NONE`] when the block is empty);
    /// `kids` its child slices. Returns the walk and the cube voxel's new non-leaf mask.
    #[allow(clippy::too_many_arguments)]
    pub fn load(
        o: &'a Octree,
        kinds: Kinds,
        id: u32,
        si: SliceInfo,
        w: &'a [u32],
        root: Option<(u8, u8, u32)>,
        kids: &'a [SliceInfo],
        groups: &'a mut Vec<Group>,
    ) -> Result<(Walk<'a>, u8), String> {
        let mut walk = Walk::new(o, kinds, id, si, groups);
        walk.merge = true;
        walk.w = w;
        walk.nvox = si.node_count as usize;
        walk.split = kids
            .first()
            .map(|k| k.cube_level)
            .filter(|&c| c > si.cube_level);
        walk.kids = kids;
        walk.kid_desc = vec![(NONE, 0); kids.len()];
        walk.parse_head()?;
        let c = si.cube_level;
        let root_nonleaf;
        if id == 0 {
            // The root voxel, a group of one in the trunk.
            let bits = walk.split_bits(1)?;
            root_nonleaf = bits;
            if bits != 0 {
                walk.payload_group(bits, NONE, 0, TRUNK, [0; 3])?;
            }
        } else {
            let Some((valid, nonleaf, child)) = root else {
                return Err(walk.fail("its cube holds no voxel of the loaded levels".into()));
            };
            let xyz = si.cube;
            if c + 1 == si.node_level {
                root_nonleaf = walk.split_bits(valid)?;
                if root_nonleaf != 0 {
                    let dest = walk.route(c + 1, 0);
                    walk.payload_group(root_nonleaf, NONE, 0, dest, xyz)?;
                }
            } else {
                root_nonleaf = nonleaf;
                if root_nonleaf != 0 {
                    if child as usize >= o.words.len() {
                        return Err(walk.fail("its cube's voxels lie outside its block".into()));
                    }
                    let dest = walk.route(c + 1, 0);
                    walk.arena_group(child, c + 1, NONE, 0, dest, xyz, root_nonleaf)?;
                }
            }
        }
        walk.finish_payload()?;
        Ok((walk, root_nonleaf))
    }

    /// Unloading slice `id` (`si`): the cube's groups above its level, all into output block 0.
    /// Returns the walk and the cube voxel's non-leaf mask after it.
    pub fn unload(
        o: &'a Octree,
        kinds: Kinds,
        id: u32,
        si: SliceInfo,
        root: u32,
        groups: &'a mut Vec<Group>,
    ) -> Result<(Walk<'a>, u8), String> {
        let mut walk = Walk::new(o, kinds, id, si, groups);
        let c = si.cube_level;
        let d = o.descriptor(root);
        if c + 1 == si.node_level {
            return Ok((walk, 0));
        }
        let nl = d.nonleaf_mask();
        if nl != 0 {
            walk.arena_group(o.child_group(root), c + 1, NONE, 0, 0, si.cube, nl)?;
        }
        Ok((walk, nl))
    }

    /// Split bits, masks and the start of the contours and attributes.
    fn parse_head(&mut self) -> Result<(), String> {
        let w = self.w;
        let nbits = self.nvox.div_ceil(32);
        if w.len() < nbits {
            return Err(self.fail("payload shorter than its split bits".into()));
        }
        if !self.nvox.is_multiple_of(32) && w[nbits - 1] >> (self.nvox % 32) != 0 {
            return Err(self.fail("split bits set past the last voxel".into()));
        }
        self.nsplit = w[..nbits].iter().map(|x| x.count_ones() as usize).sum();
        self.masks = nbits;
        let pos = nbits + self.nsplit.div_ceil(2);
        if w.len() < pos {
            return Err(self.fail("payload shorter than its masks".into()));
        }
        if self.nsplit % 2 == 1 && w[pos - 1] >> 16 != 0 {
            return Err(self.fail("padding of the mask words not zero".into()));
        }
        let contour_words: usize = w[nbits..pos]
            .iter()
            .map(|m| pop((m >> 8) as u8) + pop((m >> 24) as u8))
            .sum();
        self.cpos = pos;
        self.cend = pos + contour_words;
        if self.cend > w.len() {
            return Err(self.fail("payload ends inside its contours".into()));
        }
        self.apos = self.cend;
        Ok(())
    }

    fn finish_payload(&self) -> Result<(), String> {
        if self.j != self.nvox {
            return Err(self.fail(format!(
                "directory says {} voxels, its parents define {}",
                self.nvox, self.j
            )));
        }
        if self.apos != self.w.len() {
            return Err(self.fail(format!(
                "{} bytes of payload left over",
                4 * (self.w.len() - self.apos)
            )));
        }
        Ok(())
    }

    /// The split bits of the next voxels (the valid children of a descriptor), deposited onto
    /// its valid mask: the new non-leaf mask.
    fn split_bits(&mut self, valid: u8) -> Result<u8, String> {
        let nv = pop(valid);
        if self.j + nv > self.nvox {
            return Err(self.fail(format!(
                "directory says {} voxels, its parents define more",
                self.nvox
            )));
        }
        let (lo, sh) = (self.j / 32, self.j % 32);
        let mut x = self.w[lo] as u64 >> sh;
        if sh + nv > 32 {
            x |= (self.w[lo + 1] as u64) << (32 - sh);
        }
        let mut b = (x & ((1u64 << nv) - 1)) as u32;
        self.j += nv;
        let (mut v, mut nonleaf) = (valid as u32, 0u32);
        while b != 0 {
            let low = v & v.wrapping_neg();
            nonleaf |= low & (b & 1).wrapping_neg();
            b >>= 1;
            v ^= low;
        }
        Ok(nonleaf as u8)
    }

    /// The destination of a group of voxels at `level` whose parent group went to `dest`.
    fn route(&self, level: u32, dest: u32) -> u32 {
        match self.split {
            Some(cs) if level <= cs => TRUNK,
            _ => dest,
        }
    }

    /// Push a group; at the child slices' cube level, find the child slices of its voxels and
    /// return the destination of each descriptor's children.
    #[inline]
    fn push(&mut self, g: Group, level: u32, pxyz: [u32; 3], pnonleaf: u8) -> [u32; 8] {
        let mut dests = [g.dest; 8];
        if self.split == Some(level) {
            self.kid_dests(&g, pxyz, pnonleaf, &mut dests);
        }
        self.groups.push(g);
        dests
    }

    /// The destinations of the children of group `g` (about to be pushed) at the child
    /// slices' cube level: the block of the child slice whose cube each descriptor is, or
    /// the final block.
    #[inline(never)]
    fn kid_dests(&mut self, g: &Group, pxyz: [u32; 3], pnonleaf: u8, dests: &mut [u32; 8]) {
        let idx = self.groups.len() as u32;
        {
            for (r, d) in dests.iter_mut().enumerate().take(g.k as usize) {
                let xyz = child_xyz(pxyz, nth_bit(pnonleaf, r));
                while self.kid < self.kids.len()
                    && cmp_morton(self.kids[self.kid].cube, xyz) == std::cmp::Ordering::Less
                {
                    self.kid += 1;
                }
                if self.kid < self.kids.len() && self.kids[self.kid].cube == xyz {
                    *d = self.kid as u32;
                    self.kid_desc[self.kid] = (idx, r as u8);
                } else {
                    // Final: no child slice refines it.
                    *d = self.kids.len() as u32;
                }
            }
        }
    }

    /// The group of arena descriptors at `addr` (voxels of `level`, children of the voxel at
    /// `pxyz` whose non-leaf mask is `pnonleaf`), then its subtrees. Returns the node-area
    /// dwords of its subtree in a block (see [`Group::far`]).
    #[allow(clippy::too_many_arguments)]
    fn arena_group(
        &mut self,
        addr: u32,
        level: u32,
        parent: u32,
        rank: u8,
        dest: u32,
        pxyz: [u32; 3],
        pnonleaf: u8,
    ) -> Result<u32, String> {
        let o = self.o;
        let k = pop(pnonleaf);
        // (A load walks one block, an unload several.)
        let v = match self.last {
            Some(v) if self.merge || v.info == o.block_info(addr) => v,
            _ => {
                let v = view(o, addr, &self.kinds);
                self.last = Some(v);
                self.next_dxt = NONE;
                v
            }
        };
        let mut g = Group {
            k: k as u8,
            rank,
            parent,
            dest,
            strided: v.trunk,
            contours: NONE,
            ..Default::default()
        };
        let deepest = level + 1 == self.n;
        let mut nvalid = 0;
        for r in 0..k {
            let a = addr + 2 * r as u32;
            let d = o.descriptor(a);
            let (valid, cm) = (d.valid_mask(), d.contour_mask());
            nvalid += pop(valid);
            let nl = match (deepest, self.merge) {
                (false, _) => d.nonleaf_mask(),
                (true, true) => self.split_bits(valid)?,
                (true, false) => 0,
            };
            g.desc[r] = valid as u32 | (nl as u32) << 8 | (cm as u32) << 16;
            if v.contours && cm != 0 && g.contours == NONE {
                // (In a trunk slot descriptor r's contours lie 8 r words after the slot's.)
                g.contours = a + d.contour_ptr() - if v.trunk { 8 * r as u32 } else { 0 };
            }
            if r == 0 {
                match self.kinds.attributes {
                    AttributeKind::None => {}
                    AttributeKind::Dxt => {
                        g.attrs = if self.merge && self.next_dxt != NONE {
                            self.next_dxt
                        } else {
                            let t = o.dxt_texel(v.pool, a, a - v.start);
                            let blocks = v.pool + Octree::dxt_table_dwords(v.node_end - v.start);
                            blocks + self.kinds.dxt_size() as u32 * (t / 16)
                        };
                    }
                    AttributeKind::Raw => {
                        let off = o.words[(v.pool + (a - v.start) / 2) as usize];
                        g.attrs = v.pool
                            + (v.node_end - v.start) / 2
                            + self.kinds.raw_size() as u32 * off;
                    }
                }
            }
        }
        if g.contours == NONE {
            g.contours = 0;
        }
        if self.kinds.attributes == AttributeKind::Dxt {
            self.next_dxt = g.attrs + (self.kinds.dxt_size() * nvalid.div_ceil(16)) as u32;
        }
        let idx = self.groups.len() as u32;
        let dests = self.push(g, level, pxyz, pnonleaf);
        // Subtree sizes, bottom up: a child group is within a near pointer's reach when an
        // upper bound of the node-area words between the descriptor and it is.
        let mut before = align_up(6 * k, 2);
        let (mut sub, mut nfar, mut far) = (0usize, 0usize, 0u8);
        for (r, &d) in g.desc.iter().enumerate().take(k) {
            let nl = nonleaf(d);
            if nl == 0 {
                continue;
            }
            if before > NEAR_SPAN {
                far |= 1 << r;
                nfar += 1;
            }
            // (Positions matter only to find the child slices' cubes.)
            let xyz = if self.split.is_some_and(|cs| level < cs) {
                child_xyz(pxyz, nth_bit(pnonleaf, r))
            } else {
                pxyz
            };
            let child_dest = self.route(level + 1, dests[r]);
            let area = if deepest {
                self.payload_group(nl, idx, r as u8, child_dest, xyz)?
            } else {
                let a = addr + 2 * r as u32;
                self.arena_group(
                    o.child_group(a),
                    level + 1,
                    idx,
                    r as u8,
                    child_dest,
                    xyz,
                    nl,
                )?
            } as usize;
            before += area;
            sub += area;
        }
        self.groups[idx as usize].far = far;
        Ok((sub + align_up(2 * k + 2 * nfar, 2)).min(u32::MAX as usize) as u32)
    }

    /// The payload group of the split children (`nonleaf`) of a voxel at `pxyz`: voxels of
    /// the slice's level, leaves. Returns its node-area dwords.
    fn payload_group(
        &mut self,
        pnonleaf: u8,
        parent: u32,
        rank: u8,
        dest: u32,
        pxyz: [u32; 3],
    ) -> Result<u32, String> {
        let k = pop(pnonleaf);
        let w = self.w;
        let mut g = Group {
            k: k as u8,
            from_payload: true,
            rank,
            parent,
            dest,
            ..Default::default()
        };
        let (raw_size, dxt_size) = (self.kinds.raw_size(), self.kinds.dxt_size());
        let mut texels = 0usize;
        for r in 0..k {
            let m = (w[self.masks + self.k / 2] >> (16 * (self.k % 2))) as u16;
            self.k += 1;
            let (valid, cm) = (m as u8, (m >> 8) as u8);
            if valid == 0 || cm & !valid != 0 {
                let voxel = self.j; // (the split voxels of this group were counted already)
                return Err(self.fail(format!(
                    "voxel near {voxel}: valid mask {valid:#04x}, contour mask {cm:#04x} inconsistent"
                )));
            }
            g.desc[r] = valid as u32 | (cm as u32) << 16;
            if r == 0 {
                g.contours = self.cpos as u32;
                g.attrs = self.apos as u32;
            }
            self.cpos += pop(cm);
            match self.kinds.attributes {
                AttributeKind::None => {}
                AttributeKind::Dxt => texels += pop(valid),
                AttributeKind::Raw => {
                    let need = raw_size * pop(valid);
                    if self.apos + need > w.len() {
                        return Err(self.fail(format!(
                            "payload ends inside its data (needs word {})",
                            self.apos + need
                        )));
                    }
                    self.apos += need;
                }
            }
        }
        if self.kinds.attributes == AttributeKind::Dxt {
            let need = dxt_size * texels.div_ceil(16);
            if self.apos + need > w.len() {
                let end = self.apos + dxt_size * ((w.len() - self.apos) / dxt_size + 1);
                return Err(self.fail(format!("payload ends inside its data (needs word {end})")));
            }
            g.attrs = self.apos as u32;
            self.apos += need;
        }
        self.push(g, self.n, pxyz, pnonleaf);
        Ok(2 * k as u32)
    }
}

/// DXT blocks of a group.
pub(super) fn group_blocks(g: &Group) -> usize {
    g.desc[..g.k as usize]
        .iter()
        .map(|&d| pop(valid(d)))
        .sum::<usize>()
        .div_ceil(16)
}

/// Where descriptor `r` of `g` has its contours and raw values in the source, given the
/// running offsets of a group stored in descriptor order.
pub(super) fn sources(
    g: &Group,
    r: usize,
    run_c: usize,
    run_a: usize,
    raw_size: usize,
) -> (usize, usize) {
    if g.strided {
        (
            g.contours as usize + 8 * r,
            g.attrs as usize + 8 * raw_size * r,
        )
    } else {
        (g.contours as usize + run_c, g.attrs as usize + run_a)
    }
}

/// Copy the contours and attributes of trunk groups into one buffer (a prepared load keeps
/// them while its source block may move or go), in descriptor order: the groups' offsets then
/// index `out`.
pub(super) fn detach(
    groups: &mut [Group],
    o: &Octree,
    w: &[u32],
    kinds: &Kinds,
    out: &mut Vec<u32>,
) {
    out.clear();
    let raw_size = kinds.raw_size();
    for g in groups {
        let src: &[u32] = if g.from_payload { w } else { &o.words };
        let c_at = out.len() as u32;
        let mut run_c = 0;
        for r in 0..g.k as usize {
            let n = pop(cmask(g.desc[r]));
            let (c0, _) = sources(g, r, run_c, 0, raw_size);
            out.extend_from_slice(&src[c0..c0 + n]);
            run_c += n;
        }
        let a_at = out.len() as u32;
        match kinds.attributes {
            AttributeKind::None => {}
            AttributeKind::Dxt => {
                let n = kinds.dxt_size() * group_blocks(g);
                out.extend_from_slice(&src[g.attrs as usize..g.attrs as usize + n]);
            }
            AttributeKind::Raw => {
                let mut run_a = 0;
                for r in 0..g.k as usize {
                    let n = raw_size * pop(valid(g.desc[r]));
                    let (_, a0) = sources(g, r, 0, run_a, raw_size);
                    out.extend_from_slice(&src[a0..a0 + n]);
                    run_a += n;
                }
            }
        }
        g.contours = c_at;
        g.attrs = a_at;
        g.from_payload = true;
        g.strided = false;
    }
}
