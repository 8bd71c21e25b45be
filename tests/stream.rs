//! Streaming under a memory budget: the budget is never exceeded, a budget that holds
//! everything gives the fully loaded frames exactly, evicting everything and reloading gives the
//! same frames, many reader threads and random camera jumps keep the bookkeeping consistent, a
//! corrupted slice fails alone, and the Vulkan ray caster renders the streamed octree too.

mod common;
use common::{same_frames, vulkan, Rng};

use esvo::octree::validate::{validate, Validator};
use esvo::octree::{file, layout, AttributeKind, Octree};
use esvo::render::{self, Backend, Camera, RenderOptions, Shade};
use esvo::stream::{StreamOptions, Streamer, View};
use std::path::{Path, PathBuf};

const W: u32 = 128;
const H: u32 = 96;

/// A sphere at level 11 with contours and DXT attributes, written with 16 KiB slices so that it
/// has many of them.
fn sphere_file(dir: &Path, attributes: AttributeKind) -> (PathBuf, Octree) {
    let (tree, t) = common::stream_sphere(0.4, attributes);
    let bytes = file::encode_with_slice_bytes(&tree, t, 16 << 10).unwrap();
    let path = dir.join(format!("sphere-{}.esvo", attributes.name()));
    std::fs::write(&path, bytes).unwrap();
    (path, layout(&tree, t).unwrap())
}

fn opts(camera: Camera) -> RenderOptions {
    RenderOptions {
        width: W,
        height: H,
        camera,
        backend: Backend::Cpu,
        beam: true,
        contours: true,
        lod: 1.0,
    }
}

fn stream_opts(budget: u64, threads: usize) -> StreamOptions {
    StreamOptions {
        budget_bytes: budget,
        io_threads: threads,
        update_seconds: None,
        lod: 1.0,
    }
}

fn view(s: &Streamer, cam: &Camera) -> View {
    View::new(cam, &s.header.transform, W, H)
}

/// The streamed octree is the full one cut lower: from the root down, every descriptor has the
/// same valid and contour masks, contours and colours/normals as the full octree's at the same
/// place, and its non-leaf children are a subset of the full one's. Checks every link the
/// streamer wrote (also after compaction moved blocks).
fn assert_prefix_of(s: &Octree, full: &Octree) {
    let mut stack = vec![(s.root.unwrap(), full.root.unwrap())];
    let mut n = 0;
    while let Some((a, b)) = stack.pop() {
        n += 1;
        let (da, db) = (s.descriptor(a), full.descriptor(b));
        assert_eq!(da.valid_mask(), db.valid_mask(), "descriptor {a}");
        assert_eq!(da.contour_mask(), db.contour_mask(), "descriptor {a}");
        assert_eq!(da.nonleaf_mask() & !db.nonleaf_mask(), 0, "descriptor {a}");
        for c in 0..8 {
            if da.valid_mask() >> c & 1 == 0 {
                continue;
            }
            assert_eq!(
                s.contour(a, c),
                full.contour(b, c),
                "descriptor {a} child {c}"
            );
            assert_eq!(
                s.voxel_attributes(a, c),
                full.voxel_attributes(b, c),
                "descriptor {a} child {c}"
            );
        }
        let (ga, gb) = (s.child_group(a), full.child_group(b));
        for c in 0..8u32 {
            if da.nonleaf_mask() >> c & 1 != 0 {
                let ra = (da.nonleaf_mask() as u32 & ((1 << c) - 1)).count_ones();
                let rb = (db.nonleaf_mask() as u32 & ((1 << c) - 1)).count_ones();
                stack.push((ga + 2 * ra, gb + 2 * rb));
            }
        }
    }
    assert!(n > 0);
}

/// Resident bytes with every slice loaded.
fn resident_size_of_everything(path: &Path) -> u64 {
    let file_len = std::fs::metadata(path).unwrap().len();
    let mut s = Streamer::open(path, stream_opts(8 * file_len + (1 << 20), 2)).unwrap();
    s.update(&[view(&s, &cameras()[0])]);
    assert_eq!(s.resident_slices().len(), s.slice_count());
    s.resident_bytes()
}

