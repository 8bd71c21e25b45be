//! Loading and unloading: best-first placement of merged slices, evicting lower-scoring
//! leaf slices for them, and what a failed slice leaves.
//!
//! Slice payloads are read with positional reads, checked and merged with their blocks into new
//! blocks by reader threads (`reader`): a job carries a copy of the slice's block, so the
//! updating thread goes on placing earlier results while the readers work. The updating thread
//! keeps the best candidates that fit the free room submitted (the one to place next first in
//! the queue, and merged by the updating thread itself if no reader has taken it yet), then
//! places them one by one in score order. What is submitted depends only on the state, and a
//! merge only on the file (a slice's block holds exactly the levels of its ancestors in its
//! cube; where the trunk slots lie is decided when it is placed), so the result is the same
//! for any thread count and timing, and merged slices not placed yet are kept for the next
//! update (at most `2 × io_threads`, with those still being read). A slice that fails its
//! checksum or decoding is reported once and never retried; its region stays at the coarser
//! level.

use std::time::Instant;

use crate::octree::{descriptor, PAGE_BYTES, PAGE_DWORDS};

use super::arena::pages_of;
use super::relayout::NONE;
use super::scores::Leaves;
use super::KEEP_BYTES;
use super::{
    far_offset, reader, rec_bytes, relayout, thread_cpu_seconds, trunk, writer, BlockRec, Kind,
    Prepared, Resident, Streamer, UpdateStats,
};

pub(super) enum Outcome {
    /// No candidate left (those held out of the update skipped).
    Done,
    /// The update's time budget ran out.
    Time,
}

/// Slices that may not load again in this update: those skipped for lack of room (they cannot
/// fit even evicting everything that may be evicted for them, or what may be evicted ran out)
/// and those evicted to make room. Kept across the update's feedback rounds, so that each slice
/// loads at most once and is evicted at most once per update: the rounds cannot trade one
/// needed slice for another and back, and end by themselves. The streamer keeps them for the
/// next updates of the same views (until the views or the budget change), which so change
/// nothing.
pub(super) type Held = std::collections::HashSet<u32>;

/// Slices being read and merged by the readers.
#[derive(Default)]
pub(super) struct Pending {
    /// Submitted and still wanted (dropped from the read-ahead: no longer listed).
    wanted: std::collections::HashSet<u32>,
    /// Merges submitted and not received.
    in_flight: usize,
}

/// Slices read and merged ahead, by slice id.
pub(super) type Ahead = std::collections::HashMap<u32, Result<Prepared, String>>;

/// Reusable buffers of unloading (on the updating thread).
#[derive(Default)]
pub(super) struct UnloadBuf {
    groups: Vec<relayout::Group>,
    members: Vec<u32>,
    scratch: writer::Scratch,
    block: writer::NewBlock,
}

impl UnloadBuf {
    pub(super) fn bytes(&self) -> u64 {
        (std::mem::size_of::<relayout::Group>() * self.groups.capacity()
            + 4 * self.members.capacity()) as u64
            + self.scratch.bytes()
            + self.block.bytes()
    }

    /// Cut the buffers to [`KEEP_BYTES`] each (they grow with the largest block unloaded).
    fn trim(&mut self) {
        self.groups.clear();
        super::trim_vec(&mut self.groups, KEEP_BYTES);
        self.members.clear();
        super::trim_vec(&mut self.members, KEEP_BYTES);
        self.block.words.clear();
        super::trim_vec(&mut self.block.words, KEEP_BYTES);
        self.block.roots.clear();
        super::trim_vec(&mut self.block.roots, KEEP_BYTES);
        self.scratch.trim(KEEP_BYTES);
    }
}

