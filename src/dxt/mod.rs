//! Attribute codecs: 32-bit colour, 32-bit normal and the DXT-like
//! colour/normal block of 16 texels (a sibling group's child voxels, packed; see
//! docs/FORMAT.md §5).
//!
//! Bit layouts follow the ESVO reference (see `shared/docs/esvo-reference.md`,
//! section 3); the code is an independent implementation.
//!
//! # Exactness of the decoders (CPU and GPU)
//!
//! The decoders are written so that a WGSL shader can mirror them exactly:
//!
//! * Colours are decoded with integer masking, shifting, addition and
//!   division only.
//! * Normals are decoded into an *integer* vector (units of 2^-14, scaled by
//!   3 in the block decoder) whose components stay below 2^24 in magnitude,
//!   so the conversion to `f32` is exact. The only floating-point work is the
//!   final normalisation, done as
//!   `len2 = (x*x + y*y) + z*z; inv = 1.0 / sqrt(len2); (x*inv, y*inv, z*inv)`
//!   with separate multiplies and adds (no fused multiply-add).
//!   On the CPU every step is a correctly rounded IEEE operation. WGSL does
//!   not promise a correctly rounded `sqrt` or division (and a shader
//!   compiler may contract `x*x + y*y` into an fma), so a shader's result may
//!   differ from the CPU one by a few ULP in that last step only; everything
//!   before it is bit-exact.
//!
//! **Deliberate deviation from the reference:** the reference decoders
//! convert the packed fields with a shift-and-convert trick that folds the
//! low field bits into a float's fraction. We do not do that; the fields are
//! sign-extended as integers and converted with an exact `i32 -> f32` cast,
//! so that CPU and GPU results are exact and agree.

// Index loops over small fixed-size arrays (components, texels) read more
// clearly than iterator chains in this numeric code.
#![allow(clippy::needless_range_loop)]

use glam::Vec3;
use layout::*;

mod color_enc;
pub mod layout;
mod normal_enc;
#[cfg(test)]
mod tests;

// ---------------------------------------------------------------------------
// 32-bit colour
// ---------------------------------------------------------------------------

/// 32-bit colour, "ABGR": R bits 0..7, G 8..15, B 16..23, A 24..31.
pub fn encode_color(rgba: [u8; 4]) -> u32 {
    (0..4).fold(0, |w, k| {
        w | (u32::from(rgba[k]) << channel_shift(k as u32))
    })
}

/// Inverse of [`encode_color`]: returns `[r, g, b, a]`.
pub fn decode_color(word: u32) -> [u8; 4] {
    [0, 1, 2, 3].map(|k| field(word, channel_shift(k), CHANNEL_BITS) as u8)
}

// ---------------------------------------------------------------------------
// 32-bit normal
// ---------------------------------------------------------------------------

/// Normal word for +Z (main axis 2, positive, u = v = 0).
pub const NORMAL_PLUS_Z: u32 = 2 << NORMAL_AXIS_SHIFT;

/// 32-bit normal: bit 31 sign of the main axis, bits 30..29 main axis `a`
/// (0..2), bits 28..14 `u` (15-bit signed, `n[(a+1)%3] = u * 2^-14`),
/// bits 13..0 `v` (14-bit signed, `n[(a+2)%3] = v * 2^-13`), `n[a] = ±1`.
///
/// Encoder: main axis = the component with the largest `|n|` (the first one
/// on ties), the other two are divided by `|n[a]|`, scaled by 2^14 / 2^13,
/// **rounded to nearest** (half away from zero; the reference truncates) and
/// clamped to `[-16384, 16383]` / `[-8192, 8191]`. The input need not be
/// normalised. Zero or non-finite input encodes +Z ([`NORMAL_PLUS_Z`]).
/// Worst-case round-trip angle error is about 1e-4 rad.
pub fn encode_normal(n: Vec3) -> u32 {
    encode_normal_f64([f64::from(n.x), f64::from(n.y), f64::from(n.z)])
}

