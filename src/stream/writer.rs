//! The block writer of streaming: [`write_block`] lays one destination of the relayout walk
//! out as an ordinary compact block: depth first, near pointers where an upper bound of the
//! distance fits 15 bits, far-pointer slots otherwise, contours, raw values and each group's
//! packed DXT blocks copied verbatim, the DXT line table and the raw slot table written as the
//! block writer of `octree::block` writes them (two passes over the groups: addresses, then
//! words).

use crate::octree::block::{
    block_info, Octree, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS, DXT_SLOT_GROUP, DXT_SLOT_NEXT,
    MAX_BLOCK_DWORDS,
};
use crate::octree::{
    attach, descriptor, AttributeKind, MAX_CONTOUR_PTR, MAX_NEAR_PTR, PAGE_DWORDS,
};

use super::relayout::{align_up, cmask, nonleaf, pop, sources, valid, Group, Kinds, NONE};

/// A block laid out at address 0, and the links into it.
#[derive(Default, Debug)]
pub(super) struct NewBlock {
    pub words: Vec<u32>,
    pub node_end: u32,
    /// The groups whose parent lies outside the block: (the parent group's walk index, or
    /// [`NONE`] for the cube voxel; the parent's rank; the group's block-relative address).
    pub roots: Vec<(u32, u8, u32)>,
}

/// Reusable buffers of [`write_block`].
#[derive(Default)]
pub(super) struct Scratch {
    local: Vec<u32>,
    addr: Vec<u32>,
    par: Vec<u32>,
    nv: Vec<u8>,
    /// Per member: the descriptors whose child group gets a far pointer (the walk's estimate,
    /// [`Group::far`], plus those whose near pointer turned out out of reach).
    far: Vec<u8>,
}

impl Scratch {
    /// Bytes of the buffers' capacity.
    pub fn bytes(&self) -> u64 {
        (4 * (self.local.capacity() + self.addr.capacity() + self.par.capacity())
            + self.nv.capacity()
            + self.far.capacity()) as u64
    }

    /// Give back what exceeds about `bytes` (a merge of a large block leaves its buffers
    /// large; the next ones are mostly small).
    pub fn trim(&mut self, bytes: usize) {
        super::trim_vec(&mut self.local, bytes);
        super::trim_vec(&mut self.addr, bytes);
        super::trim_vec(&mut self.par, bytes);
        super::trim_vec(&mut self.nv, bytes);
        super::trim_vec(&mut self.far, bytes);
    }
}

impl NewBlock {
    /// Bytes of its buffers in memory: their capacity, or the words written for a buffer of
    /// the mapped size (its other pages were never touched).
    pub fn bytes(&self) -> u64 {
        let cap = self.words.capacity();
        let words = if super::arena::is_mapped_size(cap) {
            self.words.len()
        } else {
            cap
        };
        (4 * words + 12 * self.roots.capacity()) as u64
    }
}

/// The DXT line-table codes of a group of `k` descriptors in consecutive slots: the first
/// starts the group's texels, the others follow it.
const GROUP_CODES: [u32; 9] = {
    let mut t = [0u32; 9];
    let mut k = 1;
    while k <= 8 {
        let mut c = DXT_SLOT_GROUP;
        let mut r = 1;
        while r < k {
            c |= DXT_SLOT_NEXT << (2 * r);
            r += 1;
        }
        t[k] = c;
        k += 1;
    }
    t
};

/// Upper bound of a span of node-area words once page headers and page-crossing padding are
/// added (as `octree::block` bounds it).
const fn inflate(raw: usize) -> usize {
    (raw + 36) * PAGE_DWORDS / (PAGE_DWORDS - 36) + 1
}

/// The longest span of node-area words whose [`inflate`]d bound a near pointer reaches.
pub(super) const NEAR_SPAN: usize = {
    let (mut lo, mut hi) = (0usize, 2 * MAX_NEAR_PTR as usize);
    // (inflate grows with its argument; inflate(0) is within reach.)
    while lo < hi {
        let mid = (lo + hi).div_ceil(2);
        if inflate(mid) <= 2 * MAX_NEAR_PTR as usize {
            lo = mid;
        } else {
            hi = mid - 1;
        }
    }
    lo
};

