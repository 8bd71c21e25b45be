//! The one random generator of the tests: the unit tests use it as `crate::test_rng::Rng`, the
//! integration tests through `tests/common` (which includes this file).
#![allow(dead_code)]

use glam::Vec3;

/// xorshift64*: deterministic, no dependency.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    pub fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    /// Uniform in 0..n (0 for n = 0).
    pub fn index(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }
    pub fn direction(&mut self) -> Vec3 {
        loop {
            let v = Vec3::new(
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            );
            let l = v.length();
            if l > 0.05 && l <= 1.0 {
                return v / l;
            }
        }
    }
    /// Uniform direction within `half_angle` (radians) of the unit vector `axis`.
    pub fn in_cone(&mut self, axis: Vec3, half_angle: f32) -> Vec3 {
        let (t1, t2) = axis.any_orthonormal_pair();
        let cos_t = 1.0 - self.unit() * (1.0 - half_angle.cos());
        let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
        let phi = self.unit() * std::f32::consts::TAU;
        (axis * cos_t + (t1 * phi.cos() + t2 * phi.sin()) * sin_t).normalize()
    }
    /// Three random bytes (an sRGB colour).
    pub fn color(&mut self) -> [u8; 3] {
        let x = self.next();
        [(x >> 40) as u8, (x >> 48) as u8, (x >> 56) as u8]
    }
    pub fn point_in(&mut self, lo: f32, hi: f32) -> Vec3 {
        Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
    }
    pub fn signed_zero(&mut self) -> f32 {
        if self.chance(0.5) {
            0.0
        } else {
            -0.0
        }
    }
}
