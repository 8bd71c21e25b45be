//! `esvo::compare`: FLIP/PSNR of PNGs, statistics of aux EXRs, thresholds and errors.

use std::path::{Path, PathBuf};

use esvo::compare::{self, percentile, AuxKind, CompareError, Thresholds};
use exr::prelude::*;

fn pattern(w: u32, h: u32, shift: u32, noise: u32) -> image::RgbImage {
    let mut seed = 12345u32;
    image::RgbImage::from_fn(w, h, |x, y| {
        let x = x + shift;
        seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let n = ((seed >> 16) % (2 * noise + 1)) as i32 - noise as i32;
        let c = |v: u32| (v as i32 + n).clamp(0, 255) as u8;
        let check = if (x / 6 + y / 6).is_multiple_of(2) {
            200
        } else {
            40
        };
        image::Rgb([c(check), c(x * 255 / (w + 8)), c(y * 255 / h)])
    })
}

fn save(dir: &Path, name: &str, img: &image::RgbImage) -> PathBuf {
    let p = dir.join(name);
    img.save(&p).unwrap();
    p
}

#[test]
fn identical_images_have_zero_error_and_pass() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(dir.path(), "a.png", &pattern(64, 48, 0, 0));
    let b = save(dir.path(), "b.png", &pattern(64, 48, 0, 0));
    let d = compare::diff_png(&a, &b).unwrap();
    assert_eq!((d.width, d.height), (64, 48));
    assert_eq!(d.flip_mean, 0.0);
    assert_eq!(d.flip_max, 0.0);
    assert_eq!(d.psnr, f64::INFINITY);
    let json = serde_json::to_value(&d).unwrap();
    assert!(json["psnr"].is_null());
    assert_eq!(json["flip_p99"], 0.0);
    let t = Thresholds {
        max_flip_mean: Some(0.01),
        max_flip_p99: Some(0.05),
        ..Default::default()
    };
    assert!(t.check(Some(&d), None));
    assert!(Thresholds::default().check(None, None));
    // A criterion without the data to check it fails.
    let t = Thresholds {
        max_depth_error: Some(0.1),
        ..t
    };
    assert!(!t.check(Some(&d), None));
    assert_eq!(t.failures(Some(&d), None).len(), 1);
}

#[test]
fn shifted_and_noisy_images_have_larger_errors() {
    let dir = tempfile::tempdir().unwrap();
    let r = save(dir.path(), "ref.png", &pattern(64, 48, 0, 0));
    let little = save(dir.path(), "little.png", &pattern(64, 48, 0, 3));
    let noisy = save(dir.path(), "noisy.png", &pattern(64, 48, 0, 40));
    let shifted = save(dir.path(), "shifted.png", &pattern(64, 48, 2, 0));
    let dl = compare::diff_png(&little, &r).unwrap();
    let dn = compare::diff_png(&noisy, &r).unwrap();
    let ds = compare::diff_png(&shifted, &r).unwrap();
    for d in [&dl, &dn, &ds] {
        assert!(d.flip_mean > 0.0 && d.psnr.is_finite());
        assert!(d.flip_p50 <= d.flip_p90 && d.flip_p90 <= d.flip_p99 && d.flip_p99 <= d.flip_max);
        assert!(d.flip_max <= 1.0);
        assert_eq!(d.flip_map.len(), 64 * 48);
    }
    assert!(dn.flip_mean > dl.flip_mean);
    assert!(dn.psnr < dl.psnr);
    assert!(ds.flip_mean > 0.05, "{}", ds.flip_mean);
    let t = Thresholds {
        max_flip_mean: Some(0.05),
        ..Default::default()
    };
    assert!(!t.check(Some(&ds), None));
    let failures = t.failures(Some(&ds), None);
    assert!(failures[0].starts_with("flip_mean"), "{failures:?}");

    let heat = dir.path().join("heat.png");
    ds.write_heatmap(&heat).unwrap();
    let img = image::open(&heat).unwrap().into_rgb8();
    assert_eq!(img.dimensions(), (64, 48));
    assert_eq!(img.as_raw(), &ds.heatmap);
    // Magma: zero error is (near) black, the largest error is bright.
    let dz = compare::diff_png(&r, &r).unwrap();
    let px = &dz.heatmap[..3];
    assert!(px.iter().all(|&c| c < 20), "{px:?}");
    let imax = ds
        .flip_map
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap()
        .0;
    let bright = &ds.heatmap[3 * imax..3 * imax + 3];
    assert!(
        bright.iter().map(|&c| c as u32).sum::<u32>() > 200,
        "{bright:?}"
    );
}

