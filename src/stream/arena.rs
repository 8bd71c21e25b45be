//! The arena: pages, block records, first-fit allocation and compaction.
//!
//! One `u32` array of `budget / 8 KiB` pages ([`Streamer::octree`] is an ordinary
//! [`Octree`] over it, which every ray caster reads and `octree::validate` accepts). An ordinary
//! block takes a run of whole pages, first fit; when no run is long enough but enough pages are
//! free, ordinary blocks slide down into the holes (trunk blocks stay), only until a run is long
//! enough, and the trunk's far-pointer slots that lead into a moved block are patched
//! (everything inside a block is block-relative, and nothing leads out of an ordinary block).
//! Pages written by an update are remembered ([`Streamer::take_dirty_pages`]) so a GPU copy
//! updates only those.
//!

use crate::octree::block::BlockRange;
use crate::octree::PAGE_DWORDS;

use super::relayout::NONE;
use super::{rec_bytes, trunk, BlockRec, Kind, Streamer, FREE, KEEP_BYTES};

/// Pages of a block of `dwords` words.
pub(super) fn pages_of(dwords: usize) -> u32 {
    dwords.div_ceil(PAGE_DWORDS).max(1) as u32
}

/// Bytes an arena allocation asks for at least: above the largest threshold up to which
/// glibc's malloc serves a request from its heaps (`DEFAULT_MMAP_THRESHOLD_MAX`, 32 MiB on
/// 64-bit systems; the threshold rises to the size of each mapped block freed below it).
const ARENA_ALLOC_MIN: usize = (32 << 20) + (1 << 20);

/// The words of an arena of `pages` pages, zero: one allocation of at least
/// [`ARENA_ALLOC_MIN`] bytes, which the allocator maps from the OS on its own (untouched pages
/// take no memory, the OS zeroes them lazily) and unmaps when it is dropped, every page given
/// back. An arena served from the heaps instead (after a budget change, once the threshold
/// rose) is zeroed page by page, and when it is freed its pages stay with the process for
/// later allocations: the RSS kept what the largest budget of the session touched.
pub(super) fn arena_words(pages: u32) -> Vec<u32> {
    let n = pages as usize * PAGE_DWORDS;
    let mut words = vec![0u32; n.max(ARENA_ALLOC_MIN / 4)];
    words.truncate(n);
    words
}

/// An empty buffer for `words` words. One of more than [`KEEP_BYTES`] is a mapped
/// allocation of at least [`ARENA_ALLOC_MIN`] bytes (only the pages written take memory), so
/// that it goes back to the OS when it is dropped instead of staying in the allocator's heaps.
pub(super) fn words_buffer(words: usize) -> Vec<u32> {
    if 4 * words > KEEP_BYTES {
        Vec::with_capacity(words.max(ARENA_ALLOC_MIN / 4))
    } else {
        Vec::with_capacity(words)
    }
}

/// Whether a buffer of `capacity` words has the mapped size of [`words_buffer`] and
/// [`arena_words`] (shrinking it would make it a heap block once more).
pub(super) fn is_mapped_size(capacity: usize) -> bool {
    4 * capacity >= ARENA_ALLOC_MIN
}

impl Streamer {
    /// Recount the bookkeeping bytes: block records, the loaded slices' trunk slot lists, the
    /// trunk's free list.
    pub(super) fn recount_book(&mut self) {
        self.book_bytes = self
            .recs
            .iter()
            .flatten()
            .map(|b| rec_bytes(b.roots.len()))
            .sum::<u64>()
            + 4 * self
                .resident
                .iter()
                .flatten()
                .map(|r| r.trunk.len() as u64)
                .sum::<u64>()
            + 4 * self.trunk_free.len() as u64;
        self.peak_bytes = self.peak_bytes.max(self.resident_bytes());
    }

    pub(super) fn new_rec(&mut self, rec: BlockRec) -> u32 {
        match self.free_recs.pop() {
            Some(id) => {
                self.recs[id as usize] = Some(rec);
                id
            }
            None => {
                self.recs.push(Some(rec));
                self.recs.len() as u32 - 1
            }
        }
    }