fn cameras() -> Vec<Camera> {
    vec![
        Camera {
            eye: [0.0, 0.3, 2.5],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 50.0,
        },
        // Close to the surface: the deep slices there matter, the far side's do not.
        Camera {
            eye: [0.0, 0.0, -0.75],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 60.0,
        },
        Camera {
            eye: [0.6, 0.55, 0.2],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 40.0,
        },
    ]
}

#[test]
fn a_budget_that_holds_everything_gives_the_fully_loaded_frames() {
    let dir = tempfile::tempdir().unwrap();
    for attributes in [AttributeKind::Dxt, AttributeKind::Raw, AttributeKind::None] {
        let (path, full) = sphere_file(dir.path(), attributes);
        let file_len = std::fs::metadata(&path).unwrap().len();
        let mut s = Streamer::open(&path, stream_opts(4 * file_len + (1 << 20), 2)).unwrap();
        assert!(s.slice_count() > 20, "{} slices", s.slice_count());
        for cam in cameras() {
            let st = s.update(&[view(&s, &cam)]);
            assert!(st.converged);
            s.check_invariants().unwrap();
            validate(s.octree()).unwrap();
            assert_eq!(
                s.resident_slices().len(),
                s.slice_count(),
                "everything fits"
            );
            let ro = opts(cam);
            let a = common::trace_frame(s.octree(), &ro);
            let b = common::trace_frame(&full, &ro);
            assert!(
                same_frames(&a, &b),
                "{attributes:?}: streamed frame differs"
            );
            let ia = render::shade(s.octree(), &a, &ro, Shade::Color);
            let ib = render::shade(&full, &b, &ro, Shade::Color);
            assert!(ia == ib, "{attributes:?}: colours differ");
        }
    }
}

#[test]
fn budget_holds_and_evicting_everything_then_reloading_gives_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let (path, full) = sphere_file(dir.path(), AttributeKind::Dxt);
    let everything = resident_size_of_everything(&path);
    // Half of what everything takes (the blocks are compact now, so half holds about what a third
    // held when every slice was its own block with far-pointer slots; what matters is that
    // not everything fits).
    let budget = everything / 2;
    let mut s = Streamer::open(&path, stream_opts(budget, 3)).unwrap();
    let mut frames = Vec::new();
    let mut images = Vec::new();
    for cam in cameras() {
        let st = s.update(&[view(&s, &cam)]);
        s.check_invariants().unwrap();
        assert!(s.resident_bytes() <= budget && s.peak_bytes() <= budget);
        validate(s.octree()).unwrap();
        assert_prefix_of(s.octree(), &full);
        assert!(st.slices_loaded > 0 || !frames.is_empty());
        assert!(
            s.resident_slices().len() < s.slice_count(),
            "half cannot hold it all"
        );
        let f = common::trace_frame(s.octree(), &opts(cam));
        assert!(f.hits.iter().any(|h| h.is_some()));
        // Shade now: hits name descriptor addresses of this moment's arena.
        images.push(render::to_srgb8(&render::shade(
            s.octree(),
            &f,
            &opts(cam),
            Shade::Color,
        )));
        frames.push(f);
    }
    // Streamed frames at half the full size stay close to the full ones where it matters
    // (the near camera sees fine voxels).
    let near = &frames[1];
    let full_near = common::trace_frame(&full, &opts(cameras()[1]));
    let same_level = near
        .hits
        .iter()
        .zip(&full_near.hits)
        .filter(|(a, b)| matches!((a, b), (Some(a), Some(b)) if a.level == b.level))
        .count();
    let hits = full_near.hits.iter().flatten().count();
    let ro = opts(cameras()[1]);
    let full_img = render::to_srgb8(&render::shade(&full, &full_near, &ro, Shade::Color));
    let flip = esvo::compare::diff_rgb8(W, H, &images[1], &full_img);
    eprintln!(
        "near view at half the full size: {same_level} of {hits} pixels at full resolution, FLIP mean {:.4}",
        flip.flip_mean
    );
    assert!(same_level * 2 >= hits, "{same_level} of {hits}");
    assert!(flip.flip_mean <= 0.05, "FLIP {}", flip.flip_mean);
    // Evict everything, then reload the last view: the same frame.
    let last = *cameras().last().unwrap();
    let before = frames.pop().unwrap();
    assert!(s.evict_all() > 0);
    s.check_invariants().unwrap();
    assert_eq!(s.resident_slices(), vec![0]);
    s.update(&[view(&s, &last)]);
    s.check_invariants().unwrap();
    let again = common::trace_frame(s.octree(), &opts(last));
    assert!(same_frames(&before, &again), "reloaded frame differs");
}

