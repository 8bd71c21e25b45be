//! The format contract: hand-computed vectors, round trips, untrusted files and `esvo inspect`.

use std::collections::HashSet;
use std::path::PathBuf;

use esvo::dxt::DxtBlock;
use esvo::octree::transform::Transform;
use esvo::octree::validate::validate;
use esvo::octree::{file, layout, AttributeKind, Octree, TreeNode, VoxelTree, PAGE_DWORDS};
use esvo::shapes::{self, ShapeOptions, Sphere, VoxelSet};
use glam::DVec3;

fn fixture(name: &str) -> (Option<usize>, Vec<(usize, u32)>) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/format")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut len = None;
    let mut words = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap().trim();
        if line.is_empty() {
            continue;
        }
        let mut it = line.split_whitespace();
        let (a, b) = (it.next().unwrap(), it.next().unwrap());
        if a == "len" {
            len = Some(b.parse().unwrap());
        } else {
            words.push((
                usize::from_str_radix(a, 16).unwrap(),
                u32::from_str_radix(b, 16).unwrap(),
            ));
        }
    }
    (len, words)
}

fn check_fixture(o: &Octree, name: &str) {
    validate(o).unwrap_or_else(|e| panic!("{name}: {e}"));
    let (len, words) = fixture(name);
    if let Some(len) = len {
        assert_eq!(o.words.len(), len, "{name}: word count");
        let mut full = vec![0u32; len];
        for &(a, v) in &words {
            full[a] = v;
        }
        assert_eq!(o.words, full, "{name}: every word");
    }
    for (a, v) in words {
        assert_eq!(
            o.words[a], v,
            "{name}: word {a:#x} is {:#x}, expected {v:#x}",
            o.words[a]
        );
    }
}

fn leaf_root(valid: u8, attributes: AttributeKind) -> VoxelTree {
    let mut t = VoxelTree::empty(1, attributes);
    t.nodes.push(TreeNode {
        valid,
        ..Default::default()
    });
    t
}

/// A full tree: every voxel has 8 children down to `levels`.
fn full_tree(levels: u32) -> VoxelTree {
    let mut t = VoxelTree::empty(levels, AttributeKind::None);
    t.nodes.push(TreeNode {
        valid: 0xff,
        ..Default::default()
    });
    let mut level_start = 0;
    for depth in 0..levels as usize {
        let level_end = t.nodes.len();
        if depth + 1 < levels as usize {
            for n in level_start..level_end {
                let f = t.nodes.len() as u32;
                t.nodes[n].nonleaf = 0xff;
                t.nodes[n].first_child = f;
                for _ in 0..8 {
                    t.nodes.push(TreeNode {
                        valid: 0xff,
                        ..Default::default()
                    });
                }
            }
        }
        level_start = level_end;
    }
    t
}

#[test]
fn single_voxel_and_two_level_vectors() {
    let o = layout(&leaf_root(0x01, AttributeKind::None), Transform::default()).unwrap();
    check_fixture(&o, "single_voxel.txt");
    let o = layout(&full_tree(2), Transform::default()).unwrap();
    check_fixture(&o, "two_level.txt");
}

#[test]
fn contour_dxt_and_raw_vectors() {
    let mut t = leaf_root(0x03, AttributeKind::None);
    t.nodes[0].contour_mask = 0x01;
    t.contours.push(0x0800_001f);
    check_fixture(&layout(&t, Transform::default()).unwrap(), "contours.txt");

    let mut t = leaf_root(0x01, AttributeKind::Dxt);
    t.dxt.push(DxtBlock([
        0x1111_1111,
        0x2222_2222,
        0x3333_3333,
        0x4444_4444,
        0x5555_5555,
        0x6666_6666,
    ]));
    check_fixture(&layout(&t, Transform::default()).unwrap(), "dxt.txt");

    let mut t = leaf_root(0x05, AttributeKind::Raw);
    t.colors = vec![0xff00_00ff, 0xff00_ff00];
    t.normals = vec![0xc000_0000, 0x4000_0000];
    let o = layout(&t, Transform::default()).unwrap();
    check_fixture(&o, "raw.txt");
    let (c, _) = o.voxel_attributes(2, 2).unwrap();
    assert_eq!(c, [0, 255, 0, 255]);
}

