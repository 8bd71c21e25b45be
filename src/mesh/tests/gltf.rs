//! Mesh input tests: glTF reader.

use super::*;

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A quad as a triangle strip under a translated parent and a scaled child node, plus a points
/// primitive that must be skipped.
pub(super) fn strip_gltf(uri: &str) -> String {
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

pub(super) fn quad_positions() -> Vec<u8> {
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
        (DVec3::new(10.0, 0.0, 0.0), DVec3::new(12.0, 2.0, 0.0))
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
    let first: Vec<DVec3> = m.triangles[0]
        .v
        .iter()
        .map(|&k| m.positions[k as usize])
        .collect();
    assert_eq!(
        first,
        vec![
            DVec3::new(12.0, 0.0, 0.0),
            DVec3::new(10.0, 2.0, 0.0),
            DVec3::new(10.0, 0.0, 0.0)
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
        (DVec3::new(10.0, 0.0, 0.0), DVec3::new(12.0, 2.0, 0.0))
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
        (DVec3::new(9.0, 0.0, 0.0), DVec3::new(10.0, 1.0, 0.0))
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
pub(super) fn textured_glb(image_uri: Option<&str>) -> Vec<u8> {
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
    assert!((m.bounds.0 - DVec3::new(-1.0, 0.0, 0.0)).length() < 1e-5);
    assert!((m.bounds.1 - DVec3::new(0.0, 1.0, 0.0)).length() < 1e-5);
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

/// A quad (triangle strip) under a parent and a child node whose transforms f32 cannot hold:
/// the parent's translation is 1e7 + 0.123 etc.; the child is given as a matrix.
fn far_nodes_gltf(uri: &str) -> String {
    format!(
        r#"{{
  "asset": {{"version": "2.0"}},
  "scene": 0,
  "scenes": [{{"nodes": [0]}}],
  "nodes": [
    {{"translation": [10000000.123, -20000000.456, 3000000.789], "children": [1]}},
    {{"matrix": [2, 0, 0, 0,  0, 2, 0, 0,  0, 0, 2, 0,  0.0001, 0.5, 1e9, 1], "mesh": 0}}
  ],
  "meshes": [{{"primitives": [{{"attributes": {{"POSITION": 0}}, "mode": 5}}]}}],
  "buffers": [{{"byteLength": 48, "uri": "{uri}"}}],
  "bufferViews": [{{"buffer": 0, "byteOffset": 0, "byteLength": 48}}],
  "accessors": [{{"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3",
                  "min": [0, 0, 0], "max": [1, 1, 0]}}]
}}"#
    )
}

#[test]
fn gltf_node_transforms_are_read_and_composed_in_f64() {
    let (tx, ty, tz) = (10000000.123f64, -20000000.456f64, 3000000.789f64);
    assert_ne!(
        tx as f32 as f64, tx,
        "the test needs a translation f32 cannot hold"
    );
    let dir = tempfile::tempdir().unwrap();
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64(&quad_positions())
    );
    let p = write(dir.path(), "far.gltf", far_nodes_gltf(&uri));
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 2);
    // world = T(parent) * M(child): translation (tx + 0.0001, ty + 0.5, tz + 1e9), scale 2.
    let origin = DVec3::new(tx + 0.0001, ty + 0.5, tz + 1e9);
    let quad = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]];
    for p in &m.positions {
        assert!(
            quad.iter()
                .any(|&[x, y]| *p == DVec3::new(2.0 * x + origin.x, 2.0 * y + origin.y, origin.z)),
            "{p} is not exactly a transformed quad corner"
        );
    }
    assert_eq!(m.bounds.0, origin);
    assert_eq!(m.bounds.1, origin + DVec3::new(2.0, 2.0, 0.0));

    // The same document as GLB (the JSON chunk is where the transforms are read from).
    let mut json = far_nodes_gltf(&uri).into_bytes();
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    let mut glb = Vec::new();
    glb.extend(b"glTF");
    glb.extend(2u32.to_le_bytes());
    glb.extend(((12 + 8 + json.len()) as u32).to_le_bytes());
    glb.extend((json.len() as u32).to_le_bytes());
    glb.extend(b"JSON");
    glb.extend(&json);
    let p = write(dir.path(), "far.glb", glb);
    let g = load(&p, &lenient()).unwrap();
    assert_eq!(g.positions, m.positions);
}
