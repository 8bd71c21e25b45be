use super::*;
use proptest::prelude::*;

use crate::test_rng::Rng;

fn angle(a: Vec3, b: Vec3) -> f32 {
    angle_between(a, unit_target(b)) as f32
}

fn block_of(f: impl FnMut(usize) -> Option<Texel>) -> [Option<Texel>; 16] {
    std::array::from_fn(f)
}

// ---------------------------------------------------------------- colour --

#[test]
fn color_word_layout() {
    assert_eq!(encode_color([0x11, 0x22, 0x33, 0x44]), 0x4433_2211);
    assert_eq!(decode_color(0x4433_2211), [0x11, 0x22, 0x33, 0x44]);
    assert_eq!(encode_color([255, 0, 0, 0]), 0x0000_00FF);
    let mut rng = Rng(1);
    for _ in 0..1000 {
        let w = rng.next() as u32;
        assert_eq!(encode_color(decode_color(w)), w);
    }
}

// ---------------------------------------------------------------- normal --

#[test]
fn normal_known_words() {
    assert_eq!(encode_normal(Vec3::Z), 0x4000_0000);
    assert_eq!(encode_normal(Vec3::X), 0x0000_0000);
    assert_eq!(encode_normal(Vec3::NEG_X), 0x8000_0000);
    assert_eq!(encode_normal(Vec3::NEG_Y), 0xA000_0000);
    // a = 0, u = 0.5 * 2^14 = 8192, v = -0.25 * 2^13 = -2048 (0x3800).
    let w = encode_normal(Vec3::new(2.0, 1.0, -0.5));
    assert_eq!(w, (8192 << 14) | 0x3800);
    let d = decode_normal(w);
    let e = Vec3::new(1.0, 0.5, -0.25).normalize();
    assert!((d - e).length() < 1e-6, "{d} vs {e}");
    // Main axis z, negative: u is x, v is y.
    let w = encode_normal(Vec3::new(0.25, -0.5, -1.0));
    assert_eq!(w >> 29, 0b110);
    assert_eq!(((w << 3) as i32) >> 17, 4096);
    assert_eq!(((w << 18) as i32) >> 18, -4096);
    // Clamping: |u| == |n[a]| rounds to 16384, clamped to 16383.
    let w = encode_normal(Vec3::new(1.0, 1.0, 1.0));
    assert_eq!(w, (16383 << 14) | 8191);
    let w = encode_normal(Vec3::new(1.0, -1.0, -1.0));
    assert_eq!(w, (16384 << 14) | 0x2000);
    // Degenerate input.
    for n in [
        Vec3::ZERO,
        Vec3::new(-0.0, 0.0, -0.0),
        Vec3::new(f32::NAN, 1.0, 0.0),
        Vec3::new(f32::INFINITY, 0.0, 0.0),
    ] {
        assert_eq!(encode_normal(n), NORMAL_PLUS_Z);
    }
    // Axis field 3 (never produced) decodes like axis 2.
    assert_eq!(decode_normal(0x6000_0000), Vec3::Z);
}

#[test]
fn normal_round_trip_error() {
    let mut rng = Rng(2);
    let mut max_err = 0f32;
    let mut check = |n: Vec3| {
        let d = decode_normal(encode_normal(n));
        assert!((d.length() - 1.0).abs() < 1e-6);
        let e = angle(d, n);
        max_err = max_err.max(e);
    };
    for _ in 0..20000 {
        let n = rng.direction();
        check(n);
        check(n * 1e-20);
        check(n * 3e30);
    }
    for a in [0.0f32, -0.0, 1.0, -1.0] {
        for b in [0.0f32, -0.0, 1.0, -1.0] {
            for c in [0.0f32, -0.0, 1.0, -1.0, 0.5] {
                if a != 0.0 || b != 0.0 || c != 0.0 {
                    check(Vec3::new(a, b, c));
                }
            }
        }
    }
    eprintln!("32-bit normal max error {max_err}");
    // Measured: 6.6e-5 rad.
    assert!(max_err < 1.5e-4, "max normal error {max_err}");
    // Axis-aligned normals are exact.
    for n in [
        Vec3::X,
        Vec3::Y,
        Vec3::Z,
        Vec3::NEG_X,
        Vec3::NEG_Y,
        Vec3::NEG_Z,
    ] {
        assert_eq!(decode_normal(encode_normal(n)), n);
        assert_eq!(decode_normal(encode_normal(n * 7.0)), n);
    }
    assert_eq!(
        decode_normal(encode_normal(Vec3::new(-0.0, 0.0, -1.0))),
        Vec3::NEG_Z
    );
}

