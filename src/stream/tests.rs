//! Streaming checks on small files: loads, unloads, the trunk's slots, the Morton order.

use super::*;
use crate::octree::AttributeKind;
use crate::shapes::{generate, ShapeOptions, Sphere};

fn sphere(dir: &Path, attributes: AttributeKind, uniform: bool, slice_bytes: usize) -> PathBuf {
    sphere_at(dir, 9, attributes, uniform, slice_bytes)
}

fn sphere_at(
    dir: &Path,
    levels: u32,
    attributes: AttributeKind,
    uniform: bool,
    slice_bytes: usize,
) -> PathBuf {
    let mut tree = generate(
        &Sphere {
            center: glam::DVec3::splat(0.5),
            radius: 0.4,
        },
        ShapeOptions {
            levels,
            attributes,
            contours: attributes != AttributeKind::None,
            stop_level: Some(levels),
        },
    );
    if uniform {
        tree.make_uniform([200, 120, 40, 255]);
    }
    let t = crate::octree::transform::Transform::default();
    let bytes = crate::octree::file::encode_with_slice_bytes(&tree, t, slice_bytes).unwrap();
    let path = dir.join(format!(
        "{levels}-{}-{uniform}-{slice_bytes}.esvo",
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

/// A block whose walk estimated no far pointer at all although many are needed (groups of
/// eight non-leaf descriptors five levels deep: the siblings' subtrees lie beyond a near
/// pointer's reach): the writer gives the out-of-reach pointers far slots and lays the block
/// again (it used to fail the slice with "near pointer out of reach"), and the block is valid.
#[test]
fn a_wrong_far_pointer_estimate_is_laid_again_with_far_pointers() {
    use relayout::Group;
    let kinds = relayout::Kinds {
        attributes: AttributeKind::None,
        uniform: false,
        contours: false,
    };
    // Depth first: a root group of 2 descriptors, below each a full 8-ary tree down to level 6.
    fn add(groups: &mut Vec<Group>, k: u8, parent: u32, rank: u8, level: u32) {
        let leaf = level == 6;
        let nl: u32 = if leaf { 0 } else { 0xff };
        let idx = groups.len() as u32;
        groups.push(Group {
            desc: [0xff | nl << 8; 8],
            k,
            rank,
            parent,
            dest: 0,
            far: 0,
            ..Default::default()
        });
        if !leaf {
            for r in 0..k {
                add(groups, 8, idx, r, level + 1);
            }
        }
    }
    let mut groups = Vec::new();
    add(&mut groups, 2, NONE, 0, 1);
    assert!(groups.len() > 9000);
    let members: Vec<u32> = (0..groups.len() as u32).collect();
    let octree = |words: Vec<u32>, blocks| Octree {
        words,
        root: None,
        blocks,
        levels: 8,
        attributes: AttributeKind::None,
        has_contours: false,
        transform: Default::default(),
        uniform_color: None,
    };
    let empty = octree(Vec::new(), Vec::new());
    let mut scratch = writer::Scratch::default();
    let mut out = writer::NewBlock::default();
    writer::write_block(
        &empty,
        &[],
        &kinds,
        &groups,
        &members,
        7,
        &mut scratch,
        &mut out,
    )
    .expect("laid out with far pointers");
    assert_eq!(out.roots.len(), 1);
    let range = crate::octree::block::BlockRange {
        start: 0,
        len: out.words.len() as u32,
        node_end: out.node_end,
    };
    let o = octree(out.words.clone(), vec![range]);
    // Every pointer reaches the group the walk order puts there: count the groups reached.
    let mut stack = vec![(out.roots[0].2, 2u32, 1u32)];
    let (mut reached, mut far) = (0usize, 0usize);
    while let Some((g, k, level)) = stack.pop() {
        reached += 1;
        for r in 0..k {
            let d = o.descriptor(g + 2 * r);
            assert_eq!(d.valid_mask(), 0xff, "group at {g}");
            if d.nonleaf_mask() != 0 {
                far += crate::octree::descriptor::is_far(o.words[(g + 2 * r) as usize]) as usize;
                stack.push((o.child_group(g + 2 * r), 8, level + 1));
            } else {
                assert_eq!(level, 6);
            }
        }
    }
    assert_eq!(reached, groups.len());
    assert!(far > 0);
}

/// `check_invariants` checks both directions between the trunk and the blocks: a trunk
/// pointer into a block that the block does not list (so a move of the block would leave it
/// behind) is an error even when the block's listed pointers are right (it used to check only
/// that the listed pointers lead into their block).
#[test]
fn an_unlisted_trunk_pointer_into_a_block_breaks_the_invariants() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 4 << 10);
    let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
    s.update(&[]);
    s.check_invariants().unwrap();
    // A trunk descriptor leading to a trunk group, turned to an ordinary block's first group.
    let d = s
        .resident
        .iter()
        .flatten()
        .flat_map(|r| r.trunk.iter().flat_map(|&g| (0..8).map(move |r| g + 2 * r)))
        .find(|&d| {
            let t = s.octree.child_group(d);
            s.octree.descriptor(d).nonleaf_mask() != 0
                && s.recs[s.page_owner[t as usize / PAGE_DWORDS] as usize]
                    .as_ref()
                    .is_some_and(|b| b.kind == Kind::Trunk)
        })
        .expect("a trunk descriptor leading into the trunk");
    let a = s
        .recs
        .iter()
        .flatten()
        .find(|b| b.kind != Kind::Trunk)
        .expect("an ordinary block");
    let target = s.octree.child_group(a.roots[0]);
    s.octree.words[trunk::trunk_slot(d) as usize] = far_offset(target, d);
    assert_eq!(s.octree.child_group(d), target);
    let dropped = d;
    let e = s.check_invariants().unwrap_err();
    assert!(
        e.contains(&format!("descriptor at {dropped}")) && e.contains("not listed"),
        "{e}"
    );
}

/// Unloaded slices whose parent is loaded (and that did not fail), and loaded leaf slices.
fn frontier_and_leaves(s: &Streamer) -> (Vec<u32>, Vec<u32>) {
    let n = s.slice_count() as u32;
    let cands = (1..n)
        .filter(|&c| {
            let p = s.shared.slices[c as usize].parent;
            s.resident[c as usize].is_none()
                && s.resident[p as usize].is_some()
                && s.failed[c as usize].is_none()
        })
        .collect();
    let leaves = (1..n)
        .filter(|&i| {
            s.resident[i as usize]
                .as_ref()
                .is_some_and(|r| r.children_loaded == 0)
        })
        .collect();
    (cands, leaves)
}

/// The resident bytes placing candidate `c` adds now.
fn added_bytes(s: &Streamer, c: u32) -> u64 {
    let p = s.prepare(c).1.unwrap();
    s.commit_cost(c, &p).0.saturating_sub(s.resident_bytes())
}

/// One round of `load_best` with a fresh read-ahead cache and no held slices (the scores as the
/// test set them), then the invariants; what the round did.
fn one_load_round(s: &mut Streamer) -> UpdateStats {
    let mut st = UpdateStats::default();
    s.load_best(
        &mut st,
        &mut Ahead::new(),
        Instant::now(),
        1.0,
        &mut load::Held::new(),
    );
    s.check_invariants().unwrap();
    st
}

/// The best candidate can never fit (evicting all that scores below it would not make room):
/// nothing is evicted for it, and the candidates below it still load (the update used to
/// evict every lower-scoring leaf for it, one by one, and then stop).
#[test]
fn a_candidate_that_can_never_fit_evicts_nothing_and_blocks_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_at(dir.path(), 11, AttributeKind::Dxt, false, 16 << 10);
    let mut tried = 0;
    for budget in (200u64..2000).step_by(150).map(|k| k << 10) {
        let Ok(mut s) = Streamer::open(&path, opts(budget)) else {
            continue;
        };
        s.update(&[]);
        // Room for a small candidate y: a leaf evicted.
        let (_, leaves) = frontier_and_leaves(&s);
        let Some(&y) = leaves.first() else {
            continue;
        };
        assert!(s.evict(y));
        let room = budget - s.resident_bytes();
        let (cands, leaves) = frontier_and_leaves(&s);
        let small = added_bytes(&s, y);
        let Some((big, x)) = cands
            .iter()
            .filter(|&&c| c != y)
            .map(|&c| (added_bytes(&s, c), c))
            .max()
        else {
            continue;
        };
        let xp = s.shared.slices[x as usize].parent;
        for (i, r) in s.resident.iter().enumerate() {
            s.scores[i] = if r.is_some() { 10.0 } else { 0.0 };
        }
        // The leaf that frees the least.
        let Some((_, l)) = leaves
            .iter()
            .filter(|&&l| l != xp)
            .map(|&l| {
                s.scores[l as usize] = 0.5;
                let b = s.evictable_bytes(xp, 5.0);
                s.scores[l as usize] = 10.0;
                (b, l)
            })
            .min()
        else {
            continue;
        };
        s.scores[x as usize] = 5.0;
        s.scores[y as usize] = 2.0;
        s.scores[l as usize] = 0.5;
        if big <= room + s.evictable_bytes(xp, 5.0) || small > room {
            eprintln!(
                "budget {budget}: room {room}, x adds {big}, evictable {}, y adds {small}",
                s.evictable_bytes(xp, 5.0)
            );
            continue;
        }
        tried += 1;
        let st = one_load_round(&mut s);
        assert_eq!(st.slices_evicted, 0, "budget {budget}: {st:?}");
        assert!(s.resident[l as usize].is_some());
        assert!(s.resident[x as usize].is_none());
        assert!(
            s.resident[y as usize].is_some(),
            "budget {budget}: y blocked"
        );
    }
    assert!(tried > 0, "no budget gave a candidate that cannot fit");
}