/// Same as [`encode_normal`] for an `f64` vector (used by the block encoder).
pub(crate) fn encode_normal_f64(c: [f64; 3]) -> u32 {
    if !c.iter().all(|v| v.is_finite()) {
        return NORMAL_PLUS_Z;
    }
    let mut a = 0;
    for i in 1..3 {
        if c[i].abs() > c[a].abs() {
            a = i;
        }
    }
    let m = c[a];
    if m == 0.0 {
        return NORMAL_PLUS_Z;
    }
    let inv = 1.0 / m.abs();
    // Scale 2^(bits-1), range [-2^(bits-1), 2^(bits-1) - 1].
    let quantise = |x: f64, bits: u32| {
        let one = f64::from(1u32 << (bits - 1));
        (x * inv * one).round().clamp(-one, one - 1.0) as i32
    };
    let u = quantise(c[(a + 1) % 3], NORMAL_U_BITS);
    let v = quantise(c[(a + 2) % 3], NORMAL_V_BITS);
    (u32::from(m < 0.0) << NORMAL_SIGN_SHIFT)
        | ((a as u32) << NORMAL_AXIS_SHIFT)
        | (((u as u32) & ((1 << NORMAL_U_BITS) - 1)) << NORMAL_U_SHIFT)
        | (((v as u32) & ((1 << NORMAL_V_BITS) - 1)) << NORMAL_V_SHIFT)
}

/// Decodes a normal word into an integer vector in units of 2^-14:
/// `r[a] = ±16384`, `r[(a+1)%3] = u`, `r[(a+2)%3] = 2*v`.
/// The (never encoded) axis value 3 is treated as 2.
fn normal_units(word: u32) -> [i32; 3] {
    let a = field(word, NORMAL_AXIS_SHIFT, NORMAL_AXIS_BITS).min(2) as usize;
    let u = signed_field(word, NORMAL_U_SHIFT, NORMAL_U_BITS);
    let v = signed_field(word, NORMAL_V_SHIFT, NORMAL_V_BITS);
    let mut r = [0i32; 3];
    r[a] = if word >> NORMAL_SIGN_SHIFT != 0 {
        -NORMAL_ONE
    } else {
        NORMAL_ONE
    };
    r[(a + 1) % 3] = u;
    r[(a + 2) % 3] = 2 * v;
    r
}

/// Normalises an integer vector (|components| < 2^24, so the casts are
/// exact). Operation order: `len2 = (x*x + y*y) + z*z`,
/// `inv = 1 / sqrt(len2)`, result `(x*inv, y*inv, z*inv)`.
/// Returns `None` for the zero vector.
fn normalize_units(r: [i32; 3]) -> Option<Vec3> {
    let x = r[0] as f32;
    let y = r[1] as f32;
    let z = r[2] as f32;
    let len2 = (x * x + y * y) + z * z;
    if len2 == 0.0 {
        return None;
    }
    let inv = 1.0 / len2.sqrt();
    Some(Vec3::new(x * inv, y * inv, z * inv))
}

/// Decodes a 32-bit normal to unit length.
///
/// The integer vector `(±16384, u, 2v)` (placed by axis, i.e. the format's
/// vector scaled by 2^14, which leaves the normalised result bit-identical)
/// is converted exactly to `f32` and normalised as described in the module
/// docs. Never zero, so always unit length.
pub fn decode_normal(word: u32) -> Vec3 {
    normalize_units(normal_units(word)).unwrap_or(Vec3::Z)
}

// ---------------------------------------------------------------------------
// DXT block
// ---------------------------------------------------------------------------

