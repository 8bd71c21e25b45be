//! Builds beyond one process (docs/DISTRIBUTED.md): a *plan* builds the top of the tree and
//! leaves the build slices below a cut, with their build data, in a plan folder split into K
//! *shards* balanced by their estimated work; each shard builds its slices (and everything below
//! them) in another process, on any machine that sees the folder, into a part file written
//! atomically; the *merge* checks the parts against the manifest and joins all fragments exactly
//! as one process joins them, so the file has the same bytes as a build in one process.
//!
//! The work estimate is the builder's progress units ([`Progress::WORK`] for the whole build,
//! handed down in proportion to the surface area of the voxels' pieces): a slice's work is its
//! roots' units. The plan keeps building the slices whose work is more than 1/([`SPREAD`]·K) of
//! all that is left, or that hold more pieces than a slice may (a sibling group of a dense
//! cluster, which the builder cannot split; its children it can); the slices left, in Morton order, are cut into K runs of about equal work
//! and triangles (each slice weighs its share of the work plus its share of the triangles), so
//! each shard builds one region of space and reads only the triangles there (its triangle
//! subset, [`subset`]), and a dense cluster of triangles with little work (which the builder
//! cuts into slices of at most [`MAX_PIECES`](super::build_slice::MAX_PIECES) pieces) is
//! spread over several shards instead of weighing on one.
//!
//! Files in the plan folder:
//! - `manifest.json` ([`Manifest`]): written last by the plan (its presence means the plan is
//!   complete); mesh, options, plan id, and per shard its slices (where their build data lies,
//!   checksums, work).
//! - `slices.ebd`: the build data records of the planned slices (the layout of docs/BUILD.md),
//!   their triangle indices renumbered to their shard's subset.
//! - `shard-IIII-of-KKKK.tris`: each shard's triangle subset.
//! - `top.part` and `shard-IIII-of-KKKK.part`: fragments and the slice table of the plan's and of
//!   each shard's slices (layout in docs/DISTRIBUTED.md), each written to a temporary file and
//!   renamed once complete.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::mesh::Mesh;
use crate::octree::slice::morton;
use crate::octree::transform::Transform;
use crate::octree::{AttributeKind, MAX_LEVELS};

use super::build_slice::{
    Done, Entry, Limits, Shared, SliceData, SliceOptions, SliceReport, Store, NONE,
};
use super::{stage, BuildError, BuildOptions, Ctx, Progress};

/// The plan builds slices whose work is over 1/(SPREAD·K) of what is left.
pub const SPREAD: u64 = 4;
/// At most this many rounds of plan-side slice building.
const MAX_ROUNDS: usize = 24;
/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";
/// The planned slices' build data.
pub const SLICES: &str = "slices.ebd";
/// The plan's own fragments.
pub const TOP: &str = "top.part";
const FORMAT: u32 = 3;
const PART_MAGIC: [u8; 8] = *b"ESVOPRT1";
const END_MAGIC: [u8; 8] = *b"ESVOEND1";
const HEADER: u64 = 28;
const FOOTER: u64 = 24;
/// The shard index that marks the plan's own part.
const TOP_INDEX: u32 = u32::MAX;

/// The part file of shard `index` of `shards`.
pub fn shard_file(index: u32, shards: u32) -> String {
    format!("shard-{index:04}-of-{shards:04}.part")
}

/// Why a plan, shard or merge step failed: every message names the file it is about.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// Missing, stale or damaged plan files, a mesh that changed, bad arguments.
    #[error("{0}")]
    Input(String),
    #[error("{0}: {1}")]
    Io(PathBuf, std::io::Error),
    #[error(transparent)]
    Build(#[from] BuildError),
}

fn io_at(path: &Path) -> impl Fn(std::io::Error) -> PlanError + '_ {
    move |e| PlanError::Io(path.to_path_buf(), e)
}