/// A victim whose eviction is refused stays a leaf to evict, and the next victim is tried (the
/// update used to stop at the refusal, with the refused victim out of the heap).
#[test]
fn a_refused_eviction_tries_the_next_victim() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 4 << 10);
    let mut tried = 0;
    for budget in (24u64..150).step_by(3).map(|k| k << 10) {
        let Ok(mut s) = Streamer::open(&path, opts(budget)) else {
            continue;
        };
        s.update(&[]);
        let room = budget - s.resident_bytes();
        let (cands, leaves) = frontier_and_leaves(&s);
        if leaves.len() < 2 {
            continue;
        }
        // What evicting each leaf frees, measured on a twin streamer.
        let freed = |l: u32| {
            let mut t = Streamer::open(&path, opts(budget)).unwrap();
            t.update(&[]);
            let before = t.resident_bytes();
            assert!(t.evict(l));
            before - t.resident_bytes()
        };
        let mut found = None;
        'search: for &l2 in &leaves {
            let f2 = freed(l2);
            for &x in &cands {
                let xp = s.shared.slices[x as usize].parent;
                let a = added_bytes(&s, x);
                if a > room && a <= room + f2 && xp != l2 {
                    if let Some(&l1) = leaves.iter().find(|&&l| l != l2 && l != xp) {
                        found = Some((x, l1, l2));
                        break 'search;
                    }
                }
            }
        }
        let Some((x, l1, l2)) = found else {
            continue;
        };
        tried += 1;
        for (i, r) in s.resident.iter().enumerate() {
            s.scores[i] = if r.is_some() { 10.0 } else { 0.0 };
        }
        s.scores[x as usize] = 5.0;
        s.scores[l1 as usize] = 0.5;
        s.scores[l2 as usize] = 0.7;
        s.refuse_evict = vec![l1];
        let st = one_load_round(&mut s);
        assert!(s.resident[x as usize].is_some(), "budget {budget}: {st:?}");
        assert!(s.resident[l1 as usize].is_some());
        assert!(s.resident[l2 as usize].is_none());
        assert_eq!(st.slices_evicted, 1);
    }
    assert!(
        tried > 0,
        "no budget gave a candidate one eviction makes room for"
    );
}

