//! Mesh input tests: the shared scenes (skipped with a note when absent, unless CI=true).

use super::*;

fn scenes_dir() -> Option<PathBuf> {
    let candidates: Vec<PathBuf> = match std::env::var_os("ESVO_SCENES") {
        Some(p) => vec![PathBuf::from(p)],
        None => vec![
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/scenes"),
            PathBuf::from("/work/shared/scenes"),
        ],
    };
    let found = candidates.iter().find(|p| p.is_dir()).cloned();
    if found.is_none() {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(
            !ci,
            "scene folder not found (tried {candidates:?}) and CI=true"
        );
        eprintln!("note: scene folder not found (tried {candidates:?}); scene test skipped");
    }
    found
}

/// Loads a scene and checks its triangle count (loaded + skipped degenerates) and bounds
/// against scenes/README.md. Returns `None` when the scenes are not available.
fn check_scene(rel: &str, triangles: usize, lo: [f32; 3], hi: [f32; 3]) -> Option<Mesh> {
    check_scene_bounds(rel, triangles, Some((lo, hi)))
}

fn check_scene_bounds(
    rel: &str,
    triangles: usize,
    bounds: Option<([f32; 3], [f32; 3])>,
) -> Option<Mesh> {
    let path = scenes_dir()?.join(rel);
    if !path.is_file() {
        let ci = std::env::var("CI").is_ok_and(|v| v == "true");
        assert!(!ci, "{} missing and CI=true", path.display());
        eprintln!("note: {} missing; skipped", path.display());
        return None;
    }
    let start = Instant::now();
    let m = load(&path, &lenient()).unwrap_or_else(|e| panic!("{e}"));
    let secs = start.elapsed().as_secs_f64();
    println!(
        "{rel}: {:.3} s, {} triangles + {} degenerate skipped, {} vertices, {} materials, {} textures, bounds {:?}, {} warnings",
        secs,
        m.triangles.len(),
        m.report.degenerate_skipped,
        m.positions.len(),
        m.materials.len(),
        m.textures.len(),
        m.bounds,
        m.report.warnings.len()
    );
    for w in &m.report.warnings {
        println!("  warning: {w}");
    }
    assert_eq!(
        m.triangles.len() + m.report.degenerate_skipped,
        triangles,
        "{rel}"
    );
    if let Some((lo, hi)) = bounds {
        let (lo, hi) = (
            Vec3::from_array(lo).as_dvec3(),
            Vec3::from_array(hi).as_dvec3(),
        );
        let tol = 0.002 * (hi - lo).length() + 0.006;
        assert!(
            (m.bounds.0 - lo).abs().max_element() < tol
                && (m.bounds.1 - hi).abs().max_element() < tol,
            "{rel}: bounds {:?} vs {lo}..{hi}",
            m.bounds
        );
    }
    assert!(m.bounds.0.cmple(m.bounds.1).all());
    assert!(m.normals.iter().all(|n| (n.length() - 1.0).abs() < 1e-3));
    assert!(m
        .triangles
        .iter()
        .all(|t| (t.material as usize) < m.materials.len()));
    Some(m)
}

#[test]
fn scene_sibenik() {
    let Some(m) = check_scene(
        "sibenik/sibenik.obj",
        73_564,
        [-20.141, -15.312, -8.497],
        [20.141, 15.300, 8.497],
    ) else {
        return;
    };
    assert_eq!(m.materials.len(), 16, "16 in the MTL");
    let mut used: Vec<u32> = m.triangles.iter().map(|t| t.material).collect();
    used.sort();
    used.dedup();
    assert_eq!(used.len(), 14, "14 used, as in the README");
    assert_eq!(
        m.textures.len(),
        3,
        "3 colour textures (bump maps are read for displacement only)"
    );
    let opts = LoadOptions {
        height_maps: true,
        ..strict()
    };
    let d = load(&scenes_dir().unwrap().join("sibenik/sibenik.obj"), &opts).unwrap();
    assert_eq!(d.textures.len(), 5, "and 2 bump maps as height maps");
    let bumped: Vec<&str> = d
        .materials
        .iter()
        .filter(|x| x.height.is_some())
        .map(|x| x.name.as_str())
        .collect();
    assert_eq!(
        bumped,
        [
            "kamen_zid",
            "pod",
            "pod_rub",
            "kamen_zid_prozor",
            "zid_vani"
        ]
    );
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
    assert!(m.has_color_variation());
}