impl Streamer {
    /// Place candidates (unloaded, not failed, parent resident, score ≥ `min`, not `held`)
    /// best first, evicting lower-scoring leaf slices when the budget is full. The candidates
    /// skipped for lack of room and the slices evicted join `held`.
    pub(super) fn load_best(
        &mut self,
        st: &mut UpdateStats,
        cache: &mut Ahead,
        start: Instant,
        min: f32,
        held: &mut Held,
    ) -> Outcome {
        use std::cmp::Reverse;
        use std::collections::BinaryHeap;
        // Best first: always place the best candidate next; the reader threads read and merge
        // the next few candidates meanwhile. What is read ahead depends on the state only
        // (a slice submitted counts as at hand), and a merge on the file only, so the
        // placements, and so the result, do not depend on the thread count or on timing.
        // Both heaps are lazy: entries are checked when popped.
        let key = |s: f32| s.to_bits() as i32 ^ ((s.to_bits() as i32 >> 31) as u32 >> 1) as i32;
        let ahead = 2 * self.opts.io_threads.max(1);
        let mut frontier: BinaryHeap<(i32, Reverse<u32>)> = BinaryHeap::new();
        let mut leaves: Leaves = BinaryHeap::new();
        for (i, r) in self.resident.iter().enumerate() {
            let Some(r) = r else { continue };
            let si = &self.shared.slices[i];
            for c in si.first_child..si.first_child + si.child_count {
                if self.is_candidate(c, min) {
                    frontier.push((key(self.scores[c as usize]), Reverse(c)));
                }
            }
            if i > 0 && r.children_loaded == 0 {
                leaves.push(Reverse((key(self.scores[i]), Reverse(i as u32))));
            }
        }
        let mut pending = std::mem::take(&mut self.pending);
        let deadline = self
            .opts
            .update_seconds
            .map(|t| start + std::time::Duration::from_secs_f64(t));
        let outcome = loop {
            if let Some(limit) = self.opts.update_seconds {
                if start.elapsed().as_secs_f64() > limit {
                    break Outcome::Time;
                }
            }
            // The best few valid candidates, in order.
            let mut best = Vec::new();
            while best.len() < ahead {
                let Some((_, Reverse(c))) = frontier.pop() else {
                    break;
                };
                if self.is_candidate(c, min) && !best.contains(&c) && !held.contains(&c) {
                    best.push(c);
                }
            }
            let Some(&id) = best.first() else {
                break Outcome::Done;
            };
            for &c in &best[1..] {
                frontier.push((key(self.scores[c as usize]), Reverse(c)));
            }
            let at_hand = |c: &u32| cache.contains_key(c) || pending.wanted.contains(c);
            let room = self.opts.budget_bytes.saturating_sub(self.resident_bytes());
            if self.least_bytes(id) > room {
                // A slice that cannot fit, and has nothing to evict for it or needs more than
                // evicting could ever free, is not read (or placed: whether it was read ahead
                // changes nothing): its block takes at least its payload less the split bits.
                let (parent, score) = (
                    self.shared.slices[id as usize].parent,
                    self.scores[id as usize],
                );
                let hopeless = self.least_bytes(id) > room + self.evictable_bytes(parent, score);
                let v = if hopeless {
                    None
                } else {
                    self.victim(&mut leaves, parent, score)
                };
                let Some(v) = v else {
                    // Candidates that cannot be placed in this update: they cannot fit even
                    // evicting everything that may be evicted for them (so nothing is evicted
                    // for them), or what may be evicted is gone. They no longer block the
                    // candidates below them.
                    held.insert(id);
                    continue;
                };
                leaves.push(Reverse((key(self.scores[v as usize]), Reverse(v))));
            }
            // Read ahead only what fits the free room (beyond it every placement evicts, and
            // what lies further down the list would rarely be placed); the best always.
            let mut want = Vec::new();
            let mut sum = 0;
            for (i, c) in best.iter().enumerate() {
                if !at_hand(c) {
                    sum += self.least_bytes(*c);
                    if i > 0 && sum > room {
                        break;
                    }
                    want.push(*c);
                }
            }
            // Room for them: drop the lowest-scoring of what is no longer among the best,
            // only as many as needed.
            let excess = (cache.len() + pending.wanted.len() + want.len()).saturating_sub(ahead);
            if excess > 0 {
                let mut stale: Vec<(i32, u32)> = cache
                    .keys()
                    .chain(&pending.wanted)
                    .filter(|c| !best.contains(c))
                    .map(|&c| (key(self.scores[c as usize]), c))
                    .collect();
                stale.sort_unstable();
                for &(_, c) in &stale[..excess] {
                    if cache.remove(&c).is_none() {
                        pending.wanted.remove(&c);
                    }
                }
            }
            let t0 = Instant::now();
            for c in want {
                let job = self.job(c);
                self.readers.submit(job, c == id);
                pending.wanted.insert(c);
                pending.in_flight += 1;
            }
            let mut late = false;
            while !cache.contains_key(&id) {
                if !self.receive(&mut pending, cache, st, id, deadline) {
                    late = true;
                    break;
                }
            }
            st.io_seconds += t0.elapsed().as_secs_f64();
            if late {
                // (The read goes on; its result is taken by a later update.)
                break Outcome::Time;
            }
            let mut prep = cache.remove(&id).expect("prepared");
            let bytes = self.shared.slices[id as usize].len as u64;
            let parent = self.shared.slices[id as usize].parent;
            let score = self.scores[id as usize];
            let t_place = Instant::now();
            let cpu_place = thread_cpu_seconds();
            // Victims whose eviction was refused (they go back into the heap afterwards), and
            // whether the slice was found able to fit at all.
            let mut refused = Vec::new();
            let mut feasible = false;
            let outcome = loop {
                let placed = match &mut prep {
                    Ok(p) => Ok(self.commit(id, p)),
                    Err(e) => Err(e.clone()),
                };
                match placed {
                    Ok(true) => {
                        st.slices_loaded += 1;
                        st.loaded_bytes += bytes;
                        let si = self.shared.slices[id as usize];
                        for c in si.first_child..si.first_child + si.child_count {
                            if self.is_candidate(c, min) {
                                frontier.push((key(self.scores[c as usize]), Reverse(c)));
                            }
                        }
                        leaves.push(Reverse((key(score), Reverse(id))));
                        break None;
                    }
                    Ok(false) => {
                        // No room: evict the lowest-scoring leaf slice below this score
                        // (never the new slice's parent), unless even evicting all that may
                        // be evicted for it would not make room; else skip it.
                        if !feasible {
                            let after = match &prep {
                                Ok(p) => self.commit_cost(id, p).0,
                                Err(_) => 0,
                            };
                            let free = self.evictable_bytes(parent, score);
                            feasible = after.saturating_sub(free) <= self.opts.budget_bytes;
                        }
                        let victim = if feasible {
                            self.victim(&mut leaves, parent, score)
                        } else {
                            None
                        };
                        let Some(v) = victim else {
                            // Not placed: keep it for a later update.
                            if let Ok(p) = std::mem::replace(&mut prep, Err(String::new())) {
                                cache.insert(id, Ok(p));
                            }
                            held.insert(id);
                            break None;
                        };
                        if !self.evict(v) {
                            // Refused (its re-laid block would not fit): try the next one; it
                            // stays a leaf to evict for later candidates.
                            refused.push(Reverse((key(self.scores[v as usize]), Reverse(v))));
                            continue;
                        }
                        st.slices_evicted += 1;
                        // (Not a candidate again in this update.)
                        held.insert(v);
                        let vp = self.shared.slices[v as usize].parent;
                        if vp != 0
                            && self.resident[vp as usize]
                                .as_ref()
                                .is_some_and(|r| r.children_loaded == 0)
                        {
                            leaves.push(Reverse((key(self.scores[vp as usize]), Reverse(vp))));
                        }
                    }
                    Err(e) => {
                        self.fail(id, e);
                        break None;
                    }
                }
            };
            leaves.extend(refused);
            st.place_seconds += t_place.elapsed().as_secs_f64();
            st.load_cpu_seconds += thread_cpu_seconds() - cpu_place;
            st.blocks_moved += std::mem::take(&mut self.moved);
            if let Some(o) = outcome {
                break o;
            }
        };
        // What is still being read is kept for the next update: waited for, or with a time
        // budget, taken when it is done (the reads go on meanwhile).
        let t0 = Instant::now();
        while pending.in_flight > 0 {
            let now = deadline.map(|_| Instant::now());
            if !self.receive(&mut pending, cache, st, NONE, now) {
                break;
            }
        }
        st.io_seconds += t0.elapsed().as_secs_f64();
        self.pending = pending;
        outcome
    }

