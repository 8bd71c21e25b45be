//! Mesh input tests: textures.

use super::*;

fn linear_texture(w: u32, h: u32, px: &[[u8; 4]], wrap: Wrap) -> Texture {
    let bytes: Vec<u8> = px.iter().flatten().copied().collect();
    Texture::from_rgba8(w, h, &bytes, false, wrap, wrap).unwrap()
}

#[test]
fn texture_wrap_modes() {
    let px: Vec<[u8; 4]> = [0u8, 85, 170, 255]
        .iter()
        .map(|&v| [v, v, v, 255])
        .collect();
    let r = |t: &Texture, u: f32| t.sample(Vec2::new(u, 0.5), 0.0).x;
    let rep = linear_texture(4, 1, &px, Wrap::Repeat);
    let mir = linear_texture(4, 1, &px, Wrap::MirroredRepeat);
    let clamp = linear_texture(4, 1, &px, Wrap::ClampToEdge);
    // Texel centres are at 0.125, 0.375, ...
    assert_eq!(r(&rep, 0.375), 85.0 / 255.0);
    assert_eq!(r(&rep, 1.125), 0.0);
    assert_eq!(r(&rep, -0.125), 1.0);
    assert_eq!(r(&mir, 1.125), 1.0);
    assert_eq!(r(&mir, 1.375), 170.0 / 255.0);
    assert_eq!(r(&mir, -0.125), 0.0);
    assert_eq!(r(&clamp, 1.125), 1.0);
    assert_eq!(r(&clamp, -3.0), 0.0);
    // Bilinear between texel 0 and 1, and across the repeat seam.
    assert!((r(&rep, 0.25) - 42.5 / 255.0).abs() < 1e-6);
    assert!((r(&rep, 0.0) - 0.5).abs() < 1e-6);
    assert!((r(&clamp, 0.0) - 0.0).abs() < 1e-6);
    // Non-finite UVs do not propagate.
    assert!(rep.sample(Vec2::new(f32::NAN, 0.0), f32::NAN).is_finite());
}

#[test]
fn texture_mips_average_in_linear_space() {
    // sRGB black and white: the linear average is 0.5, not sRGB 0.5 (= 0.214 linear).
    let bytes = [
        0, 0, 0, 255, 255, 255, 255, 255, 255, 255, 255, 255, 0, 0, 0, 255,
    ];
    let t = Texture::from_rgba8(2, 2, &bytes, true, Wrap::Repeat, Wrap::Repeat).unwrap();
    assert_eq!(t.level_count(), 2);
    let (avg, mn, mx) = t.texel(1, 0, 0);
    assert!((avg.x - 0.5).abs() < 0.003, "{avg}");
    assert_eq!((mn.x, mx.x, avg.w), (0.0, 1.0, 1.0));
    // Footprint of the whole texture selects the top level; one texel selects level 0.
    assert!((t.sample(Vec2::splat(0.25), 1.0).x - 0.5).abs() < 0.003);
    assert_eq!(t.sample(Vec2::splat(0.25), 0.5).x, 0.0);
    // Half-way between levels blends them.
    let s = t.sample(Vec2::splat(0.25), 0.5f32 * 2f32.sqrt()).x;
    assert!((s - 0.25).abs() < 0.003, "{s}");

    // Non-power-of-two: 5x3 -> 3x2 -> 2x1 -> 1x1; edge texels average what exists.
    let mut px = vec![[0u8, 0, 0, 255]; 15];
    for (i, p) in px.iter_mut().enumerate() {
        let v = (i * 17) as u8;
        *p = [v, 255 - v, (i % 5) as u8 * 60, 255];
    }
    let t = linear_texture(5, 3, &px, Wrap::Repeat);
    assert_eq!(t.level_count(), 4);
    assert_eq!(
        (0..4).map(|l| t.level_size(l)).collect::<Vec<_>>(),
        vec![(5, 3), (3, 2), (2, 1), (1, 1)]
    );
    let at = |x: usize, y: usize| px[y * 5 + x][0] as f32 / 255.0;
    let (avg, mn, mx) = t.texel(1, 2, 1); // covers only level-0 texel (4, 2)
    assert!((avg.x - at(4, 2)).abs() < 1.0 / 255.0);
    assert_eq!((mn.x, mx.x), (at(4, 2), at(4, 2)));
    let (avg, mn, mx) = t.texel(1, 2, 0); // covers (4, 0) and (4, 1)
    assert!((avg.x - 0.5 * (at(4, 0) + at(4, 1))).abs() <= 0.5 / 255.0 + 1e-6);
    assert_eq!((mn.x, mx.x), (at(4, 0), at(4, 1)));
    let (avg, mn, mx) = t.texel(3, 0, 0);
    let all: Vec<f32> = px.iter().map(|p| p[0] as f32 / 255.0).collect();
    assert_eq!(mn.x, all.iter().cloned().fold(1.0, f32::min));
    assert_eq!(mx.x, all.iter().cloned().fold(0.0, f32::max));
    assert!(avg.x >= mn.x && avg.x <= mx.x);
}

