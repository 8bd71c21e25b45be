//! The `.esvo` file: a header, a slice directory and checksummed slice payloads (paper §7).
//!
//! A slice's payload (one level of one cubic region) is encoded and decoded in
//! [`super::slice`]; this module arranges slices into a file. The directory lists slices breadth first, each slice's children
//! contiguous and in Morton order; a slice may have many children (its cube split at any finer
//! level), so any subset of slices can later be streamed. See docs/FORMAT.md.

use std::path::Path;

use crate::io::write_atomic_with;

use super::slice::{decode_slice, encode_slice, has_split, morton, payload_bytes, Voxel};
use super::transform::Transform;
use super::tree::{AttributeKind, VoxelTree};
use super::MAX_LEVELS;

pub const MAGIC: [u8; 8] = *b"ESVO\0\r\n\x1a";
/// File format version: 2 since DXT payloads hold packed sibling-group blocks (version 1 held one
/// block per pair of sibling nodes).
pub const VERSION: u32 = 2;
pub const HEADER_BYTES: usize = 128;
pub const DIR_ENTRY_BYTES: usize = 48;
/// Target payload size of one slice.
pub const SLICE_BYTES: usize = 1 << 20;
/// Header flag: the octree carries contours.
pub const FLAG_CONTOURS: u32 = 1;
/// Header flag: every voxel has the one colour at header offset 28; the payloads store normals
/// only.
pub const FLAG_UNIFORM_COLOR: u32 = 2;
pub(crate) const NONE: u32 = u32::MAX;

/// One slice directory entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct SliceInfo {
    pub node_level: u32,
    pub cube_level: u32,
    pub cube: [u32; 3],
    pub parent: u32,
    pub first_child: u32,
    pub child_count: u32,
    pub node_count: u32,
    pub offset: u64,
    pub len: u32,
    pub crc: u32,
}

/// The decoded header.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Header {
    pub version: u32,
    pub flags: u32,
    pub attributes: AttributeKind,
    pub levels: u32,
    pub slice_count: u32,
    pub directory_offset: u64,
    pub transform: Transform,
    /// The one colour (sRGB RGBA8) of every voxel ([`FLAG_UNIFORM_COLOR`]).
    pub uniform_color: Option<[u8; 4]>,
}

/// A whole file, decoded.
#[derive(Clone, Debug)]
pub struct EsvoFile {
    pub header: Header,
    pub slices: Vec<SliceInfo>,
    pub tree: VoxelTree,
    pub file_bytes: u64,
}

/// What is wrong with a file, and where.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("header: {0}")]
    Header(String),
    #[error("unsupported version {found} (this build reads version {VERSION})")]
    Version { found: u32 },
    #[error("slice directory at byte {offset}: {what}")]
    Directory { offset: u64, what: String },
    #[error("slice {id} (level {level}, payload at byte {offset}): {what}")]
    Slice {
        id: u32,
        level: u32,
        offset: u64,
        what: String,
    },
    #[error("cannot write: {0}")]
    Encode(String),
}

struct Pending {
    node_level: u32,
    cube_level: u32,
    voxels: Vec<Voxel>,
}

/// Partition level-`level` voxels (Morton order) among cubes of `cube_level`.
fn partition(voxels: Vec<Voxel>, level: u32, cube_level: u32) -> Vec<([u32; 3], Vec<Voxel>)> {
    let shift = level - cube_level;
    let mut parts: Vec<([u32; 3], Vec<Voxel>)> = Vec::new();
    for v in voxels {
        let c = v.xyz.map(|x| x >> shift);
        match parts.last_mut() {
            Some((k, list)) if *k == c => list.push(v),
            _ => parts.push((c, vec![v])),
        }
    }
    parts
}

/// Serialise a tree: header, directory, payloads. Deterministic.
pub fn encode(tree: &VoxelTree, transform: Transform) -> Result<Vec<u8>, FormatError> {
    encode_with_slice_bytes(tree, transform, SLICE_BYTES)
}

