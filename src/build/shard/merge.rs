//! The merge: check every part of a plan against its manifest and join their fragments as one
//! process joins them (the same bytes as a build in one process).

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Mutex;
use std::time::Instant;

use super::part::{open_part, Part};
use super::{process_usage, Manifest, MergeReport, PlanError, MANIFEST, TOP, TOP_INDEX};
use crate::build::build_slice::{join, Entry, NONE};
use crate::build::{finish, stage, Built, Progress};

/// Check every part of the plan in `dir` against the manifest, join them into the tree and
/// write it to `out` (atomically): the same bytes as a build in one process. `progress` counts
/// the slices joined (`slices_done` of `slices`).
pub fn merge(dir: &Path, out: &Path, progress: &Progress) -> Result<MergeReport, PlanError> {
    let start = Instant::now();
    let (built, mut report) = merge_tree(dir, progress)?;
    report.file_bytes = crate::octree::file::write(out, &built.tree, built.transform)
        .map_err(|e| PlanError::Input(format!("{}: {e}", out.display())))?;
    report.output = out.to_path_buf();
    report.voxels = built.tree.voxel_count();
    let (cpu, rss) = process_usage();
    report.cpu_seconds = cpu;
    report.peak_rss_bytes = rss;
    report.seconds = start.elapsed().as_secs_f64();
    Ok(report)
}

