//! Streaming an `.esvo` file under a memory budget (paper §7): the slice directory stays in
//! memory, slices are loaded on demand into one arena of 8 KiB pages, in the order of a score
//! that approximates their effect on the image, and evicted when a better slice needs the room.
//!
//! # What is resident
//! - The **directory** (every slice's place in the hierarchy, without contents).
//! - One **block per loaded slice** in the [`arena`](Streamer::octree): the child descriptors
//!   of the slice's nodes, their contours and colours/normals, decoded straight from the payload
//!   into the layout of [`layout_slice_block`](crate::octree::block::layout_slice_block) (page
//!   headers, BlockInfo with the slice id, attachments) by `slice::decode_block`. A slice's descriptors whose children can lie in a child
//!   slice have a far-pointer slot; loading that child slice writes the slot and sets the
//!   parent descriptors' non-leaf bits, unloading clears them. Until then those children are
//!   leaves: the region renders at the coarser level, with the coarser voxels' own contours and
//!   attributes.
//! - The slices loaded always form a tree: a slice is loaded only below a loaded parent, and only
//!   slices without loaded children are evicted.
//!
//! # The arena
//! One `u32` array of `budget / 8 KiB` pages ([`Streamer::octree`] is an ordinary
//! [`Octree`] over it, which every ray caster reads). A block takes a run of whole pages,
//! first fit; when no run is long enough but enough pages are free, blocks slide down into the
//! holes, only until a run is long enough, and the far-pointer slots that lead into or out of a
//! moved block are patched (everything inside a block is block-relative). Pages written by an
//! update are remembered ([`Streamer::take_dirty_pages`]) so a GPU copy updates only those.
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
//! Slice payloads are read with positional reads, checked and decoded into their blocks by
//! several threads at once (a batch of the best candidates that fit the free room), then placed
//! one by one in score order, so the result is the same for any thread count. Decoded blocks
//! not placed yet are kept for the next update (at most `2 × io_threads`). A slice that fails
//! its checksum or decoding is reported once and never retried; its region stays at the coarser
//! level.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::DVec3;

use crate::octree::block::{BlockRange, Octree};
use crate::octree::file::{self, Header, SliceInfo};
use crate::octree::{PAGE_BYTES, PAGE_DWORDS};
use crate::render::{Camera, RayGen};

mod slice;
use slice::SliceBlock;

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
    /// Wall time of the read batches: reading, checking and decoding slices into their blocks
    /// on the reader threads.
    pub io_seconds: f64,
    /// Wall time of placing blocks: copying into the arena, linking, evictions and compaction.
    pub place_seconds: f64,
    /// CPU time of the same work (the read batches on every thread they ran on, and the
    /// placing), from `/proc/thread-self/schedstat` (0 where that is not available): the load
    /// rate without the time spent waiting for a busy CPU.
    pub load_cpu_seconds: f64,
    /// Wall time of the feedback frames.
    pub feedback_seconds: f64,
    /// Wall time of the whole update.
    pub seconds: f64,
    /// Blocks moved by compaction.
    pub blocks_moved: u64,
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
    pub fn new(cam: &Camera, t: &crate::octree::block::Transform, w: u32, h: u32) -> View {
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

/// One node (non-leaf voxel) of a resident slice that has a far-pointer slot (its children
/// can come from a child slice): 16 bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct NodeRec {
    /// Bits 0..23: the position (nodes with slots lie above level 22); bits 24..31 of x: the
    /// valid mask; of y: the slot's distance from the descriptor in qwords.
    packed: [u32; 3],
    /// Arena address of its descriptor (block-relative until placed).
    desc: u32,
}

const XYZ_BITS: u32 = 24;

impl NodeRec {
    fn new(xyz: [u32; 3], valid: u8, desc: u32, slot: u32) -> NodeRec {
        debug_assert!(xyz.iter().all(|&c| c < 1 << XYZ_BITS) && slot > desc);
        debug_assert!((slot - desc) / 2 < 256);
        NodeRec {
            packed: [
                xyz[0] | (valid as u32) << XYZ_BITS,
                xyz[1] | ((slot - desc) / 2) << XYZ_BITS,
                xyz[2],
            ],
            desc,
        }
    }
    fn xyz(&self) -> [u32; 3] {
        self.packed.map(|c| c & ((1 << XYZ_BITS) - 1))
    }
    fn valid(&self) -> u8 {
        (self.packed[0] >> XYZ_BITS) as u8
    }
    /// Arena address of its far-pointer slot.
    fn slot(&self) -> u32 {
        self.desc + 2 * (self.packed[1] >> XYZ_BITS)
    }
}