/// [`encode`] with another target payload size per slice (smaller slices stream at a finer
/// grain; tests use them to get many slices out of small trees).
pub fn encode_with_slice_bytes(
    tree: &VoxelTree,
    transform: Transform,
    slice_bytes: usize,
) -> Result<Vec<u8>, FormatError> {
    let mut payloads: Vec<u8> = Vec::new();
    let head = encode_to(tree, transform, slice_bytes, &mut |w| {
        payloads.extend_from_slice(bytemuck::cast_slice(w));
        Ok(())
    })?;
    let mut out = head;
    out.extend_from_slice(&payloads);
    Ok(out)
}

/// Encode the slices of `tree` one by one, handing each payload to `payload` as it is made
/// (in file order); returns the header and the directory, which precede the payloads in the
/// file. The payloads are never all in memory at once.
fn encode_to(
    tree: &VoxelTree,
    transform: Transform,
    slice_bytes: usize,
    payload: &mut dyn FnMut(&[u32]) -> std::io::Result<()>,
) -> Result<Vec<u8>, FormatError> {
    tree.check().map_err(FormatError::Encode)?;
    let mut infos: Vec<SliceInfo> = Vec::new();
    let mut queue = std::collections::VecDeque::new();
    queue.push_back(Pending {
        node_level: 0,
        cube_level: 0,
        voxels: vec![Voxel {
            parent: NONE,
            slot: 0,
            xyz: [0; 3],
        }],
    });
    infos.push(SliceInfo {
        node_level: 0,
        cube_level: 0,
        cube: [0; 3],
        parent: NONE,
        first_child: 0,
        child_count: 0,
        node_count: 1,
        offset: 0,
        len: 0,
        crc: 0,
    });
    let mut id = 0usize;
    // Payload offsets from the first payload's start, until the directory's size is known.
    let mut offset = 0u64;
    while let Some(p) = queue.pop_front() {
        let mut next = Vec::new();
        let words = encode_slice(tree, &p.voxels, &mut next);
        drop(p.voxels);
        let bytes: &[u8] = bytemuck::cast_slice(&words);
        infos[id].offset = offset;
        infos[id].len = bytes.len() as u32;
        infos[id].crc = crc32fast::hash(bytes);
        offset += bytes.len() as u64;
        payload(&words)?;
        drop(words);
        let n1 = p.node_level + 1;
        if n1 < tree.levels && has_split(tree, &next) {
            // Smallest cube level whose parts all fit the slice target.
            let mut cl = p.cube_level;
            while cl < p.node_level {
                let fits = partition(next.clone(), n1, cl)
                    .iter()
                    .all(|(_, v)| payload_bytes(tree, v) <= slice_bytes);
                if fits {
                    break;
                }
                cl += 1;
            }
            let first = infos.len() as u32;
            for (cube, voxels) in partition(next, n1, cl) {
                if !has_split(tree, &voxels) {
                    continue;
                }
                infos.push(SliceInfo {
                    node_level: n1,
                    cube_level: cl,
                    cube,
                    parent: id as u32,
                    first_child: 0,
                    child_count: 0,
                    node_count: voxels.len() as u32,
                    offset: 0,
                    len: 0,
                    crc: 0,
                });
                queue.push_back(Pending {
                    node_level: n1,
                    cube_level: cl,
                    voxels,
                });
            }
            infos[id].first_child = first;
            infos[id].child_count = infos.len() as u32 - first;
        }
        id += 1;
    }
    let dir_offset = HEADER_BYTES as u64;
    let base = dir_offset + (infos.len() * DIR_ENTRY_BYTES) as u64 + 4;
    for info in &mut infos {
        info.offset += base;
    }
    let mut out = Vec::with_capacity(base as usize);
    out.extend_from_slice(&MAGIC);
    for w in [
        VERSION,
        if tree.has_contours() {
            FLAG_CONTOURS
        } else {
            0
        } | if tree.uniform_color.is_some() {
            FLAG_UNIFORM_COLOR
        } else {
            0
        },
        tree.attributes as u32,
        tree.levels,
        infos.len() as u32,
        tree.uniform_color.map_or(0, crate::dxt::encode_color),
    ] {
        out.extend_from_slice(&w.to_le_bytes());
    }
    out.extend_from_slice(&dir_offset.to_le_bytes());
    for v in transform.min.iter().chain(std::iter::once(&transform.size)) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.resize(HEADER_BYTES - 4, 0);
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    let dir_start = out.len();
    for s in &infos {
        out.push(s.node_level as u8);
        out.push(s.cube_level as u8);
        out.extend_from_slice(&[0, 0]);
        for w in [
            s.cube[0],
            s.cube[1],
            s.cube[2],
            s.parent,
            s.first_child,
            s.child_count,
            s.node_count,
        ] {
            out.extend_from_slice(&w.to_le_bytes());
        }
        out.extend_from_slice(&s.offset.to_le_bytes());
        out.extend_from_slice(&s.len.to_le_bytes());
        out.extend_from_slice(&s.crc.to_le_bytes());
    }
    let crc = crc32fast::hash(&out[dir_start..]);
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out)
}

