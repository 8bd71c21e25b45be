//! The 8-ray packet traversal against the scalar reference: ray for ray the same `Option<Hit>`
//! (t and position bitwise), the same iteration counts, cap flags and step counters, on every
//! backend this CPU runs.
//!
//! `cargo test --release --test packet`; speed: `cargo bench --bench kernels` (the traversal
//! benches in benches/kernels.rs, every backend this CPU runs).

use esvo::cpu_trace::packet::LANES;
use esvo::cpu_trace::{
    trace, trace_counted, trace_packet, trace_packet_with, trace_rays, trace_rays_with, Counters,
    Hit, PacketBackend, PacketStats, Ray, TraceOptions,
};
use esvo::octree::transform::Transform;
use esvo::octree::validate::validate;
use esvo::octree::{layout, AttributeKind, Octree};
use esvo::shapes::{generate, Plane, Shape, ShapeOptions, SolidBox, Sphere, VoxelSet};
use glam::{DVec3, Vec3};

mod common;
use common::Rng;

fn build(shape: &dyn Shape, levels: u32, contours: bool, stop_level: Option<u32>) -> Octree {
    let tree = generate(
        shape,
        ShapeOptions {
            levels,
            attributes: AttributeKind::None,
            contours,
            stop_level,
        },
    );
    let octree = layout(&tree, Transform::default()).expect("layout");
    validate(&octree).expect("validate");
    octree
}

const SPHERE: Sphere = Sphere {
    center: DVec3::new(0.5, 0.5, 0.5),
    radius: 0.4,
};

// ---------------------------------------------------------------------------------------------
// Comparison.

/// Bitwise equality of two trace results.
fn same(a: &Option<Hit>, b: &Option<Hit>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(a), Some(b)) => {
            a.t.to_bits() == b.t.to_bits()
                && a.pos.to_array().map(f32::to_bits) == b.pos.to_array().map(f32::to_bits)
                && (a.node, a.child, a.level, a.iterations)
                    == (b.node, b.child, b.level, b.iterations)
        }
        _ => false,
    }
}

#[derive(Default, Debug)]
struct Tally {
    rays: u64,
    hits: u64,
    capped: u64,
    stats: PacketStats,
    /// Lanes that started active in a packet with at least one lane finishing before it.
    mixed_packets: u64,
}

/// Trace one packet on every backend and compare each lane with the scalar kernel: result,
/// cap flag, counters (summed) and the SIMT step counts.
fn check_packet(
    name: &str,
    octree: &Octree,
    rays: &[Ray; LANES],
    opts: &TraceOptions,
    tally: &mut Tally,
) {
    let mut want = [None; LANES];
    let mut want_capped = [false; LANES];
    let mut want_counters = Counters::default();
    let mut lane_iterations = [0u32; LANES];
    for l in 0..LANES {
        let before = want_counters.iterations;
        (want[l], want_capped[l]) = trace_counted(octree, &rays[l], opts, &mut want_counters);
        lane_iterations[l] = want_counters.iterations - before;
        debug_assert!(same(&want[l], &trace(octree, &rays[l], opts)));
    }
    let want_steps = *lane_iterations.iter().max().unwrap() as u64;
    let want_lane_steps: u64 = lane_iterations.iter().map(|&i| i as u64).sum();
    for backend in PacketBackend::available() {
        let mut got = [Some(dummy_hit()); LANES];
        let mut stats = PacketStats::default();
        let mut counters = Counters::default();
        let capped = trace_packet_with(
            backend,
            octree,
            rays,
            opts,
            &mut got,
            &mut stats,
            Some(&mut counters),
        );
        for l in 0..LANES {
            assert!(
                same(&got[l], &want[l]),
                "{name}, {backend:?}, lane {l}: packet {:?} vs scalar {:?}\nray {:?}\nopts {opts:?}\npacket {rays:?}",
                got[l],
                want[l],
                rays[l]
            );
        }
        assert_eq!(
            capped, want_capped,
            "{name}, {backend:?}: cap flags, packet {rays:?}"
        );
        assert_eq!(
            counters, want_counters,
            "{name}, {backend:?}: counters, packet {rays:?}"
        );
        assert_eq!(
            (stats.steps, stats.active_lane_steps),
            (want_steps, want_lane_steps),
            "{name}, {backend:?}: SIMT steps, packet {rays:?}"
        );
    }
    // The plain entry point agrees too.
    let mut got = [None; LANES];
    let mut stats = PacketStats::default();
    trace_packet(octree, rays, opts, &mut got, &mut stats);
    assert!(
        (0..LANES).all(|l| same(&got[l], &want[l])),
        "{name}: trace_packet"
    );

    tally.rays += LANES as u64;
    tally.hits += want.iter().filter(|h| h.is_some()).count() as u64;
    tally.capped += want_capped.iter().filter(|&&c| c).count() as u64;
    tally.stats += stats;
    let finished_early = lane_iterations.iter().any(|&i| (i as u64) < want_steps);
    tally.mixed_packets += finished_early as u64;
}

