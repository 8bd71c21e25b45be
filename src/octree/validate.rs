//! `validate`: proof that an [`Octree`] is safe to traverse, required before any ray caster
//! (and before any upload to a GPU). After it passes, every pointer a traversal can follow,
//! every page header, block info, attachment table entry, contour and attribute index lies in
//! range, every child group lies inside one page of its block's node area, near pointers only
//! go forward (far pointers may lead back: a streamed octree's blocks lie in any order), and each
//! descriptor is reachable once (so there are no cycles), within the declared depth.

use super::block::{
    node_align, Octree, BLOCK_INFO_DWORDS, DXT_LINE_DWORDS, DXT_SLOT_GROUP, DXT_SLOT_NONE,
};
use super::descriptor::ChildDescriptor;
use super::tree::AttributeKind;
use super::{attach, MAX_LEVELS, PAGE_DWORDS};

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

struct BlockView {
    start: u32,
    node_end: u32,
    contours: Option<(u32, u32)>,
    attrs: Option<(u32, u32)>,
}

/// Check everything a traversal or an attribute lookup can touch.
pub fn validate(o: &Octree) -> Result<(), ValidationError> {
    if o.levels == 0 || o.levels > MAX_LEVELS {
        return err(0u32, format!("levels {} outside 1..=23", o.levels));
    }
    let len = o.words.len() as u64;
    if len > u32::MAX as u64 {
        return err(0u32, "more than 2^32 words");
    }
    let align = node_align(o.attributes) as u32;
    if o.uniform_color.is_some() && o.attributes == AttributeKind::None {
        return err(0u32, "a uniform colour on an octree without attributes");
    }
    let uniform = o.uniform_color.is_some();
    // Dwords per DXT unit (a block, or its normal half in an octree of one colour) and per raw
    // value (colour and normal, or the normal alone).
    let (dxt_size, raw_size) = if uniform { (4u64, 1u64) } else { (6, 2) };
    let (dxt_kind, raw_kind) = if uniform {
        (attach::NORMAL_DXT, attach::NORMAL_RAW)
    } else {
        (attach::COLOR_NORMAL_DXT, attach::COLOR_NORMAL_RAW)
    };
    let mut views = Vec::with_capacity(o.blocks.len());
    let mut prev_end = 0u64;
    for (bi, b) in o.blocks.iter().enumerate() {
        let (start, end, node_end) = (
            b.start as u64,
            b.start as u64 + b.len as u64,
            b.node_end as u64,
        );
        if start % PAGE_DWORDS as u64 != 0
            || start < prev_end
            || end > len
            || node_end > end
            || node_end < start + align as u64
        {
            return err(
                start,
                format!(
                    "block {bi}: bad range {start}+{} (node area to {node_end})",
                    b.len
                ),
            );
        }
        prev_end = end;
        let info = node_end;
        if info + BLOCK_INFO_DWORDS as u64 > end {
            return err(info, format!("block {bi}: BlockInfo outside the block"));
        }
        let w = |i: u64| o.words[i as usize];
        if w(info + 2) as u64 != info - start {
            return err(
                info + 2,
                format!(
                    "block {bi}: BlockInfo offset {} does not lead to the block start",
                    w(info + 2)
                ),
            );
        }
        let nat = w(info + 3) as u64;
        if nat > 8 || info + 4 + 2 * nat > end {
            return err(
                info + 3,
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
                    let table = 2 * (node_end - start).div_ceil(DXT_LINE_DWORDS as u64);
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
        views.push(view);
    }
    let Some(root) = o.root else { return Ok(()) };
    let find = |addr: u32| -> Option<&BlockView> {
        let i = views.partition_point(|v| v.start <= addr);
        (i > 0).then(|| &views[i - 1]).filter(|v| addr < v.node_end)
    };
    // A group of `k` descriptors at `addr` must sit in one page of one node area, aligned, clear
    // of the page header.
    let check_group = |addr: u32, k: u32| -> Result<&BlockView, ValidationError> {
        let v = find(addr).ok_or_else(|| ValidationError {
            addr: addr as u64,
            what: "descriptor outside every node area".into(),
        })?;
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
        Ok(v)
    };
    let mut seen = vec![0u64; (len as usize / 2).div_ceil(64)];
    check_group(root, 1)?;
    let mut stack = vec![(root, 0u32)];
    while let Some((addr, depth)) = stack.pop() {
        let q = addr as usize / 2;
        if seen[q / 64] >> (q % 64) & 1 != 0 {
            return err(addr, "descriptor reached twice");
        }
        seen[q / 64] |= 1 << (q % 64);
        let v = find(addr).expect("checked by check_group");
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
            let rel = (addr - v.start) as u64;
            match o.attributes {
                AttributeKind::Dxt => {
                    // The lookup of Octree::dxt_texel, without wrapping.
                    let line = rel / DXT_LINE_DWORDS as u64;
                    let slot = (rel % DXT_LINE_DWORDS as u64) / 2;
                    let e = lo as usize + 2 * line as usize;
                    let (mut t, codes) = (o.words[e] as u64, o.words[e + 1]);
                    if codes >> (2 * slot) & 3 == DXT_SLOT_NONE {
                        return err(addr, "DXT line table does not mark this descriptor");
                    }
                    for s in 0..=slot {
                        let code = codes >> (2 * s) & 3;
                        if code == DXT_SLOT_GROUP {
                            t = t.next_multiple_of(16);
                        }
                        if s < slot && code != DXT_SLOT_NONE {
                            let w = o.words[(addr as u64 - 2 * (slot - s)) as usize];
                            t += (w >> 8 & 0xff).count_ones() as u64;
                        }
                    }
                    let table =
                        2 * ((v.node_end - v.start) as u64).div_ceil(DXT_LINE_DWORDS as u64);
                    let blocks = (hi as u64 - lo as u64 - table) / dxt_size;
                    if t + valid.count_ones() as u64 > (16 * blocks).min(u32::MAX as u64) {
                        return err(addr, "DXT texels out of their pool");
                    }
                }
                _ => {
                    let slots = (v.node_end - v.start) as u64 / 2;
                    let off = o.words[lo as usize + rel as usize / 2] as u64;
                    if lo as u64 + slots + raw_size * (off + valid.count_ones() as u64) > hi as u64
                    {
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
            continue;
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
        check_group(target as u32, k)?;
        for i in (0..k).rev() {
            stack.push((target as u32 + 2 * i, depth + 1));
        }
    }
    Ok(())
}
