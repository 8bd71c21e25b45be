//! The beam pass never changes a hit: with the beam on, every pixel's hit record (t, position,
//! voxel and level, bit for bit; only the iteration count may differ) is the one the same ray
//! gives with the beam off, for random cameras inside and outside the scene, for every LOD and
//! supersampling the command line offers, on every back end (CPU packets, CPU scalar, Vulkan and
//! wgpu; lavapipe in CI, where a missing device fails the device tests).
//!
//! `beam_is_exact_on_the_shared_scenes` (ignored: minutes) does the same on SIBENIK,
//! CONFERENCE and SPONZA at levels 10-14 (`ESVO_BEAM_LEVELS=10..14`, `ESVO_BEAM_CAMERAS=N`,
//! `ESVO_BEAM_VULKAN=1` for the Vulkan part, `ESVO_BEAM_OCTREES=DIR` to read `DIR/SCENE-LEVEL.esvo`
//! where it exists instead of building it, `ESVO_BEAM_SCENES=sibenik,sponza` for some scenes).

mod common;
use common::Rng;

use esvo::octree::transform::Transform;
use esvo::octree::{layout, AttributeKind, Octree};
use esvo::render::{Backend, Camera, Tracer, TracerOptions};
use esvo::shapes::{self, ShapeOptions, VoxelSet};
use glam::DVec3;

const LODS: [f32; 4] = [0.0, 1.0, 2.0, 4.0];
const SUPERSAMPLES: [u32; 3] = [1, 2, 4];

/// A hit's record without its iteration count: t, position, node, child and level bits.
fn record(h: &Option<esvo::cpu_trace::Hit>) -> Option<[u32; 7]> {
    common::hit_bits(h).map(|b| std::array::from_fn(|i| b[i]))
}

/// A random camera: inside the octree's cube (the eye anywhere in it, looking anywhere), or
/// outside it (1.2 to 4 cube sizes from its centre, looking near the centre); fov 30-90 degrees.
fn random_camera(rng: &mut Rng, t: &Transform, inside: bool) -> Camera {
    let c = DVec3::from_array(t.min) + DVec3::splat(t.size * 0.5);
    let (eye, look_at) = if inside {
        let eye = DVec3::from_array(t.min) + rng.point_in(0.02, 0.98).as_dvec3() * t.size;
        (eye, eye + rng.direction().as_dvec3())
    } else {
        let eye = c + rng.direction().as_dvec3() * t.size * rng.range(1.2, 4.0) as f64;
        (eye, c + rng.point_in(-0.25, 0.25).as_dvec3() * t.size)
    };
    Camera {
        eye: eye.to_array(),
        look_at: look_at.to_array(),
        up: rng.direction().as_dvec3().to_array(),
        fov: rng.range(30.0, 90.0) as f64,
    }
}

/// What the comparisons found.
#[derive(Default)]
struct Tally {
    frames: usize,
    pixels: usize,
    hits: usize,
    differing: usize,
    /// Of those, the pixels whose voxel (or hit / miss) differs, not only t or the position.
    other_voxel: usize,
    /// The largest |t_on - t_off| / t_off where both hit.
    t_rel_max: f64,
    /// The first few differences.
    shown: Vec<String>,
}

impl Tally {
    fn check(&self, what: &str) {
        eprintln!(
            "{what}: {} frames, {} pixels ({} hits), {} differ with the beam, {} of them in the voxel hit (t rel max {:.2e})",
            self.frames, self.pixels, self.hits, self.differing, self.other_voxel, self.t_rel_max
        );
        assert!(
            self.differing == 0,
            "{what}: {} of {} pixels differ with the beam on: {:#?}",
            self.differing,
            self.pixels,
            self.shown
        );
        assert!(
            self.hits > self.pixels / 10,
            "{what}: too few hits to mean anything"
        );
    }
}

