//! Tests of the mesh input layer: synthetic files written to a temp dir, texture sampling, and
//! the shared scenes (skipped with a note when the scene folder is absent, unless `CI=true`).

use super::*;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

// ---------------------------------------------------------------------------------------------
// helpers

fn write(dir: &Path, name: &str, content: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    fs::write(&p, content).unwrap();
    p
}

fn lenient() -> LoadOptions {
    LoadOptions { strict: false }
}

fn strict() -> LoadOptions {
    LoadOptions { strict: true }
}

fn load_err(path: &Path, opts: &LoadOptions) -> String {
    match load(path, opts) {
        Ok(m) => panic!("expected an error loading {}, got {m:?}", path.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_contains(haystack: &str, needle: &str) {
    assert!(
        haystack.contains(needle),
        "expected {needle:?} in {haystack:?}"
    );
}

fn write_png(path: &Path, w: u32, h: u32, px: &[[u8; 4]]) {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    let mut img = image::RgbaImage::new(w, h);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = image::Rgba(px[i]);
    }
    img.save(path).unwrap();
}

fn png_bytes(w: u32, h: u32, px: &[[u8; 4]]) -> Vec<u8> {
    let mut img = image::RgbaImage::new(w, h);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = image::Rgba(px[i]);
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn base64(data: &[u8]) -> String {
    const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

/// Deterministic pseudo-random numbers (xorshift).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn f32(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

// ---------------------------------------------------------------------------------------------
// OBJ

#[test]
fn obj_quad_and_ngon_are_triangulated() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "shapes.obj",
        "# quad + pentagon\n\
         v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n\
         v 2 0 0\nv 3 0 0\nv 3.5 1 0\nv 2.5 2 0\nv 1.5 1 0\n\
         vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n\
         f 1/1 2/2 3/3 4/4\n\
         f 5 6 7 8 9\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 2 + 3);
    assert_eq!(m.report.degenerate_skipped, 0);
    assert_eq!(m.materials.len(), 1, "a default material");
    assert_eq!(m.materials[0].base_color, Vec4::ONE);
    assert!(!m.has_color_variation());
    for n in &m.normals {
        assert!((*n - Vec3::Z).length() < 1e-5, "normal {n}");
    }
    // OBJ's bottom-left v becomes top-left: vt (0 0) -> uv (0 1).
    let i = m.positions.iter().position(|p| *p == Vec3::ZERO).unwrap();
    assert_eq!(m.uvs[i], Vec2::new(0.0, 1.0));
    let j = m
        .positions
        .iter()
        .position(|p| *p == Vec3::new(1.0, 1.0, 0.0))
        .unwrap();
    assert_eq!(m.uvs[j], Vec2::new(1.0, 0.0));
    assert_eq!(m.bounds, (Vec3::ZERO, Vec3::new(3.5, 2.0, 0.0)));
    // Area is preserved by the triangulation: 1 (quad) + pentagon.
    let area: f32 = m
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
            0.5 * (b - a).cross(c - a).length()
        })
        .sum();
    let pentagon = {
        let pts = [
            (2.0f32, 0.0f32),
            (3.0, 0.0),
            (3.5, 1.0),
            (2.5, 2.0),
            (1.5, 1.0),
        ];
        let mut s = 0.0;
        for k in 0..5 {
            let (x0, y0) = pts[k];
            let (x1, y1) = pts[(k + 1) % 5];
            s += x0 * y1 - x1 * y0;
        }
        0.5 * s
    };
    assert!((area - (1.0 + pentagon)).abs() < 1e-5);
}

#[test]
fn obj_smooth_normals_from_shared_vertices() {
    let dir = tempfile::tempdir().unwrap();
    // Two faces of a roof sharing an edge, split symmetrically so that every ridge vertex has
    // the same triangle area on both sides: the shared vertices get the average normal.
    let p = write(
        dir.path(),
        "roof.obj",
        "v 0 0 0\nv 0 0 1\nv 1 1 0\nv 1 1 1\nv 2 0 0\nv 2 0 1\n\
         f 1 2 4\nf 1 4 3\nf 4 6 5\nf 4 5 3\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 4);
    let ridge = m
        .positions
        .iter()
        .position(|p| *p == Vec3::new(1.0, 1.0, 0.0))
        .unwrap();
    assert!(
        (m.normals[ridge] - Vec3::Y).length() < 1e-5,
        "{}",
        m.normals[ridge]
    );
    let eave = m.positions.iter().position(|p| *p == Vec3::ZERO).unwrap();
    let expect = Vec3::new(-1.0, 1.0, 0.0).normalize();
    assert!(
        (m.normals[eave] - expect).length() < 1e-5,
        "{}",
        m.normals[eave]
    );
}

#[test]
fn obj_missing_texture_warns_or_errors_when_strict() {
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "scene.mtl",
        "newmtl red\nKd 1 0 0\nmap_Kd missing.png\n",
    );
    let p = write(
        dir.path(),
        "scene.obj",
        "mtllib scene.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl red\nf 1 2 3\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.materials[0].name, "red");
    assert_eq!(m.materials[0].base_color, Vec4::new(1.0, 0.0, 0.0, 1.0));
    assert_eq!(m.materials[0].texture, None);
    assert!(m.textures.is_empty());
    assert!(
        m.report.warnings.iter().any(|w| w.contains("missing.png")),
        "{:?}",
        m.report.warnings
    );
    assert_eq!(
        m.sample_color(0, Vec2::ZERO, 0.0),
        Vec4::new(1.0, 0.0, 0.0, 1.0)
    );
    let e = load_err(&p, &strict());
    assert_contains(&e, "missing.png");
    assert_contains(&e, "material 'red'");
    assert_contains(&e, "scene.mtl");
}

#[test]
fn obj_missing_mtl_warns_or_errors_when_strict() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "scene.obj",
        "mtllib nothere.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl red\nf 1 2 3\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 1);
    assert_eq!(m.materials.len(), 1);
    assert!(m.report.warnings.iter().any(|w| w.contains("nothere.mtl")));
    assert!(m.report.warnings.iter().any(|w| w.contains("usemtl 'red'")));
    let e = load_err(&p, &strict());
    assert_contains(&e, "nothere.mtl");
    assert_contains(&e, "scene.obj");
}

#[test]
fn obj_nan_vertex_is_an_error_naming_the_line() {
    let dir = tempfile::tempdir().unwrap();
    for bad in ["nan", "inf", "-inf", "NaN"] {
        let p = write(
            dir.path(),
            "nan.obj",
            format!("v 0 0 0\nv {bad} 1 0\nv 1 1 0\nf 1 2 3\n"),
        );
        let e = load_err(&p, &lenient());
        assert_contains(&e, "nan.obj");
        assert_contains(&e, "line 2: vertex 2");
        assert_contains(&e, "non-finite");
    }
}

#[test]
fn obj_out_of_range_indices_name_the_face() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "scene.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(
        &e,
        "scene.obj: line 5: face 2: vertex index 9 out of range (3 vertices)",
    );

    let p = write(
        dir.path(),
        "neg.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -5\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "face 1: vertex index -5 out of range (3 vertices)");

    let p = write(
        dir.path(),
        "vt.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/7\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(
        &e,
        "face 1: texture coordinate index 7 out of range (1 texture coordinates)",
    );

    let p = write(
        dir.path(),
        "zero.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "vertex index 0 out of range");

    let p = write(
        dir.path(),
        "junk.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "line 4: face 1: malformed corner 'x'");

    let p = write(dir.path(), "badv.obj", "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
    let e = load_err(&p, &lenient());
    assert_contains(&e, "line 1: vertex 1");
}

#[test]
fn obj_degenerate_triangles_are_counted() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "degen.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 1 0 0\n\
         f 1 2 3\n\
         f 1 1 2\n\
         f 1 2 4\n\
         f 2 5 3\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 1);
    assert_eq!(m.report.degenerate_skipped, 3);
}

#[test]
fn obj_empty_mesh_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "empty.obj", "# nothing\nv 0 0 0\nv 1 0 0\n");
    let e = load_err(&p, &lenient());
    assert_contains(&e, "empty.obj");
    assert_contains(&e, "no triangles");

    let p = write(
        dir.path(),
        "flat.obj",
        "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "all 1 triangles are degenerate");
}

#[test]
fn obj_textures_resolve_relative_to_mtl_with_backslashes_and_case() {
    let dir = tempfile::tempdir().unwrap();
    // 2x2: red green / blue white
    write_png(
        &dir.path().join("mat/tex/checker.png"),
        2,
        2,
        &[
            [255, 0, 0, 255],
            [0, 255, 0, 255],
            [0, 0, 255, 255],
            [255, 255, 255, 255],
        ],
    );
    // Coverage map: left half opaque, right half transparent (grey, no alpha channel).
    let mut grey = image::GrayImage::new(2, 1);
    grey.put_pixel(0, 0, image::Luma([255]));
    grey.put_pixel(1, 0, image::Luma([0]));
    grey.save(dir.path().join("mat/tex/cut.png")).unwrap();
    write(
        dir.path(),
        "mat/scene.mtl",
        "newmtl checker\n\tKd 1 1 1\n\tmap_Kd -clamp on tex\\checker.png\n\
         newmtl shouty\nKd 0.5 0.5 0.5\nmap_Kd TEX/Checker.PNG\nmap_d -bm 1 tex/cut.png\n\
         newmtl glass\nKd 0 0 1\nd 0.25\n",
    );
    let p = write(
        dir.path(),
        "scene.obj",
        "mtllib mat\\scene.mtl\n\
         v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.25 0.75\nvt 0.75 0.75\nvt 0.25 0.25\n\
         usemtl checker\nf 1/1 2/2 3/3\nusemtl shouty\nf 1/1 2/2 3/3\nusemtl glass\nf 1 2 3\n",
    );
    let m = load(&p, &strict()).unwrap();
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
    assert_eq!(m.materials.len(), 3);
    assert_eq!(
        m.textures.len(),
        3,
        "checker (clamped), checker (repeat), cut"
    );
    let checker = &m.materials[0];
    let t = &m.textures[checker.texture.unwrap() as usize];
    assert_eq!((t.width, t.height), (2, 2));
    assert_eq!(t.wrap_s, Wrap::ClampToEdge);
    // vt (0.25, 0.75) is the top-left texel centre once flipped: red.
    let c = m.sample_color(0, Vec2::new(0.25, 0.25), 0.0);
    assert!((c - Vec4::new(1.0, 0.0, 0.0, 1.0)).length() < 1e-5, "{c}");
    let c = m.sample_color(0, Vec2::new(0.75, 0.75), 0.0);
    assert!((c - Vec4::ONE).length() < 1e-5, "{c}");
    // Second material: Kd multiplies the texture; map_d masks.
    let shouty = &m.materials[1];
    assert_eq!(shouty.alpha_mode, AlphaMode::Mask(0.5));
    assert_eq!(
        m.textures[shouty.texture.unwrap() as usize].wrap_s,
        Wrap::Repeat
    );
    let c = m.sample_color(1, Vec2::new(0.25, 0.25), 0.0);
    assert!((c - Vec4::new(0.5, 0.0, 0.0, 1.0)).length() < 1e-5, "{c}");
    let c = m.sample_color(1, Vec2::new(0.75, 0.25), 0.0);
    assert!(c.w.abs() < 1e-5, "{c}");
    let glass = &m.materials[2];
    assert_eq!(glass.alpha_mode, AlphaMode::Blend);
    assert_eq!(glass.base_color, Vec4::new(0.0, 0.0, 1.0, 0.25));
    assert!(m.has_color_variation());
}

#[test]
fn obj_uniform_colours_have_no_variation() {
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "s.mtl",
        "newmtl a\nKd 0.2 0.3 0.4\nnewmtl b\nKd 0.2 0.3 0.4\nnewmtl c\nKd 1 0 0\n",
    );
    let p = write(
        dir.path(),
        "s.obj",
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\nusemtl b\nf 1 3 2\n",
    );
    let m = load(&p, &lenient()).unwrap();
    // Material c is unused, so it does not count.
    assert!(!m.has_color_variation());
    let p = write(
        dir.path(),
        "t.obj",
        "mtllib s.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf 1 2 3\nusemtl c\nf 1 3 2\n",
    );
    assert!(load(&p, &lenient()).unwrap().has_color_variation());
}

