//! The reader threads (paper §7: asynchronous I/O with several reads in flight): each reads a
//! slice's payload, checks its checksum and merges it with a copy of its block into new blocks
//! ([`Prepared`]), while the updating thread places earlier results into the arena.
//!
//! A job carries everything its merge reads besides the file: a copy of the slice's block (the
//! block's pages, at address 0; everything in an ordinary block is block-relative) and its cube
//! voxel's masks. So the arena may change while a merge runs, and since a slice's block holds
//! exactly the levels of its ancestors, the result depends on the file only: it stays valid
//! while it waits to be placed, whatever is loaded, evicted or moved meanwhile.

use std::collections::VecDeque;

use super::{arena, KEEP_BYTES};
use crate::octree::PAGE_DWORDS;
use std::fs::File;
use std::sync::{mpsc, Arc, Condvar, Mutex};

use crate::octree::block::Octree;
use crate::octree::file::{Header, SliceInfo};
use crate::octree::slice::slice_error;

use super::relayout::{self, Kinds, NONE};
use super::{writer, Kind, Prepared};

/// What a [`FaultHook`] makes of one read of a slice's payload (tests: faults injected into the
/// reader, not a mock file system).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Fault {
    /// Read as asked.
    None,
    /// The read returns at most this many bytes (at least 1; the reader asks again for the
    /// rest, as after a short read of the OS).
    Short(usize),
    /// The read fails with an error of this kind.
    Error(std::io::ErrorKind),
    /// The read takes this long first.
    Delay(std::time::Duration),
    /// The read succeeds with byte `i` of what it read flipped (`i` modulo its length): a
    /// checksum failure.
    Flip(usize),
}

/// One read of the reader: the slice, the file offset and the bytes asked (the rest of the
/// payload after earlier short reads).
#[derive(Clone, Copy, Debug)]
pub struct ReadAt {
    pub slice: u32,
    pub offset: u64,
    pub len: usize,
}

/// Decides a [`Fault`] for every read of a payload; called on the reader threads.
pub type FaultHook = Arc<dyn Fn(ReadAt) -> Fault + Send + Sync>;

/// What the streamer and its readers share (read only, but for the buffer pools).
pub(super) struct Shared {
    pub file: File,
    /// The reads' fault hook (tests), if any.
    pub hook: std::sync::RwLock<Option<FaultHook>>,
    pub header: Header,
    pub slices: Vec<SliceInfo>,
    pub kinds: Kinds,
    /// Reader buffers, one per merge at work.
    workers: Mutex<Vec<Worker>>,
    /// Buffers of placed blocks and of block copies, for the next ones (no fresh pages to
    /// fault in).
    spare: Mutex<Vec<Vec<u32>>>,
    spare_max: usize,
}

/// The reusable buffers of one merge.
#[derive(Default)]
struct Worker {
    payload: Vec<u32>,
    groups: Vec<relayout::Group>,
    scratch: writer::Scratch,
    members: Vec<Vec<u32>>,
    /// Per group of the walk: its index among the trunk groups.
    local: Vec<u32>,
}

impl Worker {
    fn bytes(&self) -> u64 {
        (4 * self.payload.capacity()
            + std::mem::size_of::<relayout::Group>() * self.groups.capacity()
            + 4 * self.local.capacity()
            + std::mem::size_of::<Vec<u32>>() * self.members.capacity()) as u64
            + 4 * self
                .members
                .iter()
                .map(|m| m.capacity() as u64)
                .sum::<u64>()
            + self.scratch.bytes()
    }

    /// Cut the buffers that depend on the block merged to [`KEEP_BYTES`] each (the payload's
    /// is at most the largest payload of the file).
    fn trim(&mut self) {
        self.groups.clear();
        super::trim_vec(&mut self.groups, KEEP_BYTES);
        self.local.clear();
        super::trim_vec(&mut self.local, KEEP_BYTES);
        for m in &mut self.members {
            m.clear();
            super::trim_vec(m, KEEP_BYTES);
        }
        self.scratch.trim(KEEP_BYTES);
    }
}

/// A slice to read and merge.
pub(super) struct Job {
    pub id: u32,
    /// The cube voxel's valid and non-leaf masks and the address of its child group in
    /// `block` ([`NONE`] when the block is empty); `None` for the root slice, or when the
    /// slice's cube holds no voxel of the loaded levels (an error of the file).
    pub root: Option<(u8, u8, u32)>,
    /// A copy of the slice's block at address 0 (no words when it is empty).
    pub block: Octree,
}

/// A merged slice.
pub(super) struct Done {
    pub id: u32,
    /// Payload bytes read.
    pub read: u64,
    /// CPU seconds of the reader on it.
    pub cpu: f64,
    pub result: Result<Prepared, String>,
}

