//! Mesh input tests: OBJ reader.

use super::*;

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
    let i = m.positions.iter().position(|p| *p == DVec3::ZERO).unwrap();
    assert_eq!(m.uvs[i], Vec2::new(0.0, 1.0));
    let j = m
        .positions
        .iter()
        .position(|p| *p == DVec3::new(1.0, 1.0, 0.0))
        .unwrap();
    assert_eq!(m.uvs[j], Vec2::new(1.0, 0.0));
    assert_eq!(m.bounds, (DVec3::ZERO, DVec3::new(3.5, 2.0, 0.0)));
    // Area is preserved by the triangulation: 1 (quad) + pentagon.
    let area: f32 = m
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.v.map(|k| m.positions[k as usize]);
            0.5 * (b - a).cross(c - a).length() as f32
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
        .position(|p| *p == DVec3::new(1.0, 1.0, 0.0))
        .unwrap();
    assert!(
        (m.normals[ridge] - Vec3::Y).length() < 1e-5,
        "{}",
        m.normals[ridge]
    );
    let eave = m.positions.iter().position(|p| *p == DVec3::ZERO).unwrap();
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

#[test]
fn obj_positions_are_read_in_place_and_split_only_where_attributes_differ() {
    let dir = tempfile::tempdir().unwrap();
    // Vertex 5 is used by no face; vertex 1 is used with two texture coordinates in the first
    // group and again (same triple) in a second group; vertex 4 only in the second group.
    let p = write(
        dir.path(),
        "split.obj",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0.5\nv 9 9 9\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n\
         g a\nf 1/1 2/2 3/3\nf 1/4 3/3 2/2\ng b\nf 1/1 2/2 4/4\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(m.triangles.len(), 3);
    // Group a: vertices 1, 2, 3 keep their own slots (file order), 1/4 is appended. Group b:
    // 1/1 and 2/2 belong to group a, so they are new vertices; 4/4 takes vertex 4's slot.
    // Vertex 5 is removed and the later vertices move down.
    let expect = [
        DVec3::new(0.0, 0.0, 0.0),
        DVec3::new(1.0, 0.0, 0.0),
        DVec3::new(0.0, 1.0, 0.0),
        DVec3::new(1.0, 1.0, 0.5),
        DVec3::new(0.0, 0.0, 0.0),
        DVec3::new(0.0, 0.0, 0.0),
        DVec3::new(1.0, 0.0, 0.0),
    ];
    assert_eq!(m.positions, expect);
    assert_eq!(m.triangles[0].v, [0, 1, 2]);
    assert_eq!(m.triangles[1].v, [4, 2, 1]);
    assert_eq!(m.triangles[2].v, [5, 6, 3]);
    assert_eq!(m.uvs[4], Vec2::new(1.0, 0.0), "vt 1 1 flipped to (1, 0)");
    assert_eq!(m.uvs[3], Vec2::new(1.0, 0.0));
    assert_eq!(m.uvs[1], Vec2::new(1.0, 1.0));
    assert_eq!(m.bounds.1, DVec3::new(1.0, 1.0, 0.5));
}

#[test]
fn obj_large_coordinates_and_w_are_exact_in_f64() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "far.obj",
        "v 10000000.123 -20000000.456 3000000.789\nv 10000001.123 -20000000.456 3000000.789 2\n\
         v 10000000.123 -19999999.456 3000000.789\nf 1 2 3\nf -3 -1 -2\n",
    );
    let m = load(&p, &lenient()).unwrap();
    assert_eq!(
        m.positions[0],
        DVec3::new(10000000.123, -20000000.456, 3000000.789)
    );
    assert_eq!(
        m.positions[1],
        DVec3::new(10000001.123, -20000000.456, 3000000.789) / 2.0
    );
    assert_eq!(m.triangles[1].v, [0, 2, 1], "negative indices are relative");
}
