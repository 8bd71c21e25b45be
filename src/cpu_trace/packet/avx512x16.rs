//! The streaming kernel in 16 lanes of one 512-bit register (AVX-512 F/VL/BW/DQ): the same
//! code as the 8-lane backends with twice the rays per instruction. Lane masks stay in the sign
//! bit of each lane, as everywhere; comparisons and blends go through mask registers.

#[cfg(target_arch = "x86")]
use std::arch::x86::*;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::*;

/// Rays per packet here (shadows the 8 of the other backends).
const LANES: usize = 16;

#[derive(Clone, Copy)]
struct F(__m512);

#[derive(Clone, Copy)]
struct U(__m512i);

impl F {
    x86_fns! {
        "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1";
        fn splat(v: f32) -> F {
            F(_mm512_set1_ps(v))
        }
        fn from_array(a: [f32; LANES]) -> F {
            let lo: [f32; 8] = a[..8].try_into().unwrap_or([0.0; 8]);
            let hi: [f32; 8] = a[8..].try_into().unwrap_or([0.0; 8]);
            let (lo, hi): (__m256, __m256) = (bytemuck::cast(lo), bytemuck::cast(hi));
            F(_mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi))
        }
        fn to_array(self) -> [f32; LANES] {
            let lo: [f32; 8] = bytemuck::cast(_mm512_extractf32x8_ps::<0>(self.0));
            let hi: [f32; 8] = bytemuck::cast(_mm512_extractf32x8_ps::<1>(self.0));
            std::array::from_fn(|i| if i < 8 { lo[i] } else { hi[i - 8] })
        }
        fn add(self, b: F) -> F {
            F(_mm512_add_ps(self.0, b.0))
        }
        fn sub(self, b: F) -> F {
            F(_mm512_sub_ps(self.0, b.0))
        }
        fn mul(self, b: F) -> F {
            F(_mm512_mul_ps(self.0, b.0))
        }
        fn div(self, b: F) -> F {
            F(_mm512_div_ps(self.0, b.0))
        }
        /// `a < b ? a : b` (`vminps` returns its second operand for equal or NaN inputs).
        fn min(self, b: F) -> F {
            F(_mm512_min_ps(self.0, b.0))
        }
        /// `a > b ? a : b`.
        fn max(self, b: F) -> F {
            F(_mm512_max_ps(self.0, b.0))
        }
        fn lt(self, b: F) -> U {
            U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_LT_OQ>(self.0, b.0)))
        }
        fn le(self, b: F) -> U {
            U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_LE_OQ>(self.0, b.0)))
        }
        fn gt(self, b: F) -> U {
            U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_GT_OQ>(self.0, b.0)))
        }
        fn ge(self, b: F) -> U {
            U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_GE_OQ>(self.0, b.0)))
        }
        fn eq(self, b: F) -> U {
            U(_mm512_movm_epi32(_mm512_cmp_ps_mask::<_CMP_EQ_OQ>(self.0, b.0)))
        }
        fn bits(self) -> U {
            U(_mm512_castps_si512(self.0))
        }
        fn and_mask(self, m: U) -> F {
            F(_mm512_and_ps(self.0, _mm512_castsi512_ps(m.0)))
        }
        fn select(m: U, a: F, b: F) -> F {
            F(_mm512_mask_blend_ps(_mm512_movepi32_mask(m.0), b.0, a.0))
        }
    }
}