#[test]
fn missing_file_and_unknown_extension() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["nope.obj", "nope.ply", "nope.gltf", "nope.glb"] {
        let e = load_err(&dir.path().join(name), &lenient());
        assert_contains(&e, name);
        assert_contains(&e, "cannot read file");
    }
    let p = write(dir.path(), "x.stl", "solid");
    assert_contains(&load_err(&p, &lenient()), "unsupported file type");
}

// ---------------------------------------------------------------------------------------------
// PLY

const PLY_ASCII: &str = "ply\n\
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
    assert_eq!(m.bounds, (Vec3::ZERO, Vec3::new(1.0, 1.0, 0.0)));
}

/// A binary PLY with doubles, an extra face property before the list, uint indices, and an
/// extra element that must be skipped.
fn ply_binary(big_endian: bool) -> Vec<u8> {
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
fn ply_binary_both_endians() {
    let dir = tempfile::tempdir().unwrap();
    for be in [false, true] {
        let p = write(dir.path(), "b.ply", ply_binary(be));
        let m = load(&p, &lenient()).unwrap();
        assert_eq!(m.triangles.len(), 2, "big endian {be}");
        assert_eq!(m.positions[2], Vec3::new(2.0, 3.0, 0.0));
        assert_eq!(
            m.bounds,
            (Vec3::new(0.0, 0.0, -1.0), Vec3::new(2.0, 3.0, 0.0))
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

// ---------------------------------------------------------------------------------------------
// glTF

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A quad as a triangle strip under a translated parent and a scaled child node, plus a points
/// primitive that must be skipped.
fn strip_gltf(uri: &str) -> String {
    format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "scene": 0,
  "scenes": [{{"nodes": [0]}}],
  "nodes": [
    {{"translation": [10, 0, 0], "children": [1]}},
    {{"scale": [2, 2, 2], "mesh": 0}}
  ],
  "meshes": [{{"name": "quad", "primitives": [
    {{"attributes": {{"POSITION": 0}}, "mode": 5, "material": 0}},
    {{"attributes": {{"POSITION": 0}}, "mode": 0}}
  ]}}],
  "materials": [{{"pbrMetallicRoughness": {{"baseColorFactor": [0.5, 0.25, 1.0, 1.0]}}, "alphaMode": "MASK"}}],
  "buffers": [{{"byteLength": 48, "uri": "{uri}"}}],
  "bufferViews": [{{"buffer": 0, "byteOffset": 0, "byteLength": 48}}],
  "accessors": [{{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
                  "min": [0, 0, 0], "max": [1, 1, 0]}}]
}}"#
    )
}

fn quad_positions() -> Vec<u8> {
    f32s(&[0., 0., 0., 1., 0., 0., 0., 1., 0., 1., 1., 0.])
}

#[test]
fn gltf_embedded_buffer_strip_and_node_transforms() {
    let dir = tempfile::tempdir().unwrap();
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64(&quad_positions())
    );
    let p = write(dir.path(), "strip.gltf", strip_gltf(&uri));
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 2);
    assert_eq!(
        m.bounds,
        (Vec3::new(10.0, 0.0, 0.0), Vec3::new(12.0, 2.0, 0.0))
    );
    // Both strip triangles face +Z (the odd one has its winding restored); no NORMAL -> flat.
    assert_eq!(m.positions.len(), 6, "de-indexed for flat normals");
    for n in &m.normals {
        assert!((*n - Vec3::Z).length() < 1e-6, "{n}");
    }
    for t in &m.triangles {
        let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
        assert!((b - a).cross(c - a).z > 0.0);
    }
    assert_eq!(m.materials[0].alpha_mode, AlphaMode::Mask(0.5));
    assert_eq!(m.materials[0].base_color, Vec4::new(0.5, 0.25, 1.0, 1.0));
    assert!(!m.has_color_variation());
    assert!(
        m.report.warnings.iter().any(|w| w.contains("Points")),
        "{:?}",
        m.report.warnings
    );
}

