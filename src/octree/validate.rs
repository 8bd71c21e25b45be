//! `validate`: proof that an [`Octree`] is safe to traverse, required before any ray caster
//! (and before any upload to a GPU). After it passes, every pointer a traversal can follow,
//! every page header, block info, attachment table entry, contour and attribute index lies in
//! range, every child group lies inside one page of its block's node area, near pointers only
//! go forward (far pointers may lead back: a streamed octree's blocks lie in any order), and each
//! descriptor is reachable once (so there are no cycles), within the declared depth.

use super::block::{
    block_info, node_align, BlockRange, Octree, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS,
    DXT_LINE_ENTRY_DWORDS, DXT_SLOT_BITS, DXT_SLOT_GROUP, DXT_SLOT_NONE, RAW_VALUE_DWORDS,
};
use super::descriptor::{ChildDescriptor, DESCRIPTOR_DWORDS};
use super::tree::AttributeKind;
use super::{attach, MAX_LEVELS, PAGE_DWORDS};
use crate::dxt::layout::{field, BLOCK_DWORDS, BLOCK_TEXELS, NORMAL_HALF_DWORDS};

/// What is wrong, and where (dword address).
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("octree word {addr}: {what}")]
pub struct ValidationError {
    pub addr: u64,
    pub what: String,
}

fn err<T>(addr: impl Into<u64>, what: impl Into<String>) -> Result<T, ValidationError> {
    Err(ValidationError {
        addr: addr.into(),
        what: what.into(),
    })
}

#[derive(Clone, Debug)]
struct BlockView {
    start: u32,
    node_end: u32,
    contours: Option<(u32, u32)>,
    attrs: Option<(u32, u32)>,
}

/// Dwords per DXT unit (a block, or its normal half in an octree of one colour) and per raw
/// value (colour and normal, or the normal alone).
fn unit_sizes(o: &Octree) -> (u64, u64) {
    if o.uniform_color.is_some() {
        (NORMAL_HALF_DWORDS as u64, 1)
    } else {
        (BLOCK_DWORDS as u64, RAW_VALUE_DWORDS as u64)
    }
}

/// The checks of the whole octree before its blocks: levels, size, a uniform colour only with
/// attributes.
fn check_header(o: &Octree) -> Result<(), ValidationError> {
    if o.levels == 0 || o.levels > MAX_LEVELS {
        return err(0u32, format!("levels {} outside 1..=23", o.levels));
    }
    if o.words.len() as u64 > u32::MAX as u64 {
        return err(0u32, "more than 2^32 words");
    }
    if o.uniform_color.is_some() && o.attributes == AttributeKind::None {
        return err(0u32, "a uniform colour on an octree without attributes");
    }
    Ok(())
}

/// A block's range: page-aligned, after the previous block's end, in bounds, a node area.
fn check_block_order(o: &Octree, bi: usize, prev_end: u64) -> Result<(), ValidationError> {
    let b = o.blocks[bi];
    let align = node_align(o.attributes) as u64;
    let (start, end, node_end) = (
        b.start as u64,
        b.start as u64 + b.len as u64,
        b.node_end as u64,
    );
    if start % PAGE_DWORDS as u64 != 0
        || start < prev_end
        || end > o.words.len() as u64
        || node_end > end
        || node_end < start + align
    {
        return err(
            start,
            format!(
                "block {bi}: bad range {start}+{} (node area to {node_end})",
                b.len
            ),
        );
    }
    Ok(())
}