/// The resident bytes count every arena page's owner and dirty flag (5 bytes a page; they
/// used to be left out), so the arena a budget allows is smaller by them.
#[test]
fn the_budget_counts_the_per_page_bookkeeping() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 4 << 10);
    let budget = 4 << 20;
    let mut s = Streamer::open(&path, opts(budget)).unwrap();
    s.update(&[]);
    s.check_invariants().unwrap();
    let pages = s.arena_pages() as u64;
    let per_page =
        (std::mem::size_of_val(&s.page_owner[0]) + std::mem::size_of_val(&s.dirty[0])) as u64;
    assert_eq!(
        s.resident_bytes(),
        s.directory_bytes + pages * per_page + s.arena_bytes() + s.book_bytes
    );
    // The whole arena with its bookkeeping fits the budget.
    assert!(s.directory_bytes + pages * (PAGE_BYTES as u64 + per_page) <= budget);
    assert!(s.directory_bytes + (pages + 1) * (PAGE_BYTES as u64 + per_page) > budget);
}

/// Lowering the budget evicts down to it and lays the arena out again smaller (the trunk
/// moved to the new top: its addresses and its pointers into the blocks patched); raising it
/// lets everything load again, the same tree as before.
#[test]
fn set_budget_evicts_lays_the_arena_out_again_and_keeps_the_tree() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_at(dir.path(), 11, AttributeKind::Dxt, false, 16 << 10);
    let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
    s.update(&[]);
    assert_eq!(s.resident_slices().len(), s.slice_count());
    let full = s.octree().to_tree();
    let all = s.resident_bytes();
    // Smaller but holding everything: nothing evicted, the same tree at other addresses.
    let pages = s.arena_pages();
    s.set_budget(all + (1 << 20)).unwrap();
    assert!(s.arena_pages() < pages / 4);
    s.check_invariants().unwrap();
    crate::octree::validate::validate(s.octree()).unwrap();
    assert_eq!(s.resident_slices().len(), s.slice_count());
    assert!(s.octree().to_tree() == full);
    assert_eq!(s.take_dirty_pages().len() as u32, s.arena_pages());
    // Lower: evicted down to it; the loads go on within it.
    for budget in [all / 2, all / 5, all / 3] {
        s.set_budget(budget).unwrap();
        s.check_invariants().unwrap();
        crate::octree::validate::validate(s.octree()).unwrap();
        assert!(s.resident_bytes() <= budget);
        assert!(s.resident_slices().len() < s.slice_count());
        s.update(&[]);
        s.check_invariants().unwrap();
        crate::octree::validate::validate(s.octree()).unwrap();
        assert!(s.peak_bytes() <= budget);
    }
    // A budget below the root slice: an error, nothing changed.
    let before = s.resident_slices();
    assert!(s.set_budget(s.directory_bytes + 4096).is_err());
    assert_eq!(s.resident_slices(), before);
    s.check_invariants().unwrap();
    // Raise: everything loads again.
    s.set_budget(64 << 20).unwrap();
    s.update(&[]);
    s.check_invariants().unwrap();
    assert_eq!(s.resident_slices().len(), s.slice_count());
    assert!(s.octree().to_tree() == full);
}

