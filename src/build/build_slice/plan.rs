//! Planning child slices: the output estimate of a run of voxels ([`estimate`], calibrated by
//! the parent's [`Growth`]) and the split rule ([`plan`]), within [`Bounds`].

use std::ops::Range;

use crate::octree::AttributeKind;

use super::{MIN_DEPTH, TAIL};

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

/// What a child slice should stay within.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    /// Output bytes a slice aims at.
    pub target: f64,
    /// Pieces a slice's roots may hold together (a triangle counts once per root it reaches):
    /// what building the slice keeps in memory, and the triangles it reads, grow with them.
    pub pieces: u64,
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
    /// Pieces of its roots.
    pub pieces: u64,
}

/// The slice split rule. `xyz` (Morton order), `areas` and `pieces` (how many triangles each
/// holds a piece of) are the voxels of `level` waiting to be refined inside the cube
/// (`cube_level`, `cube`); `growth` calibrates the estimate. The cube becomes one slice down to
/// `levels` if its estimate is within [`TAIL`] times the target bytes, else as deep as the
/// estimate allows within the target (at least one level, leaving at least [`MIN_DEPTH`]
/// below), if that is at least [`MIN_DEPTH`] levels and its voxels hold at most
/// `bounds.pieces` pieces, or if only one voxel is left or the cube is one voxel of the level
/// above (one sibling group, which is never split: its children are attribute-tested together,
/// as their DXT blocks pack them); otherwise each of its 8 sub-cubes that holds voxels is
/// planned the same way. A voxel or sibling group over `bounds.pieces` stops before the last
/// level, so that its children are cut. So a
/// parent has any number of child slices, of cubes at any level, and a dense cluster of small
/// triangles, little output but many pieces, is cut into slices that hold at most
/// `bounds.pieces` each (but for single sibling groups, which are shallow).
#[allow(clippy::too_many_arguments)]
pub fn plan(
    xyz: &[[u32; 3]],
    areas: &[f64],
    pieces: &[u32],
    level: u32,
    levels: u32,
    bounds: &Bounds,
    growth: &Growth,
    cube: (u32, [u32; 3]),
    out: &mut Vec<Part>,
) {
    let mut before = Vec::with_capacity(pieces.len() + 1);
    before.push(0u64);
    for &n in pieces {
        before.push(before.last().expect("one") + n as u64);
    }
    let p = Planner {
        xyz,
        areas,
        before,
        level,
        levels,
        bounds,
        growth,
    };
    p.plan(cube, 0..xyz.len(), levels - level, out)
}

struct Planner<'a> {
    xyz: &'a [[u32; 3]],
    areas: &'a [f64],
    /// Pieces of the voxels before each index (and of all, last).
    before: Vec<u64>,
    level: u32,
    levels: u32,
    bounds: &'a Bounds,
    growth: &'a Growth,
}

impl Planner<'_> {
    /// Plan the voxels `range` of the cube, at most `cap` levels deep.
    fn plan(
        &self,
        (cube_level, cube): (u32, [u32; 3]),
        range: Range<usize>,
        cap: u32,
        out: &mut Vec<Part>,
    ) {
        let (xyz, level, target) = (self.xyz, self.level, self.bounds.target);
        let pieces = self.before[range.end] - self.before[range.start];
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
        }
        .min(cap);
        // A cube of the roots' parent level holds one sibling group, which is never split: its
        // children are attribute-tested together (they share DXT blocks).
        let over = pieces > self.bounds.pieces;
        let whole = range.len() == 1 || cube_level + 1 >= level;
        if (depth >= MIN_DEPTH.min(max_depth) && !over) || whole {
            // A voxel or sibling group over the pieces bound cannot be cut: it stops before the
            // last level, so that its children, which can, are cut.
            let depth = match over {
                true => depth.min(max_depth - 1).max(1),
                false => depth,
            };
            out.push(Part {
                cube_level,
                cube,
                depth,
                range: range.clone(),
                estimate: est[depth as usize - 1],
                pieces,
            });
            return;
        }
        // Cut for its pieces, its sub-cubes go no deeper than it would have: smaller cubes
        // estimate less and would otherwise take the last levels whole, larger than estimated.
        let cap = if over && depth >= MIN_DEPTH.min(max_depth) {
            depth
        } else {
            cap
        };
        let shift = level - cube_level - 1;
        let mut start = range.start;
        while start < range.end {
            let sub = xyz[start].map(|x| x >> shift);
            let mut end = start + 1;
            while end < range.end && xyz[end].map(|x| x >> shift) == sub {
                end += 1;
            }
            self.plan((cube_level + 1, sub), start..end, cap, out);
            start = end;
        }
    }
}
