//! Streaming under faults and load: faults injected into the reader (checksum failures, read
//! errors, short and slow reads) through its test hook, the file truncated or replaced while it
//! is streamed, and two renders streaming one file while a build writes a new version to its
//! path. Each failing slice fails alone, named, and renders coarser; nothing panics, hangs or
//! exceeds the budget.

mod common;
use common::{same_frames, stream_sphere_file as sphere_file};

use esvo::octree::validate::validate;
use esvo::octree::{file, AttributeKind};
use esvo::render::{self, Backend, Camera, Frame, RenderOptions};
use esvo::stream::{Fault, ReadAt, StreamOptions, Streamer, View};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

const W: u32 = 96;
const H: u32 = 72;

fn opts(budget: u64, threads: usize, update: Option<f64>) -> StreamOptions {
    StreamOptions {
        budget_bytes: budget,
        io_threads: threads,
        update_seconds: update,
        lod: 1.0,
    }
}

fn camera() -> Camera {
    Camera {
        eye: [0.0, 0.3, 2.5],
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 50.0,
    }
}

fn frame(s: &Streamer, cam: Camera) -> Frame {
    render::render(
        s.octree(),
        &RenderOptions {
            width: W,
            height: H,
            camera: cam,
            backend: Backend::Cpu,
            beam: true,
            contours: true,
            lod: 1.0,
        },
    )
}

fn everything(path: &Path) -> u64 {
    8 * std::fs::metadata(path).unwrap().len() + (1 << 20)
}

/// Stream until nothing changes, checking after every update.
fn settle(s: &mut Streamer, cam: Camera) {
    for _ in 0..50 {
        let v = View::new(&cam, &s.header.transform, W, H);
        let st = s.update(&[v]);
        s.check_invariants().unwrap();
        validate(s.octree()).unwrap();
        assert!(s.peak_bytes() <= s.budget_bytes());
        if st.converged && st.slices_loaded == 0 {
            return;
        }
    }
}

/// The ids of `victims` failed alone (each with a message naming it and `what`), the others
/// loaded; the frame is the reference frame with the same slices (the failed regions coarser).
fn assert_failed_alone(s: &Streamer, victims: &[u32], what: &str, path: &Path) {
    let failed = s.failed_slices();
    let ids: Vec<u32> = failed.iter().map(|f| f.0).collect();
    assert_eq!(ids, victims, "{failed:?}");
    for (id, msg) in &failed {
        assert!(
            msg.contains(&format!("slice {id} ")) && msg.contains(what),
            "{msg}"
        );
    }
    let mut reference = Streamer::open(path, opts(everything(path), 1, None)).unwrap();
    reference.set_resident(&s.resident_slices()).unwrap();
    assert!(same_frames(
        &frame(s, camera()),
        &frame(&reference, camera())
    ));
}

/// Slices of the file for faults: payloads of more than 4 KiB, leaves first.
fn deep_slices(path: &Path, n: usize) -> Vec<u32> {
    let f = file::read(path).unwrap();
    let mut v: Vec<u32> = (1..f.slices.len() as u32)
        .rev()
        .filter(|&i| f.slices[i as usize].len > 4096)
        .collect();
    v.sort_unstable_by_key(|&i| (f.slices[i as usize].child_count, i));
    v.truncate(n);
    v.sort_unstable();
    v
}