#[test]
fn gltf_triangle_fan() {
    let dir = tempfile::tempdir().unwrap();
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64(&quad_positions())
    );
    let p = write(
        dir.path(),
        "fan.gltf",
        strip_gltf(&uri).replace(r#""mode": 5"#, r#""mode": 6"#),
    );
    let m = load(&p, &lenient()).unwrap();
    // Fan (v1 v2 v0), (v2 v3 v0).
    assert_eq!(m.triangles.len(), 2);
    let first: Vec<Vec3> = m.triangles[0]
        .v
        .iter()
        .map(|&k| m.positions[k as usize])
        .collect();
    assert_eq!(
        first,
        vec![
            Vec3::new(12.0, 0.0, 0.0),
            Vec3::new(10.0, 2.0, 0.0),
            Vec3::new(10.0, 0.0, 0.0)
        ]
    );
}

#[test]
fn gltf_quantized_positions_and_unsupported_extensions() {
    let dir = tempfile::tempdir().unwrap();
    // i16 positions (KHR_mesh_quantization), 4 vertices x 3 components, tightly packed.
    let data: Vec<u8> = [0i16, 0, 0, 1, 0, 0, 0, 1, 0, 1, 1, 0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let uri = format!("data:application/octet-stream;base64,{}", base64(&data));
    let json = strip_gltf(&uri)
        .replace(r#""byteLength": 48, "uri""#, r#""byteLength": 24, "uri""#)
        .replace(r#""byteLength": 48}"#, r#""byteLength": 24}"#)
        .replace(r#""componentType": 5126"#, r#""componentType": 5122"#)
        .replace(
            r#""asset": {"version": "2.0"},"#,
            r#""asset": {"version": "2.0"},
  "extensionsUsed": ["KHR_mesh_quantization"],
  "extensionsRequired": ["KHR_mesh_quantization"],"#,
        );
    let p = write(dir.path(), "quant.gltf", &json);
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(
        m.bounds,
        (Vec3::new(10.0, 0.0, 0.0), Vec3::new(12.0, 2.0, 0.0))
    );
    let p = write(
        dir.path(),
        "draco.gltf",
        json.replace("KHR_mesh_quantization", "KHR_draco_mesh_compression"),
    );
    let e = load_err(&p, &lenient());
    assert_contains(&e, "draco.gltf: document:");
    assert_contains(&e, "KHR_draco_mesh_compression");
}

#[test]
fn gltf_external_buffer_and_mirroring_node() {
    let dir = tempfile::tempdir().unwrap();
    write(dir.path(), "my quad.bin", quad_positions());
    let json =
        strip_gltf("my%20quad.bin").replace(r#""scale": [2, 2, 2]"#, r#""scale": [-1, 1, 1]"#);
    let p = write(dir.path(), "ext.gltf", json);
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(
        m.bounds,
        (Vec3::new(9.0, 0.0, 0.0), Vec3::new(10.0, 1.0, 0.0))
    );
    for t in &m.triangles {
        let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
        assert!(
            (b - a).cross(c - a).z > 0.0,
            "mirroring keeps the front face"
        );
    }
    fs::remove_file(dir.path().join("my quad.bin")).unwrap();
    let e = load_err(&p, &lenient());
    assert_contains(&e, "ext.gltf: buffer 0: cannot read");
    assert_contains(&e, "my quad.bin");
}

/// A GLB with one indexed triangle (positions, normals, UVs, u16 indices) and a PNG base colour
/// texture stored in a buffer view, sampled with clamp (s) and mirrored repeat (t).
fn textured_glb(image_uri: Option<&str>) -> Vec<u8> {
    let mut bin = Vec::new();
    bin.extend(f32s(&[0., 0., 0., 1., 0., 0., 0., 1., 0.])); // 0..36
    bin.extend(f32s(&[0., 0., 1., 0., 0., 1., 0., 0., 1.])); // 36..72
    bin.extend(f32s(&[0.25, 0.25, 0.75, 0.25, 0.25, 0.75])); // 72..96
    bin.extend([0u8, 0, 1, 0, 2, 0, 0, 0]); // 96..102 (+pad to 104)
    let png = png_bytes(
        2,
        2,
        &[
            [255, 0, 0, 255],
            [0, 255, 0, 128],
            [0, 0, 255, 255],
            [255, 255, 255, 255],
        ],
    );
    let png_off = bin.len();
    bin.extend(&png);
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let image = match image_uri {
        Some(uri) => format!(r#"{{"uri": "{uri}"}}"#),
        None => r#"{"bufferView": 4, "mimeType": "image/png"}"#.to_string(),
    };
    let json = format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "nodes": [{{"mesh": 0, "rotation": [0, 0, 0.7071068, 0.7071068]}}],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}},
                                "indices": 3, "material": 0}}]}}],
  "materials": [{{"name": "tex", "pbrMetallicRoughness": {{"baseColorTexture": {{"index": 0}},
                  "baseColorFactor": [1, 1, 1, 0.5]}}, "alphaMode": "BLEND"}}],
  "textures": [{{"source": 0, "sampler": 0}}],
  "samplers": [{{"wrapS": 33071, "wrapT": 33648}}],
  "images": [{image}],
  "buffers": [{{"byteLength": {}}}],
  "bufferViews": [
    {{"buffer": 0, "byteOffset": 0, "byteLength": 36}},
    {{"buffer": 0, "byteOffset": 36, "byteLength": 36}},
    {{"buffer": 0, "byteOffset": 72, "byteLength": 24}},
    {{"buffer": 0, "byteOffset": 96, "byteLength": 6}},
    {{"buffer": 0, "byteOffset": {png_off}, "byteLength": {}}}
  ],
  "accessors": [
    {{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0,0,0], "max": [1,1,0]}},
    {{"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3"}},
    {{"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC2"}},
    {{"bufferView": 3, "componentType": 5123, "count": 3, "type": "SCALAR"}}
  ]
}}"#,
        bin.len(),
        png.len()
    );
    let mut json = json.into_bytes();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut glb = Vec::new();
    glb.extend(b"glTF");
    glb.extend(2u32.to_le_bytes());
    glb.extend((total as u32).to_le_bytes());
    glb.extend((json.len() as u32).to_le_bytes());
    glb.extend(b"JSON");
    glb.extend(json);
    glb.extend((bin.len() as u32).to_le_bytes());
    glb.extend(b"BIN\0");
    glb.extend(bin);
    glb
}