    /// Wait for the next merge of the readers (this thread merges slice `next` meanwhile if
    /// no reader has taken it) and keep it, unless it is no longer wanted.
    /// With a `deadline`, waits only until then: `false` when nothing came.
    pub(super) fn receive(
        &mut self,
        pending: &mut Pending,
        cache: &mut Ahead,
        st: &mut UpdateStats,
        next: u32,
        deadline: Option<Instant>,
    ) -> bool {
        let Some(d) = self.readers.recv(next, deadline) else {
            assert!(deadline.is_some(), "a reader for every slice submitted");
            return false;
        };
        pending.in_flight -= 1;
        st.io_bytes += d.read;
        st.load_cpu_seconds += d.cpu;
        if pending.wanted.remove(&d.id) {
            cache.insert(d.id, d.result);
        }
        true
    }

    /// Evict every slice but the root (the arena returns to its first state).
    pub fn evict_all(&mut self) -> u64 {
        self.held.clear();
        let mut n = 0;
        loop {
            let leaves: Vec<u32> = (1..self.shared.slices.len() as u32)
                .filter(|&i| {
                    self.resident[i as usize]
                        .as_ref()
                        .is_some_and(|r| r.children_loaded == 0)
                })
                .collect();
            if leaves.is_empty() {
                return n;
            }
            let before = n;
            for i in leaves.into_iter().rev() {
                n += self.evict(i) as u64;
            }
            if n == before {
                return n;
            }
        }
    }

