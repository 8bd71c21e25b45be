//! What the CPU and the Vulkan ray caster must agree on, defined once: the constants the shader
//! needs and the layout of its uniform block ([`Params`]). build.rs `include!`s this file and
//! writes their WGSL declarations ahead of `shaders/trace.wgsl` (see [`wgsl`]); the crate uses
//! the same items, through their homes (`octree::ROOT_SCALE`, `octree::PAGE_DWORDS`,
//! `octree::attach`, `cpu_trace::DIR_EPSILON`, `render::BEAM_BLOCK`, the Vulkan layer's hit
//! records and uniform block). A test reflects the compiled shader (naga) and checks that the
//! uniform block's size and member offsets are [`Params`]'s.
//!
//! The child descriptor's bits are defined in `octree::descriptor`; [`wgsl`] writes them too,
//! with one WGSL accessor function per field, so that the shader shifts no descriptor bit by
//! hand.
//!
//! This file uses nothing from other crates and, from the crate, only `octree::descriptor`
//! (which uses only `core`): build.rs includes both, at the same module paths.

use crate::octree::descriptor;

/// Scale of the root voxel: the octree spans [1, 2)^3 and a voxel at level L has size 2^-L.
pub const ROOT_SCALE: u32 = 23;
/// Direction components below this magnitude are clamped to it (2^-23, as in the reference).
pub const DIR_EPSILON: f32 = 1.0 / (1u32 << 23) as f32;
/// The contour slab test's round-off allowance (a power of two, 2^-21 = 8 ulp of 1): every
/// caster widens a slab's half-width by `SLAB_ROUND_OFF * (Σ|n_i·w_i| + SLAB_ROUND_OFF_SIZES *
/// size)` (see `Contour::ray_interval_world`), which bounds the f32 error of the slab's numerator
/// at any level and ray distance, so that no surface inside a slab is lost to rounding.
pub const SLAB_ROUND_OFF: f32 = 1.0 / (1u32 << 21) as f32;
/// Voxel sizes in that allowance: covers `Σ|n_i|·size/2 ≤ 46.5·size` (rounding of the centre's
/// half) and `|0.75·P·size| ≤ 47.25·size`.
pub const SLAB_ROUND_OFF_SIZES: f32 = 96.0;
/// A page header sits at every page boundary of a block.
pub const PAGE_DWORDS: usize = 2048;
/// Side of a beam block in pixels.
pub const BEAM_BLOCK: u32 = 4;
/// Beam corners beyond the image on each side (`render::beam`): the most a block's window
/// reaches past its own corners.
pub const BEAM_MARGIN: u32 = 3;
/// Dwords per hit record: t, pos.xyz, node, child | level << 8, iterations, flags.
pub const HIT_WORDS: usize = 8;

/// Value of [`Params::root`] for an empty octree.
pub const NO_ROOT: u32 = u32::MAX;
/// Dwords of BlockInfo: `[slice id, index in slice, offset back to the block start, attachment
/// count]`; the attachment table (`[type, offset from the BlockInfo]` pairs) follows.
pub const BLOCK_INFO_DWORDS: usize = 4;
/// The words of BlockInfo and its attachment table, by name.
pub mod block_info {
    /// The block's slice id and its index in the slice.
    pub const SLICE: u32 = 0;
    pub const INDEX: u32 = 1;
    /// Offset back from the BlockInfo to the block start: the dwords of the node area.
    pub const BACK: u32 = 2;
    /// Number of attachment-table entries (the validator allows at most [`MAX_ATTACHMENTS`]).
    pub const ATTACHMENTS: u32 = 3;
    pub const MAX_ATTACHMENTS: u32 = 8;
    /// Dwords of an attachment-table entry: `[type, offset of the pool from the BlockInfo]`.
    pub const ENTRY_DWORDS: u32 = 2;
}
/// Node-area dwords per entry of the DXT line table (16 qword slots).
pub const DXT_LINE_DWORDS: usize = 32;
/// Dwords of a DXT line-table entry: `[texel position at the line's start, slot codes]`.
pub const DXT_LINE_ENTRY_DWORDS: usize = 2;
/// Bits of one qword slot's code in a line-table entry (slot s at bits `DXT_SLOT_BITS * s`).
pub const DXT_SLOT_BITS: u32 = 2;
/// Dwords of one voxel's values in a raw pool: the colour word, then the normal word (the
/// normal word alone when the colour is uniform).
pub const RAW_VALUE_DWORDS: usize = 2;
/// DXT line-table code of a qword slot: no descriptor (nothing counted).
pub const DXT_SLOT_NONE: u32 = 0;
/// DXT line-table code: a descriptor whose texels follow the previous descriptor's.
pub const DXT_SLOT_NEXT: u32 = 1;
/// DXT line-table code: the first descriptor of a sibling group (its texels start a block).
pub const DXT_SLOT_GROUP: u32 = 2;

