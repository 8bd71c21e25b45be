//! Build data round trips and the slice split rule.

use super::*;

fn sample() -> SliceData {
    SliceData {
        level: 6,
        cube_level: 2,
        cube: [1, 2, 3],
        depth: 4,
        voxels: vec![
            VoxelData {
                flags: REFINE_GEOMETRY,
                xyz: [16, 35, 50],
                slot: 7,
                work: 1 << 40,
                tris: vec![0, 1, 5, 900],
                contours: vec![(2, 0xdead_beef), (6, 7)],
            },
            VoxelData {
                flags: REFINE_ATTRIBUTES,
                xyz: [31, 47, 63],
                slot: 9,
                work: 0,
                tris: vec![999],
                contours: vec![],
            },
        ],
    }
}

const LIMITS: Limits = Limits {
    levels: 12,
    triangles: 1000,
};

#[test]
fn build_data_round_trips() {
    let s = sample();
    assert_eq!(SliceData::decode(&s.encode(), &LIMITS).unwrap(), s);
}

#[test]
fn damaged_build_data_is_an_error() {
    let b = sample().encode();
    for i in 0..b.len() {
        for bit in [0x01, 0x80] {
            let mut d = b.clone();
            d[i] ^= bit;
            assert!(
                SliceData::decode(&d, &LIMITS).is_err(),
                "byte {i} bit {bit}"
            );
        }
    }
    for n in 0..b.len() {
        assert!(SliceData::decode(&b[..n], &LIMITS).is_err(), "{n} bytes");
    }
    // Consistent checksums over wrong contents: still errors, never panics.
    let reseal = |mut d: Vec<u8>| {
        d.truncate(d.len() - 4);
        let c = crc32fast::hash(&d);
        d.extend(c.to_le_bytes());
        d
    };
    let small = Limits {
        levels: 12,
        triangles: 900,
    };
    assert!(SliceData::decode(&b, &small).is_err());
    let shallow = Limits {
        levels: 9,
        triangles: 1000,
    };
    assert!(SliceData::decode(&b, &shallow).is_err());
    for i in 4..b.len() - 4 {
        for v in [0u8, 0x7f, 0x80, 0xff] {
            let mut d = b.clone();
            d[i] = v;
            let _ = SliceData::decode(&reseal(d), &LIMITS);
        }
    }
}

#[test]
fn a_cube_of_the_roots_level_is_refused() {
    // Such a slice could hold part of a sibling group, whose children share DXT blocks.
    let mut s = sample();
    s.voxels.truncate(1);
    s.cube_level = 6;
    s.cube = [16, 35, 50];
    assert!(SliceData::decode(&s.encode(), &LIMITS).is_err());
    s.cube_level = 5;
    s.cube = [8, 17, 25];
    assert_eq!(SliceData::decode(&s.encode(), &LIMITS).unwrap(), s);
}

#[test]
fn the_store_gives_back_what_it_got() {
    let s = Store::new(None).unwrap();
    let a = s.put(b"first").unwrap();
    let b = s.put(b"second record").unwrap();
    assert_eq!(s.get(b).unwrap(), b"second record");
    assert_eq!(s.get(a).unwrap(), b"first");
    assert_eq!(s.bytes(), 18);
}

