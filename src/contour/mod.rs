//! Contours: one slab (a pair of parallel planes) per voxel, packed in 32 bits.
//!
//! A voxel's shape is the voxel cube intersected with its own slab and with every ancestor's slab.
//! Builders must make each slab enclose the surface inside the voxel, or the octree gets holes;
//! [`Contour::enclosing`] and [`Contour::from_extent`] give that guarantee.
//!
//! # Bit layout
//!
//! | bits   | field | type              |
//! |--------|-------|-------------------|
//! | 31..25 | T     | 7-bit unsigned    |
//! | 24..18 | P     | 7-bit signed      |
//! | 17..12 | nx    | 6-bit signed      |
//! | 11..6  | ny    | 6-bit signed      |
//! | 5..0   | nz    | 6-bit signed      |
//!
//! The normal `n = (nx, ny, nz)` is stored unnormalised; [`Contour::quantize_normal`] makes its
//! dominant component ±31.
//!
//! # The slab
//!
//! In voxel-local coordinates (the voxel cube is `[-0.5, 0.5]^3`, unit = voxel size) the slab is
//! `|n·x − 0.75·P| ≤ 0.375·T`, with `n` the integer vector. In f32:
//!
//! ```text
//! centre = 0.75 * (P as f32)        exact: a multiple of 1/4 below 64
//! half   = 0.375 * (T as f32)       exact: a multiple of 1/8 below 48
//! dot    = ((nx*x + ny*y) + nz*z)   left to right, one rounding per operation, no fused multiply-add
//! inside = |dot − centre| <= half + tolerance
//! ```
//!
//! # Decoding: masking, not shift-and-convert
//!
//! Fields are decoded by masking and integer sign extension. This is a deliberate deviation from the
//! reference, which shifts a field to the top bits and converts the whole word to float, so that
//! the lower fields leak into the fraction. With masking, a GPU shader (`extractBits(i32(w), 12u,
//! 6u)` and so on) decodes the same integers as this CPU code, bit for bit, and the slab constants
//! above are exact on both.
//!
//! # Position range
//!
//! The reference clamps P to ±48. We use the full 7-bit range −64..=63: decoding is plain masking,
//! so every value is exact, and conservativeness only depends on the encoder's enclosure check, not
//! on the range. The wider range gives thinner slabs near the cube corners, where the centre of
//! the surface's extent lies beyond ±36 (0.75·48) in `n·x` units (the cube reaches ±46.5 for
//! `n = (±31, ±31, ±31)`).
//!
//! # Margins
//!
//! The encoders are exactly as tight as the f32 slab test allows: a planar surface lying on the
//! centre grid gets T = 0. They guarantee enclosure of the given points under the f32 test, not
//! a margin for ray-casting round-off; a builder or ray caster that wants one widens the extent
//! or the t-interval itself.

use glam::Vec3;

#[cfg(test)]
mod tests;

/// A voxel's slab, packed as described in the module documentation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[repr(transparent)]
pub struct Contour(pub u32);

// The field positions are in `crate::interface`, shared with the Vulkan shader.
use crate::interface::contour_bits::{
    NORMAL_BITS, NORMAL_SHIFTS, POSITION_BITS, POSITION_SHIFT, THICKNESS_SHIFT,
};
/// The slab test's round-off allowance (in `crate::interface`, shared with the shader).
pub use crate::interface::{SLAB_ROUND_OFF, SLAB_ROUND_OFF_SIZES};

/// Quantisation step of the slab bounds in `n·x` units: the centre moves by 0.75 (two steps) per
/// unit of P, the half-width by 0.375 per unit of T.
const STEP: f64 = 0.375;

impl Contour {
    /// Largest thickness field value.
    pub const THICKNESS_MAX: u32 = 127;
    /// Smallest position field value.
    pub const POSITION_MIN: i32 = -64;
    /// Largest position field value.
    pub const POSITION_MAX: i32 = 63;
    /// Smallest normal component.
    pub const NORMAL_MIN: i32 = -32;
    /// Largest normal component; a quantised normal's dominant component is ± this.
    pub const NORMAL_MAX: i32 = 31;

    /// The integer normal `(nx, ny, nz)`, each in −32..=31.
    pub fn normal(self) -> [i32; 3] {
        NORMAL_SHIFTS.map(|shift| sign_extend(self.0, shift, NORMAL_BITS))
    }

    /// The position field P, in −64..=63.
    pub fn position(self) -> i32 {
        sign_extend(self.0, POSITION_SHIFT, POSITION_BITS)
    }

    /// The thickness field T, in 0..=127.
    pub fn thickness(self) -> u32 {
        self.0 >> THICKNESS_SHIFT
    }

