//! x86 backends: one 256-bit register per lane vector, the same code compiled for AVX2 and for
//! AVX-512 (VL: 32 vector registers, mask registers). Every function of a backend is compiled
//! with the features its `*_available` detects and is only reachable through its `kernel` and
//! `stream`, which the dispatch calls after that detection; value intrinsics are safe in such
//! functions, so `unsafe` is only needed for the gathers (raw pointers). No FMA: products and
//! sums must round separately, as in the scalar kernel.

/// Functions with the backend's target features.
macro_rules! x86_fns {
    ($feat:literal; $(
        $(#[$m:meta])*
        fn $name:ident $(<const $c:ident: $ct:ty>)? ($($args:tt)*) -> $ret:ty $body:block
    )*) => {
        $(
            $(#[$m])*
            #[target_feature(enable = $feat)]
            #[inline]
            fn $name $(<const $c: $ct>)? ($($args)*) -> $ret $body
        )*
    };
}

macro_rules! x86_backend {
    ($feat:literal, $($kind:tt)*) => {
    #[cfg(target_arch = "x86")]
    use std::arch::x86::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    use super::*;

    #[derive(Clone, Copy)]
    struct F(__m256);

    #[derive(Clone, Copy)]
    struct U(__m256i);

    impl F {
        x86_fns! {
            $feat;
            fn splat(v: f32) -> F {
                F(_mm256_set1_ps(v))
            }
            fn from_array(a: [f32; LANES]) -> F {
                F(bytemuck::cast(a))
            }
            fn to_array(self) -> [f32; LANES] {
                bytemuck::cast(self.0)
            }
            fn add(self, b: F) -> F {
                F(_mm256_add_ps(self.0, b.0))
            }
            fn sub(self, b: F) -> F {
                F(_mm256_sub_ps(self.0, b.0))
            }
            fn mul(self, b: F) -> F {
                F(_mm256_mul_ps(self.0, b.0))
            }
            fn div(self, b: F) -> F {
                F(_mm256_div_ps(self.0, b.0))
            }
            /// `a < b ? a : b`, as the portable backend.
            fn min(self, b: F) -> F {
                F(_mm256_min_ps(self.0, b.0))
            }
            /// `a > b ? a : b`, as the portable backend.
            fn max(self, b: F) -> F {
                F(_mm256_max_ps(self.0, b.0))
            }
            fn lt(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_LT_OQ>(self.0, b.0)))
            }
            fn le(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_LE_OQ>(self.0, b.0)))
            }
            fn gt(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(self.0, b.0)))
            }
            fn ge(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_GE_OQ>(self.0, b.0)))
            }
            fn eq(self, b: F) -> U {
                U(_mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(self.0, b.0)))
            }
            fn bits(self) -> U {
                U(_mm256_castps_si256(self.0))
            }
            fn and_mask(self, m: U) -> F {
                F(_mm256_and_ps(self.0, _mm256_castsi256_ps(m.0)))
            }
            fn select(m: U, a: F, b: F) -> F {
                F(_mm256_blendv_ps(b.0, a.0, _mm256_castsi256_ps(m.0)))
            }
        }
    }

    impl U {
        x86_fns! {
            $feat;
            fn splat(v: u32) -> U {
                U(_mm256_set1_epi32(v as i32))
            }
            fn to_array(self) -> [u32; LANES] {
                bytemuck::cast(self.0)
            }
            fn as_f32(self) -> F {
                F(_mm256_castsi256_ps(self.0))
            }
            fn i32_to_f32(self) -> F {
                F(_mm256_cvtepi32_ps(self.0))
            }
            fn add(self, b: U) -> U {
                U(_mm256_add_epi32(self.0, b.0))
            }
            fn sub(self, b: U) -> U {
                U(_mm256_sub_epi32(self.0, b.0))
            }
            fn and(self, b: U) -> U {
                U(_mm256_and_si256(self.0, b.0))
            }
            fn or(self, b: U) -> U {
                U(_mm256_or_si256(self.0, b.0))
            }
            fn xor(self, b: U) -> U {
                U(_mm256_xor_si256(self.0, b.0))
            }
            fn and_not(self, b: U) -> U {
                U(_mm256_andnot_si256(b.0, self.0))
            }
            fn shl<const S: i32>(self) -> U {
                U(_mm256_slli_epi32::<S>(self.0))
            }
            fn shr<const S: i32>(self) -> U {
                U(_mm256_srli_epi32::<S>(self.0))
            }
            fn sra<const S: i32>(self) -> U {
                U(_mm256_srai_epi32::<S>(self.0))
            }
            /// `vpsllvd`: 0 for counts of 32 or more, as the portable backend.
            fn shl_var(self, s: U) -> U {
                U(_mm256_sllv_epi32(self.0, s.0))
            }
            fn shr_var(self, s: U) -> U {
                U(_mm256_srlv_epi32(self.0, s.0))
            }
            fn eq(self, b: U) -> U {
                U(_mm256_cmpeq_epi32(self.0, b.0))
            }
            fn min_u(self, b: U) -> U {
                U(_mm256_min_epu32(self.0, b.0))
            }
            /// By the sign bit of each 32-bit lane (`blendvps`, not the bytewise `pblendvb`).
            fn select(m: U, a: U, b: U) -> U {
                U(_mm256_castps_si256(_mm256_blendv_ps(
                    _mm256_castsi256_ps(b.0),
                    _mm256_castsi256_ps(a.0),
                    _mm256_castsi256_ps(m.0),
                )))
            }
            fn bitmask(self) -> u32 {
                _mm256_movemask_ps(_mm256_castsi256_ps(self.0)) as u32
            }
            /// Two nibble lookups (bits 0..3 and 4..6); the other bytes are zero and look up 0.
            fn popcount7(self) -> U {
                let lut = _mm256_setr_epi8(
                    0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2,
                    2, 3, 2, 3, 3, 4,
                );
                let lo = _mm256_and_si256(self.0, _mm256_set1_epi32(0x0f));
                let hi = _mm256_and_si256(_mm256_srli_epi32::<4>(self.0), _mm256_set1_epi32(0x07));
                U(_mm256_add_epi32(
                    _mm256_shuffle_epi8(lut, lo),
                    _mm256_shuffle_epi8(lut, hi),
                ))
            }
            /// `words[idx]` where the sign bit of `mask` is set and `idx` is in range, else 0.
            fn gather(words: &[u32], idx: U, mask: U) -> U {
                let Some(last) = words.len().checked_sub(1) else {
                    return U::splat(0);
                };
                if last > i32::MAX as usize {
                    // Offsets would not fit the gather's signed 32-bit indices.
                    return U(bytemuck::cast(load_lanes(words, idx.to_array(), mask.to_array())));
                }
                let in_range = idx.min_u(U::splat(last as u32)).eq(idx);
                let mask = mask.and(in_range);
                // SAFETY: AVX2 is enabled (see the module comment). Only lanes whose mask
                // has the sign bit set are read, and each of those has
                // `idx <= words.len() - 1 <= i32::MAX`, so the sign-extended offset `4·idx`
                // addresses an element of `words`.
                U(unsafe {
                    _mm256_mask_i32gather_epi32::<4>(
                        _mm256_setzero_si256(),
                        words.as_ptr() as *const i32,
                        idx.0,
                        mask.0,
                    )
                })
            }
        }
    }

    packet_kernel!($($kind)*, #[target_feature(enable = $feat)]);
    };
}