#[test]
fn psnr_of_a_known_error() {
    let dir = tempfile::tempdir().unwrap();
    let a = image::RgbImage::from_pixel(16, 16, image::Rgb([100, 100, 100]));
    let b = image::RgbImage::from_pixel(16, 16, image::Rgb([110, 100, 100]));
    let (pa, pb) = (save(dir.path(), "a.png", &a), save(dir.path(), "b.png", &b));
    let d = compare::diff_png(&pa, &pb).unwrap();
    // MSE = 100 / 3 per channel.
    let expected = 10.0 * (255.0f64 * 255.0 / (100.0 / 3.0)).log10();
    assert!((d.psnr - expected).abs() < 1e-9, "{} vs {expected}", d.psnr);
}

#[test]
fn png_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let a = save(dir.path(), "a.png", &pattern(64, 48, 0, 0));
    let small = save(dir.path(), "small.png", &pattern(32, 48, 0, 0));
    let missing = dir.path().join("missing.png");
    let e = compare::diff_png(&a, &small).unwrap_err();
    assert!(matches!(e, CompareError::Size { .. }));
    let msg = e.to_string();
    assert!(msg.contains("a.png") && msg.contains("small.png") && msg.contains("32x48"));
    let e = compare::diff_png(&a, &missing).unwrap_err();
    assert!(matches!(e, CompareError::Read { .. }));
    assert!(e.to_string().contains("missing.png"), "{e}");
    let garbage = dir.path().join("garbage.png");
    std::fs::write(&garbage, b"not a png").unwrap();
    let e = compare::diff_png(&garbage, &a).unwrap_err();
    assert!(e.to_string().contains("garbage.png"), "{e}");
}

/// An id channel's name and values, with `voxel.child` values for voxel aux files.
type Ids = (&'static str, Vec<u32>, Option<Vec<u32>>);

struct AuxData {
    z: Vec<f32>,
    n: [Vec<f32>; 3],
    ids: Option<Ids>,
}

fn write_exr(path: &Path, w: usize, h: usize, d: AuxData) {
    let mut ch = vec![
        AnyChannel::new("Z", FlatSamples::F32(d.z)),
        AnyChannel::new("N.X", FlatSamples::F32(d.n[0].clone())),
        AnyChannel::new("N.Y", FlatSamples::F32(d.n[1].clone())),
        AnyChannel::new("N.Z", FlatSamples::F32(d.n[2].clone())),
    ];
    if let Some((name, a, b)) = d.ids {
        ch.push(AnyChannel::new(name, FlatSamples::U32(a)));
        if let Some(b) = b {
            ch.push(AnyChannel::new("voxel.child", FlatSamples::U32(b)));
        }
    }
    let layer = Layer::new(
        (w, h),
        LayerAttributes::named("aux"),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(ch)),
    );
    Image::from_layer(layer).write().to_file(path).unwrap();
}

/// 100×10 pixels. B (reference): Z = 2 except 50 misses (pixels 0..50). A: misses at 50..80
/// (B hits there), hits at 0..20 (B misses there), misses at 20..50 like B; over the 920
/// pixels both hit, Z = 2.02 on even pixels and 2.04 on odd ones; normals rotated by 10°;
/// every 4th pixel in a different voxel.
fn aux_pair(dir: &Path, voxel: bool) -> (PathBuf, PathBuf) {
    let n = 1000;
    let mut zb = vec![2.0f32; n];
    zb[..50].fill(f32::INFINITY);
    let za: Vec<f32> = (0..n)
        .map(|i| {
            if i < 20 {
                3.0
            } else if i < 80 {
                f32::INFINITY
            } else if i % 2 == 0 {
                2.02
            } else {
                2.04
            }
        })
        .collect();
    let a10 = 10f32.to_radians();
    let nb = [vec![0.0; n], vec![0.0; n], vec![1.0; n]];
    let na = [vec![a10.sin(); n], vec![0.0; n], vec![a10.cos(); n]];
    let node_b: Vec<u32> = (0..n as u32).collect();
    let node_a: Vec<u32> = (0..n as u32)
        .map(|i| if i % 4 == 0 { i + 7 } else { i })
        .collect();
    let child = vec![3u32; n];
    let (ia, ib) = if voxel {
        (
            Some(("voxel.node", node_a, Some(child.clone()))),
            Some(("voxel.node", node_b, Some(child))),
        )
    } else {
        (
            Some(("triangle", node_a, None)),
            Some(("triangle", node_b, None)),
        )
    };
    let (pa, pb) = (dir.join("a.exr"), dir.join("b.exr"));
    write_exr(
        &pa,
        100,
        10,
        AuxData {
            z: za,
            n: na,
            ids: ia,
        },
    );
    write_exr(
        &pb,
        100,
        10,
        AuxData {
            z: zb,
            n: nb,
            ids: ib,
        },
    );
    (pa, pb)
}

