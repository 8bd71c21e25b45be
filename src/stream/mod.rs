//! Streaming an `.esvo` file under a memory budget (paper §7): the slice directory stays in
//! memory, slices are loaded on demand into one arena of 8 KiB pages, in the order of a score
//! that approximates their effect on the image, and evicted when a better slice needs the room.
//!
//! # What is resident
//! - The **directory** (every slice's place in the hierarchy, without contents).
//! - The **trunk**: blocks of fixed-size sibling-group slots (`trunk::TrunkLayout`: 15 slots
//!   of 32 dwords, 8 descriptors and 8 far-pointer slots each, and pools with a fixed place for
//!   every slot's contours and colours/normals, so a DXT trunk block takes one page), grown down
//!   from the top of the arena; free slots are all zero and kept in a list, the highest taken
//!   first, and the lowest trunk block goes when all its slots are free. Every trunk descriptor
//!   with children points through its far-pointer slot. The trunk holds the root and, for every
//!   loaded slice whose child slices split its cube, the levels from its cube down to theirs.
//! - **Ordinary blocks**, compact and depth first (near pointers, far-pointer slots only where
//!   an upper bound of the distance needs one), each standing for exactly one slice: the block
//!   of an unloaded slice `S` whose parent is loaded holds every resident voxel of `S`'s cube
//!   below the trunk (`S`'s nodes are its deepest voxels, leaves), hanging from the trunk
//!   descriptor of `S`'s cube voxel; the *final* block of a loaded slice holds the regions of
//!   its cube that no child slice refines (all of its cube below the trunk when it has no child
//!   slices). A block is empty (no pages) when it would hold no sibling group.
//! - **Loading** `S` merges its level into its block (`relayout`): one depth-first walk of the
//!   block, taking the new level from the payload below its deepest voxels, writes one new
//!   block per child slice (the child slices have the cube of `S`: the one block of that child;
//!   they split it: the levels down to the child slices' cube level move into the trunk, and
//!   each child slice's cube becomes its block) and the final block. **Unloading** a loaded
//!   slice without loaded children reverses it: its trunk groups, its children's blocks and its
//!   final block become its block again, without its level (a test checks that the words are
//!   those before the load). Until a slice loads, its voxels are leaves: the region renders at
//!   the coarser level, with the coarser voxels' own contours and attributes. Updates happen
//!   between frames: no ray caster sees a half-updated block.
//! - The slices loaded always form a tree: a slice is loaded only below a loaded parent, and only
//!   slices without loaded children are evicted.
//!
//! # Modules
//! - [`scores`]: what a slice is worth to the views (and the feedback frame);
//! - [`load`]: best-first loading, placing a merged slice, unloading (eviction) and failures;
//! - [`arena`]: pages, block records, first-fit allocation and compaction;
//! - [`trunk`]: the trunk's group slots and blocks;
//! - [`invariants`]: the full consistency check of the arena, the trunk and the bookkeeping;
//! - [`path`]: a streamed camera path rendered on any back end;
//! - `relayout` and `writer`: the walk that merges a slice's level into its block (or takes it
//!   out) and the writer of the new blocks; `reader`: the reader threads.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::octree::block::Octree;
use crate::octree::file::{self, Header, SliceInfo};
use crate::octree::{PAGE_BYTES, PAGE_DWORDS};

mod arena;
mod invariants;
mod load;
pub mod path;
pub use path::read_path;
mod reader;
mod relayout;
mod scores;
mod trunk;
mod writer;

use load::{Ahead, Outcome, UnloadBuf};
pub use reader::{Fault, FaultHook, ReadAt};
use relayout::NONE;
pub use scores::View;
use scores::FEEDBACK;

/// What went wrong while opening or streaming.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct StreamError(pub String);

/// A page that belongs to no block.
const FREE: u32 = u32::MAX;
/// Free pages once written (beside a quarter of the arena) that make an update lay the arena
/// out again: 8 MiB.
const TRIM_PAGES: u32 = 1024;
/// Capacity a reused buffer keeps (each; what exceeds it goes back to the allocator): 1 MiB.
/// A merge's buffers grow with the block it merges, the largest blocks are rare, and buffers
/// kept at their largest would keep the memory of every large block for good.
const KEEP_BYTES: usize = 1 << 20;

