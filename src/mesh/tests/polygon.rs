//! Mesh input tests: exact triangulation of polygons (OBJ and PLY faces with more than three
//! vertices).

use super::*;
use glam::DVec2;

/// L-shaped (6 corners), star-shaped (10) and comb-shaped (12) outlines in the xy plane,
/// counter-clockwise, with their exact areas.
fn outlines() -> Vec<(&'static str, Vec<[f64; 2]>, f64)> {
    vec![
        (
            "L",
            vec![
                [0.0, 0.0],
                [2.0, 0.0],
                [2.0, 1.0],
                [1.0, 1.0],
                [1.0, 2.0],
                [0.0, 2.0],
            ],
            3.0,
        ),
        (
            "star",
            (0..10)
                .map(|k| {
                    let r = if k % 2 == 0 { 3.0 } else { 1.0 };
                    let a = std::f64::consts::TAU * k as f64 / 10.0;
                    [r * a.cos(), r * a.sin()]
                })
                .collect(),
            // Ten triangles (centre, outer k, inner k±1): 10 * 0.5 * 3 * 1 * sin(36°).
            10.0 * 0.5 * 3.0 * (std::f64::consts::TAU / 10.0).sin(),
        ),
        (
            "comb",
            vec![
                [0.0, 0.0],
                [5.0, 0.0],
                [5.0, 3.0],
                [4.0, 3.0],
                [4.0, 1.0],
                [3.0, 1.0],
                [3.0, 3.0],
                [2.0, 3.0],
                [2.0, 1.0],
                [1.0, 1.0],
                [1.0, 3.0],
                [0.0, 3.0],
            ],
            5.0 + 3.0 * 2.0,
        ),
    ]
}

fn inside(poly: &[[f64; 2]], p: DVec2) -> bool {
    let mut c = false;
    let mut j = poly.len() - 1;
    for i in 0..poly.len() {
        let (a, b) = (DVec2::from(poly[i]), DVec2::from(poly[j]));
        if (a.y > p.y) != (b.y > p.y) && p.x < (b.x - a.x) * (p.y - a.y) / (b.y - a.y) + a.x {
            c = !c;
        }
        j = i;
    }
    c
}

/// Exact area, every triangle inside the outline (points sampled inside each triangle), every
/// triangle facing +Z like the outline, and the report counts.
fn check(m: &Mesh, poly: &[[f64; 2]], area: f64, name: &str) {
    let mut sum = 0.0;
    for t in &m.triangles {
        let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
        let n = (b - a).cross(c - a);
        assert!(n.z > 0.0, "{name}: triangle {t:?} flipped");
        sum += 0.5 * n.length();
        for (u, v) in [(0.2, 0.2), (0.6, 0.2), (0.2, 0.6), (1.0 / 3.0, 1.0 / 3.0)] {
            let p = a + (b - a) * u + (c - a) * v;
            assert!(inside(poly, p.truncate()), "{name}: {p} outside");
        }
    }
    assert!(
        (sum - area).abs() < 1e-9 * area,
        "{name}: area {sum}, expected {area}"
    );
    assert_eq!(m.report.polygons_triangulated, 1, "{name}");
    assert_eq!(m.report.polygons_nonconvex, 1, "{name}");
    assert_eq!(m.report.polygons_fallback, 0, "{name}");
    assert!(
        m.report.warnings.is_empty(),
        "{name}: {:?}",
        m.report.warnings
    );
}

#[test]
fn obj_nonconvex_faces_keep_their_area_and_stay_inside() {
    let dir = tempfile::tempdir().unwrap();
    for (name, poly, area) in outlines() {
        let mut obj = String::new();
        for [x, y] in &poly {
            obj += &format!("v {x} {y} 0\n");
        }
        obj += "f";
        for k in 1..=poly.len() {
            obj += &format!(" {k}");
        }
        obj += "\n";
        let m = load(&write(dir.path(), &format!("{name}.obj"), obj), &lenient()).unwrap();
        assert_eq!(m.triangles.len(), poly.len() - 2, "{name}");
        check(&m, &poly, area, name);
    }
}

#[test]
fn ply_nonconvex_faces_keep_their_area_and_stay_inside() {
    let dir = tempfile::tempdir().unwrap();
    for (name, poly, area) in outlines() {
        let mut ply = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\n\
             property double z\nelement face 1\nproperty list uchar int vertex_indices\n\
             end_header\n",
            poly.len()
        );
        for [x, y] in &poly {
            ply += &format!("{x} {y} 0\n");
        }
        ply += &format!("{}", poly.len());
        for k in 0..poly.len() {
            ply += &format!(" {k}");
        }
        ply += "\n";
        let m = load(&write(dir.path(), &format!("{name}.ply"), ply), &lenient()).unwrap();
        check(&m, &poly, area, name);
    }
}

