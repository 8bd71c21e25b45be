//! Streaming an `.esvo` file under a memory budget (paper §7): the slice directory stays in
//! memory, slices are loaded on demand into one arena of 8 KiB pages, in the order of a score
//! that approximates their effect on the image, and evicted when a better slice needs the room.
//!
//! # What is resident
//! - The **directory** (every slice's place in the hierarchy, without contents).
//! - The **trunk**: blocks of fixed-size sibling-group slots (`relayout::TrunkLayout`: 15 slots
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
//! # The arena
//! One `u32` array of `budget / 8 KiB` pages ([`Streamer::octree`] is an ordinary
//! [`Octree`] over it, which every ray caster reads and `octree::validate` accepts). An ordinary
//! block takes a run of whole pages, first fit; when no run is long enough but enough pages are
//! free, ordinary blocks slide down into the holes (trunk blocks stay), only until a run is long
//! enough, and the trunk's far-pointer slots that lead into a moved block are patched
//! (everything inside a block is block-relative, and nothing leads out of an ordinary block).
//! Pages written by an update are remembered ([`Streamer::take_dirty_pages`]) so a GPU copy
//! updates only those.
//!
//! # Scores
//! Loading slice `s` (node level `M`) refines the level-`M` voxels of its cube into their
//! children. Its score is the projected size in pixels of a level-`M` voxel at the cube's nearest
//! point, divided by the LOD in pixels: about how much detail it adds. Cubes outside the view
//! frustum get a thousandth of that (they still load when memory is plentiful). A camera path
//! scores with the next frame's camera too (prefetching). An update loads the best unloaded
//! slice whose parent is loaded while it fits; when the budget is full it evicts the
//! lowest-scoring evictable slices, but only while their scores are below the candidate's, so
//! every eviction raises the total score.
//!
//! # Reads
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

use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::DVec3;

use crate::octree::block::{BlockRange, Octree};
use crate::octree::file::{self, Header, SliceInfo};
use crate::octree::{PAGE_BYTES, PAGE_DWORDS};
use crate::render::{Camera, RayGen};

mod reader;
mod relayout;
use relayout::NONE;

/// What went wrong while opening or streaming.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct StreamError(pub String);

/// A page that belongs to no block.
const FREE: u32 = u32::MAX;
/// Score offset of the slices the feedback frame needs or uses (above any geometric score).
const FEEDBACK: f32 = 1e6;
/// The feedback frame's resolution divisor.
const FEEDBACK_DIV: u32 = 4;

enum Outcome {
    /// No candidate left.
    Done,
    /// The budget is full and nothing may be evicted for the best candidate.
    Budget,
    /// The update's time budget ran out.
    Time,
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
    }
}

/// A camera as the scores need it, in octree coordinates.
#[derive(Clone, Copy, Debug)]
pub struct View {
    camera: Camera,
    width: u32,
    height: u32,
    eye: DVec3,
    forward: DVec3,
    /// Half the diagonal field of view, radians.
    half_fov: f64,
    /// Pixel size at unit distance.
    pixel_angle: f64,
}