#[test]
fn random_jumps_with_many_reader_threads_keep_every_invariant() {
    let dir = tempfile::tempdir().unwrap();
    let (path, full) = sphere_file(dir.path(), AttributeKind::Dxt);
    let all = resident_size_of_everything(&path);
    let mut rng = Rng(7);
    let mut total = esvo::stream::UpdateStats::default();
    for (threads, budget) in [(8, all / 3), (16, all / 8), (1, all / 2)] {
        let mut s = Streamer::open(&path, stream_opts(budget, threads)).unwrap();
        let mut reference = Streamer::open(&path, stream_opts(budget, 1)).unwrap();
        for step in 0..25 {
            let eye = [
                rng.range(-1.2, 1.2) as f64,
                rng.range(-1.2, 1.2) as f64,
                rng.range(-1.2, 1.2) as f64,
            ];
            let cam = Camera {
                eye,
                look_at: [0.0, 0.0, 0.0],
                up: [0.0, 1.0, 0.0],
                fov: rng.range(20.0, 90.0) as f64,
            };
            let v = view(&s, &cam);
            let st = s.update(&[v]);
            s.check_invariants()
                .unwrap_or_else(|e| panic!("threads {threads}, step {step}: {e}"));
            validate(s.octree()).unwrap();
            assert_prefix_of(s.octree(), &full);
            assert!(s.peak_bytes() <= budget);
            // The same as one reader thread: the reads run in parallel, the placement in order.
            reference.update(&[v]);
            assert_eq!(
                s.resident_slices(),
                reference.resident_slices(),
                "step {step}"
            );
            assert!(
                s.octree().words == reference.octree().words,
                "step {step}: arenas differ"
            );
            total += st;
            // Compaction moves blocks; the octree stays the same tree, the frame the same.
            if step % 3 == 2 {
                let ro = opts(cam);
                let before = common::trace_frame(s.octree(), &ro);
                total.blocks_moved += s.compact();
                s.check_invariants().unwrap();
                validate(s.octree()).unwrap();
                assert_prefix_of(s.octree(), &full);
                assert!(same_frames(&before, &common::trace_frame(s.octree(), &ro)));
                reference.compact();
            }
        }
    }
    // The jumps exercised eviction and compaction, merges, splits and unloads.
    assert!(
        total.slices_evicted > 0 && total.blocks_moved > 0,
        "{total:?}"
    );
    assert!(
        total.merges == total.slices_loaded && total.splits > 0 && total.unmerges > 0,
        "{total:?}"
    );
}