/// The build options as the manifest stores them (floats also as their bits, read back
/// exactly).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanOptions {
    pub levels: u32,
    pub contours: bool,
    pub contour_error: u32,
    pub color_error: f32,
    pub color_error_bits: u32,
    pub normal_error: f32,
    pub normal_error_bits: u32,
    pub attributes: String,
    /// Output bytes a build slice aims at.
    pub slice_target_bytes: u64,
    /// Pieces a build slice may hold.
    pub slice_max_pieces: u64,
}

impl PlanOptions {
    fn new(o: &BuildOptions, slices: &SliceOptions) -> PlanOptions {
        PlanOptions {
            levels: o.levels,
            contours: o.contours,
            contour_error: o.contour_error,
            color_error: o.color_error,
            color_error_bits: o.color_error.to_bits(),
            normal_error: o.normal_error,
            normal_error_bits: o.normal_error.to_bits(),
            attributes: o.attributes.name().to_string(),
            slice_target_bytes: slices.target_bytes as u64,
            slice_max_pieces: slices.max_pieces as u64,
        }
    }

    /// The build options (from the bits), or why not.
    pub fn build_options(&self) -> Result<BuildOptions, String> {
        let attributes = match self.attributes.as_str() {
            "dxt" => AttributeKind::Dxt,
            "raw" => AttributeKind::Raw,
            "none" => AttributeKind::None,
            a => return Err(format!("unknown attributes {a:?}")),
        };
        if !(1..=MAX_LEVELS).contains(&self.levels) {
            return Err(format!("levels {} outside 1..={MAX_LEVELS}", self.levels));
        }
        Ok(BuildOptions {
            levels: self.levels,
            contours: self.contours,
            contour_error: self.contour_error,
            color_error: f32::from_bits(self.color_error_bits),
            normal_error: f32::from_bits(self.normal_error_bits),
            attributes,
        })
    }
}

/// One planned slice: where its build data lies in `slices.ebd` and where it hangs in the tree.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedSlice {
    /// Index in the plan's slice table (`top.part`), whose entry its shard fills.
    pub entry: u32,
    /// The parent's index in that table.
    pub parent: u32,
    pub level: u32,
    /// Morton code (level 23) of its first root, hexadecimal.
    pub key: String,
    pub roots: u32,
    /// Estimated work: its roots' progress units.
    pub work: u64,
    /// Triangles its roots hold pieces of.
    pub triangles: u32,
    pub offset: u64,
    pub bytes: u32,
    /// CRC-32 of the record.
    pub crc: u32,
}

/// One shard's share of the planned slices.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardPlan {
    pub index: u32,
    pub file: String,
    /// Estimated work, progress units (the whole build: [`Progress::WORK`]).
    pub work: u64,
    pub slices: Vec<PlannedSlice>,
    /// Its triangle subset file (all the shard reads of the mesh).
    pub triangles_file: String,
    /// Triangles in it.
    pub triangles: u32,
    pub triangles_bytes: u64,
    /// CRC-32 of the file but its last 4 bytes (which hold it).
    pub triangles_crc: u32,
    /// The subset's tag (16 hex digits), which its header carries.
    pub triangles_tag: String,
}

/// `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    /// Hash of everything else in the manifest (16 hex digits); every part file carries it.
    pub plan_id: String,
    /// The mesh as given to the plan, made absolute.
    pub mesh: PathBuf,
    pub strict: bool,
    /// Hash of the loaded mesh (positions, normals, UVs, triangles, materials, texture sizes).
    pub mesh_fingerprint: String,
    pub triangles: u64,
    pub options: PlanOptions,
    /// The octree's cube in world space: min corner and size, as f64 bits (hexadecimal).
    pub transform_bits: [String; 4],
    pub uniform_color: Option<[u8; 4]>,
    /// Slices built by the plan (in `top.part`).
    pub top_slices: u32,
    pub slices_bytes: u64,
    pub slices_crc: u32,
    /// Work units left to the shards.
    pub work: u64,
    pub shards: Vec<ShardPlan>,
}