#[test]
fn dxt_line_table_vector_and_refusals() {
    let mut t = VoxelTree::empty(2, AttributeKind::Dxt);
    let node = |valid, nonleaf, attr| TreeNode {
        valid,
        nonleaf,
        first_child: 1,
        attr,
        ..Default::default()
    };
    t.nodes = vec![node(0x03, 0x03, 0), node(0x01, 0, 16), node(0xff, 0, 17)];
    t.dxt = vec![
        DxtBlock(std::array::from_fn(|i| 0xa0 + i as u32)),
        DxtBlock(std::array::from_fn(|i| 0xb0 + i as u32)),
    ];
    let o = layout(&t, Transform::default()).unwrap();
    check_fixture(&o, "dxt_group.txt");
    // Child 5 of the descriptor at 6: texel 17 + 5 = 22, i.e. texel 6 of block 1.
    let (c, n) = o.voxel_attributes(6, 5).unwrap();
    assert_eq!(c, esvo::dxt::decode_block_color(&t.dxt[1], 6));
    assert_eq!(n, esvo::dxt::decode_block_normal(&t.dxt[1], 6));
    assert_eq!(layout(&o.to_tree(), Transform::default()).unwrap(), o);
    // Texels not packed in their group's stream: refused before layout.
    let mut bad = t.clone();
    bad.nodes[2].attr = 18;
    assert!(layout(&bad, Transform::default()).is_err());
    // A descriptor its line does not mark, a line position that runs out of the pool.
    let mut bad = o.clone();
    bad.words[0xf] = 0x28;
    let e = validate(&bad).unwrap_err().to_string();
    assert!(e.contains("does not mark"), "{e}");
    let mut bad = o.clone();
    bad.words[0xe] = 16;
    let e = validate(&bad).unwrap_err().to_string();
    assert!(e.contains("out of their pool"), "{e}");
    let mut bad = o.clone();
    bad.words[0xe] = u32::MAX - 3;
    assert!(validate(&bad).is_err());
}

#[test]
fn uniform_colour_vectors_store_normals_only() {
    let color = [0x10, 0x20, 0x30, 0xff];
    let mut t = leaf_root(0x01, AttributeKind::Dxt);
    t.dxt.push(DxtBlock([
        0x1111_1111,
        0x2222_2222,
        0x3333_3333,
        0x4444_4444,
        0x5555_5555,
        0x6666_6666,
    ]));
    let full = layout(&t, Transform::default()).unwrap();
    t.make_uniform(color);
    assert_eq!(t.dxt[0].0[..2], [0, 0], "the colour dwords are dropped");
    let o = layout(&t, Transform::default()).unwrap();
    check_fixture(&o, "dxt_uniform.txt");
    assert_eq!(o.uniform_color, Some(color));
    // The same normal as the whole block gives, the one colour.
    let (c, n) = o.voxel_attributes(2, 0).unwrap();
    assert_eq!(c, color);
    assert_eq!(n, full.voxel_attributes(2, 0).unwrap().1);
    assert_eq!(layout(&o.to_tree(), Transform::default()).unwrap(), o);

    let mut t = leaf_root(0x05, AttributeKind::Raw);
    t.colors = vec![0xff00_00ff, 0xff00_ff00];
    t.normals = vec![0xc000_0000, 0x4000_0000];
    t.make_uniform(color);
    assert!(t.colors.is_empty());
    let o = layout(&t, Transform::default()).unwrap();
    check_fixture(&o, "raw_uniform.txt");
    assert_eq!(
        o.voxel_attributes(2, 2).unwrap(),
        (color, esvo::dxt::decode_normal(0x4000_0000))
    );
    assert_eq!(layout(&o.to_tree(), Transform::default()).unwrap(), o);

    // The file: flag bit 1, the colour word at byte 28, payloads without colours. The root
    // slice of the raw tree: 1 split-bit word, 1 mask word, 2 normals.
    let bytes = file::encode(&t, Transform::default()).unwrap();
    let word = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    assert_eq!(word(12), file::FLAG_UNIFORM_COLOR);
    assert_eq!(word(28), 0xff30_2010);
    let dir = word(32) as usize;
    assert_eq!(word(dir + 40), 16, "root payload bytes");
    let payload = word(dir + 32) as usize;
    let p: Vec<u32> = (0..4).map(|i| word(payload + 4 * i)).collect();
    assert_eq!(p, [1, 0x05, 0xc000_0000, 0x4000_0000]);
    let f = file::parse(&bytes).unwrap();
    assert_eq!(f.header.uniform_color, Some(color));
    assert_eq!(f.tree, t);
    // The DXT tree's root payload: 1 + 1 words and the 4 normal dwords of its block.
    let mut d = leaf_root(0x01, AttributeKind::Dxt);
    d.dxt.push(DxtBlock([0, 0, 3, 4, 5, 6]));
    d.make_uniform(color);
    let bytes = file::encode(&d, Transform::default()).unwrap();
    let dir = u32::from_le_bytes(bytes[32..36].try_into().unwrap()) as usize;
    assert_eq!(bytes[dir + 40], 24, "root payload bytes");
    assert_eq!(file::parse(&bytes).unwrap().tree, d);
}