impl View {
    pub fn new(cam: &Camera, t: &crate::octree::transform::Transform, w: u32, h: u32) -> View {
        let gen = RayGen::new(cam, t, w, h);
        let eye = DVec3::from_array(t.to_octree(cam.eye));
        let look = DVec3::from_array(t.to_octree(cam.look_at));
        let tan = (cam.fov.to_radians() * 0.5).tan();
        let aspect = w as f64 / h as f64;
        View {
            camera: *cam,
            width: w,
            height: h,
            eye,
            forward: (look - eye).normalize_or(DVec3::Z),
            half_fov: (tan * (1.0 + aspect * aspect).sqrt()).atan(),
            pixel_angle: gen.pixel_angle as f64,
        }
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
    blocks: Vec<(Kind, relayout::NewBlock)>,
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

/// Resident leaf slices, lowest score first (lazy: entries are checked when popped).
type Leaves = std::collections::BinaryHeap<std::cmp::Reverse<(i32, std::cmp::Reverse<u32>)>>;

/// Slices being read and merged by the readers.
#[derive(Default)]
struct Pending {
    /// Submitted and still wanted (dropped from the read-ahead: no longer listed).
    wanted: std::collections::HashSet<u32>,
    /// Merges submitted and not received.
    in_flight: usize,
}

/// Slices read and merged ahead, by slice id.
type Ahead = std::collections::HashMap<u32, Result<Prepared, String>>;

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
    trunk_layout: relayout::TrunkLayout,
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
    /// Unloading's buffers.
    unload: UnloadBuf,
    /// Pages without an owner.
    free_pages: u32,
    /// No free page lies below this one.
    first_free: u32,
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
        // The arena holds what the budget leaves after the directory.
        let pages = opts.budget_bytes.saturating_sub(directory_bytes) / PAGE_BYTES as u64;
        if pages < 2 || directory_bytes >= opts.budget_bytes {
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
        let octree = shared.octree(vec![0; pages as usize * PAGE_DWORDS]);
        let mut s = Streamer {
            path: path.to_path_buf(),
            header,
            readers: reader::Readers::new(shared.clone(), opts.io_threads),
            shared,
            kinds,
            trunk_layout: relayout::TrunkLayout::new(&kinds),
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
        };
        let mut prep = s.prepare(0).1.map_err(|e| at(&e))?;
        if !s.commit(0, &mut prep) {
            return Err(at(&format!(
                "a memory budget of {} bytes cannot hold the root slice",
                opts.budget_bytes
            )));
        }
        s.ops = BlockOps::default();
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

    /// Bytes resident now: arena pages in use, the directory and the bookkeeping.
    pub fn resident_bytes(&self) -> u64 {
        self.directory_bytes + self.arena_bytes() + self.book_bytes
    }

    /// Bytes of the trunk blocks (part of [`arena_bytes`](Self::arena_bytes)).
    pub fn trunk_bytes(&self) -> u64 {
        self.trunk_blocks.len() as u64 * self.trunk_layout.pages() as u64 * PAGE_BYTES as u64
    }

    /// Trunk group slots in use and free.
    pub fn trunk_slots(&self) -> (u32, u32) {
        let all = self.trunk_blocks.len() as u32 * relayout::TRUNK_SLOTS;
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

    /// Largest [`resident_bytes`](Self::resident_bytes) so far.
    pub fn peak_bytes(&self) -> u64 {
        self.peak_bytes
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

    /// Pages written since the last call (ascending), for copying to a device.
    pub fn take_dirty_pages(&mut self) -> Vec<u32> {
        let out = (0..self.dirty.len() as u32)
            .filter(|&p| self.dirty[p as usize])
            .collect();
        self.dirty.iter_mut().for_each(|d| *d = false);
        out
    }

    /// Check the bookkeeping against the arena (tests call it after every update): the loaded
    /// slices form a tree; every non-trunk block stands for exactly one unloaded slice whose
    /// parent is loaded (that slice's record naming it) or is the final block of a loaded slice;
    /// every trunk descriptor that leads into a block is listed by it and leads into it; pages
    /// are owned by exactly the blocks; the trunk's free group slots are zero and counted; the
    /// byte count (arena pages, directory, bookkeeping) is right and within the budget.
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
                    d >= s && d < s + relayout::TRUNK_NODE_DWORDS as u32
                });
                let w = self.octree.words[d as usize];
                let target = self.octree.child_group(d);
                if !in_trunk || w & FAR_BIT == 0 || target < start || target >= end {
                    return Err(format!(
                        "block {id}: the trunk descriptor at {d} does not lead into it"
                    ));
                }
            }
        }
        if owned != self.page_owner {
            return Err("page owners differ from the blocks".into());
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
        if used + self.trunk_free.len() != self.trunk_blocks.len() * relayout::TRUNK_SLOTS as usize
        {
            return Err(format!(
                "trunk: {used} slots used + {} free != {} slots",
                self.trunk_free.len(),
                self.trunk_blocks.len() * relayout::TRUNK_SLOTS as usize
            ));
        }
        for &g in &self.trunk_free {
            if self.octree.words[g as usize..(g + relayout::TRUNK_SLOT_DWORDS) as usize]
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
        Ok(())
    }

    fn score(&self, id: usize, views: &[View]) -> f32 {
        let si = &self.shared.slices[id];
        let cube = (-(si.cube_level as f64)).exp2();
        let lo =
            DVec3::new(si.cube[0] as f64, si.cube[1] as f64, si.cube[2] as f64) * cube + DVec3::ONE;
        let hi = lo + DVec3::splat(cube);
        let voxel = (-(si.node_level as f64)).exp2();
        let lod = (self.opts.lod as f64).max(1.0);
        let mut best = 0f64;
        for v in views {
            let near = v.eye.clamp(lo, hi);
            let dist = near.distance(v.eye);
            let mut s = voxel / (dist.max(voxel * 0.25) * v.pixel_angle) / lod;
            let c = (lo + hi) * 0.5;
            let to = c - v.eye;
            let len = to.length();
            let radius = cube * 0.87;
            if len > radius {
                let angle = (to.dot(v.forward) / len).clamp(-1.0, 1.0).acos();
                if angle - (radius / len).asin() > v.half_fov {
                    s *= 1e-3;
                }
            }
            best = best.max(s);
        }
        best as f32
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
        loop {
            let mut needed = std::collections::HashMap::new();
            if !fill {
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
            match self.load_best(&mut st, &mut cache, start, min) {
                Outcome::Time => break,
                Outcome::Budget => {
                    st.converged = true;
                    break;
                }
                Outcome::Done if fill => {
                    st.converged = true;
                    break;
                }
                Outcome::Done => {
                    // Needed slices that all failed: nothing more to learn from feedback.
                    if st.slices_loaded + st.slices_evicted == before {
                        fill = true;
                    }
                }
            }
        }
        self.ahead = cache;
        st.merges = self.ops.merges - ops.merges;
        st.splits = self.ops.splits - ops.splits;
        st.unmerges = self.ops.unmerges - ops.unmerges;
        st.seconds = start.elapsed().as_secs_f64();
        st
    }

    /// The slices a coarse frame of `v` needs (unloaded, refining a visible voxel coarser than
    /// the footprint) and uses (resident, on the path to a visible voxel), with their weights.
    fn feedback(
        &self,
        v: &View,
    ) -> (
        std::collections::HashMap<u32, f32>,
        std::collections::HashMap<u32, f32>,
    ) {
        let fw = (v.width / FEEDBACK_DIV).max(1);
        let fh = (v.height / FEEDBACK_DIV).max(1);
        let ratio = v.width as f32 / fw as f32;
        let ro = crate::render::RenderOptions {
            width: fw,
            height: fh,
            camera: v.camera,
            backend: crate::render::Backend::Cpu,
            beam: false,
            contours: true,
            lod: self.opts.lod / ratio,
        };
        let frame = crate::render::render(&self.octree, &ro);
        let footprint = v.pixel_angle as f32 * self.opts.lod;
        let mut needed = std::collections::HashMap::new();
        let mut used = std::collections::HashMap::new();
        for hit in frame.hits.iter().flatten() {
            let size = (-(hit.level as f32)).exp2();
            let over = (size / (hit.t * footprint)).min(64.0);
            let coord = |l: u32| -> [u32; 3] {
                hit.pos
                    .to_array()
                    .map(|p| (((p as f64 - 1.0) * (l as f64).exp2()) as u32).min((1 << l) - 1))
            };
            let mut s = 0u32;
            loop {
                *used.entry(s).or_insert(0.0) += 2.0;
                let si = &self.shared.slices[s as usize];
                if si.node_level >= hit.level || si.child_count == 0 {
                    break;
                }
                let cl = self.shared.slices[si.first_child as usize].cube_level;
                let key = coord(cl);
                let kids = &self.shared.slices
                    [si.first_child as usize..(si.first_child + si.child_count) as usize];
                let found = kids.binary_search_by(|c| cmp_morton(c.cube, key));
                let Ok(k) = found else { break };
                let c = si.first_child + k as u32;
                if self.resident[c as usize].is_none() {
                    if self.shared.slices[c as usize].node_level == hit.level && over > 1.0 {
                        *needed.entry(c).or_insert(0.0) += over;
                    }
                    break;
                }
                s = c;
            }
        }
        (needed, used)
    }

    /// Place candidates (unloaded, not failed, parent resident, score ≥ `min`) best first,
    /// evicting lower-scoring leaf slices when the budget is full.
    fn load_best(
        &mut self,
        st: &mut UpdateStats,
        cache: &mut Ahead,
        start: Instant,
        min: f32,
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
        let mut pending = Pending::default();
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
                if self.is_candidate(c, min) && !best.contains(&c) {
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
                // A slice that cannot fit and has nothing to evict for it is not read (or
                // placed: whether it was read ahead changes nothing): its block takes at
                // least its payload less the split bits.
                let parent = self.shared.slices[id as usize].parent;
                let Some(v) = self.victim(&mut leaves, parent, self.scores[id as usize]) else {
                    break Outcome::Budget;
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
            while !cache.contains_key(&id) {
                self.receive(&mut pending, cache, st, id);
            }
            st.io_seconds += t0.elapsed().as_secs_f64();
            let mut prep = cache.remove(&id).expect("prepared");
            let bytes = self.shared.slices[id as usize].len as u64;
            let parent = self.shared.slices[id as usize].parent;
            let score = self.scores[id as usize];
            let t_place = Instant::now();
            let cpu_place = thread_cpu_seconds();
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
                        // (never the new slice's parent), or stop.
                        let victim = self.victim(&mut leaves, parent, score);
                        let Some(v) = victim.filter(|&v| self.evict(v)) else {
                            // Not placed: keep it for a later update.
                            if let Ok(p) = std::mem::replace(&mut prep, Err(String::new())) {
                                cache.insert(id, Ok(p));
                            }
                            break Some(Outcome::Budget);
                        };
                        st.slices_evicted += 1;
                        let vp = self.shared.slices[v as usize].parent;
                        if vp != 0
                            && self.resident[vp as usize]
                                .as_ref()
                                .is_some_and(|r| r.children_loaded == 0)
                        {
                            leaves.push(Reverse((key(self.scores[vp as usize]), Reverse(vp))));
                        }
                        if self.is_candidate(v, min) {
                            frontier.push((key(self.scores[v as usize]), Reverse(v)));
                        }
                    }
                    Err(e) => {
                        self.fail(id, e);
                        break None;
                    }
                }
            };
            st.place_seconds += t_place.elapsed().as_secs_f64();
            st.load_cpu_seconds += thread_cpu_seconds() - cpu_place;
            st.blocks_moved += std::mem::take(&mut self.moved);
            if let Some(o) = outcome {
                break o;
            }
        };
        // What is still being read is kept for the next update.
        let t0 = Instant::now();
        while pending.in_flight > 0 {
            self.receive(&mut pending, cache, st, NONE);
        }
        st.io_seconds += t0.elapsed().as_secs_f64();
        outcome
    }