#[test]
fn checksum_failures_read_errors_and_short_reads_fail_alone_or_not_at_all() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_file(dir.path());
    let victims = deep_slices(&path, 3);
    assert_eq!(victims.len(), 3);
    for (fault, what) in [
        (Fault::Flip(5), "checksum"),
        (Fault::Error(std::io::ErrorKind::Other), "read failed"),
    ] {
        for threads in [1, 4] {
            let mut s = Streamer::open(&path, opts(everything(&path), threads, None)).unwrap();
            let v = victims.clone();
            let f = fault.clone();
            s.set_fault_hook(Some(Arc::new(move |r: ReadAt| {
                if v.contains(&r.slice) {
                    f.clone()
                } else {
                    Fault::None
                }
            })));
            s.update(&[]);
            s.check_invariants().unwrap();
            validate(s.octree()).unwrap();
            assert_failed_alone(&s, &victims, what, &path);
            assert_eq!(s.take_warnings().len(), victims.len());
            // Never retried.
            s.update(&[]);
            assert!(s.take_warnings().is_empty());
        }
    }
    // Short reads (a few bytes at a time, or one): the slices load as without them.
    let mut clean = Streamer::open(&path, opts(everything(&path), 1, None)).unwrap();
    clean.update(&[]);
    for k in [1usize, 7, 4097] {
        let mut s = Streamer::open(&path, opts(everything(&path), 3, None)).unwrap();
        let v = victims.clone();
        s.set_fault_hook(Some(Arc::new(move |r: ReadAt| {
            if v.contains(&r.slice) || r.slice.is_multiple_of(5) {
                Fault::Short(k)
            } else {
                Fault::None
            }
        })));
        s.update(&[]);
        s.check_invariants().unwrap();
        assert!(s.failed_slices().is_empty());
        assert_eq!(s.resident_slices(), clean.resident_slices());
        assert!(s.octree().words == clean.octree().words);
    }
}

#[test]
fn slow_reads_never_hold_an_update_past_its_time_budget() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_file(dir.path());
    let limit = 0.05;
    for threads in [1, 3] {
        let mut s = Streamer::open(&path, opts(everything(&path), threads, Some(limit))).unwrap();
        s.set_fault_hook(Some(Arc::new(|_: ReadAt| {
            Fault::Delay(Duration::from_millis(120))
        })));
        let cam = camera();
        let mut longest = 0f64;
        let t0 = Instant::now();
        let mut frames = 0;
        // The slices still load, a few per update, in the background.
        while s.resident_slices().len() < 8 {
            let v = View::new(&cam, &s.header.transform, W, H);
            let t = Instant::now();
            s.update(&[v]);
            longest = longest.max(t.elapsed().as_secs_f64());
            s.check_invariants().unwrap();
            validate(s.octree()).unwrap();
            frames += 1;
            assert!(t0.elapsed().as_secs() < 60, "no progress");
        }
        // (A placement after the deadline may finish: the bound is the time budget plus one
        // placement, far below a read's delay.)
        assert!(
            longest < limit + 0.1,
            "threads {threads}: an update took {longest:.3} s ({frames} updates)"
        );
        assert!(frames > 2, "{frames}");
        // Without the hook the rest loads as usual.
        s.set_fault_hook(None);
        settle(&mut s, cam);
        assert!(s.failed_slices().is_empty());
    }
}

#[test]
fn a_file_truncated_while_streamed_fails_the_slices_past_its_end_alone() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_file(dir.path());
    let f = file::read(&path).unwrap();
    let mut s = Streamer::open(&path, opts(everything(&path), 2, None)).unwrap();
    // Load the root's children only, then cut the file in the payload of the last slice's
    // parent's siblings: every slice whose payload ends past the cut fails.
    let first: Vec<u32> = (1..f.slices.len() as u32)
        .filter(|&i| f.slices[i as usize].parent == 0)
        .collect();
    s.set_resident(&first).unwrap();
    let cut = f.slices.iter().map(|x| x.offset).max().unwrap() - 1;
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(cut)
        .unwrap();
    s.update(&[]);
    s.check_invariants().unwrap();
    validate(s.octree()).unwrap();
    let gone: Vec<u32> = (1..f.slices.len() as u32)
        .filter(|&i| {
            let x = f.slices[i as usize];
            x.offset + x.len as u64 > cut && s.resident_slices().binary_search(&i).is_err()
        })
        .collect();
    let failed: Vec<u32> = s.failed_slices().iter().map(|f| f.0).collect();
    assert!(!failed.is_empty());
    for (id, msg) in s.failed_slices() {
        assert!(gone.contains(&id), "slice {id} failed: {msg}");
        assert!(
            msg.contains("read failed") && msg.contains("truncated"),
            "{msg}"
        );
    }
    assert!(s.resident_slices().len() > first.len());
}