#[test]
fn uniform_colour_is_refused_where_it_does_not_belong() {
    let color = [1, 2, 3, 255];
    for kind in [AttributeKind::Dxt, AttributeKind::Raw] {
        let mut t = sphere(4, kind, true, 0.3);
        let good = layout(&t, Transform::default()).unwrap();
        t.make_uniform(color);
        let o = layout(&t, Transform::default()).unwrap();
        validate(&o).unwrap();
        assert!(o.bytes() < good.bytes());
        round_trip(&t);
        // The whole-colour attachment in an octree of one colour, and the other way round.
        let info = o.blocks[0].node_end as usize;
        let table = info + 4 + 2 * (o.has_contours as usize);
        let mut bad = o.clone();
        bad.words[table] = if kind == AttributeKind::Dxt { 1 } else { 3 };
        let e = validate(&bad).unwrap_err().to_string();
        assert!(e.contains("unexpected attachment type"), "{e}");
        let mut bad = good.clone();
        bad.uniform_color = Some(color);
        let e = validate(&bad).unwrap_err().to_string();
        assert!(e.contains("unexpected attachment type"), "{e}");
        // Per-voxel colours in a tree that claims one colour.
        let mut bad = sphere(4, kind, true, 0.3);
        bad.uniform_color = Some(color);
        assert!(layout(&bad, Transform::default()).is_err());
    }
    let mut none = sphere(4, AttributeKind::None, true, 0.3);
    let mut o = layout(&none, Transform::default()).unwrap();
    o.uniform_color = Some(color);
    assert!(validate(&o)
        .unwrap_err()
        .to_string()
        .contains("without attributes"));
    none.make_uniform(color);
    assert_eq!(none.uniform_color, None, "no attributes, no colour");
    // File headers: the flag without attributes, a colour word without the flag.
    let mut b = file::encode(&none, Transform::default()).unwrap();
    b[12] |= file::FLAG_UNIFORM_COLOR as u8;
    fix_checksums(&mut b);
    let e = file::parse(&b).unwrap_err().to_string();
    assert!(e.contains("without attributes"), "{e}");
    let mut b = small_file();
    b[28] = 7;
    fix_checksums(&mut b);
    let e = file::parse(&b).unwrap_err().to_string();
    assert!(e.contains("byte 28"), "{e}");
}

#[test]
fn sibling_group_moves_past_a_page_boundary() {
    let o = layout(&full_tree(5), Transform::default()).unwrap();
    check_fixture(&o, "page_cross.txt");
    // No descriptor group of the tree crosses a page.
    let tree = o.to_tree();
    assert_eq!(tree.nodes.len(), full_tree(5).nodes.len());
}

/// Independent model of sibling-group placement: header of `align` dwords per page, a group
/// that does not fit the rest of its page moves past the next header.
fn place(cursor: &mut usize, unit: usize, align: usize) -> usize {
    if (*cursor).is_multiple_of(PAGE_DWORDS) {
        *cursor += align;
    }
    let page_end = (*cursor / PAGE_DWORDS + 1) * PAGE_DWORDS;
    if *cursor + unit > page_end {
        *cursor = page_end + align;
    }
    let a = *cursor;
    *cursor += unit;
    a
}