    /// Wait for the next merge of the readers (this thread merges slice `next` meanwhile if
    /// no reader has taken it) and keep it, unless it is no longer wanted.
    fn receive(
        &mut self,
        pending: &mut Pending,
        cache: &mut Ahead,
        st: &mut UpdateStats,
        next: u32,
    ) {
        let d = self
            .readers
            .recv(next)
            .expect("a reader for every slice submitted");
        pending.in_flight -= 1;
        st.io_bytes += d.read;
        st.load_cpu_seconds += d.cpu;
        if pending.wanted.remove(&d.id) {
            cache.insert(d.id, d.result);
        }
    }

    /// About the least resident bytes loading slice `c` adds: its blocks grow by at least its
    /// payload less the split bits (less a page for the rounding of the pages it frees).
    fn least_bytes(&self, c: u32) -> u64 {
        let si = &self.shared.slices[c as usize];
        let words = (si.len as usize / 4).saturating_sub(si.node_count.div_ceil(32) as usize);
        (words / PAGE_DWORDS).saturating_sub(1) as u64 * PAGE_BYTES as u64
    }

    /// Pop the lowest-scoring evictable leaf slice if it scores below `score` and is not
    /// `parent` (which stays, as does everything scoring higher).
    fn victim(&self, leaves: &mut Leaves, parent: u32, score: f32) -> Option<u32> {
        let mut victim = None;
        let mut kept = Vec::new();
        while let Some(std::cmp::Reverse((k, std::cmp::Reverse(v)))) = leaves.pop() {
            let valid = self.resident[v as usize]
                .as_ref()
                .is_some_and(|r| r.children_loaded == 0);
            if !valid {
                continue;
            }
            if v == parent {
                kept.push(std::cmp::Reverse((k, std::cmp::Reverse(v))));
                continue;
            }
            if self.scores[v as usize] < score {
                victim = Some(v);
            } else {
                kept.push(std::cmp::Reverse((k, std::cmp::Reverse(v))));
            }
            break;
        }
        leaves.extend(kept);
        victim
    }