fn dummy_hit() -> Hit {
    Hit {
        t: f32::NAN,
        pos: Vec3::NAN,
        node: u32::MAX,
        child: 99,
        level: 99,
        iterations: u32::MAX,
    }
}

fn report(name: &str, t: &Tally) {
    println!(
        "{name}: {} rays, {} hits, {} capped; SIMD efficiency {:.3} ({} steps); {} packets with early-finishing lanes",
        t.rays,
        t.hits,
        t.capped,
        t.stats.simd_efficiency(),
        t.stats.steps,
        t.mixed_packets
    );
}

// ---------------------------------------------------------------------------------------------
// Rays.

/// Snap a coordinate in [1, 2] to the grid of a random level up to `levels`.
fn snap(rng: &mut Rng, v: f32, levels: u32) -> f32 {
    let l = 1 + rng.below(levels as u64) as i32;
    let g = (l as f32).exp2();
    ((v - 1.0) * g).round() / g + 1.0
}

/// Components ±2^-k or ±0: every t value of the kernel is then exact.
fn pow2_direction(rng: &mut Rng) -> Vec3 {
    let mut c = || {
        let m = [0.0, 1.0, 0.5, 0.25, 0.125][rng.below(5) as usize];
        if rng.chance(0.5) {
            m
        } else {
            -m
        }
    };
    Vec3::new(c(), c(), c())
}