/// A block's BlockInfo, page headers, attachment table and pools (its range checked first).
fn block_view(o: &Octree, bi: usize) -> Result<BlockView, ValidationError> {
    let b = o.blocks[bi];
    let (start, end, node_end) = (
        b.start as u64,
        b.start as u64 + b.len as u64,
        b.node_end as u64,
    );
    let uniform = o.uniform_color.is_some();
    let (dxt_kind, raw_kind) = (attach::dxt(uniform), attach::raw(uniform));
    let info = node_end;
    if info + BLOCK_INFO_DWORDS as u64 > end {
        return err(info, format!("block {bi}: BlockInfo outside the block"));
    }
    let w = |i: u64| o.words[i as usize];
    let (back, attachments) = (
        info + block_info::BACK as u64,
        info + block_info::ATTACHMENTS as u64,
    );
    if w(back) as u64 != info - start {
        return err(
            back,
            format!(
                "block {bi}: BlockInfo offset {} does not lead to the block start",
                w(back)
            ),
        );
    }
    let nat = w(attachments) as u64;
    if nat > block_info::MAX_ATTACHMENTS as u64
        || info + (BLOCK_INFO_DWORDS as u64) + block_info::ENTRY_DWORDS as u64 * nat > end
    {
        return err(
            attachments,
            format!("block {bi}: {nat} attachments do not fit"),
        );
    }
    let mut page = start;
    while page < node_end {
        if page + w(page) as u64 != info {
            return err(
                page,
                format!("block {bi}: page header does not lead to its BlockInfo"),
            );
        }
        page += PAGE_DWORDS as u64;
    }
    let mut view = BlockView {
        start: b.start,
        node_end: b.node_end,
        contours: None,
        attrs: None,
    };
    let mut ptrs: Vec<(u32, u64)> = Vec::new();
    for j in 0..nat {
        let kind = w(info + 4 + 2 * j);
        let p = info + w(info + 5 + 2 * j) as u64;
        if p < info + 4 + 2 * nat || p > end {
            return err(
                info + 5 + 2 * j,
                format!("block {bi}: attachment {j} pointer out of the block"),
            );
        }
        ptrs.push((kind, p));
    }
    for (j, &(kind, p)) in ptrs.iter().enumerate() {
        let next = ptrs
            .iter()
            .map(|q| q.1)
            .filter(|&q| q > p)
            .min()
            .unwrap_or(end);
        let range = Some((p as u32, next as u32));
        match kind {
            attach::CONTOUR => view.contours = range,
            k if k == dxt_kind && o.attributes == AttributeKind::Dxt => {
                let table = DXT_LINE_ENTRY_DWORDS as u64
                    * (node_end - start).div_ceil(DXT_LINE_DWORDS as u64);
                if next - p < table {
                    return err(
                        p,
                        format!("block {bi}: DXT line table shorter than {table} dwords"),
                    );
                }
                view.attrs = range;
            }
            k if k == raw_kind && o.attributes == AttributeKind::Raw => {
                if next - p < (node_end - start) / 2 {
                    return err(p, format!("block {bi}: raw attribute slot table too short"));
                }
                view.attrs = range;
            }
            _ => {
                return err(
                    info + 4 + 2 * j as u64,
                    format!("block {bi}: unexpected attachment type {kind}"),
                )
            }
        }
    }
    if o.attributes != AttributeKind::None && view.attrs.is_none() {
        return err(
            info,
            format!("block {bi}: colour/normal attachment missing"),
        );
    }
    Ok(view)
}

/// Check everything a traversal or an attribute lookup can touch.
pub fn validate(o: &Octree) -> Result<(), ValidationError> {
    check_header(o)?;
    let len = o.words.len() as u64;
    let align = node_align(o.attributes) as u32;
    let mut views = Vec::with_capacity(o.blocks.len());
    let mut prev_end = 0u64;
    for (bi, b) in o.blocks.iter().enumerate() {
        check_block_order(o, bi, prev_end)?;
        prev_end = b.start as u64 + b.len as u64;
        views.push(block_view(o, bi)?);
    }
    let Some(root) = o.root else { return Ok(()) };
    let mut seen = vec![0u64; (len as usize / 2).div_ceil(64)];
    check_group(&views, root, 1, align)?;
    let mut stack = vec![(root, 0u32)];
    while let Some((addr, depth)) = stack.pop() {
        let q = addr as usize / 2;
        if seen[q / 64] >> (q % 64) & 1 != 0 {
            return err(addr, "descriptor reached twice");
        }
        seen[q / 64] |= 1 << (q % 64);
        let v = &views[find(&views, addr).expect("checked by check_group")];
        let Some((target, k)) = check_descriptor(o, v, addr, depth)? else {
            continue;
        };
        let tb = check_group(&views, target, k, align)?;
        check_dxt_group(o, &views[tb], target, k)?;
        for i in (0..k).rev() {
            stack.push((target + 2 * i, depth + 1));
        }
    }
    Ok(())
}