#[test]
fn glb_with_embedded_texture_and_sampler() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "tri.glb", textured_glb(None));
    let m = load(&p, &strict()).unwrap();
    assert_eq!(m.triangles.len(), 1);
    // Rotated 90 degrees about +Z: (1,0,0) -> (0,1,0), (0,1,0) -> (-1,0,0).
    assert!((m.bounds.0 - Vec3::new(-1.0, 0.0, 0.0)).length() < 1e-5);
    assert!((m.bounds.1 - Vec3::new(0.0, 1.0, 0.0)).length() < 1e-5);
    assert!((m.normals[0] - Vec3::Z).length() < 1e-5);
    assert_eq!(m.textures.len(), 1);
    let t = &m.textures[0];
    assert_eq!(
        (t.wrap_s, t.wrap_t),
        (Wrap::ClampToEdge, Wrap::MirroredRepeat)
    );
    let mat = &m.materials[0];
    assert_eq!(
        (mat.name.as_str(), mat.texture, mat.alpha_mode),
        ("tex", Some(0), AlphaMode::Blend)
    );
    // glTF UVs are top-left based already: (0.25, 0.25) is the red texel.
    assert_eq!(m.uvs[0], Vec2::new(0.25, 0.25));
    let c = m.sample_color(0, Vec2::new(0.25, 0.25), 0.0);
    assert!((c - Vec4::new(1.0, 0.0, 0.0, 0.5)).length() < 1e-5, "{c}");
    // Green texel has alpha 128 (linear): 0.5 * 128/255.
    let c = m.sample_color(0, Vec2::new(0.75, 0.25), 0.0);
    assert!(
        (c - Vec4::new(0.0, 1.0, 0.0, 0.5 * 128.0 / 255.0)).length() < 1e-5,
        "{c}"
    );
    // Clamp in s: far right stays on the right column; mirrored in t: v = 1.25 -> 0.75.
    let c = m.sample_color(0, Vec2::new(7.75, 1.25), 0.0);
    assert!((c - Vec4::new(1.0, 1.0, 1.0, 0.5)).length() < 1e-5, "{c}");
    assert!(m.has_color_variation());
}