#[test]
fn decode_normal_is_unit_for_all_fields() {
    let mut rng = Rng(3);
    for _ in 0..10000 {
        let d = decode_normal(rng.next() as u32);
        assert!(d.is_finite() && (d.length() - 1.0).abs() < 1e-6);
    }
}

// ------------------------------------------------------------ block layout --

#[test]
fn block_color_layout() {
    // c0 = red, c1 = blue; texel i uses index i % 4.
    let b = DxtBlock([0x001F_F800, 0xE4E4_E4E4, 0, 0, 0, 0]);
    let expect = [
        [255, 0, 0, 255],
        [0, 0, 255, 255],
        [170, 0, 85, 255],
        [85, 0, 170, 255],
    ];
    for t in 0..16 {
        assert_eq!(decode_block_color(&b, t), expect[t % 4], "texel {t}");
    }
    // Green; bit replication of 5/6-bit values.
    let b = DxtBlock([0x07E0 | (0x0841 << 16), 0x5555_5554, 0, 0, 0, 0]);
    assert_eq!(decode_block_color(&b, 0), [0, 255, 0, 255]);
    assert_eq!(decode_block_color(&b, 1), [8, 8, 8, 255]);
}

#[test]
fn block_normal_layout() {
    // Base +Z; U = (1, 0, 0) (q_x = 1, exp 13); V = (0, 1, 0).
    let axes = (13 | (1 << 12)) | ((13 | (1 << 8)) << 16);
    // texel 0: iu 3, iv 0; texel 1: iu 2, iv 1; texel 2: iu 0, iv 3.
    let b = DxtBlock([0, 0, NORMAL_PLUS_Z, 0b00_10_11, axes, 0b11_01_00]);
    let close = |a: Vec3, e: Vec3| (a - e.normalize()).length() < 1e-6;
    assert!(close(decode_block_normal(&b, 0), Vec3::new(1.0, -1.0, 1.0)));
    assert!(close(
        decode_block_normal(&b, 1),
        Vec3::new(1.0 / 3.0, -1.0 / 3.0, 1.0)
    ));
    assert!(close(decode_block_normal(&b, 2), Vec3::new(-1.0, 1.0, 1.0)));
    // Texel 3 has indices 0, 0.
    assert!(close(
        decode_block_normal(&b, 3),
        Vec3::new(-1.0, -1.0, 1.0)
    ));
    // z field, negative q, small exponent: U = (0, 0, -8 * 2^-13).
    let axes = 0x80;
    let b = DxtBlock([0, 0, encode_normal(Vec3::NEG_X), 0xFFFF_FFFF, axes, 0]);
    let e = Vec3::new(-1.0, 0.0, -8.0 / 8192.0);
    assert!(close(decode_block_normal(&b, 5), e));
    // An exactly cancelling sum falls back to the base normal.
    let axes = 13 | (1 << 12); // U = (1, 0, 0)
    let b = DxtBlock([0, 0, encode_normal(Vec3::NEG_X), 0xFFFF_FFFF, axes, 0xAAAA]);
    // iu = 3, V = 0: 3*(-1) + 3*1 = 0 in x.
    assert_eq!(decode_block_normal(&b, 0), Vec3::NEG_X);
}