/// When many pages once written are free, the arena is laid out again at the same size: only
/// the pages in use stay touched (in memory), and the tree is the same.
#[test]
fn free_pages_once_written_are_given_back() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_at(dir.path(), 11, AttributeKind::Dxt, false, 16 << 10);
    let mut s = Streamer::open(&path, opts(64 << 20)).unwrap();
    s.update(&[]);
    let full = s.octree().to_tree();
    let touched = s.touched_bytes();
    assert!(touched >= s.arena_bytes());
    s.evict_all();
    s.check_invariants().unwrap();
    assert_eq!(s.touched_bytes(), touched);
    assert!(!s.trim_arena(touched as u32 / PAGE_BYTES as u32));
    assert!(s.trim_arena(0));
    s.check_invariants().unwrap();
    crate::octree::validate::validate(s.octree()).unwrap();
    assert_eq!(s.touched_bytes(), s.arena_bytes());
    assert!(s.touched_bytes() < touched / 4);
    s.update(&[]);
    s.check_invariants().unwrap();
    assert!(s.octree().to_tree() == full);
}

/// A view whose needed slices do not all fit the budget (a sphere of 8 levels in 8 KiB slices,
/// as `examples/stream_path.rs` streams it, at budgets of 0.75-3 MiB): the feedback rounds of
/// one update used to trade needed slices for one another (a round evicted what the last one
/// loaded, the next one loaded it back) until a round cap stopped them. A slice skipped for lack
/// of room or evicted now stays out for the rest of the update: the rounds end by themselves,
/// well below the safety net, each slice loads at most once and is evicted at most once, and a
/// second identical update finds the choice stable (it loads and evicts nothing).
#[test]
fn feedback_rounds_under_a_full_budget_end_by_themselves_with_a_stable_choice() {
    let dir = tempfile::tempdir().unwrap();
    let tree = crate::shapes::Builtin::Sphere.generate(ShapeOptions::new(8));
    let t = crate::octree::transform::Transform::default();
    let path = dir.path().join("sphere-8.esvo");
    let bytes = crate::octree::file::encode_with_slice_bytes(&tree, t, 8 << 10).unwrap();
    std::fs::write(&path, bytes).unwrap();
    let framing = crate::render::Camera::framing(&t);
    let near = crate::render::Camera {
        eye: [0.5, 0.6, 1.2],
        look_at: [0.5, 0.5, 0.5],
        ..framing
    };
    let (mut tried, mut full) = (0, 0);
    for budget in [768u64 << 10, 1 << 20, 3 << 19, 2 << 20, 3 << 20] {
        for cam in [framing, near] {
            let Ok(mut s) = Streamer::open(&path, opts(budget)) else {
                continue;
            };
            let v = View::new(&cam, &t, 320, 240);
            let st = s.update(&[v]);
            s.check_invariants().unwrap();
            assert_eq!(s.capped_updates(), 0, "budget {budget}: {st:?}");
            assert!(
                st.feedback_rounds < MAX_FEEDBACK_ROUNDS / 4,
                "budget {budget}: {st:?}"
            );
            // Each slice at most once loaded and once evicted.
            assert!(
                st.slices_loaded as usize <= s.slice_count()
                    && st.slices_evicted <= st.slices_loaded,
                "budget {budget}: {st:?}"
            );
            tried += 1;
            // The view still needs slices: they did not fit together with what it uses.
            let (needed, _) = s.feedback(&v);
            full += !needed.is_empty() as u32;
            let resident = s.resident_slices();
            let words = s.octree().words.clone();
            let again = s.update(&[v]);
            s.check_invariants().unwrap();
            assert_eq!(
                (again.slices_loaded, again.slices_evicted),
                (0, 0),
                "budget {budget}, {} needed: the second update changed the choice: {again:?}",
                needed.len()
            );
            assert_eq!(s.resident_slices(), resident);
            assert!(s.octree().words == words);
            assert!(again.converged);
        }
    }
    assert!(tried > 4 && full > 2, "{tried} budgets, {full} full");
}