#[test]
fn tilted_and_clockwise_polygons_keep_their_winding() {
    // The L outline rotated out of the xy plane, once as given and once reversed: the triangles
    // face the way the polygon's vertex order says (its Newell normal).
    let dir = tempfile::tempdir().unwrap();
    let (_, poly, area) = outlines().remove(0);
    let rot = glam::DQuat::from_euler(glam::EulerRot::XYZ, 0.7, -0.4, 0.2);
    let pts: Vec<DVec3> = poly
        .iter()
        .map(|&[x, y]| rot * DVec3::new(x, y, 0.0) + DVec3::new(100.0, -50.0, 7.0))
        .collect();
    for reversed in [false, true] {
        let mut obj: String = pts
            .iter()
            .map(|p| format!("v {} {} {}\n", p.x, p.y, p.z))
            .collect();
        let mut order: Vec<usize> = (1..=pts.len()).collect();
        if reversed {
            order.reverse();
        }
        obj += &format!(
            "f {}\n",
            order
                .iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join(" ")
        );
        let m = load(&write(dir.path(), "tilted.obj", obj), &lenient()).unwrap();
        let want = rot * DVec3::Z * if reversed { -1.0 } else { 1.0 };
        let mut sum = 0.0;
        for t in &m.triangles {
            let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
            let n = (b - a).cross(c - a);
            assert!(n.normalize().dot(want) > 0.999, "reversed {reversed}");
            sum += 0.5 * n.length();
        }
        assert!((sum - area).abs() < 1e-9, "area {sum}");
        assert_eq!(m.report.polygons_nonconvex, 1);
    }
}

#[test]
fn non_planar_quad_still_triangulates() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "warped.obj",
        "v 0 0 0\nv 1 0 0.3\nv 1 1 0\nv 0 1 0.3\nf 1 2 3 4\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 2);
    // Both triangles together use all four corners, none repeated beyond the shared diagonal.
    let mut used: Vec<u32> = m.triangles.iter().flat_map(|t| t.v).collect();
    used.sort();
    used.dedup();
    assert_eq!(used.len(), 4);
    assert_eq!(m.report.polygons_triangulated, 1);
    assert_eq!(m.report.polygons_fallback, 0);
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
}

#[test]
fn convex_polygons_keep_the_fan() {
    // A convex hexagon: the same triangles as the fan from its first corner (as before).
    let dir = tempfile::tempdir().unwrap();
    let mut obj = String::new();
    for k in 0..6 {
        let a = std::f64::consts::TAU * k as f64 / 6.0;
        obj += &format!("v {} {} 0\n", a.cos(), a.sin());
    }
    obj += "f 1 2 3 4 5 6\n";
    let m = load(&write(dir.path(), "hex.obj", obj), &lenient()).unwrap();
    let tris: Vec<[DVec3; 3]> = m
        .triangles
        .iter()
        .map(|t| t.v.map(|k| m.positions[k as usize]))
        .collect();
    let corner = |k: usize| {
        let a = std::f64::consts::TAU * k as f64 / 6.0;
        DVec3::new(a.cos(), a.sin(), 0.0)
    };
    let want: Vec<[DVec3; 3]> = (1..5)
        .map(|k| [corner(0), corner(k), corner(k + 1)])
        .collect();
    for (t, w) in tris.iter().zip(&want) {
        for i in 0..3 {
            assert!((t[i] - w[i]).length() < 1e-12, "{tris:?}");
        }
    }
    assert_eq!(m.report.polygons_triangulated, 1);
    assert_eq!(m.report.polygons_nonconvex, 0);
}

#[test]
fn self_intersecting_and_degenerate_polygons_warn_and_fall_back_to_the_fan() {
    let dir = tempfile::tempdir().unwrap();
    // A bow tie (edges 1-2 and 3-4 cross) and a pentagram (convex turns, but it winds twice).
    let mut obj = String::from("v 0 0 0\nv 2 2 0\nv 2 0 0\nv 0 1 0\nf 1 2 3 4\n");
    for k in 0..5 {
        let a = std::f64::consts::TAU * (2 * k) as f64 / 5.0;
        obj += &format!("v {} {} 1\n", a.cos(), a.sin());
    }
    obj += "f 5 6 7 8 9\n";
    // All corners on one line: zero Newell normal.
    obj += "v 0 0 2\nv 1 0 2\nv 2 0 2\nv 3 0 2\nf 10 11 12 13\n";
    // A quad with one corner repeated is a triangle, not a bad polygon.
    obj += "v 0 0 3\nv 1 0 3\nv 0 1 3\nf 14 15 16 16\n";
    let m = load(&write(dir.path(), "bad.obj", obj), &lenient()).unwrap();
    assert_eq!(m.report.polygons_triangulated, 3);
    assert_eq!(m.report.polygons_fallback, 3);
    assert_eq!(m.report.warnings.len(), 3, "{:?}", m.report.warnings);
    for w in &m.report.warnings {
        assert_contains(w, "as a fan from its first vertex");
    }
    assert_contains(
        &m.report.warnings[0],
        "face 1: 4 vertices, self-intersecting",
    );
    assert_contains(&m.report.warnings[2], "degenerate");
    // Bow tie: 2 fan triangles; pentagram: 3; the collinear quad's fan is all degenerate; the
    // repeated-corner quad is one triangle.
    assert_eq!(m.triangles.len(), 2 + 3 + 1);
    assert_eq!(m.report.degenerate_skipped, 2);
}