/// A mix of everything: aimed from outside, from inside, from voxel boundaries, axis-parallel
/// with signed zeros, zero directions, short, empty and negative-zero segments, far origins,
/// rays going away, non-finite rays, and level-of-detail footprints.
fn random_ray(rng: &mut Rng, levels: u32, targets: &[Vec3]) -> Ray {
    let target = |rng: &mut Rng| {
        if !targets.is_empty() && rng.chance(0.7) {
            targets[rng.below(targets.len() as u64) as usize]
                + rng.direction() * rng.range(0.0, 0.02)
        } else {
            rng.point_in(0.95, 2.05)
        }
    };
    let scale = |rng: &mut Rng| 10f32.powf(rng.range(-1.5, 1.5));
    let mut ray = match rng.below(24) {
        0..=8 => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 4.0);
            let t = target(rng);
            Ray::new(o, (t - o).normalize_or(Vec3::X) * scale(rng))
        }
        9..=11 => Ray::new(rng.point_in(1.0, 2.0), rng.direction() * scale(rng)),
        12..=13 => {
            let mut o = rng.point_in(1.0, 2.0);
            for i in 0..3 {
                if rng.chance(0.6) {
                    o[i] = snap(rng, o[i], levels);
                }
            }
            let mut d = if rng.chance(0.3) {
                pow2_direction(rng)
            } else {
                rng.direction()
            };
            if rng.chance(0.4) {
                d[rng.below(3) as usize] = rng.signed_zero();
            }
            Ray::new(o, d)
        }
        14..=15 => {
            let axis = rng.below(3) as usize;
            let mut o = rng.point_in(0.9, 2.1);
            for i in 0..3 {
                if rng.chance(0.5) {
                    o[i] = snap(rng, o[i].clamp(1.0, 2.0), levels);
                }
            }
            let mut d = Vec3::new(rng.signed_zero(), rng.signed_zero(), rng.signed_zero());
            d[axis] = if rng.chance(0.5) { 1.0 } else { -1.0 } * scale(rng);
            Ray::new(o, d)
        }
        16 => {
            let mut ray = Ray::new(rng.point_in(1.0, 2.0), rng.direction());
            ray.t_max = [rng.range(0.0, 0.05), 0.0, -0.0, -1.0][rng.below(4) as usize];
            ray
        }
        17 => {
            let dist = 10f32.powf(rng.range(1.0, 4.0));
            let o = Vec3::splat(1.5) + rng.direction() * dist;
            let t = target(rng);
            let len = 10f32.powf(rng.range(-5.0, 6.0));
            Ray::new(o, (t - o).normalize_or(Vec3::X) * len)
        }
        18 => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 3.0);
            let mut ray = Ray::new(o, target(rng) - o);
            ray.t_max = 1.0;
            ray
        }
        19 => {
            let o = Vec3::splat(1.5) + rng.direction() * rng.range(0.9, 3.0);
            let away = (o - Vec3::splat(1.5)).normalize() + rng.direction() * 0.3;
            Ray::new(o, away)
        }
        // Zero direction (all components ±0), from inside or outside.
        20 => {
            let o = if rng.chance(0.5) {
                rng.point_in(1.0, 2.0)
            } else {
                rng.point_in(0.5, 2.5)
            };
            Ray::new(
                o,
                Vec3::new(rng.signed_zero(), rng.signed_zero(), rng.signed_zero()),
            )
        }
        // Degenerate: non-finite origin, direction or t_max, huge values.
        21 => {
            let mut ray = Ray::new(rng.point_in(1.0, 2.0), rng.direction());
            match rng.below(5) {
                0 => ray.origin.x = f32::NAN,
                1 => ray.dir.y = f32::INFINITY,
                2 => ray.t_max = f32::NAN,
                3 => ray.origin = Vec3::splat(3.0e38),
                _ => ray.dir = Vec3::splat(1.0e-30),
            }
            ray
        }
        // Origin exactly on the root's faces, edges or corners.
        _ => {
            let mut o = rng.point_in(1.0, 2.0);
            for i in 0..3 {
                if rng.chance(0.5) {
                    o[i] = if rng.chance(0.5) { 1.0 } else { 2.0 };
                }
            }
            Ray::new(o, rng.direction())
        }
    };
    if rng.chance(0.15) {
        // Level of detail: a footprint growing with t (sometimes a constant one).
        ray.origin_size = if rng.chance(0.5) {
            0.0
        } else {
            10f32.powf(rng.range(-6.0, -1.0))
        };
        ray.dir_size = 10f32.powf(rng.range(-5.0, -1.0)) * ray.dir.length().max(1e-6);
    }
    ray
}

/// Centres of random leaves, to aim at.
fn targets(octree: &Octree, rng: &mut Rng, count: usize) -> Vec<Vec3> {
    let mut out = Vec::new();
    let mut tries = 0;
    while out.len() < count && tries < count * 50 {
        tries += 1;
        let o = Vec3::splat(1.5) + rng.direction() * 3.0;
        let t = rng.point_in(1.0, 2.0);
        if let Some(h) = trace(octree, &Ray::new(o, t - o), &TraceOptions::default()) {
            out.push(h.pos);
        }
    }
    out
}

fn random_packets(
    name: &str,
    octree: &Octree,
    opts: &TraceOptions,
    packets: usize,
    seed: u64,
) -> Tally {
    let mut rng = Rng(seed);
    let targets = targets(octree, &mut rng, 256);
    let mut tally = Tally::default();
    for _ in 0..packets {
        let rays = std::array::from_fn(|_| random_ray(&mut rng, octree.levels, &targets));
        check_packet(name, octree, &rays, opts, &mut tally);
    }
    report(name, &tally);
    tally
}