#[test]
fn gltf_data_uri_image() {
    let dir = tempfile::tempdir().unwrap();
    let png = png_bytes(1, 1, &[[0, 0, 255, 255]]);
    let uri = format!("data:image/png;base64,{}", base64(&png));
    let p = write(dir.path(), "datauri.glb", textured_glb(Some(&uri)));
    let m = load(&p, &strict()).unwrap();
    assert_eq!(m.textures.len(), 1);
    let c = m.sample_color(0, Vec2::new(0.3, 0.9), 0.0);
    assert!((c - Vec4::new(0.0, 0.0, 1.0, 0.5)).length() < 1e-6, "{c}");
}

#[test]
fn gltf_missing_image_warns_or_errors_when_strict() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "noimg.glb",
        textured_glb(Some("textures/nothere.png")),
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.materials[0].texture, None);
    assert!(m.textures.is_empty());
    assert!(
        m.report.warnings.iter().any(|w| w.contains("nothere.png")),
        "{:?}",
        m.report.warnings
    );
    let e = load_err(&p, &strict());
    assert_contains(&e, "noimg.glb: image 0");
    assert_contains(&e, "nothere.png");
}

#[test]
fn gltf_bad_index_and_nan() {
    let dir = tempfile::tempdir().unwrap();
    let mut glb = textured_glb(None);
    // Patch the third index (u16 at BIN offset 100) to 9.
    let bin_start = glb.windows(4).position(|w| w == b"BIN\0").unwrap() + 4;
    glb[bin_start + 100] = 9;
    let p = write(dir.path(), "idx.glb", &glb);
    assert_contains(
        &load_err(&p, &lenient()),
        "idx.glb: node 0 mesh 0 primitive 0: index 2: vertex index 9 out of range (3 vertices)",
    );
    let mut glb = textured_glb(None);
    glb[bin_start + 4..bin_start + 8].copy_from_slice(&f32::NAN.to_le_bytes());
    let p = write(dir.path(), "nan.glb", &glb);
    assert_contains(&load_err(&p, &lenient()), "POSITION 0");
    assert_contains(&load_err(&p, &lenient()), "non-finite");
}