/// Trace `cam` with the beam on and off for every LOD and supersampling on `tracer`, and add
/// what differs to `tally`.
fn compare(
    name: &str,
    tracer: &mut Tracer,
    o: &Octree,
    cam: &Camera,
    (w, h): (u32, u32),
    tally: &mut Tally,
) {
    let base = tracer.options().clone();
    for lod in LODS {
        for supersample in SUPERSAMPLES {
            let mut frames = [true, false].map(|beam| {
                tracer
                    .set_options(TracerOptions {
                        beam,
                        lod,
                        supersample,
                        ..base.clone()
                    })
                    .unwrap();
                tracer.trace(o, cam, w, h).unwrap().frame
            });
            let [on, off] = &mut frames;
            tally.frames += 1;
            tally.pixels += off.hits.len();
            for (i, (a, b)) in on.hits.iter().zip(&off.hits).enumerate() {
                tally.hits += b.is_some() as usize;
                if let (Some(a), Some(b)) = (a, b) {
                    if b.t > 0.0 {
                        let rel = ((a.t as f64 - b.t as f64) / b.t as f64).abs();
                        tally.t_rel_max = tally.t_rel_max.max(rel);
                    }
                }
                if record(a) != record(b) {
                    tally.differing += 1;
                    let voxel =
                        |h: &Option<esvo::cpu_trace::Hit>| h.map(|h| (h.node, h.child, h.level));
                    tally.other_voxel += (voxel(a) != voxel(b)) as usize;
                    if tally.shown.len() < 6 {
                        tally.shown.push(format!(
                            "{name} {cam:?} lod {lod} supersample {supersample} sample ({}, {}): on {a:?}, off {b:?}",
                            i as u32 % on.width,
                            i as u32 / on.width
                        ));
                    }
                }
            }
        }
    }
    tracer.set_options(base).unwrap();
}

/// The generated scenes: the device tests' sphere (contours, DXT) and box (raw), and a room
/// (the inside of a box shell at level 7 with pillars, beams and scattered single voxels: thin
/// geometry that the corner rays of a block can pass by, seen from inside and out).
fn scenes() -> Vec<(&'static str, Octree)> {
    let t = Transform {
        min: [-2.0, -2.0, -2.0],
        size: 4.0,
    };
    let mut out: Vec<(&'static str, Octree)> = common::gpu_octrees()
        .into_iter()
        .filter(|(n, _)| matches!(*n, "sphere-dxt" | "box-raw"))
        .collect();
    let mut rng = Rng(0x6265_616d);
    let (lo, hi) = (8u32, 119u32);
    let mut v = Vec::new();
    for a in lo..=hi {
        for b in lo..=hi {
            for axis in 0..3 {
                for c in [lo, hi] {
                    let mut p = [0; 3];
                    p[axis] = c;
                    p[(axis + 1) % 3] = a;
                    p[(axis + 2) % 3] = b;
                    v.push(p);
                }
            }
        }
    }
    for _ in 0..24 {
        // A pillar along a random axis, one or two voxels thick.
        let axis = rng.index(3);
        let x = lo + rng.below((hi - lo) as u64) as u32;
        let y = lo + rng.below((hi - lo) as u64) as u32;
        for s in lo..=hi {
            for dx in 0..1 + rng.below(2) as u32 {
                let mut p = [0; 3];
                p[axis] = s;
                p[(axis + 1) % 3] = (x + dx).min(hi);
                p[(axis + 2) % 3] = y;
                v.push(p);
            }
        }
    }
    for _ in 0..600 {
        v.push([0; 3].map(|_| lo + rng.below((hi - lo) as u64) as u32));
    }
    let room = shapes::generate(&VoxelSet::new(7, v), ShapeOptions::new(7));
    out.push(("room", layout(&room, t).unwrap()));
    // A sphere whose contours stop refinement early (variable depth: the fine rays' LOD and
    // the leaves meet the beam at many levels).
    let shallow = shapes::generate(
        &shapes::Sphere {
            center: DVec3::new(0.45, 0.5, 0.55),
            radius: 0.3,
        },
        ShapeOptions {
            levels: 10,
            attributes: AttributeKind::None,
            contours: true,
            stop_level: Some(6),
        },
    );
    out.push(("sphere-shallow", layout(&shallow, t).unwrap()));
    out
}

/// Every generated scene, `cameras` random cameras inside and as many outside, on `backend`
/// (`None`: no device here, outside CI).
fn beam_is_exact_on(backend: Backend, cameras: usize, size: (u32, u32)) {
    let mut tally = Tally::default();
    for (k, (name, o)) in scenes().into_iter().enumerate() {
        let opts = TracerOptions {
            backend,
            ..TracerOptions::default()
        };
        let made = Tracer::new(&o, opts);
        let mut tracer = if matches!(backend, Backend::Vulkan | Backend::Wgpu) {
            let Some(t) = common::on_device(made) else {
                return;
            };
            t
        } else {
            made.unwrap()
        };
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ k as u64);
        for i in 0..2 * cameras {
            let cam = random_camera(&mut rng, &o.transform, i % 2 == 0);
            compare(name, &mut tracer, &o, &cam, size, &mut tally);
        }
    }
    tally.check(&format!("beam on vs off, {}", backend.name()));
}