    /// Packs the fields; `None` if any is outside its bit range (normal components −32..=31,
    /// position −64..=63, thickness 0..=127). The normal is not required to be quantised.
    pub fn from_fields(n: [i32; 3], position: i32, thickness: u32) -> Option<Contour> {
        let normal_ok = n
            .iter()
            .all(|c| (Self::NORMAL_MIN..=Self::NORMAL_MAX).contains(c));
        if !normal_ok
            || !(Self::POSITION_MIN..=Self::POSITION_MAX).contains(&position)
            || thickness > Self::THICKNESS_MAX
        {
            return None;
        }
        let mut word = thickness << THICKNESS_SHIFT
            | (position as u32 & ((1 << POSITION_BITS) - 1)) << POSITION_SHIFT;
        for (c, shift) in n.into_iter().zip(NORMAL_SHIFTS) {
            word |= (c as u32 & ((1 << NORMAL_BITS) - 1)) << shift;
        }
        Some(Contour(word))
    }

    /// Slab centre and half-width along the integer normal, in the units of n·x (voxel-local
    /// coords): centre = 0.75 P, half = 0.375 T. Both are exact in f32.
    pub fn slab(self) -> (f32, f32) {
        (
            0.75 * self.position() as f32,
            0.375 * self.thickness() as f32,
        )
    }

    /// Whether the voxel-local point `p` satisfies `|n·p − centre| ≤ half + tolerance`, evaluated in
    /// f32 exactly as the module documentation states. False for NaN.
    pub fn contains(self, p: Vec3, tolerance: f32) -> bool {
        let (centre, half) = self.slab();
        (dot32(self.normal(), p) - centre).abs() <= half + tolerance
    }

    /// Quantise a direction to the 6-bit normal (dominant component ±31, others rounded), or None
    /// for zero/non-finite.
    ///
    /// Each component is `round(31 · d_i / max_j |d_j|)` evaluated in f64 (so subnormal inputs
    /// work), rounding halves away from zero. Ties for the dominant axis give ±31 on each of them.
    pub fn quantize_normal(dir: Vec3) -> Option<[i32; 3]> {
        if !dir.is_finite() {
            return None;
        }
        let d = dir.to_array().map(f64::from);
        let max = d.iter().fold(0.0f64, |m, c| m.max(c.abs()));
        if max == 0.0 {
            return None;
        }
        Some(d.map(|c| (c / max * 31.0).round() as i32))
    }

    /// The tightest encodable slab with normal `n` (already quantised) that encloses every point
    /// (voxel-local): `contains(p, 0.0)` holds for each of them.
    ///
    /// `n·p` is evaluated with the same f32 formula as [`Contour::contains`], and the extent
    /// `[min, max]` of those values goes to [`Contour::from_extent`]; the points are then re-tested,
    /// widening T if float rounding ever disagreed. `None` if the points are empty, a point is not
    /// finite, `n` is out of range, or no encodable slab is wide enough. Points inside the voxel
    /// cube always fit.
    pub fn enclosing(n: [i32; 3], points: &[Vec3]) -> Option<Contour> {
        let mut lo = f32::INFINITY;
        let mut hi = f32::NEG_INFINITY;
        for &p in points {
            let d = dot32(n, p);
            if !d.is_finite() {
                return None;
            }
            lo = lo.min(d);
            hi = hi.max(d);
        }
        let mut contour = Self::from_extent(n, lo, hi)?;
        // Monotone rounding makes the extent test in `from_extent` sufficient; this re-test is
        // the guard the contract promises, not a path expected to run.
        while !points.iter().all(|&p| contour.contains(p, 0.0)) {
            let thickness = contour.thickness() + 1;
            contour = Self::from_fields(n, contour.position(), thickness)?;
        }
        Some(contour)
    }

