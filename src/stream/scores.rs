//! Scores: what loading a slice is worth to the views.
//!
//! Loading slice `s` (node level `M`) refines the level-`M` voxels of its cube into their
//! children. Its score is the projected size in pixels of a level-`M` voxel at the cube's nearest
//! point, divided by the LOD in pixels: about how much detail it adds. Cubes outside the view
//! frustum get a thousandth of that (they still load when memory is plentiful). A camera path
//! scores with the next frame's camera too (prefetching). An update loads the best unloaded
//! slice whose parent is loaded while it fits; when the budget is full it evicts the
//! lowest-scoring evictable slices, but only while their scores are below the candidate's, so
//! every eviction raises the total score.

use glam::DVec3;

use crate::octree::{PAGE_BYTES, PAGE_DWORDS};
use crate::render::{Camera, RayGen};

use super::{cmp_morton, rec_bytes, trunk, Streamer};

/// Score offset of the slices the feedback frame needs or uses (above any geometric score).
pub(super) const FEEDBACK: f32 = 1e6;

/// The feedback frame's resolution divisor.
pub(super) const FEEDBACK_DIV: u32 = 4;

/// A camera as the scores need it, in octree coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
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

/// Resident leaf slices, lowest score first (lazy: entries are checked when popped).
pub(super) type Leaves =
    std::collections::BinaryHeap<std::cmp::Reverse<(i32, std::cmp::Reverse<u32>)>>;

impl Streamer {
    pub(super) fn score(&self, id: usize, views: &[View]) -> f32 {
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

    /// The slices a coarse frame of `v` needs (unloaded, refining a visible voxel coarser than
    /// the footprint) and uses (resident, on the path to a visible voxel), with their weights.
    pub(super) fn feedback(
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

    /// About the least resident bytes loading slice `c` adds: its blocks grow by at least its
    /// payload less the split bits (less a page for the rounding of the pages it frees).
    pub(super) fn least_bytes(&self, c: u32) -> u64 {
        let si = &self.shared.slices[c as usize];
        let words = (si.len as usize / 4).saturating_sub(si.node_count.div_ceil(32) as usize);
        (words / PAGE_DWORDS).saturating_sub(1) as u64 * PAGE_BYTES as u64
    }

    /// An upper bound of the resident bytes that evicting for a candidate of `score` whose
    /// parent is `parent` could ever free, as [`Self::victim`] picks victims: every block of
    /// the resident slices (not the root) that score below it and are not its ancestors, when
    /// every resident descendant of theirs does too (a slice is evicted only once its children
    /// are), with their records, and the trunk blocks their trunk slots could empty (the blocks
    /// that their unloads lay again are not subtracted).
    pub(super) fn evictable_bytes(&self, parent: u32, score: f32) -> u64 {
        let n = self.shared.slices.len();
        let mut keep = vec![false; n];
        let mut a = parent;
        loop {
            keep[a as usize] = true;
            if a == 0 {
                break;
            }
            a = self.shared.slices[a as usize].parent;
        }
        // Post order over the resident slices: evictable when it scores below `score`, is not
        // kept and all its resident children are evictable.
        let mut evictable = vec![false; n];
        let mut stack = vec![(0u32, false)];
        let (mut bytes, mut slots) = (0u64, 0u64);
        let block = |b: u32| {
            self.recs
                .get(b as usize)
                .and_then(|r| r.as_ref())
                .map_or(0, |r| {
                    r.pages as u64 * PAGE_BYTES as u64 + rec_bytes(r.roots.len())
                })
        };
        while let Some((i, done)) = stack.pop() {
            let si = &self.shared.slices[i as usize];
            let kids = si.first_child..si.first_child + si.child_count;
            if !done {
                stack.push((i, true));
                for c in kids {
                    if self.resident[c as usize].is_some() {
                        stack.push((c, false));
                    }
                }
                continue;
            }
            let Some(r) = self.resident[i as usize].as_ref() else {
                continue;
            };
            let ok = i != 0
                && !keep[i as usize]
                && self.scores[i as usize] < score
                && kids
                    .clone()
                    .all(|c| self.resident[c as usize].is_none() || evictable[c as usize]);
            if ok {
                evictable[i as usize] = true;
                bytes += block(r.final_block);
                bytes += kids.map(|c| block(self.frontier[c as usize])).sum::<u64>();
                slots += r.trunk.len() as u64;
            }
        }
        let tblocks = slots.min(self.trunk_blocks.len().saturating_sub(1) as u64);
        bytes
            + tblocks
                * (self.trunk_layout.pages() as u64 * PAGE_BYTES as u64
                    + rec_bytes(0)
                    + 4 * trunk::TRUNK_SLOTS as u64)
    }

    /// Pop the lowest-scoring evictable leaf slice if it scores below `score` and is not
    /// `parent` (which stays, as does everything scoring higher).
    pub(super) fn victim(&self, leaves: &mut Leaves, parent: u32, score: f32) -> Option<u32> {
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

    pub(super) fn is_candidate(&self, c: u32, min: f32) -> bool {
        let si = &self.shared.slices[c as usize];
        self.resident[c as usize].is_none()
            && self.failed[c as usize].is_none()
            && self.resident[si.parent as usize].is_some()
            && self.scores[c as usize] >= min
    }
}