#[test]
fn two_colours_exact() {
    // Colours exactly representable in RGB565 decode exactly.
    let a = [255, 0, 0];
    let c = [0, 130, 255]; // g6 = 32 -> 130
    let texels = block_of(|i| {
        Some(Texel {
            color: if i % 3 == 0 { a } else { c },
            normal: Vec3::Z,
        })
    });
    let b = encode_block(&texels);
    for i in 0..16 {
        let d = decode_block_color(&b, i);
        assert_eq!(&d[..3], &texels[i].unwrap().color[..]);
        assert_eq!(d[3], 255);
    }
    assert_eq!(block_error(&texels, &b).0, 0);
}

#[test]
fn single_colour_error() {
    // Measured over all 256 grey levels, every single channel level with
    // random other channels, and random colours: maximum error 1 (0 for
    // most values).
    let mut worst = [0u8; 3];
    let mut rng = Rng(4);
    let mut colors: Vec<[u8; 3]> = (0..=255u8).map(|x| [x, x, x]).collect();
    for _ in 0..2000 {
        colors.push(rng.color());
    }
    for c in colors {
        let texels = block_of(|i| {
            (i % 5 != 4).then_some(Texel {
                color: c,
                normal: Vec3::Y,
            })
        });
        let b = encode_block(&texels);
        for i in 0..16 {
            if texels[i].is_some() {
                let d = decode_block_color(&b, i);
                for k in 0..3 {
                    worst[k] = worst[k].max(d[k].abs_diff(c[k]));
                }
            }
        }
    }
    eprintln!("single colour worst {worst:?}");
    // Plain RGB565 rounding would give 4 / 2 / 4.
    assert!(worst[0] <= 1 && worst[1] <= 1 && worst[2] <= 1, "{worst:?}");
}

#[test]
fn random_colour_blocks_reasonable() {
    // Two-colour blocks of arbitrary colours: within RGB565 rounding.
    let mut rng = Rng(5);
    for _ in 0..500 {
        let a = rng.color();
        let c = rng.color();
        let texels = block_of(|i| {
            Some(Texel {
                color: if i < 7 { a } else { c },
                normal: Vec3::X,
            })
        });
        let b = encode_block(&texels);
        let (ce, _) = block_error(&texels, &b);
        assert!(ce <= 4, "{a:?} {c:?}: {ce}");
    }
    // Linear gradients are close to the palette.
    for _ in 0..200 {
        let a = rng.color().map(f32::from);
        let c = rng.color().map(f32::from);
        let texels = block_of(|i| {
            let t = i as f32 / 15.0;
            Some(Texel {
                color: std::array::from_fn(|k| (a[k] + (c[k] - a[k]) * t).round() as u8),
                normal: Vec3::X,
            })
        });
        let b = encode_block(&texels);
        let (ce, _) = block_error(&texels, &b);
        assert!(ce <= 48, "gradient error {ce}");
    }
}

// ------------------------------------------------------------ block normal --

#[test]
fn identical_normals() {
    let mut rng = Rng(6);
    let mut worst = 0f32;
    for k in 0..3000 {
        let n = if k < 6 {
            [
                Vec3::X,
                Vec3::Y,
                Vec3::Z,
                Vec3::NEG_X,
                Vec3::NEG_Y,
                Vec3::NEG_Z,
            ][k]
        } else {
            rng.direction() * (0.01 + 10.0 * rng.unit())
        };
        let texels = block_of(|i| {
            (i != 3).then_some(Texel {
                color: [1, 2, 3],
                normal: n,
            })
        });
        let b = encode_block(&texels);
        worst = worst.max(block_error(&texels, &b).1);
    }
    eprintln!("identical normals max error {worst}");
    // Measured: 6.5e-5 rad (the base normal's own quantisation).
    assert!(worst < 1.5e-4, "identical normals error {worst}");
}

