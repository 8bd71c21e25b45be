//! The trunk: blocks of fixed-size sibling-group slots grown down from the top of the
//! arena (see the module docs of [`super`]).

use crate::octree::block::{
    block_info, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS, DXT_SLOT_GROUP, DXT_SLOT_NEXT,
};
use crate::octree::{attach, descriptor, AttributeKind, PAGE_DWORDS};

use super::relayout::{align_up, cmask, group_blocks, nonleaf, pop, valid, Group, Kinds};
use super::writer::write_info;
use super::{relayout, BlockRec, Kind, Streamer, FREE};

/// Trunk block: node-area dwords (a quarter page: 15 group slots of 32 dwords at `2 + 32 s`,
/// so that a DXT trunk block with its pools takes one page).
pub(super) const TRUNK_NODE_DWORDS: usize = PAGE_DWORDS / 4;

/// Group slots per trunk block.
pub(super) const TRUNK_SLOTS: u32 = 15;

/// Dwords of one trunk group slot: 8 descriptors and 8 far-pointer slots.
pub(super) const TRUNK_SLOT_DWORDS: u32 = 32;

/// Distance of a trunk descriptor's far-pointer slot, in dwords.
pub(super) const TRUNK_FAR: u32 = 16;

/// The trunk block layout: pool addresses (relative to the block start) by attachment.
#[derive(Clone, Copy, Debug)]
pub(super) struct TrunkLayout {
    pub contours: usize,
    pub attrs: usize,
    /// Dwords of the block (whole pages).
    pub dwords: usize,
    table: [(u32, usize); 2],
    nat: usize,
}

impl TrunkLayout {
    pub fn new(kinds: &Kinds) -> TrunkLayout {
        let (sizes, nat) = kinds.table();
        let info = TRUNK_NODE_DWORDS;
        let mut at = align_up(
            info + BLOCK_INFO_DWORDS + block_info::ENTRY_DWORDS as usize * nat,
            2,
        );
        let mut t = TrunkLayout {
            contours: 0,
            attrs: 0,
            dwords: 0,
            table: [(0, 0); 2],
            nat,
        };
        for (i, &(kind, size)) in sizes[..nat].iter().enumerate() {
            t.table[i] = (kind, at);
            if kind == attach::CONTOUR {
                t.contours = at;
            } else {
                t.attrs = at;
            }
            at += align_up(size, 2);
        }
        t.dwords = align_up(at, PAGE_DWORDS);
        t
    }

    pub fn pages(&self) -> u32 {
        (self.dwords / PAGE_DWORDS) as u32
    }

    /// An empty trunk block at `base` (its words zero): BlockInfo, page header and the DXT line
    /// table's stream positions (64 texels per group slot).
    pub fn init(&self, words: &mut [u32], base: usize, kinds: &Kinds) {
        write_info(
            words,
            base,
            base + TRUNK_NODE_DWORDS,
            crate::octree::block::NO_SLICE,
            &self.table.map(|(k, p)| (k, p + base))[..self.nat],
        );
        if kinds.attributes == AttributeKind::Dxt {
            for l in 0..TRUNK_NODE_DWORDS / DXT_LINE_DWORDS {
                words[base + self.attrs + 2 * l] = 64 * l as u32;
            }
        }
    }

    /// Write group `g` (contours and attributes in `src`) into group slot `slot` of the
    /// trunk block at `base`; its descriptors with non-leaf children get the far bit (the
    /// slots are written when their targets are placed).
    pub fn write(
        &self,
        words: &mut [u32],
        base: usize,
        slot: u32,
        g: &Group,
        src: &[u32],
        kinds: &Kinds,
    ) {
        let s = slot as usize;
        let addr = base + 2 + 32 * s;
        let (raw_size, dxt_size) = (kinds.raw_size(), kinds.dxt_size());
        let mut codes = 0u32;
        let (mut run_c, mut run_a) = (0usize, 0usize);
        for r in 0..g.k as usize {
            let d = g.desc[r];
            let a = addr + 2 * r;
            let (v, nl, cm) = (valid(d), nonleaf(d), cmask(d));
            let far = if nl != 0 {
                descriptor::pointer_bits(TRUNK_FAR / 2, true)
            } else {
                0
            };
            words[a] = far | descriptor::masks_word(v, nl);
            let cptr = self.contours + 64 * s + 8 * r;
            let rel = if cm != 0 { (base + cptr - a) as u32 } else { 0 };
            words[a + 1] = descriptor::contour_word(rel, cm);
            if cm != 0 {
                let c0 = g.contours as usize + run_c;
                words[base + cptr..base + cptr + pop(cm)].copy_from_slice(&src[c0..c0 + pop(cm)]);
                run_c += pop(cm);
            }
            match kinds.attributes {
                AttributeKind::None => {}
                AttributeKind::Dxt => {
                    codes |= if r == 0 {
                        DXT_SLOT_GROUP
                    } else {
                        DXT_SLOT_NEXT
                    } << (2 * (1 + r));
                }
                AttributeKind::Raw => {
                    let off = 64 * s + 8 * r;
                    words[base + self.attrs + (a - base) / 2] = off as u32;
                    let at = base + self.attrs + TRUNK_NODE_DWORDS / 2 + raw_size * off;
                    let a0 = g.attrs as usize + run_a;
                    let n = raw_size * pop(v);
                    words[at..at + n].copy_from_slice(&src[a0..a0 + n]);
                    run_a += n;
                }
            }
        }
        if kinds.attributes == AttributeKind::Dxt {
            words[base + self.attrs + 2 * s + 1] = codes;
            let lines = TRUNK_NODE_DWORDS / DXT_LINE_DWORDS;
            let at = base + self.attrs + 2 * lines + dxt_size * 4 * s;
            let a0 = g.attrs as usize;
            let n = dxt_size * group_blocks(g);
            words[at..at + n].copy_from_slice(&src[a0..a0 + n]);
        }
    }