/// A pinhole camera looking from `eye` at `at`, `w × h` pixels (multiples of 4 × 2), rays
/// grouped in packets of 4 × 2 pixel blocks. With `lod`, each ray's footprint is its pixel.
fn camera_packets(eye: Vec3, at: Vec3, fov_y: f32, w: u32, h: u32, lod: bool) -> Vec<[Ray; 8]> {
    let forward = (at - eye).normalize();
    let up0 = if forward.y.abs() > 0.9 {
        Vec3::X
    } else {
        Vec3::Y
    };
    let right = forward.cross(up0).normalize();
    let up = right.cross(forward);
    let tan = (fov_y * 0.5).tan();
    let pixel = 2.0 * tan / h as f32;
    let mut out = Vec::with_capacity((w * h / 8) as usize);
    for by in (0..h).step_by(2) {
        for bx in (0..w).step_by(4) {
            out.push(std::array::from_fn(|i| {
                let (x, y) = (bx + i as u32 % 4, by + i as u32 / 4);
                let u = ((x as f32 + 0.5) / w as f32 * 2.0 - 1.0) * tan * w as f32 / h as f32;
                let v = (1.0 - (y as f32 + 0.5) / h as f32 * 2.0) * tan;
                let dir = forward + right * u + up * v;
                let mut ray = Ray::new(eye, dir);
                if lod {
                    ray.dir_size = pixel * dir.length();
                }
                ray
            }));
        }
    }
    out
}

fn camera_scene(
    name: &str,
    octree: &Octree,
    opts: &TraceOptions,
    views: usize,
    size: u32,
    seed: u64,
) -> Tally {
    let mut rng = Rng(seed);
    let mut tally = Tally::default();
    for v in 0..views {
        let eye = Vec3::splat(1.5) + rng.direction() * rng.range(1.2, 3.0);
        let at = Vec3::splat(1.5) + rng.direction() * rng.range(0.0, 0.2);
        let fov = rng.range(0.3, 1.2);
        let lod = v % 3 == 2;
        for rays in camera_packets(eye, at, fov, size, size, lod) {
            check_packet(name, octree, &rays, opts, &mut tally);
        }
    }
    report(name, &tally);
    tally
}

fn random_voxels(rng: &mut Rng, level: u32, count: usize) -> Vec<[u32; 3]> {
    let n = 1u64 << level;
    let mut v = Vec::new();
    for _ in 0..count / 2 {
        v.push([
            rng.below(n) as u32,
            rng.below(n) as u32,
            rng.below(n) as u32,
        ]);
    }
    let mut p = [n as u32 / 2; 3];
    for _ in 0..count - count / 2 {
        let a = rng.below(3) as usize;
        p[a] = if rng.chance(0.5) {
            p[a].saturating_add(1).min(n as u32 - 1)
        } else {
            p[a].saturating_sub(1)
        };
        v.push(p);
    }
    v
}

/// A 24×24 sheet one level-23 voxel thick and a diagonal line near the centre.
fn deepest_set() -> Vec<[u32; 3]> {
    let c = 1u32 << 22;
    let mut v = Vec::new();
    for x in 0..24 {
        for y in 0..24 {
            v.push([c - 12 + x, c - 12 + y, c + 3]);
        }
    }
    for i in 0..64 {
        v.push([c - 32 + i, c - 40 + i, c - 20 + i]);
    }
    v
}

fn contours(on: bool) -> TraceOptions {
    TraceOptions {
        contours: on,
        ..Default::default()
    }
}

// ---------------------------------------------------------------------------------------------
// Tests.

#[test]
fn both_backends_are_tested_here() {
    let b = PacketBackend::available();
    println!("packet backends on this CPU: {b:?}");
    assert!(b.contains(&PacketBackend::Portable));
    assert_eq!(b[0], PacketBackend::detect());
}