/// One DXT-like block: 3 little-endian u64 = 6 u32 words, covering 16 texels
/// (16 consecutive texels of a sibling group's texel stream: the valid
/// children of its nodes, node by node).
///
/// * `words[0]`: colour endpoints c0 (RGB565: r bits 11..15, g 5..10,
///   b 0..4) in bits 0..15 and c1 in bits 16..31.
/// * `words[1]`: 2-bit colour index per texel (texel i at bits 2i);
///   palette c0, c1, 2/3 c0 + 1/3 c1, 1/3 c0 + 2/3 c1; alpha 255.
/// * `words[2]`: base normal in the 32-bit normal format.
/// * `words[3]`: 2-bit U index per texel.
/// * `words[4]`: U axis in bits 0..15 and V axis in bits 16..31, each: exp
///   bits 0..3, z 4..7, y 8..11, x 12..15 (4-bit signed q);
///   axis = q * 2^(exp-13) relative to a base whose main component is 1.
/// * `words[5]`: 2-bit V index per texel.
///
/// Decoded normal (before normalising) = base + cu*U + cv*V with
/// cu, cv in {-1, -1/3, 1/3, 1} for index 0..3.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[repr(C)]
pub struct DxtBlock(pub [u32; 6]);

/// One texel's input: sRGB-byte colour and a normal (any length, non-zero;
/// a zero or non-finite normal is treated as +Z by the encoder and by
/// [`block_error`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Texel {
    pub color: [u8; 3],
    pub normal: Vec3,
}

/// Encodes up to 16 texels; `None` = unused slot (don't care, decodes to
/// anything). Deterministic: the same input always gives the same bits.
///
/// Colour: two most distant colours as initial endpoints, nearest-palette
/// assignment, then least-squares endpoint refinement and a small
/// hill-climb on the quantised endpoints (all minimising the sum of squared
/// errors). Blocks of one colour use an exhaustive per-channel search for
/// the endpoint pair whose 2/3-1/3 blend is closest (error ≤ 1 per channel).
///
/// Normal: candidates are the base alone (mean direction, or the input
/// nearest the mean when |sum| < 0.1·count), the reference encoder's
/// lattice (U = farthest input, V = worst residual), and two refined
/// lattices (starting from the most divergent pair of inputs and from a box
/// along the principal axes of the inputs; a few alternating least-squares
/// iterations, then quantisation with compensation: after rounding U the
/// base and V are refitted, after rounding V the base). Each axis uses the
/// finest exponent that holds its components; every texel takes the best of
/// the 16 (cu, cv) combinations under the exact decoder, and the candidate
/// with the smallest worst-case angle is kept. Roughly 5-10 µs per block.
pub fn encode_block(texels: &[Option<Texel>; 16]) -> DxtBlock {
    let colors = texels.map(|t| t.map(|t| t.color));
    let normals = texels.map(|t| t.map(|t| t.normal));
    let (ends, cidx) = color_enc::encode_colors(&colors);
    let nf = normal_enc::encode_normals(&normals);
    let mut w = [0u32; BLOCK_DWORDS as usize];
    w[COLOR_ENDS as usize] = ends;
    w[COLOR_INDEX as usize] = cidx;
    let n = COLOR_HALF_DWORDS;
    w[(n + NORMAL_BASE) as usize] = nf.base;
    w[(n + NORMAL_U_INDEX) as usize] = nf.uidx;
    w[(n + NORMAL_AXES) as usize] = nf.axes;
    w[(n + NORMAL_V_INDEX) as usize] = nf.vidx;
    DxtBlock(w)
}

/// Expands an RGB565 value to 8 bits per channel by bit replication:
/// `r8 = (r5 << 3) | (r5 >> 2)`, `g8 = (g6 << 2) | (g6 >> 4)`,
/// `b8 = (b5 << 3) | (b5 >> 2)`.
fn expand_565(c: u32) -> [u32; 3] {
    const fn channel(c: u32, k: usize) -> u32 {
        widen(field(c, RGB565_SHIFT[k], RGB565_BITS[k]), RGB565_BITS[k])
    }
    [channel(c, 0), channel(c, 1), channel(c, 2)]
}