/// Cut `v`'s capacity to about `bytes` (never below its length).
fn trim_vec<T>(v: &mut Vec<T>, bytes: usize) {
    let cap = bytes / std::mem::size_of::<T>().max(1);
    if v.capacity() > cap.max(v.len()) {
        v.shrink_to(cap.max(v.len()));
    }
}

/// Bookkeeping bytes per arena page: its owner (`page_owner`) and its dirty flag.
const PAGE_BOOK_BYTES: u64 = (std::mem::size_of::<u32>() + std::mem::size_of::<bool>()) as u64;

/// Arena pages a budget holds beside `fixed` bytes (the directory and per-slice state), each
/// with its bookkeeping.
fn arena_pages_for(budget: u64, fixed: u64) -> u64 {
    budget.saturating_sub(fixed) / (PAGE_BYTES as u64 + PAGE_BOOK_BYTES)
}
/// How to stream.
#[derive(Clone, Copy, Debug)]
pub struct StreamOptions {
    /// Largest resident size in bytes: arena pages in use, the directory and the per-slice
    /// bookkeeping.
    pub budget_bytes: u64,
    /// Threads reading slice payloads at once.
    pub io_threads: usize,
    /// Wall-time budget of one update in seconds (`None`: until nothing more improves).
    pub update_seconds: Option<f64>,
    /// The renderer's LOD footprint in pixels (scores are relative to it; 0 counts as 1).
    pub lod: f32,
}

/// What an update did.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct UpdateStats {
    pub slices_loaded: u64,
    pub slices_evicted: u64,
    /// Payload bytes read (read-ahead included).
    pub io_bytes: u64,
    /// Payload bytes of the slices placed.
    pub loaded_bytes: u64,
    /// Wall time the updating thread spent on reads: submitting them (with a copy of each
    /// slice's block) and waiting for, or doing, the merge of the slice it places next (the
    /// readers' work that overlaps placing is not in it).
    pub io_seconds: f64,
    /// Wall time of placing blocks: copying into the arena, linking, evictions and compaction.
    pub place_seconds: f64,
    /// CPU time of reading, merging and placing on every thread it ran on, from
    /// `/proc/thread-self/schedstat` (0 where that is not available): the load rate without
    /// the time spent waiting for a busy CPU.
    pub load_cpu_seconds: f64,
    /// Wall time of the feedback frames.
    pub feedback_seconds: f64,
    /// Wall time of the whole update.
    pub seconds: f64,
    /// Blocks moved by compaction.
    pub blocks_moved: u64,
    /// Loads (each merges a level into its block), loads that split their block, unloads.
    pub merges: u64,
    pub splits: u64,
    pub unmerges: u64,
    /// Nothing more would improve the score within the budget.
    pub converged: bool,
    /// Times the arena was laid out again to give its free pages back.
    pub arena_trims: u64,
    /// Feedback frames rendered (one per round; the rounds end by themselves, at most
    /// [`MAX_FEEDBACK_ROUNDS`]).
    pub feedback_rounds: u64,
}

impl std::ops::AddAssign for UpdateStats {
    fn add_assign(&mut self, o: UpdateStats) {
        self.slices_loaded += o.slices_loaded;
        self.slices_evicted += o.slices_evicted;
        self.io_bytes += o.io_bytes;
        self.loaded_bytes += o.loaded_bytes;
        self.io_seconds += o.io_seconds;
        self.place_seconds += o.place_seconds;
        self.load_cpu_seconds += o.load_cpu_seconds;
        self.feedback_seconds += o.feedback_seconds;
        self.seconds += o.seconds;
        self.blocks_moved += o.blocks_moved;
        self.merges += o.merges;
        self.splits += o.splits;
        self.unmerges += o.unmerges;
        self.converged = o.converged;
        self.arena_trims += o.arena_trims;
        self.feedback_rounds += o.feedback_rounds;
    }
}

/// What a block of the arena stands for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// A trunk block: group slots of the top levels.
    Trunk,
    /// The block of this unloaded slice (whose parent is loaded): the resident voxels of the
    /// slice's cube below the trunk.
    Slice(u32),
    /// The final block of this loaded slice: the regions of its cube that no child slice
    /// refines (or all of its cube below the trunk when it has no child slices).
    Final(u32),
}

/// One block of the arena.
#[derive(Clone, Debug)]
struct BlockRec {
    /// First page.
    page: u32,
    pages: u32,
    kind: Kind,
    /// The trunk descriptors whose far-pointer slots lead into the block (patched when it moves).
    roots: Vec<u32>,
}