/// 1M random rays over spheres (with and without contours, variable resolution), a solid box,
/// a plane, random voxel sets at levels 3-8 and the 23-level thin set.
#[test]
fn random_rays_match_scalar() {
    let mut total = 0u64;
    let sphere = build(&SPHERE, 9, false, None);
    total += random_packets("sphere L9", &sphere, &contours(false), 30_000, 1).rays;
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    let c7 = build(&off, 7, true, None);
    total += random_packets("sphere L7 contours", &c7, &contours(true), 14_000, 2).rays;
    total += random_packets("sphere L7 contours off", &c7, &contours(false), 4_000, 3).rays;
    let c12 = build(&off, 12, true, Some(9));
    total += random_packets(
        "sphere L12 contours stop 9",
        &c12,
        &contours(true),
        14_000,
        4,
    )
    .rays;
    let b = SolidBox {
        min: DVec3::new(0.21, 0.3, 0.1),
        max: DVec3::new(0.7, 0.93, 0.6),
    };
    let solid = build(&b, 6, false, None);
    total += random_packets("solid box L6", &solid, &contours(false), 12_000, 5).rays;
    let plane = Plane {
        normal: DVec3::new(0.3, 1.0, -0.4),
        offset: 0.23,
    };
    let p = build(&plane, 8, true, None);
    total += random_packets("plane L8 contours", &p, &contours(true), 8_000, 6).rays;
    let mut rng = Rng(0x5eed);
    for (level, count, packets) in [
        (3, 40, 6_000),
        (4, 300, 6_000),
        (5, 1_500, 6_000),
        (6, 4_000, 6_000),
        (7, 5_000, 6_000),
        (8, 6_000, 8_000),
    ] {
        let set = VoxelSet::new(level, random_voxels(&mut rng, level, count));
        let o = build(&set, level, false, None);
        total += random_packets(
            &format!("voxel set L{level}"),
            &o,
            &contours(false),
            packets,
            10 + level as u64,
        )
        .rays;
    }
    total += deepest_level_rays(6_000).rays;
    println!("random rays: {total}");
    assert!(total >= 1_000_000, "{total}");
}

/// Rays aimed at the 23-level set from tiny distances, generic and power-of-two directions
/// (axis-parallel ones with signed zeros).
fn deepest_level_rays(packets: usize) -> Tally {
    let v = deepest_set();
    let o = build(&VoxelSet::new(23, v.iter().copied()), 23, false, None);
    let opts = TraceOptions::default();
    let mut rng = Rng(23);
    let ulp = (-23f32).exp2();
    let mut tally = Tally::default();
    for p in 0..packets {
        let rays = std::array::from_fn(|i| {
            let vox = v[rng.below(v.len() as u64) as usize];
            let target = Vec3::new(vox[0] as f32, vox[1] as f32, vox[2] as f32) * ulp + Vec3::ONE;
            let target = target
                + Vec3::new(
                    rng.range(-2.0, 3.0),
                    rng.range(-2.0, 3.0),
                    rng.range(-2.0, 3.0),
                ) * ulp;
            let dist = 10f32.powf(rng.range(-6.0, 0.0));
            if (p + i) % 2 == 0 {
                let dir = rng.direction();
                Ray::new(target - dir * dist, dir)
            } else {
                let dir = if rng.chance(0.5) {
                    let axis = rng.below(3) as usize;
                    let mut d = Vec3::new(0.0, -0.0, rng.signed_zero());
                    d[axis] = if rng.chance(0.5) { 1.0 } else { -1.0 };
                    d
                } else {
                    pow2_direction(&mut rng)
                };
                let dist = dist.log2().floor().exp2();
                Ray::new(target - dir * dist, dir)
            }
        });
        check_packet("level-23 set", &o, &rays, &opts, &mut tally);
    }
    report("level-23 set", &tally);
    assert!(tally.hits > tally.rays / 4);
    tally
}

