//! Mesh input tests: vertex colours (PLY colour properties, glTF `COLOR_0`) and glTF
//! `KHR_texture_transform`.

use super::*;

fn le(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A unit quad (strip order 0 1 2 3 = (0,0) (1,0) (0,1) (1,1)) as glTF with TEXCOORD_0 in
/// 0..1, an optional COLOR_0 accessor (component type, type, data) and material JSON.
fn quad_gltf(color: Option<(u32, &str, Vec<u8>)>, material: &str) -> String {
    let mut buf = le(&[0., 0., 0., 1., 0., 0., 0., 1., 0., 1., 1., 0.]);
    buf.extend(le(&[0., 0., 1., 0., 0., 1., 1., 1.]));
    let mut attrs = r#""POSITION": 0, "TEXCOORD_0": 1"#.to_string();
    let mut views = r#"{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                       {"buffer": 0, "byteOffset": 48, "byteLength": 32}"#
        .to_string();
    let mut accessors = r#"{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
                            "min": [0, 0, 0], "max": [1, 1, 0]},
                           {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"}"#
        .to_string();
    if let Some((ct, ty, data)) = color {
        let norm = if ct == 5126 { "false" } else { "true" };
        views += &format!(
            r#", {{"buffer": 0, "byteOffset": 80, "byteLength": {}}}"#,
            data.len()
        );
        accessors += &format!(
            r#", {{"bufferView": 2, "componentType": {ct}, "count": 4, "type": "{ty}",
                  "normalized": {norm}}}"#
        );
        attrs += r#", "COLOR_0": 2"#;
        buf.extend(data);
    }
    format!(
        r#"{{"asset": {{"version": "2.0"}}, "scene": 0, "scenes": [{{"nodes": [0]}}],
  "nodes": [{{"mesh": 0}}],
  "meshes": [{{"primitives": [{{"attributes": {{{attrs}}}, "mode": 5, "material": 0}}]}}],
  "materials": [{material}],
  "buffers": [{{"byteLength": {}, "uri": "data:application/octet-stream;base64,{}"}}],
  "bufferViews": [{views}], "accessors": [{accessors}]}}"#,
        buf.len(),
        base64(&buf)
    )
}

#[test]
fn gltf_color_0_in_every_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let mat = r#"{"pbrMetallicRoughness": {"baseColorFactor": [1, 0.5, 0.5, 1]}}"#;
    let want = [
        Vec4::new(1.0, 0.0, 0.0, 1.0),
        Vec4::new(0.0, 1.0, 0.0, 1.0),
        Vec4::new(0.0, 0.0, 1.0, 0.5),
        Vec4::new(1.0, 1.0, 1.0, 1.0),
    ];
    let f32_rgba: Vec<f32> = want.iter().flat_map(|c| c.to_array()).collect();
    let u8_rgba: Vec<u8> = f32_rgba.iter().map(|&x| (x * 255.0) as u8).collect();
    let u16_rgba: Vec<u8> = f32_rgba
        .iter()
        .flat_map(|&x| ((x * 65535.0) as u16).to_le_bytes())
        .collect();
    // VEC3 u8: 4-byte aligned elements are not required for this reader; alpha becomes 1.
    let u8_rgb: Vec<u8> = want
        .iter()
        .flat_map(|c| c.truncate().to_array().map(|x| (x * 255.0) as u8))
        .collect();
    for (name, color, alpha) in [
        ("f32", (5126, "VEC4", le(&f32_rgba)), true),
        ("u8", (5121, "VEC4", u8_rgba), true),
        ("u16", (5123, "VEC4", u16_rgba), true),
        ("u8rgb", (5121, "VEC3", u8_rgb), false),
    ] {
        let p = write(
            dir.path(),
            &format!("{name}.gltf"),
            quad_gltf(Some(color), mat),
        );
        let m = load(&p, &strict()).unwrap();
        assert!(m.report.vertex_colors, "{name}");
        let c = m.colors.as_ref().unwrap();
        // Without NORMAL the primitive is de-indexed: find each vertex's corner by position.
        assert_eq!(m.positions.len(), 6);
        for (i, p) in m.positions.iter().enumerate() {
            let w = want[(p.x + 2.0 * p.y) as usize];
            let w = if alpha { w } else { w.truncate().extend(1.0) };
            assert!(
                c[i].abs_diff_eq(w, 3e-3),
                "{name}: vertex {i}: {} vs {w}",
                c[i]
            );
        }
        assert!(m.has_color_variation());
    }
    // Without COLOR_0 there are no vertex colours.
    let p = write(dir.path(), "none.gltf", quad_gltf(None, mat));
    let m = load(&p, &strict()).unwrap();
    assert!(m.colors.is_none() && !m.report.vertex_colors);
}