/// Write a tree to `path` atomically (a temporary file in the same folder, then a rename),
/// slice by slice: the payloads go to an unnamed temporary file in that folder as they are
/// made, and follow the header and directory once those are known, so the file is never in
/// memory (the same bytes as [`encode`]). Returns the file's size.
pub fn write(path: &Path, tree: &VoxelTree, transform: Transform) -> Result<u64, FormatError> {
    use std::io::{Seek, Write};
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut spool = std::io::BufWriter::with_capacity(1 << 20, tempfile::tempfile_in(dir)?);
    let head = encode_to(tree, transform, SLICE_BYTES, &mut |w| {
        spool.write_all(bytemuck::cast_slice(w))
    })?;
    let mut spool = spool.into_inner().map_err(|e| e.into_error())?;
    let payload_bytes = spool.stream_position()?;
    spool.rewind()?;
    write_atomic_with(path, &mut |out| {
        out.write_all(&head)?;
        let copied = std::io::copy(&mut spool, out)?;
        if copied != payload_bytes {
            return Err(std::io::Error::other("payload spool ended early"));
        }
        Ok(())
    })?;
    Ok(head.len() as u64 + payload_bytes)
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(b[o..o + 4].try_into().expect("4 bytes"))
}
fn u64_at(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"))
}
fn f64_at(b: &[u8], o: usize) -> f64 {
    f64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"))
}

/// Decode and check the header.
pub fn parse_header(b: &[u8]) -> Result<Header, FormatError> {
    let h = |s: &str| FormatError::Header(s.to_string());
    if b.len() < HEADER_BYTES {
        return Err(h(&format!(
            "file is {} bytes, shorter than the {HEADER_BYTES}-byte header",
            b.len()
        )));
    }
    if b[..8] != MAGIC {
        return Err(h("wrong magic: not an .esvo file"));
    }
    let version = u32_at(b, 8);
    if version != VERSION {
        return Err(FormatError::Version { found: version });
    }
    if crc32fast::hash(&b[..HEADER_BYTES - 4]) != u32_at(b, HEADER_BYTES - 4) {
        return Err(h("header checksum mismatch"));
    }
    let flags = u32_at(b, 12);
    if flags & !(FLAG_CONTOURS | FLAG_UNIFORM_COLOR) != 0 {
        return Err(h(&format!("unknown flags {flags:#x}")));
    }
    let attributes = AttributeKind::from_u32(u32_at(b, 16))
        .ok_or_else(|| h(&format!("unknown attribute kind {}", u32_at(b, 16))))?;
    let uniform_color = if flags & FLAG_UNIFORM_COLOR != 0 {
        if attributes == AttributeKind::None {
            return Err(h("uniform colour flag on a file without attributes"));
        }
        Some(crate::dxt::decode_color(u32_at(b, 28)))
    } else {
        if u32_at(b, 28) != 0 {
            return Err(h(
                "header word at byte 28 is not 0 without the uniform colour flag",
            ));
        }
        None
    };
    let levels = u32_at(b, 20);
    if levels == 0 || levels > MAX_LEVELS {
        return Err(h(&format!("{levels} levels (at most {MAX_LEVELS})")));
    }
    let transform = Transform {
        min: [f64_at(b, 40), f64_at(b, 48), f64_at(b, 56)],
        size: f64_at(b, 64),
    };
    if !(transform.size.is_finite()
        && transform.size > 0.0
        && transform.min.iter().all(|v| v.is_finite()))
    {
        return Err(h("octree-to-world transform is not finite and positive"));
    }
    Ok(Header {
        version,
        flags,
        attributes,
        levels,
        slice_count: u32_at(b, 24),
        directory_offset: u64_at(b, 32),
        transform,
        uniform_color,
    })
}