#[test]
fn scene_sponza_dabrovic() {
    let Some(m) = check_scene(
        "sponza-dabrovic/sponza.obj",
        66_445,
        [-17.403, -0.907, -7.798],
        [17.417, 15.653, 7.801],
    ) else {
        return;
    };
    assert_eq!(m.materials.len(), 19);
    assert_eq!(m.textures.len(), 10);
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
    // Textured materials really sample texture colours.
    let textured = m
        .materials
        .iter()
        .position(|x| x.texture.is_some())
        .unwrap() as u32;
    let c = m.sample_color(textured, Vec2::new(0.3, 0.6), 0.01);
    assert!(c.is_finite() && c.max_element() <= 1.0 && c.truncate().max_element() > 0.0);
}

#[test]
fn scene_conference() {
    let Some(m) = check_scene(
        "conference/conference.obj",
        331_179,
        [-1020.13, -2.79, -1055.66],
        [1685.81, 650.29, 668.49],
    ) else {
        return;
    };
    assert!(!m.has_color_variation());
    assert!(m.uvs.iter().all(|uv| *uv == Vec2::ZERO));
}

#[test]
fn scene_cornell_box_original() {
    let Some(m) = check_scene(
        "cornell-box/CornellBox-Original.obj",
        36,
        [-1.02, 0.00, -1.04],
        [1.00, 1.99, 0.99],
    ) else {
        return;
    };
    assert!(m.materials.len() >= 6);
    assert!(m.has_color_variation(), "red and green walls");
}

#[test]
fn scene_stanford_dragon_ply() {
    check_scene(
        "stanford-dragon/dragon-200k.ply",
        200_000,
        [-213.05, -248.31, -147.41],
        [213.02, 248.28, 147.39],
    );
}

#[test]
fn scene_spot_with_external_texture() {
    let Some(mut m) = check_scene(
        "spot/spot_triangulated.obj",
        5_856,
        [-0.472, -0.737, -0.669],
        [0.472, 0.954, 1.049],
    ) else {
        return;
    };
    assert!(!m.has_color_variation());
    // No MTL: the caller applies the texture to the UVs itself.
    let dir = scenes_dir().unwrap().join("spot");
    let tex = Texture::load(&dir.join("spot_texture.png")).unwrap();
    assert_eq!((tex.width, tex.height), (1024, 1024));
    assert_eq!(tex.level_count(), 11);
    m.textures.push(tex);
    m.materials[0].texture = Some(0);
    assert!(m.has_color_variation());
    let mut distinct = Vec::new();
    for t in m.triangles.iter().step_by(97) {
        let uv = m.uvs[t.v[0] as usize];
        let c = m.sample_color(t.material, uv, 1.0 / 1024.0);
        assert!(c.is_finite() && c.w == 1.0);
        distinct.push((c.x * 255.0) as u32);
    }
    distinct.sort();
    distinct.dedup();
    assert!(distinct.len() > 3, "texture varies over the cow");
}

#[test]
fn scene_damaged_helmet() {
    let Some(m) = check_scene(
        "damaged-helmet/DamagedHelmet.gltf",
        15_452,
        [-0.945, -0.901, -1.000],
        [0.945, 0.901, 1.000],
    ) else {
        return;
    };
    assert_eq!(m.textures.len(), 1, "only the albedo is decoded");
    assert_eq!((m.textures[0].width, m.textures[0].height), (2048, 2048));
    assert!(m.has_color_variation());
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
}

#[test]
fn scene_flight_helmet() {
    let Some(m) = check_scene(
        "flight-helmet/FlightHelmet.gltf",
        94_722,
        [-0.204, 0.000, -0.172],
        [0.163, 0.716, 0.200],
    ) else {
        return;
    };
    assert_eq!(m.materials.len(), 6);
    assert_eq!(m.textures.len(), 5);
}

#[test]
fn scene_other_objs() {
    let with_bounds: [(&str, usize, [f32; 3], [f32; 3]); 3] = [
        (
            "stanford-bunny/stanford-bunny.obj",
            69_451,
            [-0.095, 0.033, -0.062],
            [0.061, 0.187, 0.059],
        ),
        (
            "stanford-happy-buddha/happy-buddha-100k.obj",
            100_000,
            [-2.042, 0.000, -2.044],
            [2.042, 9.934, 2.044],
        ),
        (
            "utah-teapot/teapot.obj",
            6_320,
            [-3.000, 0.000, -2.000],
            [3.434, 3.150, 2.000],
        ),
    ];
    for (rel, n, lo, hi) in with_bounds {
        check_scene(rel, n, lo, hi);
    }
    // The README gives bounds for the original Cornell box only.
    for (rel, n) in [
        ("cornell-box/CornellBox-Sphere.obj", 2_188),
        ("cornell-box/CornellBox-Water.obj", 7_088),
        ("cornell-box/CornellBox-Glossy.obj", 1_112),
        ("cornell-box/CornellBox-Mirror.obj", 36),
        ("cornell-box/CornellBox-Empty-CO.obj", 12),
    ] {
        check_scene_bounds(rel, n, None);
    }
}