fn cone_worst(seed: u64, half_angle: f32, blocks: usize, used: usize) -> (f32, f32) {
    let mut rng = Rng(seed);
    let mut worst = 0f32;
    let mut sum = 0f32;
    for _ in 0..blocks {
        let axis = rng.direction();
        let texels = block_of(|i| {
            (i < used).then(|| Texel {
                color: [0, 0, 0],
                normal: rng.in_cone(axis, half_angle) * (0.5 + rng.unit()),
            })
        });
        let b = encode_block(&texels);
        let e = block_error(&texels, &b).1;
        worst = worst.max(e);
        sum += e;
    }
    (worst, sum / blocks as f32)
}

#[test]
fn cone_normals_error() {
    let (w30, m30) = cone_worst(7, 30f32.to_radians(), 1500, 16);
    let (w10, m10) = cone_worst(8, 10f32.to_radians(), 1500, 16);
    let (w30_8, _) = cone_worst(9, 30f32.to_radians(), 1500, 8);
    eprintln!("30deg: worst {w30} mean {m30}; 10deg: worst {w10} mean {m10}; 30deg/8: {w30_8}");
    // 16 independent uniformly random directions per block is the hardest
    // case for a 4x4 lattice with 4-bit axes. Measured: 30 degrees worst
    // 0.177, mean of the per-block worst 0.128 (plain reference-style
    // encoding: 0.25 / 0.18); 10 degrees worst 0.060; 8 texels in 30
    // degrees worst 0.161.
    assert!(w30 < 0.2, "30 degree cone worst {w30}");
    assert!(m30 < 0.14, "30 degree cone mean {m30}");
    assert!(w10 < 0.07, "10 degree cone worst {w10}");
    assert!(w30_8 < 0.18, "30 degree cone, 8 texels, worst {w30_8}");
}

/// Normals of a smoothly curved patch: child texel (x, y, z) of the two
/// nodes (a 4x2x2 box) gets a normal tilted linearly with its position,
/// spanning about `span` radians along x.
fn smooth_block(rng: &mut Rng, span: f32, zterm: f32) -> [Option<Texel>; 16] {
    let axis = rng.direction();
    let (t1, t2) = axis.any_orthonormal_pair();
    let ga = (rng.unit() - 0.5) * 2.0;
    block_of(|i| {
        let x = (i & 1) as f32 + 2.0 * (i >> 3) as f32; // 0..3
        let y = ((i >> 1) & 1) as f32;
        let z = ((i >> 2) & 1) as f32;
        let a = span * (x / 3.0 - 0.5);
        let b = span * ga * (y - 0.5) + zterm * span * (z - 0.5);
        Some(Texel {
            color: [0, 0, 0],
            normal: (axis + t1 * a.tan() + t2 * b.tan()).normalize(),
        })
    })
}

#[test]
fn smooth_patch_normals() {
    let mut rng = Rng(14);
    let mut worst = [0f32; 4];
    for (k, (span, zt)) in [(0.5f32, 0.0f32), (1.0, 0.0), (0.5, 0.1), (1.0, 0.1)]
        .into_iter()
        .enumerate()
    {
        for _ in 0..1000 {
            let texels = smooth_block(&mut rng, span, zt);
            let b = encode_block(&texels);
            let e = block_error(&texels, &b).1;
            worst[k] = worst[k].max(e);
        }
    }
    eprintln!("smooth patch worst: {worst:?}");
    // The limit is mostly the 4-bit (at worst ~3 significant bits)
    // quantisation of the axes. Measured with seeds 1..=200 (1000 blocks
    // each), the worst block per seed: median [0.050, 0.102, 0.073, 0.136],
    // 90th percentile [0.056, 0.124, 0.079, 0.149], largest [0.061, 0.136,
    // 0.089, 0.166]; the limits lie above the largest (BENCHMARKS.md, "DXT
    // normal blocks").
    let bound = [0.065, 0.14, 0.095, 0.17];
    for k in 0..4 {
        assert!(worst[k] < bound[k], "{worst:?}");
    }
}