impl U {
    x86_fns! {
        "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1";
        fn splat(v: u32) -> U {
            U(_mm512_set1_epi32(v as i32))
        }
        fn from_array(a: [u32; LANES]) -> U {
            let lo: [u32; 8] = a[..8].try_into().unwrap_or([0; 8]);
            let hi: [u32; 8] = a[8..].try_into().unwrap_or([0; 8]);
            let (lo, hi): (__m256i, __m256i) = (bytemuck::cast(lo), bytemuck::cast(hi));
            U(_mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo), hi))
        }
        fn to_array(self) -> [u32; LANES] {
            let lo: [u32; 8] = bytemuck::cast(_mm512_extracti64x4_epi64::<0>(self.0));
            let hi: [u32; 8] = bytemuck::cast(_mm512_extracti64x4_epi64::<1>(self.0));
            std::array::from_fn(|i| if i < 8 { lo[i] } else { hi[i - 8] })
        }
        fn as_f32(self) -> F {
            F(_mm512_castsi512_ps(self.0))
        }
        fn i32_to_f32(self) -> F {
            F(_mm512_cvtepi32_ps(self.0))
        }
        fn add(self, b: U) -> U {
            U(_mm512_add_epi32(self.0, b.0))
        }
        fn sub(self, b: U) -> U {
            U(_mm512_sub_epi32(self.0, b.0))
        }
        fn and(self, b: U) -> U {
            U(_mm512_and_si512(self.0, b.0))
        }
        fn or(self, b: U) -> U {
            U(_mm512_or_si512(self.0, b.0))
        }
        fn xor(self, b: U) -> U {
            U(_mm512_xor_si512(self.0, b.0))
        }
        fn and_not(self, b: U) -> U {
            U(_mm512_andnot_si512(b.0, self.0))
        }
        fn shl<const S: i32>(self) -> U {
            U(_mm512_sll_epi32(self.0, _mm_cvtsi32_si128(S)))
        }
        fn shr<const S: i32>(self) -> U {
            U(_mm512_srl_epi32(self.0, _mm_cvtsi32_si128(S)))
        }
        fn sra<const S: i32>(self) -> U {
            U(_mm512_sra_epi32(self.0, _mm_cvtsi32_si128(S)))
        }
        /// `vpsllvd`: 0 for counts of 32 or more, as the portable backend.
        fn shl_var(self, s: U) -> U {
            U(_mm512_sllv_epi32(self.0, s.0))
        }
        fn shr_var(self, s: U) -> U {
            U(_mm512_srlv_epi32(self.0, s.0))
        }
        fn eq(self, b: U) -> U {
            U(_mm512_movm_epi32(_mm512_cmpeq_epi32_mask(self.0, b.0)))
        }
        fn min_u(self, b: U) -> U {
            U(_mm512_min_epu32(self.0, b.0))
        }
        fn select(m: U, a: U, b: U) -> U {
            U(_mm512_mask_blend_epi32(_mm512_movepi32_mask(m.0), b.0, a.0))
        }
        fn bitmask(self) -> u32 {
            u32::from(_mm512_movepi32_mask(self.0))
        }
        /// Two nibble lookups (bits 0..3 and 4..6); the other bytes are zero and look up 0.
        fn popcount7(self) -> U {
            let lut = _mm512_broadcast_i32x4(_mm_setr_epi8(
                0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
            ));
            let lo = _mm512_and_si512(self.0, _mm512_set1_epi32(0x0f));
            let hi = _mm512_and_si512(
                _mm512_srl_epi32(self.0, _mm_cvtsi32_si128(4)),
                _mm512_set1_epi32(0x07),
            );
            U(_mm512_add_epi32(
                _mm512_shuffle_epi8(lut, lo),
                _mm512_shuffle_epi8(lut, hi),
            ))
        }
        /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
        fn gather(words: &[u32], idx: U, mask: U) -> U {
            let Some(last) = words.len().checked_sub(1) else {
                return U::splat(0);
            };
            if last > i32::MAX as usize {
                // Offsets would not fit the gather's signed 32-bit indices.
                return U::from_array(load_lanes(words, idx.to_array(), mask.to_array()));
            }
            let in_range = idx.min_u(U::splat(last as u32)).eq(idx);
            let k = mask.and(in_range).bitmask() as __mmask16;
            // SAFETY: AVX-512 F is enabled (see the x86 backends' comment). Only lanes
            // whose bit of `k` is set are read, and each of those has
            // `idx <= words.len() - 1 <= i32::MAX`, so the sign-extended offset `4·idx`
            // addresses an element of `words`.
            U(unsafe {
                _mm512_mask_i32gather_epi32::<4>(
                    _mm512_setzero_si512(),
                    k,
                    idx.0,
                    words.as_ptr() as *const i32,
                )
            })
        }
    }
}

packet_kernel!(
    stream,
    X86_IN_FLIGHT,
    #[target_feature(enable = "avx2,avx512f,avx512vl,avx512bw,avx512dq,popcnt,bmi1")]
);
