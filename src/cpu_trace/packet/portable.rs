//! Portable backend: lanes as arrays, each operation one loop over the 8 lanes (vectorised by
//! the compiler for the baseline target: SSE2 on x86-64).

use super::*;

#[derive(Clone, Copy)]
#[repr(C, align(32))]
struct F([f32; LANES]);

#[derive(Clone, Copy)]
#[repr(C, align(32))]
struct U([u32; LANES]);

macro_rules! lanes {
    ($ty:ident, $z:expr, |$i:ident| $e:expr) => {{
        let mut r = [$z; LANES];
        for $i in 0..LANES {
            r[$i] = $e;
        }
        $ty(r)
    }};
}

impl F {
    #[inline(always)]
    fn splat(v: f32) -> F {
        F([v; LANES])
    }
    #[inline(always)]
    fn from_array(a: [f32; LANES]) -> F {
        F(a)
    }
    #[inline(always)]
    fn to_array(self) -> [f32; LANES] {
        self.0
    }
    #[inline(always)]
    fn add(self, b: F) -> F {
        lanes!(F, 0.0, |i| self.0[i] + b.0[i])
    }
    #[inline(always)]
    fn sub(self, b: F) -> F {
        lanes!(F, 0.0, |i| self.0[i] - b.0[i])
    }
    #[inline(always)]
    fn mul(self, b: F) -> F {
        lanes!(F, 0.0, |i| self.0[i] * b.0[i])
    }
    #[inline(always)]
    fn div(self, b: F) -> F {
        lanes!(F, 0.0, |i| self.0[i] / b.0[i])
    }
    /// `a < b ? a : b` (`minps`); `f32::min` but for NaN and the sign of a zero result.
    #[inline(always)]
    fn min(self, b: F) -> F {
        lanes!(F, 0.0, |i| if self.0[i] < b.0[i] {
            self.0[i]
        } else {
            b.0[i]
        })
    }
    /// `a > b ? a : b` (`maxps`); `f32::max` but for NaN and the sign of a zero result.
    #[inline(always)]
    fn max(self, b: F) -> F {
        lanes!(F, 0.0, |i| if self.0[i] > b.0[i] {
            self.0[i]
        } else {
            b.0[i]
        })
    }
    #[inline(always)]
    fn lt(self, b: F) -> U {
        lanes!(U, 0, |i| if self.0[i] < b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn le(self, b: F) -> U {
        lanes!(U, 0, |i| if self.0[i] <= b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn gt(self, b: F) -> U {
        lanes!(U, 0, |i| if self.0[i] > b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn ge(self, b: F) -> U {
        lanes!(U, 0, |i| if self.0[i] >= b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn eq(self, b: F) -> U {
        lanes!(U, 0, |i| if self.0[i] == b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn bits(self) -> U {
        lanes!(U, 0, |i| self.0[i].to_bits())
    }
    /// `self` where `m` is all ones, `+0.0` where it is zero.
    #[inline(always)]
    fn and_mask(self, m: U) -> F {
        lanes!(F, 0.0, |i| f32::from_bits(self.0[i].to_bits() & m.0[i]))
    }
    /// `a` where the sign bit of `m` is set, else `b`.
    #[inline(always)]
    fn select(m: U, a: F, b: F) -> F {
        lanes!(F, 0.0, |i| if (m.0[i] as i32) < 0 {
            a.0[i]
        } else {
            b.0[i]
        })
    }
}

impl U {
    #[inline(always)]
    fn splat(v: u32) -> U {
        U([v; LANES])
    }
    #[inline(always)]
    fn to_array(self) -> [u32; LANES] {
        self.0
    }
    #[inline(always)]
    fn as_f32(self) -> F {
        lanes!(F, 0.0, |i| f32::from_bits(self.0[i]))
    }
    /// The lanes as i32, converted to f32 (round to nearest).
    #[inline(always)]
    fn i32_to_f32(self) -> F {
        lanes!(F, 0.0, |i| self.0[i] as i32 as f32)
    }
    #[inline(always)]
    fn add(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i].wrapping_add(b.0[i]))
    }
    #[inline(always)]
    fn sub(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i].wrapping_sub(b.0[i]))
    }
    #[inline(always)]
    fn and(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i] & b.0[i])
    }
    #[inline(always)]
    fn or(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i] | b.0[i])
    }
    #[inline(always)]
    fn xor(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i] ^ b.0[i])
    }
    /// `self & !b`.
    #[inline(always)]
    fn and_not(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i] & !b.0[i])
    }
    #[inline(always)]
    fn shl<const S: i32>(self) -> U {
        lanes!(U, 0, |i| self.0[i] << S)
    }
    #[inline(always)]
    fn shr<const S: i32>(self) -> U {
        lanes!(U, 0, |i| self.0[i] >> S)
    }
    /// Arithmetic (sign-extending) shift right.
    #[inline(always)]
    fn sra<const S: i32>(self) -> U {
        lanes!(U, 0, |i| ((self.0[i] as i32) >> S) as u32)
    }
    /// Per-lane shift; 0 for counts of 32 or more.
    #[inline(always)]
    fn shl_var(self, s: U) -> U {
        lanes!(U, 0, |i| if s.0[i] < 32 { self.0[i] << s.0[i] } else { 0 })
    }
    /// Per-lane logical shift; 0 for counts of 32 or more.
    #[inline(always)]
    fn shr_var(self, s: U) -> U {
        lanes!(U, 0, |i| if s.0[i] < 32 { self.0[i] >> s.0[i] } else { 0 })
    }
    #[inline(always)]
    fn eq(self, b: U) -> U {
        lanes!(U, 0, |i| if self.0[i] == b.0[i] { !0 } else { 0 })
    }
    #[inline(always)]
    fn min_u(self, b: U) -> U {
        lanes!(U, 0, |i| self.0[i].min(b.0[i]))
    }
    /// `a` where the sign bit of `m` is set, else `b`.
    #[inline(always)]
    fn select(m: U, a: U, b: U) -> U {
        lanes!(U, 0, |i| if (m.0[i] as i32) < 0 { a.0[i] } else { b.0[i] })
    }
    /// Bit `i` set where lane `i` has its sign bit set.
    #[inline(always)]
    fn bitmask(self) -> u32 {
        let mut r = 0;
        for i in 0..LANES {
            r |= (self.0[i] >> 31) << i;
        }
        r
    }
    /// Population count of the low 7 bits.
    #[inline(always)]
    fn popcount7(self) -> U {
        lanes!(U, 0, |i| {
            let x = self.0[i] & 0x7f;
            let x = x - ((x >> 1) & 0x55);
            let x = (x & 0x33) + ((x >> 2) & 0x33);
            (x + (x >> 4)) & 0x0f
        })
    }
    /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
    #[inline(always)]
    fn gather(words: &[u32], idx: U, mask: U) -> U {
        U(load_lanes(words, idx.0, mask.0))
    }
}

// Without vector registers to spare, interleaving packets only adds spills.
packet_kernel!(both, 1);
