//! The streaming soak: random camera jumps and walks with random budgets changed mid-walk,
//! on the CPU and on Vulkan, with and without faults injected into the reader. After every
//! update: the invariants and the validator pass, the resident bytes (bookkeeping included)
//! stay within the budget, the frame equals the frame of a streamer with every slice at hand
//! cut to the same slices, and the process's RSS stays within the bound of the budget below.
//!
//! The RSS bound (BENCHMARKS.md): RSS − the RSS before the streamers opened ≤ the sum of
//! - the budget;
//! - the most bytes the two streamers have held outside their budgets so far
//!   ([`Streamer::held_bytes`]: the slices read and merged ahead, the buffers kept for reuse);
//! - the reference streamer's touched arena, directory and bookkeeping;
//! - 8 × the largest payload × the reader threads (the merges under way: payloads, block
//!   copies, new blocks);
//! - 16 MiB (the validator, the frames, the threads, the allocator).
//!
//! The held bytes count at their most so far, not as they are now: what the allocator gets
//! back below its mapping threshold stays with the process for the next allocations. The
//! streamer's arenas and its large buffers are mapped allocations that go back to the OS
//! when dropped (stream/arena.rs), so a budget that falls takes the RSS down with it; any
//! memory that grows with the frames outside these terms breaks the bound.
//!
//! CI runs a short soak on a generated sphere; the long one (`#[ignore]`):
//! `ESVO_SOAK=a.esvo,b.esvo [ESVO_SOAK_FRAMES=10000] [ESVO_SOAK_FAULT=none|checksum|error|short|slow]
//! [ESVO_SOAK_VULKAN=1] cargo test --release --test stream_soak -- --ignored --nocapture`.

mod common;
use common::same_frames;

use esvo::octree::validate::Validator;
use esvo::render::{self, Backend, Camera, RenderOptions};
use esvo::stream::{Fault, ReadAt, StreamOptions, Streamer, View};
use glam::DVec3;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn rss_bytes() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        .map_or(0, |kb| kb * 1024)
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum FaultKind {
    None,
    Checksum,
    Error,
    Short,
    Slow,
}

impl FaultKind {
    fn parse(s: &str) -> FaultKind {
        match s {
            "checksum" => FaultKind::Checksum,
            "error" => FaultKind::Error,
            "short" => FaultKind::Short,
            "slow" => FaultKind::Slow,
            _ => FaultKind::None,
        }
    }
}

#[derive(Debug, Default)]
struct Soak {
    frames: usize,
    budget_changes: usize,
    faults: usize,
    failed_slices: usize,
    violations: usize,
    /// Largest RSS − baseline − the bound's other terms, over the budget then (bytes).
    rss_over_budget_max: i64,
    /// Largest RSS − baseline (bytes) and the budget at that frame.
    rss_max: (u64, u64),
    /// Most bytes the streamer and the reference held outside their budgets (together).
    held_max: u64,
    frame_seconds: Vec<f64>,
}

struct Setup<'a> {
    path: &'a Path,
    frames: usize,
    budgets: (u64, u64),
    vulkan: bool,
    fault: FaultKind,
    seed: u64,
    width: u32,
    height: u32,
}