/// The block (index in `views`) whose node area holds `addr`.
fn find(views: &[BlockView], addr: u32) -> Option<usize> {
    let i = views.partition_point(|v| v.start <= addr);
    (i > 0 && addr < views[i - 1].node_end).then(|| i - 1)
}

/// A group of `k` descriptors at `addr` must sit in one page of one node area, aligned, clear
/// of the page header; returns its block.
fn check_group(
    views: &[BlockView],
    addr: u32,
    k: u32,
    align: u32,
) -> Result<usize, ValidationError> {
    let bi = find(views, addr).ok_or_else(|| ValidationError {
        addr: addr as u64,
        what: "descriptor outside every node area".into(),
    })?;
    let v = &views[bi];
    let rel = addr - v.start;
    let in_page = addr as usize % PAGE_DWORDS;
    let end = addr as u64 + 2 * k as u64;
    if !rel.is_multiple_of(align)
        || in_page < align as usize
        || end > v.node_end as u64
        || (in_page + 2 * k as usize) > PAGE_DWORDS
    {
        return err(
            addr,
            format!("child group of {k} descriptors misplaced (alignment, page or node area)"),
        );
    }
    Ok(bi)
}

/// The texel of the descriptor at `addr` in DXT block `v` whose attachment pool starts at `lo`
/// (the lookup of `Octree::dxt_texel`, without wrapping); `None` when the line table does not
/// mark the descriptor.
fn dxt_texel(o: &Octree, v: &BlockView, lo: u32, addr: u32) -> Option<u64> {
    let rel = (addr - v.start) as u64;
    let dd = DESCRIPTOR_DWORDS as u64;
    let line = rel / DXT_LINE_DWORDS as u64;
    let slot = (rel % DXT_LINE_DWORDS as u64) / dd;
    let e = lo as usize + DXT_LINE_ENTRY_DWORDS * line as usize;
    let (mut t, codes) = (o.words[e] as u64, o.words[e + 1]);
    let code = |s: u64| field(codes, DXT_SLOT_BITS * s as u32, DXT_SLOT_BITS);
    if code(slot) == DXT_SLOT_NONE {
        return None;
    }
    for s in 0..=slot {
        if code(s) == DXT_SLOT_GROUP {
            t = t.next_multiple_of(BLOCK_TEXELS as u64);
        }
        if s < slot && code(s) != DXT_SLOT_NONE {
            let w = o.words[(addr as u64 - dd * (slot - s)) as usize];
            t += ChildDescriptor([w, 0]).valid_mask().count_ones() as u64;
        }
    }
    Some(t)
}

/// Texels the DXT pool of block `v` holds (0 without attributes).
fn dxt_pool_texels(o: &Octree, v: &BlockView) -> u64 {
    let Some((lo, hi)) = v.attrs else { return 0 };
    let (dxt_size, _) = unit_sizes(o);
    let table = Octree::dxt_table_dwords(v.node_end - v.start) as u64;
    let blocks = (hi as u64 - lo as u64).saturating_sub(table) / dxt_size;
    (BLOCK_TEXELS as u64 * blocks).min(u32::MAX as u64)
}

/// `Octree::to_tree` copies the texels of a DXT child group as one run, from its first
/// descriptor's texel over the group's texel count: every sibling's texels must lie in that
/// run, and the run in the pool. (A layout's groups are contiguous runs.)
fn check_dxt_group(o: &Octree, v: &BlockView, g: u32, k: u32) -> Result<(), ValidationError> {
    if o.attributes != AttributeKind::Dxt {
        return Ok(());
    }
    let Some((lo, _)) = v.attrs else {
        return Ok(());
    };
    let count = |a: u32| (o.words[a as usize] >> 8 & 0xff).count_ones() as u64;
    // An unmarked descriptor is reported when it is checked itself.
    let Some(t0) = dxt_texel(o, v, lo, g) else {
        return Ok(());
    };
    let end = t0 + (0..k).map(|i| count(g + 2 * i)).sum::<u64>();
    if end > dxt_pool_texels(o, v) {
        return err(g, "DXT texels of the child group out of their pool");
    }
    for i in 1..k {
        let a = g + 2 * i;
        if let Some(t) = dxt_texel(o, v, lo, a) {
            if t < t0 || t + count(a) > end {
                return err(a, "DXT texels outside their child group's run");
            }
        }
    }
    Ok(())
}

