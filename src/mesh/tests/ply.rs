//! Mesh input tests: PLY reader.

use super::*;

pub(super) const PLY_ASCII: &str = "ply\n\
format ascii 1.0\n\
comment made by hand\n\
element vertex 5\n\
property float x\n\
property float y\n\
property float z\n\
property float nx\n\
property float ny\n\
property float nz\n\
property float s\n\
property float t\n\
element face 2\n\
property list uchar int vertex_indices\n\
end_header\n\
0 0 0 0 0 2 0 0\n\
1 0 0 0 0 2 1 0\n\
1 1 0 0 0 2 1 1\n\
0 1 0 0 0 2 0 1\n\
5 5 5 0 0 2 0 0\n\
4 0 1 2 3\n\
3 0 1 2\n";

#[test]
fn ply_ascii() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "a.ply", PLY_ASCII);
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 3);
    assert_eq!(m.positions.len(), 5);
    assert_eq!(m.normals[0], Vec3::Z, "given normals are normalised");
    assert_eq!(m.uvs[0], Vec2::new(0.0, 1.0));
    assert_eq!(m.uvs[2], Vec2::new(1.0, 0.0));
    // The unreferenced vertex 4 does not count for the bounds.
    assert_eq!(m.bounds, (DVec3::ZERO, DVec3::new(1.0, 1.0, 0.0)));
}

/// A binary PLY with doubles, an extra face property before the list, uint indices, and an
/// extra element that must be skipped.
pub(super) fn ply_binary(big_endian: bool) -> Vec<u8> {
    let fmt = if big_endian {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    let mut out = format!(
        "ply\r\nformat {fmt} 1.0\r\nelement vertex 4\r\nproperty double x\r\nproperty double y\r\n\
         property double z\r\nproperty uchar quality\r\nelement edge 1\r\nproperty int vertex1\r\n\
         property list uchar short junk\r\nelement face 2\r\nproperty uchar flags\r\n\
         property list uchar uint vertex_indices\r\nend_header\r\n"
    )
    .into_bytes();
    let f64b = |v: f64| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    let u32b = |v: u32| {
        if big_endian {
            v.to_be_bytes()
        } else {
            v.to_le_bytes()
        }
    };
    for p in [
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [2.0, 3.0, 0.0],
        [0.0, 3.0, -1.0],
    ] {
        for c in p {
            out.extend(f64b(c));
        }
        out.push(7);
    }
    out.extend(u32b(1)); // edge vertex1 (int, same byte size)
    out.push(2);
    out.extend([0u8; 4]); // two shorts
    for face in [&[0u32, 1, 2][..], &[0, 2, 3][..]] {
        out.push(0xAA);
        out.push(face.len() as u8);
        for &i in face {
            out.extend(u32b(i));
        }
    }
    out
}

#[test]
pub(super) fn ply_binary_both_endians() {
    let dir = tempfile::tempdir().unwrap();
    for be in [false, true] {
        let p = write(dir.path(), "b.ply", ply_binary(be));
        let m = load(&p, &lenient()).unwrap();
        assert_eq!(m.triangles.len(), 2, "big endian {be}");
        assert_eq!(m.positions[2], DVec3::new(2.0, 3.0, 0.0));
        assert_eq!(
            m.bounds,
            (DVec3::new(0.0, 0.0, -1.0), DVec3::new(2.0, 3.0, 0.0))
        );
        assert!((m.normals[1] - Vec3::Z).length() < 1e-6);
    }
}

#[test]
fn ply_truncated_and_hostile_counts_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let full = ply_binary(false);
    let header_len = full.windows(10).position(|w| w == b"end_header").unwrap();
    for cut in 0..full.len() {
        let p = write(dir.path(), "t.ply", &full[..cut]);
        let r = load(&p, &lenient());
        assert!(r.is_err(), "cut at {cut} loaded");
        if cut > header_len + 12 {
            let e = r.unwrap_err().to_string();
            assert!(
                e.contains("truncated") || e.contains("cannot fit") || e.contains("no triangles"),
                "cut {cut}: {e}"
            );
        }
    }
    // A count far beyond the file size must be rejected before allocating.
    let p = write(
        dir.path(),
        "huge.ply",
        "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000000\nproperty float x\n\
         property float y\nproperty float z\nend_header\n\0\0\0\0",
    );
    assert_contains(&load_err(&p, &lenient()), "cannot fit");
    let mut huge_list =
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n\
        property float y\nproperty float z\nelement face 1\nproperty list uint int vertex_indices\n\
        end_header\n"
            .to_vec();
    huge_list.extend([0u8; 36]);
    huge_list.extend(u32::MAX.to_le_bytes());
    huge_list.extend([0u8; 8]);
    let p = write(dir.path(), "list.ply", huge_list);
    assert_contains(&load_err(&p, &lenient()), "face 0");
    // ASCII truncated in the middle of the faces.
    let cut = &PLY_ASCII[..PLY_ASCII.len() - 4];
    let p = write(dir.path(), "ta.ply", cut);
    assert_contains(&load_err(&p, &lenient()), "face 1: unexpected end of file");
    let p = write(
        dir.path(),
        "nohdr.ply",
        "ply\nformat ascii 1.0\nelement vertex 1\n",
    );
    assert_contains(&load_err(&p, &lenient()), "end_header");
}

#[test]
fn ply_invalid_values() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "r.ply",
        PLY_ASCII.replace("3 0 1 2\n", "3 0 1 7\n"),
    );
    assert_contains(
        &load_err(&p, &lenient()),
        "r.ply: face 1: vertex index 7 out of range (5 vertices)",
    );
    let p = write(
        dir.path(),
        "n.ply",
        PLY_ASCII.replace("1 0 0 0 0 2 1 0", "1 nan 0 0 0 2 1 0"),
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "n.ply: vertex 1: non-finite coordinate");
    let p = write(
        dir.path(),
        "w.ply",
        PLY_ASCII.replace("1 0 0 0 0 2 1 0", "1 zz 0 0 0 2 1 0"),
    );
    assert_contains(&load_err(&p, &lenient()), "vertex 1: invalid number");
    let p = write(
        dir.path(),
        "d.ply",
        PLY_ASCII.replace("3 0 1 2\n", "2 0 1\n"),
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!((m.triangles.len(), m.report.degenerate_skipped), (2, 1));
}
