use super::*;
use proptest::prelude::*;

use crate::test_rng::Rng;

/// Cube points and contour normals for the large sweeps below.
trait ContourRng {
    fn cube_coord(&mut self) -> f32;
    fn cube_point(&mut self) -> Vec3;
    fn normal(&mut self) -> [i32; 3];
}

impl ContourRng for Rng {
    /// A cube coordinate, often on a face, at the centre or on a fine dyadic grid, to hit ties.
    fn cube_coord(&mut self) -> f32 {
        match self.below(8) {
            0 => [-0.5, 0.5, 0.0][self.below(3) as usize],
            1 => (self.below(129) as f32 - 64.0) / 128.0,
            _ => self.range(-0.5, 0.5),
        }
    }

    fn cube_point(&mut self) -> Vec3 {
        Vec3::new(self.cube_coord(), self.cube_coord(), self.cube_coord())
    }

    fn normal(&mut self) -> [i32; 3] {
        loop {
            let d = Vec3::new(
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            );
            // Some axis-aligned and diagonal normals, as real meshes have many.
            let d = match self.below(6) {
                0 => Vec3::Z * d.z.signum(),
                1 => d.signum(),
                _ => d,
            };
            if let Some(n) = Contour::quantize_normal(d) {
                return n;
            }
        }
    }
}

fn dot_exact(n: [i32; 3], p: Vec3) -> f64 {
    n.iter()
        .zip(p.to_array())
        .map(|(&a, b)| f64::from(a) * f64::from(b))
        .sum()
}

fn extent(n: [i32; 3], points: &[Vec3]) -> (f64, f64) {
    points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &p| {
            let d = dot_exact(n, p);
            (lo.min(d), hi.max(d))
        })
}

fn coord() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -0.5f32..=0.5f32,
        1 => prop::sample::select(vec![-0.5f32, 0.5, 0.0, 0.25, -0.25, 0.125]),
        1 => (-64i32..=64).prop_map(|k| k as f32 / 128.0),
    ]
}

fn cube_point() -> impl Strategy<Value = Vec3> {
    (coord(), coord(), coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

fn quantized_normal() -> impl Strategy<Value = [i32; 3]> {
    (-1.0f32..=1.0, -1.0f32..=1.0, -1.0f32..=1.0).prop_filter_map("zero direction", |(x, y, z)| {
        Contour::quantize_normal(Vec3::new(x, y, z))
    })
}

fn any_contour() -> impl Strategy<Value = Contour> {
    (quantized_normal(), -64i32..=63, 0u32..=127)
        .prop_map(|(n, p, t)| Contour::from_fields(n, p, t).unwrap())
}

fn finite_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        any::<u32>()
            .prop_map(f32::from_bits)
            .prop_filter("finite", |v| v.is_finite()),
        prop::sample::select(vec![0.0f32, -0.0, 1e-45, -1e-45, 3e38, -3e38, 1.0]),
    ]
}