fn soak(c: Setup) -> Soak {
    let mut rng = common::Rng(c.seed);
    let threads = 3;
    let update = (c.fault == FaultKind::Slow).then_some(0.05);
    let open = |budget| {
        Streamer::open(
            c.path,
            StreamOptions {
                budget_bytes: budget,
                io_threads: threads,
                update_seconds: update,
                lod: 1.0,
            },
        )
        .unwrap()
    };
    let file_len = std::fs::metadata(c.path).unwrap().len();
    let baseline = rss_bytes();
    let mut reference = Streamer::open(
        c.path,
        StreamOptions {
            budget_bytes: 2 * file_len + (64 << 20),
            io_threads: 1,
            update_seconds: None,
            lod: 1.0,
        },
    )
    .unwrap();
    let largest = reference.largest_payload_bytes();
    let log_budget = |rng: &mut common::Rng| {
        let (lo, hi) = ((c.budgets.0 as f32).ln(), (c.budgets.1 as f32).ln());
        rng.range(lo, hi).exp() as u64
    };
    let mut budget = log_budget(&mut rng);
    let mut s = open(budget);
    // Faults: on about one slice in seven (by id), for every read of it.
    let kind = c.fault;
    let injected = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let count = injected.clone();
    s.set_fault_hook(Some(Arc::new(move |r: ReadAt| {
        let hit = r.slice % 7 == 3;
        let fault = match kind {
            FaultKind::None => Fault::None,
            FaultKind::Checksum if hit => Fault::Flip(r.slice as usize * 31),
            FaultKind::Error if hit => Fault::Error(std::io::ErrorKind::Other),
            FaultKind::Short => Fault::Short(1 + (r.slice as usize * 977) % 5000),
            FaultKind::Slow if hit => Fault::Delay(Duration::from_millis(30)),
            _ => Fault::None,
        };
        if fault != Fault::None {
            count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        fault
    })));
    let mut gpu = if c.vulkan {
        s.take_dirty_pages();
        common::vulkan(s.octree())
    } else {
        None
    };
    if c.vulkan && gpu.is_none() {
        return Soak::default();
    }
    let mut validator = Validator::default();
    validator.check_all(s.octree()).unwrap();
    let t = s.header.transform;
    let centre = DVec3::from_array(t.min) + DVec3::splat(t.size / 2.0);
    let size = t.size;
    let mut eye = centre + DVec3::new(0.0, 0.1, 1.2) * size;
    let mut dir = (centre - eye).normalize();
    let mut out = Soak::default();
    for i in 0..c.frames {
        if rng.range(0.0, 1.0) < 0.02 {
            budget = log_budget(&mut rng);
            if s.set_budget(budget).is_err() {
                budget = s.budget_bytes();
            }
            out.budget_changes += 1;
            validator = Validator::default();
            s.take_dirty_pages();
            validator.check_all(s.octree()).unwrap();
            if c.vulkan {
                gpu = common::vulkan(s.octree());
            }
        }
        if rng.range(0.0, 1.0) < 0.1 {
            // A jump: anywhere in or around the scene, looking anywhere.
            let r = |rng: &mut common::Rng| rng.range(-0.8, 0.8) as f64 * size;
            eye = centre + DVec3::new(r(&mut rng), r(&mut rng), r(&mut rng));
            dir = DVec3::new(r(&mut rng), r(&mut rng), r(&mut rng)).normalize_or(DVec3::Z);
        } else {
            // A walk: a small step and turn.
            let turn = |rng: &mut common::Rng| rng.range(-0.1, 0.1) as f64;
            dir = (dir + DVec3::new(turn(&mut rng), turn(&mut rng), turn(&mut rng)))
                .normalize_or(DVec3::Z);
            eye += dir * size * 0.01;
        }
        let cam = Camera {
            eye: eye.to_array(),
            look_at: (eye + dir).to_array(),
            up: if dir.y.abs() > 0.99 {
                [1.0, 0.0, 0.0]
            } else {
                [0.0, 1.0, 0.0]
            },
            fov: 60.0,
        };
        let t0 = Instant::now();
        let v = View::new(&cam, &s.header.transform, c.width, c.height);
        s.update(&[v]);
        let dirty = s.take_dirty_pages();
        let ro = RenderOptions {
            width: c.width,
            height: c.height,
            camera: cam,
            backend: Backend::Cpu,
            beam: true,
            contours: true,
            lod: 1.0,
        };
        let streamed = match gpu.as_mut() {
            Some(g) => {
                g.update(s.octree(), &dirty).unwrap();
                None
            }
            None => {
                validator
                    .update(s.octree(), &dirty)
                    .unwrap_or_else(|e| panic!("frame {i}: {e}"));
                Some(render::render(s.octree(), &ro))
            }
        };
        out.frame_seconds.push(t0.elapsed().as_secs_f64());
        s.check_invariants()
            .unwrap_or_else(|e| panic!("frame {i}: {e}"));
        if s.resident_bytes() > budget || s.peak_bytes() > budget {
            out.violations += 1;
        }
        reference.set_resident(&s.resident_slices()).unwrap();
        let want = render::render(reference.octree(), &ro);
        match (&streamed, gpu.as_mut()) {
            (Some(f), _) => assert!(same_frames(f, &want), "frame {i}: the frames differ"),
            (None, Some(g)) => {
                // The device holds the streamer's arena: its hits name that arena's
                // descriptors, so it is compared with the CPU frame of the same arena, and
                // that frame with the cut reference.
                let f = render::render(s.octree(), &ro);
                assert!(same_frames(&f, &want), "frame {i}: the frames differ");
                common::assert_gpu_matches(&format!("soak frame {i}"), g, s.octree(), &ro, &f)
            }
            _ => unreachable!(),
        }
        let rss = rss_bytes().saturating_sub(baseline);
        out.held_max = out.held_max.max(s.held_bytes() + reference.held_bytes());
        let allowance = reference.touched_bytes()
            + (reference.resident_bytes() - reference.arena_bytes())
            + out.held_max
            + (16 << 20)
            + 8 * largest * threads as u64;
        let over = rss as i64 - allowance as i64 - budget as i64;
        out.rss_over_budget_max = if i == 0 {
            over
        } else {
            out.rss_over_budget_max.max(over)
        };
        if rss > out.rss_max.0 {
            out.rss_max = (rss, budget);
        }
        out.frames += 1;
    }
    out.faults = injected.load(std::sync::atomic::Ordering::Relaxed);
    out.failed_slices = s.failed_slices().len();
    out
}

fn percentiles(v: &mut [f64]) -> String {
    v.sort_by(f64::total_cmp);
    let p = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] * 1e3;
    format!(
        "p50 {:.1} ms, p90 {:.1} ms, p99 {:.1} ms, max {:.1} ms",
        p(0.5),
        p(0.9),
        p(0.99),
        p(1.0)
    )
}

