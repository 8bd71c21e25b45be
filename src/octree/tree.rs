//! `VoxelTree`: the layout-free octree that builders produce and the file reader decodes into.
//!
//! Every non-leaf voxel has a [`TreeNode`]; the root is `nodes[0]`. The non-leaf children of a
//! node are contiguous in `nodes`, in increasing child index, and always stored after their
//! parent, so the node list is acyclic by construction. Attributes of a voxel live in its
//! parent's node (as in the child descriptor): `Raw` stores one (colour, normal) pair per valid
//! child; `Dxt` packs the texels of each sibling group — the valid children of its nodes, node by
//! node in rank order, each node's in child order — into [`DxtBlock`]s of 16 texels
//! ([`group_blocks`]): a group's first texel starts a block, and a node's `attr` is the index of
//! its first texel in the texel stream (block `t / 16`, texel `t % 16`).

use crate::dxt::{DxtBlock, Texel};

/// The DXT blocks of one sibling group's texel stream (`texels`: the valid children of its
/// nodes, node by node, each node's in child order): blocks of 16 consecutive texels, the last
/// one partly unused. The builder's attribute test, the tree and every layout use exactly these.
pub fn group_blocks(texels: &[Texel]) -> Vec<DxtBlock> {
    texels
        .chunks(16)
        .map(|chunk| {
            let mut t = [None; 16];
            for (slot, texel) in t.iter_mut().zip(chunk) {
                *slot = Some(*texel);
            }
            crate::dxt::encode_block(&t)
        })
        .collect()
}

use super::descriptor::ChildDescriptor;
use super::MAX_LEVELS;

/// Which colour/normal attachment an octree carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AttributeKind {
    /// Geometry only.
    None = 0,
    /// DXT-like compressed colour + normal blocks.
    Dxt = 1,
    /// Uncompressed 32-bit colour and 32-bit normal per voxel.
    Raw = 2,
}

impl AttributeKind {
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::None),
            1 => Some(Self::Dxt),
            2 => Some(Self::Raw),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Dxt => "dxt",
            Self::Raw => "raw",
        }
    }
}

/// One non-leaf voxel: the masks of its children and where their data lies.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct TreeNode {
    pub valid: u8,
    pub nonleaf: u8,
    pub contour_mask: u8,
    /// Index in `nodes` of the first non-leaf child (meaningless when `nonleaf == 0`).
    pub first_child: u32,
    /// Index in `contours` of the first child contour.
    pub first_contour: u32,
    /// `Raw`: index in `colors`/`normals` of the first valid child. `Dxt`: index of the first
    /// child's texel in the texel stream of `dxt` (16 per block; a multiple of 16 for the first
    /// node of a sibling group, the previous sibling's plus its valid count for the others).
    pub attr: u32,
}

/// A whole octree without memory layout.
#[derive(Clone, Debug, PartialEq)]
pub struct VoxelTree {
    /// Deepest voxel level the tree may hold (1..=23).
    pub levels: u32,
    pub attributes: AttributeKind,
    pub nodes: Vec<TreeNode>,
    pub contours: Vec<u32>,
    pub colors: Vec<u32>,
    pub normals: Vec<u32>,
    pub dxt: Vec<DxtBlock>,
    /// The one colour (sRGB RGBA8) of every voxel, when the tree has no per-voxel colours:
    /// then `Raw` trees have no `colors` (`attr` indexes `normals`) and the colour dwords
    /// (0 and 1) of every DXT block are 0.
    pub uniform_color: Option<[u8; 4]>,
}

/// Counts of one voxel level (level 1 = the root's children).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LevelCounts {
    pub level: u32,
    pub voxels: u64,
    pub nonleaf: u64,
    pub leaves: u64,
    pub contours: u64,
}

impl VoxelTree {
    /// An empty tree (no voxel at all).
    pub fn empty(levels: u32, attributes: AttributeKind) -> Self {
        VoxelTree {
            levels,
            attributes,
            nodes: Vec::new(),
            contours: Vec::new(),
            colors: Vec::new(),
            normals: Vec::new(),
            dxt: Vec::new(),
            uniform_color: None,
        }
    }

    /// Give every voxel the colour `color` and drop the per-voxel colours (raw colours, the
    /// colour dwords of DXT blocks): what a mesh without colour variation stores. No-op without
    /// attributes.
    pub fn make_uniform(&mut self, color: [u8; 4]) {
        if self.attributes == AttributeKind::None {
            return;
        }
        self.uniform_color = Some(color);
        self.colors = Vec::new();
        for b in &mut self.dxt {
            b.0[0] = 0;
            b.0[1] = 0;
        }
    }

    pub fn has_contours(&self) -> bool {
        !self.contours.is_empty()
    }

    /// Node index of non-leaf child `c` of node `n`, if that child is non-leaf.
    pub fn child_node(&self, n: u32, c: u32) -> Option<u32> {
        let node = &self.nodes[n as usize];
        (node.nonleaf >> c & 1 != 0)
            .then(|| node.first_child + ChildDescriptor::rank(node.nonleaf, c))
    }