#[test]
fn far_pointers_reach_distant_groups() {
    let o = layout(&full_tree(7), Transform::default()).unwrap();
    check_fixture(&o, "far_pointer.txt");
    // Where G(c1) and G(c07) must land: G0 (30 dwords), G(c0) (18), then whole depth-2 subtrees
    // of 585 groups of 16 dwords.
    let mut cur = 0;
    assert_eq!(place(&mut cur, 2, 2), 2);
    assert_eq!(place(&mut cur, 30, 2), 4);
    assert_eq!(place(&mut cur, 18, 2), 34);
    let mut g_c07 = 0;
    for j in 0..8 {
        if j == 7 {
            g_c07 = place(&mut cur, 16, 2);
            for _ in 1..585 {
                place(&mut cur, 16, 2);
            }
        } else {
            for _ in 0..585 {
                place(&mut cur, 16, 2);
            }
        }
    }
    let g_c1 = place(&mut cur, 18, 2);
    assert_eq!(
        o.words[20] as i32 as i64,
        (g_c1 as i64 - 6) / 2,
        "far slot of c1"
    );
    assert_eq!(
        o.words[50] as i32 as i64,
        (g_c07 as i64 - 48) / 2,
        "far slot of c07"
    );
    assert_eq!(o.child_group(6) as usize, g_c1);
    assert!(o.child_group(6) - 6 > 2 * 32767);
}

fn sphere(levels: u32, attributes: AttributeKind, contours: bool, radius: f64) -> VoxelTree {
    let opts = ShapeOptions {
        levels,
        attributes,
        contours,
        stop_level: None,
    };
    shapes::generate(
        &Sphere {
            center: DVec3::new(0.5, 0.45, 0.55),
            radius,
        },
        opts,
    )
}

fn round_trip(tree: &VoxelTree) -> (Octree, Vec<u8>) {
    let t = Transform {
        min: [-3.0, 2.0, 5.5],
        size: 12.25,
    };
    let o1 = layout(tree, t).unwrap();
    validate(&o1).unwrap();
    let bytes = file::encode(tree, t).unwrap();
    let f = file::parse(&bytes).unwrap();
    assert_eq!(f.header.transform, t);
    let o2 = layout(&f.tree, f.header.transform).unwrap();
    assert!(
        o1.words == o2.words,
        "blocks differ after file write and read"
    );
    assert_eq!(o1, o2);
    // Reading the blocks back gives the same blocks again.
    let o3 = layout(&o1.to_tree(), t).unwrap();
    assert!(o1.words == o3.words);
    (o1, bytes)
}

#[test]
fn spheres_at_depth_8_and_12_survive_write_and_read() {
    for attributes in [AttributeKind::Dxt, AttributeKind::Raw, AttributeKind::None] {
        let (o, bytes) = round_trip(&sphere(8, attributes, true, 0.4));
        assert!(o.has_contours && bytes.len() > 1000);
    }
    let deep = sphere(12, AttributeKind::Raw, false, 0.05);
    assert!(deep.voxel_count() > 100_000);
    let (_, bytes) = round_trip(&deep);
    let f = file::parse(&bytes).unwrap();
    assert!(
        f.slices.len() > 1,
        "a deep tree spreads over several slices"
    );
    assert!(f.slices.iter().all(|s| s.len as usize <= file::SLICE_BYTES));
}

#[test]
fn twenty_three_level_trees_round_trip() {
    // 23 levels: a thin diagonal line of voxels down to one-ulp voxels.
    let line: Vec<[u32; 3]> = (0..64u32)
        .map(|i| [i << 17, i << 17, (i * 3 % 128) << 16])
        .collect();
    let t = shapes::generate(&VoxelSet::new(23, line), ShapeOptions::new(23));
    assert_eq!(t.level_counts()[22].voxels, 64);
    round_trip(&t);
}

