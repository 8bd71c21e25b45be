//! The slice-by-slice build (paper §7.1): the unit of parallel work and of build memory.
//!
//! A *build slice* is a cube (`cube_level`, `cube`) and the build data of its root voxels, all at
//! one `level` inside the cube and in Morton order ([`SliceData`], [`VoxelData`]): REFINE flags,
//! position, the node slot its parent slice reserved, progress units, the indices of the
//! triangles whose pieces it holds and its ancestor contours. Building a slice builds each root's
//! subtree depth first for `depth` levels with the per-voxel algorithm of the parent module
//! (clipping, contours, attributes, refinement tests); the voxels at its bottom that still refine
//! become the build data of its child slices. The attribute test encodes a sibling group's
//! children together (their DXT blocks), so a group is never split between child slices and a
//! slice tests the children of each group of its roots together. The parent splits its bottom into
//! child slices (any number, see [`plan`]) from an estimate of their output, aiming at
//! [`TARGET_BYTES`] each, and writes their build data to a [`Store`]: an unnamed temporary file
//! (removed by the system when the build ends, also on error or a crash), so that build data
//! waiting for a thread does not take memory. A work queue hands ready slices to rayon, the
//! one earliest in Morton order first. Each finished slice's voxels wait in memory as a fragment;
//! at the end the fragments are joined in the order of (root level, Morton code of the first
//! root), which depends on the mesh only: the tree is the same for any thread count and timing.
//!
//! Pieces are not stored: a voxel's pieces are rebuilt from its triangle indices by replaying
//! the clips of its ancestors ([`clip::child_piece`], the same planes and widening as
//! [`clip::split8`]), and its shape from its ancestors' contours ([`Polyhedron::octant`] and
//! [`Polyhedron::clip`], as the shaper made it), so both are bit for bit the ones the voxel had
//! in its parent slice and the tree does not depend on where slices begin. docs/BUILD.md
//! describes the layout of the build data.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::io::{Read, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Mutex;

use glam::DVec3;

use crate::contour::Contour;
use crate::octree::{AttributeKind, TreeNode, MAX_LEVELS};

use super::clip::{self, Piece};
use super::shaper::{Polyhedron, Slab};
use super::{stage, BuildError, Child, Ctx, Frag, Progress};

/// Output bytes a build slice aims at (the paper: about 1 MB).
pub const TARGET_BYTES: usize = 1 << 20;
/// A group of voxels whose estimate allows fewer levels than this is split into smaller cubes
/// (until one voxel is left): deep slices store less build data.
pub const MIN_DEPTH: u32 = 3;
/// The slice that takes the last levels may be this many times the target.
pub const TAIL: f64 = 2.0;
/// The root slice aims at this part of the target, so that all threads get work early.
const ROOT_SHARE: usize = 16;

/// Build data flag: the voxel's shape is not yet within the geometry tolerance.
pub const REFINE_GEOMETRY: u8 = 1;
/// Build data flag: the geometry is good enough, its encoded attributes are not.
pub const REFINE_ATTRIBUTES: u8 = 2;

const MAGIC: [u8; 4] = *b"EBD2";
const NONE: u32 = u32::MAX;

/// Where and how big build slices are.
#[derive(Clone, Debug)]
pub struct SliceOptions {
    /// Output bytes each slice aims at.
    pub target_bytes: usize,
    /// Folder of the temporary build data file (`None`: the system's temporary folder).
    pub dir: Option<PathBuf>,
}

impl Default for SliceOptions {
    fn default() -> Self {
        SliceOptions {
            target_bytes: TARGET_BYTES,
            dir: None,
        }
    }
}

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

/// Morton code of a voxel, scaled to level 23 (child bit 0 = x, 1 = y, 2 = z).
fn morton(level: u32, xyz: [u32; 3]) -> u128 {
    let mut m = 0u128;
    for b in 0..level {
        for (a, c) in xyz.iter().enumerate() {
            m |= ((*c as u128 >> b) & 1) << (3 * b + a as u32);
        }
    }
    m << (3 * (MAX_LEVELS - level))
}

/// What a parent slice saw at its last levels, to calibrate its children's estimates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Growth {
    /// Children per refined voxel (1..=8).
    pub children: f64,
    /// Voxels of a level over those of the level above below the first (children per refined
    /// voxel times the part of voxels that refine, 1/4..=8).
    pub growth: f64,
    /// Output bytes per voxel (its contour, if it has one; raw attributes or its DXT texel).
    pub voxel_bytes: f64,
    /// Output bytes per refined voxel (masks, split bit).
    pub node_bytes: f64,
}

impl Growth {
    /// Nothing seen yet (the root slice): only the area and the 8 children of a voxel bound the
    /// voxel count, and every voxel has a contour.
    pub fn unknown(attributes: AttributeKind) -> Growth {
        Growth {
            children: 8.0,
            growth: 8.0,
            voxel_bytes: Self::voxel_bytes(attributes, 1.0),
            node_bytes: Self::node_bytes(attributes),
        }
    }

