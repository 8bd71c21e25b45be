//! Streaming checks on small files: loads, unloads, the trunk's slots, the Morton order.

use super::*;
use crate::octree::AttributeKind;
use crate::shapes::{generate, ShapeOptions, Sphere};

fn sphere(dir: &Path, attributes: AttributeKind, uniform: bool, slice_bytes: usize) -> PathBuf {
    let mut tree = generate(
        &Sphere {
            center: glam::DVec3::splat(0.5),
            radius: 0.4,
        },
        ShapeOptions {
            levels: 9,
            attributes,
            contours: attributes != AttributeKind::None,
            stop_level: Some(9),
        },
    );
    if uniform {
        tree.make_uniform([200, 120, 40, 255]);
    }
    let t = crate::octree::transform::Transform::default();
    let bytes = crate::octree::file::encode_with_slice_bytes(&tree, t, slice_bytes).unwrap();
    let path = dir.join(format!(
        "{}-{uniform}-{slice_bytes}.esvo",
        attributes.name()
    ));
    std::fs::write(&path, &bytes).unwrap();
    path
}

fn opts(budget: u64) -> StreamOptions {
    StreamOptions {
        budget_bytes: budget,
        io_threads: 1,
        update_seconds: None,
        lod: 1.0,
    }
}

/// The words of the trunk blocks, and of every other block (block-relative), sorted.
/// (The far-pointer slots of the trunk that lead into other blocks hold the target's
/// block-relative address: blocks may land elsewhere.)
fn snapshot(s: &Streamer) -> (Vec<u32>, Vec<Vec<u32>>) {
    let mut words = s.octree.words.clone();
    for b in s.recs.iter().flatten() {
        for &d in &b.roots {
            let target = s.octree.child_group(d);
            words[trunk::trunk_slot(d) as usize] = (target - b.page * PAGE_DWORDS as u32) | 1 << 31;
        }
    }
    let mut trunk = Vec::new();
    let mut others = Vec::new();
    for b in s.recs.iter().flatten() {
        let w = &words[b.page as usize * PAGE_DWORDS..][..b.pages as usize * PAGE_DWORDS];
        match b.kind {
            Kind::Trunk => trunk.extend_from_slice(w),
            _ => others.push(w.to_vec()),
        }
    }
    others.sort();
    (trunk, others)
}

fn load(s: &mut Streamer, id: u32) -> bool {
    let mut p = s.prepare(id).1.unwrap();
    s.commit(id, &mut p)
}

#[test]
fn fully_loaded_streams_are_the_file_tree_for_every_attribute_kind() {
    let dir = tempfile::tempdir().unwrap();
    let mut ops = BlockOps::default();
    for (attributes, uniform, slice_bytes) in [
        (AttributeKind::Dxt, false, 4 << 10),
        (AttributeKind::Raw, false, 4 << 10),
        (AttributeKind::None, false, 4 << 10),
        (AttributeKind::Dxt, false, 64 << 10),
        (AttributeKind::Raw, true, 4 << 10),
        (AttributeKind::Dxt, true, 4 << 10),
    ] {
        let path = sphere(dir.path(), attributes, uniform, slice_bytes);
        let f = crate::octree::file::read(&path).unwrap();
        let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
        s.update(&[]);
        s.check_invariants().unwrap();
        assert_eq!(s.resident_slices().len(), s.slice_count());
        crate::octree::validate::validate(s.octree()).unwrap();
        let got = s.octree().to_tree();
        let want = crate::octree::layout(&f.tree, f.header.transform)
            .unwrap()
            .to_tree();
        assert!(
            got == want,
            "{attributes:?} uniform {uniform}: trees differ"
        );
        let o = s.block_ops();
        ops.merges += o.merges;
        ops.splits += o.splits;
        // Evict everything: back to the root slice's state.
        let first = {
            let t = Streamer::open(&path, opts(64 << 20)).unwrap();
            t.check_invariants().unwrap();
            snapshot(&t)
        };
        s.evict_all();
        s.check_invariants().unwrap();
        assert!(snapshot(&s) == first, "{attributes:?}: evicting everything");
    }
    assert!(ops.merges > 20 && ops.splits > 2, "{ops:?}");
}