    /// The tightest encodable slab with normal `n` whose f32 slab test accepts every value of n·x
    /// in `[lo, hi]`.
    ///
    /// P is the nearest integer to `(lo + hi) / 1.5` (the slab centre nearest the extent's middle),
    /// clamped to −64..=63. T is then the smallest value with `|lo − centre| ≤ half` and
    /// `|hi − centre| ≤ half` in f32; since f32 subtraction rounds monotonically, every value in
    /// between passes too. For a fixed T the feasible centres form an interval around the middle,
    /// so the nearest P is optimal: no other P allows a smaller T. The half-width exceeds
    /// `(hi − lo) / 2` by less than 0.75 (up to 0.375 from rounding P, and under 0.375 from
    /// rounding T up).
    ///
    /// `None` if `n` is out of range, `lo`/`hi` are not finite, `lo > hi`, or T would exceed 127.
    pub fn from_extent(n: [i32; 3], lo: f32, hi: f32) -> Option<Contour> {
        if !(lo.is_finite() && hi.is_finite()) || lo > hi {
            return None;
        }
        Self::from_fields(n, 0, 0)?;
        let (lo64, hi64) = (f64::from(lo), f64::from(hi));
        // The centre 0.75·P nearest the middle (lo + hi)/2.
        let position = ((lo64 + hi64) / 1.5)
            .round()
            .clamp(f64::from(Self::POSITION_MIN), f64::from(Self::POSITION_MAX))
            as i32;
        let centre = 0.75 * f64::from(position);
        let need = (hi64 - centre).max(centre - lo64).max(0.0);
        // First guess from exact arithmetic, then settle on the f32 test, which is the contract.
        let mut thickness = (need / STEP).ceil().min(f64::from(Self::THICKNESS_MAX + 1)) as u32;
        let encloses = |thickness: u32| {
            let (centre, half) = (0.75 * position as f32, 0.375 * thickness as f32);
            (lo - centre).abs() <= half && (hi - centre).abs() <= half
        };
        while thickness <= Self::THICKNESS_MAX && !encloses(thickness) {
            thickness += 1;
        }
        while thickness > 0 && encloses(thickness - 1) {
            thickness -= 1;
        }
        Self::from_fields(n, position, thickness)
    }

    /// Express this slab in the local coordinates of child `child` (bit0 = +x half, bit1 = +y,
    /// bit2 = +z): returns `(n, lo, hi)`, the slab as an interval of n·y where y is the child's
    /// local coordinate (child cube `[-0.5, 0.5]^3`, scaled by 2 from the parent).
    ///
    /// With `s_i = +1` for a set child bit and −1 otherwise, the child's centre is at `s/4` in the
    /// parent, `x = s/4 + y/2`, so the slab becomes `|n·y − (1.5·P − 0.5·Σ s_i·n_i)| ≤ 0.75·T`.
    /// `lo`/`hi` are multiples of 1/4 below 256 in magnitude, hence exact in f32. They may reach
    /// outside the child cube's range of n·y, `±0.5·Σ|n_i|`; a builder re-encoding them with
    /// [`Contour::from_extent`] should clamp to that range first. Bits of `child` above bit 2 are
    /// ignored.
    pub fn to_child(self, child: u8) -> ([i32; 3], f32, f32) {
        let n = self.normal();
        let offset: i32 = (0..3)
            .map(|axis| {
                if child >> axis & 1 == 1 {
                    n[axis]
                } else {
                    -n[axis]
                }
            })
            .sum();
        let centre = 0.5 * (3 * self.position() - offset) as f32;
        let half = 0.75 * self.thickness() as f32;
        (n, centre - half, centre + half)
    }

    /// Ray/slab interval: ray p(t) = origin + t*dir in voxel-local coordinates; returns (t_enter,
    /// t_exit) of the slab, t_enter <= t_exit; for n·dir == 0 returns (-inf, +inf) if the origin is
    /// inside, else an empty interval (t_enter > t_exit). No NaN for any finite input.
    ///
    /// Evaluated in f64 and rounded to f32 at the end: `t = (centre ± half − n·origin) / n·dir`.
    /// This is the accurate reference; ray casters use [`Contour::ray_interval_world`].
    pub fn ray_interval(self, origin: Vec3, dir: Vec3) -> (f32, f32) {
        let n = self.normal();
        let (centre, half) = self.slab();
        let num = f64::from(centre) - dot64(n, origin.to_array().map(f64::from));
        let den = dot64(n, dir.to_array().map(f64::from));
        slab_interval_f64(num, f64::from(half), den)
    }

