//! Build data: what a parent slice writes for each child slice ([`SliceData`], [`VoxelData`]),
//! its bytes (docs/BUILD.md) and the temporary [`Store`] that holds it until a thread builds
//! the child.

use std::io::{Read, Seek, SeekFrom, Write};
use std::sync::Mutex;

use crate::octree::MAX_LEVELS;

use super::{REFINE_ATTRIBUTES, REFINE_GEOMETRY};

const MAGIC: [u8; 4] = *b"EBD2";

/// The build data of one voxel whose children are still to be built.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VoxelData {
    /// [`REFINE_GEOMETRY`] and/or [`REFINE_ATTRIBUTES`].
    pub flags: u8,
    /// Integer coordinates at the slice's level.
    pub xyz: [u32; 3],
    /// The node slot reserved for this voxel in the parent slice's fragment.
    pub slot: u32,
    /// Progress units ([`Progress::WORK`]) that the voxel's subtree reports.
    pub work: u64,
    /// The triangles whose pieces the voxel holds, increasing.
    pub tris: Vec<u32>,
    /// (level, contour word) of every ancestor with a contour, and the voxel's own, by level.
    pub contours: Vec<(u32, u32)>,
}

/// One unbuilt slice: its place in the tree and its root voxels' build data.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SliceData {
    /// Level of the root voxels.
    pub level: u32,
    pub cube_level: u32,
    pub cube: [u32; 3],
    /// Levels of voxels the slice builds below its roots.
    pub depth: u32,
    /// In Morton order.
    pub voxels: Vec<VoxelData>,
}

/// What build data may hold, to check it on load.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub levels: u32,
    pub triangles: u32,
}

fn put_var(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push(v as u8 | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn byte(&mut self) -> Result<u8, String> {
        let v = *self
            .b
            .get(self.at)
            .ok_or_else(|| format!("truncated at byte {}", self.at))?;
        self.at += 1;
        Ok(v)
    }
    fn var(&mut self) -> Result<u64, String> {
        let mut v = 0u64;
        for i in 0..10 {
            let b = self.byte()?;
            v |= ((b & 0x7f) as u64) << (7 * i);
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!("varint too long at byte {}", self.at))
    }
    fn var32(&mut self, what: &str) -> Result<u32, String> {
        u32::try_from(self.var()?).map_err(|_| format!("{what} out of range"))
    }
    fn word(&mut self) -> Result<u32, String> {
        let mut w = [0u8; 4];
        for x in &mut w {
            *x = self.byte()?;
        }
        Ok(u32::from_le_bytes(w))
    }
}

impl SliceData {
    /// Serialise: a magic, the slice header, per voxel its data (varints, triangle indices as
    /// deltas, contour words little-endian), and a CRC-32 of all of it (docs/BUILD.md).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.extend([self.level as u8, self.cube_level as u8, self.depth as u8]);
        for c in self.cube {
            put_var(&mut out, c as u64);
        }
        put_var(&mut out, self.voxels.len() as u64);
        let shift = self.level - self.cube_level;
        let mut slot = 0u32;
        for v in &self.voxels {
            out.push(v.flags);
            for (x, c) in v.xyz.iter().zip(self.cube) {
                put_var(&mut out, (x - (c << shift)) as u64);
            }
            put_var(&mut out, (v.slot - slot) as u64);
            slot = v.slot;
            put_var(&mut out, v.work);
            put_var(&mut out, v.tris.len() as u64);
            let mut prev = 0u32;
            for (i, &t) in v.tris.iter().enumerate() {
                put_var(&mut out, (t - prev - (i > 0) as u32) as u64);
                prev = t;
            }
            let mask = v.contours.iter().fold(0u32, |m, &(l, _)| m | 1 << l);
            put_var(&mut out, mask as u64);
            for &(_, w) in &v.contours {
                out.extend(w.to_le_bytes());
            }
        }
        let crc = crc32fast::hash(&out);
        out.extend(crc.to_le_bytes());
        out
    }

    /// Deserialise and check what [`SliceData::encode`] wrote: any damage is an error.
    pub fn decode(b: &[u8], limits: &Limits) -> Result<SliceData, String> {
        if b.len() < MAGIC.len() + 4 || b[..4] != MAGIC {
            return Err("not build data (wrong magic)".into());
        }
        let (body, crc) = b.split_at(b.len() - 4);
        if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err("checksum mismatch".into());
        }
        let mut r = Reader { b: body, at: 4 };
        let (level, cube_level, depth) = (r.byte()? as u32, r.byte()? as u32, r.byte()? as u32);
        // A child slice's cube holds whole sibling groups (their children share DXT blocks).
        if cube_level > level
            || (level > 0 && cube_level == level)
            || level >= limits.levels
            || depth == 0
            || level + depth > limits.levels
            || limits.levels > MAX_LEVELS
        {
            return Err(format!(
                "levels out of range: cube {cube_level}, voxels {level}, depth {depth}"
            ));
        }
        let mut cube = [0u32; 3];
        for c in &mut cube {
            *c = r.var32("cube")?;
            if cube_level < 32 && *c >> cube_level != 0 {
                return Err(format!("cube coordinate {c} outside level {cube_level}"));
            }
        }
        let n = r.var()? as usize;
        let shift = level - cube_level;
        // Each voxel takes at least 7 bytes: no allocation larger than the input.
        let mut voxels = Vec::with_capacity(n.min(body.len() / 7));
        let mut slot = 0u32;
        for i in 0..n {
            let flags = r.byte()?;
            if flags & !(REFINE_GEOMETRY | REFINE_ATTRIBUTES) != 0 {
                return Err(format!("voxel {i}: unknown flags {flags:#x}"));
            }
            let mut xyz = [0u32; 3];
            for (x, c) in xyz.iter_mut().zip(cube) {
                let d = r.var32("position")?;
                if shift < 32 && d >> shift != 0 {
                    return Err(format!("voxel {i}: position outside the cube"));
                }
                *x = (c << shift) | d;
            }
            let ds = r.var32("slot")?;
            if i > 0 && ds == 0 {
                return Err(format!("voxel {i}: slot not increasing"));
            }
            slot = slot
                .checked_add(ds)
                .ok_or_else(|| format!("voxel {i}: slot out of range"))?;
            let work = r.var()?;
            let nt = r.var()? as usize;
            if nt == 0 || nt > limits.triangles as usize {
                return Err(format!("voxel {i}: {nt} triangles"));
            }
            let mut tris = Vec::with_capacity(nt.min(body.len()));
            let mut t = 0u64;
            for j in 0..nt {
                t = t.saturating_add(r.var()?).saturating_add((j > 0) as u64);
                if t >= limits.triangles as u64 {
                    return Err(format!("voxel {i}: triangle {t} out of range"));
                }
                tris.push(t as u32);
            }
            let mask = r.var32("contour mask")?;
            if mask & 1 != 0 || (level < 31 && mask >> (level + 1) != 0) {
                return Err(format!(
                    "voxel {i}: contour mask {mask:#x} outside its levels"
                ));
            }
            let mut contours = Vec::with_capacity(mask.count_ones() as usize);
            for l in (1..=level).filter(|l| mask >> l & 1 != 0) {
                contours.push((l, r.word()?));
            }
            voxels.push(VoxelData {
                flags,
                xyz,
                slot,
                work,
                tris,
                contours,
            });
        }
        if r.at != body.len() {
            return Err(format!("{} bytes after the last voxel", body.len() - r.at));
        }
        Ok(SliceData {
            level,
            cube_level,
            cube,
            depth,
            voxels,
        })
    }
}