    /// DXT: 24-byte blocks of 16 texels, a sibling group's texels packed (1.5 bytes a voxel),
    /// plus about a half-empty last block per group and the line table.
    fn voxel_bytes(attributes: AttributeKind, contour_share: f64) -> f64 {
        let attrs = match attributes {
            AttributeKind::Raw => 8.0,
            AttributeKind::Dxt => 2.0,
            AttributeKind::None => 0.0,
        };
        4.0 * contour_share + attrs
    }

    fn node_bytes(_attributes: AttributeKind) -> f64 {
        2.125
    }

    /// From a slice's voxel and refined-voxel counts per level (its roots first) and its
    /// contour count.
    pub fn observed(counts: &[[u64; 2]], contours: u64, attributes: AttributeKind) -> Growth {
        let d = counts.len() - 1;
        let ratio = |a: u64, b: u64| if b > 0 { a as f64 / b as f64 } else { 8.0 };
        let voxels: u64 = counts[1..].iter().map(|c| c[0]).sum();
        Growth {
            children: ratio(counts[d][0], counts[d - 1][1]).clamp(1.0, 8.0),
            growth: (ratio(counts[d][0], counts[d - 1][1]) * ratio(counts[d][1], counts[d][0]))
                .clamp(0.25, 8.0),
            voxel_bytes: Self::voxel_bytes(attributes, ratio(contours, voxels).min(1.0)),
            node_bytes: Self::node_bytes(attributes),
        }
    }
}

/// Estimated output bytes of building `d` levels below voxels of `level` whose pieces have the
/// areas `areas` (unit-cube units), for every depth d in 1..=`max_depth`. Per root, the voxels
/// `i` levels down are at most 8^i, about 2·A/s² (a surface of area A crosses that many voxels of
/// edge s; at least 1), and at most what the parent's growth predicts (`children` on the first
/// level, times `growth` on each next one: the parent's last level says how many children a
/// refined voxel has and how many voxels refine). The bytes are the voxels' and those of the
/// refined ones (the root, and a voxel per `children` of the level below, except on the
/// slice's last level, whose nodes its children make). Where voxels stop refining at deeper
/// levels than in the parent (contours that become good enough) it overestimates.
pub fn estimate(areas: &[f64], level: u32, max_depth: u32, g: &Growth) -> Vec<f64> {
    let d = max_depth as usize;
    let mut out = vec![0.0; d];
    let mut n = vec![0.0; d];
    for &a in areas {
        let mut cap = 1.0f64;
        let mut cells = 2.0 * a * 4f64.powi(level as i32);
        let mut seen = g.children / g.growth;
        for x in n.iter_mut() {
            cap *= 8.0;
            cells *= 4.0;
            seen *= g.growth;
            *x = cap.min(cells.max(1.0)).min(seen.max(1.0));
        }
        let (mut voxels, mut nodes) = (0.0, 1.0);
        for i in 0..d {
            voxels += n[i];
            if i > 0 {
                nodes += n[i - 1].min(n[i] / g.children);
            }
            out[i] += voxels * g.voxel_bytes + nodes * g.node_bytes;
        }
    }
    out
}

/// A child slice as its parent plans it: a run of the parent's bottom voxels.
#[derive(Clone, Debug, PartialEq)]
pub struct Part {
    pub cube_level: u32,
    pub cube: [u32; 3],
    pub depth: u32,
    pub range: Range<usize>,
    /// Estimated output bytes.
    pub estimate: f64,
}

/// The slice split rule. `xyz` (Morton order) and `areas` are the voxels of `level` waiting to
/// be refined inside the cube (`cube_level`, `cube`); `growth` calibrates the estimate. The cube
/// becomes one slice down to `levels` if its estimate is within [`TAIL`] times `target` bytes,
/// else as deep as the estimate allows within `target` (at least one level, leaving at least
/// [`MIN_DEPTH`] below), if that is at least [`MIN_DEPTH`] levels, only one voxel is left or the
/// cube is one voxel of the level above (one sibling group, which is never split: its children
/// are attribute-tested together, as their DXT blocks pack them); otherwise each of its 8
/// sub-cubes that holds voxels is planned the same way. So a parent has
/// any number of child slices, of cubes at any level.
#[allow(clippy::too_many_arguments)]
pub fn plan(
    xyz: &[[u32; 3]],
    areas: &[f64],
    level: u32,
    levels: u32,
    target: f64,
    growth: &Growth,
    cube: (u32, [u32; 3]),
    out: &mut Vec<Part>,
) {
    let p = Planner {
        xyz,
        areas,
        level,
        levels,
        target,
        growth,
    };
    p.plan(cube, 0..xyz.len(), out)
}

struct Planner<'a> {
    xyz: &'a [[u32; 3]],
    areas: &'a [f64],
    level: u32,
    levels: u32,
    target: f64,
    growth: &'a Growth,
}