#[test]
fn beam_is_exact_on_cpu_packets() {
    beam_is_exact_on(Backend::Cpu, 8, (96, 72));
}

#[test]
fn beam_is_exact_on_cpu_scalar() {
    beam_is_exact_on(Backend::CpuScalar, 3, (96, 72));
}

#[test]
fn beam_is_exact_on_vulkan() {
    beam_is_exact_on(Backend::Vulkan, 2, (64, 48));
}

#[test]
fn beam_is_exact_on_wgpu() {
    beam_is_exact_on(Backend::Wgpu, 1, (64, 48));
}

/// SIBENIK, CONFERENCE and SPONZA built at each level of `ESVO_BEAM_LEVELS` (default 10..14),
/// `ESVO_BEAM_CAMERAS` (default 4) random cameras inside and as many outside each, plus the
/// scene's cameras of `fixtures/cameras`, at 256x192 on the CPU packets (and at 128x96 on
/// Vulkan with `ESVO_BEAM_VULKAN=1`), every LOD and supersampling.
#[test]
#[ignore = "minutes: builds the shared scenes at levels 10-14"]
fn beam_is_exact_on_the_shared_scenes() {
    use std::sync::atomic::AtomicU64;
    let Some(dir) = common::scenes() else { return };
    let env = |k: &str| std::env::var(k).ok();
    let (lo, hi) = env("ESVO_BEAM_LEVELS")
        .and_then(|s| {
            let (a, b) = s.split_once("..")?;
            Some((a.parse().ok()?, b.parse().ok()?))
        })
        .unwrap_or((10u32, 14u32));
    let cameras: usize = env("ESVO_BEAM_CAMERAS")
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let vulkan = env("ESVO_BEAM_VULKAN").as_deref() == Some("1");
    let mut tally = Tally::default();
    let mut vk_tally = Tally::default();
    for (scene, mesh) in [
        ("sibenik", "sibenik/sibenik.obj"),
        ("conference", "conference/conference.obj"),
        ("sponza", "sponza-dabrovic/sponza.obj"),
    ] {
        if env("ESVO_BEAM_SCENES").is_some_and(|s| !s.split(',').any(|n| n == scene)) {
            continue;
        }
        let mut m = None;
        let fixed: Vec<Camera> = (0..5)
            .map(|i| {
                Camera::from_json(
                    &common::root().join(format!("fixtures/cameras/{scene}-{i}.json")),
                )
                .unwrap()
            })
            .collect();
        for level in lo..=hi {
            let started = std::time::Instant::now();
            let built = env("ESVO_BEAM_OCTREES")
                .map(|d| std::path::Path::new(&d).join(format!("{scene}-{level}.esvo")))
                .filter(|p| p.is_file());
            let o = match built {
                Some(p) => esvo::render::load_octree(&p).unwrap(),
                None => {
                    let b = esvo::build::build(
                        m.get_or_insert_with(|| {
                            esvo::mesh::load(&dir.join(mesh), &Default::default()).unwrap()
                        }),
                        &esvo::build::BuildOptions {
                            levels: level,
                            ..Default::default()
                        },
                        &AtomicU64::new(0),
                    )
                    .unwrap();
                    layout(&b.tree, b.transform).unwrap()
                }
            };
            let mut rng = Rng(0x5eed ^ (level as u64) << 8 ^ scene.len() as u64);
            let mut cams = fixed.clone();
            for i in 0..2 * cameras {
                cams.push(random_camera(&mut rng, &o.transform, i % 2 == 0));
            }
            let name = format!("{scene}-{level}");
            let mut cpu = Tracer::new(&o, TracerOptions::default()).unwrap();
            for cam in &cams {
                compare(&name, &mut cpu, &o, cam, (256, 192), &mut tally);
            }
            if vulkan {
                let opts = TracerOptions {
                    backend: Backend::Vulkan,
                    ..TracerOptions::default()
                };
                if let Some(mut vk) = common::on_device(Tracer::new(&o, opts)) {
                    for cam in &cams {
                        compare(&name, &mut vk, &o, cam, (128, 96), &mut vk_tally);
                    }
                }
            }
            eprintln!(
                "{name}: {} cameras, {:.0} s; so far cpu {} differing of {} pixels, vulkan {} of {}",
                cams.len(),
                started.elapsed().as_secs_f64(),
                tally.differing,
                tally.pixels,
                vk_tally.differing,
                vk_tally.pixels
            );
        }
    }
    tally.check("shared scenes, cpu");
    if vulkan {
        vk_tally.check("shared scenes, vulkan");
    }
}