#[test]
fn big_trees_split_into_trunk_and_leaf_blocks() {
    // About 5M nodes of raw attributes exceed one block.
    let t = sphere(11, AttributeKind::Raw, false, 0.45);
    let o = layout(&t, Transform::default()).unwrap();
    assert!(o.blocks.len() > 2, "{} blocks", o.blocks.len());
    validate(&o).unwrap();
    for b in &o.blocks {
        assert_eq!(b.start as usize % PAGE_DWORDS, 0);
    }
    assert!(o.to_tree().level_counts() == t.level_counts());
}

/// Recompute the checksums of a (deliberately modified) file so that decoding reaches the
/// structural checks behind them.
fn fix_checksums(b: &mut [u8]) {
    if b.len() < file::HEADER_BYTES {
        return;
    }
    let crc = crc32fast::hash(&b[..124]);
    b[124..128].copy_from_slice(&crc.to_le_bytes());
    let count = u32::from_le_bytes(b[24..28].try_into().unwrap()) as usize;
    let dir = u64::from_le_bytes(b[32..40].try_into().unwrap()) as usize;
    let end = dir.saturating_add(count.saturating_mul(48));
    if count > 100_000 || end + 4 > b.len() {
        return;
    }
    for i in 0..count {
        let o = dir + 48 * i;
        let off = u64::from_le_bytes(b[o + 32..o + 40].try_into().unwrap()) as usize;
        let len = u32::from_le_bytes(b[o + 40..o + 44].try_into().unwrap()) as usize;
        if off.checked_add(len).is_some_and(|e| e <= b.len()) {
            let crc = crc32fast::hash(&b[off..off + len]);
            b[o + 44..o + 48].copy_from_slice(&crc.to_le_bytes());
        }
    }
    let crc = crc32fast::hash(&b[dir..end]);
    b[end..end + 4].copy_from_slice(&crc.to_le_bytes());
}