fn finite_vec3() -> impl Strategy<Value = Vec3> {
    (finite_f32(), finite_f32(), finite_f32()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

#[test]
fn bit_layout_hand_computed() {
    // T = 4 -> 4 << 25 = 0x0800_0000; P = 0; n = (0, 0, 31) -> 0x1F.
    let c = Contour::from_fields([0, 0, 31], 0, 4).unwrap();
    assert_eq!(c, Contour(0x0800_001F));
    assert_eq!(c.slab(), (0.0, 1.5));
    assert!(c.contains(Vec3::new(0.4, -0.4, 0.048), 0.0)); // 31 * 0.048 = 1.488
    assert!(!c.contains(Vec3::new(0.0, 0.0, 0.05), 0.0)); // 1.55
    assert!(!c.contains(Vec3::new(0.0, 0.0, -0.05), 0.0));

    // T = 100 -> 0xC800_0000; P = -3 -> 0b111_1101 << 18 = 0x01F4_0000;
    // nx = -31 -> 0b10_0001 << 12 = 0x2_1000; ny = 5 -> 0x140; nz = -1 -> 0x3F.
    let c = Contour::from_fields([-31, 5, -1], -3, 100).unwrap();
    assert_eq!(c, Contour(0xC9F6_117F));
    assert_eq!(c.slab(), (-2.25, 37.5));

    let c = Contour(0xFFFF_FFFF);
    assert_eq!(
        (c.normal(), c.position(), c.thickness()),
        ([-1, -1, -1], -1, 127)
    );
    let c = Contour(0);
    assert_eq!((c.normal(), c.position(), c.thickness()), ([0, 0, 0], 0, 0));

    // Each field's sign bit alone decodes to that field's minimum and touches nothing else.
    assert_eq!(Contour(1 << 24).position(), -64);
    assert_eq!(Contour(1 << 24).normal(), [0, 0, 0]);
    assert_eq!(Contour(1 << 17).normal(), [-32, 0, 0]);
    assert_eq!(Contour(1 << 11).normal(), [0, -32, 0]);
    assert_eq!(Contour(1 << 5).normal(), [0, 0, -32]);
    assert_eq!(Contour(1 << 5).position(), 0);
    assert_eq!(Contour(0x7F << 25).thickness(), 127);
    assert_eq!(Contour(0x3F << 18).position(), 63);
}

#[test]
fn from_fields_rejects_out_of_range() {
    assert!(Contour::from_fields([32, 0, 0], 0, 0).is_none());
    assert!(Contour::from_fields([0, -33, 0], 0, 0).is_none());
    assert!(Contour::from_fields([0, 0, 31], 64, 0).is_none());
    assert!(Contour::from_fields([0, 0, 31], -65, 0).is_none());
    assert!(Contour::from_fields([0, 0, 31], 0, 128).is_none());
    assert!(Contour::from_fields([-32, -32, -32], -64, 127).is_some());
}

#[test]
fn quantize_normal_cases() {
    let q = |x, y, z| Contour::quantize_normal(Vec3::new(x, y, z));
    assert_eq!(q(0.0, 0.0, 1.0), Some([0, 0, 31]));
    assert_eq!(q(0.0, -3.0, 0.0), Some([0, -31, 0]));
    // 15.5 and 7.75 round to 16 and 8, halves away from zero.
    assert_eq!(q(1.0, -0.5, 0.25), Some([31, -16, 8]));
    assert_eq!(q(-2.0, 1.0, 0.0), Some([-31, 16, 0]));
    assert_eq!(q(1.0, 1.0, -1.0), Some([31, 31, -31]));
    assert_eq!(q(1e-45, 0.0, 0.0), Some([31, 0, 0]));
    assert_eq!(q(3e38, -3e38, 1.0), Some([31, -31, 0]));
    assert_eq!(q(0.0, 0.0, 0.0), None);
    assert_eq!(q(-0.0, 0.0, -0.0), None);
    assert_eq!(q(f32::NAN, 1.0, 0.0), None);
    assert_eq!(q(f32::INFINITY, 1.0, 0.0), None);
}

#[test]
fn from_extent_cases() {
    let n = [0, 0, 31];
    assert_eq!(Contour::from_extent(n, 1.0, 0.0), None);
    assert_eq!(Contour::from_extent(n, f32::NAN, 0.0), None);
    assert_eq!(Contour::from_extent(n, 0.0, f32::INFINITY), None);
    assert_eq!(Contour::from_extent([40, 0, 0], 0.0, 0.0), None);
    assert_eq!(Contour::from_extent(n, -1e30, 1e30), None);
    assert_eq!(Contour::from_extent(n, 1e30, 1e30), None);
    // Width 95.06 fits T = 127 (half 47.625) only with the centre within 0.09 of the middle
    // 19.74; the nearest centres are 19.5 and 20.25.
    assert_eq!(Contour::from_extent(n, -27.792902, 67.26969), None);
    // A plane on the centre grid needs no thickness.
    assert_eq!(
        Contour::from_extent(n, 0.0, 0.0),
        Contour::from_fields(n, 0, 0)
    );
    assert_eq!(
        Contour::from_extent(n, 2.25, 2.25),
        Contour::from_fields(n, 3, 0)
    );
    // [1, 2]: middle 1.5 = 0.75 * 2, half 0.5 -> T = ceil(0.5 / 0.375) = 2.
    assert_eq!(
        Contour::from_extent(n, 1.0, 2.0),
        Contour::from_fields(n, 2, 2)
    );
    // The widest extent in the cube, for n = (31, 31, 31): [-46.5, 46.5] -> T = 124.
    assert_eq!(
        Contour::from_extent([31, 31, 31], -46.5, 46.5),
        Contour::from_fields([31, 31, 31], 0, 124)
    );
    // A thin extent at the cube corner uses the full position range: middle 46.4 -> P = 62.
    let c = Contour::from_extent([31, 31, 31], 46.3, 46.5).unwrap();
    assert_eq!((c.position(), c.thickness()), (62, 1));
    // Beyond the position range, P clamps and T grows: middle 60 -> P = 63 (centre 47.25).
    let c = Contour::from_extent(n, 60.0, 60.0).unwrap();
    assert_eq!((c.position(), c.thickness()), (63, 34));
}

#[test]
fn enclosing_cases() {
    let n = [0, 0, 31];
    assert_eq!(Contour::enclosing(n, &[]), None);
    assert_eq!(
        Contour::enclosing(n, &[Vec3::new(0.0, 0.0, f32::NAN)]),
        None
    );
    // A floor at z = 0.1: 31 * 0.1 = 3.1 -> P = 4 (centre 3), T = 1 (0.375 >= 0.1).
    let floor: Vec<Vec3> = [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)]
        .map(|(x, y)| Vec3::new(x, y, 0.1))
        .to_vec();
    let c = Contour::enclosing(n, &floor).unwrap();
    assert_eq!((c.normal(), c.position(), c.thickness()), (n, 4, 1));
    assert!(!c.contains(Vec3::new(0.0, 0.0, 0.0), 0.0));
}

#[test]
fn to_child_hand_computed() {
    // |31 z| <= 1.5 in the parent. Child 0 (centre z = -0.25, z = y/2 - 0.25):
    // |15.5 y - 7.75| <= 1.5  <=>  31 y in [12.5, 18.5].
    let c = Contour::from_fields([0, 0, 31], 0, 4).unwrap();
    assert_eq!(c.to_child(0), ([0, 0, 31], 12.5, 18.5));
    assert_eq!(c.to_child(4), ([0, 0, 31], -18.5, -12.5));
    assert_eq!(c.to_child(3), ([0, 0, 31], 12.5, 18.5));
    // n = (31, -10, 2), P = 5, T = 7, child 5 (s = +1, -1, +1):
    // centre = 1.5 * 5 - 0.5 * (31 + 10 + 2) = -14, half = 5.25.
    let c = Contour::from_fields([31, -10, 2], 5, 7).unwrap();
    assert_eq!(c.to_child(5), ([31, -10, 2], -19.25, -8.75));
}

#[test]
fn ray_interval_hand_computed() {
    // |31 x - 3| <= 0.75 along x: x in [2.25/31, 3.75/31].
    let c = Contour::from_fields([31, 0, 0], 4, 2).unwrap();
    let (a, b) = c.ray_interval(Vec3::ZERO, Vec3::X);
    assert_eq!((a, b), ((2.25f64 / 31.0) as f32, (3.75f64 / 31.0) as f32));
    let (a, b) = c.ray_interval(Vec3::new(1.0, 0.0, 0.0), Vec3::new(-2.0, 0.0, 0.0));
    assert_eq!((a, b), ((27.25f64 / 62.0) as f32, (28.75f64 / 62.0) as f32));
    // Parallel rays: inside gives everything, outside nothing.
    let inside = Vec3::new(0.1, 0.3, -0.2);
    assert_eq!(
        c.ray_interval(inside, Vec3::Y),
        (f32::NEG_INFINITY, f32::INFINITY)
    );
    assert_eq!(
        c.ray_interval(Vec3::new(0.3, 0.0, 0.0), Vec3::Z),
        (f32::INFINITY, f32::NEG_INFINITY)
    );
    assert_eq!(
        c.ray_interval(inside, Vec3::ZERO),
        (f32::NEG_INFINITY, f32::INFINITY)
    );
}

#[test]
fn ray_interval_world_hand_computed() {
    // n = (0, 0, 31), P = 4, T = 2; voxel centre (1.5, 1.5, 1.5), size 0.25; ray up the z axis.
    // num = 31 * 1.5 + 3 * 0.25 = 47.25, den = 31, hw = 0.75 * 0.25 = 0.1875 plus the round-off
    // allowance 2^-21 * (|31 * 1.5| + 96 * 0.25).
    let c = Contour::from_fields([0, 0, 31], 4, 2).unwrap();
    let centre = Vec3::splat(1.5);
    let hw = 0.1875f32 + SLAB_ROUND_OFF * (46.5 + 24.0);
    assert_eq!(hw, 0.1875 + 70.5 / 2_097_152.0);
    let (o, d) = (Vec3::new(1.5, 1.5, 0.0), Vec3::Z);
    let (a, b) = c.ray_interval_world(centre, 0.25, o, d);
    assert_eq!((a, b), ((47.25 - hw) / 31.0, (47.25 + hw) / 31.0));
    // The same ray backwards from z = 3: num = 31 * -1.5 + 0.75 = -45.75.
    let (a, b) = c.ray_interval_world(centre, 0.25, Vec3::new(1.5, 1.5, 3.0), -d);
    assert_eq!((a, b), ((-45.75 + hw) / -31.0, (-45.75 - hw) / -31.0));
    // Parallel: inside the slab (z = 1.5 + 3 / 124) or not.
    let p = Vec3::new(1.0, 1.2, 1.5 + 3.0 / 124.0);
    assert_eq!(
        c.ray_interval_world(centre, 0.25, p, Vec3::X),
        (f32::NEG_INFINITY, f32::INFINITY)
    );
    assert_eq!(
        c.ray_interval_world(centre, 0.25, centre, Vec3::X),
        (f32::INFINITY, f32::NEG_INFINITY)
    );
}

#[test]
fn degenerate_inputs_hand_picked() {
    let contours = [
        Contour(0),
        Contour(u32::MAX),
        Contour::from_fields([31, 31, 31], 63, 127).unwrap(),
        Contour::from_fields([31, -31, 0], -64, 0).unwrap(),
    ];
    let big = 3.4e38f32;
    let values = [
        Vec3::ZERO,
        Vec3::splat(big),
        Vec3::new(big, -big, big),
        Vec3::splat(1e-45),
        Vec3::new(1e-45, -1e-45, 0.0),
        Vec3::new(1.0, 1.0, 0.0),
        Vec3::new(1.0, -1.0, 0.0),
    ];
    for c in contours {
        for &o in &values {
            for &d in &values {
                for size in [0.0, 1e-45, 2f32.powi(-23), 1.0, big] {
                    let (a, b) = c.ray_interval(o, d);
                    assert!(!a.is_nan() && !b.is_nan(), "{c:?} {o} {d}");
                    let (a, b) = c.ray_interval_world(Vec3::splat(1.5), size, o, d);
                    assert!(!a.is_nan() && !b.is_nan(), "{c:?} {o} {d} {size}");
                    let (a, b) = c.ray_interval_world(o, size, d, o);
                    assert!(!a.is_nan() && !b.is_nan(), "{c:?} {o} {d} {size}");
                }
            }
        }
    }
}

/// The watertightness guarantee over a large deterministic sweep; also measures tightness.
#[test]
fn enclosing_sweep_conservative_and_tight() {
    let mut rng = Rng(1);
    let mut max_excess = 0.0f64;
    let mut sum_excess = 0.0f64;
    let cases = 200_000;
    for _ in 0..cases {
        let n = rng.normal();
        let count = 1 + rng.below(12) as usize;
        let points: Vec<Vec3> = (0..count).map(|_| rng.cube_point()).collect();
        let c = Contour::enclosing(n, &points).expect("points in the cube always fit");
        assert_eq!(c.normal(), n);
        for &p in &points {
            assert!(c.contains(p, 0.0), "{c:?} misses {p} for n = {n:?}");
        }
        let (lo, hi) = extent(n, &points);
        let excess = f64::from(c.slab().1) - (hi - lo) / 2.0;
        assert!(excess < 0.75 + 1e-5, "{c:?}: excess {excess}");
        max_excess = max_excess.max(excess);
        sum_excess += excess;
    }
    eprintln!(
        "enclosing: half-width excess over the true half-extent: max {max_excess:.6}, mean {:.6} \
         (n·x units; bound 0.75)",
        sum_excess / f64::from(cases)
    );
}

/// Points straddling the whole cube, including its 8 corners, always fit.
#[test]
fn enclosing_whole_cube() {
    let corners: Vec<Vec3> = (0..8)
        .map(|i| glam::IVec3::new(i & 1, i >> 1 & 1, i >> 2 & 1).as_vec3() - 0.5)
        .collect();
    let mut rng = Rng(2);
    for _ in 0..20_000 {
        let n = rng.normal();
        let c = Contour::enclosing(n, &corners).unwrap();
        assert!(corners.iter().all(|&p| c.contains(p, 0.0)));
    }
}

proptest! {
    // No failure persistence: regression files would land outside this module's folder.
    #![proptest_config(ProptestConfig { cases: 4096, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn from_fields_round_trip(n in prop::array::uniform3(-32i32..=31), p in -64i32..=63, t in 0u32..=127) {
        let c = Contour::from_fields(n, p, t).unwrap();
        prop_assert_eq!((c.normal(), c.position(), c.thickness()), (n, p, t));
    }

    #[test]
    fn decode_encode_is_identity(word in any::<u32>()) {
        let c = Contour(word);
        prop_assert_eq!(Contour::from_fields(c.normal(), c.position(), c.thickness()), Some(c));
    }

    #[test]
    fn quantize_normal_dominant_and_close(x in -1.0f32..=1.0, y in -1.0f32..=1.0, z in -1.0f32..=1.0) {
        let d = Vec3::new(x, y, z);
        prop_assume!(d.length() > 1e-6);
        let n = Contour::quantize_normal(d).unwrap();
        prop_assert_eq!(n.iter().map(|c| c.abs()).max(), Some(31));
        // Each component is off by at most 0.5 of 31, so the angle is below atan(0.5 * sqrt 2 / 31).
        let q = Vec3::new(n[0] as f32, n[1] as f32, n[2] as f32);
        prop_assert!(q.angle_between(d) < 0.0229, "{:?} vs {}", n, d);
    }

    #[test]
    fn enclosing_is_conservative(n in quantized_normal(), points in prop::collection::vec(cube_point(), 1..24)) {
        let c = Contour::enclosing(n, &points).unwrap();
        for &p in &points {
            prop_assert!(c.contains(p, 0.0), "{:?} misses {}", c, p);
        }
    }

    /// No encodable slab with normal n and a smaller thickness encloses the points.
    #[test]
    fn enclosing_is_tightest(n in quantized_normal(), points in prop::collection::vec(cube_point(), 1..8)) {
        let c = Contour::enclosing(n, &points).unwrap();
        let (lo, hi) = extent(n, &points);
        let (centre, half) = c.slab();
        prop_assert!(f64::from(half) - (hi - lo) / 2.0 < 0.75 + 1e-5);
        prop_assert!((f64::from(centre) - (lo + hi) / 2.0).abs() <= 0.375 + 1e-5);
        if c.thickness() > 0 {
            for p in -64..=63 {
                let thinner = Contour::from_fields(n, p, c.thickness() - 1).unwrap();
                prop_assert!(!points.iter().all(|&x| thinner.contains(x, 0.0)), "{:?} fits", thinner);
            }
        }
    }

    #[test]
    fn from_extent_encloses_its_extent(n in quantized_normal(), a in -200.0f32..200.0, b in -200.0f32..200.0) {
        let (lo, hi) = (a.min(b), a.max(b));
        match Contour::from_extent(n, lo, hi) {
            Some(c) => {
                let (centre, half) = c.slab();
                prop_assert!((lo - centre).abs() <= half && (hi - centre).abs() <= half);
            }
            // Only when not even the thickest slab fits, at any position.
            None => {
                for p in -64..=63 {
                    let (centre, half) = Contour::from_fields(n, p, 127).unwrap().slab();
                    prop_assert!((lo - centre).abs() > half || (hi - centre).abs() > half);
                }
            }
        }
    }

    /// Points on a dyadic grid make every dot product exact, so the test needs no tolerance:
    /// a point of the child cube inside the parent slab lies in the child interval, and in the
    /// child slab re-encoded from it (clamped to the child cube), as a builder does.
    #[test]
    fn to_child_exact(c in any_contour(), child in 0u8..8, grid in prop::collection::vec(prop::array::uniform3(-32i32..=32), 1..32)) {
        let (n, lo, hi) = c.to_child(child);
        prop_assert_eq!(n, c.normal());
        let reach = 0.5 * n.iter().map(|v| v.abs()).sum::<i32>() as f32;
        let reencoded = Contour::from_extent(n, lo.max(-reach), hi.min(reach));
        let offset = Vec3::new(
            if child & 1 == 1 { 0.25 } else { -0.25 },
            if child & 2 == 2 { 0.25 } else { -0.25 },
            if child & 4 == 4 { 0.25 } else { -0.25 },
        );
        for g in grid {
            let y = Vec3::new(g[0] as f32, g[1] as f32, g[2] as f32) / 64.0;
            let x = offset + y / 2.0;
            let inside_parent = c.contains(x, 0.0);
            let d = dot32(n, y);
            prop_assert_eq!(inside_parent, lo <= d && d <= hi, "x {} y {}", x, y);
            if inside_parent {
                prop_assert!(reencoded.is_some_and(|r| r.contains(y, 0.0)));
            }
        }
    }

    /// The same with arbitrary floats, up to rounding.
    #[test]
    fn to_child_consistent(c in any_contour(), child in 0u8..8, y in cube_point()) {
        let (n, lo, hi) = c.to_child(child);
        let offset = Vec3::new(
            if child & 1 == 1 { 0.25 } else { -0.25 },
            if child & 2 == 2 { 0.25 } else { -0.25 },
            if child & 4 == 4 { 0.25 } else { -0.25 },
        );
        let x = offset + y / 2.0;
        let d = dot32(n, y);
        let tol = 1e-4;
        if c.contains(x, 0.0) {
            prop_assert!(lo - tol <= d && d <= hi + tol);
        }
        if lo + tol <= d && d <= hi - tol {
            prop_assert!(c.contains(x, 0.0));
        }
    }

    /// Membership of sampled ray points agrees with the interval, except within rounding of a
    /// slab boundary.
    #[test]
    fn ray_interval_agrees_with_contains(
        c in any_contour(),
        o in prop::array::uniform3(-2.0f32..2.0),
        d in prop::array::uniform3(-2.0f32..2.0),
        ts in prop::collection::vec(-50.0f32..50.0, 16),
    ) {
        let (o, d) = (Vec3::from(o), Vec3::from(d));
        let (enter, exit) = c.ray_interval(o, d);
        prop_assert!(enter <= exit || (enter, exit) == (f32::INFINITY, f32::NEG_INFINITY));
        let (centre, half) = c.slab();
        // Sample around the interval too, not only in the wide range.
        let near = [enter, exit, 0.5 * (enter + exit), enter - 1e-3, exit + 1e-3];
        for t in ts.into_iter().chain(near.into_iter().filter(|t| t.is_finite())) {
            let p = o + t * d;
            let g = (dot32(c.normal(), p) - centre).abs();
            let in_t = enter <= t && t <= exit;
            if in_t != c.contains(p, 0.0) {
                let scale = 32.0 * 3.0 * (o.abs().max_element() + (t * d).abs().max_element()) + 64.0;
                prop_assert!((g - half).abs() <= 4.0 * f32::EPSILON * scale, "t {} in [{}, {}], g {} half {}", t, enter, exit, g, half);
            }
        }
    }

    /// The octree-space interval equals the voxel-local one after x_local = (x − c) / s, up to
    /// f32 rounding.
    #[test]
    fn ray_interval_world_matches_local(
        c in any_contour(),
        level in 1i32..12,
        cell in prop::array::uniform3(0u32..4096),
        o in prop::array::uniform3(-1.0f32..4.0),
        d in prop::array::uniform3(-2.0f32..2.0),
    ) {
        let size = 2f32.powi(-level);
        let cells = 1u32 << level;
        let centre = Vec3::from(cell.map(|k| 1.0 + ((k % cells) as f32 + 0.5) * size));
        let (o, d) = (Vec3::from(o), Vec3::from(d));
        let world = c.ray_interval_world(centre, size, o, d);
        let local = c.ray_interval((o - centre) / size, d / size);
        let n = c.normal().map(|v| v as f32);
        let den_abs = n[0].abs() * d.x.abs() + n[1].abs() * d.y.abs() + n[2].abs() * d.z.abs();
        let den = (n[0] * d.x + n[1] * d.y + n[2] * d.z).abs();
        prop_assume!(den > 1e-3 * den_abs && den > 1e-6);
        let w = centre - o;
        let num_abs = n[0].abs() * w.x.abs() + n[1].abs() * w.y.abs() + n[2].abs() * w.z.abs()
            + 48.0 * size + 48.0 * size;
        for (a, b) in [(world.0, local.0), (world.1, local.1)] {
            let tol = 16.0 * f32::EPSILON * (num_abs / den + a.abs() * den_abs / den);
            prop_assert!((a - b).abs() <= tol, "world {:?} local {:?} tol {}", world, local, tol);
        }
    }

    #[test]
    fn no_nan_for_finite_inputs(
        word in any::<u32>(),
        centre in finite_vec3(),
        size in finite_f32(),
        o in finite_vec3(),
        d in finite_vec3(),
    ) {
        let c = Contour(word);
        let (a, b) = c.ray_interval(o, d);
        prop_assert!(!a.is_nan() && !b.is_nan());
        prop_assert!(a <= b || (a, b) == (f32::INFINITY, f32::NEG_INFINITY));
        let (a, b) = c.ray_interval_world(centre, size, o, d);
        prop_assert!(!a.is_nan() && !b.is_nan());
        if size >= 0.0 {
            prop_assert!(a <= b || (a, b) == (f32::INFINITY, f32::NEG_INFINITY), "({}, {})", a, b);
        }
    }
}