    /// List block `rec` in the octree (its words written).
    pub(super) fn list_block(&mut self, rec: u32, node_end: u32, len: u32) {
        let b = self.recs[rec as usize].as_ref().expect("block");
        let start = b.page * PAGE_DWORDS as u32;
        let range = BlockRange {
            start,
            len,
            node_end: start + node_end,
        };
        let at = self.octree.blocks.partition_point(|b| b.start < start);
        self.octree.blocks.insert(at, range);
    }

    /// Free block `rec`: its pages free (not cleared: nothing reaches them, and the next block
    /// there is written over them, the rest of its last page cleared), its record and listing
    /// gone, its slice's reference to it cleared.
    pub(super) fn free_block(&mut self, rec: u32) {
        let b = self.recs[rec as usize].take().expect("block");
        let base = b.page as usize * PAGE_DWORDS;
        self.free_pages_at(b.page, b.pages);
        let at = self
            .octree
            .blocks
            .binary_search_by_key(&(base as u32), |r| r.start)
            .expect("block listed");
        self.octree.blocks.remove(at);
        match b.kind {
            Kind::Slice(k) => self.frontier[k as usize] = NONE,
            Kind::Final(s) => {
                if let Some(r) = self.resident[s as usize].as_mut() {
                    r.final_block = NONE;
                }
            }
            Kind::Trunk => {}
        }
        self.free_recs.push(rec);
    }

    /// Give pages `page..page + n` to block `rec` (they were free).
    pub(super) fn take_pages(&mut self, page: u32, n: u32, rec: u32) {
        for p in page..page + n {
            debug_assert_eq!(self.page_owner[p as usize], FREE);
            self.page_owner[p as usize] = rec;
            self.dirty[p as usize] = true;
        }
        self.free_pages -= n;
        if self.recs[rec as usize]
            .as_ref()
            .is_some_and(|b| b.kind != Kind::Trunk)
        {
            self.high_water = self.high_water.max(page + n);
        }
    }

    /// Free pages `page..page + n`.
    pub(super) fn free_pages_at(&mut self, page: u32, n: u32) {
        for p in page..page + n {
            self.page_owner[p as usize] = FREE;
            self.dirty[p as usize] = true;
        }
        self.free_pages += n;
        self.first_free = self.first_free.min(page);
    }

    /// Slide every ordinary block down to close the holes (allocation does this lazily, only
    /// as far as it needs; trunk blocks stay); returns the blocks moved.
    pub fn compact(&mut self) -> u64 {
        self.slide_down(None);
        std::mem::take(&mut self.moved)
    }

    /// First run of `pages` free pages, compacting when the free pages are scattered.
    pub(super) fn allocate(&mut self, pages: u32) -> Option<u32> {
        if self.free_pages < pages {
            return None;
        }
        if let Some(p) = self.free_run(pages) {
            return Some(p);
        }
        self.open_run(pages)
            .or_else(|| self.slide_down(Some(pages)))
            .or_else(|| self.free_run(pages))
    }

    /// Open a run of `pages` free pages sliding as few block pages as it can: of the windows of
    /// consecutive holes below the trunk that hold enough free pages together, the one with the
    /// fewest block pages between its holes; those blocks slide down to the window's first
    /// hole, which joins its holes into one run at the window's end. Returns the run's first
    /// page.
    pub(super) fn open_run(&mut self, pages: u32) -> Option<u32> {
        let limit = self
            .trunk_blocks
            .last()
            .map_or(self.page_owner.len() as u32, |&b| {
                self.recs[b as usize].as_ref().expect("trunk").page
            });
        // Holes (first page, pages) in address order, and the block pages after each hole up
        // to the next one.
        let mut holes: Vec<(u32, u32)> = Vec::new();
        let mut between: Vec<u32> = Vec::new();
        let mut cursor = 0u32;
        for b in &self.octree.blocks {
            let page = b.start / PAGE_DWORDS as u32;
            if page >= limit {
                break;
            }
            let n = self.recs[self.page_owner[page as usize] as usize]
                .as_ref()
                .expect("block")
                .pages;
            if page > cursor {
                holes.push((cursor, page - cursor));
                between.push(0);
            }
            if let Some(w) = between.last_mut() {
                *w += n;
            }
            cursor = page + n;
        }
        if limit > cursor {
            holes.push((cursor, limit - cursor));
            between.push(0);
        }
        // Two pointers over the holes: the lightest window with enough free pages.
        let (mut i, mut free, mut cost) = (0usize, 0u32, 0u64);
        let mut best: Option<(u64, usize, usize)> = None;
        for j in 0..holes.len() {
            free += holes[j].1;
            if j > i {
                cost += between[j - 1] as u64;
            }
            while i < j && free - holes[i].1 >= pages {
                free -= holes[i].1;
                cost -= between[i] as u64;
                i += 1;
            }
            if free >= pages && best.is_none_or(|(c, _, _)| cost < c) {
                best = Some((cost, i, j));
            }
        }
        let (_, i, j) = best?;
        let (from, to) = (holes[i].0, holes[j].0);
        let moving: Vec<(u32, u32)> = self
            .octree
            .blocks
            .iter()
            .map(|b| b.start / PAGE_DWORDS as u32)
            .filter(|&p| p > from && p < to)
            .map(|p| (p, self.page_owner[p as usize]))
            .collect();
        let mut cursor = from;
        for (page, rec) in moving {
            if page > cursor {
                self.move_block(rec, cursor);
            }
            cursor += self.recs[rec as usize].as_ref().expect("block").pages;
        }
        Some(cursor)
    }