impl Shared {
    pub fn new(
        file: File,
        header: Header,
        slices: Vec<SliceInfo>,
        kinds: Kinds,
        io_threads: usize,
    ) -> Shared {
        Shared {
            file,
            hook: std::sync::RwLock::new(None),
            header,
            slices,
            kinds,
            workers: Mutex::default(),
            spare: Mutex::default(),
            spare_max: 6 * io_threads.max(1),
        }
    }

    /// An empty buffer for about `words` words: the smallest spare one that holds them, else
    /// the largest (so that buffers rarely grow: fresh pages fault in, and growing copies);
    /// for more than the spare buffers keep ([`KEEP_BYTES`]), a fresh one of the mapped
    /// size ([`arena::words_buffer`]: it goes back to the OS when dropped).
    pub fn buffer(&self, words: usize) -> Vec<u32> {
        if 4 * words > KEEP_BYTES {
            return arena::words_buffer(words);
        }
        let mut spare = self.spare.lock().expect("spare");
        let fits = (0..spare.len())
            .filter(|&i| spare[i].capacity() >= words)
            .min_by_key(|&i| spare[i].capacity());
        let pick = fits.or_else(|| (0..spare.len()).max_by_key(|&i| spare[i].capacity()));
        let mut b = pick.map(|i| spare.swap_remove(i)).unwrap_or_default();
        b.clear();
        b
    }

    /// Keep a buffer for reuse (up to a few: the largest) unless it holds more than
    /// [`KEEP_BYTES`]: a large block's buffer would stay in memory for good, and with the pool
    /// keeping the largest, what it keeps would grow with every larger block seen.
    pub fn give_back(&self, mut b: Vec<u32>) {
        if 4 * b.capacity() > KEEP_BYTES {
            return;
        }
        b.clear();
        let mut spare = self.spare.lock().expect("spare");
        if spare.len() < self.spare_max {
            spare.push(b);
        } else if let Some(i) = (0..spare.len()).min_by_key(|&i| spare[i].capacity()) {
            if spare[i].capacity() < b.capacity() {
                spare[i] = b;
            }
        }
    }

    /// Bytes of the buffers kept for reuse: the spare buffers and the merges' buffers.
    pub fn pool_bytes(&self) -> u64 {
        let spare = self.spare.lock().expect("spare");
        let workers = self.workers.lock().expect("workers");
        4 * spare.iter().map(|b| b.capacity() as u64).sum::<u64>()
            + workers.iter().map(Worker::bytes).sum::<u64>()
    }

    /// An octree over `words` with the file's attributes (the arena, or a block copy).
    pub fn octree(&self, words: Vec<u32>) -> Octree {
        Octree {
            words,
            root: None,
            blocks: Vec::new(),
            levels: self.header.levels,
            attributes: self.header.attributes,
            has_contours: self.kinds.contours,
            transform: self.header.transform,
            uniform_color: self.header.uniform_color,
        }
    }

    /// Read, check and merge a slice; the block copy's buffer goes back to the pool.
    pub fn run(&self, job: Job) -> Done {
        let t = super::thread_cpu_seconds();
        let si = self.slices[job.id as usize];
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
        let (read, result) =
            match self.read_payload(job.id, bytemuck::cast_slice_mut(buf), si.offset) {
                Err(e) => (
                    0,
                    Err(slice_error(job.id, &si, format!("read failed: {e}")).to_string()),
                ),
                Ok(()) => (si.len as u64, self.merge(&job, &mut worker)),
            };
        worker.trim();
        self.workers.lock().expect("workers").push(worker);
        let Job { id, block, .. } = job;
        self.give_back(block.words);
        Done {
            id,
            read,
            cpu: super::thread_cpu_seconds() - t,
            result,
        }
    }