/// The readers' pool keeps no buffer above [`KEEP_BYTES`]: a large block's buffer is a mapped
/// allocation of its own, given back to the OS when dropped. (The pool kept the largest
/// buffers it was given: after the largest blocks of a session they stayed in memory for
/// good, outside the budget, and grew with every larger block seen.)
#[test]
fn the_reader_pool_keeps_no_large_buffer() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 16 << 10);
    let s = Streamer::open(&path, opts(8 << 20)).unwrap();
    let words = KEEP_BYTES; // 4 × KEEP_BYTES bytes
    let mut big = s.shared.buffer(words);
    assert!(arena::is_mapped_size(big.capacity()), "{}", big.capacity());
    big.resize(words, 7);
    let before = s.shared.pool_bytes();
    s.shared.give_back(big);
    assert_eq!(s.shared.pool_bytes(), before);
    let mut small = s.shared.buffer(1000);
    assert!(!arena::is_mapped_size(small.capacity()));
    small.resize(1000, 7);
    s.shared.give_back(small);
    assert!(s.shared.pool_bytes() >= before + 4000);
    let again = s.shared.buffer(900);
    assert!(again.is_empty() && again.capacity() >= 1000);
}

/// An arena is one mapped allocation of exactly its pages' words, zero, at every budget (a
/// small arena served from the allocator's heaps stayed in memory after a budget change).
#[test]
fn arenas_are_mapped_allocations_at_every_budget() {
    let w = arena::arena_words(3);
    assert_eq!(w.len(), 3 * PAGE_DWORDS);
    assert!(w.iter().all(|&x| x == 0));
    assert!(arena::is_mapped_size(w.capacity()));
    let dir = tempfile::tempdir().unwrap();
    let path = sphere(dir.path(), AttributeKind::Dxt, false, 16 << 10);
    let mut s = Streamer::open(&path, opts(2 << 20)).unwrap();
    assert!(arena::is_mapped_size(s.octree.words.capacity()));
    s.update(&[]);
    for budget in [1 << 20, 3 << 20, 96 << 20, 2 << 20] {
        s.set_budget(budget).unwrap();
        assert!(arena::is_mapped_size(s.octree.words.capacity()));
        assert_eq!(s.octree.words.len(), s.arena_pages() as usize * PAGE_DWORDS);
        s.check_invariants().unwrap();
        s.update(&[]);
    }
}