    /// Slide ordinary blocks down into the holes in address order (trunk blocks stay); with
    /// `until`, stop as soon as a hole of that many pages opens before the next block and
    /// return its first page.
    pub(super) fn slide_down(&mut self, until: Option<u32>) -> Option<u32> {
        let mut cursor = 0u32;
        let order: Vec<(u32, u32)> = self
            .octree
            .blocks
            .iter()
            .map(|b| {
                let page = b.start / PAGE_DWORDS as u32;
                (page, self.page_owner[page as usize])
            })
            .collect();
        for (page, rec) in order {
            let b = self.recs[rec as usize].as_ref().expect("block");
            let (pages, pinned) = (b.pages, b.kind == Kind::Trunk);
            if page > cursor {
                if until.is_some_and(|n| page - cursor >= n) {
                    return Some(cursor);
                }
                if !pinned {
                    self.move_block(rec, cursor);
                } else {
                    cursor = page;
                }
            }
            cursor += pages;
        }
        None
    }

    /// First fit, from the lowest free page.
    pub(super) fn free_run(&mut self, pages: u32) -> Option<u32> {
        let from = self.first_free as usize;
        let Some(first) = self.page_owner[from..].iter().position(|&o| o == FREE) else {
            self.first_free = self.page_owner.len() as u32;
            return None;
        };
        self.first_free = (from + first) as u32;
        let mut run = 0u32;
        for (i, &o) in self.page_owner.iter().enumerate().skip(from + first) {
            if o == FREE {
                run += 1;
                if run == pages {
                    return Some(i as u32 + 1 - pages);
                }
            } else {
                run = 0;
            }
        }
        None
    }

    /// Move ordinary block `rec` down to page `to`, patching the trunk's far pointers into it
    /// (everything inside it is block-relative, and nothing leads out of it).
    pub(super) fn move_block(&mut self, rec: u32, to: u32) {
        let (from, pages) = {
            let b = self.recs[rec as usize].as_ref().expect("block");
            (b.page, b.pages)
        };
        debug_assert!(to < from);
        let old = from as usize * PAGE_DWORDS;
        let new = to as usize * PAGE_DWORDS;
        let len = pages as usize * PAGE_DWORDS;
        let delta = (old - new) as u32;
        self.octree.words.copy_within(old..old + len, new);
        let tail = (new + len).max(old);
        self.octree.words[tail..old + len].fill(0);
        self.free_pages_at(from, pages);
        // The pages of `to..to + pages` are free now (the block slides into a hole below it).
        self.take_pages(to, pages, rec);
        let at = self
            .octree
            .blocks
            .binary_search_by_key(&(old as u32), |b| b.start)
            .expect("block listed");
        let b = &mut self.octree.blocks[at];
        b.start -= delta;
        b.node_end -= delta;
        let b = self.recs[rec as usize].as_mut().expect("block");
        b.page = to;
        let roots = std::mem::take(&mut b.roots);
        for &d in &roots {
            let slot = trunk::trunk_slot(d) as usize;
            let w = &mut self.octree.words;
            w[slot] = (w[slot] as i32).wrapping_sub((delta / 2) as i32) as u32;
            self.dirty[slot / PAGE_DWORDS] = true;
        }
        self.recs[rec as usize].as_mut().expect("block").roots = roots;
        self.moved += 1;
    }
}