/// The checks of one descriptor at `addr` (in the node area of `v`, at `depth`): masks,
/// contour and attribute indices, its child pointer. Returns its children's group (address,
/// descriptor count), not checked yet, when it has non-leaf children.
fn check_descriptor(
    o: &Octree,
    v: &BlockView,
    addr: u32,
    depth: u32,
) -> Result<Option<(u32, u32)>, ValidationError> {
    let len = o.words.len() as u64;
    let d = ChildDescriptor([o.words[addr as usize], o.words[addr as usize + 1]]);
    let (valid, nonleaf, cmask) = (d.valid_mask(), d.nonleaf_mask(), d.contour_mask());
    if valid == 0 {
        return err(addr, "descriptor with an empty valid mask");
    }
    if nonleaf & !valid != 0 || cmask & !valid != 0 {
        return err(addr, format!("non-leaf mask {nonleaf:#04x} or contour mask {cmask:#04x} outside valid mask {valid:#04x}"));
    }
    if cmask != 0 {
        let (lo, hi) = v.contours.ok_or_else(|| ValidationError {
            addr: addr as u64,
            what: "contour mask set but the block has no contours".into(),
        })?;
        let p = addr as u64 + d.contour_ptr() as u64;
        if p < lo as u64 || p + cmask.count_ones() as u64 > hi as u64 {
            return err(addr + 1, "contour pointer out of the contour pool");
        }
    } else if d.contour_ptr() != 0 {
        return err(addr + 1, "contour pointer without contours");
    }
    if let Some((lo, hi)) = v.attrs {
        let (_, raw_size) = unit_sizes(o);
        let rel = (addr - v.start) as u64;
        match o.attributes {
            AttributeKind::Dxt => {
                let Some(t) = dxt_texel(o, v, lo, addr) else {
                    return err(addr, "DXT line table does not mark this descriptor");
                };
                if t + valid.count_ones() as u64 > dxt_pool_texels(o, v) {
                    return err(addr, "DXT texels out of their pool");
                }
            }
            _ => {
                let slots = (v.node_end - v.start) as u64 / 2;
                let off = o.words[lo as usize + rel as usize / 2] as u64;
                if lo as u64 + slots + raw_size * (off + valid.count_ones() as u64) > hi as u64 {
                    return err(addr, "raw attribute values out of their pool");
                }
            }
        }
    }
    let k = nonleaf.count_ones();
    if k == 0 {
        if d.child_ptr() != 0 || d.far() {
            return err(
                addr,
                "child pointer on a descriptor without non-leaf children",
            );
        }
        return Ok(None);
    }
    if depth + 1 >= o.levels {
        return err(addr, format!("non-leaf children below level {}", o.levels));
    }
    let mut target = addr as u64 + 2 * d.child_ptr() as u64;
    if d.far() {
        if target + 2 > v.node_end as u64 || target <= addr as u64 {
            return err(addr, "far pointer slot out of the node area");
        }
        let off = o.words[target as usize] as i32 as i64;
        target = (addr as i64 + 2 * off).max(0) as u64;
    }
    // Near pointers only go forward; a far pointer may lead anywhere (a streamed octree's
    // blocks lie in any order), as every descriptor may be reached only once (no cycles).
    if (!d.far() && target <= addr as u64) || target + 2 * k as u64 > len {
        return err(
            addr,
            format!("child pointer to {target} is not forward and in range"),
        );
    }
    Ok(Some((target as u32, k)))
}

/// Source of the entry into a block that the octree's root is.
const ROOT: u32 = u32::MAX;

/// What the last check proved about one block (its words unchanged since).
#[derive(Clone, Debug)]
struct Summary {
    range: BlockRange,
    view: BlockView,
    /// Groups entered from outside the block: (address, descriptors, depth, start of the block
    /// holding the pointer or [`ROOT`]), by address.
    entries: Vec<(u32, u32, u32, u32)>,
    /// Groups outside the block that its descriptors lead to: (address, descriptors, depth),
    /// by address.
    exits: Vec<(u32, u32, u32)>,
}

