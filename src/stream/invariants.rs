//! The full consistency check of a [`Streamer`]: the arena, the trunk, the blocks and the
//! bookkeeping (tests and `--validate` run it).

use crate::octree::{descriptor, PAGE_DWORDS};

use super::relayout::NONE;
use super::{rec_bytes, trunk, Kind, Streamer, FREE};

impl Streamer {
    /// Check the bookkeeping against the arena (tests call it after every update): the loaded
    /// slices form a tree; every non-trunk block stands for exactly one unloaded slice whose
    /// parent is loaded (that slice's record naming it) or is the final block of a loaded slice;
    /// every trunk descriptor that a block lists leads into it, and every trunk descriptor with
    /// children leads into a trunk slot in use or into a block that lists it; pages
    /// are owned by exactly the blocks; the trunk's free group slots are zero and counted; the
    /// byte count (arena pages, directory, bookkeeping) is right and within the budget; no
    /// update's feedback rounds ran into the safety net ([`super::MAX_FEEDBACK_ROUNDS`]).
    pub fn check_invariants(&self) -> Result<(), String> {
        let mut children = vec![0u32; self.shared.slices.len()];
        let loaded = |i: u32| self.resident.get(i as usize).is_some_and(|x| x.is_some());
        let mut book = 0u64;
        for (i, r) in self.resident.iter().enumerate() {
            let Some(r) = r else { continue };
            let p = self.shared.slices[i].parent;
            if i > 0 {
                if !loaded(p) {
                    return Err(format!("slice {i} resident without its parent {p}"));
                }
                children[p as usize] += 1;
            }
            book += 4 * r.trunk.len() as u64;
            if r.final_block != NONE
                && self.recs[r.final_block as usize].as_ref().map(|b| b.kind)
                    != Some(Kind::Final(i as u32))
            {
                return Err(format!("slice {i}: final block record wrong"));
            }
        }
        for (i, r) in self.resident.iter().enumerate() {
            if let Some(r) = r {
                if r.children_loaded != children[i] {
                    return Err(format!(
                        "slice {i}: child count {} != {}",
                        r.children_loaded, children[i]
                    ));
                }
            }
        }
        for i in 0..self.shared.slices.len() as u32 {
            let frontier = !loaded(i) && i > 0 && loaded(self.shared.slices[i as usize].parent);
            let f = self.frontier[i as usize];
            if f != NONE
                && (!frontier
                    || self.recs[f as usize].as_ref().map(|b| b.kind) != Some(Kind::Slice(i)))
            {
                return Err(format!("slice {i}: block record {f} does not stand for it"));
            }
            if i > 0 && (loaded(i) || frontier) != (self.cube_desc[i as usize] != NONE) {
                return Err(format!(
                    "slice {i}: cube descriptor known when it should not be, or not known"
                ));
            }
        }
        let mut owned = vec![FREE; self.page_owner.len()];
        let mut ranges = Vec::new();
        for (id, b) in self.recs.iter().enumerate() {
            let Some(b) = b else { continue };
            book += rec_bytes(b.roots.len());
            match b.kind {
                Kind::Trunk => {
                    if !self.trunk_blocks.contains(&(id as u32)) {
                        return Err(format!("trunk block {id} not listed"));
                    }
                }
                Kind::Slice(s) => {
                    if self.frontier[s as usize] != id as u32 {
                        return Err(format!(
                            "block {id} stands for slice {s}, which does not name it"
                        ));
                    }
                }
                Kind::Final(s) => {
                    if self.resident[s as usize]
                        .as_ref()
                        .is_none_or(|r| r.final_block != id as u32)
                    {
                        return Err(format!(
                            "block {id} is final for slice {s}, which does not name it"
                        ));
                    }
                }
            }
            for pg in b.page..b.page + b.pages {
                if owned[pg as usize] != FREE {
                    return Err(format!("page {pg} owned twice"));
                }
                owned[pg as usize] = id as u32;
            }
            let start = b.page * PAGE_DWORDS as u32;
            let end = start + b.pages * PAGE_DWORDS as u32;
            ranges.push(start);
            if b.kind != Kind::Trunk && b.roots.is_empty() {
                return Err(format!("block {id}: nothing leads into it"));
            }
            for &d in &b.roots {
                let in_trunk = self.trunk_blocks.iter().any(|&t| {
                    let t = self.recs[t as usize].as_ref().expect("trunk");
                    let s = t.page * PAGE_DWORDS as u32;
                    d >= s && d < s + trunk::TRUNK_NODE_DWORDS as u32
                });
                let w = self.octree.words[d as usize];
                let target = self.octree.child_group(d);
                if !in_trunk || !descriptor::is_far(w) || target < start || target >= end {
                    return Err(format!(
                        "block {id}: the trunk descriptor at {d} does not lead into it"
                    ));
                }
            }
        }
        if owned != self.page_owner {
            return Err("page owners differ from the blocks".into());
        }
        // The converse: every trunk descriptor with children leads into a trunk slot in use
        // or into an ordinary block that lists it (so a move patches every pointer into it).
        let word_owner = |a: u32| owned.get(a as usize / PAGE_DWORDS).copied().unwrap_or(FREE);
        let slots_in_use: std::collections::HashSet<u32> = self
            .resident
            .iter()
            .flatten()
            .flat_map(|r| r.trunk.iter().copied())
            .collect();
        let used_slot = |a: u32| slots_in_use.contains(&a);
        let mut leading = 0usize;
        for r in self.resident.iter().flatten() {
            for &g in &r.trunk {
                for rank in 0..8u32 {
                    let d = g + 2 * rank;
                    if self.octree.descriptor(d).nonleaf_mask() == 0 {
                        continue;
                    }
                    let target = self.octree.child_group(d);
                    let owner = word_owner(target);
                    let rec = self.recs.get(owner as usize).and_then(|b| b.as_ref());
                    match rec {
                        None => {
                            return Err(format!(
                                "the trunk descriptor at {d} leads to {target}, in no block"
                            ))
                        }
                        Some(b) if b.kind == Kind::Trunk => {
                            if !used_slot(target) {
                                return Err(format!(
                                    "the trunk descriptor at {d} leads to {target}, not a trunk slot in use"
                                ));
                            }
                        }
                        Some(b) => {
                            leading += 1;
                            if !b.roots.contains(&d) {
                                return Err(format!(
                                    "block {owner}: the trunk descriptor at {d} leads into it but is not listed"
                                ));
                            }
                        }
                    }
                }
            }
        }
        let listed_roots: usize = self.recs.iter().flatten().map(|b| b.roots.len()).sum();
        if listed_roots != leading {
            return Err(format!(
                "{listed_roots} trunk descriptors listed by the blocks, {leading} lead into them"
            ));
        }
        let listed: Vec<u32> = self.octree.blocks.iter().map(|b| b.start).collect();
        ranges.sort_unstable();
        if listed != ranges {
            return Err("the octree's block list differs from the blocks".into());
        }
        let free = owned.iter().filter(|&&o| o == FREE).count() as u32;
        if free != self.free_pages || owned[..self.first_free as usize].contains(&FREE) {
            return Err(format!(
                "free page count {} (counted {free}) or first free page {} wrong",
                self.free_pages, self.first_free
            ));
        }
        // The trunk: free slots zero, in its blocks, counted.
        book += 4 * self.trunk_free.len() as u64;
        if !self.trunk_free.windows(2).all(|w| w[0] < w[1]) {
            return Err("trunk free list not ascending".into());
        }
        let used: usize = self.resident.iter().flatten().map(|r| r.trunk.len()).sum();
        if used + self.trunk_free.len() != self.trunk_blocks.len() * trunk::TRUNK_SLOTS as usize {
            return Err(format!(
                "trunk: {used} slots used + {} free != {} slots",
                self.trunk_free.len(),
                self.trunk_blocks.len() * trunk::TRUNK_SLOTS as usize
            ));
        }
        for &g in &self.trunk_free {
            if self.octree.words[g as usize..(g + trunk::TRUNK_SLOT_DWORDS) as usize]
                .iter()
                .any(|&w| w != 0)
            {
                return Err(format!("free trunk slot {g} not zero"));
            }
        }
        if book != self.book_bytes {
            return Err(format!(
                "bookkeeping bytes {} != {book} counted",
                self.book_bytes
            ));
        }
        if self.resident_bytes() > self.opts.budget_bytes {
            return Err(format!(
                "resident {} bytes over the budget of {}",
                self.resident_bytes(),
                self.opts.budget_bytes
            ));
        }
        if self.capped_updates > 0 {
            return Err(format!(
                "{} updates ended at the feedback-round safety net ({} rounds), not by themselves",
                self.capped_updates,
                super::MAX_FEEDBACK_ROUNDS
            ));
        }
        Ok(())
    }
}