/// Bookkeeping bytes of a block record.
fn rec_bytes(roots: usize) -> u64 {
    (std::mem::size_of::<BlockRec>() + 4 * roots) as u64
}

/// A loaded slice.
#[derive(Clone, Debug)]
struct Resident {
    children_loaded: u32,
    /// The trunk group slots its load added (the voxels near its cube's old block root).
    trunk: Vec<u32>,
    /// Its final block, or [`NONE`].
    final_block: u32,
}

/// A slice read and merged into new blocks, ready to be placed (it depends only on the file:
/// the block it merges into holds exactly the levels of its ancestors).
struct Prepared {
    /// The new blocks (laid out at address 0) and what each stands for.
    blocks: Vec<(Kind, writer::NewBlock)>,
    /// The new trunk groups in walk order; their parents are trunk-local indices (or
    /// [`NONE`]: the cube voxel's descriptor), their contours and attributes index
    /// `trunk_words`.
    trunk: Vec<relayout::Group>,
    trunk_words: Vec<u32>,
    /// The cube voxel's new non-leaf mask.
    root_nonleaf: u8,
    /// Per child slice: its cube voxel's descriptor in a new trunk group (trunk-local index
    /// and rank), when the child slices split the cube.
    kid_desc: Option<Vec<(u32, u8)>>,
}

/// What the loads and unloads of an update did to the blocks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct BlockOps {
    /// Loads that merged a slice's level into its block (every load).
    pub merges: u64,
    /// Loads that split the block: one block per child slice, the voxels near the old block
    /// root into the trunk.
    pub splits: u64,
    /// Unloads: the blocks of a slice's children and its trunk voxels became its block again.
    pub unmerges: u64,
}

/// An `.esvo` file streamed into a bounded arena.
pub struct Streamer {
    path: PathBuf,
    pub header: Header,
    /// The file, its directory and the readers' buffer pools.
    shared: std::sync::Arc<reader::Shared>,
    kinds: relayout::Kinds,
    trunk_layout: trunk::TrunkLayout,
    octree: Octree,
    /// Block record of each page.
    page_owner: Vec<u32>,
    recs: Vec<Option<BlockRec>>,
    free_recs: Vec<u32>,
    /// Trunk block records, highest first (they grow down from the top of the arena).
    trunk_blocks: Vec<u32>,
    /// Free trunk group slots (addresses), ascending; the highest is used first.
    trunk_free: Vec<u32>,
    resident: Vec<Option<Resident>>,
    /// Per slice loaded or loadable: its cube voxel's descriptor (in the trunk), else [`NONE`].
    cube_desc: Vec<u32>,
    /// Per unloaded slice whose parent is loaded: its block record ([`NONE`]: empty).
    frontier: Vec<u32>,
    failed: Vec<Option<String>>,
    scores: Vec<f32>,
    opts: StreamOptions,
    directory_bytes: u64,
    /// The directory bytes and the per-page bookkeeping of the arena.
    fixed_bytes: u64,
    /// Pages below this one may have been written since the arena was laid out (the trunk
    /// aside): the part of the arena in memory.
    high_water: u32,
    /// The arena pages and bookkeeping of the root slice's blocks alone.
    root_bytes: u64,
    /// Bookkeeping bytes of the blocks, the trunk and the loaded slices.
    book_bytes: u64,
    peak_bytes: u64,
    dirty: Vec<bool>,
    warnings: Vec<String>,
    /// Blocks moved by compaction since the last update step.
    moved: u64,
    ops: BlockOps,
    /// The reader threads (none for one).
    readers: reader::Readers,
    /// Slices read and merged ahead (at most `2 × io_threads`), kept between updates.
    ahead: Ahead,
    /// Reads still under way when a time-limited update ended (they go on meanwhile).
    pending: load::Pending,
    /// Unloading's buffers.
    unload: UnloadBuf,
    /// Pages without an owner.
    free_pages: u32,
    /// No free page lies below this one.
    first_free: u32,
    /// Slices skipped for lack of room or evicted by the updates for `held_views` (not loaded
    /// again until the views or the budget change, or slices are evicted or loaded outside an
    /// update): the choice an update made stays, so an identical update changes nothing.
    held: load::Held,
    held_views: Vec<View>,
    /// Updates whose feedback rounds reached [`MAX_FEEDBACK_ROUNDS`] (never, unless a bug).
    capped_updates: u64,
    /// Tests: slices whose eviction is refused (as when the re-laid block would not fit).
    #[cfg(test)]
    refuse_evict: Vec<u32>,
}