/// Palette entry `idx` (0..3) per channel from expanded endpoints e0, e1:
/// 0 -> e0, 1 -> e1, 2 -> (2*e0 + e1 + 1) / 3, 3 -> (e0 + 2*e1 + 1) / 3
/// (integer division, i.e. rounded to nearest; a third never ties).
fn palette_entry(e0: u32, e1: u32, idx: u32) -> u32 {
    match idx & 3 {
        0 => e0,
        1 => e1,
        2 => (2 * e0 + e1 + 1) / 3,
        _ => (e0 + 2 * e1 + 1) / 3,
    }
}

/// Decodes the colour of `texel` (0..16; panics otherwise) as `[r, g, b, 255]`.
/// Integer only: endpoints expanded by [bit replication](expand_565), blend
/// `(2*e0 + e1 + 1) / 3` resp. `(e0 + 2*e1 + 1) / 3` per channel.
pub fn decode_block_color(block: &DxtBlock, texel: usize) -> [u8; 4] {
    assert!(texel < BLOCK_TEXELS as usize, "texel index out of range");
    let ends = block.0[COLOR_ENDS as usize];
    let e0 = expand_565(field(ends, 0, HALF_WORD_BITS));
    let e1 = expand_565(field(ends, HALF_WORD_BITS, HALF_WORD_BITS));
    let idx = field(
        block.0[COLOR_INDEX as usize],
        INDEX_BITS * texel as u32,
        INDEX_BITS,
    );
    [
        palette_entry(e0[0], e1[0], idx) as u8,
        palette_entry(e0[1], e1[1], idx) as u8,
        palette_entry(e0[2], e1[2], idx) as u8,
        255,
    ]
}

/// Decodes one 16-bit axis field into integer units of 2^-14:
/// component = q * 2^(exp+1) (= q * 2^(exp-13) in normal units).
fn axis_units(half: u32) -> [i32; 3] {
    let scale = 2i32 << field(half, 0, AXIS_EXP_BITS);
    let q = |k: usize| signed_field(half, AXIS_Q_SHIFT[k], AXIS_Q_BITS) * scale;
    [q(0), q(1), q(2)]
}

/// The unnormalised block normal for index pair (iu, iv), times 3, in
/// integer units of 2^-14: `3*base + (2*iu - 3)*U + (2*iv - 3)*V`.
/// Magnitudes: |3*base| ≤ 49152, each axis term ≤ 3*8*2^16, so every
/// component is < 2^22 and converts to `f32` exactly.
fn lattice_units(base: u32, axes: u32, iu: u32, iv: u32) -> [i32; 3] {
    let b = normal_units(base);
    let u = axis_units(field(axes, 0, HALF_WORD_BITS));
    let v = axis_units(field(axes, HALF_WORD_BITS, HALF_WORD_BITS));
    let ku = 2 * (iu & 3) as i32 - 3;
    let kv = 2 * (iv & 3) as i32 - 3;
    let mut r = [0i32; 3];
    for k in 0..3 {
        r[k] = 3 * b[k] + ku * u[k] + kv * v[k];
    }
    r
}

/// Unit normal for an index pair, as the decoder computes it (falls back to
/// the base normal when the sum is exactly zero).
fn lattice_normal(base: u32, axes: u32, iu: u32, iv: u32) -> Vec3 {
    normalize_units(lattice_units(base, axes, iu, iv)).unwrap_or_else(|| decode_normal(base))
}

/// All 16 lattice normals of a block (index `iu + 4*iv`) as x, y, z arrays,
/// computed exactly like [`decode_block_normal`] (same operations, laid out
/// for vectorisation; used by the encoder).
fn lattice_normals_soa(base: u32, axes: u32) -> [[f32; 16]; 3] {
    let b = normal_units(base);
    let u = axis_units(field(axes, 0, HALF_WORD_BITS));
    let v = axis_units(field(axes, HALF_WORD_BITS, HALF_WORD_BITS));
    let mut out = [[0f32; 16]; 3];
    let mut len2 = [0f32; 16];
    for k in 0..16 {
        let ku = 2 * (k & 3) as i32 - 3;
        let kv = 2 * (k >> 2) as i32 - 3;
        for c in 0..3 {
            out[c][k] = (3 * b[c] + ku * u[c] + kv * v[c]) as f32;
        }
    }
    for k in 0..16 {
        len2[k] = (out[0][k] * out[0][k] + out[1][k] * out[1][k]) + out[2][k] * out[2][k];
    }
    let mut inv = [0f32; 16];
    for k in 0..16 {
        inv[k] = 1.0 / len2[k].sqrt();
    }
    for c in out.iter_mut() {
        for k in 0..16 {
            c[k] *= inv[k];
        }
    }
    if len2.contains(&0.0) {
        let fb = decode_normal(base);
        for k in 0..16 {
            if len2[k] == 0.0 {
                [out[0][k], out[1][k], out[2][k]] = fb.to_array();
            }
        }
    }
    out
}