#[test]
fn a_file_replaced_while_streamed_keeps_streaming_the_file_opened() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_file(dir.path());
    let copy = dir.path().join("copy.esvo");
    std::fs::copy(&path, &copy).unwrap();
    let mut s = Streamer::open(&path, opts(everything(&path) / 6, 2, None)).unwrap();
    let mut reference = Streamer::open(&copy, opts(everything(&path) / 6, 2, None)).unwrap();
    let cams = [
        camera(),
        Camera {
            eye: [0.0, 0.0, -0.75],
            ..camera()
        },
        Camera {
            eye: [0.6, 0.55, 0.2],
            fov: 40.0,
            ..camera()
        },
    ];
    for (i, cam) in cams.iter().enumerate() {
        if i == 1 {
            // An atomic replace (as `esvo build` writes): a new file renamed over the path.
            let tmp = dir.path().join("new.tmp");
            std::fs::write(&tmp, common::stream_sphere_bytes(0.3, AttributeKind::Dxt)).unwrap();
            std::fs::rename(&tmp, &path).unwrap();
        }
        let v = View::new(cam, &s.header.transform, W, H);
        s.update(&[v]);
        reference.update(&[v]);
        s.check_invariants().unwrap();
        assert!(s.failed_slices().is_empty());
        assert_eq!(s.resident_slices(), reference.resident_slices());
        assert!(s.octree().words == reference.octree().words, "camera {i}");
    }
}

/// A small closed mesh (an octahedron) as OBJ.
fn write_obj(path: &Path, scale: f64) {
    let v = [
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, -1.0, 0.0],
        [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0],
    ];
    let f = [
        [1, 3, 5],
        [3, 2, 5],
        [2, 4, 5],
        [4, 1, 5],
        [3, 1, 6],
        [2, 3, 6],
        [4, 2, 6],
        [1, 4, 6],
    ];
    let mut s = String::new();
    for p in v {
        s += &format!("v {} {} {}\n", p[0] * scale, p[1] * scale, p[2] * scale);
    }
    for t in f {
        s += &format!("f {} {} {}\n", t[0], t[1], t[2]);
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn two_renders_stream_one_file_while_a_build_writes_a_new_version_to_its_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = sphere_file(dir.path());
    let copy = dir.path().join("copy.esvo");
    std::fs::copy(&path, &copy).unwrap();
    let obj = dir.path().join("octahedron.obj");
    write_obj(&obj, 1.0);
    let budget = everything(&path) / 5;
    let cams: Vec<Camera> = (0..12)
        .map(|i| {
            let a = i as f64 * 0.5;
            Camera {
                eye: [2.0 * a.cos(), 0.4, 2.0 * a.sin()],
                ..camera()
            }
        })
        .collect();
    // The expected streams: the same cameras on an untouched copy.
    let expected: Vec<(Vec<u32>, Frame)> = {
        let mut r = Streamer::open(&copy, opts(budget, 2, None)).unwrap();
        cams.iter()
            .map(|c| {
                let v = View::new(c, &r.header.transform, W, H);
                r.update(&[v]);
                (r.resident_slices(), frame(&r, *c))
            })
            .collect()
    };
    let barrier = Arc::new(std::sync::Barrier::new(3));
    let renders: Vec<_> = (0..2)
        .map(|k| {
            let (path, cams, barrier) = (path.clone(), cams.clone(), barrier.clone());
            std::thread::spawn(move || {
                let mut s = Streamer::open(&path, opts(budget, 1 + k, None)).unwrap();
                barrier.wait();
                cams.iter()
                    .map(|c| {
                        let v = View::new(c, &s.header.transform, W, H);
                        s.update(&[v]);
                        s.check_invariants().unwrap();
                        assert!(s.failed_slices().is_empty());
                        (s.resident_slices(), frame(&s, *c))
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    barrier.wait();
    let out = common::esvo(&[
        "build",
        obj.to_str().unwrap(),
        "-o",
        path.to_str().unwrap(),
        "--levels",
        "9",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for r in renders {
        let got = r.join().unwrap();
        for (i, ((sa, fa), (sb, fb))) in got.iter().zip(&expected).enumerate() {
            assert_eq!(sa, sb, "frame {i}");
            assert!(same_frames(fa, fb), "frame {i}");
        }
    }
    // The path holds the new version now.
    let new = file::read(&path).unwrap();
    assert_eq!(new.header.levels, 9);
}