impl Manifest {
    fn transform(&self) -> Result<Transform, String> {
        let mut v = [0f64; 4];
        for (x, s) in v.iter_mut().zip(&self.transform_bits) {
            *x = f64::from_bits(
                u64::from_str_radix(s, 16).map_err(|_| format!("bad transform word {s:?}"))?,
            );
        }
        Ok(Transform {
            min: [v[0], v[1], v[2]],
            size: v[3],
        })
    }

    fn id(&self) -> String {
        let mut m = self.clone();
        m.plan_id = String::new();
        let body = serde_json::to_vec(&m).expect("manifest serialises");
        format!("{:016x}", fnv(FNV_START, &body))
    }

    /// Read and check `DIR/manifest.json`.
    pub fn read(dir: &Path) -> Result<Manifest, PlanError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                PlanError::Input(format!(
                    "{}: no plan there (run `esvo build MESH --levels N --plan {}` first)",
                    path.display(),
                    dir.display()
                ))
            } else {
                PlanError::Io(path.clone(), e)
            }
        })?;
        let bad = |e: String| PlanError::Input(format!("{}: {e}", path.display()));
        let m: Manifest = serde_json::from_slice(&text).map_err(|e| bad(e.to_string()))?;
        if m.format != FORMAT {
            return Err(bad(format!("format {} (expected {FORMAT})", m.format)));
        }
        if m.id() != m.plan_id {
            return Err(bad(
                "the plan id does not match the contents (edited?)".into()
            ));
        }
        m.options.build_options().map_err(bad)?;
        m.transform().map_err(bad)?;
        for (i, s) in m.shards.iter().enumerate() {
            let k = m.shards.len() as u32;
            if s.index as usize != i
                || s.file != shard_file(i as u32, k)
                || s.triangles_file != subset_file(i as u32, k)
                || u64::from_str_radix(&s.triangles_tag, 16).is_err()
            {
                return Err(bad(format!("shard {i} is listed as {}", s.file)));
            }
        }
        Ok(m)
    }
}

const FNV_START: u64 = 0xcbf2_9ce4_8422_2325;

/// 64-bit FNV-1a.
fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The bit patterns of a list of f32 vectors, in order (what the fingerprint hashes).
fn f32_bits<const N: usize>(v: impl Iterator<Item = [f32; N]>) -> Vec<u32> {
    v.flat_map(|a| a.map(f32::to_bits)).collect()
}

/// A hash of what a build reads from a mesh: positions, normals, UVs, triangles, materials
/// and texture sizes (16 hex digits).
pub fn mesh_fingerprint(mesh: &Mesh) -> String {
    let mut h = FNV_START;
    let words = |h: &mut u64, w: &[u32]| *h = fnv(*h, bytemuck::cast_slice(w));
    words(&mut h, &[mesh.positions.len() as u32]);
    let positions: Vec<u64> = mesh
        .positions
        .iter()
        .flat_map(|v| v.to_array())
        .map(f64::to_bits)
        .collect();
    h = fnv(h, bytemuck::cast_slice(&positions));
    words(&mut h, &[mesh.normals.len() as u32]);
    words(&mut h, &f32_bits(mesh.normals.iter().map(|v| v.to_array())));
    words(&mut h, &f32_bits(mesh.uvs.iter().map(|v| v.to_array())));
    words(
        &mut h,
        &mesh
            .triangles
            .iter()
            .flat_map(|t| [t.v[0], t.v[1], t.v[2], t.material])
            .collect::<Vec<_>>(),
    );
    for m in &mesh.materials {
        words(&mut h, &m.base_color.to_array().map(f32::to_bits));
        words(
            &mut h,
            &[
                m.texture.map_or(NONE, |t| t),
                m.alpha_texture.map_or(NONE, |t| t),
            ],
        );
        h = fnv(h, format!("{:?}", m.alpha_mode).as_bytes());
    }
    for t in &mesh.textures {
        h = fnv(h, &[t.width.to_le_bytes(), t.height.to_le_bytes()].concat());
    }
    format!("{h:016x}")
}