#[test]
fn a_corrupted_slice_fails_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (path, full) = sphere_file(dir.path(), AttributeKind::Dxt);
    let f = file::read(&path).unwrap();
    // Damage the payload of a deep slice.
    let victim = (1..f.slices.len())
        .rev()
        .find(|&i| f.slices[i].len > 64)
        .unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[f.slices[victim].offset as usize + 17] ^= 0x10;
    let bad = dir.path().join("bad.esvo");
    std::fs::write(&bad, &bytes).unwrap();
    assert!(
        file::read(&bad).is_err(),
        "the whole-file reader rejects it"
    );
    let file_len = bytes.len() as u64;
    let mut s = Streamer::open(&bad, stream_opts(4 * file_len + (1 << 20), 2)).unwrap();
    let cam = cameras()[0];
    s.update(&[view(&s, &cam)]);
    s.check_invariants().unwrap();
    let failed = s.failed_slices();
    assert_eq!(failed.len(), 1, "{failed:?}");
    assert_eq!(failed[0].0, victim as u32);
    assert!(failed[0].1.contains(&format!("slice {victim}")) && failed[0].1.contains("checksum"));
    let warnings = s.take_warnings();
    assert_eq!(warnings.len(), 1);
    // Everything else loaded (the failed slice's descendants cannot).
    let resident = s.resident_slices().len();
    assert!(resident + 1 + descendants(&f.slices, victim) == s.slice_count());
    // It renders: the damaged region at the coarser level, the rest as the full octree.
    let ro = opts(cam);
    let a = common::trace_frame(s.octree(), &ro);
    let b = common::trace_frame(&full, &ro);
    let differ = a
        .hits
        .iter()
        .zip(&b.hits)
        .filter(|(x, y)| x.map(|h| (h.t, h.level)) != y.map(|h| (h.t, h.level)))
        .count();
    assert!(differ < (W * H) as usize / 4, "{differ} pixels differ");
    // A second update does not retry it.
    s.update(&[view(&s, &cam)]);
    assert!(s.take_warnings().is_empty());
}

fn descendants(slices: &[file::SliceInfo], i: usize) -> usize {
    let s = &slices[i];
    (s.first_child..s.first_child + s.child_count)
        .map(|c| 1 + descendants(slices, c as usize))
        .sum()
}

#[test]
fn bad_budgets_and_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = sphere_file(dir.path(), AttributeKind::Dxt);
    let e = Streamer::open(&path, stream_opts(10_000, 1)).err().unwrap();
    assert!(e.to_string().contains("budget"), "{e}");
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[200] ^= 1; // the directory
    let bad = dir.path().join("bad.esvo");
    std::fs::write(&bad, &bytes).unwrap();
    let e = Streamer::open(&bad, stream_opts(1 << 24, 1)).err().unwrap();
    assert!(e.to_string().contains("directory"), "{e}");
    assert!(Streamer::open(&dir.path().join("none.esvo"), stream_opts(1 << 24, 1)).is_err());
}

#[test]
fn vulkan_renders_the_streamed_octree() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = sphere_file(dir.path(), AttributeKind::Dxt);
    let all = resident_size_of_everything(&path);
    let mut s = Streamer::open(&path, stream_opts(all / 2, 2)).unwrap();
    let Some(mut gpu) = vulkan(s.octree()) else {
        return;
    };
    s.take_dirty_pages();
    let mut refused = 0;
    for cam in cameras() {
        s.update(&[view(&s, &cam)]);
        let dirty = s.take_dirty_pages();
        // A block that changed, corrupted: refused (only blocks that changed are checked again,
        // and they are checked in full).
        // (None when the update changed nothing but the trunk, which holds the root.)
        if let Some(bad) = corrupt_a_changed_block(s.octree(), &dirty) {
            let e = gpu.update(&bad, &dirty).unwrap_err();
            assert!(e.to_string().contains("validation"), "{e}");
            refused += 1;
            // The refused update left the device copy behind: the next one copies everything.
            gpu.update(s.octree(), &[]).unwrap();
        } else {
            gpu.update(s.octree(), &dirty).unwrap();
        }
        let ro = opts(cam);
        let cpu = common::trace_frame(s.octree(), &ro);
        common::assert_gpu_matches("streamed sphere", &mut gpu, s.octree(), &ro, &cpu);
    }
    assert!(refused > 0);
}