    /// The t-interval of the slab along the ray `o + t·d` in octree space, for the voxel with centre
    /// `center` and size `size` (> 0). Returns `(t_enter, t_exit)`, with the same conventions as
    /// [`Contour::ray_interval`]. The caller passes unmirrored coordinates.
    ///
    /// The slab in octree space is `|n·(x − c)/s − 0.75·P| ≤ 0.375·T`; along the ray this gives
    /// `t·(n·d) = num ± hw`. In f32, in this order, one rounding per operation, no fused
    /// multiply-add (the GPU ray caster uses the same sequence):
    ///
    /// ```text
    /// w   = c − o                               per component
    /// p   = (nx*w.x, ny*w.y, nz*w.z)
    /// num = ((p.x + p.y) + p.z) + (0.75*P)*s
    /// hw  = (0.375*T)*s + R*(((|p.x| + |p.y|) + |p.z|) + S*s)
    /// den = (nx*d.x + ny*d.y) + nz*d.z
    /// den == 0: (−inf, +inf) if |num| <= hw, else (+inf, −inf)
    /// den  > 0: ((num − hw)/den, (num + hw)/den)
    /// den  < 0: ((num + hw)/den, (num − hw)/den)
    /// ```
    ///
    /// `R` = [`SLAB_ROUND_OFF`] (2^-21) and `S` = [`SLAB_ROUND_OFF_SIZES`] (96) widen the slab by
    /// a bound on the f32 error of `num`: `w` is `(lower − o) + s/2` rounded twice, the products
    /// and sums round once each, so `|num − exact| ≤ 4·2^-24·(Σ|n_i|·(|w_i| + s/2) + |0.75·P·s|)`
    /// (the largest ratio over 2·10^7 random voxels of levels 1-23 and origins up to 4 away was
    /// 3.73; `ray_interval_world_holds_every_point_inside_the_slab` in the tests), which grows
    /// with the distance over the voxel size: at level 14 from 2 away it reaches 0.17 in `n·x`
    /// units, far above the builder's margin, so without the allowance a ray can pass a surface
    /// that its slab holds. `R` is twice that bound, for the rounding of `den` and the
    /// divisions; the allowance is exact to compute (powers of two) and costs a voxel's slab
    /// nothing until the error itself is near the voxel's size (level 21 and deeper).
    ///
    /// WGSL allows division within 2.5 ULP and may contract `a*b + c` into a fused multiply-add,
    /// so a GPU's t values can differ from these by a few ULP even with the same sequence.
    ///
    /// Dividing both bounds (rather than `t_mid ± t_half`) keeps a tiny `den` from producing
    /// `inf − inf`. If `num`, `hw` or `den` overflow (only for inputs beyond about 1e36), the same
    /// formula is evaluated in f64 instead, so no finite input gives NaN.
    pub fn ray_interval_world(self, center: Vec3, size: f32, o: Vec3, d: Vec3) -> (f32, f32) {
        let n = self.normal();
        let (centre, half) = self.slab();
        let w = center - o;
        let nf = n.map(|c| c as f32);
        let p = [nf[0] * w.x, nf[1] * w.y, nf[2] * w.z];
        let num = ((p[0] + p[1]) + p[2]) + centre * size;
        let hw = half * size
            + SLAB_ROUND_OFF
                * (((p[0].abs() + p[1].abs()) + p[2].abs()) + SLAB_ROUND_OFF_SIZES * size);
        let den = dot32(n, d);
        if num.is_finite() && hw.is_finite() && den.is_finite() {
            return slab_interval_f32(num, hw, den);
        }
        let c64 = center.to_array().map(f64::from);
        let o64 = o.to_array().map(f64::from);
        let w = [0, 1, 2].map(|i| c64[i] - o64[i]);
        let size64 = f64::from(size);
        slab_interval_f64(
            dot64(n, w) + f64::from(centre) * size64,
            f64::from(half) * size64,
            dot64(n, d.to_array().map(f64::from)),
        )
    }
}

/// Field of `bits` bits at `shift`, sign-extended by integer shifts.
fn sign_extend(word: u32, shift: u32, bits: u32) -> i32 {
    ((word << (32 - shift - bits)) as i32) >> (32 - bits)
}

/// `n·v` in f32, left to right, as documented for the slab test.
fn dot32(n: [i32; 3], v: Vec3) -> f32 {
    let n = n.map(|c| c as f32);
    (n[0] * v.x + n[1] * v.y) + n[2] * v.z
}

fn dot64(n: [i32; 3], v: [f64; 3]) -> f64 {
    let n = n.map(f64::from);
    (n[0] * v[0] + n[1] * v[1]) + n[2] * v[2]
}

/// Solutions of `t·den = num ± hw`, ordered; see [`Contour::ray_interval_world`].
fn slab_interval_f32(num: f32, hw: f32, den: f32) -> (f32, f32) {
    if den == 0.0 {
        return if num.abs() <= hw {
            (f32::NEG_INFINITY, f32::INFINITY)
        } else {
            (f32::INFINITY, f32::NEG_INFINITY)
        };
    }
    let a = (num - hw) / den;
    let b = (num + hw) / den;
    if den > 0.0 {
        (a, b)
    } else {
        (b, a)
    }
}

/// [`slab_interval_f32`] in f64 with finite arguments; the quotients stay finite in f64 and the
/// final rounding to f32 keeps their order.
fn slab_interval_f64(num: f64, hw: f64, den: f64) -> (f32, f32) {
    if den == 0.0 {
        return if num.abs() <= hw {
            (f32::NEG_INFINITY, f32::INFINITY)
        } else {
            (f32::INFINITY, f32::NEG_INFINITY)
        };
    }
    let a = ((num - hw) / den) as f32;
    let b = ((num + hw) / den) as f32;
    if den > 0.0 {
        (a, b)
    } else {
        (b, a)
    }
}