fn report(name: &str, mut r: Soak) -> Soak {
    let pct = percentiles(&mut r.frame_seconds);
    eprintln!(
        "soak {name}: {} frames, {} budget changes, {} faults injected, {} slices failed, {} budget violations, RSS max {:.1} MiB above the baseline (budget then {:.1} MiB), RSS over its bound by at most {:.1} MiB (held outside the budgets at most {:.1} MiB); update+render {pct}",
        r.frames,
        r.budget_changes,
        r.faults,
        r.failed_slices,
        r.violations,
        r.rss_max.0 as f64 / 1048576.0,
        r.rss_max.1 as f64 / 1048576.0,
        r.rss_over_budget_max as f64 / 1048576.0,
        r.held_max as f64 / 1048576.0,
    );
    r
}

#[test]
fn soak_on_a_generated_sphere_cpu_vulkan_and_every_fault() {
    let dir = tempfile::tempdir().unwrap();
    let path = common::stream_sphere_file(dir.path());
    let len = std::fs::metadata(&path).unwrap().len();
    let budgets = (256 << 10, 6 * len);
    for (fault, frames, vulkan) in [
        (FaultKind::None, 60, false),
        (FaultKind::Checksum, 20, false),
        (FaultKind::Error, 20, false),
        (FaultKind::Short, 20, false),
        (FaultKind::Slow, 20, false),
        (FaultKind::None, 10, true),
    ] {
        let r = report(
            &format!("sphere {fault:?} vulkan {vulkan}"),
            soak(Setup {
                path: &path,
                frames,
                budgets,
                vulkan,
                fault,
                seed: 11,
                width: 64,
                height: 48,
            }),
        );
        if vulkan && r.frames == 0 {
            continue;
        }
        assert_eq!(r.frames, frames);
        assert_eq!(r.violations, 0);
        assert!(r.budget_changes > 0);
        // On lavapipe the device's memory (the octree's copy, the driver, its compiled
        // shaders) is host memory of this process, which the streamer's bound does not
        // count: the RSS bound is checked on the CPU runs.
        if !vulkan {
            assert!(r.rss_over_budget_max <= 0, "{r:?}");
        }
        if matches!(fault, FaultKind::Checksum | FaultKind::Error) {
            assert!(r.faults > 0 && r.failed_slices > 0, "{r:?}");
        }
    }
}

#[test]
#[ignore]
fn soak_long() {
    let Ok(files) = std::env::var("ESVO_SOAK") else {
        eprintln!("ESVO_SOAK not set: nothing to soak");
        return;
    };
    let frames = std::env::var("ESVO_SOAK_FRAMES").map_or(10_000, |f| f.parse().unwrap());
    let fault = FaultKind::parse(&std::env::var("ESVO_SOAK_FAULT").unwrap_or_default());
    let vulkan = std::env::var("ESVO_SOAK_VULKAN").is_ok_and(|v| v == "1");
    for (k, f) in files.split(',').enumerate() {
        let r = report(
            &format!("{f} {fault:?} vulkan {vulkan}"),
            soak(Setup {
                path: Path::new(f),
                frames,
                budgets: (4 << 20, 512 << 20),
                vulkan,
                fault,
                seed: 20 + k as u64,
                width: 96,
                height: 72,
            }),
        );
        assert_eq!(r.violations, 0);
        // As in the CI soak: on lavapipe the device's memory is this process's, outside the
        // streamer's bound.
        if !vulkan {
            assert!(r.rss_over_budget_max <= 0, "{r:?}");
        }
    }
}