/// A contour word's fields (`contour::Contour`): thickness T (7 bits, unsigned) at the top, then
/// position P (7 bits, signed) and the normal's x, y, z (6 bits each, signed).
pub mod contour_bits {
    /// Lowest bit of the thickness field.
    pub const THICKNESS_SHIFT: u32 = 25;
    /// Lowest bit of the position field.
    pub const POSITION_SHIFT: u32 = 18;
    /// Width of the position field.
    pub const POSITION_BITS: u32 = 7;
    /// Lowest bits of the normal's x, y and z fields.
    pub const NORMAL_SHIFTS: [u32; 3] = [12, 6, 0];
    /// Width of each normal field.
    pub const NORMAL_BITS: u32 = 6;
}

/// Bits of [`Params::flags`].
pub mod flags {
    /// Contours narrow the voxels.
    pub const CONTOURS: u32 = 1;
    /// The beam pass ran: the trace pass starts each ray at its block's beam distance.
    pub const BEAM: u32 = 2;
    /// The trace pass writes shaded colours.
    pub const COLORS: u32 = 4;
    /// The colours are the normal false colour instead of the shaded voxel colours.
    pub const NORMAL_COLORS: u32 = 8;
    /// The colours are the depth grey over the frame's hit range (`render::shade`'s
    /// `Shade::Depth`), made by the `depth` pass after the trace pass.
    pub const DEPTH_COLORS: u32 = 16;
    /// The colours are the iteration heat map (`Shade::Iterations`).
    pub const ITERATION_COLORS: u32 = 32;
    /// The colours are the level heat map (`Shade::Level`).
    pub const LEVEL_COLORS: u32 = 64;
}

/// The frame's counters that the trace pass sums on the device (one dword each, in the
/// counters buffer): what a frame read back without its hit records still reports.
pub mod counters {
    /// The low and high dwords of the sum of every pixel's iterations (a 64-bit sum kept as
    /// two dwords: the high one counts the wraps of the low one).
    pub const ITERATIONS_LO: u32 = 0;
    pub const ITERATIONS_HI: u32 = 1;
    /// Pixels that hit a voxel.
    pub const HITS: u32 = 2;
    /// Pixels whose traversal stopped at the iteration cap.
    pub const CAPPED: u32 = 3;
    /// The least and the greatest hit distance as order keys (`order_key`: unsigned order is
    /// float order); no hit leaves the keys of +inf and 0.
    pub const T_MIN: u32 = 4;
    pub const T_MAX: u32 = 5;
    /// Dwords of the counters buffer.
    pub const WORDS: u32 = 6;
    /// Pixels each invocation of the `count` pass sums.
    pub const CHUNK: u32 = 256;
}

/// The order key of a float: its bits with the sign flipped for positive values and all bits
/// flipped for negative ones, so that keys compare as unsigned integers as the floats do
/// (`-0.0` below `+0.0`). The shader's `order_key` is the same function.
pub const fn order_key(x: f32) -> u32 {
    let b = x.to_bits();
    if b >> 31 != 0 {
        !b
    } else {
        b | 0x8000_0000
    }
}

/// The float of an [`order_key`].
pub const fn from_order_key(k: u32) -> f32 {
    f32::from_bits(if k >> 31 != 0 { k & 0x7fff_ffff } else { !k })
}

/// Bits of a hit record's flags word (its last dword).
pub mod hit_flags {
    /// The ray hit a voxel.
    pub const HIT: u32 = 1;
    /// The traversal stopped at the iteration cap.
    pub const CAPPED: u32 = 2;
}

