//! The part files of a sharded build: a header, the fragments, the slice table and a footer
//! (layout in docs/DISTRIBUTED.md).

use super::*;

pub(super) fn put_var(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push(v as u8 | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

pub(super) struct Cursor<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl Cursor<'_> {
    pub(super) fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let s = self
            .b
            .get(self.at..self.at.saturating_add(n))
            .ok_or_else(|| format!("table truncated at byte {}", self.at))?;
        self.at += n;
        Ok(s)
    }
    pub(super) fn var(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for i in 0..10 {
            let b = self.take(1)?[0];
            v |= ((b & 0x7f) as u64) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!("varint too long at byte {}", self.at))
    }
    pub(super) fn var32(&mut self) -> Result<u32, String> {
        u32::try_from(self.var()?).map_err(|_| format!("value out of range at byte {}", self.at))
    }
}

/// A slice as a part file's table stores it.
pub(super) struct PartEntry {
    /// Parent: `Some(local index)` or, for a planned slice, the plan's table.
    pub(super) parent: u32,
    /// The planned slice (its index in the plan's table) this entry is, if it is one.
    pub(super) planned: Option<u32>,
    pub(super) level: u32,
    pub(super) key: u128,
    pub(super) report: SliceReport,
    pub(super) done: Option<Done>,
}

pub(super) fn encode_table(entries: &[PartEntry]) -> Vec<u8> {
    let mut t = Vec::new();
    put_var(&mut t, entries.len() as u64);
    for e in entries {
        put_var(&mut t, e.parent as u64);
        put_var(&mut t, e.planned.map_or(0, |p| p as u64 + 1));
        t.push(e.level as u8);
        t.extend(e.key.to_le_bytes());
        let r = &e.report;
        t.extend([r.cube_level as u8, r.depth as u8]);
        for c in r.cube {
            put_var(&mut t, c as u64);
        }
        put_var(&mut t, r.roots as u64);
        put_var(&mut t, r.pieces);
        t.extend(r.estimate_bytes.to_bits().to_le_bytes());
        for v in [r.voxels, r.bytes, r.data_bytes as u64, r.children as u64] {
            put_var(&mut t, v);
        }
        match &e.done {
            None => t.push(0),
            Some(d) => {
                t.push(1);
                put_var(&mut t, d.at.0);
                put_var(&mut t, d.at.1 as u64);
                for v in [d.nodes, d.contours, d.attrs] {
                    put_var(&mut t, v as u64);
                }
                put_var(&mut t, d.slots.len() as u64);
                let mut prev = 0;
                for &s in &d.slots {
                    put_var(&mut t, (s - prev) as u64);
                    prev = s;
                }
            }
        }
    }
    t
}

pub(super) fn decode_table(b: &[u8], src: u32) -> Result<Vec<PartEntry>, String> {
    let mut c = Cursor { b, at: 0 };
    let n = c.var()? as usize;
    let mut out = Vec::with_capacity(n.min(b.len() / 20));
    for i in 0..n {
        let parent = c.var32()?;
        let planned = match c.var32()? {
            0 => None,
            p => Some(p - 1),
        };
        let level = c.take(1)?[0] as u32;
        let key = u128::from_le_bytes(c.take(16)?.try_into().expect("16 bytes"));
        let h = c.take(2)?;
        let (cube_level, depth) = (h[0] as u32, h[1] as u32);
        let cube = [c.var32()?, c.var32()?, c.var32()?];
        let roots = c.var32()?;
        let pieces = c.var()?;
        let estimate = f64::from_bits(u64::from_le_bytes(c.take(8)?.try_into().expect("8")));
        let (voxels, bytes) = (c.var()?, c.var()?);
        let (data_bytes, children) = (c.var32()?, c.var32()?);
        if level > MAX_LEVELS || cube_level > level || depth == 0 || level + depth > MAX_LEVELS {
            return Err(format!("slice {i}: levels out of range"));
        }
        let done = match c.take(1)?[0] {
            0 => None,
            1 => {
                let at = (c.var()?, c.var32()?);
                let (nodes, contours, attrs) = (c.var32()?, c.var32()?, c.var32()?);
                let k = c.var()? as usize;
                if k != roots as usize {
                    return Err(format!("slice {i}: {k} root slots for {roots} roots"));
                }
                let mut slots = Vec::with_capacity(k.min(b.len()));
                let mut s = 0u32;
                for j in 0..k {
                    let d = c.var32()?;
                    if j > 0 && d == 0 {
                        return Err(format!("slice {i}: slots not increasing"));
                    }
                    s = s
                        .checked_add(d)
                        .ok_or_else(|| format!("slice {i}: slot out of range"))?;
                    slots.push(s);
                }
                Some(Done {
                    src,
                    at,
                    slots,
                    nodes,
                    contours,
                    attrs,
                })
            }
            f => return Err(format!("slice {i}: unknown flag {f}")),
        };
        out.push(PartEntry {
            parent,
            planned,
            level,
            key,
            report: SliceReport {
                level,
                cube_level,
                cube,
                depth,
                roots,
                pieces,
                estimate_bytes: estimate,
                voxels,
                bytes,
                data_bytes,
                children,
            },
            done,
        });
    }
    if c.at != b.len() {
        return Err(format!("{} bytes after the table", b.len() - c.at));
    }
    Ok(out)
}

pub(super) fn header(plan_id: u64, index: u32, shards: u32) -> Vec<u8> {
    let mut h = PART_MAGIC.to_vec();
    h.extend(plan_id.to_le_bytes());
    h.extend(index.to_le_bytes());
    h.extend(shards.to_le_bytes());
    let crc = crc32fast::hash(&h);
    h.extend(crc.to_le_bytes());
    h
}