#[test]
fn plans_respect_the_target() {
    // A 32x32 sheet of level-8 voxels with some area each.
    let mut xyz = Vec::new();
    for i in 0..1024u32 {
        let (mut x, mut y) = (0, 0);
        for b in 0..5 {
            x |= (i >> (2 * b) & 1) << b;
            y |= (i >> (2 * b + 1) & 1) << b;
        }
        xyz.push([x, y, 7]);
    }
    let areas = vec![4f64.powi(-8); xyz.len()];
    let target = 64.0 * 1024.0;
    let mut parts = Vec::new();
    let g = Growth::unknown(AttributeKind::Dxt);
    let bounds = Bounds {
        target,
        pieces: u64::MAX,
    };
    let pieces = vec![1; xyz.len()];
    plan(
        &xyz,
        &areas,
        &pieces,
        8,
        16,
        &bounds,
        &g,
        (0, [0; 3]),
        &mut parts,
    );
    assert!(parts.len() > 8, "{}", parts.len());
    let mut next = 0;
    for p in &parts {
        assert_eq!(p.range.start, next);
        next = p.range.end;
        let tail = p.depth == 8 && p.estimate <= TAIL * target;
        // One voxel, or one sibling group (a cube of level 7), may exceed the rule.
        let group = p.cube_level == 7;
        assert!(p.cube_level <= 7);
        assert!(p.estimate <= target || tail || p.range.len() == 1 || p.depth == 1);
        assert!(p.depth >= MIN_DEPTH || p.range.len() == 1 || group);
        assert!(p.depth == 8 || p.depth + MIN_DEPTH <= 8);
        let est = estimate(&areas[p.range.clone()], 8, 8, &g);
        assert_eq!(est[p.depth as usize - 1], p.estimate);
        if p.depth < 8 {
            assert!(est[7] > TAIL * target);
            for d in p.depth + 1..=8 - MIN_DEPTH {
                assert!(est[d as usize - 1] > target);
            }
        }
        for v in &xyz[p.range.clone()] {
            assert_eq!(v.map(|c| c >> (8 - p.cube_level)), p.cube);
        }
    }
    assert_eq!(next, xyz.len());
}

#[test]
fn plans_cut_a_dense_cluster_by_its_pieces() {
    // A 32x32 sheet of level-8 voxels, little area each; the first 64 (an 8x8 block, one run in
    // Morton order) hold 1000 triangles each, the others one.
    let xyz: Vec<[u32; 3]> = (0..1024u32)
        .map(|i| {
            let (mut x, mut y) = (0, 0);
            for b in 0..5 {
                x |= (i >> (2 * b) & 1) << b;
                y |= (i >> (2 * b + 1) & 1) << b;
            }
            [x, y, 7]
        })
        .collect();
    let areas = vec![4f64.powi(-12); xyz.len()];
    let pieces: Vec<u32> = (0..xyz.len())
        .map(|i| if i < 64 { 1000 } else { 1 })
        .collect();
    let g = Growth::unknown(AttributeKind::Dxt);
    let run = |bound: u64| {
        let bounds = Bounds {
            target: 1e9,
            pieces: bound,
        };
        let mut parts = Vec::new();
        plan(
            &xyz,
            &areas,
            &pieces,
            8,
            12,
            &bounds,
            &g,
            (0, [0; 3]),
            &mut parts,
        );
        parts
    };
    // Within the output target: one slice, unless the pieces bound it.
    let whole = run(u64::MAX);
    assert_eq!(whole.len(), 1);
    assert_eq!(whole[0].pieces, 64_000 + 960);
    let parts = run(4096);
    assert!(parts.len() >= 16, "{} slices", parts.len());
    let mut next = 0;
    for p in &parts {
        assert_eq!(p.range.start, next);
        next = p.range.end;
        let held: u64 = pieces[p.range.clone()].iter().map(|&n| n as u64).sum();
        assert_eq!(p.pieces, held);
        // Only a sibling group (a cube of level 7) may exceed the bound.
        assert!(p.pieces <= 4096 || p.cube_level == 7, "{p:?}");
        assert_eq!(p.depth, 4);
    }
    assert_eq!(next, xyz.len());
    // The sparse part is not cut finer than it needs.
    assert!(parts.len() < 64, "{} slices", parts.len());
    // A sibling group over the bound cannot be cut: it stops before the last level, so that
    // its children can be.
    let parts = run(1000);
    assert!(parts.iter().any(|p| p.pieces > 1000));
    for p in &parts {
        let short = p.cube_level == 7 && p.depth == 3;
        assert!(p.pieces <= 1000 && p.depth == 4 || short, "{p:?}");
    }
}