/// Attachment type ids, as stored in a block's attachment table.
pub mod attach {
    /// DXT-like colour + normal blocks: a line table, then each sibling group's texels packed
    /// in blocks of 16 (docs/FORMAT.md §5).
    pub const COLOR_NORMAL_DXT: u32 = 1;
    /// The normal half of DXT blocks (the line table, then 4 dwords per block), for octrees of one
    /// colour (the colour is in the octree, not per voxel).
    pub const NORMAL_DXT: u32 = 2;
    /// Uncompressed colour + normal, one offset per node qword slot plus value pairs.
    pub const COLOR_NORMAL_RAW: u32 = 3;
    /// Uncompressed normals only (octrees of one colour): one offset per node qword slot plus
    /// one normal per valid child.
    pub const NORMAL_RAW: u32 = 5;
    /// Contours, 32 bits each, reached through the descriptor's contour pointer.
    pub const CONTOUR: u32 = 6;
}

/// Declares the uniform block once: the Rust struct and its WGSL member list.
macro_rules! uniform_block {
    ($(#[$sm:meta])* pub struct $name:ident {
        $($(#[$m:meta])* pub $field:ident: $ty:ty => $wgsl:literal,)*
    }) => {
        $(#[$sm])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug)]
        pub struct $name {
            $($(#[$m])* pub $field: $ty,)*
        }

        impl $name {
            /// The members in order: name and WGSL type.
            pub const WGSL_MEMBERS: &'static [(&'static str, &'static str)] =
                &[$((stringify!($field), $wgsl),)*];
        }
    };
}

uniform_block! {
    /// The uniform block of the trace and beam passes (`params` in the shader).
    pub struct Params {
        pub origin: [f32; 3] => "vec3<f32>",
        pub origin_size: f32 => "f32",
        pub width: u32 => "u32",
        pub height: u32 => "u32",
        /// [`flags`](mod@flags) bits: contours, beam (the trace pass reads beam_t), write colours,
        /// and which colours (shaded voxel colours, or the normal, depth, iteration or level
        /// false colours).
        pub flags: u32 => "u32",
        pub max_iterations: u32 => "u32",
        pub dir_size: f32 => "f32",
        pub beam_dir_size: f32 => "f32",
        pub t_max: f32 => "f32",
        /// 0: no attributes, 1: DXT blocks, 2: raw colour + normal; 3: DXT normal halves and
        /// 4: raw normals, both with `uniform_color` as every voxel's colour.
        pub attributes: u32 => "u32",
        /// Dword address of the root descriptor; [`NO_ROOT`] for an empty octree.
        pub root: u32 => "u32",
        pub beam_cw: u32 => "u32",
        pub beam_ch: u32 => "u32",
        /// The octree words are split over the bindings w0..w5 in chunks of 2^chunk_shift dwords.
        pub chunk_shift: u32 => "u32",
        /// +infinity (WGSL cannot spell it as a constant).
        pub inf: f32 => "f32",
        /// The octree's one colour word (ABGR) for attributes 3 and 4, else 0.
        pub uniform_color: u32 => "u32",
        /// A beam block's start: the least corner distance of its window times this
        /// (`render::beam::BeamPlan::scale`).
        pub beam_scale: f32 => "f32",
        pub pad: u32 => "u32",
        /// `render::beam::BeamPlan::reach`: the squared half-pixel distances from the image
        /// centre below which a block's window reaches 1, 2, 3 corners beyond its own.
        pub beam_reach: [u32; 4] => "vec4<u32>",
        /// sRGB byte -> linear (`crate::srgb::decode`; entry b in srgb[b / 4][b % 4]).
        pub srgb: [[f32; 4]; 64] => "array<vec4<f32>, 64>",
    }
}

/// The WGSL constants that `shaders/trace.wgsl` uses: name, type and value, in the order
/// [`wgsl`] declares them.
pub fn wgsl_constants() -> Vec<(String, &'static str, String)> {
    use crate::dxt::layout as dl;
    let u = |name: &str, v: u32| (name.to_string(), "u32", format!("{v}u"));
    let i = |name: &str, v: i32| (name.to_string(), "i32", format!("{v}i"));
    let cb = contour_bits::NORMAL_SHIFTS;
    vec![
        u("S_MAX", ROOT_SCALE),
        ("DIR_EPSILON".into(), "f32", format!("{DIR_EPSILON:e}f")),
        (
            "SLAB_ROUND_OFF".into(),
            "f32",
            format!("{SLAB_ROUND_OFF:e}f"),
        ),
        (
            "SLAB_ROUND_OFF_SIZES".into(),
            "f32",
            format!("{SLAB_ROUND_OFF_SIZES:e}f"),
        ),
        u("PAGE_DWORDS", PAGE_DWORDS as u32),
        u("HIT_WORDS", HIT_WORDS as u32),
        u("BEAM_BLOCK", BEAM_BLOCK),
        u("BEAM_MARGIN", BEAM_MARGIN),
        u("NO_ROOT", NO_ROOT),
        u("FLAG_CONTOURS", flags::CONTOURS),
        u("FLAG_BEAM", flags::BEAM),
        u("FLAG_COLORS", flags::COLORS),
        u("FLAG_NORMAL_COLORS", flags::NORMAL_COLORS),
        u("FLAG_DEPTH_COLORS", flags::DEPTH_COLORS),
        u("FLAG_ITERATION_COLORS", flags::ITERATION_COLORS),
        u("FLAG_LEVEL_COLORS", flags::LEVEL_COLORS),
        u("COUNT_ITERATIONS_LO", counters::ITERATIONS_LO),
        u("COUNT_ITERATIONS_HI", counters::ITERATIONS_HI),
        u("COUNT_HITS", counters::HITS),
        u("COUNT_CAPPED", counters::CAPPED),
        u("COUNT_T_MIN", counters::T_MIN),
        u("COUNT_T_MAX", counters::T_MAX),
        u("COUNT_CHUNK", counters::CHUNK),
        u("HIT_FLAG_HIT", hit_flags::HIT),
        u("HIT_FLAG_CAPPED", hit_flags::CAPPED),
        u("ATTACH_DXT", attach::COLOR_NORMAL_DXT),
        u("ATTACH_RAW", attach::COLOR_NORMAL_RAW),
        u("ATTACH_NORMAL_DXT", attach::NORMAL_DXT),
        u("ATTACH_NORMAL_RAW", attach::NORMAL_RAW),
        u("BLOCK_INFO_DWORDS", BLOCK_INFO_DWORDS as u32),
        u("DXT_LINE_DWORDS", DXT_LINE_DWORDS as u32),
        u("DXT_SLOT_NONE", DXT_SLOT_NONE),
        u("DXT_SLOT_GROUP", DXT_SLOT_GROUP),
        u("DESCRIPTOR_DWORDS", descriptor::DESCRIPTOR_DWORDS),
        u("CHILD_PTR_SHIFT", descriptor::CHILD_PTR_SHIFT),
        u("FAR_BIT", descriptor::FAR_BIT),
        u("VALID_SHIFT", descriptor::VALID_SHIFT),
        u("CONTOUR_PTR_SHIFT", descriptor::CONTOUR_PTR_SHIFT),
        u("SHIFTED_VALID_BIT", descriptor::SHIFTED_VALID_BIT),
        u("SHIFTED_MASK_BIT", descriptor::SHIFTED_MASK_BIT),
        u("CONTOUR_THICKNESS_SHIFT", contour_bits::THICKNESS_SHIFT),
        u("CONTOUR_POSITION_SHIFT", contour_bits::POSITION_SHIFT),
        u("CONTOUR_POSITION_BITS", contour_bits::POSITION_BITS),
        u("CONTOUR_NX_SHIFT", cb[0]),
        u("CONTOUR_NY_SHIFT", cb[1]),
        u("CONTOUR_NZ_SHIFT", cb[2]),
        u("CONTOUR_NORMAL_BITS", contour_bits::NORMAL_BITS),
        u("INFO_BACK", block_info::BACK),
        u("INFO_ATTACHMENTS", block_info::ATTACHMENTS),
        u("MAX_ATTACHMENTS", block_info::MAX_ATTACHMENTS),
        u("ATTACH_ENTRY_DWORDS", block_info::ENTRY_DWORDS),
        u("DXT_LINE_ENTRY_DWORDS", DXT_LINE_ENTRY_DWORDS as u32),
        u("DXT_SLOT_BITS", DXT_SLOT_BITS),
        u("RAW_VALUE_DWORDS", RAW_VALUE_DWORDS as u32),
        u("CHANNEL_BITS", dl::CHANNEL_BITS),
        u("NORMAL_SIGN_SHIFT", dl::NORMAL_SIGN_SHIFT),
        u("NORMAL_AXIS_SHIFT", dl::NORMAL_AXIS_SHIFT),
        u("NORMAL_AXIS_BITS", dl::NORMAL_AXIS_BITS),
        u("NORMAL_U_SHIFT", dl::NORMAL_U_SHIFT),
        u("NORMAL_U_BITS", dl::NORMAL_U_BITS),
        u("NORMAL_V_SHIFT", dl::NORMAL_V_SHIFT),
        u("NORMAL_V_BITS", dl::NORMAL_V_BITS),
        i("NORMAL_ONE", dl::NORMAL_ONE),
        u("BLOCK_TEXELS", dl::BLOCK_TEXELS),
        u("BLOCK_DWORDS", dl::BLOCK_DWORDS),
        u("COLOR_HALF_DWORDS", dl::COLOR_HALF_DWORDS),
        u("NORMAL_HALF_DWORDS", dl::NORMAL_HALF_DWORDS),
        u("COLOR_ENDS", dl::COLOR_ENDS),
        u("COLOR_INDEX", dl::COLOR_INDEX),
        u("NORMAL_BASE", dl::NORMAL_BASE),
        u("NORMAL_U_INDEX", dl::NORMAL_U_INDEX),
        u("NORMAL_AXES", dl::NORMAL_AXES),
        u("NORMAL_V_INDEX", dl::NORMAL_V_INDEX),
        u("INDEX_BITS", dl::INDEX_BITS),
        u("HALF_WORD_BITS", dl::HALF_WORD_BITS),
        u("R565_SHIFT", dl::RGB565_SHIFT[0]),
        u("G565_SHIFT", dl::RGB565_SHIFT[1]),
        u("B565_SHIFT", dl::RGB565_SHIFT[2]),
        u("R565_BITS", dl::RGB565_BITS[0]),
        u("G565_BITS", dl::RGB565_BITS[1]),
        u("B565_BITS", dl::RGB565_BITS[2]),
        u("AXIS_EXP_BITS", dl::AXIS_EXP_BITS),
        u("AXIS_QX_SHIFT", dl::AXIS_Q_SHIFT[0]),
        u("AXIS_QY_SHIFT", dl::AXIS_Q_SHIFT[1]),
        u("AXIS_QZ_SHIFT", dl::AXIS_Q_SHIFT[2]),
        u("AXIS_Q_BITS", dl::AXIS_Q_BITS),
    ]
}

/// The WGSL accessor functions of the child descriptor's fields, the `octree::descriptor`
/// functions of the same names (masks as `u32`, `is_far` as `bool`), and the bit-field helpers
/// of `dxt::layout` (`field`, `signed_field`, `widen`).
const DESCRIPTOR_FUNCTIONS: &str = "\
fn child_ptr(w0: u32) -> u32 { return w0 >> CHILD_PTR_SHIFT; }
fn is_far(w0: u32) -> bool { return (w0 & FAR_BIT) != 0u; }
fn valid_mask(w0: u32) -> u32 { return (w0 >> VALID_SHIFT) & 0xffu; }
fn nonleaf_mask(w0: u32) -> u32 { return w0 & 0xffu; }
fn contour_ptr(w1: u32) -> u32 { return w1 >> CONTOUR_PTR_SHIFT; }
fn contour_mask(w1: u32) -> u32 { return w1 & 0xffu; }
fn field(w: u32, shift: u32, bits: u32) -> u32 { return (w >> shift) & ((1u << bits) - 1u); }
fn signed_field(w: u32, shift: u32, bits: u32) -> i32 {
    return bitcast<i32>(w << (32u - shift - bits)) >> (32u - bits);
}
fn widen(x: u32, bits: u32) -> u32 {
    return (x << (CHANNEL_BITS - bits)) | (x >> (2u * bits - CHANNEL_BITS));
}
";

/// The WGSL declarations of the constants, the descriptor accessors and `Params` that
/// `shaders/trace.wgsl` uses.
pub fn wgsl() -> String {
    let mut s = String::from("// Generated by build.rs from src/interface.rs: do not edit.\n\n");
    s.push_str("struct Params {\n");
    for (name, ty) in Params::WGSL_MEMBERS {
        s.push_str(&format!("    {name}: {ty},\n"));
    }
    s.push_str("}\n\n");
    for (name, ty, value) in wgsl_constants() {
        s.push_str(&format!("const {name}: {ty} = {value};\n"));
    }
    s.push('\n');
    s.push_str(DESCRIPTOR_FUNCTIONS);
    s.push('\n');
    s
}
