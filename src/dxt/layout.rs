//! The bit fields of the attribute words, defined once: the 32-bit colour and normal words and
//! the DXT-like block (docs/FORMAT.md §5). The codecs of this module use them, and
//! `interface::wgsl` hands them to the shader, whose decoders read the same fields by these
//! names.

// 32-bit colour word ("ABGR")

/// Bits per channel of a colour word and of a decoded colour.
pub const CHANNEL_BITS: u32 = 8;
/// Mask of one channel.
pub const CHANNEL_MASK: u32 = (1 << CHANNEL_BITS) - 1;
/// Shift of channel k (R, G, B, A) in a colour word: `k * CHANNEL_BITS`.
pub const fn channel_shift(k: u32) -> u32 {
    k * CHANNEL_BITS
}

// 32-bit normal word

/// Bit of the main axis's sign (set: negative).
pub const NORMAL_SIGN_SHIFT: u32 = 31;
/// Shift of the main axis (0..2; 3 is never written and reads as 2).
pub const NORMAL_AXIS_SHIFT: u32 = 29;
/// Width of the main-axis field.
pub const NORMAL_AXIS_BITS: u32 = 2;
/// Shift and width of `u` (signed), `n[(a+1)%3] = u * 2^-14`.
pub const NORMAL_U_SHIFT: u32 = 14;
pub const NORMAL_U_BITS: u32 = 15;
/// Shift and width of `v` (signed), `n[(a+2)%3] = v * 2^-13`.
pub const NORMAL_V_SHIFT: u32 = 0;
pub const NORMAL_V_BITS: u32 = 14;
/// The main axis in the decoder's integer units (2^-14): `n[a] = ±NORMAL_ONE`; `u` counts in
/// these units, `v` in twice them.
pub const NORMAL_ONE: i32 = 1 << (NORMAL_U_BITS - 1);

/// Signed field of `bits` bits at `shift` of `w`, sign-extended (the shader's `field_signed`).
pub const fn signed_field(w: u32, shift: u32, bits: u32) -> i32 {
    ((w << (32 - shift - bits)) as i32) >> (32 - bits)
}

/// Unsigned field of `bits` bits at `shift` of `w`.
pub const fn field(w: u32, shift: u32, bits: u32) -> u32 {
    (w >> shift) & ((1 << bits) - 1)
}

// DXT block (6 dwords, 16 texels; a normal-only block is its normal half, 4 dwords)

/// Texels of one block.
pub const BLOCK_TEXELS: u32 = 16;
/// Dwords of a colour-and-normal block.
pub const BLOCK_DWORDS: u32 = 6;
/// Dwords of the colour half (endpoints, indices), which comes first.
pub const COLOR_HALF_DWORDS: u32 = 2;
/// Dwords of the normal half (a normal-only block is just this).
pub const NORMAL_HALF_DWORDS: u32 = 4;
/// Colour half: the dword of the two RGB565 endpoints (c0 low, c1 high) and of the indices.
pub const COLOR_ENDS: u32 = 0;
pub const COLOR_INDEX: u32 = 1;
/// Normal half: base normal word, U indices, the two axis fields (U low, V high), V indices.
pub const NORMAL_BASE: u32 = 0;
pub const NORMAL_U_INDEX: u32 = 1;
pub const NORMAL_AXES: u32 = 2;
pub const NORMAL_V_INDEX: u32 = 3;
/// Bits of one texel's index (colour, U, V): texel i at bits `INDEX_BITS * i`.
pub const INDEX_BITS: u32 = 2;
/// Bits of one endpoint (RGB565) and of one axis field in their dwords.
pub const HALF_WORD_BITS: u32 = 16;

/// RGB565 endpoint: shift and width of R, G, B.
pub const RGB565_SHIFT: [u32; 3] = [11, 5, 0];
pub const RGB565_BITS: [u32; 3] = [5, 6, 5];

/// Axis field (16 bits): exponent in bits 0..3, then 4-bit signed x, y, z at these shifts;
/// component = q * 2^(exp - 13) relative to a base whose main component is 1, i.e.
/// `q << (exp + 1)` in the decoder's units.
pub const AXIS_EXP_BITS: u32 = 4;
pub const AXIS_Q_SHIFT: [u32; 3] = [12, 8, 4];
pub const AXIS_Q_BITS: u32 = 4;

/// A channel of `bits` bits widened to [`CHANNEL_BITS`] by bit replication (the shader's
/// `widen`): `(x << (8 - bits)) | (x >> (2 * bits - 8))`.
pub const fn widen(x: u32, bits: u32) -> u32 {
    (x << (CHANNEL_BITS - bits)) | (x >> (2 * bits - CHANNEL_BITS))
}