/// Lay out the groups `members` (walk indices, in walk order) of `groups` as one compact block
/// whose BlockInfo and page headers carry `id`; `w` holds the payload-sourced words. Two
/// passes over the groups (which pointers are far, the walk found: [`Group::far`]): addresses
/// and pool sizes, then every word straight into place (a group's contours and values copied
/// at once).
#[allow(clippy::too_many_arguments)]
pub(super) fn write_block(
    o: &Octree,
    w: &[u32],
    kinds: &Kinds,
    groups: &[Group],
    members: &[u32],
    id: u32,
    s: &mut Scratch,
    out: &mut NewBlock,
) -> Result<(), String> {
    let too_large = || format!("a block of the slice exceeds {MAX_BLOCK_DWORDS} dwords");
    // Every group is a member (one block, nothing to the trunk): walk indices are local.
    let all = members.len() == groups.len();
    if !all {
        s.local.resize(groups.len(), NONE);
        for (i, &g) in members.iter().enumerate() {
            s.local[g as usize] = i as u32;
        }
    }
    let dest = groups[members[0] as usize].dest;
    let (raw_size, dxt_size) = (kinds.raw_size(), kinds.dxt_size());
    // The parent's member index (or NONE: it lies outside the block), the valid children of
    // each group, the far pointers the walk estimated, and the pool sizes.
    s.par.clear();
    s.nv.clear();
    s.far.clear();
    let (mut ncontours, mut nattrs) = (0usize, 0usize);
    for &gi in members {
        let g = &groups[gi as usize];
        let k = g.k as usize;
        s.par.push(if g.parent == NONE {
            NONE
        } else if all {
            g.parent
        } else if groups[g.parent as usize].dest == dest {
            s.local[g.parent as usize]
        } else {
            NONE
        });
        s.far.push(g.far);
        let (mut valid_sum, mut c_sum) = (0usize, 0usize);
        for &d in &g.desc[..k] {
            valid_sum += pop(valid(d));
            c_sum += pop(cmask(d));
        }
        s.nv.push(valid_sum as u8);
        ncontours += c_sum;
        nattrs += match kinds.attributes {
            AttributeKind::None => 0,
            AttributeKind::Dxt => dxt_size * valid_sum.div_ceil(16),
            AttributeKind::Raw => raw_size * valid_sum,
        };
    }
    // Addresses in walk order (depth first; a group never crosses a page). The walk's
    // estimate of which pointers must be far is an upper bound; should a near pointer still
    // be out of reach, its descriptor gets a far-pointer slot and the addresses are laid
    // again (far slots only push groups further, so each round adds far pointers until
    // every near one reaches).
    let mut cursor;
    loop {
        s.addr.clear();
        cursor = 2usize;
        for (i, &gi) in members.iter().enumerate() {
            let unit = 2 * groups[gi as usize].k as usize + 2 * pop(s.far[i]);
            if cursor.is_multiple_of(PAGE_DWORDS) {
                cursor += 2;
            }
            let page_end = (cursor / PAGE_DWORDS + 1) * PAGE_DWORDS;
            if cursor + unit > page_end {
                cursor = page_end + 2;
            }
            s.addr.push(cursor as u32);
            cursor += unit;
            if cursor > MAX_BLOCK_DWORDS {
                return Err(too_large());
            }
        }
        let mut out_of_reach = false;
        for (i, &gi) in members.iter().enumerate() {
            let p = s.par[i];
            if p == NONE {
                continue;
            }
            let rank = groups[gi as usize].rank;
            if s.far[p as usize] >> rank & 1 != 0 {
                continue;
            }
            let pdesc = s.addr[p as usize] as usize + 2 * rank as usize;
            if (s.addr[i] as usize - pdesc) / 2 > MAX_NEAR_PTR as usize {
                s.far[p as usize] |= 1 << rank;
                out_of_reach = true;
            }
        }
        if !out_of_reach {
            break;
        }
    }
    // BlockInfo, attachment table, pools.
    let node_end = align_up(cursor, 2);
    let info = node_end;
    let mut table: [(u32, usize); 2] = [(0, 0); 2];
    let mut nat = 0;
    let kinds_n = kinds.contours as usize + (kinds.attributes != AttributeKind::None) as usize;
    let mut at = align_up(
        info + BLOCK_INFO_DWORDS + block_info::ENTRY_DWORDS as usize * kinds_n,
        2,
    );
    let (mut cpool, mut apool, mut avalues) = (0usize, 0usize, 0usize);
    if kinds.contours {
        table[nat] = (attach::CONTOUR, at);
        nat += 1;
        cpool = at;
        at += align_up(ncontours, 2);
    }
    let lines = node_end.div_ceil(DXT_LINE_DWORDS);
    match kinds.attributes {
        AttributeKind::None => {}
        AttributeKind::Dxt => {
            table[nat] = (attach::dxt(kinds.uniform), at);
            nat += 1;
            apool = at;
            avalues = at + 2 * lines;
            at += align_up(2 * lines + nattrs, 2);
        }
        AttributeKind::Raw => {
            table[nat] = (attach::raw(kinds.uniform), at);
            nat += 1;
            apool = at;
            avalues = at + node_end / 2;
            at += align_up(node_end / 2 + nattrs, 2);
        }
    }
    let end = at;
    if end > MAX_BLOCK_DWORDS || cpool + ncontours > MAX_CONTOUR_PTR as usize {
        return Err(too_large());
    }
    out.words.clear();
    out.words.resize(end, 0);
    out.roots.clear();
    let words = &mut out.words;
    // Descriptors, pointers, contours and attributes, straight into place; the copies of
    // groups whose words follow each other in the source and the block are joined.
    let mut texel = 0u32;
    let mut lt = LineTable { apool, next: 0 };
    let (mut c_at, mut a_at) = (cpool, avalues);
    let mut pend_c = Copy::default();
    let mut pend_a = Copy::default();
    for (i, &gi) in members.iter().enumerate() {
        let g = &groups[gi as usize];
        let k = g.k as usize;
        let addr = s.addr[i] as usize;
        match s.par[i] {
            NONE => out.roots.push((g.parent, g.rank, addr as u32)),
            p => {
                let p = p as usize;
                let pdesc = s.addr[p] as usize + 2 * g.rank as usize;
                let pfar = s.far[p];
                if pfar >> g.rank & 1 != 0 {
                    let pk = groups[members[p] as usize].k as usize;
                    let before = pop(pfar & ((1u8 << g.rank) - 1));
                    let slot = s.addr[p] as usize + 2 * pk + 2 * before;
                    words[slot] = ((addr - pdesc) / 2) as u32;
                    words[pdesc] |= descriptor::pointer_bits(((slot - pdesc) / 2) as u32, true);
                } else {
                    // (Within reach: the layout above made every out-of-reach pointer far.)
                    let ptr = (addr - pdesc) / 2;
                    debug_assert!(ptr <= MAX_NEAR_PTR as usize);
                    words[pdesc] |= descriptor::pointer_bits(ptr as u32, false);
                }
            }
        }
        let nv = s.nv[i] as usize;
        let (c_first, a_first) = (c_at, a_at);
        if !g.strided && kinds.attributes != AttributeKind::Raw {
            // (Most groups.) Descriptors and contour pointers; with DXT, the group's slot
            // codes at once when it lies in one line of the line table.
            for (r, dw) in words[addr..addr + 2 * k].chunks_exact_mut(2).enumerate() {
                let d = g.desc[r];
                let cm = cmask(d);
                dw[0] = descriptor::masks_word(valid(d), nonleaf(d));
                let cptr = if cm != 0 {
                    (c_at - addr - 2 * r) as u32
                } else {
                    0
                };
                dw[1] = descriptor::contour_word(cptr, cm);
                c_at += pop(cm);
            }
            if kinds.attributes == AttributeKind::Dxt {
                let slot = addr / 2;
                if (slot % 16) + k <= 16 {
                    lt.reach(words, addr, texel);
                    texel = texel.next_multiple_of(16);
                    words[apool + 2 * (addr / DXT_LINE_DWORDS) + 1] |=
                        GROUP_CODES[k] << (2 * (slot % 16));
                    texel += nv as u32;
                } else {
                    for r in 0..k {
                        lt.slot(words, &mut texel, addr + 2 * r, r, valid(g.desc[r]));
                    }
                }
            }
        } else {
            let src: &[u32] = if g.from_payload { w } else { &o.words };
            let (mut run_c, mut run_a) = (0usize, 0usize);
            for r in 0..k {
                let d = g.desc[r];
                let a = addr + 2 * r;
                let (v, nl, cm) = (valid(d), nonleaf(d), cmask(d));
                words[a] = descriptor::masks_word(v, nl);
                words[a + 1] = descriptor::contour_word(0, cm);
                let (c0, a0) = sources(g, r, run_c, run_a, raw_size);
                if cm != 0 {
                    words[a + 1] = descriptor::contour_word((c_at - a) as u32, cm);
                    if g.strided {
                        words[c_at..c_at + pop(cm)].copy_from_slice(&src[c0..c0 + pop(cm)]);
                    }
                    c_at += pop(cm);
                    run_c += pop(cm);
                }
                match kinds.attributes {
                    AttributeKind::None => {}
                    AttributeKind::Dxt => lt.slot(words, &mut texel, a, r, v),
                    AttributeKind::Raw => {
                        words[apool + a / 2] = ((a_at - avalues) / raw_size) as u32;
                        let n = raw_size * pop(v);
                        if g.strided {
                            words[a_at..a_at + n].copy_from_slice(&src[a0..a0 + n]);
                        }
                        a_at += n;
                        run_a += n;
                    }
                }
            }
        }
        if !g.strided {
            // In descriptor order in the source: the group's words at once.
            pend_c.add(
                words,
                w,
                &o.words,
                g.from_payload,
                g.contours as usize,
                c_first,
                c_at - c_first,
            );
            if kinds.attributes == AttributeKind::Raw {
                pend_a.add(
                    words,
                    w,
                    &o.words,
                    g.from_payload,
                    g.attrs as usize,
                    a_first,
                    a_at - a_first,
                );
            }
        }
        if kinds.attributes == AttributeKind::Dxt {
            let n = dxt_size * nv.div_ceil(16);
            pend_a.add(
                words,
                w,
                &o.words,
                g.from_payload,
                g.attrs as usize,
                a_at,
                n,
            );
            a_at += n;
        }
    }
    pend_c.flush(words, w, &o.words);
    pend_a.flush(words, w, &o.words);
    if kinds.attributes == AttributeKind::Dxt && lines > 0 {
        lt.reach(words, (lines - 1) * DXT_LINE_DWORDS, texel);
    }
    if !all {
        for &gi in members {
            s.local[gi as usize] = NONE;
        }
    }
    write_info(words, 0, info, id, &table[..nat]);
    out.node_end = node_end as u32;
    Ok(())
}