/// [`merge`] without writing: the tree and the report.
pub fn merge_tree(dir: &Path, progress: &Progress) -> Result<(Built, MergeReport), PlanError> {
    let start = Instant::now();
    let m = Manifest::read(dir)?;
    let opts = m.options.build_options().map_err(PlanError::Input)?;
    let transform = m.transform().map_err(PlanError::Input)?;
    let id =
        u64::from_str_radix(&m.plan_id, 16).map_err(|_| PlanError::Input("bad plan id".into()))?;
    let k = m.shards.len() as u32;
    let top = open_part(&dir.join(TOP), id, TOP_INDEX, k, 0)?;
    let mut parts = vec![];
    for s in &m.shards {
        parts.push(open_part(&dir.join(&s.file), id, s.index, k, s.index + 1)?);
    }
    // The plan's table, then each shard's slices: the planned ones fill the plan's entries.
    let name = |p: &Part| p.path.display().to_string();
    let mut entries: Vec<Entry> = Vec::with_capacity(top.entries.len());
    for (i, e) in top.entries.iter().enumerate() {
        if e.parent != NONE && e.parent as usize >= i {
            return Err(PlanError::Input(format!(
                "{}: corrupt: slice {i}'s parent",
                name(&top)
            )));
        }
        entries.push(Entry {
            at: (0, 0),
            parent: e.parent,
            level: e.level,
            key: e.key,
            report: e.report.clone(),
            done: None,
        });
    }
    let mut top_parts = top;
    for (i, e) in std::mem::take(&mut top_parts.entries)
        .into_iter()
        .enumerate()
    {
        entries[i].done = e.done;
    }
    let mut part_bytes = top_parts.len;
    for (s, part) in parts.iter_mut().enumerate() {
        part_bytes += part.len;
        let plan = &m.shards[s];
        let pname = name(part);
        let bad = |what: String| PlanError::Input(format!("{pname}: {what}; rerun shard {s}/{k}"));
        let list = std::mem::take(&mut part.entries);
        let mut seen = vec![false; plan.slices.len()];
        let mut global = Vec::with_capacity(list.len());
        for (j, e) in list.iter().enumerate() {
            match e.planned {
                Some(p) => {
                    let at = plan
                        .slices
                        .iter()
                        .position(|x| x.entry == p)
                        .ok_or_else(|| bad(format!("stale: slice {p} is not this shard's")))?;
                    let x = &plan.slices[at];
                    let t = entries
                        .get(p as usize)
                        .ok_or_else(|| bad(format!("corrupt: slice {p}")))?;
                    if seen[at]
                        || t.done.is_some()
                        || format!("{:032x}", e.key) != x.key
                        || e.level != x.level
                        || e.parent != x.parent
                    {
                        return Err(bad(format!("stale: slice {p} does not match the plan")));
                    }
                    seen[at] = true;
                    global.push(p);
                }
                None => {
                    if e.parent as usize >= j {
                        return Err(bad(format!("corrupt: slice {j}'s parent")));
                    }
                    global.push(u32::MAX);
                }
            }
        }
        if let Some(miss) = seen.iter().position(|s| !s) {
            return Err(bad(format!(
                "incomplete: planned slice {} is missing",
                plan.slices[miss].entry
            )));
        }
        for (j, e) in list.into_iter().enumerate() {
            if e.done.is_none() {
                return Err(bad(format!("incomplete: slice {j} was not built")));
            }
            if let Some(p) = e.planned {
                let t = &mut entries[p as usize];
                let estimate = t.report.estimate_bytes;
                t.report = e.report;
                t.report.estimate_bytes = estimate;
                t.done = e.done;
            } else {
                let parent = global[e.parent as usize];
                global[j] = entries.len() as u32;
                entries.push(Entry {
                    at: (0, 0),
                    parent,
                    level: e.level,
                    key: e.key,
                    report: e.report,
                    done: e.done,
                });
            }
        }
    }
    if let Some((i, _)) = entries.iter().enumerate().find(|(_, e)| e.done.is_none()) {
        return Err(PlanError::Input(format!(
            "{}: slice {i} is in no shard",
            dir.join(MANIFEST).display()
        )));
    }
    let mut files: Vec<(PathBuf, File)> = vec![(top_parts.path, top_parts.file)];
    files.extend(parts.into_iter().map(|p| (p.path, p.file)));
    let files = Mutex::new(files);
    let failure: Mutex<Option<String>> = Mutex::new(None);
    let get = |src: u32, (at, len): (u64, u32)| -> std::io::Result<Vec<u8>> {
        let mut f = files
            .lock()
            .map_err(|_| std::io::Error::other("poisoned"))?;
        let (path, file) = &mut f[src as usize];
        let mut b = vec![0u8; len as usize];
        file.seek(SeekFrom::Start(at))?;
        file.read_exact(&mut b)?;
        let ok = b.len() >= 8 && {
            let (body, crc) = b.split_at(b.len() - 4);
            crc32fast::hash(body).to_le_bytes() == crc
        };
        if !ok {
            let what = if src == 0 {
                "rerun the plan".to_string()
            } else {
                format!("rerun shard {}/{k}", src - 1)
            };
            let msg = format!(
                "{}: corrupt: fragment at offset {at} fails its checksum; {what}",
                path.display()
            );
            *failure.lock().expect("failure") = Some(msg.clone());
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, msg));
        }
        Ok(b)
    };
    progress
        .slices
        .store(entries.len() as u64, Ordering::Relaxed);
    progress.stage.store(stage::SLICES, Ordering::Relaxed);
    let slices = entries.len() as u64;
    let frag = if m.triangles > 0 {
        let r = join(entries, &get, Some(progress));
        if let Some(msg) = failure.lock().expect("failure").take() {
            return Err(PlanError::Input(msg));
        }
        Some(
            r.map_err(|e| PlanError::Input(format!("{}: {e}", dir.display())))?
                .0,
        )
    } else {
        None
    };
    let tree = finish(&opts, m.uniform_color, frag, progress);
    let (cpu, rss) = process_usage();
    Ok((
        Built {
            tree,
            transform,
            color_varies: m.uniform_color.is_none(),
            uniform_color: m.uniform_color,
        },
        MergeReport {
            plan: dir.to_path_buf(),
            output: PathBuf::new(),
            shards: k,
            voxels: 0,
            file_bytes: 0,
            slices,
            part_bytes,
            seconds: start.elapsed().as_secs_f64(),
            cpu_seconds: cpu,
            peak_rss_bytes: rss,
        },
    ))
}