/// CPU seconds (user + system) and peak resident set size in bytes of this process, from
/// /proc (zeros where unavailable; /proc counts CPU time in ticks of 1/100 s).
pub fn process_usage() -> (f64, u64) {
    let cpu = std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the command name (which may hold spaces) in parentheses.
            let rest = &s[s.rfind(')')? + 2..];
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?) as f64 / 100.0)
        })
        .unwrap_or(0.0);
    let rss = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024);
    (cpu, rss)
}

mod report;
pub use report::{MergeReport, PlanReport, ShardReport};

mod part;
use part::*;

mod subset;
pub use subset::subset_file;
use subset::*;

mod merge;
pub use merge::{merge, merge_tree};

/// Plan a build of `mesh` in `shards` shards into `dir` (created if needed): build the top of
/// the tree, split the slices below among the shards by estimated work, write the build data,
/// the plan's fragments and the manifest (last). `mesh_path` and `strict` are what the shards
/// load.
#[allow(clippy::too_many_arguments)]
pub fn plan(
    mesh: &Mesh,
    mesh_path: &Path,
    strict: bool,
    opts: &BuildOptions,
    slice_opts: &SliceOptions,
    dir: &Path,
    shards: u32,
    progress: &Progress,
) -> Result<PlanReport, PlanError> {
    let start = Instant::now();
    if shards == 0 || shards > 1 << 16 {
        return Err(PlanError::Input(format!(
            "--shards {shards}: expected 1..=65536"
        )));
    }
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let mesh_abs = std::path::absolute(mesh_path).map_err(io_at(mesh_path))?;
    let (ctx, transform) = Ctx::new(mesh, opts, progress)?;
    let store = Store::new(Some(dir)).map_err(io_at(dir))?;
    let mut entries: Vec<Entry> = Vec::new();
    if !ctx.tris.is_empty() {
        let sh = ctx.root_slice(&store, &store, slice_opts, false)?;
        progress.stage.store(stage::SLICES, Ordering::Relaxed);
        let mut ready = vec![0usize];
        for _ in 0..MAX_ROUNDS {
            if ready.is_empty() {
                break;
            }
            {
                let e = sh.entries.lock().expect("entries");
                let mut q = sh.queue.lock().expect("queue");
                // The root slice comes queued; each round queues exactly what it builds.
                q.clear();
                q.extend(
                    ready
                        .iter()
                        .map(|&id| std::cmp::Reverse((e[id].key, e[id].level, id))),
                );
            }
            let sh_ref = &sh;
            let ctx_ref = &ctx;
            rayon::scope(|s| {
                for _ in &ready {
                    s.spawn(move |s| ctx_ref.run_slice(s, sh_ref));
                }
            });
            if let Some(e) = sh.error.lock().expect("error").take() {
                return Err(e.into());
            }
            // The slices still to build, and whether any is too large a share of the work, or
            // holds more pieces than a slice may (one sibling group, which the builder does not
            // split: its children it does). Slices that end at the last level stay.
            let e = sh.entries.lock().expect("entries");
            let pending: Vec<(usize, u64)> = e
                .iter()
                .enumerate()
                .filter(|(_, x)| x.done.is_none())
                .map(|(i, x)| slice_work(&sh, x).map(|w| (i, w)))
                .collect::<Result<_, _>>()?;
            let total: u64 = pending.iter().map(|p| p.1).sum();
            let limit = total / (SPREAD * shards as u64);
            ready = pending
                .iter()
                .filter(|&&(i, w)| {
                    let big = w > limit || e[i].report.pieces > sh.bounds.pieces;
                    big && e[i].level + e[i].report.depth < opts.levels
                })
                .map(|p| p.0)
                .collect();
        }
        drop(ready);
        entries = sh.entries.into_inner().expect("entries");
    }
    // Number the slices in (level, Morton) order: the plan's files depend on the mesh only.
    let mut order: Vec<usize> = (0..entries.len()).collect();
    order.sort_by_key(|&i| (entries[i].level, entries[i].key));
    let mut rank = vec![0u32; entries.len()];
    for (r, &i) in order.iter().enumerate() {
        rank[i] = r as u32;
    }
    let mut slots: Vec<Option<Entry>> = entries.into_iter().map(Some).collect();
    let mut entries: Vec<Entry> = order
        .iter()
        .map(|&i| slots[i].take().expect("each once"))
        .collect();
    for e in &mut entries {
        if e.parent != NONE {
            e.parent = rank[e.parent as usize];
        }
    }
    // Split the pending slices among the shards (below).
    let limits = Limits {
        levels: opts.levels,
        triangles: ctx.tris.len() as u32,
    };
    // Per pending slice: its index, work and triangles.
    let mut pending: Vec<(u32, u64, u32)> = Vec::new();
    let mut records: Vec<Vec<u8>> = vec![Vec::new(); entries.len()];
    for (i, e) in entries.iter().enumerate() {
        if e.done.is_none() {
            let b = store.get(e.at).map_err(io_at(dir))?;
            let data = SliceData::decode(&b, &limits)
                .map_err(|m| BuildError::BuildData(format!("slice {i}: {m}")))?;
            let mut tris: Vec<u32> = data.voxels.iter().flat_map(|v| v.tris.clone()).collect();
            tris.sort_unstable();
            tris.dedup();
            let work = data.voxels.iter().map(|v| v.work).sum();
            pending.push((i as u32, work, tris.len() as u32));
            records[i] = b;
        }
    }
    let share = split_shards(&pending, &entries, shards);
    let options = PlanOptions::new(opts, slice_opts);
    let options_json = serde_json::to_vec(&options).expect("options serialise");
    let transform_bits = [
        transform.min[0],
        transform.min[1],
        transform.min[2],
        transform.size,
    ]
    .map(|x| format!("{:016x}", x.to_bits()));
    let fingerprint = mesh_fingerprint(mesh);
    // The build data, shard by shard, in table order, its triangles renumbered to the shard's
    // subset; and each shard's subset file.
    let mut data = Vec::new();
    let mut subset_bytes = 0u64;
    let mut plans = Vec::with_capacity(shards as usize);
    for (s, mut list) in share.into_iter().enumerate() {
        list.sort_unstable();
        let mut decoded = Vec::with_capacity(list.len());
        for (i, _, _) in &list {
            decoded.push(
                SliceData::decode(&records[*i as usize], &limits)
                    .map_err(|m| BuildError::BuildData(format!("slice {i}: {m}")))?,
            );
        }
        let mut tris: Vec<u32> = decoded
            .iter()
            .flat_map(|d| d.voxels.iter().flat_map(|v| v.tris.iter().copied()))
            .collect();
        tris.sort_unstable();
        tris.dedup();
        let local: Vec<Vec<u8>> = decoded
            .into_iter()
            .map(|mut d| {
                for v in &mut d.voxels {
                    for t in &mut v.tris {
                        *t = tris.binary_search(t).expect("in the subset") as u32;
                    }
                }
                d.encode()
            })
            .collect();
        let tag = subset_tag(
            &fingerprint,
            &options_json,
            &transform_bits,
            &local.iter().map(|r| r.as_slice()).collect::<Vec<_>>(),
        );
        let sub = encode_subset(mesh, &ctx.tris, &ctx.boundary, &tris, s as u32, shards, tag);
        let sub_name = subset_file(s as u32, shards);
        let sub_path = dir.join(&sub_name);
        crate::io::write_atomic(&sub_path, &sub).map_err(io_at(&sub_path))?;
        let mut slices = Vec::with_capacity(list.len());
        for ((i, w, t), b) in list.iter().zip(&local) {
            let e = &entries[*i as usize];
            slices.push(PlannedSlice {
                entry: *i,
                parent: e.parent,
                level: e.level,
                key: format!("{:032x}", e.key),
                roots: e.report.roots,
                work: *w,
                triangles: *t,
                offset: data.len() as u64,
                bytes: b.len() as u32,
                crc: crc32fast::hash(b),
            });
            data.extend_from_slice(b);
        }
        plans.push(ShardPlan {
            index: s as u32,
            file: shard_file(s as u32, shards),
            work: list.iter().map(|p| p.1).sum(),
            slices,
            triangles_file: sub_name,
            triangles: tris.len() as u32,
            triangles_bytes: sub.len() as u64,
            triangles_crc: crc32fast::hash(&sub[..sub.len() - 4]),
            triangles_tag: format!("{tag:016x}"),
        });
        subset_bytes += sub.len() as u64;
    }
    drop(records);
    let mut manifest = Manifest {
        format: FORMAT,
        plan_id: String::new(),
        mesh: mesh_abs,
        strict,
        mesh_fingerprint: fingerprint,
        triangles: mesh.triangles.len() as u64,
        options,
        transform_bits,
        uniform_color: ctx.uniform_color,
        top_slices: entries.iter().filter(|e| e.done.is_some()).count() as u32,
        slices_bytes: data.len() as u64,
        slices_crc: crc32fast::hash(&data),
        work: pending.iter().map(|p| p.1).sum(),
        shards: plans,
    };
    manifest.plan_id = manifest.id();
    let id = u64::from_str_radix(&manifest.plan_id, 16).expect("hex");
    // Remove an older plan's manifest first: while the new plan is written, none is complete.
    match std::fs::remove_file(dir.join(MANIFEST)) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(PlanError::Io(dir.join(MANIFEST), e)),
    }
    let slices_path = dir.join(SLICES);
    crate::io::write_atomic(&slices_path, &data).map_err(io_at(&slices_path))?;
    // The plan's own fragments.
    let (writer, frags) = PartWriter::new(dir, TOP, id, TOP_INDEX, shards)?;
    let mut fixed = Vec::with_capacity(entries.len());
    let planned: std::collections::HashMap<u32, u32> =
        pending.iter().map(|&(i, _, _)| (i, i)).collect();
    for (i, mut e) in entries.into_iter().enumerate() {
        if let Some(d) = &mut e.done {
            let b = store.get(d.at).map_err(io_at(dir))?;
            d.at = frags.put(&b).map_err(io_at(dir))?;
        }
        fixed.push(PartEntry {
            parent: e.parent,
            planned: planned.get(&(i as u32)).copied(),
            level: e.level,
            key: e.key,
            report: e.report,
            done: e.done,
        });
    }
    let top_bytes = writer.finish(frags, &fixed)?;
    let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
    let mpath = dir.join(MANIFEST);
    crate::io::write_atomic(&mpath, &json).map_err(io_at(&mpath))?;
    progress.stage.store(stage::DONE, Ordering::Relaxed);
    let mean = manifest.work as f64 / shards as f64;
    let (cpu, rss) = process_usage();
    Ok(PlanReport {
        plan: dir.to_path_buf(),
        plan_id: manifest.plan_id.clone(),
        triangles: manifest.triangles,
        levels: opts.levels,
        shards,
        top_slices: manifest.top_slices,
        planned_slices: pending.len() as u32,
        shard_slices: manifest
            .shards
            .iter()
            .map(|s| s.slices.len() as u32)
            .collect(),
        shard_work: manifest
            .shards
            .iter()
            .map(|s| s.work as f64 / Progress::WORK as f64)
            .collect(),
        imbalance: if mean > 0.0 {
            manifest.shards.iter().map(|s| s.work).max().unwrap_or(0) as f64 / mean
        } else {
            1.0
        },
        bytes: data.len() as u64 + top_bytes + json.len() as u64 + subset_bytes,
        shard_triangles: manifest.shards.iter().map(|s| s.triangles).collect(),
        seconds: start.elapsed().as_secs_f64(),
        cpu_seconds: cpu,
        peak_rss_bytes: rss,
    })
}