/// The DXT line table as the writer fills it in node-area order: each line's first texel and
/// the slot codes.
struct LineTable {
    apool: usize,
    /// The next line to start.
    next: usize,
}

impl LineTable {
    /// Start every line up to that of node-area word `a` at `texel`.
    #[inline]
    fn reach(&mut self, words: &mut [u32], a: usize, texel: u32) {
        let line = a / DXT_LINE_DWORDS;
        while self.next <= line {
            words[self.apool + 2 * self.next] = texel;
            self.next += 1;
        }
    }

    /// Descriptor `r` of a group, at node-area word `a`, with valid mask `v`: its line
    /// started, its slot code, its texels counted (a group's texels start on a block).
    #[inline]
    fn slot(&mut self, words: &mut [u32], texel: &mut u32, a: usize, r: usize, v: u8) {
        self.reach(words, a, *texel);
        let code = if r == 0 {
            *texel = texel.next_multiple_of(16);
            DXT_SLOT_GROUP
        } else {
            DXT_SLOT_NEXT
        };
        words[self.apool + 2 * (a / DXT_LINE_DWORDS) + 1] |= code << (2 * ((a / 2) % 16));
        *texel += pop(v) as u32;
    }
}

/// A copy of source words into a block, grown while the next one continues it.
#[derive(Default)]
struct Copy {
    from_payload: bool,
    src: usize,
    dst: usize,
    len: usize,
}