    /// Clear group slot `slot` of the trunk block at `base` (descriptors, slots, contours,
    /// attributes, line-table codes): a free slot is all zero.
    pub fn clear(&self, words: &mut [u32], base: usize, slot: u32, kinds: &Kinds) {
        let s = slot as usize;
        let addr = base + 2 + 32 * s;
        words[addr..addr + 32].fill(0);
        if kinds.contours {
            let c = base + self.contours + 64 * s;
            words[c..c + 64].fill(0);
        }
        match kinds.attributes {
            AttributeKind::None => {}
            AttributeKind::Dxt => {
                words[base + self.attrs + 2 * s + 1] = 0;
                let lines = TRUNK_NODE_DWORDS / DXT_LINE_DWORDS;
                let n = kinds.dxt_size() * 4;
                let at = base + self.attrs + 2 * lines + n * s;
                words[at..at + n].fill(0);
            }
            AttributeKind::Raw => {
                let t = base + self.attrs + (addr - base) / 2;
                words[t..t + 16].fill(0);
                let n = kinds.raw_size() * 64;
                let at = base + self.attrs + TRUNK_NODE_DWORDS / 2 + n * s;
                words[at..at + n].fill(0);
            }
        }
    }
}

/// The descriptor address of rank `r` in the trunk group slot at `group`.
pub(super) fn trunk_desc(group: u32, r: u8) -> u32 {
    group + 2 * r as u32
}

/// Address of a trunk descriptor's far-pointer slot.
pub(super) fn trunk_slot(desc: u32) -> u32 {
    desc + TRUNK_FAR
}

impl Streamer {
    /// Add a trunk block below the lowest one (compacting when ordinary blocks lie there).
    pub(super) fn add_trunk_block(&mut self) -> bool {
        let t = self.trunk_layout.pages();
        let bottom = self
            .trunk_blocks
            .last()
            .map_or(self.page_owner.len() as u32, |&b| {
                self.recs[b as usize].as_ref().expect("trunk").page
            });
        let Some(page) = bottom.checked_sub(t) else {
            return false;
        };
        let free = |s: &Self| {
            s.page_owner[page as usize..bottom as usize]
                .iter()
                .all(|&o| o == FREE)
        };
        if !free(self) {
            self.slide_down(None);
            if !free(self) {
                return false;
            }
        }
        let rec = self.new_rec(BlockRec {
            page,
            pages: t,
            kind: Kind::Trunk,
            roots: Vec::new(),
        });
        self.take_pages(page, t, rec);
        let base = page as usize * PAGE_DWORDS;
        self.octree.words[base..base + t as usize * PAGE_DWORDS].fill(0);
        self.trunk_layout
            .init(&mut self.octree.words, base, &self.kinds);
        self.list_block(
            rec,
            TRUNK_NODE_DWORDS as u32,
            self.trunk_layout.dwords as u32,
        );
        self.trunk_blocks.push(rec);
        let slots =
            (0..TRUNK_SLOTS).map(|s| (base + 2 + TRUNK_SLOT_DWORDS as usize * s as usize) as u32);
        self.trunk_free.splice(0..0, slots);
        true
    }

    /// The trunk block holding the group slot at `addr`: (its start, slot index).
    pub(super) fn trunk_slot_of(&self, addr: u32) -> (usize, u32) {
        let base = addr as usize & !(PAGE_DWORDS - 1);
        (base, (addr - base as u32 - 2) / TRUNK_SLOT_DWORDS)
    }

    /// Take the highest free trunk group slot and write `g` into it.
    pub(super) fn put_trunk_group(&mut self, g: &relayout::Group, src: &[u32]) -> u32 {
        let addr = self.trunk_free.pop().expect("a free trunk slot");
        let (base, slot) = self.trunk_slot_of(addr);
        self.trunk_layout
            .write(&mut self.octree.words, base, slot, g, src, &self.kinds);
        self.dirty_trunk(base);
        addr
    }

    /// Free the trunk group slot at `addr` (zeroed).
    pub(super) fn free_trunk_group(&mut self, addr: u32) {
        let (base, slot) = self.trunk_slot_of(addr);
        self.trunk_layout
            .clear(&mut self.octree.words, base, slot, &self.kinds);
        self.dirty_trunk(base);
        let at = self.trunk_free.partition_point(|&a| a < addr);
        self.trunk_free.insert(at, addr);
    }

    pub(super) fn dirty_trunk(&mut self, base: usize) {
        let p = base / PAGE_DWORDS;
        for d in &mut self.dirty[p..p + self.trunk_layout.pages() as usize] {
            *d = true;
        }
    }

    /// Free the lowest trunk blocks while all their slots are free (never the last one).
    pub(super) fn shrink_trunk(&mut self) {
        while self.trunk_blocks.len() > 1 {
            let rec = *self.trunk_blocks.last().expect("trunk");
            let base = self.recs[rec as usize].as_ref().expect("trunk").page * PAGE_DWORDS as u32;
            let n = TRUNK_SLOTS as usize;
            let empty = self.trunk_free.len() >= n
                && self.trunk_free[n - 1] < base + TRUNK_NODE_DWORDS as u32
                && self.trunk_free[0] >= base;
            if !empty {
                break;
            }
            self.trunk_free.drain(..n);
            self.trunk_blocks.pop();
            self.free_block(rec);
        }
    }
}