/// Decode and check the slice directory (structure only; payloads are checked when decoded).
pub fn parse_directory(b: &[u8], header: &Header) -> Result<Vec<SliceInfo>, FormatError> {
    let (start, end) = directory_range(header, b.len() as u64)?;
    parse_directory_bytes(&b[start as usize..end as usize], header, b.len() as u64)
}

/// Byte range of the directory (its checksum included) in a file of `file_len` bytes.
pub fn directory_range(header: &Header, file_len: u64) -> Result<(u64, u64), FormatError> {
    let start = header.directory_offset;
    let count = header.slice_count as u64;
    let end = start
        .checked_add(count * DIR_ENTRY_BYTES as u64 + 4)
        .filter(|&e| e <= file_len && start >= HEADER_BYTES as u64);
    end.map(|e| (start, e))
        .ok_or_else(|| FormatError::Directory {
            offset: start,
            what: format!("{count} entries do not fit in the {file_len}-byte file"),
        })
}

/// [`parse_directory`] from the directory's own bytes (`dir`, as [`directory_range`] gives
/// them) in a file of `file_len` bytes: what a streaming reader keeps in memory.
pub fn parse_directory_bytes(
    dir: &[u8],
    header: &Header,
    file_len: u64,
) -> Result<Vec<SliceInfo>, FormatError> {
    let (start, end) = directory_range(header, file_len)?;
    let count = header.slice_count as u64;
    let dir_err = |offset: u64, what: String| FormatError::Directory { offset, what };
    if dir.len() as u64 != end - start {
        return Err(dir_err(start, "directory bytes of the wrong length".into()));
    }
    let s = start as usize;
    let e = end as usize;
    // Offsets below are file offsets; `dir` starts at file offset `s`.
    let byte = |o: usize| dir[o - s];
    let u32_at = |o: usize| u32_at(dir, o - s);
    let u64_at = |o: usize| u64_at(dir, o - s);
    if count == 0 {
        return Err(dir_err(
            start,
            "no slices (a file has at least the root slice)".into(),
        ));
    }
    if crc32fast::hash(&dir[..e - 4 - s]) != u32_at(e - 4) {
        return Err(dir_err(start, "directory checksum mismatch".into()));
    }
    let mut out = Vec::with_capacity(count as usize);
    for i in 0..count as usize {
        let o = s + i * DIR_ENTRY_BYTES;
        out.push(SliceInfo {
            node_level: byte(o) as u32,
            cube_level: byte(o + 1) as u32,
            cube: [u32_at(o + 4), u32_at(o + 8), u32_at(o + 12)],
            parent: u32_at(o + 16),
            first_child: u32_at(o + 20),
            child_count: u32_at(o + 24),
            node_count: u32_at(o + 28),
            offset: u64_at(o + 32),
            len: u32_at(o + 40),
            crc: u32_at(o + 44),
        });
        if byte(o + 2) != 0 || byte(o + 3) != 0 {
            return Err(dir_err(
                o as u64,
                format!("slice {i}: reserved bytes not zero"),
            ));
        }
    }
    let root = &out[0];
    if root.parent != NONE
        || root.node_level != 0
        || root.cube_level != 0
        || root.cube != [0; 3]
        || root.node_count != 1
    {
        return Err(dir_err(start, "slice 0 is not the root slice".into()));
    }
    for (i, si) in out.iter().enumerate() {
        let at = start + (i * DIR_ENTRY_BYTES) as u64;
        let bad = |what: &str| Err(dir_err(at, format!("slice {i}: {what}")));
        if si.node_level + 1 > header.levels.min(MAX_LEVELS) || si.node_level >= MAX_LEVELS {
            return bad(&format!(
                "node level {} too deep for {} levels",
                si.node_level, header.levels
            ));
        }
        if si.cube_level > si.node_level || (i > 0 && si.cube_level >= si.node_level) {
            return bad("cube level not above the node level");
        }
        if si.cube.iter().any(|&c| (c as u64) >> si.cube_level != 0) {
            return bad("cube outside the octree");
        }
        if si.offset < e as u64
            || si.offset % 4 != 0
            || si.len % 4 != 0
            || si
                .offset
                .checked_add(si.len as u64)
                .is_none_or(|end| end > file_len)
        {
            return bad(&format!(
                "payload {}+{} outside the file or misaligned",
                si.offset, si.len
            ));
        }
        if si.node_count as u64 > 8 * file_len {
            return bad("node count exceeds what the file can define");
        }
    }
    let mut claimed = 1u64;
    for (i, si) in out.iter().enumerate() {
        let at = start + (i * DIR_ENTRY_BYTES) as u64;
        let bad = |what: &str| Err(dir_err(at, format!("slice {i}: {what}")));
        let (f, n) = (si.first_child as u64, si.child_count as u64);
        if n == 0 {
            continue;
        }
        if f <= i as u64 || f + n > count {
            return bad("children out of order or out of range");
        }
        let mut prev: Option<u128> = None;
        for c in f..f + n {
            let ch = &out[c as usize];
            if ch.parent != i as u32
                || ch.node_level != si.node_level + 1
                || ch.cube_level < si.cube_level
                || ch.cube_level != out[f as usize].cube_level
            {
                return bad(&format!("child slice {c} does not belong to it"));
            }
            let shift = ch.cube_level - si.cube_level;
            if ch.cube.map(|x| x >> shift) != si.cube {
                return bad(&format!("child slice {c} lies outside its cube"));
            }
            let m = morton(ch.cube_level, ch.cube);
            if prev.is_some_and(|p| p >= m) {
                return bad("child slices not in strictly increasing Morton order");
            }
            prev = Some(m);
        }
        claimed += n;
    }
    if claimed != count {
        return Err(dir_err(
            start,
            format!("{} slices belong to no parent", count - claimed),
        ));
    }
    Ok(out)
}