/// 1M camera rays (4×2 pixel packets) from random views, some with pixel footprints (LOD).
#[test]
fn camera_rays_match_scalar() {
    let mut total = 0u64;
    let sphere = build(&SPHERE, 10, false, None);
    total += camera_scene("camera sphere L10", &sphere, &contours(false), 8, 128, 21).rays;
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    let c8 = build(&off, 8, true, None);
    total += camera_scene(
        "camera sphere L8 contours",
        &c8,
        &contours(true),
        10,
        128,
        22,
    )
    .rays;
    let c12 = build(&off, 12, true, Some(8));
    total += camera_scene(
        "camera sphere L12 stop 8",
        &c12,
        &contours(true),
        8,
        128,
        23,
    )
    .rays;
    let b = SolidBox {
        min: DVec3::new(0.21, 0.3, 0.1),
        max: DVec3::new(0.7, 0.93, 0.6),
    };
    let solid = build(&b, 7, false, None);
    total += camera_scene("camera solid box L7", &solid, &contours(false), 6, 128, 24).rays;
    let mut rng = Rng(77);
    for level in [3, 5, 8] {
        let set = VoxelSet::new(level, random_voxels(&mut rng, level, 3_000));
        let o = build(&set, level, false, None);
        total += camera_scene(
            &format!("camera voxel set L{level}"),
            &o,
            &contours(false),
            8,
            128,
            30 + level as u64,
        )
        .rays;
    }
    let v = deepest_set();
    let deep = build(&VoxelSet::new(23, v.iter().copied()), 23, false, None);
    // Cameras close to the sheet, so that the thin set fills the view.
    let mut tally = Tally::default();
    let mut rng = Rng(99);
    let ulp = (-23f32).exp2();
    // The sheet's centre (its voxels span 24 ulps in x and y, one at z = 1.5 + 3 ulps).
    let centre = Vec3::new(1.5, 1.5, 1.5 + 3.5 * ulp);
    for _ in 0..6 {
        let dir = (rng.direction() * Vec3::new(0.4, 0.4, 1.0)).normalize();
        let eye = centre + dir * rng.range(16.0, 40.0) * ulp;
        for rays in camera_packets(eye, centre, 1.2, 128, 128, false) {
            check_packet(
                "camera level-23 set",
                &deep,
                &rays,
                &TraceOptions::default(),
                &mut tally,
            );
        }
    }
    report("camera level-23 set", &tally);
    total += tally.rays;
    println!("camera rays: {total}");
    assert!(total >= 1_000_000, "{total}");
}

/// Packets mixing lanes of every kind: misses, origins inside, zero and negative-zero
/// direction components, empty segments, non-finite rays, hits at different depths.
#[test]
fn mixed_packets() {
    let sphere = build(&SPHERE, 7, false, None);
    let mut rng = Rng(5);
    let mut tally = Tally::default();
    for _ in 0..4_000 {
        let rays: [Ray; 8] = std::array::from_fn(|_| match rng.below(8) {
            // Miss: going away.
            0 => Ray::new(Vec3::new(1.5, 1.5, -1.0), Vec3::new(0.0, 0.0, -1.0)),
            // Inside the sphere's hollow, or inside a voxel of the shell.
            1 => Ray::new(Vec3::splat(1.5) + rng.direction() * 0.1, rng.direction()),
            2 => Ray::new(Vec3::new(1.5, 1.5, 1.1), rng.direction()),
            // Axis-parallel with ±0.
            3 => {
                let mut d = Vec3::new(rng.signed_zero(), rng.signed_zero(), rng.signed_zero());
                d[rng.below(3) as usize] = if rng.chance(0.5) { 1.0 } else { -1.0 };
                Ray::new(rng.point_in(1.0, 2.0), d)
            }
            // All-zero direction.
            4 => Ray::new(
                rng.point_in(1.0, 2.0),
                Vec3::new(rng.signed_zero(), rng.signed_zero(), rng.signed_zero()),
            ),
            // Non-finite, idle from the start.
            5 => Ray::new(Vec3::new(f32::NAN, 1.5, 1.5), Vec3::X),
            // Empty segment.
            6 => {
                let mut r = Ray::new(Vec3::new(1.5, 1.5, 0.5), Vec3::Z);
                r.t_max = rng.signed_zero();
                r
            }
            _ => {
                let o = Vec3::new(1.5, 1.5, -1.0);
                Ray::new(o, rng.point_in(1.0, 2.0) - o)
            }
        });
        check_packet(
            "mixed",
            &sphere,
            &rays,
            &TraceOptions::default(),
            &mut tally,
        );
    }
    report("mixed", &tally);
    assert!(tally.mixed_packets > 1_000 && tally.hits > 1_000);
}

/// Small iteration caps: capped lanes miss in both kernels, with the same flags.
#[test]
fn iteration_cap() {
    let sphere = build(&SPHERE, 8, false, None);
    let mut rng = Rng(8);
    let targets = targets(&sphere, &mut rng, 64);
    let mut tally = Tally::default();
    for i in 0..6_000 {
        let opts = TraceOptions {
            contours: false,
            max_iterations: [0, 1, 2, 5, 10, 20, 40, 80][i % 8],
        };
        let rays = std::array::from_fn(|_| random_ray(&mut rng, 8, &targets));
        check_packet("capped", &sphere, &rays, &opts, &mut tally);
    }
    report("capped", &tally);
    assert!(tally.capped > 5_000 && tally.hits > 1_000);
}