/// The build data store: one unnamed temporary file, appended to by parents and read back once
/// by each child slice. The system removes it when it is closed, whatever ends the build.
pub struct Store {
    file: Mutex<(std::fs::File, u64)>,
}

impl Store {
    pub fn new(dir: Option<&std::path::Path>) -> std::io::Result<Store> {
        let file = match dir {
            Some(d) => tempfile::tempfile_in(d)
                .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", d.display())))?,
            None => tempfile::tempfile()?,
        };
        Ok(Store {
            file: Mutex::new((file, 0)),
        })
    }

    /// A store in an open file whose records start at `start` (what lies before is the
    /// caller's).
    pub fn from_file(file: std::fs::File, start: u64) -> Store {
        Store {
            file: Mutex::new((file, start)),
        }
    }

    /// The file and the offset where the next record would go.
    pub fn into_file(self) -> std::io::Result<(std::fs::File, u64)> {
        self.file
            .into_inner()
            .map_err(|_| std::io::Error::other("poisoned"))
    }

    /// Append a record; its offset and length.
    pub fn put(&self, bytes: &[u8]) -> std::io::Result<(u64, u32)> {
        self.put_parts(&[bytes])
    }

    /// Append a record made of `parts`, one after the other.
    pub fn put_parts(&self, parts: &[&[u8]]) -> std::io::Result<(u64, u32)> {
        let total: usize = parts.iter().map(|p| p.len()).sum();
        let len = u32::try_from(total).map_err(std::io::Error::other)?;
        let mut g = self
            .file
            .lock()
            .map_err(|_| std::io::Error::other("poisoned"))?;
        let at = g.1;
        g.0.seek(SeekFrom::Start(at))?;
        for p in parts {
            g.0.write_all(p)?;
        }
        g.1 += len as u64;
        Ok((at, len))
    }

    pub fn get(&self, (at, len): (u64, u32)) -> std::io::Result<Vec<u8>> {
        let mut g = self
            .file
            .lock()
            .map_err(|_| std::io::Error::other("poisoned"))?;
        g.0.seek(SeekFrom::Start(at))?;
        let mut b = vec![0u8; len as usize];
        g.0.read_exact(&mut b)?;
        Ok(b)
    }

    /// Bytes written so far.
    pub fn bytes(&self) -> u64 {
        self.file.lock().map_or(0, |g| g.1)
    }
}
