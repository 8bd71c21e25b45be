//! The 64-bit child descriptor (two little-endian dwords).
//!
//! Word 0: bits 31..17 child pointer (15 bits), bit 16 far, bits 15..8 valid mask, bits 7..0
//! non-leaf mask. Word 1: bits 31..8 contour pointer (24 bits, dwords, relative to the
//! descriptor), bits 7..0 contour mask. Mask bit c belongs to child c; child index bit 0 = +x,
//! bit 1 = +y, bit 2 = +z.
//!
//! This module is the one definition of those bits: the builder, the validator, the ray casters
//! (scalar and packet kernels) and the streaming code read and write descriptor words through
//! the constants and `#[inline]` functions below, and build.rs generates the Vulkan shader's
//! constants and accessor functions from them (`crate::interface::wgsl`). It uses nothing but
//! `core`, so that build.rs can include it.

/// Dwords per child descriptor (and per far-pointer slot): child pointers count qwords.
pub const DESCRIPTOR_DWORDS: u32 = 2;

/// Word 0: the lowest bit of the child pointer.
pub const CHILD_PTR_SHIFT: u32 = 17;
/// Word 0: the far bit (the child pointer indexes a far-pointer slot).
pub const FAR_SHIFT: u32 = 16;
/// Word 0: [`FAR_SHIFT`] as a mask.
pub const FAR_BIT: u32 = 1 << FAR_SHIFT;
/// Word 0: the lowest bit of the valid mask (the non-leaf mask is bits 7..0).
pub const VALID_SHIFT: u32 = 8;
/// Word 1: the lowest bit of the contour pointer (the contour mask is bits 7..0).
pub const CONTOUR_PTR_SHIFT: u32 = 8;
/// Shifting a descriptor word left by `7 - c` (`c` a child index) moves child `c`'s valid bit
/// (word 0) to this bit ...
pub const SHIFTED_VALID_BIT: u32 = 1 << (VALID_SHIFT + 7);
/// ... and its non-leaf bit (word 0) or contour bit (word 1) to this one; the bits below it are
/// then the mask bits of the children before `c` (their count is `c`'s rank).
pub const SHIFTED_MASK_BIT: u32 = 1 << 7;
/// Largest near child pointer (15 bits, in qwords).
pub const MAX_NEAR_PTR: u32 = u32::MAX >> CHILD_PTR_SHIFT;
/// Largest contour pointer (24 bits, in dwords).
pub const MAX_CONTOUR_PTR: u32 = u32::MAX >> CONTOUR_PTR_SHIFT;

/// The child pointer of descriptor word 0 (qwords, or the far slot's distance when far).
#[inline(always)]
pub const fn child_ptr(w0: u32) -> u32 {
    w0 >> CHILD_PTR_SHIFT
}
/// Whether word 0's child pointer leads through a far-pointer slot.
#[inline(always)]
pub const fn is_far(w0: u32) -> bool {
    w0 & FAR_BIT != 0
}
/// The valid mask of descriptor word 0.
#[inline(always)]
pub const fn valid_mask(w0: u32) -> u8 {
    (w0 >> VALID_SHIFT) as u8
}
/// The non-leaf mask of descriptor word 0.
#[inline(always)]
pub const fn nonleaf_mask(w0: u32) -> u8 {
    w0 as u8
}
/// The contour pointer of descriptor word 1 (dwords, relative to the descriptor).
#[inline(always)]
pub const fn contour_ptr(w1: u32) -> u32 {
    w1 >> CONTOUR_PTR_SHIFT
}
/// The contour mask of descriptor word 1.
#[inline(always)]
pub const fn contour_mask(w1: u32) -> u8 {
    w1 as u8
}
/// The child pointer and far bit of word 0 (the masks' bits zero).
#[inline(always)]
pub const fn pointer_bits(child_ptr: u32, far: bool) -> u32 {
    child_ptr << CHILD_PTR_SHIFT | (far as u32) << FAR_SHIFT
}
/// Word 0 with its masks and no child pointer.
#[inline(always)]
pub const fn masks_word(valid: u8, nonleaf: u8) -> u32 {
    (valid as u32) << VALID_SHIFT | nonleaf as u32
}
/// Word 1 from its contour pointer and mask.
#[inline(always)]
pub const fn contour_word(contour_ptr: u32, contour_mask: u8) -> u32 {
    contour_ptr << CONTOUR_PTR_SHIFT | contour_mask as u32
}
/// Descriptor word 0 with `child_ptr` and `far` (child pointer bits replaced).
#[inline(always)]
pub const fn with_child_ptr(w0: u32, child_ptr: u32, far: bool) -> u32 {
    (w0 & (FAR_BIT - 1)) | pointer_bits(child_ptr, far)
}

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
        debug_assert!(child_ptr <= MAX_NEAR_PTR && contour_ptr <= MAX_CONTOUR_PTR);
        let w0 = masks_word(valid, nonleaf) | pointer_bits(child_ptr, far);
        let w1 = contour_word(contour_ptr, contour_mask);
        ChildDescriptor([w0, w1])
    }
    pub fn child_ptr(self) -> u32 {
        child_ptr(self.0[0])
    }
    pub fn far(self) -> bool {
        is_far(self.0[0])
    }
    pub fn valid_mask(self) -> u8 {
        valid_mask(self.0[0])
    }
    pub fn nonleaf_mask(self) -> u8 {
        nonleaf_mask(self.0[0])
    }
    pub fn contour_ptr(self) -> u32 {
        contour_ptr(self.0[1])
    }
    pub fn contour_mask(self) -> u8 {
        contour_mask(self.0[1])
    }
    /// Index of child `c` among the set bits of `mask` (popcount of the bits below c).
    #[inline(always)]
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
        assert_eq!(
            (MAX_NEAR_PTR, MAX_CONTOUR_PTR),
            ((1 << 15) - 1, (1 << 24) - 1)
        );
    }

    #[test]
    fn shifted_bits_are_the_childs_and_the_rank_below() {
        let d = ChildDescriptor::new(5, false, 0b1011_0110, 0b0010_0100, 9, 0b1000_0100);
        for c in 0..8u32 {
            let w0 = d.0[0] << (7 - c);
            let w1 = d.0[1] << (7 - c);
            assert_eq!(w0 & SHIFTED_VALID_BIT != 0, d.valid_mask() >> c & 1 != 0);
            assert_eq!(w0 & SHIFTED_MASK_BIT != 0, d.nonleaf_mask() >> c & 1 != 0);
            assert_eq!(w1 & SHIFTED_MASK_BIT != 0, d.contour_mask() >> c & 1 != 0);
            let below = SHIFTED_MASK_BIT - 1;
            assert_eq!(
                (w0 & below).count_ones(),
                ChildDescriptor::rank(d.nonleaf_mask(), c)
            );
            assert_eq!(
                (w1 & below).count_ones(),
                ChildDescriptor::rank(d.contour_mask(), c)
            );
        }
        assert_eq!(
            with_child_ptr(d.0[0], 0x7fff, true) & !(FAR_BIT - 1),
            0xffff_0000
        );
    }

    #[test]
    fn rank_counts_bits_below() {
        assert_eq!(ChildDescriptor::rank(0b1011_0110, 0), 0);
        assert_eq!(ChildDescriptor::rank(0b1011_0110, 5), 3);
        assert_eq!(ChildDescriptor::rank(0xff, 7), 7);
    }
}