    pub(super) fn fail(&mut self, id: u32, why: String) {
        let si = &self.shared.slices[id as usize];
        let msg = format!(
            "{}: slice {id} (level {}, payload at byte {}) not loaded: {why}; its region stays at level {}",
            self.path.display(),
            si.node_level,
            si.offset,
            si.node_level
        );
        self.warnings.push(msg.clone());
        self.failed[id as usize] = Some(msg);
    }

    /// The job of loading slice `id` (unloaded, its parent loaded): a copy of its block and
    /// its cube voxel's masks.
    pub(super) fn job(&self, id: u32) -> reader::Job {
        let block = self
            .recs
            .get(self.frontier[id as usize] as usize)
            .and_then(|b| b.as_ref())
            .map(|b| {
                let base = b.page as usize * PAGE_DWORDS;
                base..base + b.pages as usize * PAGE_DWORDS
            });
        let mut words = self.shared.buffer(block.as_ref().map_or(0, |b| b.len()));
        let r = self.cube_desc[id as usize];
        let root = (id != 0 && r != NONE).then(|| {
            let d = self.octree.descriptor(r);
            let child = match &block {
                Some(b) => {
                    words.extend_from_slice(&self.octree.words[b.clone()]);
                    self.octree.child_group(r).wrapping_sub(b.start as u32)
                }
                None => NONE,
            };
            (d.valid_mask(), d.nonleaf_mask(), child)
        });
        reader::Job {
            id,
            root,
            block: self.shared.octree(words),
        }
    }

    /// Read slice `id` and merge it with its block into new blocks (not placed yet: see
    /// [`Self::commit`]), on this thread. Returns the bytes read too.
    pub(super) fn prepare(&self, id: u32) -> (u64, Result<Prepared, String>) {
        let d = self.shared.run(self.job(id));
        (d.read, d.result)
    }

    /// Write a block's words at `base` and clear the rest of its `pages` pages.
    pub(super) fn put_words(&mut self, base: usize, pages: u32, words: &[u32]) {
        let w = &mut self.octree.words[base..base + pages as usize * PAGE_DWORDS];
        w[..words.len()].copy_from_slice(words);
        w[words.len()..].fill(0);
    }

    /// Point the trunk descriptor at `desc` (non-leaf mask set) to the group at `target`.
    pub(super) fn link(&mut self, desc: u32, target: u32) {
        let w = &mut self.octree.words;
        let d = desc as usize;
        w[d] = descriptor::with_child_ptr(w[d], trunk::TRUNK_FAR / 2, true);
        let slot = trunk::trunk_slot(desc) as usize;
        w[slot] = far_offset(target, desc);
        self.dirty[d / PAGE_DWORDS] = true;
        self.dirty[slot / PAGE_DWORDS] = true;
    }

    /// Set the non-leaf mask of the trunk descriptor at `desc`; without non-leaf children its
    /// pointer and slot are cleared.
    pub(super) fn set_nonleaf(&mut self, desc: u32, nonleaf: u8) {
        let w = &mut self.octree.words;
        let d = desc as usize;
        w[d] = (w[d] & !0xff) | nonleaf as u32;
        if nonleaf == 0 {
            w[d] &= 0xff00;
            w[trunk::trunk_slot(desc) as usize] = 0;
        }
        self.dirty[d / PAGE_DWORDS] = true;
    }