/// Whatever a corrupted file decodes to must lay out and validate, or fail cleanly.
fn decode_untrusted(b: &[u8]) -> bool {
    match file::parse(b) {
        Ok(f) => {
            let o = layout(&f.tree, f.header.transform).expect("decoded trees lay out");
            validate(&o).expect("decoded trees validate");
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

fn small_file() -> Vec<u8> {
    file::encode(
        &sphere(3, AttributeKind::Dxt, true, 0.3),
        Transform::default(),
    )
    .unwrap()
}

#[test]
fn every_bit_flip_and_truncation_fails_cleanly() {
    for kind in [AttributeKind::Dxt, AttributeKind::Raw] {
        let good = file::encode(&sphere(3, kind, true, 0.3), Transform::default()).unwrap();
        assert!(good.len() < 20_000);
        let mut accepted_after_fix = 0;
        for bit in 0..good.len() * 8 {
            let mut b = good.clone();
            b[bit / 8] ^= 1 << (bit % 8);
            assert!(
                !decode_untrusted(&b),
                "bit {bit}: a checksum must catch a single flip"
            );
            fix_checksums(&mut b);
            accepted_after_fix += decode_untrusted(&b) as usize;
        }
        // Flips in colours, contours and reserved padding still decode once re-checksummed.
        assert!(accepted_after_fix > 0);
        for len in 0..good.len() {
            assert!(!decode_untrusted(&good[..len]), "truncated at {len}");
        }
    }
}

#[test]
fn header_errors_name_the_problem() {
    let good = small_file();
    let mut b = good.clone();
    b[0] = b'X';
    assert!(file::parse(&b).unwrap_err().to_string().contains("magic"));
    let mut b = good.clone();
    b[8] = 9;
    fix_checksums(&mut b);
    assert!(file::parse(&b)
        .unwrap_err()
        .to_string()
        .contains("unsupported version 9"));
    let mut b = good.clone();
    b[20] = 24;
    fix_checksums(&mut b);
    assert!(file::parse(&b)
        .unwrap_err()
        .to_string()
        .contains("24 levels"));
    let mut b = good.clone();
    let last = b.len() - 1;
    b[last] ^= 0x40;
    let e = file::parse(&b).unwrap_err().to_string();
    assert!(e.contains("slice") && e.contains("checksum"), "{e}");
}

#[test]
fn corrupted_blocks_never_pass_validation_into_a_panic() {
    let t = sphere(3, AttributeKind::Raw, true, 0.3);
    let good = layout(&t, Transform::default()).unwrap();
    validate(&good).unwrap();
    let mut rejected = 0;
    for w in 0..good.words.len() {
        for bit in [0, 3, 8, 15, 16, 17, 20, 31] {
            let mut o = good.clone();
            o.words[w] ^= 1 << bit;
            if validate(&o).is_ok() {
                // Everything a traversal touches must be in range: walking it cannot panic.
                let tree = o.to_tree();
                for n in 0..tree.nodes.len() as u32 {
                    let _ = tree.child_contour(n, 0);
                }
            } else {
                rejected += 1;
            }
        }
    }
    assert!(rejected > 0);
    // Pointer cycles and shared children are rejected.
    let mut o = layout(&full_tree(3), Transform::default()).unwrap();
    let root = o.root.unwrap() as usize;
    let g = o.child_group(root as u32) as usize;
    o.words[g + 2] = o.words[g]; // second child points where the first does
    assert!(validate(&o).unwrap_err().to_string().contains("twice"));
}

#[test]
fn inspect_counts_match_an_independent_count() {
    // Random voxels at level 6; per-level counts from a plain set computation.
    let mut s = 12345u64;
    let mut rnd = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s % 64) as u32
    };
    let leaves: Vec<[u32; 3]> = (0..3000).map(|_| [rnd(), rnd(), rnd()]).collect();
    let tree = shapes::generate(&VoxelSet::new(6, leaves.clone()), ShapeOptions::new(6));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("set.esvo");
    file::write(&path, &tree, Transform::default()).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
        .args(["inspect", "--json"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut total = 0;
    for level in 1..=6u32 {
        let set: HashSet<[u32; 3]> = leaves.iter().map(|c| c.map(|x| x >> (6 - level))).collect();
        let row = &v["per_level"][level as usize - 1];
        assert_eq!(row["level"], level);
        assert_eq!(row["voxels"], set.len() as u64, "level {level}");
        total += set.len() as u64;
    }
    assert_eq!(v["voxels"], total);
    assert_eq!(v["levels"], 6);
    assert_eq!(v["version"], 2);
    let o = layout(&tree, Transform::default()).unwrap();
    assert_eq!(v["bytes"], o.bytes());
    assert!(
        (v["bytes_per_voxel"].as_f64().unwrap() - o.bytes() as f64 / total as f64).abs() < 1e-9
    );
    assert_eq!(
        v["slices"]["count"].as_u64().unwrap(),
        file::parse(&std::fs::read(&path).unwrap())
            .unwrap()
            .slices
            .len() as u64
    );
    assert!(v["uniform_color"].is_null());
    // One colour: inspect shows it and counts no colour bytes.
    let mut uniform = tree.clone();
    uniform.make_uniform([9, 8, 7, 255]);
    let upath = dir.path().join("uniform.esvo");
    file::write(&upath, &uniform, Transform::default()).unwrap();
    let inspect = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
            .arg("inspect")
            .args(args)
            .arg(&upath)
            .output()
            .unwrap();
        assert!(out.status.success());
        String::from_utf8(out.stdout).unwrap()
    };
    let u: serde_json::Value = serde_json::from_str(&inspect(&["--json"])).unwrap();
    assert_eq!(u["uniform_color"], serde_json::json!([9, 8, 7, 255]));
    let uo = layout(&uniform, Transform::default()).unwrap();
    assert_eq!(u["bytes"], uo.bytes());
    // Raw attributes: 4 bytes (the colour) less per voxel.
    assert_eq!(
        u["bytes_breakdown"]["raw"].as_u64().unwrap() + 4 * total,
        v["bytes_breakdown"]["raw"].as_u64().unwrap()
    );
    assert!(uo.bytes() < o.bytes());
    assert!(inspect(&[]).contains("one colour #090807ff"));
    // A damaged file: exit 2 with the file named.
    let mut b = std::fs::read(&path).unwrap();
    b.truncate(b.len() - 3);
    std::fs::write(&path, b).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
        .arg("inspect")
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("set.esvo"));
}

#[test]
fn writes_are_atomic_and_deterministic() {
    let t = sphere(6, AttributeKind::Dxt, true, 0.4);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.esvo");
    file::write(&p, &t, Transform::default()).unwrap();
    file::write(&p, &t, Transform::default()).unwrap();
    assert_eq!(
        std::fs::read(&p).unwrap(),
        file::encode(&t, Transform::default()).unwrap()
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no temporary file left"
    );
    assert!(file::write(&dir.path().join("missing/x.esvo"), &t, Transform::default()).is_err());
}

#[test]
fn bundled_fixture_is_what_the_generator_writes() {
    let opts = ShapeOptions {
        levels: 10,
        attributes: AttributeKind::Dxt,
        contours: true,
        stop_level: Some(10),
    };
    let t = shapes::generate(
        &Sphere {
            center: DVec3::splat(0.5),
            radius: 0.4,
        },
        opts,
    );
    let made = file::encode(&t, Transform::default()).unwrap();
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/sphere-10.esvo");
    let committed = std::fs::read(&path).unwrap();
    assert!(
        made == committed,
        "fixtures/sphere-10.esvo is stale: regenerate it (see fixtures/format/README.md)"
    );
}

#[test]
fn tilted_planes_generate_valid_trees() {
    for (n, d) in [
        (DVec3::new(0.3, 0.8, -0.5), 0.2),
        (DVec3::new(-0.6, 0.25, 0.7), 0.3),
    ] {
        for (levels, contours) in [(8, false), (7, true)] {
            let opts = ShapeOptions {
                levels,
                attributes: AttributeKind::Raw,
                contours,
                stop_level: None,
            };
            let t = shapes::generate(
                &shapes::Plane {
                    normal: n.normalize(),
                    offset: d,
                },
                opts,
            );
            t.check().unwrap();
            validate(&layout(&t, Transform::default()).unwrap()).unwrap();
        }
    }
}

#[test]
fn fuzzer_regressions_fail_cleanly() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let mut b = std::fs::read(e.unwrap().path()).unwrap();
        decode_untrusted(&b);
        // Inputs found under an older format version: also as the current version (header
        // checksum fixed), so that they still reach the code they once broke.
        if b.len() >= file::HEADER_BYTES && b[8..12] != file::VERSION.to_le_bytes() {
            b[8..12].copy_from_slice(&file::VERSION.to_le_bytes());
            let crc = crc32fast::hash(&b[..124]);
            b[124..128].copy_from_slice(&crc.to_le_bytes());
            decode_untrusted(&b);
        }
        n += 1;
    }
    assert!(n > 0);
}