/// The pending slices `(entry, work, triangles)` cut into `shards` runs in Morton order of their
/// first roots (the key is a level-23 code, so slices of all levels compare): each shard's
/// slices are one region of space, so its triangle subset is about its share of the mesh. A
/// slice weighs its share of all the work plus its share of all the triangles (at least 1 unit:
/// every slice goes somewhere), and goes to the shard whose share of the weight holds the middle
/// of its own; so a shard holds about 2/K of the work and 2/K of the triangles at most, plus one
/// slice, and a dense cluster of triangles with little work spreads over shards.
fn split_shards(
    pending: &[(u32, u64, u32)],
    entries: &[Entry],
    shards: u32,
) -> Vec<Vec<(u32, u64, u32)>> {
    let mut by_place = pending.to_vec();
    by_place.sort_by_key(|&(i, _, _)| (entries[i as usize].key, i));
    let work: u128 = by_place.iter().map(|p| p.1 as u128).sum::<u128>().max(1);
    let tris: u128 = by_place.iter().map(|p| p.2 as u128).sum::<u128>().max(1);
    // Weights scaled by work × triangles, exact in integers: the plan depends on the mesh only.
    let weight = |&(_, w, t): &(u32, u64, u32)| (w as u128 * tris + t as u128 * work).max(1);
    let total: u128 = by_place.iter().map(weight).sum();
    let mut share = vec![Vec::new(); shards as usize];
    let mut before = 0u128;
    for p in by_place {
        let w = weight(&p);
        let mid = 2 * before + w;
        // mid < 2·total ≤ 2^97 and shards ≤ 2^16: no overflow.
        let s = ((mid * shards as u128) / (2 * total)).min(shards as u128 - 1) as usize;
        before += w;
        share[s].push(p);
    }
    share
}