impl Copy {
    #[allow(clippy::too_many_arguments)]
    fn add(
        &mut self,
        words: &mut [u32],
        w: &[u32],
        arena: &[u32],
        from_payload: bool,
        src: usize,
        dst: usize,
        len: usize,
    ) {
        if len == 0 {
            return;
        }
        if self.len > 0
            && self.from_payload == from_payload
            && self.src + self.len == src
            && self.dst + self.len == dst
        {
            self.len += len;
            return;
        }
        self.flush(words, w, arena);
        *self = Copy {
            from_payload,
            src,
            dst,
            len,
        };
    }

    fn flush(&mut self, words: &mut [u32], w: &[u32], arena: &[u32]) {
        if self.len > 0 {
            let src = if self.from_payload { w } else { arena };
            words[self.dst..self.dst + self.len]
                .copy_from_slice(&src[self.src..self.src + self.len]);
            self.len = 0;
        }
    }
}

/// BlockInfo, attachment table and page headers of the block at `start` whose node area ends
/// at `info`.
pub(super) fn write_info(
    words: &mut [u32],
    start: usize,
    info: usize,
    id: u32,
    table: &[(u32, usize)],
) {
    words[info..info + BLOCK_INFO_DWORDS].copy_from_slice(&[
        id,
        id,
        (info - start) as u32,
        table.len() as u32,
    ]);
    for (i, &(kind, pool)) in table.iter().enumerate() {
        let e = info + BLOCK_INFO_DWORDS + block_info::ENTRY_DWORDS as usize * i;
        words[e] = kind;
        words[e + 1] = (pool - info) as u32;
    }
    let mut page = start;
    while page < info {
        words[page] = (info - page) as u32;
        words[page + 1] = id;
        page += PAGE_DWORDS;
    }
}