/// Brute force: min/max of the level-0 texels bilinear filtering touches inside the rectangle.
fn brute_range(t: &Texture, lo: Vec2, hi: Vec2) -> (Vec4, Vec4) {
    let axis = |lo: f32, hi: f32, n: u32, wrap: Wrap| -> Vec<u32> {
        let a = (lo as f64 * n as f64 - 0.5).floor() as i64;
        let b = (hi as f64 * n as f64 - 0.5).floor() as i64 + 1;
        let b = b.min(a + 4 * n as i64);
        (a..=b).map(|i| wrap.apply(i, n as i64) as u32).collect()
    };
    let mut mn = Vec4::splat(f32::INFINITY);
    let mut mx = Vec4::splat(f32::NEG_INFINITY);
    for &y in &axis(lo.y, hi.y, t.height, t.wrap_t) {
        for &x in &axis(lo.x, hi.x, t.width, t.wrap_s) {
            let (v, _, _) = t.texel(0, x, y);
            mn = mn.min(v);
            mx = mx.max(v);
        }
    }
    (mn, mx)
}

#[test]
fn texture_sample_range_is_conservative() {
    let mut rng = Rng(0x9E3779B97F4A7C15);
    for (w, h) in [(37u32, 19u32), (16, 16), (1, 7), (64, 3)] {
        let px: Vec<u8> = (0..w * h * 4).map(|_| rng.next() as u8).collect();
        for wrap in [Wrap::Repeat, Wrap::MirroredRepeat, Wrap::ClampToEdge] {
            for srgb in [false, true] {
                let t = Texture::from_rgba8(w, h, &px, srgb, wrap, wrap).unwrap();
                for _ in 0..300 {
                    let size = if rng.index(3) == 0 { 2.0 } else { 0.2 };
                    let a = Vec2::new(rng.unit() * 4.0 - 2.0, rng.unit() * 4.0 - 2.0);
                    let b = a + Vec2::new(rng.unit() * size, rng.unit() * size);
                    let (mn, mx) = t.sample_range(a, b);
                    let (bmn, bmx) = brute_range(&t, a, b);
                    assert!(
                        mn.cmple(bmn).all() && mx.cmpge(bmx).all(),
                        "{w}x{h} {wrap:?}: {a}..{b}: {mn}..{mx} vs brute {bmn}..{bmx}"
                    );
                    // Corners in any order.
                    assert_eq!(t.sample_range(b, a), (mn, mx));
                    for _ in 0..4 {
                        let uv = a + (b - a) * Vec2::new(rng.unit(), rng.unit());
                        let s = t.sample(uv, 0.0);
                        let eps = Vec4::splat(1e-5);
                        assert!(
                            (s + eps).cmpge(mn).all() && (s - eps).cmple(mx).all(),
                            "sample {s} at {uv} outside {mn}..{mx}"
                        );
                    }
                }
                // The whole texture gives the global range, a tiny rect a tight one.
                let (mn, mx) = t.sample_range(Vec2::splat(-1.0), Vec2::splat(2.0));
                assert_eq!((mn, mx), t.sample_range(Vec2::NAN, Vec2::ZERO));
                let (v, _, _) = t.texel(0, 0, 0);
                let c = Vec2::new(0.5 / w as f32, 0.5 / h as f32);
                if wrap == Wrap::ClampToEdge {
                    let (tmn, tmx) = t.sample_range(c - 1e-4, c - 1e-4);
                    assert!(tmn.cmple(v).all() && tmx.cmpge(v).all());
                }
            }
        }
    }
}