#[test]
fn two_normals_are_close() {
    // Two distinct normals (e.g. two faces) are represented well even when
    // far apart.
    let mut rng = Rng(10);
    let mut worst = 0f32;
    for _ in 0..1000 {
        let a = rng.direction();
        let c = rng.direction();
        let texels = block_of(|i| {
            Some(Texel {
                color: [9, 9, 9],
                normal: if i % 2 == 0 { a } else { c },
            })
        });
        let b = encode_block(&texels);
        worst = worst.max(block_error(&texels, &b).1);
    }
    eprintln!("two normals worst {worst}");
    // Measured with seeds 1..=200 (1000 pairs each): the worst pair per seed
    // has median 0.026, 90th percentile 0.035, largest 0.043 (over the 200k
    // pairs: median 0.0025, 99.99th percentile 0.035), the hardest pairs
    // being ~90 degrees apart; the limit lies above the largest.
    assert!(worst < 0.045, "two normals worst {worst}");
}

#[test]
fn deterministic() {
    let mut rng = Rng(11);
    for _ in 0..200 {
        let texels = block_of(|i| {
            (!rng.next().is_multiple_of(4) || i == 0).then(|| Texel {
                color: rng.color(),
                normal: rng.direction(),
            })
        });
        assert_eq!(encode_block(&texels), encode_block(&texels));
    }
}

#[test]
fn empty_block() {
    let texels = [None; 16];
    let b = encode_block(&texels);
    assert_eq!(block_error(&texels, &b), (0, 0.0));
    for i in 0..16 {
        assert!((decode_block_normal(&b, i).length() - 1.0).abs() < 1e-6);
    }
}

// ---------------------------------------------------------------- proptest --

fn component() -> impl Strategy<Value = f32> {
    prop_oneof![
        4 => -1.0f32..1.0,
        1 => Just(0.0f32),
        1 => Just(-0.0f32),
        1 => any::<f32>(),
    ]
}

fn texel() -> impl Strategy<Value = Texel> {
    (any::<[u8; 3]>(), component(), component(), component()).prop_map(|(color, x, y, z)| Texel {
        color,
        normal: Vec3::new(x, y, z),
    })
}

/// 16 optional texels. Built from a `Vec` strategy (heap-allocated value
/// trees): an array strategy of 16 nested strategies overflows the default
/// test-thread stack in debug builds.
fn texel_block() -> impl Strategy<Value = [Option<Texel>; 16]> {
    proptest::collection::vec(proptest::option::of(texel()), 16)
        .prop_map(|v| std::array::from_fn(|i| v[i]))
}