#[derive(Clone, Debug)]
struct Resident {
    /// First page of the block.
    page: u32,
    pages: u32,
    nodes: Vec<NodeRec>,
    children_loaded: u32,
    bytes: u64,
}

fn bookkeeping_bytes(nodes: usize) -> u64 {
    (std::mem::size_of::<Resident>() + nodes * std::mem::size_of::<NodeRec>()) as u64
}

/// A decoded slice whose block is laid out, ready to be placed.
struct Prepared {
    /// Resident bytes it will take.
    bytes: u64,
    pages: u32,
    /// The block (block-relative addresses; links index the parent slice's nodes).
    block: SliceBlock,
}

/// The reusable buffers of one decoding reader.
#[derive(Default)]
struct Worker {
    payload: Vec<u32>,
    scratch: slice::Scratch,
}

/// Resident leaf slices, lowest score first (lazy: entries are checked when popped).
type Leaves = std::collections::BinaryHeap<std::cmp::Reverse<(i32, std::cmp::Reverse<u32>)>>;

/// Slices read and decoded ahead, by slice id (a slice's block depends only on the file).
type Ahead = std::collections::HashMap<u32, Result<Prepared, String>>;

/// An `.esvo` file streamed into a bounded arena.
pub struct Streamer {
    path: PathBuf,
    file: File,
    pub header: Header,
    slices: Vec<SliceInfo>,
    octree: Octree,
    page_owner: Vec<u32>,
    resident: Vec<Option<Resident>>,
    failed: Vec<Option<String>>,
    scores: Vec<f32>,
    opts: StreamOptions,
    directory_bytes: u64,
    used_bytes: u64,
    peak_bytes: u64,
    dirty: Vec<bool>,
    warnings: Vec<String>,
    /// Blocks moved by compaction since the last update step.
    moved: u64,
    /// The reader threads (none for one).
    readers: Option<rayon::ThreadPool>,
    /// Slices read and decoded ahead (at most `2 × io_threads`), kept between updates.
    ahead: Ahead,
    /// Decoding buffers, one per reader at work.
    workers: std::sync::Mutex<Vec<Worker>>,
    /// Block buffers of placed slices, for the next decodes.
    spare: std::sync::Mutex<Vec<Vec<u32>>>,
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
        let directory_bytes = (slices.len() * std::mem::size_of::<SliceInfo>()) as u64
            + (slices.len() * (std::mem::size_of::<Option<Resident>>() + 4 + 24)) as u64;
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
        let mut s = Streamer {
            path: path.to_path_buf(),
            file,
            header,
            slices,
            octree: Octree {
                words: vec![0; pages as usize * PAGE_DWORDS],
                root: None,
                blocks: Vec::new(),
                levels: header.levels,
                attributes: header.attributes,
                has_contours: header.flags & file::FLAG_CONTOURS != 0,
                transform: header.transform,
                uniform_color: header.uniform_color,
            },
            page_owner: vec![FREE; pages as usize],
            resident: vec![None; n],
            failed: vec![None; n],
            scores: vec![0.0; n],
            opts,
            directory_bytes,
            used_bytes: directory_bytes,
            peak_bytes: directory_bytes,
            dirty: vec![false; pages as usize],
            warnings: Vec::new(),
            moved: 0,
            readers: (opts.io_threads > 1)
                .then(|| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(opts.io_threads)
                        .thread_name(|i| format!("esvo-read-{i}"))
                        .build()
                        .ok()
                })
                .flatten(),
            ahead: Ahead::new(),
            workers: Default::default(),
            spare: Default::default(),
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
        Ok(s)
    }

    /// The resident octree: every ray caster can trace it as it is.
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
        self.used_bytes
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
        self.slices.len()
    }

    /// Slices resident now.
    pub fn resident_slices(&self) -> Vec<u32> {
        (0..self.slices.len() as u32)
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

    /// Check the bookkeeping against the arena: every resident slice's parent resident, its
    /// pages owned by it and nobody else, the byte count, the budget (tests call it after every
    /// update).
    pub fn check_invariants(&self) -> Result<(), String> {
        let mut owned = vec![FREE; self.page_owner.len()];
        let mut bytes = self.directory_bytes;
        let mut children = vec![0u32; self.slices.len()];
        for (i, r) in self.resident.iter().enumerate() {
            let Some(r) = r else { continue };
            let p = self.slices[i].parent;
            if i > 0 {
                if self.resident.get(p as usize).is_none_or(|x| x.is_none()) {
                    return Err(format!("slice {i} resident without its parent {p}"));
                }
                children[p as usize] += 1;
            }
            for pg in r.page..r.page + r.pages {
                if owned[pg as usize] != FREE {
                    return Err(format!("page {pg} owned twice"));
                }
                owned[pg as usize] = i as u32;
            }
            bytes += r.bytes;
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
        if owned != self.page_owner {
            return Err("page owners differ from the resident blocks".into());
        }
        let free = owned.iter().filter(|&&o| o == FREE).count() as u32;
        if free != self.free_pages || owned[..self.first_free as usize].contains(&FREE) {
            return Err(format!(
                "free page count {} (counted {free}) or first free page {} wrong",
                self.free_pages, self.first_free
            ));
        }
        if bytes != self.used_bytes {
            return Err(format!("resident bytes {} != {bytes}", self.used_bytes));
        }
        if self.used_bytes > self.opts.budget_bytes {
            return Err(format!(
                "resident {} bytes over the budget of {}",
                self.used_bytes, self.opts.budget_bytes
            ));
        }
        if !self
            .octree
            .blocks
            .windows(2)
            .all(|w| w[0].start < w[1].start)
        {
            return Err("block list not in address order".into());
        }
        Ok(())
    }

    fn score(&self, id: usize, views: &[View]) -> f32 {
        let si = &self.slices[id];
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
        let geometric: Vec<f32> = (0..self.slices.len())
            .map(|i| self.score(i, views) * 1e-3)
            .collect();
        // Slices read and decoded ahead (kept for the next update: they depend on the file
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
                let si = &self.slices[s as usize];
                if si.node_level >= hit.level || si.child_count == 0 {
                    break;
                }
                let cl = self.slices[si.first_child as usize].cube_level;
                let key = coord(cl);
                let kids = &self.slices
                    [si.first_child as usize..(si.first_child + si.child_count) as usize];
                let found = kids.binary_search_by(|c| cmp_morton(c.cube, key));
                let Ok(k) = found else { break };
                let c = si.first_child + k as u32;
                if self.resident[c as usize].is_none() {
                    if self.slices[c as usize].node_level == hit.level && over > 1.0 {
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
        // Best first: always place the best candidate next; read the next few candidates
        // ahead on several threads meanwhile. The placement order, and so the result, does not
        // depend on the thread count. Both heaps are lazy: entries are checked when popped.
        let key = |s: f32| s.to_bits() as i32 ^ ((s.to_bits() as i32 >> 31) as u32 >> 1) as i32;
        let ahead = 2 * self.opts.io_threads.max(1);
        let mut frontier: BinaryHeap<(i32, Reverse<u32>)> = BinaryHeap::new();
        let mut leaves: Leaves = BinaryHeap::new();
        for (i, r) in self.resident.iter().enumerate() {
            let Some(r) = r else { continue };
            let si = &self.slices[i];
            for c in si.first_child..si.first_child + si.child_count {
                if self.is_candidate(c, min) {
                    frontier.push((key(self.scores[c as usize]), Reverse(c)));
                }
            }
            if i > 0 && r.children_loaded == 0 {
                leaves.push(Reverse((key(self.scores[i]), Reverse(i as u32))));
            }
        }
        loop {
            if let Some(limit) = self.opts.update_seconds {
                if start.elapsed().as_secs_f64() > limit {
                    return Outcome::Time;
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
                return Outcome::Done;
            };
            for &c in &best[1..] {
                frontier.push((key(self.scores[c as usize]), Reverse(c)));
            }
            if !cache.contains_key(&id) {
                // A slice that cannot fit and has nothing to evict for it is not read: its
                // block takes at least its payload less the split bits.
                let room = self.opts.budget_bytes - self.used_bytes;
                if self.least_bytes(id) > room {
                    let parent = self.slices[id as usize].parent;
                    let Some(v) = self.victim(&mut leaves, parent, self.scores[id as usize]) else {
                        return Outcome::Budget;
                    };
                    leaves.push(Reverse((key(self.scores[v as usize]), Reverse(v))));
                }
                // Read ahead only what fits the free room (beyond it every placement evicts,
                // and what lies further down the list would rarely be placed).
                let mut want = vec![id];
                let mut sum = self.least_bytes(id);
                for &c in &best[1..] {
                    if !cache.contains_key(&c) {
                        sum += self.least_bytes(c);
                        if sum > room {
                            break;
                        }
                        want.push(c);
                    }
                }
                // Room for the batch: drop the lowest-scoring of what is no longer among the
                // best, only as many as needed.
                let excess = (cache.len() + want.len()).saturating_sub(ahead);
                if excess > 0 {
                    let mut stale: Vec<(i32, u32)> = cache
                        .keys()
                        .filter(|c| !best.contains(c))
                        .map(|&c| (key(self.scores[c as usize]), c))
                        .collect();
                    stale.sort_unstable();
                    for &(_, c) in &stale[..excess] {
                        if let Some(Ok(p)) = cache.remove(&c) {
                            self.recycle(p.block.words);
                        }
                    }
                }
                let t0 = Instant::now();
                let got = self.prepare_batch(&want);
                st.io_seconds += t0.elapsed().as_secs_f64();
                for (c, (read, cpu, r)) in want.into_iter().zip(got) {
                    st.io_bytes += read;
                    st.load_cpu_seconds += cpu;
                    cache.insert(c, r);
                }
            }
            let mut prep = cache.remove(&id).expect("prepared");
            let bytes = self.slices[id as usize].len as u64;
            let parent = self.slices[id as usize].parent;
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
                        let si = self.slices[id as usize];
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
                        let Some(v) = self.victim(&mut leaves, parent, score) else {
                            // Not placed: keep it for a later update.
                            if let Ok(p) = std::mem::replace(&mut prep, Err(String::new())) {
                                cache.insert(id, Ok(p));
                            }
                            break Some(Outcome::Budget);
                        };
                        self.evict(v);
                        st.slices_evicted += 1;
                        let vp = self.slices[v as usize].parent;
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
                return o;
            }
        }
    }

    /// A lower bound of the resident bytes slice `c` takes: its block holds at least its
    /// payload less the split bits.
    fn least_bytes(&self, c: u32) -> u64 {
        let si = &self.slices[c as usize];
        let words = (si.len as usize / 4).saturating_sub(si.node_count.div_ceil(32) as usize);
        words.div_ceil(PAGE_DWORDS).max(1) as u64 * PAGE_BYTES as u64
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
        let si = &self.slices[c as usize];
        self.resident[c as usize].is_none()
            && self.failed[c as usize].is_none()
            && self.resident[si.parent as usize].is_some()
            && self.scores[c as usize] >= min
    }

    /// Evict every slice but the root (the arena returns to its first state).
    pub fn evict_all(&mut self) -> u64 {
        let mut n = 0;
        loop {
            let leaves: Vec<u32> = (1..self.slices.len() as u32)
                .filter(|&i| {
                    self.resident[i as usize]
                        .as_ref()
                        .is_some_and(|r| r.children_loaded == 0)
                })
                .collect();
            if leaves.is_empty() {
                return n;
            }
            for i in leaves.into_iter().rev() {
                self.evict(i);
                n += 1;
            }
        }
    }

    fn fail(&mut self, id: u32, why: String) {
        let si = &self.slices[id as usize];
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

    /// Read and decode slices on the reader threads.
    fn prepare_batch(&self, ids: &[u32]) -> Vec<(u64, f64, Result<Prepared, String>)> {
        match &self.readers {
            Some(pool) if ids.len() > 1 => {
                use rayon::prelude::*;
                pool.install(|| {
                    ids.par_iter()
                        .with_max_len(1)
                        .map(|&i| self.timed_prepare(i))
                        .collect()
                })
            }
            _ => ids.iter().map(|&i| self.timed_prepare(i)).collect(),
        }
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

const DESC_CHILD_BITS: u32 = 0xffff_0000 | 0xff;
const FAR_BIT: u32 = 1 << 16;

impl Streamer {
    /// [`Self::prepare`] and the CPU time it took.
    fn timed_prepare(&self, id: u32) -> (u64, f64, Result<Prepared, String>) {
        let t = thread_cpu_seconds();
        let (read, r) = self.prepare(id);
        (read, thread_cpu_seconds() - t, r)
    }

    /// Read slice `id` and decode it straight into its block (not placed yet: see
    /// [`Self::commit`]); runs in the reader threads. Returns the bytes read too.
    fn prepare(&self, id: u32) -> (u64, Result<Prepared, String>) {
        let si = self.slices[id as usize];
        let mut worker = self
            .workers
            .lock()
            .expect("workers")
            .pop()
            .unwrap_or_default();
        // The buffer only grows (no zeroing of what the read overwrites).
        let n = si.len as usize / 4;
        if worker.payload.len() < n {
            worker.payload.resize(n, 0);
        }
        let buf = &mut worker.payload[..n];
        if let Err(e) = read_at(&self.file, bytemuck::cast_slice_mut(buf), si.offset) {
            self.workers.lock().expect("workers").push(worker);
            return (0, Err(format!("read failed: {e}")));
        }
        let r = self.decode(id, &mut worker);
        self.workers.lock().expect("workers").push(worker);
        (si.len as u64, r)
    }

    fn decode(&self, id: u32, worker: &mut Worker) -> Result<Prepared, String> {
        let si = self.slices[id as usize];
        let buf = &mut worker.payload[..si.len as usize / 4];
        if crc32fast::hash(bytemuck::cast_slice(buf)) != si.crc {
            return Err(file::FormatError::Slice {
                id,
                level: si.node_level,
                offset: si.offset,
                what: "checksum mismatch".into(),
            }
            .to_string());
        }
        if cfg!(target_endian = "big") {
            buf.iter_mut().for_each(|w| *w = u32::from_le(*w));
        }
        // The parents of this slice's voxels: the parent slice's nodes inside its cube.
        let (lo, hi) = self.parent_run(id);
        let parents = match self.resident.get(si.parent as usize) {
            Some(Some(p)) if id != 0 => &p.nodes[lo..hi],
            _ => &[],
        };
        let kids =
            &self.slices[si.first_child as usize..(si.first_child + si.child_count) as usize];
        let mut block = SliceBlock {
            words: self.spare.lock().expect("spare").pop().unwrap_or_default(),
            ..Default::default()
        };
        slice::decode_block(
            id,
            &si,
            buf,
            parents,
            kids,
            self.header.attributes,
            self.header.uniform_color.is_some(),
            &mut worker.scratch,
            &mut block,
        )?;
        for l in &mut block.links {
            l.0 += lo as u32;
        }
        let pages = (block.words.len().div_ceil(PAGE_DWORDS)).max(1) as u32;
        Ok(Prepared {
            bytes: pages as u64 * PAGE_BYTES as u64 + bookkeeping_bytes(block.nodes.len()),
            pages,
            block,
        })
    }

    /// Give a prepared block's buffer back for the next decode.
    fn recycle(&self, words: Vec<u32>) {
        let mut spare = self.spare.lock().expect("spare");
        if spare.len() < self.opts.io_threads.max(1) {
            spare.push(words);
        }
    }

    /// The run of the parent slice's nodes inside slice `id`'s cube (its nodes are in Morton
    /// order): the descriptors whose children lie in `id`.
    fn parent_run(&self, id: u32) -> (usize, usize) {
        let si = &self.slices[id as usize];
        let Some(p) = (id != 0)
            .then(|| self.resident[si.parent as usize].as_ref())
            .flatten()
        else {
            return (0, 0);
        };
        let shift = si.node_level - 1 - si.cube_level;
        let key = |n: &NodeRec| n.xyz().map(|c| c >> shift);
        let lo = p
            .nodes
            .partition_point(|n| cmp_morton(key(n), si.cube) == std::cmp::Ordering::Less);
        let hi = lo + p.nodes[lo..].partition_point(|n| key(n) == si.cube);
        (lo, hi)
    }

    /// Place a prepared block: `false` when it does not fit the budget or the arena.
    /// Place a prepared block: `false` when it does not fit the budget or the arena (then
    /// `prep` is kept as it was).
    fn commit(&mut self, id: u32, prep: &mut Prepared) -> bool {
        let si = self.slices[id as usize];
        let (pages, bytes_needed, block) = (prep.pages, prep.bytes, &mut prep.block);
        if self.used_bytes + bytes_needed > self.opts.budget_bytes {
            return false;
        }
        // Allocation may compact, moving the parent: its addresses are read after it.
        let Some(page) = self.allocate(pages) else {
            return false;
        };
        let base = page * PAGE_DWORDS as u32;
        self.octree.words[base as usize..base as usize + block.words.len()]
            .copy_from_slice(&block.words);
        self.take_pages(page, pages, id);
        let mut nodes = std::mem::take(&mut block.nodes);
        for n in &mut nodes {
            n.desc += base;
        }
        for &(pi, group, nonleaf) in &block.links {
            // Link the parent's descriptor to the new group.
            let n = self.resident[si.parent as usize]
                .as_ref()
                .expect("parent")
                .nodes[pi as usize];
            let w = &mut self.octree.words;
            w[n.slot() as usize] = far_offset(base + group, n.desc);
            let ptr = (n.slot() - n.desc) / 2;
            w[n.desc as usize] =
                (w[n.desc as usize] & !DESC_CHILD_BITS) | ptr << 17 | FAR_BIT | nonleaf as u32;
            self.dirty[n.desc as usize / PAGE_DWORDS] = true;
            self.dirty[n.slot() as usize / PAGE_DWORDS] = true;
        }
        if id == 0 {
            self.octree.root = block.first_desc.map(|d| base + d);
        } else {
            let p = self.resident[si.parent as usize].as_mut().expect("parent");
            p.children_loaded += 1;
        }
        let range = BlockRange {
            start: base,
            len: block.words.len() as u32,
            node_end: block.node_end + base,
        };
        let at = self.octree.blocks.partition_point(|b| b.start < base);
        self.octree.blocks.insert(at, range);
        self.resident[id as usize] = Some(Resident {
            page,
            pages,
            nodes,
            children_loaded: 0,
            bytes: bytes_needed,
        });
        self.used_bytes += bytes_needed;
        self.peak_bytes = self.peak_bytes.max(self.used_bytes);
        self.recycle(std::mem::take(&mut block.words));
        true
    }

    /// Give pages `page..page + n` to slice `id` (they were free).
    fn take_pages(&mut self, page: u32, n: u32, id: u32) {
        for p in page..page + n {
            debug_assert_eq!(self.page_owner[p as usize], FREE);
            self.page_owner[p as usize] = id;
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

    fn evict(&mut self, id: u32) {
        // Unlink the parent's descriptors that lead into this block (those of its cube).
        let (lo, hi) = self.parent_run(id);
        let parent = self.slices[id as usize].parent;
        if let Some(p) = self.resident.get(parent as usize).and_then(|p| p.as_ref()) {
            let w = &mut self.octree.words;
            for n in &p.nodes[lo..hi] {
                if w[n.desc as usize] & FAR_BIT != 0 {
                    w[n.desc as usize] &= !DESC_CHILD_BITS;
                    w[n.slot() as usize] = 0;
                    self.dirty[n.desc as usize / PAGE_DWORDS] = true;
                    self.dirty[n.slot() as usize / PAGE_DWORDS] = true;
                }
            }
        }
        let r = self.resident[id as usize].take().expect("resident");
        debug_assert_eq!(r.children_loaded, 0);
        let w = &mut self.octree.words;
        let base = r.page as usize * PAGE_DWORDS;
        w[base..base + r.pages as usize * PAGE_DWORDS].fill(0);
        self.free_pages_at(r.page, r.pages);
        let at = self
            .octree
            .blocks
            .binary_search_by_key(&(base as u32), |b| b.start)
            .expect("block listed");
        self.octree.blocks.remove(at);
        let parent = self.slices[id as usize].parent;
        if let Some(p) = self.resident[parent as usize].as_mut() {
            p.children_loaded -= 1;
        }
        self.used_bytes -= r.bytes;
    }

    /// Slide every block down to close all holes (allocation does this lazily, only as far as
    /// it needs); returns the blocks moved.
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
        self.slide_down(Some(pages))
            .or_else(|| self.free_run(pages))
    }

    /// Slide blocks down into the holes in address order; with `until`, stop as soon as a hole
    /// of that many pages opens before the next block and return its first page.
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
        for (page, id) in order {
            if page > cursor {
                if until.is_some_and(|n| page - cursor >= n) {
                    return Some(cursor);
                }
                self.move_block(id, cursor);
            }
            cursor += self.resident[id as usize].as_ref().expect("resident").pages;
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

    /// Move slice `id`'s block down to page `to`, patching the far pointers into and out of it.
    fn move_block(&mut self, id: u32, to: u32) {
        let (from, pages) = {
            let r = self.resident[id as usize].as_ref().expect("resident");
            (r.page, r.pages)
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
        self.take_pages(to, pages, id);
        let at = self
            .octree
            .blocks
            .binary_search_by_key(&(old as u32), |b| b.start)
            .expect("block listed");
        let b = &mut self.octree.blocks[at];
        b.start -= delta;
        b.node_end -= delta;
        // Into the block: the parent's slots now lead `delta` words lower.
        let mut r = self.resident[id as usize].take().expect("resident");
        r.page = to;
        for n in &mut r.nodes {
            n.desc -= delta;
        }
        // Out of the block: its slots moved with it, their targets did not.
        let w = &mut self.octree.words;
        for n in &r.nodes {
            if w[n.desc as usize] & FAR_BIT != 0 {
                w[n.slot() as usize] =
                    (w[n.slot() as usize] as i32).wrapping_add((delta / 2) as i32) as u32;
            }
        }
        self.resident[id as usize] = Some(r);
        // Into the block: the parent's slots of this cube now lead `delta` words lower.
        if id != 0 {
            let (lo, hi) = self.parent_run(id);
            let parent = self.slices[id as usize].parent;
            let p = self.resident[parent as usize]
                .as_ref()
                .expect("parent resident");
            let w = &mut self.octree.words;
            for n in &p.nodes[lo..hi] {
                if w[n.desc as usize] & FAR_BIT != 0 {
                    w[n.slot() as usize] =
                        (w[n.slot() as usize] as i32).wrapping_sub((delta / 2) as i32) as u32;
                    self.dirty[n.slot() as usize / PAGE_DWORDS] = true;
                }
            }
        }
        if id == 0 {
            self.octree.root = self.octree.root.map(|r| r - delta);
        }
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
    use crate::octree::block::layout_slice_block;
    use crate::octree::file::{decode_slice_payload, Voxel, NONE};
    use crate::octree::tree::{TreeNode, VoxelTree};

    /// The slice's block as the decoder into a `VoxelTree` and `layout_slice_block` make it
    /// (the path the streamer took before it decoded payloads straight into blocks).
    #[allow(clippy::type_complexity)]
    fn via_tree(
        s: &Streamer,
        id: u32,
        bytes: &[u8],
    ) -> Result<
        (
            Vec<u32>,
            u32,
            Option<u32>,
            Vec<([u32; 3], u8, u32, u32)>,
            Vec<(usize, u32, u8)>,
        ),
        String,
    > {
        let si = s.slices[id as usize];
        let mut mini = VoxelTree::empty(s.header.levels, s.header.attributes);
        mini.uniform_color = s.header.uniform_color;
        let mut voxels = Vec::new();
        // The parents of this slice's voxels: the parent slice's nodes inside its cube.
        let mut parents: Vec<NodeRec> = Vec::new();
        let mut parent_lo = 0;
        if id == 0 {
            voxels.push(Voxel {
                parent: NONE,
                slot: 0,
                xyz: [0; 3],
            });
        } else {
            let p = s.resident[si.parent as usize]
                .as_ref()
                .expect("parent resident");
            let (lo, hi) = s.parent_run(id);
            parent_lo = lo;
            mini.nodes.reserve(hi - lo);
            voxels.reserve(si.node_count as usize);
            for n in &p.nodes[lo..hi] {
                let i = mini.nodes.len() as u32;
                mini.nodes.push(TreeNode {
                    valid: n.valid(),
                    ..Default::default()
                });
                parents.push(*n);
                for c in 0..8u32 {
                    if n.valid() >> c & 1 != 0 {
                        voxels.push(Voxel {
                            parent: i,
                            slot: c,
                            xyz: [
                                2 * n.xyz()[0] + (c & 1),
                                2 * n.xyz()[1] + (c >> 1 & 1),
                                2 * n.xyz()[2] + (c >> 2 & 1),
                            ],
                        });
                    }
                }
            }
        }
        decode_slice_payload(bytes, id, &si, &voxels, &mut mini, None)
            .map_err(|e| e.to_string())?;
        // Groups: the split children of each parent (the root: the root node alone), flat:
        // group g is flat[starts[g]..starts[g + 1]].
        let mut flat: Vec<usize> = Vec::with_capacity(mini.nodes.len());
        let mut flat_xyz: Vec<[u32; 3]> = Vec::with_capacity(mini.nodes.len());
        let mut starts: Vec<usize> = vec![0];
        let mut group_parent: Vec<usize> = Vec::new();
        if id == 0 {
            if !mini.nodes.is_empty() {
                flat.push(0);
                flat_xyz.push([0; 3]);
                starts.push(1);
                group_parent.push(usize::MAX);
            }
        } else {
            for (i, p) in parents.iter().enumerate() {
                let node = mini.nodes[i];
                if node.nonleaf == 0 {
                    continue;
                }
                let mut r = 0;
                for c in 0..8u32 {
                    if node.nonleaf >> c & 1 != 0 {
                        flat.push(node.first_child as usize + r);
                        r += 1;
                        flat_xyz.push([
                            2 * p.xyz()[0] + (c & 1),
                            2 * p.xyz()[1] + (c >> 1 & 1),
                            2 * p.xyz()[2] + (c >> 2 & 1),
                        ]);
                    }
                }
                starts.push(flat.len());
                group_parent.push(i);
            }
        }
        // Slots for nodes whose children can come from a child slice.
        // (Child slices are in strictly increasing Morton order of their cubes.)
        let child_cube_level = if si.child_count > 0 {
            s.slices[si.first_child as usize].cube_level
        } else {
            0
        };
        let kids = &s.slices[si.first_child as usize..(si.first_child + si.child_count) as usize];
        let mut slot_for = vec![false; mini.nodes.len()];
        let shift = si.node_level - child_cube_level.min(si.node_level);
        for (&n, p) in flat.iter().zip(&flat_xyz) {
            let cube = p.map(|c| c >> shift);
            slot_for[n] = kids.binary_search_by(|c| cmp_morton(c.cube, cube)).is_ok();
        }
        let block =
            layout_slice_block(&mini, &flat, &starts, slot_for, id).map_err(|e| e.to_string())?;
        // Only nodes with a slot can become parents of a loaded slice: the others need no
        // bookkeeping (at the deepest slice level that is every node).
        let nodes: Vec<_> = flat
            .iter()
            .zip(&flat_xyz)
            .zip(&block.nodes)
            .filter(|(_, &(_, s))| s != u32::MAX)
            .map(|((&n, p), &(d, s))| (*p, mini.nodes[n].valid, d, s))
            .collect();
        let first_desc = block.nodes.first().map(|n| n.0);
        let mut links = Vec::with_capacity(group_parent.len());
        for (w, &gp) in starts.windows(2).zip(&group_parent) {
            if gp == usize::MAX {
                continue;
            }
            links.push((parent_lo + gp, block.nodes[w[0]].0, mini.nodes[gp].nonleaf));
        }
        Ok((block.words, block.node_end, first_desc, nodes, links))
    }

    #[test]
    fn slices_decode_straight_into_the_blocks_that_the_tree_layout_makes() {
        use crate::octree::shapes::{generate, ShapeOptions, Sphere};
        use crate::octree::AttributeKind;
        let dir = tempfile::tempdir().unwrap();
        let (mut multi_page, mut linked) = (false, false);
        for (attributes, uniform, slice_bytes) in [
            (AttributeKind::Dxt, false, 4 << 10),
            (AttributeKind::Raw, false, 4 << 10),
            (AttributeKind::None, false, 4 << 10),
            (AttributeKind::Dxt, false, 64 << 10),
            (AttributeKind::Raw, false, 64 << 10),
            (AttributeKind::Dxt, true, 4 << 10),
            (AttributeKind::Raw, true, 4 << 10),
            (AttributeKind::Dxt, true, 64 << 10),
        ] {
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
            let t = crate::octree::block::Transform::default();
            let bytes =
                crate::octree::file::encode_with_slice_bytes(&tree, t, slice_bytes).unwrap();
            let path = dir.path().join(format!(
                "{}-{uniform}-{slice_bytes}.esvo",
                attributes.name()
            ));
            std::fs::write(&path, &bytes).unwrap();
            let opts = super::StreamOptions {
                budget_bytes: 64 << 20,
                io_threads: 1,
                update_seconds: None,
                lod: 1.0,
            };
            let mut s = Streamer::open(&path, opts).unwrap();
            s.update(&[]);
            assert_eq!(s.resident_slices().len(), s.slice_count());
            assert!(s.slice_count() > 4, "{} slices", s.slice_count());
            for id in 0..s.slice_count() as u32 {
                let si = s.slices[id as usize];
                let payload = &bytes[si.offset as usize..si.offset as usize + si.len as usize];
                let (words, node_end, first, nodes, links) = via_tree(&s, id, payload).unwrap();
                let p = s.prepare(id).1.unwrap();
                assert!(
                    p.block.words == words,
                    "{attributes:?} uniform {uniform} slice {id}: words"
                );
                multi_page |= words.len() > 2 * PAGE_DWORDS;
                linked |= !links.is_empty() && !nodes.is_empty();
                assert_eq!(p.block.node_end, node_end);
                assert_eq!(p.block.first_desc, first);
                let got: Vec<_> = p
                    .block
                    .nodes
                    .iter()
                    .map(|n| (n.xyz(), n.valid(), n.desc, n.slot()))
                    .collect();
                assert_eq!(
                    got, nodes,
                    "{attributes:?} uniform {uniform} slice {id}: nodes"
                );
                let got: Vec<_> = p
                    .block
                    .links
                    .iter()
                    .map(|&(a, b, c)| (a as usize, b, c))
                    .collect();
                assert_eq!(
                    got, links,
                    "{attributes:?} uniform {uniform} slice {id}: links"
                );
            }
        }
        assert!(multi_page && linked);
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
                let want = crate::octree::file::morton(level, a)
                    .cmp(&crate::octree::file::morton(level, b));
                assert_eq!(super::cmp_morton(a, b), want, "{a:?} {b:?}");
            }
        }
    }
}

#[cfg(test)]
mod speed {
    /// Decode speed of every slice of a big file (not a check: prints payload MB/s of
    /// `prepare`, read + checksum + decode + layout on one thread). `ESVO_FILE=... cargo test
    /// --release --lib stream::speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn prepare_every_slice() {
        let Ok(path) = std::env::var("ESVO_FILE") else {
            return;
        };
        let opts = super::StreamOptions {
            budget_bytes: 4 << 30,
            io_threads: 1,
            update_seconds: None,
            lod: 1.0,
        };
        let mut s = super::Streamer::open(std::path::Path::new(&path), opts).unwrap();
        s.update(&[]);
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let mut bytes = 0u64;
            for id in 0..s.slice_count() as u32 {
                let (n, p) = s.prepare(id);
                bytes += n;
                s.recycle(p.unwrap().block.words);
            }
            let dt = t.elapsed().as_secs_f64();
            eprintln!(
                "prepare: {:.0} MB in {dt:.3} s: {:.0} MB/s",
                bytes as f64 / 1e6,
                bytes as f64 / 1e6 / dt
            );
        }
    }
}
