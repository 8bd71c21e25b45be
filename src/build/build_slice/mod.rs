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
//! [`TARGET_BYTES`] each and holding at most [`MAX_PIECES`] pieces, and writes their build data to a [`Store`]: an unnamed temporary file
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
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Mutex;

use glam::DVec3;

use crate::contour::Contour;
use crate::octree::slice::morton;
use crate::octree::{AttributeKind, TreeNode};

use super::clip::{self, Piece};
use super::shaper::{Polyhedron, Slab};
use super::{stage, BuildError, Child, Ctx, Frag, Progress};

mod data;
mod plan;

pub use data::{Limits, SliceData, Store, VoxelData};
pub use plan::{estimate, plan, Bounds, Growth, Part};

/// Output bytes a build slice aims at (the paper: about 1 MB).
pub const TARGET_BYTES: usize = 1 << 20;
/// Pieces (a triangle once per root voxel it reaches) a build slice's roots may hold together,
/// but for one sibling group: a slice's build memory and the triangles it reads grow with them,
/// and a dense cluster of small triangles makes many pieces and little output. About 7 MB of
/// 224-byte pieces at a slice's top.
pub const MAX_PIECES: usize = 1 << 15;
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

pub(super) const NONE: u32 = u32::MAX;

/// Where and how big build slices are.
#[derive(Clone, Debug)]
pub struct SliceOptions {
    /// Output bytes each slice aims at.
    pub target_bytes: usize,
    /// Pieces each slice may hold ([`MAX_PIECES`]).
    pub max_pieces: usize,
    /// Folder of the temporary build data file (`None`: the system's temporary folder).
    pub dir: Option<PathBuf>,
}

impl SliceOptions {
    /// The bounds of every slice but the root.
    pub fn bounds(&self) -> Bounds {
        Bounds {
            target: self.target_bytes.max(1) as f64,
            pieces: self.max_pieces as u64,
        }
    }
}