    /// Read slice `id`'s payload at `offset` into `buf`: positional reads until it is full
    /// (the file ending first is an error: truncated), each through the fault hook if there
    /// is one.
    fn read_payload(&self, id: u32, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        let hook = self.hook.read().expect("hook").clone();
        let mut done = 0;
        while done < buf.len() {
            let at = offset + done as u64;
            let rest = &mut buf[done..];
            let fault = hook.as_ref().map_or(Fault::None, |h| {
                h(ReadAt {
                    slice: id,
                    offset: at,
                    len: rest.len(),
                })
            });
            let (n, flip) = match fault {
                Fault::None => (self.file.read_at(rest, at), None),
                Fault::Short(k) => {
                    let k = k.clamp(1, rest.len());
                    (self.file.read_at(&mut rest[..k], at), None)
                }
                Fault::Error(kind) => (Err(std::io::Error::new(kind, "injected fault")), None),
                Fault::Delay(t) => {
                    std::thread::sleep(t);
                    (self.file.read_at(rest, at), None)
                }
                Fault::Flip(i) => (self.file.read_at(rest, at), Some(i)),
            };
            let n = match n {
                Ok(0) => {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        format!(
                            "the file ends at byte {at}, inside the payload (truncated since it was opened?)"
                        ),
                    ))
                }
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(e),
            };
            if let Some(i) = flip {
                rest[i % n] ^= 0x10;
            }
            done += n;
        }
        Ok(())
    }

    /// Check the slice's payload (in `worker.payload`) and merge it into its block.
    fn merge(&self, job: &Job, worker: &mut Worker) -> Result<Prepared, String> {
        let id = job.id;
        let si = self.slices[id as usize];
        let fail = |what: &str| slice_error(id, &si, what.into()).to_string();
        let Worker {
            payload,
            groups,
            scratch,
            members,
            local,
        } = worker;
        let w = &mut payload[..si.len as usize / 4];
        if crc32fast::hash(bytemuck::cast_slice(w)) != si.crc {
            return Err(fail("checksum mismatch"));
        }
        if cfg!(target_endian = "big") {
            w.iter_mut().for_each(|x| *x = u32::from_le(*x));
        }
        let w = &*w;
        if id != 0 && job.root.is_none() {
            return Err(fail("its cube holds no voxel of the loaded levels"));
        }
        let o = &job.block;
        let kids =
            &self.slices[si.first_child as usize..(si.first_child + si.child_count) as usize];
        let split = kids.first().is_some_and(|k| k.cube_level > si.cube_level);
        let (walk, root_nonleaf) =
            relayout::Walk::load(o, self.kinds, id, si, w, job.root, kids, groups)?;
        let kid_desc = walk.kid_desc;
        // Destinations: a block per child slice and the final block (split), or one block.
        let nblocks = if split { kids.len() + 1 } else { 1 };
        members.resize_with(nblocks.max(members.len()), Vec::new);
        members.iter_mut().for_each(|m| m.clear());
        local.clear();
        local.resize(groups.len(), NONE);
        let mut trunk = Vec::new();
        for (i, g) in groups.iter().enumerate() {
            if g.dest == relayout::TRUNK {
                local[i] = trunk.len() as u32;
                trunk.push(*g);
            } else {
                members[g.dest as usize].push(i as u32);
            }
        }
        let mut blocks = Vec::new();
        for (d, m) in members[..nblocks].iter().enumerate() {
            if m.is_empty() {
                continue;
            }
            let kind = match (split, kids.len()) {
                (true, n) if d < n => Kind::Slice(si.first_child + d as u32),
                (false, 1) => Kind::Slice(si.first_child),
                _ => Kind::Final(id),
            };
            let bid = match kind {
                Kind::Slice(k) => k,
                _ => id,
            };
            let mut nb = writer::NewBlock {
                words: self.buffer(o.words.len() + w.len()),
                ..Default::default()
            };
            writer::write_block(o, w, &self.kinds, groups, m, bid, scratch, &mut nb)
                .map_err(|e| fail(&e))?;
            // The buffer was sized for the whole block and payload (or is the pool's
            // largest): a block read ahead keeps only its words. (One of the mapped size
            // takes memory only for the pages written, and shrunk it would be a heap block.)
            let cap = nb.words.capacity();
            if cap > nb.words.len() + nb.words.len() / 4 + PAGE_DWORDS
                && !arena::is_mapped_size(cap)
            {
                nb.words.shrink_to_fit();
            }
            for r in &mut nb.roots {
                if r.0 != NONE {
                    r.0 = local[r.0 as usize];
                }
            }
            blocks.push((kind, nb));
        }
        for g in &mut trunk {
            if g.parent != NONE {
                g.parent = local[g.parent as usize];
            }
        }
        let mut trunk_words = Vec::new();
        relayout::detach(&mut trunk, o, w, &self.kinds, &mut trunk_words);
        Ok(Prepared {
            blocks,
            trunk,
            trunk_words,
            root_nonleaf,
            kid_desc: split.then(|| {
                kid_desc
                    .iter()
                    .map(|&(t, r)| {
                        if t == NONE {
                            (NONE, 0)
                        } else {
                            (local[t as usize], r)
                        }
                    })
                    .collect()
            }),
        })
    }
}

/// Jobs waiting for a reader: those the updating thread waits for first.
#[derive(Default)]
struct Queue {
    urgent: VecDeque<Job>,
    ahead: VecDeque<Job>,
    closed: bool,
}