#[test]
fn gltf_khr_texture_transform_is_applied_to_uvs() {
    let dir = tempfile::tempdir().unwrap();
    let png = png_bytes(1, 1, &[[255, 255, 255, 255]]);
    let mat = |ext: &str| {
        format!(
            r#"{{"pbrMetallicRoughness": {{"baseColorTexture": {{"index": 0{ext}}}}}}}],
  "textures": [{{"source": 0}}],
  "images": [{{"uri": "data:image/png;base64,{}"}}"#,
            base64(&png)
        )
    };
    let uvs = |ext: &str| {
        let p = write(dir.path(), "t.gltf", quad_gltf(None, &mat(ext)));
        load(&p, &strict()).unwrap()
    };
    let plain = uvs("");
    assert_eq!(plain.report.texture_transforms, 0);
    let m = uvs(r#", "extensions": {"KHR_texture_transform":
            {"offset": [0.5, -0.25], "rotation": 1.5707963267948966, "scale": [2, 3]}}"#);
    assert_eq!(m.report.texture_transforms, 1);
    assert!(m.report.warnings.is_empty(), "{:?}", m.report.warnings);
    for (a, b) in plain.uvs.iter().zip(&m.uvs) {
        // uv' = T * R * S * uv with R = [cos sin; -sin cos]: (u, v) -> (3v, -2u) + offset.
        let want = Vec2::new(3.0 * a.y, -2.0 * a.x) + Vec2::new(0.5, -0.25);
        assert!((*b - want).length() < 1e-5, "{a} -> {b}, expected {want}");
    }
}

#[test]
fn ply_vertex_colours_are_read_and_decoded() {
    let dir = tempfile::tempdir().unwrap();
    let header = |ty: &str, alpha: bool| {
        format!(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
             property float z\nproperty {ty} red\nproperty {ty} green\nproperty {ty} blue\n{}\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n",
            if alpha {
                format!("property {ty} alpha\n")
            } else {
                String::new()
            }
        )
    };
    let p = write(
        dir.path(),
        "u8.ply",
        header("uchar", true) + "0 0 0 255 0 0 255\n1 0 0 0 128 0 128\n0 1 0 0 0 255 0\n3 0 1 2\n",
    );
    let m = load(&p, &strict()).unwrap();
    assert!(m.report.vertex_colors);
    let c = m.colors.as_ref().unwrap();
    // Colour bytes are sRGB-encoded like texels (decoded to linear); alpha is linear.
    assert!(c[0].abs_diff_eq(Vec4::new(1.0, 0.0, 0.0, 1.0), 1e-6));
    let half = srgb_to_linear(128.0 / 255.0);
    assert!(
        c[1].abs_diff_eq(Vec4::new(0.0, half, 0.0, 128.0 / 255.0), 1e-6),
        "{}",
        c[1]
    );
    assert!(c[2].abs_diff_eq(Vec4::new(0.0, 0.0, 1.0, 0.0), 1e-6));
    let p = write(
        dir.path(),
        "f.ply",
        header("float", false) + "0 0 0 1 0 0\n1 0 0 0 0.5 0\n0 1 0 0 0 1\n3 0 1 2\n",
    );
    let m = load(&p, &strict()).unwrap();
    let c = m.colors.as_ref().unwrap();
    assert!(c[1].abs_diff_eq(Vec4::new(0.0, srgb_to_linear(0.5), 0.0, 1.0), 1e-6));
    // Only red: a warning, no colours.
    let p = write(
        dir.path(),
        "r.ply",
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
         property float z\nproperty uchar red\nelement face 1\n\
         property list uchar int vertex_indices\nend_header\n0 0 0 1\n1 0 0 2\n0 1 0 3\n3 0 1 2\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert!(m.colors.is_none());
    assert_contains(&m.report.warnings.join("\n"), "need red, green and blue");
}