impl Default for SliceOptions {
    fn default() -> Self {
        SliceOptions {
            target_bytes: TARGET_BYTES,
            max_pieces: MAX_PIECES,
            dir: None,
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
    /// Pieces its roots hold (a triangle once per root it reaches).
    pub pieces: u64,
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

/// The pieces of the current root's ancestors (levels 1..root level), by triangle: consecutive
/// roots (Morton order) share ancestors, so a slice clips each triangle once per ancestor
/// instead of once per root and level. One record per triangle: the last root that replayed it
/// (`time`), how deep its pieces were then known, and the pieces only at the levels where a clip
/// changed them (most pieces stay the triangle where triangles are small against the voxels, and
/// a dense region's triangles times its ancestor levels of 9-vertex polygons were most of a
/// slice's memory). `ancestors` holds, per level, the current root's ancestor and the time it
/// became so: a record holds for the levels whose ancestor has not changed since it was made
/// (a prefix, since an ancestor that changes changes every level below it).
/// The same for the shapes of the ancestors.
#[derive(Default)]
struct Replay {
    now: u32,
    ancestors: Vec<([u32; 3], u32)>,
    pieces: HashMap<u32, Known>,
    shapes: Vec<([u32; 3], Polyhedron)>,
}

/// What [`Replay`] knows of one triangle's pieces.
struct Known {
    /// When the record was made (the replaying root's [`Replay::now`]).
    time: u32,
    /// Its pieces were known for levels 1..=depth.
    depth: u32,
    /// (level, piece) where the level's clips changed the piece, by level; at any other level the
    /// piece is the one of the level above (at level 0: the triangle).
    changes: Vec<(u32, Piece)>,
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

/// A build slice in the builder's slice table.
pub(super) struct Entry {
    /// Its build data record in the build data store.
    pub(super) at: (u64, u32),
    /// The parent's index in the table ([`NONE`]: the root slice, or a slice whose parent was
    /// built by another process).
    pub(super) parent: u32,
    pub(super) level: u32,
    /// Morton code (level 23) of its first root.
    pub(super) key: u128,
    pub(super) report: SliceReport,
    /// Once built: where its fragment lies in the store, its roots' slots in the parent's
    /// fragment, and its node, contour and attribute counts.
    pub(super) done: Option<Done>,
}

pub(super) struct Done {
    /// Which fragment source (0 in one process; one per file when fragments of several
    /// processes are joined) and where in it.
    pub(super) src: u32,
    pub(super) at: (u64, u32),
    pub(super) slots: Vec<u32>,
    pub(super) nodes: u32,
    pub(super) contours: u32,
    pub(super) attrs: u32,
}

const FRAG_MAGIC: [u8; 4] = *b"EBF1";

/// A finished slice's fragment as a store record: magic, the four counts, the nodes (4 words
/// each: masks, first child, first contour, attributes), contours, colours, normals (words
/// little-endian: a shard's fragments go to other machines), and a CRC-32.
pub(super) fn put_frag(store: &Store, f: &Frag) -> std::io::Result<(u64, u32)> {
    let mut w: Vec<u32> =
        Vec::with_capacity(5 + 4 * f.nodes.len() + f.contours.len() + 2 * f.colors.len());
    w.push(u32::from_le_bytes(FRAG_MAGIC));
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
    if cfg!(target_endian = "big") {
        w.iter_mut().for_each(|x| *x = x.to_le());
    }
    let b: &[u8] = bytemuck::cast_slice(&w);
    store.put_parts(&[b, &crc32fast::hash(b).to_le_bytes()])
}

pub(super) fn decode_frag(b: &[u8]) -> Result<Frag, String> {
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
        .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let [magic, n, c, a, m] = [w[0], w[1], w[2], w[3], w[4]].map(|x| x as usize);
    if magic != u32::from_le_bytes(FRAG_MAGIC) as usize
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

pub(super) struct Shared<'s> {
    /// Build data records.
    pub(super) store: &'s Store,
    /// Finished fragments (the build data store in one process; a shard's output file).
    pub(super) frags: &'s Store,
    pub(super) queue: Mutex<BinaryHeap<Reverse<(u128, u32, usize)>>>,
    pub(super) entries: Mutex<Vec<Entry>>,
    pub(super) error: Mutex<Option<BuildError>>,
    pub(super) limits: Limits,
    pub(super) bounds: Bounds,
    /// Whether a built slice's children are built too (else they wait in the table).
    pub(super) recurse: bool,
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
        cache.now += 1;
        let now = cache.now;
        cache
            .ancestors
            .resize(m.saturating_sub(1), ([u32::MAX; 3], 0));
        let mut same = true;
        for j in 1..m {
            let a = xyz.map(|x| x >> (m - j));
            let e = &mut cache.ancestors[j - 1];
            same &= e.0 == a;
            if !same {
                *e = (a, now);
            }
        }
        let ancestors = &cache.ancestors;
        tris.iter()
            .map(|&t| {
                let k = cache.pieces.entry(t).or_insert_with(|| Known {
                    time: 0,
                    depth: 0,
                    changes: Vec::new(),
                });
                // The deepest level whose piece the record still knows: its ancestors are the
                // ones it was made with.
                let from = (1..=(k.depth as usize).min(m.saturating_sub(1)))
                    .take_while(|&j| ancestors[j - 1].1 <= k.time)
                    .last()
                    .unwrap_or(0);
                while k.changes.last().is_some_and(|c| c.0 as usize > from) {
                    k.changes.pop();
                }
                let mut p = match k.changes.last() {
                    Some((_, q)) => q.clone(),
                    None => self
                        .root_piece(t)
                        .ok_or_else(|| format!("triangle {t} does not reach the root"))?,
                };
                k.depth = from as u32;
                for j in from..m {
                    let size = (-(j as f64)).exp2();
                    let a = xyz.map(|x| x >> (m - j));
                    let lo = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64) * size;
                    let b = m - j - 1;
                    let c = (xyz[0] >> b & 1) | (xyz[1] >> b & 1) << 1 | (xyz[2] >> b & 1) << 2;
                    let q = clip::child_piece(&p, lo, size, c).ok_or_else(|| {
                        format!("triangle {t} does not reach voxel {xyz:?} of level {level}")
                    })?;
                    if !q.same_as(&p) {
                        p = q;
                        if j + 1 < m {
                            k.changes.push((j as u32 + 1, p.clone()));
                        }
                    }
                }
                k.time = now;
                k.depth = m.saturating_sub(1) as u32;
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
    pub(super) fn run_slice<'s>(&'s self, scope: &rayon::Scope<'s>, sh: &'s Shared<'s>) {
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
            let pieces: Vec<u32> = frontier.iter().map(|f| f.data.tris.len() as u32).collect();
            plan(
                &xyz,
                &areas,
                &pieces,
                bottom,
                sh.limits.levels,
                &sh.bounds,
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
                    pieces: part.pieces,
                    estimate_bytes: part.estimate,
                    data_bytes: at.1,
                    ..Default::default()
                },
                done: None,
            });
        }
        let done = Done {
            src: 0,
            at: put_frag(sh.frags, &frag)?,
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
        if !sh.recurse {
            return Ok(());
        }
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
        let sh = self.root_slice(&store, &store, slice_opts, true)?;
        self.progress.stage.store(stage::SLICES, Ordering::Relaxed);
        let sh_ref = &sh;
        rayon::scope(|s| self.run_slice(s, sh_ref));
        if let Some(e) = sh.error.into_inner().expect("error") {
            return Err(e);
        }
        join(
            sh.entries.into_inner().expect("entries"),
            &|_, at| store.get(at),
            None,
        )
    }

    /// The slice table and queue of a build that starts at the root slice: its build data in
    /// `store`, queued; fragments go to `frags`.
    pub(super) fn root_slice<'s>(
        &self,
        store: &'s Store,
        frags: &'s Store,
        slice_opts: &SliceOptions,
        recurse: bool,
    ) -> Result<Shared<'s>, BuildError> {
        let levels = self.opts.levels;
        let bounds = slice_opts.bounds();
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
            &[tris.len() as u32],
            0,
            levels,
            &Bounds {
                target: bounds.target / ROOT_SHARE as f64,
                ..bounds
            },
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
            store,
            frags,
            queue: Mutex::new(BinaryHeap::from([Reverse((0, 0, 0))])),
            entries: Mutex::new(vec![Entry {
                at,
                parent: NONE,
                level: 0,
                key: 0,
                report: SliceReport {
                    depth: data.depth,
                    roots: 1,
                    pieces: data.voxels[0].tris.len() as u64,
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
            bounds,
            recurse,
        };
        self.progress.slices.store(1, Ordering::Relaxed);
        Ok(sh)
    }
}

/// Join the fragments, parents before children, in the order of (root level, Morton code of
/// the first root): each slice's roots fill the slots its parent reserved, its other nodes
/// follow the nodes joined so far. The output is sized exactly up front and each fragment is
/// freed once copied, so joining needs no more memory than the fragments took.
/// `get` reads a fragment record (source, place); `progress` counts the slices joined in its
/// `slices_done`.
pub(super) fn join(
    mut entries: Vec<Entry>,
    get: &dyn Fn(u32, (u64, u32)) -> std::io::Result<Vec<u8>>,
    progress: Option<&Progress>,
) -> Result<(Frag, Vec<SliceReport>), BuildError> {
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
        let Done { src, at, slots, .. } = entries[i].done.take().ok_or_else(lost)?;
        let f = decode_frag(&get(src, at)?)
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
        if let Some(p) = progress {
            p.slices_done.fetch_add(1, Ordering::Relaxed);
        }
    }
    Ok((out, reports))
}

#[cfg(test)]
mod tests;