/// Decode a whole file from bytes: every slice into one [`VoxelTree`].
pub fn parse(b: &[u8]) -> Result<EsvoFile, FormatError> {
    let header = parse_header(b)?;
    let slices = parse_directory(b, &header)?;
    let mut tree = VoxelTree::empty(header.levels, header.attributes);
    tree.uniform_color = header.uniform_color;
    let mut lists: Vec<Option<Vec<Voxel>>> = vec![None; slices.len()];
    lists[0] = Some(vec![Voxel {
        parent: NONE,
        slot: 0,
        xyz: [0; 3],
    }]);
    for (i, si) in slices.iter().enumerate() {
        let voxels = lists[i].take().unwrap_or_default();
        let mut next = Vec::new();
        decode_slice(b, i as u32, si, &voxels, &mut tree, &mut next)?;
        if si.child_count == 0 {
            continue;
        }
        let n1 = si.node_level + 1;
        let f = si.first_child as usize;
        let cl = slices[f].cube_level;
        let mut parts = partition(next, n1, cl).into_iter().peekable();
        for c in f..f + si.child_count as usize {
            let want = slices[c].cube;
            while parts
                .peek()
                .is_some_and(|(k, _)| morton(cl, *k) < morton(cl, want))
            {
                parts.next();
            }
            let list = match parts.peek() {
                Some((k, _)) if *k == want => parts.next().map(|p| p.1),
                _ => None,
            };
            lists[c] = Some(list.unwrap_or_default());
        }
    }
    tree.check()
        .map_err(|e| FormatError::Header(format!("decoded tree inconsistent: {e}")))?;
    Ok(EsvoFile {
        header,
        slices,
        tree,
        file_bytes: b.len() as u64,
    })
}

/// Read and decode a file.
pub fn read(path: &Path) -> Result<EsvoFile, FormatError> {
    let bytes = std::fs::read(path)?;
    parse(&bytes)
}