impl Streamer {
    /// Lay the arena out again at its size when more than `slack` of the pages once written
    /// are free (they stay in memory until then); returns whether it did.
    pub(super) fn trim_arena(&mut self, slack: u32) -> bool {
        let used = self.page_owner.len() as u32 - self.free_pages;
        let touched = self.high_water + self.trunk_blocks.len() as u32 * self.trunk_layout.pages();
        if touched.saturating_sub(used) <= slack {
            return false;
        }
        self.lay_arena(self.page_owner.len() as u32);
        true
    }

    /// Lay the arena out again in a new allocation of `pages` pages: the ordinary blocks
    /// compacted at its bottom, the trunk blocks at its top (moved as one: the trunk's pointers
    /// between its own slots are relative, those into ordinary blocks are patched, and so are
    /// the addresses the bookkeeping holds). The old allocation goes back to the allocator, and
    /// with it every page it had touched; the new one is zeroed lazily by the OS, so only the
    /// pages in use are in memory. Every page is dirty afterwards (a device copy must be made
    /// again: the word count changes with the page count). The pages in use must fit.
    pub(super) fn lay_arena(&mut self, pages: u32) {
        self.slide_down(None);
        self.moved = 0;
        let old_pages = self.page_owner.len() as u32;
        let tp = self.trunk_layout.pages();
        let trunk_pages = self.trunk_blocks.len() as u32 * tp;
        let low = self.page_owner[..(old_pages - trunk_pages) as usize]
            .iter()
            .rposition(|&o| o != FREE)
            .map_or(0, |p| p as u32 + 1);
        assert!(
            low + trunk_pages <= pages,
            "the pages in use fit the new arena"
        );
        let (old_top, new_top) = (
            (old_pages - trunk_pages) as usize * PAGE_DWORDS,
            (pages - trunk_pages) as usize * PAGE_DWORDS,
        );
        // Trunk addresses move by this many dwords (down when the arena shrinks).
        let shift = |a: u32| -> u32 {
            if a != NONE && a as usize >= old_top {
                (a as usize - old_top + new_top) as u32
            } else {
                a
            }
        };
        // The targets of the trunk pointers into ordinary blocks (which do not move).
        let targets: Vec<Vec<u32>> = self
            .recs
            .iter()
            .map(|b| {
                b.as_ref().map_or(Vec::new(), |b| {
                    b.roots
                        .iter()
                        .map(|&d| self.octree.child_group(d))
                        .collect()
                })
            })
            .collect();
        let mut words = arena_words(pages);
        let low_words = low as usize * PAGE_DWORDS;
        words[..low_words].copy_from_slice(&self.octree.words[..low_words]);
        words[new_top..].copy_from_slice(&self.octree.words[old_top..]);
        let old = std::mem::replace(&mut self.octree.words, words);
        drop(old);
        let mut owner = vec![FREE; pages as usize];
        owner[..low as usize].copy_from_slice(&self.page_owner[..low as usize]);
        owner[(pages - trunk_pages) as usize..]
            .copy_from_slice(&self.page_owner[(old_pages - trunk_pages) as usize..]);
        self.page_owner = owner;
        self.dirty = vec![true; pages as usize];
        let page_shift = |p: u32| shift(p * PAGE_DWORDS as u32) / PAGE_DWORDS as u32;
        for (b, t) in self.recs.iter_mut().zip(&targets) {
            let Some(b) = b else { continue };
            if b.kind == Kind::Trunk {
                b.page = page_shift(b.page);
            }
            for (d, &target) in b.roots.iter_mut().zip(t) {
                *d = shift(*d);
                self.octree.words[trunk::trunk_slot(*d) as usize] = super::far_offset(target, *d);
            }
        }
        for r in &mut self.octree.blocks {
            let start = shift(r.start);
            r.node_end = r.node_end - r.start + start;
            r.start = start;
        }
        self.octree.root = self.octree.root.map(shift);
        self.cube_desc.iter_mut().for_each(|a| *a = shift(*a));
        for r in self.resident.iter_mut().flatten() {
            r.trunk.iter_mut().for_each(|a| *a = shift(*a));
        }
        self.trunk_free.iter_mut().for_each(|a| *a = shift(*a));
        self.free_pages = pages - low - trunk_pages;
        self.first_free = low;
        self.high_water = low;
    }
}