/// A copy of `o` with an empty valid mask in the first descriptor of a block (not the root's)
/// that has a page in `dirty` and a descriptor first, if there is one.
fn corrupt_a_changed_block(o: &Octree, dirty: &[u32]) -> Option<Octree> {
    let page = esvo::octree::PAGE_DWORDS as u32;
    let root_block = o
        .blocks
        .iter()
        .position(|b| b.start <= o.root.unwrap() && o.root.unwrap() < b.start + b.len);
    let first = |b: &esvo::octree::block::BlockRange| {
        b.start as usize + esvo::octree::block::node_align(o.attributes)
    };
    let (_, b) = o.blocks.iter().enumerate().find(|&(i, b)| {
        Some(i) != root_block
            && dirty.contains(&(b.start / page))
            && o.words[first(b)] >> 8 & 0xff != 0
    })?;
    let mut bad = o.clone();
    bad.words[first(b)] &= !0xff00;
    Some(bad)
}

#[test]
fn incremental_validation_checks_the_changed_blocks_and_refuses_corruption() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = sphere_file(dir.path(), AttributeKind::Dxt);
    let all = resident_size_of_everything(&path);
    let mut s = Streamer::open(&path, stream_opts(all / 3, 2)).unwrap();
    let mut v = Validator::default();
    v.check_all(s.octree()).unwrap();
    s.take_dirty_pages();
    let mut rng = Rng(11);
    let mut partial = 0;
    for step in 0..30 {
        let cam = Camera {
            eye: [
                rng.range(-1.2, 1.2) as f64,
                rng.range(-1.2, 1.2) as f64,
                rng.range(-1.2, 1.2) as f64,
            ],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: rng.range(20.0, 90.0) as f64,
        };
        s.update(&[view(&s, &cam)]);
        if step % 4 == 3 {
            s.compact();
        }
        let dirty = s.take_dirty_pages();
        if step % 5 == 4 && !dirty.is_empty() {
            // Refused, then everything is checked again.
            let Some(bad) = corrupt_a_changed_block(s.octree(), &dirty) else {
                continue;
            };
            assert!(validate(&bad).is_err());
            assert!(v.update(&bad, &dirty).is_err(), "step {step}");
            v.update(s.octree(), &dirty).unwrap();
            assert_eq!(v.checked_blocks(), s.octree().blocks.len());
            continue;
        }
        v.update(s.octree(), &dirty)
            .unwrap_or_else(|e| panic!("step {step}: {e}"));
        validate(s.octree()).unwrap();
        partial += (v.checked_blocks() < s.octree().blocks.len()) as u32;
    }
    assert!(
        partial > 10,
        "{partial} updates checked fewer than all blocks"
    );
}