/// Direct recomputation of `block_error` from the decoders.
fn reference_error(texels: &[Option<Texel>; 16], b: &DxtBlock) -> (u8, f32) {
    let mut c = 0u8;
    let mut a = 0f32;
    for (i, t) in texels.iter().enumerate() {
        if let Some(t) = t {
            let d = decode_block_color(b, i);
            for k in 0..3 {
                c = c.max((i16::from(d[k]) - i16::from(t.color[k])).unsigned_abs() as u8);
            }
            let n = decode_block_normal(b, i);
            let tn = if t.normal.is_finite() && t.normal != Vec3::ZERO {
                let v = t.normal.as_dvec3();
                v / v.length()
            } else {
                glam::DVec3::Z
            };
            let nd = n.as_dvec3();
            a = a.max(nd.cross(tn).length().atan2(nd.dot(tn)) as f32);
        }
    }
    (c, a)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn prop_encode_decode_sane(texels in texel_block()) {
        let b = encode_block(&texels);
        for i in 0..16 {
            let n = decode_block_normal(&b, i);
            prop_assert!(n.is_finite());
            prop_assert!((n.length() - 1.0).abs() < 1e-6);
            let c = decode_block_color(&b, i);
            prop_assert_eq!(c[3], 255);
        }
        let e = block_error(&texels, &b);
        prop_assert!(e.1.is_finite() && e.1 >= 0.0 && e.1 <= std::f32::consts::PI);
        prop_assert_eq!(e, reference_error(&texels, &b));
        prop_assert_eq!(b, encode_block(&texels));
    }

    #[test]
    fn prop_block_error_any_bits(words in any::<[u32; 6]>(),
            texels in texel_block()) {
        let b = DxtBlock(words);
        prop_assert_eq!(block_error(&texels, &b), reference_error(&texels, &b));
        for i in 0..16 {
            let n = decode_block_normal(&b, i);
            prop_assert!(n.is_finite() && (n.length() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn prop_normal_round_trip(x in -1e6f32..1e6, y in -1e6f32..1e6, z in -1e6f32..1e6) {
        let n = Vec3::new(x, y, z);
        prop_assume!(n != Vec3::ZERO);
        let d = decode_normal(encode_normal(n));
        prop_assert!(angle(d, n) < 1e-3);
    }
}

#[test]
fn encoder_lattice_matches_decoder() {
    // The encoder's vectorised lattice must equal the decoder bit for bit.
    let mut rng = Rng(13);
    for _ in 0..2000 {
        let w: [u32; 6] = std::array::from_fn(|_| rng.next() as u32);
        let b = DxtBlock(w);
        let soa = lattice_normals_soa(w[2], w[4]);
        for t in 0..16 {
            let iu = (w[3] >> (2 * t)) & 3;
            let iv = (w[5] >> (2 * t)) & 3;
            let k = (iu + 4 * iv) as usize;
            let d = decode_block_normal(&b, t);
            assert_eq!(
                [d.x.to_bits(), d.y.to_bits(), d.z.to_bits()],
                [
                    soa[0][k].to_bits(),
                    soa[1][k].to_bits(),
                    soa[2][k].to_bits()
                ]
            );
        }
    }
}

/// The codecs read their fields through `layout`'s names; those names hold the format's bits
/// (docs/FORMAT.md §5), checked here against the fields spelled out bit by bit.
#[test]
fn the_layout_names_hold_the_formats_bits() {
    for c in 0..1u32 << 16 {
        let (r, g, b) = ((c >> 11) & 31, (c >> 5) & 63, c & 31);
        let spelled = [
            (r << 3) | (r >> 2),
            (g << 2) | (g >> 4),
            (b << 3) | (b >> 2),
        ];
        assert_eq!(expand_565(c), spelled, "RGB565 {c:#06x}");
        let sext4 = |x: u32| ((x << 28) as i32) >> 28;
        let s = 2i32 << (c & 15);
        let axis = [
            sext4((c >> 12) & 15) * s,
            sext4((c >> 8) & 15) * s,
            sext4((c >> 4) & 15) * s,
        ];
        assert_eq!(axis_units(c), axis, "axis field {c:#06x}");
    }
    let mut x = 0x9E37_79B9u32;
    for i in 0..200_000u32 {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        let w = if i < 16 { i.rotate_right(i) } else { x };
        let a = ((w >> 29) & 3).min(2) as usize;
        let mut r = [0i32; 3];
        r[a] = if w >> 31 != 0 { -16384 } else { 16384 };
        r[(a + 1) % 3] = ((w << 3) as i32) >> 17;
        r[(a + 2) % 3] = 2 * (((w << 18) as i32) >> 18);
        assert_eq!(normal_units(w), r, "normal word {w:#010x}");
        let rgba = [w as u8, (w >> 8) as u8, (w >> 16) as u8, (w >> 24) as u8];
        assert_eq!(decode_color(w), rgba);
        assert_eq!(encode_color(rgba), w);
    }
}