    /// Contour word of child `c` of node `n`, if it has one.
    pub fn child_contour(&self, n: u32, c: u32) -> Option<u32> {
        let node = &self.nodes[n as usize];
        (node.contour_mask >> c & 1 != 0).then(|| {
            self.contours
                [(node.first_contour + ChildDescriptor::rank(node.contour_mask, c)) as usize]
        })
    }

    /// Structural check: every index in range, masks consistent, children after parents,
    /// each node referenced exactly once, depth within `levels` and 23.
    pub fn check(&self) -> Result<(), String> {
        if self.levels == 0 || self.levels > MAX_LEVELS {
            return Err(format!("levels {} outside 1..=23", self.levels));
        }
        if self.uniform_color.is_some() {
            if self.attributes == AttributeKind::None {
                return Err("a uniform colour without attributes".into());
            }
            if !self.colors.is_empty() || self.dxt.iter().any(|b| b.0[0] | b.0[1] != 0) {
                return Err("per-voxel colours in a tree of one colour".into());
            }
        }
        if self.nodes.is_empty() {
            return Ok(());
        }
        let mut referenced = vec![false; self.nodes.len()];
        let mut stack = vec![(0u32, 0u32)];
        while let Some((n, level)) = stack.pop() {
            let node = self.nodes[n as usize];
            if node.valid == 0 {
                return Err(format!("node {n}: empty valid mask"));
            }
            if node.nonleaf & !node.valid != 0 || node.contour_mask & !node.valid != 0 {
                return Err(format!(
                    "node {n}: non-leaf or contour mask outside valid mask"
                ));
            }
            if node.nonleaf != 0 && level + 1 >= self.levels {
                return Err(format!("node {n}: children below level {}", self.levels));
            }
            let nc = node.contour_mask.count_ones() as usize;
            if node.first_contour as usize + nc > self.contours.len() {
                return Err(format!("node {n}: contour index out of range"));
            }
            match self.attributes {
                AttributeKind::None => {}
                AttributeKind::Raw => {
                    let na = node.valid.count_ones() as usize;
                    let values = match self.uniform_color {
                        Some(_) => self.normals.len(),
                        None => self.colors.len().min(self.normals.len()),
                    };
                    if node.attr as usize + na > values {
                        return Err(format!("node {n}: attribute index out of range"));
                    }
                }
                AttributeKind::Dxt => {
                    if node.attr as u64 + node.valid.count_ones() as u64
                        > 16 * self.dxt.len() as u64
                    {
                        return Err(format!("node {n}: DXT texel index out of range"));
                    }
                    if n == 0 && !node.attr.is_multiple_of(16) {
                        return Err("the root's texels do not start a DXT block".into());
                    }
                }
            }
            let k = node.nonleaf.count_ones();
            if k > 0 {
                let first = node.first_child as u64;
                if first <= n as u64 || first + k as u64 > self.nodes.len() as u64 {
                    return Err(format!(
                        "node {n}: children {first}..+{k} out of order or range"
                    ));
                }
                for i in 0..k {
                    let ch = node.first_child + i;
                    if std::mem::replace(&mut referenced[ch as usize], true) {
                        return Err(format!("node {ch}: referenced twice"));
                    }
                    if self.attributes == AttributeKind::Dxt {
                        let attr = self.nodes[ch as usize].attr;
                        let packed = match i {
                            0 => attr.is_multiple_of(16),
                            _ => {
                                let prev = self.nodes[(ch - 1) as usize];
                                attr == prev.attr.wrapping_add(prev.valid.count_ones())
                            }
                        };
                        if !packed {
                            return Err(format!(
                                "node {ch}: texels not packed in its sibling group's DXT stream"
                            ));
                        }
                    }
                    stack.push((ch, level + 1));
                }
            }
        }
        Ok(())
    }

    /// Voxel counts per level 1..=levels.
    pub fn level_counts(&self) -> Vec<LevelCounts> {
        let mut out: Vec<LevelCounts> = (1..=self.levels)
            .map(|level| LevelCounts {
                level,
                ..Default::default()
            })
            .collect();
        if self.nodes.is_empty() {
            return out;
        }
        let mut stack = vec![(0u32, 0usize)];
        while let Some((n, depth)) = stack.pop() {
            let node = self.nodes[n as usize];
            let c = &mut out[depth];
            c.voxels += node.valid.count_ones() as u64;
            c.nonleaf += node.nonleaf.count_ones() as u64;
            c.leaves += (node.valid & !node.nonleaf).count_ones() as u64;
            c.contours += node.contour_mask.count_ones() as u64;
            for i in 0..node.nonleaf.count_ones() {
                stack.push((node.first_child + i, depth + 1));
            }
        }
        out
    }

    /// Total voxel count (all levels, the root excluded).
    pub fn voxel_count(&self) -> u64 {
        self.level_counts().iter().map(|c| c.voxels).sum()
    }
}