#[test]
fn render_command_streams_frames_and_paths() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (path, _) = sphere_file(d, AttributeKind::Dxt);
    let f = path.to_str().unwrap();
    let p = |n: &str| d.join(n).to_str().unwrap().to_string();
    let budget = (resident_size_of_everything(&path) / 3).to_string();
    // One frame under a budget.
    let r = common::esvo(&[
        "render",
        f,
        "-o",
        &p("one.png"),
        "--res",
        "96x72",
        "--memory-budget",
        &budget,
        "--json",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let j: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    for k in [
        "resident_bytes",
        "budget_bytes",
        "slices_loaded",
        "slices_evicted",
        "io_bytes",
        "io_seconds",
        "seconds",
    ] {
        assert!(j.get(k).is_some_and(|v| !v.is_null()), "no {k} in {j}");
    }
    assert!(j["resident_bytes"].as_u64().unwrap() <= budget.parse::<u64>().unwrap());
    assert!(d.join("one.png").exists());
    // A camera path from keyframes, every frame under the budget.
    std::fs::write(
        d.join("walk.json"),
        r#"{"keyframes": [{"eye": [0, 0.3, 2.5], "look_at": [0, 0, 0]}, {"eye": [0.6, 0.55, 0.2], "look_at": [0, 0, 0]}], "frames": 6}"#,
    )
    .unwrap();
    let walk = p("walk.json");
    let mut args = vec!["render", f, "--path", &walk];
    let (o, a) = (p("frames/%03d.png"), p("frames/%03d.exr"));
    args.extend([
        "-o",
        &o,
        "--aux",
        &a,
        "--res",
        "96x72",
        "--memory-budget",
        &budget,
        "--json",
    ]);
    let r = common::esvo(&args);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let j: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let frames = j["per_frame"].as_array().unwrap();
    assert_eq!(frames.len(), 6);
    for (i, fr) in frames.iter().enumerate() {
        assert!(fr["peak_resident_bytes"].as_u64().unwrap() <= budget.parse::<u64>().unwrap());
        assert!(d.join(format!("frames/{i:03}.png")).exists());
        assert!(d.join(format!("frames/{i:03}.exr")).exists());
    }
    // Errors: a bad budget, a path without a frame pattern, a mesh.
    let bad = common::esvo(&["render", f, "-o", &p("x.png"), "--memory-budget", "lots"]);
    assert_eq!(bad.status.code(), Some(2));
    let bad = common::esvo(&["render", f, "--path", &p("walk.json"), "-o", &p("x.png")]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("pattern"));
    let bad = common::esvo(&["render", f, "-o", &p("x.png"), "--memory-budget", "1000"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("budget"));
    // The Vulkan back end streams the same frames.
    if vulkan(&full_octree(&path)).is_some() {
        let r = common::esvo(&[
            "render",
            f,
            "-o",
            &p("g.png"),
            "--aux",
            &p("g.exr"),
            "--res",
            "96x72",
            "--memory-budget",
            &budget,
            "--backend",
            "vulkan",
            "--json",
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let c = common::esvo(&[
            "render",
            f,
            "-o",
            &p("c.png"),
            "--aux",
            &p("c.exr"),
            "--res",
            "96x72",
            "--memory-budget",
            &budget,
        ]);
        assert!(c.status.success());
        let diff = common::esvo(&["diff", &p("g.png"), &p("c.png"), "--max-flip-mean", "0.002"]);
        assert!(
            diff.status.success(),
            "{}",
            String::from_utf8_lossy(&diff.stdout)
        );
    }
}

fn full_octree(path: &Path) -> Octree {
    let f = file::read(path).unwrap();
    layout(&f.tree, f.header.transform).unwrap()
}

/// Cost of validating the streamed octree before each device update, the whole octree against
/// only what changed (not a check: prints the times). `ESVO_FILE=scene.esvo ESVO_PATH=path.json
/// cargo test --release --test stream validation_cost -- --ignored --nocapture`.
#[test]
#[ignore]
fn validation_cost() {
    let (Ok(file), Ok(walk)) = (std::env::var("ESVO_FILE"), std::env::var("ESVO_PATH")) else {
        return;
    };
    let budget = std::env::var("ESVO_BUDGET_MIB").map_or(256, |b| b.parse().unwrap()) << 20;
    let frames: usize = std::env::var("ESVO_FRAMES").map_or(100, |f| f.parse().unwrap());
    let cams = esvo::stream::read_path(Path::new(&walk)).unwrap();
    let mut s = Streamer::open(Path::new(&file), stream_opts(budget, 4)).unwrap();
    let mut v = Validator::default();
    v.check_all(s.octree()).unwrap();
    s.take_dirty_pages();
    let (mut whole, mut incremental, mut checked, mut blocks) = (0.0, 0.0, 0, 0);
    let n = cams.len().min(frames);
    for (i, cam) in cams.iter().take(n).enumerate() {
        let mut views = vec![View::new(cam, &s.header.transform, 512, 384)];
        if let Some(next) = cams.get(i + 1) {
            views.push(View::new(next, &s.header.transform, 512, 384));
        }
        s.update(&views);
        let dirty = s.take_dirty_pages();
        let t = std::time::Instant::now();
        validate(s.octree()).unwrap();
        whole += t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        v.update(s.octree(), &dirty).unwrap();
        incremental += t.elapsed().as_secs_f64();
        checked += v.checked_blocks();
        blocks += s.octree().blocks.len();
    }
    eprintln!(
        "{n} frames, {} MiB: validate the whole octree {:.2} ms per frame, only what changed {:.2} ms per frame ({checked} of {blocks} blocks checked in full)",
        budget >> 20,
        1e3 * whole / n as f64,
        1e3 * incremental / n as f64
    );
}
