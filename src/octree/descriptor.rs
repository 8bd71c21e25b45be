//! The 64-bit child descriptor (two little-endian dwords).
//!
//! Word 0: bits 31..17 child pointer (15 bits), bit 16 far, bits 15..8 valid mask, bits 7..0
//! non-leaf mask. Word 1: bits 31..8 contour pointer (24 bits, dwords, relative to the
//! descriptor), bits 7..0 contour mask. Mask bit c belongs to child c; child index bit 0 = +x,
//! bit 1 = +y, bit 2 = +z.

/// One child descriptor, as two dwords.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ChildDescriptor(pub [u32; 2]);

impl ChildDescriptor {
    /// Pack the fields; `child_ptr` must fit 15 bits and `contour_ptr` 24 bits.
    pub fn new(
        child_ptr: u32,
        far: bool,
        valid: u8,
        nonleaf: u8,
        contour_ptr: u32,
        contour_mask: u8,
    ) -> Self {
        debug_assert!(child_ptr <= super::MAX_NEAR_PTR && contour_ptr <= super::MAX_CONTOUR_PTR);
        let w0 = (child_ptr << 17) | ((far as u32) << 16) | ((valid as u32) << 8) | nonleaf as u32;
        let w1 = (contour_ptr << 8) | contour_mask as u32;
        ChildDescriptor([w0, w1])
    }
    pub fn child_ptr(self) -> u32 {
        self.0[0] >> 17
    }
    pub fn far(self) -> bool {
        self.0[0] & (1 << 16) != 0
    }
    pub fn valid_mask(self) -> u8 {
        (self.0[0] >> 8) as u8
    }
    pub fn nonleaf_mask(self) -> u8 {
        self.0[0] as u8
    }
    pub fn contour_ptr(self) -> u32 {
        self.0[1] >> 8
    }
    pub fn contour_mask(self) -> u8 {
        self.0[1] as u8
    }
    /// Index of child `c` among the set bits of `mask` (popcount of the bits below c).
    pub fn rank(mask: u8, c: u32) -> u32 {
        (mask as u32 & ((1u32 << c) - 1)).count_ones()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_round_trip_and_bit_positions() {
        let d = ChildDescriptor::new(0x7fff, true, 0xa5, 0x21, 0xabcdef, 0x81);
        assert_eq!(d.0[0], 0xffff_a521);
        assert_eq!(d.0[1], 0xabcd_ef81);
        assert_eq!(
            (d.child_ptr(), d.far(), d.valid_mask(), d.nonleaf_mask()),
            (0x7fff, true, 0xa5, 0x21)
        );
        assert_eq!((d.contour_ptr(), d.contour_mask()), (0xabcdef, 0x81));
        let n = ChildDescriptor::new(3, false, 0x01, 0x00, 0, 0);
        assert_eq!(n.0, [(3 << 17) | (1 << 8), 0]);
    }

    #[test]
    fn rank_counts_bits_below() {
        assert_eq!(ChildDescriptor::rank(0b1011_0110, 0), 0);
        assert_eq!(ChildDescriptor::rank(0b1011_0110, 5), 3);
        assert_eq!(ChildDescriptor::rank(0xff, 7), 7);
    }
}