// ---------------------------------------------------------------------------------------------
// robustness: mutated and truncated inputs must never panic

fn mutate_and_load(dir: &Path, name: &str, original: &[u8], rounds: usize, seed: u64) {
    mutate_and_load_via(dir, name, original, None, rounds, seed);
}

/// Mutates `name`, then loads `entry` (or `name` itself).
fn mutate_and_load_via(
    dir: &Path,
    name: &str,
    original: &[u8],
    entry: Option<&str>,
    rounds: usize,
    seed: u64,
) {
    let mut rng = Rng(seed);
    for round in 0..rounds {
        let mut data = original.to_vec();
        match round % 3 {
            0 => data.truncate(rng.below(original.len())),
            1 => {
                for _ in 0..1 + rng.below(4) {
                    let i = rng.below(data.len());
                    data[i] = rng.next() as u8;
                }
            }
            _ => {
                // Replace a digit run with a large number.
                let i = rng.below(data.len());
                if let Some(k) = data[i..].iter().position(u8::is_ascii_digit) {
                    let at = i + k;
                    let big = ["4294967295", "99999999999", "-7", "1e30", "nan"][rng.below(5)];
                    data.splice(at..at + 1, big.bytes());
                }
            }
        }
        let written = write(dir, name, &data);
        let p = entry.map_or(written, |e| dir.join(e));
        if let Err(e) = load(&p, &lenient()) {
            let e = e.to_string();
            assert!(!e.contains("parser panic"), "{name} round {round}: {e}");
        }
    }
}