#[test]
fn srgb_decoding_matches_formula() {
    let bytes: Vec<u8> = (0..=255u8).flat_map(|v| [v, v, v, v]).collect();
    let t =
        Texture::from_rgba8(256, 1, &bytes, true, Wrap::ClampToEdge, Wrap::ClampToEdge).unwrap();
    for v in [0u32, 1, 10, 11, 128, 200, 255] {
        let (c, _, _) = t.texel(0, v, 0);
        assert!((c.x - srgb_to_linear(v as f32 / 255.0)).abs() < 1e-6);
        assert!((c.w - v as f32 / 255.0).abs() < 1e-6, "alpha stays linear");
    }
}

/// Every stored sRGB byte decodes to the f64 transfer function rounded once to f32, bit for bit
/// (the table this module kept before `srgb::decode_table` held it), in R, G and B alike.
#[test]
fn srgb_texels_decode_bit_exactly() {
    let px: Vec<u8> = (0..=255u8)
        .flat_map(|b| [b, b.wrapping_add(85), b.wrapping_add(170), b])
        .collect();
    let t = Texture::from_rgba8(16, 16, &px, true, Wrap::Repeat, Wrap::Repeat).unwrap();
    let reference = |b: u8| {
        let c = f64::from(b) / 255.0;
        let l = if c <= 0.04045 {
            c / 12.92
        } else {
            ((c + 0.055) / 1.055).powf(2.4)
        };
        (l as f32).to_bits()
    };
    for i in 0..256u32 {
        let (avg, _, _) = t.texel(0, i % 16, i / 16);
        let b = i as u8;
        assert_eq!(avg.x.to_bits(), reference(b), "byte {b}");
        assert_eq!(avg.y.to_bits(), reference(b.wrapping_add(85)));
        assert_eq!(avg.z.to_bits(), reference(b.wrapping_add(170)));
        assert_eq!(avg.w.to_bits(), (b as f32 / 255.0).to_bits());
    }
}

#[test]
fn bilinear_range_holds_every_sample_and_is_tight_on_small_rectangles() {
    use glam::DVec2;
    let mut rng = Rng(0x51ce_7e11);
    for (w, h) in [(37u32, 19u32), (16, 16), (1, 7), (64, 3)] {
        let px: Vec<u8> = (0..w * h * 4).map(|_| rng.next() as u8).collect();
        for wrap in [Wrap::Repeat, Wrap::MirroredRepeat, Wrap::ClampToEdge] {
            let t = Texture::from_rgba8(w, h, &px, true, wrap, wrap).unwrap();
            for _ in 0..300 {
                let size = match rng.index(3) {
                    0 => 1.5,
                    1 => 0.1,
                    _ => 0.5 / w.max(h) as f64,
                };
                let a = DVec2::new(rng.unit() as f64 * 4.0 - 2.0, rng.unit() as f64 * 4.0 - 2.0);
                let b = a + DVec2::new(rng.unit() as f64, rng.unit() as f64) * size;
                let (mn, mx) = t.bilinear_range(a, b);
                assert_eq!(t.bilinear_range(b, a), (mn, mx));
                let (mut smn, mut smx) = (Vec4::INFINITY, Vec4::NEG_INFINITY);
                for y in 0..=8 {
                    for x in 0..=8 {
                        let uv = a + (b - a) * DVec2::new(x as f64, y as f64) / 8.0;
                        let v = t.sample(uv.as_vec2(), 0.0);
                        smn = smn.min(v);
                        smx = smx.max(v);
                    }
                }
                let eps = Vec4::splat(1e-4);
                assert!(
                    (mn - eps).cmple(smn).all() && (mx + eps).cmpge(smx).all(),
                    "{w}x{h} {wrap:?}: {a}..{b}: samples {smn}..{smx} outside {mn}..{mx}"
                );
                // Within a texel the range is the samples' (up to the grid missing the corners
                // of the parts between texel centres by a fraction of a cell).
                if ((b - a) * DVec2::new(w as f64, h as f64)).max_element() < 0.5 {
                    let tight = Vec4::splat(0.06);
                    assert!(
                        (smn - mn).cmple(tight).all() && (mx - smx).cmple(tight).all(),
                        "{w}x{h} {wrap:?}: {a}..{b}: {mn}..{mx} against samples {smn}..{smx}"
                    );
                }
            }
        }
    }
    // A rectangle that ends on a texel centre does not read the texel beyond it.
    let px = [[10, 10, 10, 255], [10, 10, 10, 255], [200, 200, 200, 255]];
    let t = linear_texture(3, 1, &px, Wrap::ClampToEdge);
    let r = |hi: f64| {
        t.bilinear_range(DVec2::new(0.1, 0.5), DVec2::new(hi, 0.5))
            .1
            .x
    };
    assert_eq!(r(1.5 / 3.0), 10.0 / 255.0);
    assert!(r(1.6 / 3.0) > 10.0 / 255.0);
}