/// Validation of an octree whose words change a few pages at a time (a streamed arena), with
/// the verdict of [`validate`]: after a whole check, [`Validator::update`] checks again only the
/// blocks whose pages changed (their structure and every descriptor reached in them) and of
/// the others only the pointers between blocks. Blocks whose words did not change keep what the
/// last check proved about them: which groups enter them (from where, at which depth) and
/// which groups outside they lead to. An arrival into an unchanged block must be one of its
/// proven entries, whose previous source changed, claimed once; anything else (a new way into
/// an unchanged block, a shape change) falls back to the whole check. The pages not listed
/// must be unchanged since the last check (what a device copy that only receives the listed
/// pages needs anyway).
#[derive(Default)]
pub struct Validator {
    /// By block start.
    blocks: std::collections::HashMap<u32, Summary>,
    /// Word count, levels, attributes and uniform colour of the octree last checked (`None`:
    /// nothing proven).
    shape: Option<Shape>,
    /// Descriptors reached (one bit per qword), clear between checks.
    seen: Vec<u64>,
    /// Blocks the last check went through in full.
    checked: usize,
}

/// What must not change between incremental checks.
type Shape = (usize, u32, AttributeKind, Option<[u8; 4]>);

fn shape(o: &Octree) -> Shape {
    (o.words.len(), o.levels, o.attributes, o.uniform_color)
}

/// Why an incremental check stopped.
enum Stop {
    Invalid(ValidationError),
    /// Not provable from what was proven before: check everything.
    Whole,
}

impl From<ValidationError> for Stop {
    fn from(e: ValidationError) -> Stop {
        Stop::Invalid(e)
    }
}

impl Validator {
    /// Check `o` as a whole, as [`validate`] does, and remember what it proved.
    pub fn check_all(&mut self, o: &Octree) -> Result<(), ValidationError> {
        self.run(o, None)
    }

    /// Check `o` again after the words of `dirty_pages` (8 KiB pages, any order) changed and
    /// nothing else did, blocks added, removed or moved included (a moved block's pages are
    /// dirty).
    pub fn update(&mut self, o: &Octree, dirty_pages: &[u32]) -> Result<(), ValidationError> {
        if self.shape != Some(shape(o)) {
            return self.run(o, None);
        }
        self.run(o, Some(dirty_pages))
    }

    /// Blocks the last successful check went through in full (the others were taken as
    /// proven).
    pub fn checked_blocks(&self) -> usize {
        self.checked
    }

    fn run(&mut self, o: &Octree, dirty: Option<&[u32]>) -> Result<(), ValidationError> {
        let r = match self.incremental(o, dirty) {
            Ok(()) => Ok(()),
            Err(Stop::Invalid(e)) => Err(e),
            Err(Stop::Whole) => match self.incremental(o, None) {
                Ok(()) => Ok(()),
                Err(Stop::Invalid(e)) => Err(e),
                Err(Stop::Whole) => unreachable!("a whole check proves or refutes"),
            },
        };
        if r.is_ok() {
            self.shape = Some(shape(o));
        } else {
            self.blocks.clear();
            self.shape = None;
        }
        r
    }