#[test]
fn mutated_inputs_never_panic() {
    // ESVO_FUZZ_ROUNDS raises the number of mutations per format for a longer exploratory run.
    let rounds = std::env::var("ESVO_FUZZ_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let dir = tempfile::tempdir().unwrap();
    let obj = "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 1\nvn 0 0 1\n\
               usemtl a\nf 1/1/1 2/2/1 3/1/1 4/2/1\nf -1 -2 -3\n";
    write(
        dir.path(),
        "m.mtl",
        "newmtl a\nKd 1 0.5 0.25\nd 0.5\nmap_Kd -s 1 1 1 t.png\n",
    );
    write_png(&dir.path().join("t.png"), 1, 1, &[[9, 9, 9, 9]]);
    mutate_and_load(dir.path(), "f.obj", obj.as_bytes(), rounds, 1);
    let mtl = "newmtl a\nKd 1 0.5 0.25\nd 0.5\nmap_Kd -s 1 1 1 t.png\nmap_d -clamp on t.png\n";
    write(dir.path(), "f.obj", obj);
    mutate_and_load_via(
        dir.path(),
        "m.mtl",
        mtl.as_bytes(),
        Some("f.obj"),
        rounds / 2,
        6,
    );
    mutate_and_load(dir.path(), "f.ply", PLY_ASCII.as_bytes(), rounds, 2);
    mutate_and_load(dir.path(), "g.ply", &ply_binary(true), rounds, 3);
    mutate_and_load(dir.path(), "f.glb", &textured_glb(None), rounds, 4);
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64(&quad_positions())
    );
    mutate_and_load(dir.path(), "f.gltf", strip_gltf(&uri).as_bytes(), rounds, 5);
}