type JobQueue = Arc<(Mutex<Queue>, Condvar)>;

/// The reader threads, or (one reader) merges on the updating thread.
pub(super) struct Readers {
    shared: Arc<Shared>,
    /// With reader threads: their job queue and their results.
    queue: Option<(JobQueue, mpsc::Receiver<Done>)>,
    threads: Vec<std::thread::JoinHandle<()>>,
    /// Results of merges run on this thread, in submission order.
    inline: VecDeque<Done>,
}

impl Readers {
    /// `threads` reader threads; 1 or fewer: none (each job runs when it is submitted),
    /// unless `threaded` (one thread then: an update with a time budget must not wait for a
    /// slow read).
    pub fn new(shared: Arc<Shared>, threads: usize, threaded: bool) -> Readers {
        let mut r = Readers {
            shared,
            queue: None,
            threads: Vec::new(),
            inline: VecDeque::new(),
        };
        let threads = if threaded { threads.max(1) } else { threads };
        if threads > 1 || threaded {
            let queue: JobQueue = Arc::default();
            let (done_tx, done) = mpsc::channel::<Done>();
            for i in 0..threads {
                let (shared, queue, done_tx) = (r.shared.clone(), queue.clone(), done_tx.clone());
                let spawned = std::thread::Builder::new()
                    .name(format!("esvo-read-{i}"))
                    .spawn(move || loop {
                        let job = {
                            let (lock, ready) = &*queue;
                            let mut q = lock.lock().expect("queue");
                            loop {
                                if let Some(j) =
                                    q.urgent.pop_front().or_else(|| q.ahead.pop_front())
                                {
                                    break Some(j);
                                }
                                if q.closed {
                                    break None;
                                }
                                q = ready.wait(q).expect("queue");
                            }
                        };
                        let Some(job) = job else { break };
                        // (A merge that panics, a bug, still answers: the updating thread
                        // waits for every job it submitted.)
                        let id = job.id;
                        let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                            shared.run(job)
                        }))
                        .unwrap_or_else(|_| Done {
                            id,
                            read: 0,
                            cpu: 0.0,
                            result: Err(format!("slice {id}: the merge failed (a bug)")),
                        });
                        if done_tx.send(done).is_err() {
                            break;
                        }
                    });
                if let Ok(h) = spawned {
                    r.threads.push(h);
                }
            }
            if !r.threads.is_empty() {
                r.queue = Some((queue, done));
            }
        }
        r
    }

    /// Start reading and merging a slice: `urgent` when the updating thread is to place it
    /// next, else it is read ahead (after every urgent job).
    pub fn submit(&mut self, job: Job, urgent: bool) {
        match &self.queue {
            Some((queue, _)) => {
                let (lock, ready) = &**queue;
                let mut q = lock.lock().expect("queue");
                if urgent {
                    q.urgent.push_back(job);
                } else {
                    q.ahead.push_back(job);
                }
                ready.notify_one();
            }
            None => self.inline.push_back(self.shared.run(job)),
        }
    }

    /// The next finished merge (call it only with merges submitted and not received: with
    /// reader threads it waits); while none is finished, this thread merges slice `help` if no
    /// reader has taken it yet (so it never waits idle for a job in the queue). `None` when
    /// there is nothing to receive without threads, or the threads are gone.
    ///
    /// With a `deadline`, this thread merges nothing itself and waits for the readers only
    /// until then: `None` when it passed.
    pub fn recv(&mut self, help: u32, deadline: Option<std::time::Instant>) -> Option<Done> {
        if let Some(d) = self.inline.pop_front() {
            return Some(d);
        }
        let (queue, done) = self.queue.as_ref()?;
        if let Ok(d) = done.try_recv() {
            return Some(d);
        }
        if let Some(t) = deadline {
            let left = t.saturating_duration_since(std::time::Instant::now());
            return done.recv_timeout(left).ok();
        }
        let job = {
            let mut q = queue.0.lock().expect("queue");
            let at = |v: &VecDeque<Job>| v.iter().position(|j| j.id == help);
            match (at(&q.urgent), at(&q.ahead)) {
                (Some(i), _) => q.urgent.remove(i),
                (None, Some(i)) => q.ahead.remove(i),
                _ => None,
            }
        };
        match job {
            Some(job) => Some(self.shared.run(job)),
            None => done.recv().ok(),
        }
    }
}

impl Drop for Readers {
    fn drop(&mut self) {
        if let Some((queue, _)) = &self.queue {
            queue.0.lock().expect("queue").closed = true;
            queue.1.notify_all();
        }
        for h in self.threads.drain(..) {
            let _ = h.join();
        }
    }
}