    /// `dirty: None` checks everything.
    fn incremental(&mut self, o: &Octree, dirty: Option<&[u32]>) -> Result<(), Stop> {
        check_header(o)?;
        let len = o.words.len();
        let align = node_align(o.attributes) as u32;
        let mut dirty_page = vec![false; len.div_ceil(PAGE_DWORDS)];
        for &p in dirty.unwrap_or(&[]) {
            if let Some(d) = dirty_page.get_mut(p as usize) {
                *d = true;
            }
        }
        // Blocks: every range; the structure of the changed ones.
        let n = o.blocks.len();
        let mut views = Vec::with_capacity(n);
        let mut changed = vec![false; n];
        let mut prev_end = 0u64;
        for (bi, b) in o.blocks.iter().enumerate() {
            check_block_order(o, bi, prev_end)?;
            prev_end = b.start as u64 + b.len as u64;
            let pages = b.start as usize / PAGE_DWORDS
                ..(b.start + b.len).div_ceil(PAGE_DWORDS as u32) as usize;
            let kept = dirty
                .and_then(|_| self.blocks.get(&b.start))
                .filter(|s| s.range == *b && !dirty_page[pages.clone()].contains(&true));
            match kept {
                Some(s) => views.push(s.view.clone()),
                None => {
                    views.push(block_view(o, bi)?);
                    changed[bi] = true;
                }
            }
        }
        if self.seen.len() < (len / 2).div_ceil(64) {
            self.seen = vec![0; (len / 2).div_ceil(64)];
        }
        let r = self.traverse(o, &views, &changed, align);
        // Clear what the traversal marked (only descriptors of changed blocks are marked).
        for (bi, b) in o.blocks.iter().enumerate() {
            if changed[bi] {
                let (a, z) = (b.start as usize / 2 / 64, (b.start + b.len) as usize / 2);
                let z = z.div_ceil(64).min(self.seen.len());
                self.seen[a.min(z)..z].fill(0);
            }
        }
        let (mut entries, mut exits) = r?;
        // Remember: fresh summaries of the changed blocks, the others as they were (with the
        // entries claimed now attributed to their new sources).
        let mut blocks = std::collections::HashMap::with_capacity(n);
        let mut old = std::mem::take(&mut self.blocks);
        for (bi, b) in o.blocks.iter().enumerate() {
            let s = if changed[bi] {
                let mut en = std::mem::take(&mut entries[bi]);
                en.sort_unstable();
                let mut ex = std::mem::take(&mut exits[bi]);
                ex.sort_unstable();
                Summary {
                    range: *b,
                    view: views[bi].clone(),
                    entries: en,
                    exits: ex,
                }
            } else {
                let mut s = old.remove(&b.start).expect("kept");
                for &(a, k, d, src) in &entries[bi] {
                    let i = s
                        .entries
                        .binary_search_by_key(&a, |e| e.0)
                        .expect("claimed entries are proven ones");
                    s.entries[i] = (a, k, d, src);
                }
                s
            };
            blocks.insert(b.start, s);
        }
        self.blocks = blocks;
        self.checked = changed.iter().filter(|&&c| c).count();
        Ok(())
    }