#[test]
fn empty_octree_misses() {
    let tree = generate(&VoxelSet::new(3, []), ShapeOptions::new(3));
    let o = layout(&tree, Transform::default()).unwrap();
    let mut rng = Rng(3);
    let mut tally = Tally::default();
    for _ in 0..100 {
        let rays = std::array::from_fn(|_| random_ray(&mut rng, 3, &[]));
        check_packet("empty", &o, &rays, &TraceOptions::default(), &mut tally);
    }
    assert_eq!(tally.hits, 0);
}

#[test]
fn trace_rays_any_length() {
    let sphere = build(&SPHERE, 6, false, None);
    let mut rng = Rng(11);
    for n in [0, 1, 7, 8, 9, 17, 31, 100] {
        let rays: Vec<Ray> = (0..n)
            .map(|_| {
                let o = Vec3::new(1.5, 1.5, -1.0);
                Ray::new(o, rng.point_in(1.0, 2.0) - o)
            })
            .collect();
        for backend in PacketBackend::available() {
            let mut out = vec![Some(dummy_hit()); n];
            let mut stats = PacketStats::default();
            trace_rays_with(
                backend,
                &sphere,
                &rays,
                &TraceOptions::default(),
                &mut out,
                &mut stats,
                None,
            );
            for (ray, got) in rays.iter().zip(&out) {
                assert!(
                    same(got, &trace(&sphere, ray, &TraceOptions::default())),
                    "{backend:?} n={n}"
                );
            }
            assert!(stats.steps as usize >= n.div_ceil(8));
        }
        let mut out = vec![None; n];
        trace_rays(
            &sphere,
            &rays,
            &TraceOptions::default(),
            &mut out,
            &mut PacketStats::default(),
        );
    }
}

/// The streaming entry point (packets interleaved, slots refilled) on long ray lists, random
/// and camera rays, with contours and a small iteration cap.
#[test]
fn trace_rays_matches_scalar() {
    let off = Sphere {
        center: DVec3::new(0.43, 0.55, 0.51),
        radius: 0.33,
    };
    let o = build(&off, 9, true, None);
    let mut rng = Rng(42);
    let targets = targets(&o, &mut rng, 256);
    let mut rays: Vec<Ray> = (0..60_003)
        .map(|_| random_ray(&mut rng, 9, &targets))
        .collect();
    for p in camera_packets(
        Vec3::new(1.5, 1.6, -0.8),
        Vec3::splat(1.5),
        0.6,
        128,
        128,
        true,
    ) {
        rays.extend_from_slice(&p);
    }
    for opts in [
        contours(true),
        contours(false),
        TraceOptions {
            contours: true,
            max_iterations: 12,
        },
    ] {
        let mut want_counters = Counters::default();
        let mut want_capped = 0u64;
        let want: Vec<Option<Hit>> = rays
            .iter()
            .map(|r| {
                let (hit, capped) = trace_counted(&o, r, &opts, &mut want_counters);
                want_capped += u64::from(capped);
                hit
            })
            .collect();
        for backend in PacketBackend::available() {
            let mut out = vec![Some(dummy_hit()); rays.len()];
            let mut stats = PacketStats::default();
            let mut counters = Counters::default();
            let capped = trace_rays_with(
                backend,
                &o,
                &rays,
                &opts,
                &mut out,
                &mut stats,
                Some(&mut counters),
            );
            assert_eq!(counters, want_counters, "{backend:?} {opts:?}: counters");
            assert_eq!(capped, want_capped, "{backend:?} {opts:?}: capped rays");
            // Without counters: the same hits.
            let mut plain = vec![None; rays.len()];
            trace_rays_with(backend, &o, &rays, &opts, &mut plain, &mut stats, None);
            assert_eq!(plain, out, "{backend:?} {opts:?}: counting changes nothing");
            for i in 0..rays.len() {
                assert!(
                    same(&out[i], &want[i]),
                    "{backend:?} {opts:?} ray {i}: {:?} vs {:?}, {:?}",
                    out[i],
                    want[i],
                    rays[i]
                );
            }
        }
    }
}
