use super::*;

#[test]
fn shard_arguments_parse() {
    assert_eq!(parse_shard("3/8"), Ok((3, 8)));
    assert!(parse_shard("8/8").is_err());
    assert!(parse_shard("x/8").is_err());
    assert!(parse_shard("3").is_err());
}

#[test]
fn tables_round_trip_and_damage_is_an_error() {
    let e = vec![
        PartEntry {
            parent: 5,
            planned: Some(9),
            level: 6,
            key: 0x1234_5678_9abc_def0_1122_3344,
            report: SliceReport {
                level: 6,
                cube_level: 4,
                cube: [1, 2, 3],
                depth: 5,
                roots: 2,
                pieces: 9,
                estimate_bytes: 1.5e5,
                voxels: 1000,
                bytes: 7000,
                data_bytes: 300,
                children: 3,
            },
            done: Some(Done {
                src: 2,
                at: (28, 4000),
                slots: vec![3, 17],
                nodes: 50,
                contours: 40,
                attrs: 60,
            }),
        },
        PartEntry {
            parent: 0,
            planned: None,
            level: 11,
            key: 7,
            report: SliceReport {
                level: 11,
                depth: 1,
                roots: 0,
                ..Default::default()
            },
            done: None,
        },
    ];
    let b = encode_table(&e);
    let d = decode_table(&b, 2).unwrap();
    assert_eq!(encode_table(&d), b);
    assert_eq!(d[0].done.as_ref().unwrap().slots, vec![3, 17]);
    assert_eq!(d[0].planned, Some(9));
    for n in 0..b.len() {
        assert!(decode_table(&b[..n], 2).is_err(), "{n} bytes");
    }
}

#[test]
fn the_fingerprint_sees_the_geometry() {
    let mut b = crate::mesh::MeshBuilder::new(Path::new("t.obj"));
    let m = b.default_material();
    let v = [glam::DVec3::ZERO, glam::DVec3::X, glam::DVec3::Y]
        .map(|p| b.push_vertex(p, glam::Vec3::Z, glam::Vec2::ZERO));
    b.triangles.push(crate::mesh::Triangle { v, material: m });
    let mut m = b.finish().unwrap();
    let a = mesh_fingerprint(&m);
    m.positions[1].x = 2.0;
    assert_ne!(a, mesh_fingerprint(&m));
}