    fn is_candidate(&self, c: u32, min: f32) -> bool {
        let si = &self.shared.slices[c as usize];
        self.resident[c as usize].is_none()
            && self.failed[c as usize].is_none()
            && self.resident[si.parent as usize].is_some()
            && self.scores[c as usize] >= min
    }

    /// Evict every slice but the root (the arena returns to its first state).
    pub fn evict_all(&mut self) -> u64 {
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

    fn fail(&mut self, id: u32, why: String) {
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
}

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

const FAR_BIT: u32 = 1 << 16;

/// Pages of a block of `dwords` words.
fn pages_of(dwords: usize) -> u32 {
    dwords.div_ceil(PAGE_DWORDS).max(1) as u32
}

/// Reusable buffers of unloading (on the updating thread).
#[derive(Default)]
struct UnloadBuf {
    groups: Vec<relayout::Group>,
    members: Vec<u32>,
    scratch: relayout::Scratch,
    block: relayout::NewBlock,
}

impl Streamer {
    /// The job of loading slice `id` (unloaded, its parent loaded): a copy of its block and
    /// its cube voxel's masks.
    fn job(&self, id: u32) -> reader::Job {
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
    fn prepare(&self, id: u32) -> (u64, Result<Prepared, String>) {
        let d = self.shared.run(self.job(id));
        (d.read, d.result)
    }

    /// Recount the bookkeeping bytes: block records, the loaded slices' trunk slot lists, the
    /// trunk's free list.
    fn recount_book(&mut self) {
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

    fn new_rec(&mut self, rec: BlockRec) -> u32 {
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
    fn list_block(&mut self, rec: u32, node_end: u32, len: u32) {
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
    fn free_block(&mut self, rec: u32) {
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

    /// Write a block's words at `base` and clear the rest of its `pages` pages.
    fn put_words(&mut self, base: usize, pages: u32, words: &[u32]) {
        let w = &mut self.octree.words[base..base + pages as usize * PAGE_DWORDS];
        w[..words.len()].copy_from_slice(words);
        w[words.len()..].fill(0);
    }

    /// Point the trunk descriptor at `desc` (non-leaf mask set) to the group at `target`.
    fn link(&mut self, desc: u32, target: u32) {
        let w = &mut self.octree.words;
        let d = desc as usize;
        w[d] = (w[d] & 0xffff) | (relayout::TRUNK_FAR / 2) << 17 | FAR_BIT;
        let slot = relayout::trunk_slot(desc) as usize;
        w[slot] = far_offset(target, desc);
        self.dirty[d / PAGE_DWORDS] = true;
        self.dirty[slot / PAGE_DWORDS] = true;
    }

    /// Set the non-leaf mask of the trunk descriptor at `desc`; without non-leaf children its
    /// pointer and slot are cleared.
    fn set_nonleaf(&mut self, desc: u32, nonleaf: u8) {
        let w = &mut self.octree.words;
        let d = desc as usize;
        w[d] = (w[d] & !0xff) | nonleaf as u32;
        if nonleaf == 0 {
            w[d] &= 0xff00;
            w[relayout::trunk_slot(desc) as usize] = 0;
        }
        self.dirty[d / PAGE_DWORDS] = true;
    }

    /// Add a trunk block below the lowest one (compacting when ordinary blocks lie there).
    fn add_trunk_block(&mut self) -> bool {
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
            relayout::TRUNK_NODE_DWORDS as u32,
            self.trunk_layout.dwords as u32,
        );
        self.trunk_blocks.push(rec);
        let slots = (0..relayout::TRUNK_SLOTS)
            .map(|s| (base + 2 + relayout::TRUNK_SLOT_DWORDS as usize * s as usize) as u32);
        self.trunk_free.splice(0..0, slots);
        true
    }

    /// The trunk block holding the group slot at `addr`: (its start, slot index).
    fn trunk_slot_of(&self, addr: u32) -> (usize, u32) {
        let base = addr as usize & !(PAGE_DWORDS - 1);
        (base, (addr - base as u32 - 2) / relayout::TRUNK_SLOT_DWORDS)
    }

    /// Take the highest free trunk group slot and write `g` into it.
    fn put_trunk_group(&mut self, g: &relayout::Group, src: &[u32]) -> u32 {
        let addr = self.trunk_free.pop().expect("a free trunk slot");
        let (base, slot) = self.trunk_slot_of(addr);
        self.trunk_layout
            .write(&mut self.octree.words, base, slot, g, src, &self.kinds);
        self.dirty_trunk(base);
        addr
    }

    /// Free the trunk group slot at `addr` (zeroed).
    fn free_trunk_group(&mut self, addr: u32) {
        let (base, slot) = self.trunk_slot_of(addr);
        self.trunk_layout
            .clear(&mut self.octree.words, base, slot, &self.kinds);
        self.dirty_trunk(base);
        let at = self.trunk_free.partition_point(|&a| a < addr);
        self.trunk_free.insert(at, addr);
    }

    fn dirty_trunk(&mut self, base: usize) {
        let p = base / PAGE_DWORDS;
        for d in &mut self.dirty[p..p + self.trunk_layout.pages() as usize] {
            *d = true;
        }
    }

    /// Free the lowest trunk blocks while all their slots are free (never the last one).
    fn shrink_trunk(&mut self) {
        while self.trunk_blocks.len() > 1 {
            let rec = *self.trunk_blocks.last().expect("trunk");
            let base = self.recs[rec as usize].as_ref().expect("trunk").page * PAGE_DWORDS as u32;
            let n = relayout::TRUNK_SLOTS as usize;
            let empty = self.trunk_free.len() >= n
                && self.trunk_free[n - 1] < base + relayout::TRUNK_NODE_DWORDS as u32
                && self.trunk_free[0] >= base;
            if !empty {
                break;
            }
            self.trunk_free.drain(..n);
            self.trunk_blocks.pop();
            self.free_block(rec);
        }
    }

    /// Place a prepared load: `false` when it does not fit the budget or the arena (then
    /// nothing changed). Frees the slice's block, writes the new trunk groups, places the new
    /// blocks and links them from the trunk.
    fn commit(&mut self, id: u32, prep: &mut Prepared) -> bool {
        let si = self.shared.slices[id as usize];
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
            .div_ceil(relayout::TRUNK_SLOTS);
        let tpages = new_tblocks * self.trunk_layout.pages();
        let new_book: u64 = prep
            .blocks
            .iter()
            .map(|(_, b)| rec_bytes(b.roots.len()))
            .sum::<u64>()
            + new_tblocks as u64 * (rec_bytes(0) + 4 * relayout::TRUNK_SLOTS as u64);
        let used_pages = self.page_owner.len() as u64 - self.free_pages as u64;
        let after = self.directory_bytes
            + (used_pages + new_pages as u64 + tpages as u64 - old_pages as u64)
                * PAGE_BYTES as u64
            + self.book_bytes
            + new_book
            - old_book;
        if after > self.opts.budget_bytes || self.free_pages + old_pages < new_pages + tpages {
            return false;
        }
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
                self.link(relayout::trunk_desc(addr[g.parent as usize], g.rank), a);
            }
        }
        prep.trunk = trunk;
        let mut final_block = NONE;
        for kid in si.first_child..si.first_child + si.child_count {
            self.frontier[kid as usize] = NONE;
            self.cube_desc[kid as usize] = match &prep.kid_desc {
                Some(d) => match d[(kid - si.first_child) as usize] {
                    (NONE, _) => NONE,
                    (t, r) => relayout::trunk_desc(addr[t as usize], r),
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
                        relayout::trunk_desc(addr[p as usize], r)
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

    /// Give pages `page..page + n` to block `rec` (they were free).
    fn take_pages(&mut self, page: u32, n: u32, rec: u32) {
        for p in page..page + n {
            debug_assert_eq!(self.page_owner[p as usize], FREE);
            self.page_owner[p as usize] = rec;
            self.dirty[p as usize] = true;
        }
        self.free_pages -= n;
    }

    /// Free pages `page..page + n`.
    fn free_pages_at(&mut self, page: u32, n: u32) {
        for p in page..page + n {
            self.page_owner[p as usize] = FREE;
            self.dirty[p as usize] = true;
        }
        self.free_pages += n;
        self.first_free = self.first_free.min(page);
    }

    /// Unload slice `id` (loaded, no child loaded): the blocks of its children, its final
    /// block and its trunk groups become its block again, without its level. `false` (nothing
    /// changed) when that block would not fit.
    fn evict(&mut self, id: u32) -> bool {
        let mut u = std::mem::take(&mut self.unload);
        let done = self.unload_with(id, &mut u);
        self.unload = u;
        done
    }

    fn unload_with(&mut self, id: u32, u: &mut UnloadBuf) -> bool {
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
            && relayout::write_block(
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
        let after = self.directory_bytes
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

    /// Slide every ordinary block down to close the holes (allocation does this lazily, only
    /// as far as it needs; trunk blocks stay); returns the blocks moved.
    pub fn compact(&mut self) -> u64 {
        self.slide_down(None);
        std::mem::take(&mut self.moved)
    }

    /// First run of `pages` free pages, compacting when the free pages are scattered.
    fn allocate(&mut self, pages: u32) -> Option<u32> {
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
    fn open_run(&mut self, pages: u32) -> Option<u32> {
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
    fn slide_down(&mut self, until: Option<u32>) -> Option<u32> {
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
    fn free_run(&mut self, pages: u32) -> Option<u32> {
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
    fn move_block(&mut self, rec: u32, to: u32) {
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
            let slot = relayout::trunk_slot(d) as usize;
            let w = &mut self.octree.words;
            w[slot] = (w[slot] as i32).wrapping_sub((delta / 2) as i32) as u32;
            self.dirty[slot / PAGE_DWORDS] = true;
        }
        self.recs[rec as usize].as_mut().expect("block").roots = roots;
        self.moved += 1;
    }
}

/// A camera per frame: a JSON list of cameras, or `{"keyframes": [...], "frames": N}` whose
/// eye, look-at, up and field of view are interpolated linearly into N frames.
pub fn read_path(path: &Path) -> Result<Vec<Camera>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let at = |e: String| format!("{}: {e}", path.display());
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| at(e.to_string()))?;
    let parse = |v: &serde_json::Value| -> Result<Vec<Camera>, String> {
        serde_json::from_value::<Vec<Camera>>(v.clone())
            .map_err(|e| at(format!("expected a list of cameras: {e}")))
    };
    let cams = if v.is_array() {
        parse(&v)?
    } else {
        let keys = parse(&v["keyframes"])?;
        let frames = v["frames"]
            .as_u64()
            .filter(|&n| (1..=1_000_000).contains(&n))
            .ok_or_else(|| at("\"frames\": expected a frame count 1..=1000000".into()))?;
        if keys.is_empty() {
            return Err(at("no keyframes".into()));
        }
        (0..frames)
            .map(|f| {
                let x = if frames == 1 {
                    0.0
                } else {
                    f as f64 * (keys.len() - 1) as f64 / (frames - 1) as f64
                };
                let i = (x.floor() as usize).min(keys.len() - 1);
                let j = (i + 1).min(keys.len() - 1);
                let t = x - i as f64;
                let lerp =
                    |a: [f64; 3], b: [f64; 3]| std::array::from_fn(|k| a[k] + (b[k] - a[k]) * t);
                Camera {
                    eye: lerp(keys[i].eye, keys[j].eye),
                    look_at: lerp(keys[i].look_at, keys[j].look_at),
                    up: lerp(keys[i].up, keys[j].up),
                    fov: keys[i].fov + (keys[j].fov - keys[i].fov) * t,
                }
            })
            .collect()
    };
    if cams.is_empty() {
        return Err(at("no cameras".into()));
    }
    for (i, c) in cams.iter().enumerate() {
        c.check().map_err(|e| at(format!("camera {i}: {e}")))?;
    }
    Ok(cams)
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
mod tests {
    use super::*;
    use crate::octree::AttributeKind;
    use crate::shapes::{generate, ShapeOptions, Sphere};

    fn sphere(dir: &Path, attributes: AttributeKind, uniform: bool, slice_bytes: usize) -> PathBuf {
        let mut tree = generate(
            &Sphere {
                center: glam::DVec3::splat(0.5),
                radius: 0.4,
            },
            ShapeOptions {
                levels: 9,
                attributes,
                contours: attributes != AttributeKind::None,
                stop_level: Some(9),
            },
        );
        if uniform {
            tree.make_uniform([200, 120, 40, 255]);
        }
        let t = crate::octree::transform::Transform::default();
        let bytes = crate::octree::file::encode_with_slice_bytes(&tree, t, slice_bytes).unwrap();
        let path = dir.join(format!(
            "{}-{uniform}-{slice_bytes}.esvo",
            attributes.name()
        ));
        std::fs::write(&path, &bytes).unwrap();
        path
    }

    fn opts(budget: u64) -> StreamOptions {
        StreamOptions {
            budget_bytes: budget,
            io_threads: 1,
            update_seconds: None,
            lod: 1.0,
        }
    }

    /// The words of the trunk blocks, and of every other block (block-relative), sorted.
    /// (The far-pointer slots of the trunk that lead into other blocks hold the target's
    /// block-relative address: blocks may land elsewhere.)
    fn snapshot(s: &Streamer) -> (Vec<u32>, Vec<Vec<u32>>) {
        let mut words = s.octree.words.clone();
        for b in s.recs.iter().flatten() {
            for &d in &b.roots {
                let target = s.octree.child_group(d);
                words[relayout::trunk_slot(d) as usize] =
                    (target - b.page * PAGE_DWORDS as u32) | 1 << 31;
            }
        }
        let mut trunk = Vec::new();
        let mut others = Vec::new();
        for b in s.recs.iter().flatten() {
            let w = &words[b.page as usize * PAGE_DWORDS..][..b.pages as usize * PAGE_DWORDS];
            match b.kind {
                Kind::Trunk => trunk.extend_from_slice(w),
                _ => others.push(w.to_vec()),
            }
        }
        others.sort();
        (trunk, others)
    }

    fn load(s: &mut Streamer, id: u32) -> bool {
        let mut p = s.prepare(id).1.unwrap();
        s.commit(id, &mut p)
    }

    #[test]
    fn fully_loaded_streams_are_the_file_tree_for_every_attribute_kind() {
        let dir = tempfile::tempdir().unwrap();
        let mut ops = BlockOps::default();
        for (attributes, uniform, slice_bytes) in [
            (AttributeKind::Dxt, false, 4 << 10),
            (AttributeKind::Raw, false, 4 << 10),
            (AttributeKind::None, false, 4 << 10),
            (AttributeKind::Dxt, false, 64 << 10),
            (AttributeKind::Raw, true, 4 << 10),
            (AttributeKind::Dxt, true, 4 << 10),
        ] {
            let path = sphere(dir.path(), attributes, uniform, slice_bytes);
            let f = crate::octree::file::read(&path).unwrap();
            let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
            s.update(&[]);
            s.check_invariants().unwrap();
            assert_eq!(s.resident_slices().len(), s.slice_count());
            crate::octree::validate::validate(s.octree()).unwrap();
            let got = s.octree().to_tree();
            let want = crate::octree::layout(&f.tree, f.header.transform)
                .unwrap()
                .to_tree();
            assert!(
                got == want,
                "{attributes:?} uniform {uniform}: trees differ"
            );
            let o = s.block_ops();
            ops.merges += o.merges;
            ops.splits += o.splits;
            // Evict everything: back to the root slice's state.
            let first = {
                let t = Streamer::open(&path, opts(64 << 20)).unwrap();
                t.check_invariants().unwrap();
                snapshot(&t)
            };
            s.evict_all();
            s.check_invariants().unwrap();
            assert!(snapshot(&s) == first, "{attributes:?}: evicting everything");
        }
        assert!(ops.merges > 20 && ops.splits > 2, "{ops:?}");
    }

    #[test]
    fn unloading_a_slice_reverses_its_load() {
        let dir = tempfile::tempdir().unwrap();
        for attributes in [AttributeKind::Dxt, AttributeKind::Raw] {
            let path = sphere(dir.path(), attributes, false, 4 << 10);
            let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
            let (mut splits, mut tested) = (0, 0);
            // Load slices in id order (breadth first: parents first); around each load,
            // unload and reload it.
            for id in 1..s.slice_count() as u32 {
                if s.resident[s.shared.slices[id as usize].parent as usize].is_none() {
                    continue;
                }
                let before = snapshot(&s);
                let frame_before = s.octree().to_tree();
                let ops = s.block_ops();
                assert!(load(&mut s, id));
                s.check_invariants().unwrap();
                crate::octree::validate::validate(s.octree()).unwrap();
                splits += (s.block_ops().splits > ops.splits) as u32;
                let after = snapshot(&s);
                assert!(s.evict(id));
                s.check_invariants().unwrap();
                let now = snapshot(&s);
                if now != before {
                    let si = s.shared.slices[id as usize];
                    eprintln!(
                        "slice {id} {si:?}: trunk same {} blocks {} vs {}",
                        now.0 == before.0,
                        now.1.len(),
                        before.1.len()
                    );
                    for (a, b) in now.1.iter().zip(&before.1) {
                        if a != b {
                            let i = a.iter().zip(b).position(|(x, y)| x != y);
                            eprintln!("len {} vs {}, first diff {i:?}", a.len(), b.len());
                        }
                    }
                }
                assert!(now == before, "{attributes:?} slice {id}: unload");
                assert!(s.octree().to_tree() == frame_before);
                assert!(load(&mut s, id));
                assert!(snapshot(&s) == after, "{attributes:?} slice {id}: reload");
                tested += 1;
            }
            assert!(
                tested > 20 && splits >= 1,
                "{tested} loads, {splits} splits"
            );
        }
    }

    #[test]
    fn the_trunk_reuses_its_free_slots() {
        let dir = tempfile::tempdir().unwrap();
        let path = sphere(dir.path(), AttributeKind::Dxt, false, 4 << 10);
        let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
        s.update(&[]);
        let (used, free) = s.trunk_slots();
        let trunk = s.trunk_bytes();
        assert!(used > 1, "{used} trunk slots");
        for _ in 0..3 {
            s.evict_all();
            s.check_invariants().unwrap();
            let (u, _) = s.trunk_slots();
            assert!(u < used);
            s.update(&[]);
            s.check_invariants().unwrap();
            // The same slots again: nothing grew.
            assert_eq!(s.trunk_slots(), (used, free));
            assert_eq!(s.trunk_bytes(), trunk);
        }
        // A slot freed is the next one taken (the highest free one first).
        let g = relayout::Group {
            k: 1,
            desc: [1, 0, 0, 0, 0, 0, 0, 0],
            from_payload: true,
            ..Default::default()
        };
        let a = s.put_trunk_group(&g, &[0; 64]);
        s.free_trunk_group(a);
        assert_eq!(s.put_trunk_group(&g, &[0; 64]), a);
        s.free_trunk_group(a);
        s.check_invariants().unwrap();
    }
    #[test]
    fn cmp_morton_matches_the_interleaved_key() {
        let mut x = 0x1234_5678u64;
        for level in [1u32, 3, 7, 12, 23] {
            for _ in 0..2000 {
                let mut r = || {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x as u32) & ((1u32 << level) - 1)
                };
                let a = [r(), r(), r()];
                let same = r() % 5 == 0;
                let b = if same { a } else { [r(), r(), r()] };
                let want = crate::octree::slice::morton(level, a)
                    .cmp(&crate::octree::slice::morton(level, b));
                assert_eq!(super::cmp_morton(a, b), want, "{a:?} {b:?}");
            }
        }
    }
}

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