#[test]
fn aux_statistics_match_the_construction() {
    for voxel in [true, false] {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = aux_pair(dir.path(), voxel);
        let d = compare::diff_aux(&a, &b, Some(0.01)).unwrap();
        assert_eq!((d.width, d.height, d.pixels), (100, 10, 1000));
        assert_eq!((d.hits_a, d.hits_b, d.both_hit), (20 + 920, 950, 920));
        assert!((d.hit_mismatch - 0.05).abs() < 1e-12);
        assert!(
            (d.depth_error_p50 - 0.01).abs() < 1e-6,
            "{}",
            d.depth_error_p50
        );
        assert!((d.depth_error_p99 - 0.02).abs() < 1e-6);
        assert!((d.depth_error_max - 0.02).abs() < 1e-6);
        assert!((d.depth_error_mean - 0.015).abs() < 1e-6);
        assert!((d.depth_voxels_p50.unwrap() - 2.0).abs() < 1e-4);
        assert!((d.depth_voxels_max.unwrap() - 4.0).abs() < 1e-4);
        for v in [d.normal_error_p50, d.normal_error_p99, d.normal_error_max] {
            assert!((v.unwrap() - 10.0).abs() < 1e-4, "{v:?}");
        }
        if voxel {
            assert_eq!((d.kind_a, d.kind_b), (AuxKind::Voxel, AuxKind::Voxel));
            assert!((d.same_voxel.unwrap() - 0.75).abs() < 1e-12);
            assert_eq!(d.same_triangle, None);
        } else {
            assert_eq!((d.kind_a, d.kind_b), (AuxKind::Triangle, AuxKind::Triangle));
            assert_eq!(d.same_voxel, None);
            assert!((d.same_triangle.unwrap() - 0.75).abs() < 1e-12);
        }
        let json = serde_json::to_value(&d).unwrap();
        for k in [
            "hit_mismatch",
            "depth_error_p50",
            "depth_error_p99",
            "same_voxel",
        ] {
            assert!(json.get(k).is_some(), "{k}");
        }
        let no_leaf = compare::diff_aux(&a, &b, None).unwrap();
        assert_eq!(no_leaf.depth_voxels_p99, None);

        let t = Thresholds {
            max_hit_mismatch: Some(0.06),
            max_depth_error: Some(0.025),
            ..Default::default()
        };
        assert!(t.check(None, Some(&d)));
        let t = Thresholds {
            max_hit_mismatch: Some(0.04),
            max_depth_error: Some(0.015),
            ..t
        };
        assert_eq!(t.failures(None, Some(&d)).len(), 2);
        // Identical files.
        let same = compare::diff_aux(&b, &b, Some(0.01)).unwrap();
        assert_eq!(same.hit_mismatch, 0.0);
        assert_eq!(same.depth_error_max, 0.0);
        assert_eq!(same.normal_error_max, Some(0.0));
    }
}

#[test]
fn aux_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = aux_pair(dir.path(), true);
    let small = dir.path().join("small.exr");
    write_exr(
        &small,
        10,
        10,
        AuxData {
            z: vec![1.0; 100],
            n: [vec![0.0; 100], vec![0.0; 100], vec![1.0; 100]],
            ids: None,
        },
    );
    let e = compare::diff_aux(&a, &small, None).unwrap_err();
    assert!(matches!(e, CompareError::Size { .. }), "{e}");
    assert!(e.to_string().contains("small.exr"));
    let missing = dir.path().join("nope.exr");
    let e = compare::diff_aux(&missing, &a, None).unwrap_err();
    assert!(matches!(e, CompareError::Read { .. }));
    assert!(e.to_string().contains("nope.exr"), "{e}");
    let png = dir.path().join("p.png");
    pattern(8, 8, 0, 0).save(&png).unwrap();
    let e = compare::diff_aux(&png, &a, None).unwrap_err();
    assert!(e.to_string().contains("p.png"), "{e}");
    // No Z channel.
    let noz = dir.path().join("noz.exr");
    let layer = Layer::new(
        (4, 4),
        LayerAttributes::named("aux"),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(SmallVec::from_vec(vec![AnyChannel::new(
            "Y",
            FlatSamples::F32(vec![0.5; 16]),
        )])),
    );
    Image::from_layer(layer).write().to_file(&noz).unwrap();
    let e = compare::diff_aux(&noz, &noz, None).unwrap_err();
    assert!(matches!(e, CompareError::Format { .. }));
    assert!(e.to_string().contains("noz.exr") && e.to_string().contains('Z'));
    let kind = compare::diff_aux(&small, &small, None).unwrap();
    assert_eq!(kind.kind_a, AuxKind::Other);
    assert_eq!(kind.same_voxel, None);
}

#[test]
fn percentiles_are_nearest_rank() {
    let v: Vec<f64> = (1..=100).map(|i| i as f64).collect();
    assert_eq!(percentile(&v, 0.5), 50.0);
    assert_eq!(percentile(&v, 0.99), 99.0);
    assert_eq!(percentile(&v, 1.0), 100.0);
    assert_eq!(percentile(&v, 0.0), 1.0);
    assert_eq!(percentile(&[], 0.5), 0.0);
}