    /// Place a prepared load: `false` when it does not fit the budget or the arena (then
    /// nothing changed). Frees the slice's block, writes the new trunk groups, places the new
    /// blocks and links them from the trunk.
    /// What placing `prep` (slice `id`) would make of the resident bytes, and the arena
    /// pages it would take beyond those it frees (negative: it frees more).
    pub(super) fn commit_cost(&self, id: u32, prep: &Prepared) -> (u64, i64) {
        let old = if id == 0 {
            NONE
        } else {
            self.frontier[id as usize]
        };
        let (old_pages, old_book) = match self.recs.get(old as usize).and_then(|r| r.as_ref()) {
            Some(b) => (b.pages, rec_bytes(b.roots.len())),
            None => (0, 0),
        };
        let new_pages: u32 = prep
            .blocks
            .iter()
            .map(|(_, b)| pages_of(b.words.len()))
            .sum();
        let need = prep.trunk.len() as u32;
        let new_tblocks = need
            .saturating_sub(self.trunk_free.len() as u32)
            .div_ceil(trunk::TRUNK_SLOTS);
        let tpages = new_tblocks * self.trunk_layout.pages();
        let new_book: u64 = prep
            .blocks
            .iter()
            .map(|(_, b)| rec_bytes(b.roots.len()))
            .sum::<u64>()
            + new_tblocks as u64 * (rec_bytes(0) + 4 * trunk::TRUNK_SLOTS as u64);
        let used_pages = self.page_owner.len() as u64 - self.free_pages as u64;
        let after = self.fixed_bytes
            + (used_pages + new_pages as u64 + tpages as u64 - old_pages as u64)
                * PAGE_BYTES as u64
            + self.book_bytes
            + new_book
            - old_book;
        (after, new_pages as i64 + tpages as i64 - old_pages as i64)
    }

    pub(super) fn commit(&mut self, id: u32, prep: &mut Prepared) -> bool {
        let si = self.shared.slices[id as usize];
        let old = if id == 0 {
            NONE
        } else {
            self.frontier[id as usize]
        };
        let (after, pages) = self.commit_cost(id, prep);
        if after > self.opts.budget_bytes || pages > self.free_pages as i64 {
            return false;
        }
        let new_tblocks = (prep.trunk.len() as u32)
            .saturating_sub(self.trunk_free.len() as u32)
            .div_ceil(trunk::TRUNK_SLOTS);
        // Everything fits (compaction opens any run the free pages allow).
        let root = if id == 0 {
            NONE
        } else {
            self.cube_desc[id as usize]
        };
        if old != NONE {
            self.free_block(old);
        }
        for _ in 0..new_tblocks {
            // (The free pages were counted: after a compaction they lie below the trunk.)
            assert!(self.add_trunk_block(), "room for a trunk block");
        }
        if root != NONE {
            self.set_nonleaf(root, prep.root_nonleaf);
        }
        let mut addr = Vec::with_capacity(prep.trunk.len());
        let trunk = std::mem::take(&mut prep.trunk);
        for g in &trunk {
            let a = self.put_trunk_group(g, &prep.trunk_words);
            addr.push(a);
            if g.parent == NONE {
                if id == 0 {
                    self.octree.root = Some(a);
                } else {
                    self.link(root, a);
                }
            } else {
                self.link(trunk::trunk_desc(addr[g.parent as usize], g.rank), a);
            }
        }
        prep.trunk = trunk;
        let mut final_block = NONE;
        for kid in si.first_child..si.first_child + si.child_count {
            self.frontier[kid as usize] = NONE;
            self.cube_desc[kid as usize] = match &prep.kid_desc {
                Some(d) => match d[(kid - si.first_child) as usize] {
                    (NONE, _) => NONE,
                    (t, r) => trunk::trunk_desc(addr[t as usize], r),
                },
                None if id == 0 => self.octree.root.unwrap_or(NONE),
                None => root,
            };
        }
        for (kind, b) in std::mem::take(&mut prep.blocks) {
            let pages = pages_of(b.words.len());
            // (The free pages were counted, and compaction opens any run they allow.)
            let page = self.allocate(pages).expect("room for a new block");
            let roots: Vec<u32> = b
                .roots
                .iter()
                .map(|&(p, r, _)| {
                    if p == NONE {
                        root
                    } else {
                        trunk::trunk_desc(addr[p as usize], r)
                    }
                })
                .collect();
            let rec = self.new_rec(BlockRec {
                page,
                pages,
                kind,
                roots: roots.clone(),
            });
            self.take_pages(page, pages, rec);
            let base = page * PAGE_DWORDS as u32;
            self.put_words(base as usize, pages, &b.words);
            self.list_block(rec, b.node_end, b.words.len() as u32);
            for (&d, &(_, _, off)) in roots.iter().zip(&b.roots) {
                self.link(d, base + off);
            }
            self.shared.give_back(b.words);
            match kind {
                Kind::Slice(k) => self.frontier[k as usize] = rec,
                _ => final_block = rec,
            }
        }
        if id != 0 {
            let p = self.resident[si.parent as usize].as_mut().expect("parent");
            p.children_loaded += 1;
        }
        self.frontier[id as usize] = NONE;
        self.resident[id as usize] = Some(Resident {
            children_loaded: 0,
            trunk: addr,
            final_block,
        });
        self.ops.merges += 1;
        self.ops.splits += prep.kid_desc.is_some() as u64;
        self.recount_book();
        true
    }

