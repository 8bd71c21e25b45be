//! The octree format: the one definition that the builder writes and every ray caster reads.
//!
//! Three representations, each in its own module:
//! - [`tree::VoxelTree`]: layout-free nodes with explicit child links, what builders and shape
//!   generators produce and what the file reader decodes slices into;
//! - [`block::Octree`]: the bit-exact in-memory words (child descriptors, far pointers, page
//!   headers, block info and attachments), laid out by [`block::layout`] and checked by
//!   [`validate::validate`] before any ray caster (CPU or GPU) may read it;
//! - [`file`]: the `.esvo` file, a header, a slice directory and checksummed slice payloads,
//!   each payload (a *file slice*) encoded and decoded by [`slice`].
//!
//! [`transform::Transform`] places the octree cube in the world and [`descriptor`] defines the
//! child descriptor's bits.
//!
//! `docs/FORMAT.md` documents every bit.

pub mod block;
pub mod descriptor;
pub mod file;
pub mod slice;
pub mod stats;
pub mod transform;
pub mod tree;
pub mod validate;

pub use block::{layout, Octree};
pub use descriptor::ChildDescriptor;
pub use transform::Transform;
pub use tree::{AttributeKind, TreeNode, VoxelTree};

/// Scale of the root voxel (in [`crate::interface`], shared with the shader).
pub use crate::interface::ROOT_SCALE;
/// Deepest voxel level (voxel size 2^-23, one float ulp in [1, 2)).
pub const MAX_LEVELS: u32 = 23;
/// A page header sits at every page boundary of a block (in [`crate::interface`], shared with
/// the shader).
pub use crate::interface::PAGE_DWORDS;
/// Bytes per page (8 KiB).
pub const PAGE_BYTES: usize = PAGE_DWORDS * 4;
/// Largest near child pointer (15 bits, in qwords) and largest contour pointer (24 bits, in
/// dwords), from the descriptor's bit layout.
pub use descriptor::{MAX_CONTOUR_PTR, MAX_NEAR_PTR};

/// Attachment type ids, as stored in a block's attachment table (defined in
/// [`crate::interface::attach`], shared with the shader).
pub mod attach {
    pub use crate::interface::attach::*;

    /// The DXT attachment of an octree with (`uniform`) or without one colour.
    pub fn dxt(uniform: bool) -> u32 {
        if uniform {
            NORMAL_DXT
        } else {
            COLOR_NORMAL_DXT
        }
    }

    /// The raw attachment of an octree with (`uniform`) or without one colour.
    pub fn raw(uniform: bool) -> u32 {
        if uniform {
            NORMAL_RAW
        } else {
            COLOR_NORMAL_RAW
        }
    }
}