impl Planner<'_> {
    fn plan(&self, (cube_level, cube): (u32, [u32; 3]), range: Range<usize>, out: &mut Vec<Part>) {
        let (xyz, level, target) = (self.xyz, self.level, self.target);
        let max_depth = self.levels - level;
        let est = estimate(&self.areas[range.clone()], level, max_depth, self.growth);
        // The last levels go to one slice within twice the target; otherwise no slice leaves
        // fewer than MIN_DEPTH levels below it (its children would hold many roots each
        // rebuilt for a level or two).
        let depth = if est[max_depth as usize - 1] <= TAIL * target {
            max_depth
        } else {
            (1..=max_depth.saturating_sub(MIN_DEPTH))
                .rev()
                .find(|&d| est[d as usize - 1] <= target)
                .unwrap_or(1)
        };
        // A cube of the roots' parent level holds one sibling group, which is never split: its
        // children are attribute-tested together (they share DXT blocks).
        if depth >= MIN_DEPTH.min(max_depth) || range.len() == 1 || cube_level + 1 >= level {
            out.push(Part {
                cube_level,
                cube,
                depth,
                range: range.clone(),
                estimate: est[depth as usize - 1],
            });
            return;
        }
        let shift = level - cube_level - 1;
        let mut start = range.start;
        while start < range.end {
            let sub = xyz[start].map(|x| x >> shift);
            let mut end = start + 1;
            while end < range.end && xyz[end].map(|x| x >> shift) == sub {
                end += 1;
            }
            self.plan((cube_level + 1, sub), start..end, out);
            start = end;
        }
    }
}

/// What one build slice was and made (for tests and reports).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SliceReport {
    pub level: u32,
    pub cube_level: u32,
    pub cube: [u32; 3],
    pub depth: u32,
    pub roots: u32,
    /// The parent's estimate of the output bytes.
    pub estimate_bytes: f64,
    /// Voxels made (the roots' descendants over `depth` levels).
    pub voxels: u64,
    /// Output bytes as the file stores them (masks, split bits, contours, attributes).
    pub bytes: u64,
    /// Size of the slice's build data record.
    pub data_bytes: u32,
    /// Child slices.
    pub children: u32,
}

/// File payload bytes of a fragment: 2 bytes of masks and a split bit per node, 4 per contour,
/// attributes (raw: 8 per voxel; DXT: 24 per 16 texels, a sibling group's texels packed; the
/// groups' last blocks and the line table not counted). The `open` nodes reserved for the child
/// slices' roots are theirs.
fn frag_bytes(f: &Frag, dxt: bool, open: usize) -> u64 {
    let nodes = (f.nodes.len() - open) as u64;
    let attrs = if dxt {
        (3 * f.colors.len() as u64).div_ceil(2)
    } else {
        4 * (f.colors.len() + f.normals.len()) as u64
    };
    2 * nodes + nodes.div_ceil(8) + 4 * f.contours.len() as u64 + attrs
}

/// The pieces of the current root's ancestors, per level (1..root level), by triangle:
/// consecutive roots (Morton order) share ancestors, so a slice clips each triangle once per
/// ancestor instead of once per root and level.
/// The same for the shapes of the ancestors.
#[derive(Default)]
struct Replay {
    levels: Vec<([u32; 3], HashMap<u32, Piece>)>,
    shapes: Vec<([u32; 3], Polyhedron)>,
}

impl Replay {
    /// The shape of the voxel of `level` at `xyz` with the ancestor contours `contours`: the
    /// cube cut to each ancestor's octant and by its slab, from the deepest ancestor cached.
    fn shape(&mut self, level: u32, xyz: [u32; 3], contours: &[(u32, u32)]) -> Polyhedron {
        let m = level as usize;
        let at = |j: usize| xyz.map(|x| x >> (m - j));
        self.shapes.resize_with(m.saturating_sub(1), || {
            ([u32::MAX; 3], Polyhedron::default())
        });
        let from = (1..m)
            .take_while(|&j| self.shapes[j - 1].0 == at(j))
            .last()
            .unwrap_or(0);
        let mut shape = match from {
            0 => Polyhedron::cube(),
            j => self.shapes[j - 1].1.clone(),
        };
        for l in from + 1..=m {
            let b = m - l;
            let c = (xyz[0] >> b & 1) | (xyz[1] >> b & 1) << 1 | (xyz[2] >> b & 1) << 2;
            shape = shape.octant(c);
            if let Some(&(_, w)) = contours.iter().find(|(cl, _)| *cl as usize == l) {
                shape.clip(&Slab::from_contour(Contour(w)));
            }
            if l < m {
                self.shapes[l - 1] = (at(l), shape.clone());
            }
        }
        shape
    }
}

/// A voxel at a slice's bottom waiting to be refined, with the area of its pieces.
struct Frontier {
    data: VoxelData,
    area: f64,
}

struct Entry {
    at: (u64, u32),
    parent: u32,
    level: u32,
    key: u128,
    report: SliceReport,
    /// Once built: where its fragment lies in the store, its roots' slots in the parent's
    /// fragment, and its node, contour and attribute counts.
    done: Option<Done>,
}