#[test]
fn octree_validate_regressions_are_rejected() {
    // fuzz/regressions/octree_validate_*.bin, rebuilt as the octree_validate target does (byte
    // 0 picks a level-4 sphere: attributes none/raw/dxt, without/with contours; the rest are
    // 8-byte word patches). Each is a corrupt octree that validate once accepted and to_tree
    // then panicked on (in release builds it wraps instead), so validate must reject it.
    let sphere = Sphere {
        center: DVec3::splat(0.5),
        radius: 0.3,
    };
    let mut bases = Vec::new();
    for attributes in [AttributeKind::None, AttributeKind::Raw, AttributeKind::Dxt] {
        for contours in [false, true] {
            let opts = ShapeOptions {
                attributes,
                contours,
                ..ShapeOptions::new(4)
            };
            bases.push(layout(&shapes::generate(&sphere, opts), Default::default()).unwrap());
        }
    }
    for b in &bases {
        validate(b).unwrap();
    }
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if !name.starts_with("octree_validate_") {
            continue;
        }
        let data = std::fs::read(&p).unwrap();
        let mut o = bases[data[0] as usize % bases.len()].clone();
        let len = o.words.len();
        for c in data[1..].chunks_exact(8) {
            let i = u32::from_le_bytes(c[..4].try_into().unwrap()) as usize % len;
            o.words[i] = u32::from_le_bytes(c[4..].try_into().unwrap());
        }
        assert!(validate(&o).is_err(), "{name}: accepted");
        n += 1;
    }
    assert!(n > 0, "no octree_validate regressions in {}", dir.display());
}