impl Streamer {
    /// Open `path`: read and check the header and the directory, and load the root slice.
    pub fn open(path: &Path, opts: StreamOptions) -> Result<Streamer, StreamError> {
        let at = |e: &dyn std::fmt::Display| StreamError(format!("{}: {e}", path.display()));
        let file = File::open(path).map_err(|e| at(&e))?;
        let file_len = file.metadata().map_err(|e| at(&e))?.len();
        let mut head = vec![0u8; file::HEADER_BYTES.min(file_len as usize)];
        read_at(&file, &mut head, 0).map_err(|e| at(&e))?;
        let header = file::parse_header(&head).map_err(|e| at(&e))?;
        let (d0, d1) = file::directory_range(&header, file_len).map_err(|e| at(&e))?;
        let mut dir = vec![0u8; (d1 - d0) as usize];
        read_at(&file, &mut dir, d0).map_err(|e| at(&e))?;
        let slices = file::parse_directory_bytes(&dir, &header, file_len).map_err(|e| at(&e))?;
        // Per slice: its entry, its state, cube descriptor, frontier block, score and failure.
        let directory_bytes = (slices.len()
            * (std::mem::size_of::<SliceInfo>()
                + std::mem::size_of::<Option<Resident>>()
                + 4
                + 4
                + 4
                + std::mem::size_of::<Option<String>>())) as u64;
        // The arena holds what the budget leaves after the directory (each page with its
        // owner and dirty flag).
        let pages = arena_pages_for(opts.budget_bytes, directory_bytes);
        if pages < 2 {
            return Err(at(&format!(
                "a memory budget of {} bytes cannot hold the directory ({directory_bytes} bytes) and the root slice",
                opts.budget_bytes
            )));
        }
        if pages * PAGE_DWORDS as u64 > u32::MAX as u64 / 2 {
            return Err(at(&"memory budget above 8 GiB"));
        }
        let n = slices.len();
        let kinds = relayout::Kinds {
            attributes: header.attributes,
            uniform: header.uniform_color.is_some(),
            contours: header.flags & file::FLAG_CONTOURS != 0,
        };
        let shared = std::sync::Arc::new(reader::Shared::new(
            file,
            header,
            slices,
            kinds,
            opts.io_threads,
        ));
        let octree = shared.octree(arena::arena_words(pages as u32));
        let mut s = Streamer {
            path: path.to_path_buf(),
            header,
            readers: reader::Readers::new(
                shared.clone(),
                opts.io_threads,
                opts.update_seconds.is_some(),
            ),
            pending: load::Pending::default(),
            shared,
            kinds,
            trunk_layout: trunk::TrunkLayout::new(&kinds),
            octree,
            page_owner: vec![FREE; pages as usize],
            recs: Vec::new(),
            free_recs: Vec::new(),
            trunk_blocks: Vec::new(),
            trunk_free: Vec::new(),
            resident: vec![None; n],
            cube_desc: vec![NONE; n],
            frontier: vec![NONE; n],
            failed: vec![None; n],
            scores: vec![0.0; n],
            opts,
            directory_bytes,
            fixed_bytes: directory_bytes + pages * PAGE_BOOK_BYTES,
            high_water: 0,
            root_bytes: 0,
            book_bytes: 0,
            peak_bytes: directory_bytes,
            dirty: vec![false; pages as usize],
            warnings: Vec::new(),
            moved: 0,
            ops: BlockOps::default(),
            ahead: Ahead::new(),
            unload: UnloadBuf::default(),
            free_pages: pages as u32,
            first_free: 0,
            capped_updates: 0,
            held: load::Held::new(),
            held_views: Vec::new(),
            #[cfg(test)]
            refuse_evict: Vec::new(),
        };
        let mut prep = s.prepare(0).1.map_err(|e| at(&e))?;
        if !s.commit(0, &mut prep) {
            return Err(at(&format!(
                "a memory budget of {} bytes cannot hold the root slice",
                opts.budget_bytes
            )));
        }
        s.ops = BlockOps::default();
        s.root_bytes = s.resident_bytes() - s.fixed_bytes;
        Ok(s)
    }