struct Done {
    at: (u64, u32),
    slots: Vec<u32>,
    nodes: u32,
    contours: u32,
    attrs: u32,
}

const FRAG_MAGIC: [u8; 4] = *b"EBF1";

/// A finished slice's fragment as a store record: magic, the four counts, the nodes (4 words
/// each: masks, first child, first contour, attributes), contours, colours, normals (native
/// words: the record never leaves this process), and a CRC-32.
fn put_frag(store: &Store, f: &Frag) -> std::io::Result<(u64, u32)> {
    let mut w: Vec<u32> =
        Vec::with_capacity(5 + 4 * f.nodes.len() + f.contours.len() + 2 * f.colors.len());
    w.push(u32::from_ne_bytes(FRAG_MAGIC));
    w.extend(
        [
            f.nodes.len(),
            f.contours.len(),
            f.colors.len(),
            f.normals.len(),
        ]
        .map(|n| n as u32),
    );
    for n in &f.nodes {
        w.extend([
            n.valid as u32 | (n.nonleaf as u32) << 8 | (n.contour_mask as u32) << 16,
            n.first_child,
            n.first_contour,
            n.attr,
        ]);
    }
    w.extend(&f.contours);
    w.extend(&f.colors);
    w.extend(&f.normals);
    let b: &[u8] = bytemuck::cast_slice(&w);
    store.put_parts(&[b, &crc32fast::hash(b).to_le_bytes()])
}

fn decode_frag(b: &[u8]) -> Result<Frag, String> {
    let bad = || "damaged fragment".to_string();
    if b.len() < 24 || !b.len().is_multiple_of(4) {
        return Err(bad());
    }
    let (body, crc) = b.split_at(b.len() - 4);
    if crc32fast::hash(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
        return Err("fragment checksum mismatch".into());
    }
    let w: Vec<u32> = body
        .chunks_exact(4)
        .map(|c| u32::from_ne_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let [magic, n, c, a, m] = [w[0], w[1], w[2], w[3], w[4]].map(|x| x as usize);
    if magic != u32::from_ne_bytes(FRAG_MAGIC) as usize
        || a != m
        || w.len() != 5 + 4 * n + c + 2 * a
    {
        return Err(bad());
    }
    let nodes = w[5..5 + 4 * n]
        .chunks_exact(4)
        .map(|q| TreeNode {
            valid: q[0] as u8,
            nonleaf: (q[0] >> 8) as u8,
            contour_mask: (q[0] >> 16) as u8,
            first_child: q[1],
            first_contour: q[2],
            attr: q[3],
        })
        .collect();
    let rest = &w[5 + 4 * n..];
    Ok(Frag {
        nodes,
        contours: rest[..c].to_vec(),
        colors: rest[c..c + a].to_vec(),
        normals: rest[c + a..].to_vec(),
    })
}

struct Shared<'s> {
    store: &'s Store,
    queue: Mutex<BinaryHeap<Reverse<(u128, u32, usize)>>>,
    entries: Mutex<Vec<Entry>>,
    error: Mutex<Option<BuildError>>,
    limits: Limits,
    target: f64,
}