    /// Unload slice `id` (loaded, no child loaded): the blocks of its children, its final
    /// block and its trunk groups become its block again, without its level. `false` (nothing
    /// changed) when that block would not fit.
    pub(super) fn evict(&mut self, id: u32) -> bool {
        #[cfg(test)]
        if self.refuse_evict.contains(&id) {
            return false;
        }
        let mut u = std::mem::take(&mut self.unload);
        let done = self.unload_with(id, &mut u);
        u.trim();
        self.unload = u;
        done
    }

    pub(super) fn unload_with(&mut self, id: u32, u: &mut UnloadBuf) -> bool {
        let si = self.shared.slices[id as usize];
        let root = self.cube_desc[id as usize];
        if id == 0 || root == NONE {
            return false;
        }
        let nonleaf =
            match relayout::Walk::unload(&self.octree, self.kinds, id, si, root, &mut u.groups) {
                Ok((_, nl)) => nl,
                Err(_) => return false,
            };
        u.members.clear();
        u.members.extend(0..u.groups.len() as u32);
        let empty = u.groups.is_empty();
        if !empty
            && writer::write_block(
                &self.octree,
                &[],
                &self.kinds,
                &u.groups,
                &u.members,
                id,
                &mut u.scratch,
                &mut u.block,
            )
            .is_err()
        {
            return false;
        }
        let new_pages = if empty {
            0
        } else {
            pages_of(u.block.words.len())
        };
        let r = self.resident[id as usize].as_ref().expect("resident");
        debug_assert_eq!(r.children_loaded, 0);
        let mut gone: Vec<u32> = (si.first_child..si.first_child + si.child_count)
            .map(|k| self.frontier[k as usize])
            .filter(|&b| b != NONE)
            .collect();
        if r.final_block != NONE {
            gone.push(r.final_block);
        }
        let (freed, freed_book) = gone.iter().fold((0u32, 0u64), |(p, b), &g| {
            let g = self.recs[g as usize].as_ref().expect("block");
            (p + g.pages, b + rec_bytes(g.roots.len()))
        });
        // (Trunk blocks emptied by it are freed too; not counted here.)
        let used_pages = self.page_owner.len() as u64 - self.free_pages as u64;
        let after = self.fixed_bytes
            + (used_pages + new_pages as u64 - freed as u64) * PAGE_BYTES as u64
            + self.book_bytes
            + if empty { 0 } else { rec_bytes(1) }
            - freed_book;
        if (after > self.opts.budget_bytes && after > self.resident_bytes())
            || self.free_pages + freed < new_pages
        {
            return false;
        }
        for g in gone {
            self.free_block(g);
        }
        let r = self.resident[id as usize].take().expect("resident");
        for &g in r.trunk.iter().rev() {
            self.free_trunk_group(g);
        }
        self.shrink_trunk();
        for k in si.first_child..si.first_child + si.child_count {
            self.cube_desc[k as usize] = NONE;
            self.frontier[k as usize] = NONE;
        }
        self.set_nonleaf(root, nonleaf);
        if !empty {
            let page = self
                .allocate(new_pages)
                .expect("room for the unloaded block");
            let rec = self.new_rec(BlockRec {
                page,
                pages: new_pages,
                kind: Kind::Slice(id),
                roots: vec![root],
            });
            self.take_pages(page, new_pages, rec);
            let base = page * PAGE_DWORDS as u32;
            let b = &u.block;
            self.put_words(base as usize, new_pages, &b.words);
            let (node_end, len) = (b.node_end, b.words.len() as u32);
            let off = b.roots[0].2;
            self.list_block(rec, node_end, len);
            self.link(root, base + off);
            self.frontier[id as usize] = rec;
        }
        let parent = si.parent;
        if let Some(p) = self.resident[parent as usize].as_mut() {
            p.children_loaded -= 1;
        }
        self.ops.unmerges += 1;
        self.recount_book();
        true
    }
}