/// Decodes the normal of `texel` (0..16; panics otherwise) to unit length.
///
/// Operation order (all integer until the last step): base word -> integer
/// vector `(±16384, u, 2v)` by axis; each axis field -> `q * (2 << exp)`;
/// `n3 = 3*base + ku*U + kv*V` with `ku = 2*iu - 3`, `kv = 2*iv - 3`
/// (i.e. cu = ku/3; the common factor 3 and 2^-14 vanish on normalising);
/// convert exactly to `f32`; normalise as `len2 = (x*x + y*y) + z*z`,
/// `inv = 1 / sqrt(len2)`, `n * inv`. If `n3` is exactly zero (impossible
/// for encoder output) the decoded base normal is returned instead.
pub fn decode_block_normal(block: &DxtBlock, texel: usize) -> Vec3 {
    assert!(texel < BLOCK_TEXELS as usize, "texel index out of range");
    let n = |k: u32| block.0[(COLOR_HALF_DWORDS + k) as usize];
    let index = |k: u32| field(n(k), INDEX_BITS * texel as u32, INDEX_BITS);
    lattice_normal(
        n(NORMAL_BASE),
        n(NORMAL_AXES),
        index(NORMAL_U_INDEX),
        index(NORMAL_V_INDEX),
    )
}

/// Sanitised unit-length target for an input normal: `n / |n|` in `f64`,
/// or +Z for zero or non-finite input.
fn unit_target(n: Vec3) -> [f64; 3] {
    let v = [f64::from(n.x), f64::from(n.y), f64::from(n.z)];
    let len2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    if !len2.is_finite() || len2 == 0.0 {
        return [0.0, 0.0, 1.0];
    }
    let inv = 1.0 / len2.sqrt();
    [v[0] * inv, v[1] * inv, v[2] * inv]
}

/// Angle (radians) between a unit `f32` vector and a unit target, computed
/// robustly as `atan2(|a x b|, a . b)` in `f64`.
fn angle_between(a: Vec3, t: [f64; 3]) -> f64 {
    let a = [f64::from(a.x), f64::from(a.y), f64::from(a.z)];
    let cx = a[1] * t[2] - a[2] * t[1];
    let cy = a[2] * t[0] - a[0] * t[2];
    let cz = a[0] * t[1] - a[1] * t[0];
    let d = a[0] * t[0] + a[1] * t[1] + a[2] * t[2];
    (cx * cx + cy * cy + cz * cz).sqrt().atan2(d)
}

/// Largest per-channel colour error (0..255, RGB only) and largest normal
/// angle error (radians, between the decoded normal and the normalised
/// input) over the used texels after decoding `block`. `(0, 0.0)` if no
/// texel is used.
pub fn block_error(texels: &[Option<Texel>; 16], block: &DxtBlock) -> (u8, f32) {
    let mut max_c = 0u8;
    let mut max_a = 0f64;
    for (i, t) in texels.iter().enumerate() {
        let Some(t) = t else { continue };
        let c = decode_block_color(block, i);
        for k in 0..3 {
            max_c = max_c.max(c[k].abs_diff(t.color[k]));
        }
        let n = decode_block_normal(block, i);
        max_a = max_a.max(angle_between(n, unit_target(t.normal)));
    }
    (max_c, max_a as f32)
}