impl Ctx<'_> {
    /// A voxel's pieces, rebuilt from its triangles by replaying its ancestors' clips, from the
    /// deepest ancestor piece that `cache` holds.
    fn replay_pieces(
        &self,
        level: u32,
        xyz: [u32; 3],
        tris: &[u32],
        cache: &mut Replay,
    ) -> Result<Vec<Piece>, String> {
        let m = level as usize;
        cache
            .levels
            .resize_with(m.saturating_sub(1), || ([u32::MAX; 3], HashMap::new()));
        let mut same = true;
        for j in 1..m {
            let a = xyz.map(|x| x >> (m - j));
            let e = &mut cache.levels[j - 1];
            same &= e.0 == a;
            if !same {
                e.0 = a;
                e.1.clear();
            }
        }
        tris.iter()
            .map(|&t| {
                let found = (1..m)
                    .rev()
                    .find_map(|j| cache.levels[j - 1].1.get(&t).map(|p| (j, p.clone())));
                let (from, mut p) =
                    found.unwrap_or_else(|| (0, Piece::triangle(t, self.tris[t as usize])));
                for j in from..m {
                    let size = (-(j as f64)).exp2();
                    let a = xyz.map(|x| x >> (m - j));
                    let lo = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64) * size;
                    let b = m - j - 1;
                    let c = (xyz[0] >> b & 1) | (xyz[1] >> b & 1) << 1 | (xyz[2] >> b & 1) << 2;
                    p = clip::child_piece(&p, lo, size, c).ok_or_else(|| {
                        format!("triangle {t} does not reach voxel {xyz:?} of level {level}")
                    })?;
                    if j + 1 < m {
                        cache.levels[j].1.insert(t, p.clone());
                    }
                }
                Ok(p)
            })
            .collect()
    }

    /// Build `depth` levels below the voxel in `out.nodes[n]` (level `level`, non-leaf, with its
    /// attribute-tested children `kids`), depth first; refined voxels of level `bottom` go to
    /// `frontier` instead (their children, tested with their siblings', are the child slice's
    /// to make). `chain` holds the voxel's ancestor contours and its own.
    #[allow(clippy::too_many_arguments)]
    fn build_voxel(
        &self,
        out: &mut Frag,
        n: usize,
        level: u32,
        xyz: [u32; 3],
        mut kids: Vec<Child>,
        work: u64,
        bottom: u32,
        chain: &mut Vec<(u32, u32)>,
        frontier: &mut Vec<Frontier>,
        counts: &mut [[u64; 2]],
    ) {
        let first = self.store_node(out, n, &kids);
        let c = &mut counts[level as usize + 1];
        c[0] += kids.len() as u64;
        c[1] += kids.iter().filter(|k| k.refine).count() as u64;
        let (shares, kept) = self.split_work(&kids, work);
        if level + 1 == bottom {
            let refined = kids.iter().zip(shares).filter(|(k, _)| k.refine);
            for (i, (k, share)) in refined.enumerate() {
                let mut contours = chain.clone();
                if let Some(w) = k.contour {
                    contours.push((level + 1, w));
                }
                frontier.push(Frontier {
                    data: VoxelData {
                        flags: if k.geometry {
                            REFINE_GEOMETRY
                        } else {
                            REFINE_ATTRIBUTES
                        },
                        xyz: k.xyz(xyz),
                        slot: (first + i) as u32,
                        work: share,
                        tris: k.pieces.iter().map(|p| p.tri).collect(),
                        contours,
                    },
                    area: k.pieces.iter().map(|p| p.area_centroid().0).sum(),
                });
            }
        } else {
            // The refined children's own children, attribute-tested together (one DXT group).
            let next = self.grandchildren(level, xyz, &mut kids);
            let refined = kids.iter().zip(shares).filter(|(k, _)| k.refine);
            for (i, ((k, share), g)) in refined.zip(next).enumerate() {
                if let Some(w) = k.contour {
                    chain.push((level + 1, w));
                }
                self.build_voxel(
                    out,
                    first + i,
                    level + 1,
                    k.xyz(xyz),
                    g,
                    share,
                    bottom,
                    chain,
                    frontier,
                    counts,
                );
                if k.contour.is_some() {
                    chain.pop();
                }
            }
        }
        self.progress.work_done.fetch_add(kept, Ordering::Relaxed);
    }

    /// Build one slice: its fragment (root `i` in `nodes[i]`), its bottom, and its voxel and
    /// refined-voxel counts per level, its roots' first. The roots come in whole sibling groups
    /// (consecutive, one parent: see [`plan`]); each group's children are attribute-tested
    /// together, as the DXT blocks that the tree stores pack them.
    #[allow(clippy::type_complexity)]
    fn build_slice(&self, s: &SliceData) -> Result<(Frag, Vec<Frontier>, Vec<[u64; 2]>), String> {
        let mut frag = Frag {
            nodes: vec![TreeNode::default(); s.voxels.len()],
            ..Default::default()
        };
        let mut frontier = Vec::new();
        let mut counts = vec![[0u64; 2]; (s.level + s.depth + 1) as usize];
        let k = s.voxels.len() as u64;
        counts[s.level as usize] = [k, k];
        let mut cache = Replay::default();
        let mut start = 0;
        while start < s.voxels.len() {
            let parent = |v: &VoxelData| v.xyz.map(|x| x >> 1);
            let p = parent(&s.voxels[start]);
            let end = start
                + s.voxels[start..]
                    .iter()
                    .take_while(|v| s.level > 0 && parent(v) == p)
                    .count()
                    .max(1);
            let mut group = Vec::with_capacity(end - start);
            for v in &s.voxels[start..end] {
                let pieces = self.replay_pieces(s.level, v.xyz, &v.tris, &mut cache)?;
                let shape = self
                    .opts
                    .contours
                    .then(|| cache.shape(s.level, v.xyz, &v.contours));
                group.push(self.children(s.level, v.xyz, &pieces, shape.as_ref()));
            }
            self.attribute_test(s.level, &mut group.iter_mut().collect::<Vec<_>>());
            for (i, (v, kids)) in s.voxels[start..end].iter().zip(group).enumerate() {
                let mut chain = v.contours.clone();
                self.build_voxel(
                    &mut frag,
                    start + i,
                    s.level,
                    v.xyz,
                    kids,
                    v.work,
                    s.level + s.depth,
                    &mut chain,
                    &mut frontier,
                    &mut counts,
                );
            }
            start = end;
        }
        counts.drain(..s.level as usize);
        Ok((frag, frontier, counts))
    }

    /// Take the earliest ready slice, build it, store its child slices' build data and queue
    /// them (one task each).
    fn run_slice<'s>(&'s self, scope: &rayon::Scope<'s>, sh: &'s Shared<'s>) {
        let Some(Reverse((_, _, id))) = sh.queue.lock().expect("queue").pop() else {
            return;
        };
        if sh.error.lock().expect("error").is_some() {
            return;
        }
        if let Err(e) = self.run_slice_inner(scope, sh, id) {
            sh.error.lock().expect("error").get_or_insert(e);
        }
        self.progress.slices_done.fetch_add(1, Ordering::Relaxed);
    }

    fn run_slice_inner<'s>(
        &'s self,
        scope: &rayon::Scope<'s>,
        sh: &'s Shared<'s>,
        id: usize,
    ) -> Result<(), BuildError> {
        let at = sh.entries.lock().expect("entries")[id].at;
        let bad = |e: String| BuildError::BuildData(format!("slice {id}: {e}"));
        let data = SliceData::decode(&sh.store.get(at)?, &sh.limits).map_err(bad)?;
        let (frag, frontier, counts) = self.build_slice(&data).map_err(bad)?;
        let bottom = data.level + data.depth;
        let dxt = self.opts.attributes == AttributeKind::Dxt;
        let bytes = frag_bytes(&frag, dxt, frontier.len());
        let growth = Growth::observed(&counts, frag.contours.len() as u64, self.opts.attributes);
        let mut parts = Vec::new();
        if !frontier.is_empty() {
            let xyz: Vec<[u32; 3]> = frontier.iter().map(|f| f.data.xyz).collect();
            let areas: Vec<f64> = frontier.iter().map(|f| f.area).collect();
            plan(
                &xyz,
                &areas,
                bottom,
                sh.limits.levels,
                sh.target,
                &growth,
                (data.cube_level, data.cube),
                &mut parts,
            );
        }
        let mut frontier = frontier.into_iter();
        let mut children = Vec::with_capacity(parts.len());
        for part in &parts {
            let child = SliceData {
                level: bottom,
                cube_level: part.cube_level,
                cube: part.cube,
                depth: part.depth,
                voxels: frontier
                    .by_ref()
                    .take(part.range.len())
                    .map(|f| f.data)
                    .collect(),
            };
            let bytes = child.encode();
            let at = sh.store.put(&bytes)?;
            let key = morton(bottom, child.voxels[0].xyz);
            children.push(Entry {
                at,
                parent: id as u32,
                level: bottom,
                key,
                report: SliceReport {
                    level: bottom,
                    cube_level: part.cube_level,
                    cube: part.cube,
                    depth: part.depth,
                    roots: child.voxels.len() as u32,
                    estimate_bytes: part.estimate,
                    data_bytes: at.1,
                    ..Default::default()
                },
                done: None,
            });
        }
        let done = Done {
            at: put_frag(sh.store, &frag)?,
            slots: data.voxels.iter().map(|v| v.slot).collect(),
            nodes: frag.nodes.len() as u32,
            contours: frag.contours.len() as u32,
            attrs: frag.colors.len() as u32,
        };
        let voxels = frag.nodes.iter().map(|n| n.valid.count_ones() as u64).sum();
        drop(frag);
        let ids: Vec<(u128, u32, usize)> = {
            let mut e = sh.entries.lock().expect("entries");
            let me = &mut e[id];
            me.report.voxels = voxels;
            me.report.bytes = bytes;
            me.report.children = children.len() as u32;
            me.done = Some(done);
            let first = e.len();
            let keys = children
                .iter()
                .enumerate()
                .map(|(i, c)| (c.key, c.level, first + i))
                .collect();
            e.extend(children);
            keys
        };
        self.progress
            .slices
            .fetch_add(ids.len() as u64, Ordering::Relaxed);
        sh.queue
            .lock()
            .expect("queue")
            .extend(ids.iter().map(|&k| Reverse(k)));
        for _ in &ids {
            scope.spawn(move |s| self.run_slice(s, sh));
        }
        Ok(())
    }

    /// Build the whole tree below the root's triangles slice by slice; the joined fragment
    /// (root in `nodes[0]`) and a report per slice, in the join order.
    pub(super) fn build_slices(
        &self,
        slice_opts: &SliceOptions,
    ) -> Result<(Frag, Vec<SliceReport>), BuildError> {
        let store = Store::new(slice_opts.dir.as_deref())?;
        let levels = self.opts.levels;
        let target = slice_opts.target_bytes.max(1) as f64;
        let tris: Vec<u32> = (0..self.tris.len() as u32).collect();
        let area: f64 = self
            .tris
            .iter()
            .map(|[a, b, c]| (*b - *a).cross(*c - *a).length() * 0.5)
            .sum();
        let mut root = Vec::new();
        plan(
            &[[0; 3]],
            &[area],
            0,
            levels,
            target / ROOT_SHARE as f64,
            &Growth::unknown(self.opts.attributes),
            (0, [0; 3]),
            &mut root,
        );
        let data = SliceData {
            level: 0,
            cube_level: 0,
            cube: [0; 3],
            depth: root[0].depth,
            voxels: vec![VoxelData {
                flags: REFINE_GEOMETRY,
                xyz: [0; 3],
                slot: 0,
                work: Progress::WORK,
                tris,
                contours: Vec::new(),
            }],
        };
        let at = store.put(&data.encode())?;
        let sh = Shared {
            store: &store,
            queue: Mutex::new(BinaryHeap::from([Reverse((0, 0, 0))])),
            entries: Mutex::new(vec![Entry {
                at,
                parent: NONE,
                level: 0,
                key: 0,
                report: SliceReport {
                    depth: data.depth,
                    roots: 1,
                    estimate_bytes: root[0].estimate,
                    data_bytes: at.1,
                    ..Default::default()
                },
                done: None,
            }]),
            error: Mutex::new(None),
            limits: Limits {
                levels,
                triangles: self.tris.len() as u32,
            },
            target,
        };
        self.progress.slices.store(1, Ordering::Relaxed);
        self.progress.stage.store(stage::SLICES, Ordering::Relaxed);
        let sh_ref = &sh;
        rayon::scope(|s| self.run_slice(s, sh_ref));
        if let Some(e) = sh.error.into_inner().expect("error") {
            return Err(e);
        }
        join(sh.entries.into_inner().expect("entries"), &store)
    }
}