/// A slice's roots' work units, from its build data.
fn slice_work(sh: &Shared, e: &Entry) -> Result<u64, BuildError> {
    let b = sh.store.get(e.at)?;
    let d = SliceData::decode(&b, &sh.limits).map_err(BuildError::BuildData)?;
    Ok(d.voxels.iter().map(|v| v.work).sum())
}

/// Parse `I/K`.
pub fn parse_shard(s: &str) -> Result<(u32, u32), String> {
    let (i, k) = s
        .split_once('/')
        .ok_or_else(|| format!("--shard {s}: expected I/K (e.g. 0/8)"))?;
    let (i, k) = (
        i.trim()
            .parse::<u32>()
            .map_err(|_| format!("--shard {s}: I is not a number"))?,
        k.trim()
            .parse::<u32>()
            .map_err(|_| format!("--shard {s}: K is not a number"))?,
    );
    if i >= k {
        return Err(format!("--shard {s}: expected 0 <= I < K"));
    }
    Ok((i, k))
}

/// Build shard `index` of the plan in `dir` (of `shards`, which must be the plan's count) from
/// its triangle subset file (the shard never reads the mesh) into its part file, atomically.
/// Running it again rebuilds and replaces the part with an equivalent one.
pub fn build_shard(
    m: &Manifest,
    dir: &Path,
    index: u32,
    shards: u32,
    progress: &Progress,
) -> Result<ShardReport, PlanError> {
    let start = Instant::now();
    if shards as usize != m.shards.len() {
        return Err(PlanError::Input(format!(
            "--shard {index}/{shards}: the plan in {} has {} shards",
            dir.display(),
            m.shards.len()
        )));
    }
    let opts = m.options.build_options().map_err(PlanError::Input)?;
    let plan = &m.shards[index as usize];
    let tag = u64::from_str_radix(&plan.triangles_tag, 16)
        .map_err(|_| PlanError::Input("bad triangle subset tag".into()))?;
    let sub = read_subset(
        &dir.join(&plan.triangles_file),
        index,
        shards,
        tag,
        plan.triangles,
        plan.triangles_bytes,
        plan.triangles_crc,
    )?;
    let boundary = if opts.contours {
        sub.boundary
    } else {
        Vec::new()
    };
    let ctx = Ctx::from_parts(
        &sub.mesh,
        &opts,
        sub.tris,
        boundary,
        m.uniform_color,
        progress,
    );
    let id =
        u64::from_str_radix(&m.plan_id, 16).map_err(|_| PlanError::Input("bad plan id".into()))?;
    let spath = dir.join(SLICES);
    let mut sfile = File::open(&spath)
        .map_err(|e| PlanError::Input(format!("{}: {e}; rerun the plan", spath.display())))?;
    let store = Store::new(None).map_err(|e| PlanError::Io(std::env::temp_dir(), e))?;
    let limits = Limits {
        levels: opts.levels,
        triangles: ctx.tris.len() as u32,
    };
    let mut entries = Vec::with_capacity(plan.slices.len());
    for p in &plan.slices {
        let mut b = vec![0u8; p.bytes as usize];
        sfile
            .seek(SeekFrom::Start(p.offset))
            .and_then(|_| sfile.read_exact(&mut b))
            .map_err(io_at(&spath))?;
        let bad = |what: &str| {
            PlanError::Input(format!(
                "{}: slice {} (offset {}): {what}; rerun the plan",
                spath.display(),
                p.entry,
                p.offset
            ))
        };
        if crc32fast::hash(&b) != p.crc {
            return Err(bad("checksum mismatch"));
        }
        let data = SliceData::decode(&b, &limits).map_err(|e| bad(&e))?;
        let key = morton(data.level, data.voxels[0].xyz);
        if format!("{key:032x}") != p.key || data.level != p.level {
            return Err(bad("not the slice the manifest names"));
        }
        let at = store
            .put(&b)
            .map_err(|e| PlanError::Io(std::env::temp_dir(), e))?;
        entries.push(Entry {
            at,
            parent: NONE,
            level: data.level,
            key,
            report: SliceReport {
                level: data.level,
                cube_level: data.cube_level,
                cube: data.cube,
                depth: data.depth,
                roots: data.voxels.len() as u32,
                data_bytes: p.bytes,
                ..Default::default()
            },
            done: None,
        });
    }
    let name = shard_file(index, shards);
    let (writer, frags) = PartWriter::new(dir, &name, id, index, shards)?;
    let n = entries.len();
    let sh = Shared {
        store: &store,
        frags: &frags,
        queue: Mutex::new(
            entries
                .iter()
                .enumerate()
                .map(|(i, e)| std::cmp::Reverse((e.key, e.level, i)))
                .collect(),
        ),
        entries: Mutex::new(entries),
        error: Mutex::new(None),
        limits,
        bounds: SliceOptions {
            target_bytes: m.options.slice_target_bytes as usize,
            max_pieces: m.options.slice_max_pieces as usize,
            dir: None,
        }
        .bounds(),
        recurse: true,
    };
    progress.slices.store(n as u64, Ordering::Relaxed);
    progress.stage.store(stage::SLICES, Ordering::Relaxed);
    let sh_ref = &sh;
    let ctx_ref = &ctx;
    rayon::scope(|s| {
        for _ in 0..n {
            s.spawn(move |s| ctx_ref.run_slice(s, sh_ref));
        }
    });
    if let Some(e) = sh.error.into_inner().expect("error") {
        return Err(e.into());
    }
    let entries = sh.entries.into_inner().expect("entries");
    let build_data_bytes = store.bytes();
    let slices = entries.len() as u64;
    let voxels = entries.iter().map(|e| e.report.voxels).sum();
    let output_bytes = entries.iter().map(|e| e.report.bytes).sum();
    let part = entries_to_part(entries, &|i| (i < n).then(|| plan.slices[i].entry), &|i| {
        plan.slices[i].parent
    });
    let bytes = writer.finish(frags, &part)?;
    progress.stage.store(stage::DONE, Ordering::Relaxed);
    let (cpu, rss) = process_usage();
    Ok(ShardReport {
        plan: dir.to_path_buf(),
        shard: index,
        shards,
        output: dir.join(name),
        planned_slices: n as u32,
        triangles: plan.triangles,
        triangles_bytes: plan.triangles_bytes,
        slices,
        voxels,
        output_bytes,
        bytes,
        build_data_bytes,
        seconds: start.elapsed().as_secs_f64(),
        cpu_seconds: cpu,
        peak_rss_bytes: rss,
    })
}

#[cfg(test)]
mod tests;