    pub fn octree(&self) -> &Octree {
        &self.octree
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn budget_bytes(&self) -> u64 {
        self.opts.budget_bytes
    }

    /// Bytes resident now: arena pages in use, the directory and the bookkeeping (per slice,
    /// per block, per trunk slot and per arena page).
    pub fn resident_bytes(&self) -> u64 {
        self.fixed_bytes + self.arena_bytes() + self.book_bytes
    }

    /// Pages of the arena (in use or not; each counts its bookkeeping in the resident bytes).
    pub fn arena_pages(&self) -> u32 {
        self.page_owner.len() as u32
    }

    /// Bytes of the arena that may be in memory: the pages written since it was laid out (the
    /// ordinary blocks' high-water mark and the trunk); the rest was never touched.
    pub fn touched_bytes(&self) -> u64 {
        let trunk = self.trunk_blocks.len() as u64 * self.trunk_layout.pages() as u64;
        (self.high_water as u64 + trunk) * PAGE_BYTES as u64
    }

    /// Bytes held outside the budget: the slices read and merged ahead (their new blocks and
    /// trunk groups), the buffers kept for reuse by the readers and by unloading.
    pub fn held_bytes(&self) -> u64 {
        let ahead: u64 = self
            .ahead
            .values()
            .filter_map(|p| p.as_ref().ok())
            .map(|p| {
                p.blocks.iter().map(|(_, b)| b.bytes()).sum::<u64>()
                    + (std::mem::size_of::<relayout::Group>() * p.trunk.capacity()) as u64
                    + 4 * p.trunk_words.capacity() as u64
            })
            .sum();
        ahead + self.shared.pool_bytes() + self.unload.bytes()
    }

    /// Bytes of the trunk blocks (part of [`arena_bytes`](Self::arena_bytes)).
    pub fn trunk_bytes(&self) -> u64 {
        self.trunk_blocks.len() as u64 * self.trunk_layout.pages() as u64 * PAGE_BYTES as u64
    }

    /// Trunk group slots in use and free.
    pub fn trunk_slots(&self) -> (u32, u32) {
        let all = self.trunk_blocks.len() as u32 * trunk::TRUNK_SLOTS;
        (
            all - self.trunk_free.len() as u32,
            self.trunk_free.len() as u32,
        )
    }

    /// What loads and unloads did to the blocks so far.
    pub fn block_ops(&self) -> BlockOps {
        self.ops
    }

    /// Bytes of the arena pages in use (the part of the resident bytes a GPU copy holds).
    pub fn arena_bytes(&self) -> u64 {
        (self.page_owner.len() as u64 - self.free_pages as u64) * PAGE_BYTES as u64
    }

    /// Updates whose feedback rounds ended at the safety net [`MAX_FEEDBACK_ROUNDS`] instead
    /// of by themselves: 0 unless a bug (`check_invariants` reports it).
    pub fn capped_updates(&self) -> u64 {
        self.capped_updates
    }

    /// Largest [`resident_bytes`](Self::resident_bytes) so far.
    pub fn peak_bytes(&self) -> u64 {
        self.peak_bytes
    }

    /// The largest slice payload of the file, bytes.
    pub fn largest_payload_bytes(&self) -> u64 {
        self.shared
            .slices
            .iter()
            .map(|s| s.len as u64)
            .max()
            .unwrap_or(0)
    }

    pub fn slice_count(&self) -> usize {
        self.shared.slices.len()
    }

    /// Slices resident now.
    pub fn resident_slices(&self) -> Vec<u32> {
        (0..self.shared.slices.len() as u32)
            .filter(|&i| self.resident[i as usize].is_some())
            .collect()
    }

    /// Slices that failed to load, with the reason.
    pub fn failed_slices(&self) -> Vec<(u32, String)> {
        self.failed
            .iter()
            .enumerate()
            .filter_map(|(i, f)| f.clone().map(|f| (i as u32, f)))
            .collect()
    }

    /// Messages about slices that failed (each once), drained.
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    /// Change the budget. A lower one first evicts the lowest-scoring leaf slices (by the
    /// scores of the last update) until the resident bytes fit it; then the arena is laid out
    /// again at the size the budget allows ([`Self::arena_pages`]), in a new allocation: the
    /// old arena's pages go back to the OS, and of the new one only the pages in use are in
    /// memory. Every page is dirty afterwards and the word count changes: a device copy must be
    /// made again. An error (nothing evicted) when the budget cannot hold the root slice's
    /// blocks with the directory; the streamer keeps its old budget then.
    pub fn set_budget(&mut self, budget_bytes: u64) -> Result<(), StreamError> {
        let name = self.path.display().to_string();
        let err = |what: String| StreamError(format!("{name}: {what}"));
        let pages = arena_pages_for(budget_bytes, self.directory_bytes);
        if pages * PAGE_DWORDS as u64 > u32::MAX as u64 / 2 {
            return Err(err("memory budget above 8 GiB".into()));
        }
        let fixed = self.directory_bytes + pages * PAGE_BOOK_BYTES;
        // What stays at least: the root slice's blocks and the trunk blocks they need.
        let root_floor = fixed + self.root_bytes;
        if pages < 2 || root_floor > budget_bytes {
            return Err(err(format!(
                "a memory budget of {budget_bytes} bytes cannot hold the directory ({} bytes) and the root slice",
                self.directory_bytes
            )));
        }
        let fits = |s: &Streamer| {
            let used = s.page_owner.len() as u64 - s.free_pages as u64;
            fixed + used * PAGE_BYTES as u64 + s.book_bytes <= budget_bytes && used <= pages
        };
        while !fits(self) {
            let mut leaves: Vec<(f32, u32)> = (1..self.shared.slices.len() as u32)
                .filter(|&i| {
                    self.resident[i as usize]
                        .as_ref()
                        .is_some_and(|r| r.children_loaded == 0)
                })
                .map(|i| (self.scores[i as usize], i))
                .collect();
            leaves.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            // Refused evictions (a re-laid block that does not fit) are tried again once the
            // others made room.
            let before = leaves.len();
            let mut evicted = 0;
            for (_, i) in leaves {
                if fits(self) {
                    break;
                }
                evicted += self.evict(i) as usize;
            }
            if evicted == 0 || before == 0 {
                break;
            }
        }
        if !fits(self) {
            return Err(err(format!(
                "a memory budget of {budget_bytes} bytes cannot hold what stays resident"
            )));
        }
        self.opts.budget_bytes = budget_bytes;
        self.fixed_bytes = fixed;
        self.held.clear();
        self.lay_arena(pages as u32);
        self.recount_book();
        self.peak_bytes = self.resident_bytes();
        Ok(())
    }

    #[cfg(test)]
    pub(crate) fn octree_mut_for_tests(&mut self) -> &mut Octree {
        &mut self.octree
    }

    #[cfg(test)]
    pub(crate) fn mark_dirty_for_tests(&mut self, page: u32) {
        self.dirty[page as usize] = true;
    }

    /// Make exactly `slices` resident (with the root; each with its parent), evicting the
    /// others and loading the missing ones, parents first, on this thread: for comparing
    /// another streamer's octree with the same slices. An error when one does not fit the
    /// budget or fails to load.
    pub fn set_resident(&mut self, slices: &[u32]) -> Result<(), StreamError> {
        self.held.clear();
        let n = self.shared.slices.len();
        let mut want = vec![false; n];
        want[0] = true;
        for &i in slices {
            let mut a = i as usize;
            while a < n && !want[a] {
                want[a] = true;
                a = self.shared.slices[a].parent as usize;
            }
        }
        loop {
            let extra: Vec<u32> = (1..n as u32)
                .filter(|&i| {
                    !want[i as usize]
                        && self.resident[i as usize]
                            .as_ref()
                            .is_some_and(|r| r.children_loaded == 0)
                })
                .collect();
            if extra.is_empty() {
                break;
            }
            for i in extra {
                if !self.evict(i) {
                    return Err(StreamError(format!("slice {i}: its eviction was refused")));
                }
            }
        }
        // (Slice ids are breadth first: parents before children.)
        for i in 1..n as u32 {
            if want[i as usize] && self.resident[i as usize].is_none() {
                let mut prep = self.prepare(i).1.map_err(StreamError)?;
                if !self.commit(i, &mut prep) {
                    return Err(StreamError(format!("slice {i} does not fit the budget")));
                }
            }
        }
        Ok(())
    }

    /// Install (or remove) a hook that decides a fault for every payload read from now on:
    /// errors, short, slow or corrupted reads (testing how streaming copes with a bad disk;
    /// the file itself is untouched).
    pub fn set_fault_hook(&mut self, hook: Option<FaultHook>) {
        *self.shared.hook.write().expect("hook") = hook;
    }

    /// Pages written since the last call (ascending), for copying to a device.
    pub fn take_dirty_pages(&mut self) -> Vec<u32> {
        let out = (0..self.dirty.len() as u32)
            .filter(|&p| self.dirty[p as usize])
            .collect();
        self.dirty.iter_mut().for_each(|d| *d = false);
        out
    }

    /// Load and evict slices for `views` (the current camera first; more cameras prefetch).
    ///
    /// Rounds of: a feedback frame of the first view at a quarter of its resolution (with the
    /// full-resolution LOD footprint) finds the pixels whose voxel is coarser than the
    /// renderer would go and the unloaded slice that refines it; those slices load, best first
    /// (score: pixels × how many footprints the voxel spans), until none is needed. Then the
    /// remaining room fills with the slices nearest in projection (geometric score, the next
    /// views included), which evicts nothing the frame uses.
    pub fn update(&mut self, views: &[View]) -> UpdateStats {
        let start = Instant::now();
        let mut st = UpdateStats::default();
        let ops = self.ops;
        let geometric: Vec<f32> = (0..self.shared.slices.len())
            .map(|i| self.score(i, views) * 1e-3)
            .collect();
        // Slices read and merged ahead (kept for the next update: they depend on the file
        // only).
        let mut cache = std::mem::take(&mut self.ahead);
        let mut fill = views.is_empty();
        let mut used = std::collections::HashMap::new();
        // Each feedback round loads what the last frame needed; the rounds end when nothing
        // more is needed or when a round changes nothing. A slice skipped for lack of room or
        // evicted stays out for the rest of the update (`held`), so each slice loads at most
        // once and is evicted at most once: the rounds are monotone and end by themselves
        // (they cannot trade one needed slice for another and back). MAX_FEEDBACK_ROUNDS is
        // only a safety net (`capped_updates`, checked by `check_invariants`). The held slices
        // stay held for the next updates of the same views: they would only make the same
        // choices again, or trade.
        if views != self.held_views.as_slice() {
            self.held.clear();
            self.held_views = views.to_vec();
        }
        let mut held = std::mem::take(&mut self.held);
        loop {
            let mut needed = std::collections::HashMap::new();
            if !fill && st.feedback_rounds == MAX_FEEDBACK_ROUNDS {
                self.capped_updates += 1;
                fill = true;
            }
            if !fill {
                st.feedback_rounds += 1;
                let t0 = Instant::now();
                (needed, used) = self.feedback(&views[0]);
                st.feedback_seconds += t0.elapsed().as_secs_f64();
                fill = needed.is_empty();
            }
            for (i, (score, g)) in self.scores.iter_mut().zip(&geometric).enumerate() {
                let fb = needed.get(&(i as u32)).or(used.get(&(i as u32)));
                *score = g + fb.map_or(0.0, |c| FEEDBACK + c);
            }
            let before = st.slices_loaded + st.slices_evicted;
            let min = if fill { 0.0 } else { FEEDBACK };
            match self.load_best(&mut st, &mut cache, start, min, &mut held) {
                Outcome::Time => break,
                Outcome::Done if fill => {
                    st.converged = true;
                    break;
                }
                Outcome::Done => {
                    // Needed slices that all failed, did not fit or are held: nothing more to
                    // learn from feedback.
                    if st.slices_loaded + st.slices_evicted == before {
                        fill = true;
                    }
                }
            }
        }
        self.ahead = cache;
        self.held = held;
        // Pages once written stay in memory: when those free exceed a quarter of the arena
        // (and 8 MiB), the arena is laid out again, its free pages given back.
        if self.trim_arena((self.page_owner.len() as u32 / 4).max(TRIM_PAGES)) {
            st.arena_trims += 1;
        }
        st.merges = self.ops.merges - ops.merges;
        st.splits = self.ops.splits - ops.splits;
        st.unmerges = self.ops.unmerges - ops.unmerges;
        st.seconds = start.elapsed().as_secs_f64();
        st
    }
}

/// The most feedback rounds in one update (each renders a feedback frame and loads what it
/// needs): a safety net only. The rounds end by themselves (a round that goes on changed
/// something, and each slice loads and is evicted at most once per update); an update that
/// reaches it is counted ([`Streamer::capped_updates`]) and breaks the invariants.
pub const MAX_FEEDBACK_ROUNDS: u64 = 64;

/// CPU time of the calling thread in seconds (Linux: the first field of
/// `/proc/thread-self/schedstat`, nanoseconds on the CPU; elsewhere 0).
fn thread_cpu_seconds() -> f64 {
    thread_local! {
        // Opened once per thread (the path names the thread that opens it).
        static SCHEDSTAT: Option<File> = File::open("/proc/thread-self/schedstat").ok();
    }
    SCHEDSTAT
        .with(|f| {
            let mut buf = [0u8; 64];
            let n = f.as_ref().and_then(|f| {
                use std::os::unix::fs::FileExt;
                f.read_at(&mut buf, 0).ok()
            })?;
            let text = std::str::from_utf8(&buf[..n]).ok()?;
            text.split_whitespace().next()?.parse::<u64>().ok()
        })
        .map_or(0.0, |ns| ns as f64 * 1e-9)
}

fn read_at(f: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    use std::os::unix::fs::FileExt;
    f.read_exact_at(buf, offset)
}

/// Morton order of two voxels of one level (z the most significant axis of each bit triple, as
/// [`morton`] interleaves), without interleaving: the axis whose coordinates differ in the
/// highest bit decides.
fn cmp_morton(a: [u32; 3], b: [u32; 3]) -> std::cmp::Ordering {
    let less_msb = |x: u32, y: u32| x < y && x < (x ^ y);
    let mut axis = 2;
    let mut best = a[2] ^ b[2];
    for k in [1, 0] {
        let x = a[k] ^ b[k];
        if less_msb(best, x) {
            axis = k;
            best = x;
        }
    }
    a[axis].cmp(&b[axis])
}

/// The far-pointer slot value leading from the descriptor at `desc` to the group at `group`.
fn far_offset(group: u32, desc: u32) -> u32 {
    ((group as i64 - desc as i64) / 2) as i32 as u32
}

/// Parse a byte size: `64MiB`, `512KiB`, `2GiB`, `1000000` (bytes), also `MB`/`KB`/`GB`
/// (decimal).
pub fn parse_bytes(s: &str) -> Option<u64> {
    let s = s.trim();
    let split = s
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let n: f64 = num.parse().ok()?;
    let mult = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kib" => 1024.0,
        "m" | "mib" => 1024.0 * 1024.0,
        "g" | "gib" => 1024.0 * 1024.0 * 1024.0,
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        _ => return None,
    };
    let v = n * mult;
    (1.0..1e13).contains(&v).then_some(v as u64)
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod speed {
    /// Load speed of every slice of a big file (not a check: prints payload MB per second of
    /// loading everything, wall and CPU, one reader thread, then unloading everything).
    /// `ESVO_FILE=... cargo test --release --lib stream::speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn load_every_slice() {
        let Ok(path) = std::env::var("ESVO_FILE") else {
            return;
        };
        let threads = std::env::var("ESVO_THREADS").map_or(1, |t| t.parse().unwrap());
        let opts = super::StreamOptions {
            budget_bytes: 4 << 30,
            io_threads: threads,
            update_seconds: None,
            lod: 1.0,
        };
        let mut s = super::Streamer::open(std::path::Path::new(&path), opts).unwrap();
        let rounds = std::env::var("ESVO_ROUNDS").map_or(3, |t| t.parse().unwrap());
        for _ in 0..rounds {
            let st = s.update(&[]);
            assert_eq!(s.resident_slices().len(), s.slice_count());
            let (arena, trunk, resident) = (s.arena_bytes(), s.trunk_bytes(), s.resident_bytes());
            let t = std::time::Instant::now();
            let n = s.evict_all();
            let evict = t.elapsed().as_secs_f64();
            let mb = st.loaded_bytes as f64 / 1e6;
            let wall = st.io_seconds + st.place_seconds;
            eprintln!(
                "load {} slices, {mb:.0} MB: {:.3} s wall ({:.0} MB/s), {:.3} CPU s ({:.0} MB per CPU s); {} merges, {} splits; arena {:.1} MiB (trunk {:.2} MiB), resident {:.1} MiB; unload {n} in {evict:.3} s",
                st.slices_loaded,
                wall,
                mb / wall,
                st.load_cpu_seconds,
                mb / st.load_cpu_seconds,
                st.merges,
                st.splits,
                arena as f64 / 1048576.0,
                trunk as f64 / 1048576.0,
                resident as f64 / 1048576.0,
            );
        }
    }
}