/// The kernels' `Ray::t_min`: a ray started anywhere up to its hit (the hit's t included)
/// returns the hit record of the ray started at 0, bit for bit, in the scalar kernel and in
/// the packets of every backend this CPU runs; past its hit it finds a later one or none.
#[test]
fn a_ray_started_before_its_hit_returns_that_hit() {
    use esvo::cpu_trace::{self, PacketBackend, PacketStats, Ray, TraceOptions};
    let mut rng = Rng(0x0073_7461_7274);
    for (name, o) in scenes() {
        for contours in [true, false] {
            let opts = TraceOptions {
                contours,
                ..TraceOptions::default()
            };
            let mut rays = Vec::new();
            let mut want = Vec::new();
            while rays.len() < 4096 {
                let origin = rng.point_in(0.5, 2.5);
                let target = rng.point_in(1.0, 2.0);
                let mut ray = Ray::new(origin, (target - origin).normalize());
                ray.dir_size = [0.0, 1e-3, 1e-2][rng.index(3)];
                let Some(hit) = cpu_trace::trace(&o, &ray, &opts) else {
                    continue;
                };
                for t_min in [hit.t * rng.unit(), hit.t, hit.t * 0.999, -0.0, -1.0] {
                    rays.push(Ray { t_min, ..ray });
                    want.push(record(&Some(hit)));
                }
            }
            for (ray, want) in rays.iter().zip(&want) {
                let got = record(&cpu_trace::trace(&o, ray, &opts));
                assert_eq!(&got, want, "{name}: scalar, {ray:?}");
            }
            for backend in PacketBackend::available() {
                let mut out = vec![None; rays.len()];
                let mut stats = PacketStats::default();
                cpu_trace::trace_rays_with(backend, &o, &rays, &opts, &mut out, &mut stats, None);
                for ((ray, got), want) in rays.iter().zip(&out).zip(&want) {
                    assert_eq!(&record(got), want, "{name}: {backend:?}, {ray:?}");
                }
            }
        }
    }
}