    /// Every descriptor reachable from the root, in changed blocks checked one by one, in
    /// unchanged ones taken as proven. Returns per block the entries and exits found.
    #[allow(clippy::type_complexity)]
    fn traverse(
        &mut self,
        o: &Octree,
        views: &[BlockView],
        changed: &[bool],
        align: u32,
    ) -> Result<(Vec<Vec<(u32, u32, u32, u32)>>, Vec<Vec<(u32, u32, u32)>>), Stop> {
        let n = views.len();
        let mut entries: Vec<Vec<(u32, u32, u32, u32)>> = vec![Vec::new(); n];
        let mut exits: Vec<Vec<(u32, u32, u32)>> = vec![Vec::new(); n];
        let Some(root) = o.root else {
            return Ok((entries, exits));
        };
        enum Work {
            /// A descriptor of a changed block: (address, depth, block).
            Desc(u32, u32, usize),
            /// A group reached from outside its block: (address, descriptors, depth, source
            /// block start or ROOT, source block index if changed).
            Arrive(u32, u32, u32, u32, Option<usize>),
        }
        let mut work = vec![Work::Arrive(root, 1, 0, ROOT, None)];
        // Unchanged blocks lead into changed ones through their proven exits.
        for (ui, v) in views.iter().enumerate() {
            if changed[ui] {
                continue;
            }
            let s = &self.blocks[&v.start];
            for (ci, c) in views.iter().enumerate() {
                if !changed[ci] {
                    continue;
                }
                let lo = s.exits.partition_point(|e| e.0 < c.start);
                let hi = s.exits.partition_point(|e| e.0 < c.node_end);
                for &(a, k, d) in &s.exits[lo..hi] {
                    work.push(Work::Arrive(a, k, d, v.start, None));
                }
            }
        }
        let mut claimed = std::collections::HashSet::new();
        let source_changed = |src: u32| {
            src != ROOT
                && match o.blocks.binary_search_by_key(&src, |b| b.start) {
                    Ok(i) => changed[i],
                    Err(_) => true,
                }
        };
        while let Some(w) = work.pop() {
            match w {
                Work::Desc(addr, depth, bi) => {
                    let q = addr as usize / 2;
                    if self.seen[q / 64] >> (q % 64) & 1 != 0 {
                        return Err(err::<()>(addr, "descriptor reached twice")
                            .unwrap_err()
                            .into());
                    }
                    self.seen[q / 64] |= 1 << (q % 64);
                    let Some((t, k)) = check_descriptor(o, &views[bi], addr, depth)? else {
                        continue;
                    };
                    let tb = check_group(views, t, k, align)?;
                    if tb == bi {
                        check_dxt_group(o, &views[tb], t, k)?;
                        for i in (0..k).rev() {
                            work.push(Work::Desc(t + 2 * i, depth + 1, bi));
                        }
                    } else {
                        exits[bi].push((t, k, depth + 1));
                        work.push(Work::Arrive(t, k, depth + 1, views[bi].start, Some(bi)));
                    }
                }
                Work::Arrive(addr, k, depth, src, from) => {
                    let tb = check_group(views, addr, k, align)?;
                    if changed[tb] {
                        check_dxt_group(o, &views[tb], addr, k)?;
                        entries[tb].push((addr, k, depth, src));
                        for i in (0..k).rev() {
                            work.push(Work::Desc(addr + 2 * i, depth, tb));
                        }
                    } else {
                        // Into an unchanged block (from the root or a changed block: the exits
                        // between unchanged blocks are proven): one of its proven entries whose
                        // source changed, once.
                        debug_assert!(from.is_some() || src == ROOT);
                        let s = &self.blocks[&views[tb].start];
                        let Ok(i) = s.entries.binary_search_by_key(&addr, |e| e.0) else {
                            return Err(Stop::Whole);
                        };
                        let e = s.entries[i];
                        let free = e.3 == src || source_changed(e.3);
                        if (e.1, e.2) != (k, depth) || !free || !claimed.insert(addr) {
                            return Err(Stop::Whole);
                        }
                        entries[tb].push((addr, k, depth, src));
                        // Its exits into changed blocks are on the work list already.
                    }
                }
            }
        }
        Ok((entries, exits))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::octree::block::layout;
    use crate::octree::transform::Transform;
    use crate::shapes::{generate, ShapeOptions, Sphere};

    /// The incremental validator gives the verdict of `validate` on every attribute kind of
    /// format version 2 (DXT line tables, uniform colour attachments, raw slot tables), on the
    /// octree and on copies with one word changed.
    #[test]
    fn validator_agrees_with_validate_on_every_attribute_kind() {
        for (attributes, uniform) in [
            (AttributeKind::None, false),
            (AttributeKind::Dxt, false),
            (AttributeKind::Raw, false),
            (AttributeKind::Dxt, true),
            (AttributeKind::Raw, true),
        ] {
            let mut tree = generate(
                &Sphere {
                    center: glam::DVec3::splat(0.5),
                    radius: 0.4,
                },
                ShapeOptions {
                    levels: 7,
                    attributes,
                    contours: true,
                    stop_level: Some(7),
                },
            );
            if uniform {
                tree.make_uniform([10, 20, 30, 255]);
            }
            let o = layout(&tree, Transform::default()).unwrap();
            validate(&o).unwrap();
            let mut v = Validator::default();
            v.check_all(&o).unwrap();
            let (mut refused, step) = (0, o.words.len() / 300 + 1);
            for i in (0..o.words.len()).step_by(step) {
                for x in [0u32, 0xffff_ffff, o.words[i] ^ 0x0101] {
                    let mut bad = o.clone();
                    bad.words[i] = x;
                    let want = validate(&bad).is_ok();
                    let mut w = Validator::default();
                    w.check_all(&o).unwrap();
                    let page = (i / PAGE_DWORDS) as u32;
                    assert_eq!(
                        w.update(&bad, &[page]).is_ok(),
                        want,
                        "{attributes:?} uniform {uniform}: word {i} = {x:#x}"
                    );
                    assert_eq!(Validator::default().check_all(&bad).is_ok(), want);
                    refused += !want as usize;
                }
            }
            assert!(refused > 0);
        }
    }
}