// ---------------------------------------------------------------------------------------------
// textures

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
        (a..=b)
            .map(|i| {
                let n = n as i64;
                (match wrap {
                    Wrap::Repeat => i.rem_euclid(n),
                    Wrap::MirroredRepeat => {
                        let t = i.rem_euclid(2 * n);
                        if t < n {
                            t
                        } else {
                            2 * n - 1 - t
                        }
                    }
                    Wrap::ClampToEdge => i.clamp(0, n - 1),
                }) as u32
            })
            .collect()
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
                    let size = if rng.below(3) == 0 { 2.0 } else { 0.2 };
                    let a = Vec2::new(rng.f32() * 4.0 - 2.0, rng.f32() * 4.0 - 2.0);
                    let b = a + Vec2::new(rng.f32() * size, rng.f32() * size);
                    let (mn, mx) = t.sample_range(a, b);
                    let (bmn, bmx) = brute_range(&t, a, b);
                    assert!(
                        mn.cmple(bmn).all() && mx.cmpge(bmx).all(),
                        "{w}x{h} {wrap:?}: {a}..{b}: {mn}..{mx} vs brute {bmn}..{bmx}"
                    );
                    // Corners in any order.
                    assert_eq!(t.sample_range(b, a), (mn, mx));
                    for _ in 0..4 {
                        let uv = a + (b - a) * Vec2::new(rng.f32(), rng.f32());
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

// ---------------------------------------------------------------------------------------------
// shared scenes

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
        let (lo, hi) = (Vec3::from_array(lo), Vec3::from_array(hi));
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
        "3 colour textures (bump maps are not loaded)"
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