#[test]
fn unloading_a_slice_reverses_its_load() {
    let dir = tempfile::tempdir().unwrap();
    for attributes in [AttributeKind::Dxt, AttributeKind::Raw] {
        let path = sphere(dir.path(), attributes, false, 4 << 10);
        let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
        let (mut splits, mut tested) = (0, 0);
        // Load slices in id order (breadth first: parents first); around each load,
        // unload and reload it.
        for id in 1..s.slice_count() as u32 {
            if s.resident[s.shared.slices[id as usize].parent as usize].is_none() {
                continue;
            }
            let before = snapshot(&s);
            let frame_before = s.octree().to_tree();
            let ops = s.block_ops();
            assert!(load(&mut s, id));
            s.check_invariants().unwrap();
            crate::octree::validate::validate(s.octree()).unwrap();
            splits += (s.block_ops().splits > ops.splits) as u32;
            let after = snapshot(&s);
            assert!(s.evict(id));
            s.check_invariants().unwrap();
            let now = snapshot(&s);
            if now != before {
                let si = s.shared.slices[id as usize];
                eprintln!(
                    "slice {id} {si:?}: trunk same {} blocks {} vs {}",
                    now.0 == before.0,
                    now.1.len(),
                    before.1.len()
                );
                for (a, b) in now.1.iter().zip(&before.1) {
                    if a != b {
                        let i = a.iter().zip(b).position(|(x, y)| x != y);
                        eprintln!("len {} vs {}, first diff {i:?}", a.len(), b.len());
                    }
                }
            }
            assert!(now == before, "{attributes:?} slice {id}: unload");
            assert!(s.octree().to_tree() == frame_before);
            assert!(load(&mut s, id));
            assert!(snapshot(&s) == after, "{attributes:?} slice {id}: reload");
            tested += 1;
        }
        assert!(
            tested > 20 && splits >= 1,
            "{tested} loads, {splits} splits"
        );
    }
}

#[test]
fn the_trunk_reuses_its_free_slots() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 4 << 10);
    let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
    s.update(&[]);
    let (used, free) = s.trunk_slots();
    let trunk = s.trunk_bytes();
    assert!(used > 1, "{used} trunk slots");
    for _ in 0..3 {
        s.evict_all();
        s.check_invariants().unwrap();
        let (u, _) = s.trunk_slots();
        assert!(u < used);
        s.update(&[]);
        s.check_invariants().unwrap();
        // The same slots again: nothing grew.
        assert_eq!(s.trunk_slots(), (used, free));
        assert_eq!(s.trunk_bytes(), trunk);
    }
    // A slot freed is the next one taken (the highest free one first).
    let g = relayout::Group {
        k: 1,
        desc: [1, 0, 0, 0, 0, 0, 0, 0],
        from_payload: true,
        ..Default::default()
    };
    let a = s.put_trunk_group(&g, &[0; 64]);
    s.free_trunk_group(a);
    assert_eq!(s.put_trunk_group(&g, &[0; 64]), a);
    s.free_trunk_group(a);
    s.check_invariants().unwrap();
}
#[test]
fn cmp_morton_matches_the_interleaved_key() {
    let mut x = 0x1234_5678u64;
    for level in [1u32, 3, 7, 12, 23] {
        for _ in 0..2000 {
            let mut r = || {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x as u32) & ((1u32 << level) - 1)
            };
            let a = [r(), r(), r()];
            let same = r() % 5 == 0;
            let b = if same { a } else { [r(), r(), r()] };
            let want =
                crate::octree::slice::morton(level, a).cmp(&crate::octree::slice::morton(level, b));
            assert_eq!(super::cmp_morton(a, b), want, "{a:?} {b:?}");
        }
    }
}