/// Every ray parameter where the ray crosses a slab's boundary plane lies inside the f32 slab
/// interval the ray casters compute, for voxels of every level 1-23 anywhere in the octree and
/// ray origins from a voxel away to 4 away (outside the octree too), the centre relative to the
/// origin formed as the casters form it (`(lower − o) + size/2`). Without the round-off
/// allowance ([`SLAB_ROUND_OFF`]) points fall outside at every level, and by more than the
/// builder's 4e-3 margin (`n·x` units) from level 9 on: the error of the slab's numerator grows
/// with distance over voxel size (0.13 at level 12, 1.5 at level 16), so a ray could pass a
/// surface its slab holds.
#[test]
fn ray_interval_world_holds_every_point_inside_the_slab() {
    let mut rng = Rng(0x51ab_0ff5);
    let mut worst = [0f64; 24];
    for _ in 0..400_000 {
        let level = 1 + rng.below(23) as i32;
        let s = (-level as f32).exp2();
        let cells = 1u64 << level;
        let lower: [f32; 3] = std::array::from_fn(|_| 1.0 + rng.below(cells) as f32 * s);
        let half = 0.5 * s;
        let n = rng.normal();
        let thickness = rng.below(128) as u32;
        let position = rng.below(127) as i32 - 63;
        let Some(c) = Contour::from_fields(n, position, thickness) else {
            continue;
        };
        let (centre, half_w) = c.slab();
        let bound = f64::from(centre) + f64::from(half_w) * [-1.0, 1.0][rng.below(2) as usize];
        // A point on the boundary plane n·x = bound (voxel-local), near the cube.
        let nd = glam::DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        let x = rng.cube_point().as_dvec3();
        let x = x + nd * ((bound - nd.dot(x)) / nd.length_squared());
        let lo = glam::DVec3::from_array(lower.map(f64::from));
        let q = lo + glam::DVec3::splat(f64::from(half)) + x * f64::from(s);
        // An origin at a log-uniform distance, looking at q.
        let dist =
            (f64::from(s).ln() + f64::from(rng.unit()) * (4f64.ln() - f64::from(s).ln())).exp();
        let o = (q + rng.direction().as_dvec3() * dist).as_vec3();
        let d = (q - o.as_dvec3()).normalize().as_vec3();
        // Exact crossing of the plane along the f32 ray.
        let (o64, d64) = (o.as_dvec3(), d.as_dvec3());
        let den = nd.dot(d64);
        if den == 0.0 {
            continue;
        }
        let c64 = lo + glam::DVec3::splat(f64::from(half));
        let t_star = (nd.dot(c64 - o64) + bound * f64::from(s)) / den;
        let w = Vec3::from_array(std::array::from_fn(|k| (lower[k] - o[k]) + half));
        let (te, tx) = c.ray_interval_world(w, s, Vec3::ZERO, d);
        let miss = (f64::from(te) - t_star).max(t_star - f64::from(tx));
        if miss > 0.0 {
            // By how much the point falls outside, in n·x units of the voxel.
            worst[level as usize] = worst[level as usize].max(miss * den.abs() / f64::from(s));
        }
    }
    let lost: Vec<String> = (1..24)
        .filter(|&l| worst[l] > 0.0)
        .map(|l| format!("level {l}: {:.4}", worst[l]))
        .collect();
    assert!(
        lost.is_empty(),
        "boundary points outside the f32 slab interval:\n{}",
        lost.join("\n")
    );
}
