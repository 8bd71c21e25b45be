//! What the CPU and the Vulkan ray caster must agree on, defined once: the constants the shader
//! needs and the layout of its uniform block ([`Params`]). build.rs `include!`s this file and
//! writes their WGSL declarations ahead of `shaders/trace.wgsl` (see [`wgsl`]); the crate uses
//! the same items, through their homes (`octree::ROOT_SCALE`, `octree::PAGE_DWORDS`,
//! `octree::attach`, `cpu_trace::DIR_EPSILON`, `render::BEAM_BLOCK`, the Vulkan layer's hit
//! records and uniform block). A test reflects the compiled shader (naga) and checks that the
//! uniform block's size and member offsets are [`Params`]'s.
//!
//! This file uses nothing from the crate or from other crates, so that build.rs can include it.

/// Scale of the root voxel: the octree spans [1, 2)^3 and a voxel at level L has size 2^-L.
pub const ROOT_SCALE: u32 = 23;
/// Direction components below this magnitude are clamped to it (2^-23, as in the reference).
pub const DIR_EPSILON: f32 = 1.0 / (1u32 << 23) as f32;
/// A page header sits at every page boundary of a block.
pub const PAGE_DWORDS: usize = 2048;
/// Side of a beam block in pixels.
pub const BEAM_BLOCK: u32 = 4;
/// Dwords per hit record: t, pos.xyz, node, child | level << 8, iterations, flags.
pub const HIT_WORDS: usize = 8;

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
        /// Bit 0: contours, bit 1: beam (the trace pass reads beam_t), bit 2: write colours,
        /// bit 3: colours are the normal false colour instead of shaded voxel colours.
        pub flags: u32 => "u32",
        pub max_iterations: u32 => "u32",
        pub dir_size: f32 => "f32",
        pub beam_dir_size: f32 => "f32",
        pub t_max: f32 => "f32",
        /// 0: no attributes, 1: DXT blocks, 2: raw colour + normal; 3: DXT normal halves and
        /// 4: raw normals, both with `uniform_color` as every voxel's colour.
        pub attributes: u32 => "u32",
        /// Dword address of the root descriptor; 0xffffffff for an empty octree.
        pub root: u32 => "u32",
        pub beam_cw: u32 => "u32",
        pub beam_ch: u32 => "u32",
        /// The octree words are split over the bindings w0..w5 in chunks of 2^chunk_shift dwords.
        pub chunk_shift: u32 => "u32",
        /// +infinity (WGSL cannot spell it as a constant).
        pub inf: f32 => "f32",
        /// The octree's one colour word (ABGR) for attributes 3 and 4, else 0.
        pub uniform_color: u32 => "u32",
        pub pad: [u32; 2] => "vec2<u32>",
        /// sRGB byte -> linear (`crate::srgb::decode`; entry b in srgb[b / 4][b % 4]).
        pub srgb: [[f32; 4]; 64] => "array<vec4<f32>, 64>",
    }
}

/// The WGSL declarations of the constants and of `Params` that `shaders/trace.wgsl` uses.
pub fn wgsl() -> String {
    let consts: [(&str, String); 9] = [
        ("S_MAX", format!("u32 = {ROOT_SCALE}u")),
        ("DIR_EPSILON", format!("f32 = {DIR_EPSILON:e}f")),
        ("PAGE_DWORDS", format!("u32 = {PAGE_DWORDS}u")),
        ("ATTACH_DXT", format!("u32 = {}u", attach::COLOR_NORMAL_DXT)),
        ("ATTACH_RAW", format!("u32 = {}u", attach::COLOR_NORMAL_RAW)),
        (
            "ATTACH_NORMAL_DXT",
            format!("u32 = {}u", attach::NORMAL_DXT),
        ),
        (
            "ATTACH_NORMAL_RAW",
            format!("u32 = {}u", attach::NORMAL_RAW),
        ),
        ("HIT_WORDS", format!("u32 = {HIT_WORDS}u")),
        ("BEAM_BLOCK", format!("u32 = {BEAM_BLOCK}u")),
    ];
    let mut s = String::from("// Generated by build.rs from src/interface.rs: do not edit.\n\n");
    s.push_str("struct Params {\n");
    for (name, ty) in Params::WGSL_MEMBERS {
        s.push_str(&format!("    {name}: {ty},\n"));
    }
    s.push_str("}\n\n");
    for (name, decl) in consts {
        s.push_str(&format!("const {name}: {decl};\n"));
    }
    s.push('\n');
    s
}