/// Join the fragments, parents before children, in the order of (root level, Morton code of
/// the first root): each slice's roots fill the slots its parent reserved, its other nodes
/// follow the nodes joined so far. The output is sized exactly up front and each fragment is
/// freed once copied, so joining needs no more memory than the fragments took.
fn join(mut entries: Vec<Entry>, store: &Store) -> Result<(Frag, Vec<SliceReport>), BuildError> {
    let mut order: Vec<usize> = (0..entries.len()).collect();
    order.sort_by_key(|&i| (entries[i].level, entries[i].key));
    let lost = || BuildError::BuildData("a slice was not built".into());
    let (mut nodes, mut contours, mut attrs) = (1usize, 0usize, 0usize);
    for e in &entries {
        let d = e.done.as_ref().ok_or_else(lost)?;
        nodes += (d.nodes as usize).saturating_sub(d.slots.len());
        contours += d.contours as usize;
        attrs += d.attrs as usize;
    }
    let mut out = Frag {
        nodes: Vec::with_capacity(nodes),
        contours: Vec::with_capacity(contours),
        colors: Vec::with_capacity(attrs),
        normals: Vec::with_capacity(attrs),
    };
    out.nodes.push(TreeNode::default());
    // Per slice: where its non-root nodes start in `out`, and how many roots it has.
    let mut base = vec![(0u32, 0u32, 0u32); entries.len()];
    let mut reports = Vec::with_capacity(entries.len());
    for &i in &order {
        let Done { at, slots, .. } = entries[i].done.take().ok_or_else(lost)?;
        let f = decode_frag(&store.get(at)?)
            .map_err(|e| BuildError::BuildData(format!("slice {i}: {e}")))?;
        let k = slots.len() as u32;
        if f.nodes.len() < slots.len() {
            return Err(BuildError::BuildData(format!(
                "slice {i}: fewer nodes than roots"
            )));
        }
        let global: Vec<u32> = match entries[i].parent {
            NONE => vec![0],
            p => {
                let (pb, pk, pn) = base[p as usize];
                slots
                    .iter()
                    .map(|&s| {
                        (s >= pk && s < pn)
                            .then(|| pb + s - pk)
                            .ok_or_else(|| BuildError::BuildData(format!("slot {s} out of range")))
                    })
                    .collect::<Result<_, _>>()?
            }
        };
        if global.len() != k as usize {
            return Err(BuildError::BuildData("root slots mismatch".into()));
        }
        let b = out.nodes.len() as u32;
        base[i] = (b, k, f.nodes.len() as u32);
        let (cb, ab) = (out.contours.len() as u32, out.colors.len() as u32);
        let fix = |mut node: TreeNode| {
            // Damaged records give garbage indices, which the tree check rejects; no overflow.
            if node.nonleaf != 0 {
                node.first_child = node.first_child.wrapping_sub(k).wrapping_add(b);
            }
            node.first_contour = node.first_contour.wrapping_add(cb);
            node.attr = node.attr.wrapping_add(ab);
            node
        };
        for (r, &g) in global.iter().enumerate() {
            out.nodes[g as usize] = fix(f.nodes[r]);
        }
        out.nodes
            .extend(f.nodes[k as usize..].iter().map(|n| fix(*n)));
        out.contours.extend(f.contours);
        out.colors.extend(f.colors);
        out.normals.extend(f.normals);
        reports.push(std::mem::take(&mut entries[i].report));
    }
    Ok((out, reports))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> SliceData {
        SliceData {
            level: 6,
            cube_level: 2,
            cube: [1, 2, 3],
            depth: 4,
            voxels: vec![
                VoxelData {
                    flags: REFINE_GEOMETRY,
                    xyz: [16, 35, 50],
                    slot: 7,
                    work: 1 << 40,
                    tris: vec![0, 1, 5, 900],
                    contours: vec![(2, 0xdead_beef), (6, 7)],
                },
                VoxelData {
                    flags: REFINE_ATTRIBUTES,
                    xyz: [31, 47, 63],
                    slot: 9,
                    work: 0,
                    tris: vec![999],
                    contours: vec![],
                },
            ],
        }
    }

    const LIMITS: Limits = Limits {
        levels: 12,
        triangles: 1000,
    };

    #[test]
    fn build_data_round_trips() {
        let s = sample();
        assert_eq!(SliceData::decode(&s.encode(), &LIMITS).unwrap(), s);
    }

    #[test]
    fn damaged_build_data_is_an_error() {
        let b = sample().encode();
        for i in 0..b.len() {
            for bit in [0x01, 0x80] {
                let mut d = b.clone();
                d[i] ^= bit;
                assert!(
                    SliceData::decode(&d, &LIMITS).is_err(),
                    "byte {i} bit {bit}"
                );
            }
        }
        for n in 0..b.len() {
            assert!(SliceData::decode(&b[..n], &LIMITS).is_err(), "{n} bytes");
        }
        // Consistent checksums over wrong contents: still errors, never panics.
        let reseal = |mut d: Vec<u8>| {
            d.truncate(d.len() - 4);
            let c = crc32fast::hash(&d);
            d.extend(c.to_le_bytes());
            d
        };
        let small = Limits {
            levels: 12,
            triangles: 900,
        };
        assert!(SliceData::decode(&b, &small).is_err());
        let shallow = Limits {
            levels: 9,
            triangles: 1000,
        };
        assert!(SliceData::decode(&b, &shallow).is_err());
        for i in 4..b.len() - 4 {
            for v in [0u8, 0x7f, 0x80, 0xff] {
                let mut d = b.clone();
                d[i] = v;
                let _ = SliceData::decode(&reseal(d), &LIMITS);
            }
        }
    }

    #[test]
    fn a_cube_of_the_roots_level_is_refused() {
        // Such a slice could hold part of a sibling group, whose children share DXT blocks.
        let mut s = sample();
        s.voxels.truncate(1);
        s.cube_level = 6;
        s.cube = [16, 35, 50];
        assert!(SliceData::decode(&s.encode(), &LIMITS).is_err());
        s.cube_level = 5;
        s.cube = [8, 17, 25];
        assert_eq!(SliceData::decode(&s.encode(), &LIMITS).unwrap(), s);
    }

    #[test]
    fn the_store_gives_back_what_it_got() {
        let s = Store::new(None).unwrap();
        let a = s.put(b"first").unwrap();
        let b = s.put(b"second record").unwrap();
        assert_eq!(s.get(b).unwrap(), b"second record");
        assert_eq!(s.get(a).unwrap(), b"first");
        assert_eq!(s.bytes(), 18);
    }

    #[test]
    fn plans_respect_the_target() {
        // A 32x32 sheet of level-8 voxels with some area each.
        let mut xyz = Vec::new();
        for i in 0..1024u32 {
            let (mut x, mut y) = (0, 0);
            for b in 0..5 {
                x |= (i >> (2 * b) & 1) << b;
                y |= (i >> (2 * b + 1) & 1) << b;
            }
            xyz.push([x, y, 7]);
        }
        let areas = vec![4f64.powi(-8); xyz.len()];
        let target = 64.0 * 1024.0;
        let mut parts = Vec::new();
        let g = Growth::unknown(AttributeKind::Dxt);
        plan(&xyz, &areas, 8, 16, target, &g, (0, [0; 3]), &mut parts);
        assert!(parts.len() > 8, "{}", parts.len());
        let mut next = 0;
        for p in &parts {
            assert_eq!(p.range.start, next);
            next = p.range.end;
            let tail = p.depth == 8 && p.estimate <= TAIL * target;
            // One voxel, or one sibling group (a cube of level 7), may exceed the rule.
            let group = p.cube_level == 7;
            assert!(p.cube_level <= 7);
            assert!(p.estimate <= target || tail || p.range.len() == 1 || p.depth == 1);
            assert!(p.depth >= MIN_DEPTH || p.range.len() == 1 || group);
            assert!(p.depth == 8 || p.depth + MIN_DEPTH <= 8);
            let est = estimate(&areas[p.range.clone()], 8, 8, &g);
            assert_eq!(est[p.depth as usize - 1], p.estimate);
            if p.depth < 8 {
                assert!(est[7] > TAIL * target);
                for d in p.depth + 1..=8 - MIN_DEPTH {
                    assert!(est[d as usize - 1] > target);
                }
            }
            for v in &xyz[p.range.clone()] {
                assert_eq!(v.map(|c| c >> (8 - p.cube_level)), p.cube);
            }
        }
        assert_eq!(next, xyz.len());
    }
}
