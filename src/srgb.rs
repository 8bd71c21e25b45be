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

#[cfg(test)]
mod tests {
    #[test]
    fn round_trip_every_byte() {
        for b in 0..=255u8 {
            assert_eq!(super::encode(super::decode(b)), b);
        }
    }
}