/// The box filter against a brute-force area integral of the bilinear reconstruction (a fine
/// grid of bilinear samples inside the polygon).
#[test]
fn box_filter_is_the_area_average_over_the_polygon() {
    use glam::DVec2;
    let mut rng = Rng(0xb0c5_f117);
    let (w, h) = (32u32, 32u32);
    let px: Vec<[u8; 4]> = (0..w * h)
        .map(|_| {
            let v = rng.next();
            [v as u8, (v >> 8) as u8, (v >> 16) as u8, 255]
        })
        .collect();
    let t = linear_texture(w, h, &px, Wrap::Repeat);
    let inside = |poly: &[DVec2], p: DVec2| {
        (0..poly.len()).all(|i| (poly[(i + 1) % poly.len()] - poly[i]).perp_dot(p - poly[i]) >= 0.0)
    };
    for _ in 0..60 {
        // A counter-clockwise triangle of up to 3 texels (level 0 is read exactly).
        let c = DVec2::new(rng.unit() as f64, rng.unit() as f64);
        let mut poly: Vec<DVec2> = (0..3)
            .map(|i| {
                let a = (i as f64 + rng.unit() as f64 * 0.5) * std::f64::consts::TAU / 3.0;
                c + DVec2::new(a.cos(), a.sin()) * (0.3 + rng.unit() as f64) * 1.2 / w as f64
            })
            .collect();
        if (poly[1] - poly[0]).perp_dot(poly[2] - poly[0]) < 0.0 {
            poly.swap(1, 2);
        }
        let f = t.box_filter(&poly);
        let (mut sum, mut n) = (Vec4::ZERO, 0.0);
        let k = 128;
        for y in -2 * k..2 * k {
            for x in -2 * k..2 * k {
                let p = c + DVec2::new(x as f64 + 0.5, y as f64 + 0.5) / (k as f64 * w as f64);
                if inside(&poly, p) {
                    sum += t.sample(p.as_vec2(), 0.0);
                    n += 1.0;
                }
            }
        }
        let brute = sum / n;
        assert!(
            (f - brute).abs().max_element() < 0.004,
            "box filter {f} against brute force {brute}"
        );
        // Inside the texels' range.
        let (lo, hi) = poly
            .iter()
            .fold((DVec2::INFINITY, DVec2::NEG_INFINITY), |(a, b), p| {
                (a.min(*p), b.max(*p))
            });
        let (mn, mx) = t.bilinear_range(lo, hi);
        assert!((f + 1e-5).cmpge(mn).all() && (f - 1e-5).cmple(mx).all());
    }
    // A tiny polygon reads the bilinear sample at its centroid; one spanning the whole
    // texture many times over reads the texture's average.
    let one = [
        DVec2::new(3.20, 5.10) / 32.0,
        DVec2::new(3.23, 5.11) / 32.0,
        DVec2::new(3.21, 5.13) / 32.0,
    ];
    let centroid = (one[0] + one[1] + one[2]) / 3.0;
    let d = t.box_filter(&one) - t.sample(centroid.as_vec2(), 0.0);
    assert!(d.abs().max_element() < 1e-4, "{d}");
    let all = [
        DVec2::new(0.0, 0.0),
        DVec2::new(40.0, 0.0),
        DVec2::new(0.0, 40.0),
    ];
    let top = t.level_count() - 1;
    assert_eq!(t.box_filter(&all), t.texel(top, 0, 0).0);
}