/// A part file being written: a temporary file in the plan folder, renamed to its name once
/// complete, so a process that dies leaves nothing that the merge would take.
pub(super) struct PartWriter {
    pub(super) tmp: tempfile::NamedTempFile,
    pub(super) path: PathBuf,
}

impl PartWriter {
    pub(super) fn new(
        dir: &Path,
        name: &str,
        plan_id: u64,
        index: u32,
        shards: u32,
    ) -> Result<(PartWriter, Store), PlanError> {
        let path = dir.join(name);
        let mut tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(dir)
            .map_err(io_at(dir))?;
        tmp.write_all(&header(plan_id, index, shards))
            .map_err(io_at(tmp.path()))?;
        let file = tmp.as_file().try_clone().map_err(io_at(tmp.path()))?;
        Ok((PartWriter { tmp, path }, Store::from_file(file, HEADER)))
    }

    /// Write the table and the footer after the fragments in `store`, sync and rename.
    pub(super) fn finish(self, store: Store, entries: &[PartEntry]) -> Result<u64, PlanError> {
        let tmp_path = self.tmp.path().to_path_buf();
        let at = io_at(&tmp_path);
        let (mut file, end) = store.into_file().map_err(&at)?;
        let table = encode_table(entries);
        let mut tail = table.clone();
        tail.extend(end.to_le_bytes());
        tail.extend((table.len() as u32).to_le_bytes());
        tail.extend(crc32fast::hash(&table).to_le_bytes());
        tail.extend(END_MAGIC);
        file.seek(SeekFrom::Start(end)).map_err(&at)?;
        file.write_all(&tail).map_err(&at)?;
        file.sync_all().map_err(&at)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&tmp_path, std::fs::Permissions::from_mode(0o644))
                .map_err(&at)?;
        }
        let path = self.path;
        self.tmp
            .persist(&path)
            .map_err(|e| PlanError::Io(path.clone(), e.error))?;
        Ok(end + tail.len() as u64)
    }
}

/// A part file opened for the merge: header and table checked.
pub(super) struct Part {
    pub(super) path: PathBuf,
    pub(super) file: File,
    pub(super) len: u64,
    pub(super) entries: Vec<PartEntry>,
}

pub(super) fn open_part(
    path: &Path,
    plan_id: u64,
    index: u32,
    shards: u32,
    src: u32,
) -> Result<Part, PlanError> {
    let name = path.display();
    let rerun = if index == TOP_INDEX {
        "rerun the plan".to_string()
    } else {
        format!("rerun shard {index}/{shards}")
    };
    let bad = |what: String| PlanError::Input(format!("{name}: {what}; {rerun}"));
    let mut file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(bad("missing (the step did not finish)".into()))
        }
        Err(e) => return Err(PlanError::Io(path.to_path_buf(), e)),
    };
    let len = file.metadata().map_err(io_at(path))?.len();
    if len < HEADER + FOOTER {
        return Err(bad(format!("corrupt: {len} bytes, too short")));
    }
    let mut h = vec![0u8; HEADER as usize];
    file.read_exact(&mut h).map_err(io_at(path))?;
    let word = |b: &[u8], o: usize| u32::from_le_bytes(b[o..o + 4].try_into().expect("4"));
    if h[..8] != PART_MAGIC || crc32fast::hash(&h[..24]) != word(&h, 24) {
        return Err(bad("corrupt: not a part file (header)".into()));
    }
    let id = u64::from_le_bytes(h[8..16].try_into().expect("8"));
    let (i, k) = (word(&h, 16), word(&h, 20));
    if id != plan_id {
        return Err(bad(format!(
            "stale: written for plan {id:016x}, the manifest's is {plan_id:016x}"
        )));
    }
    if (i, k) != (index, shards) {
        return Err(bad(format!("stale: holds shard {i}/{k}")));
    }
    let mut f = vec![0u8; FOOTER as usize];
    file.seek(SeekFrom::Start(len - FOOTER))
        .map_err(io_at(path))?;
    file.read_exact(&mut f).map_err(io_at(path))?;
    let start = u64::from_le_bytes(f[..8].try_into().expect("8"));
    let (tlen, crc) = (word(&f, 8) as u64, word(&f, 12));
    if f[16..] != END_MAGIC || start < HEADER || start.checked_add(tlen) != Some(len - FOOTER) {
        return Err(bad("corrupt: truncated or damaged (footer)".into()));
    }
    let mut table = vec![0u8; tlen as usize];
    file.seek(SeekFrom::Start(start)).map_err(io_at(path))?;
    file.read_exact(&mut table).map_err(io_at(path))?;
    if crc32fast::hash(&table) != crc {
        return Err(bad("corrupt: table checksum mismatch".into()));
    }
    let entries = decode_table(&table, src).map_err(|e| bad(format!("corrupt: {e}")))?;
    for (j, e) in entries.iter().enumerate() {
        if let Some(d) = &e.done {
            if d.at.0 < HEADER || d.at.0 + d.at.1 as u64 > start {
                return Err(bad(format!("corrupt: slice {j} outside the file")));
            }
        }
    }
    Ok(Part {
        path: path.to_path_buf(),
        file,
        len,
        entries,
    })
}

pub(super) fn entries_to_part(
    entries: Vec<Entry>,
    planned: &dyn Fn(usize) -> Option<u32>,
    parent_of_root: &dyn Fn(usize) -> u32,
) -> Vec<PartEntry> {
    entries
        .into_iter()
        .enumerate()
        .map(|(i, e)| PartEntry {
            parent: if e.parent == NONE {
                parent_of_root(i)
            } else {
                e.parent
            },
            planned: planned(i),
            level: e.level,
            key: e.key,
            report: e.report,
            done: e.done,
        })
        .collect()
}
