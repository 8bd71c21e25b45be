//! The sRGB transfer function, one definition for textures, voxel colours and images.

/// Linear 0..1 to an sRGB byte (clamped, rounded to nearest).
pub fn encode(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Where [`encode`] steps: entry `b - 1` is the least f32 whose byte is at least `b`
/// (`b` = 1..=255), so that a value's byte is the number of entries at or below it (NaN: 0),
/// [`encode`]'s bit for bit; how a shader that has only these 255 numbers makes the same
/// bytes as the host (the viewer's window), without the host's `powf`.
pub fn encode_steps() -> &'static [f32; 255] {
    static STEPS: std::sync::OnceLock<[f32; 255]> = std::sync::OnceLock::new();
    STEPS.get_or_init(|| {
        std::array::from_fn(|i| {
            let b = i as u8 + 1;
            // encode is non-decreasing in c: bisect the bits of [0, 1] (positive floats are
            // ordered as their bits).
            let (mut lo, mut hi) = (0u32, 1f32.to_bits());
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if encode(f32::from_bits(mid)) >= b {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            f32::from_bits(lo)
        })
    })
}

/// [`encode`] through [`encode_steps`], as the viewer's shader computes it.
pub fn encode_by_steps(c: f32) -> u8 {
    encode_steps().partition_point(|&t| t <= c) as u8
}

/// An sRGB byte to linear 0..1.
pub fn decode(c: u8) -> f32 {
    decode_f32(c as f32 / 255.0)
}

/// An sRGB-encoded value 0..1 to linear 0..1.
pub fn decode_f32(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Every sRGB byte's linear value, evaluated in f64 and rounded once to f32 (the texture
/// sampler's table: its bilinear filtering mixes these).
pub fn decode_table() -> &'static [f32; 256] {
    static TABLE: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0.0; 256];
        for (i, v) in t.iter_mut().enumerate() {
            let c = i as f64 / 255.0;
            *v = if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            } as f32;
        }
        t
    })
}

/// Linear 0..1 to the sRGB byte whose [`decode_table`] value is nearest (ties to the lower
/// byte; NaN and values below the first midpoint give 0).
pub fn encode_nearest(v: f32) -> u8 {
    static MID: std::sync::OnceLock<[f32; 255]> = std::sync::OnceLock::new();
    let mid = MID.get_or_init(|| {
        let t = decode_table();
        std::array::from_fn(|i| 0.5 * (t[i] + t[i + 1]))
    });
    mid.partition_point(|&m| m < v) as u8
}

#[cfg(test)]
mod tests {
    /// The steps are where encode steps: each one's byte is its own, the float below it has the
    /// byte below, and values between them (a sample of every 97th float in [0, 1], and the
    /// ends, NaN and values outside) encode as the steps say.
    #[test]
    fn encode_steps_are_encodes_steps() {
        let steps = super::encode_steps();
        for (i, &t) in steps.iter().enumerate() {
            let b = i as u8 + 1;
            assert_eq!(super::encode(t), b, "step {b}");
            assert_eq!(
                super::encode(f32::from_bits(t.to_bits() - 1)),
                b - 1,
                "below step {b}"
            );
        }
        for bits in (0..=1f32.to_bits()).step_by(97) {
            let c = f32::from_bits(bits);
            assert_eq!(super::encode_by_steps(c), super::encode(c), "{c}");
        }
        for c in [
            f32::NAN,
            -1.0,
            -0.0,
            0.0,
            1.0,
            1.5,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ] {
            assert_eq!(super::encode_by_steps(c), super::encode(c), "{c}");
        }
    }

    /// The table the texture sampler decodes with (moved here from `mesh/texture.rs`, the same
    /// expression): each entry is the f64 transfer function rounded once to f32, bit for bit,
    /// and every byte encodes back to itself.
    #[test]
    fn decode_table_is_the_f64_function_rounded_once() {
        let t = super::decode_table();
        for b in 0..=255u8 {
            let c = f64::from(b) / 255.0;
            let linear = if c <= 0.04045 {
                c / 12.92
            } else {
                ((c + 0.055) / 1.055).powf(2.4)
            };
            assert_eq!(
                t[b as usize].to_bits(),
                (linear as f32).to_bits(),
                "byte {b}"
            );
            assert_eq!(super::encode_nearest(t[b as usize]), b);
        }
        assert_eq!((t[0], t[255]), (0.0, 1.0));
        assert_eq!(super::encode_nearest(f32::NAN), 0);
        assert_eq!(super::encode_nearest(2.0), 255);
    }
    #[test]
    fn round_trip_every_byte() {
        for b in 0..=255u8 {
            assert_eq!(super::encode(super::decode(b)), b);
        }
    }
}
