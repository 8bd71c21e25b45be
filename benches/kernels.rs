//! Criterion benches of the inner kernels on generated inputs (no scene files): scalar and
//! packet traversal of a sphere octree, contour fitting, triangle clipping and the DXT encoders.
//! `cargo bench` (a few seconds per group; `cargo bench -- traverse` runs one group).

use std::hint::black_box;
use std::time::Duration;

use criterion::measurement::WallTime;
use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion, Throughput};
use esvo::build::clip::{split8, triangle_overlaps_box, Piece};
use esvo::contour::Contour;
use esvo::cpu_trace::{trace, trace_rays_with, PacketBackend, PacketStats, Ray, TraceOptions};
use esvo::dxt::{
    decode_block_color, decode_block_normal, decode_normal, encode_block, encode_color,
    encode_normal, DxtBlock, Texel,
};
use esvo::octree::{layout, AttributeKind, Octree};
use esvo::shapes::{generate, ShapeOptions, Sphere};
use glam::{DVec3, Vec3};

/// xorshift64*: the same inputs on every run.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }
    fn direction(&mut self) -> Vec3 {
        loop {
            let v = Vec3::new(
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            );
            let l = v.length_squared();
            if l > 1e-4 && l <= 1.0 {
                return v / l.sqrt();
            }
        }
    }
    fn point_in(&mut self, lo: f32, hi: f32) -> Vec3 {
        Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
    }
    fn dpoint(&mut self) -> DVec3 {
        self.point_in(0.0, 1.0).as_dvec3()
    }
}

fn short<'a>(c: &'a mut Criterion, name: &str) -> BenchmarkGroup<'a, WallTime> {
    let mut g = c.benchmark_group(name);
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(1));
    g
}

/// Sphere (radius 0.4) octree of `levels` levels without attributes, as in tests/trace.rs.
fn sphere(levels: u32, contours: bool) -> Octree {
    let shape = Sphere {
        center: DVec3::splat(0.5),
        radius: 0.4,
    };
    let tree = generate(
        &shape,
        ShapeOptions {
            levels,
            attributes: AttributeKind::None,
            contours,
            stop_level: None,
        },
    );
    layout(&tree, Default::default()).expect("layout")
}

/// Rays from a shell around the octree (world cube [1, 2]³) to random points inside it.
fn random_rays(rng: &mut Rng, n: usize) -> Vec<Ray> {
    (0..n)
        .map(|_| {
            let origin = Vec3::splat(1.5) + rng.direction() * rng.range(1.0, 3.0);
            Ray::new(origin, rng.point_in(1.0, 2.0) - origin)
        })
        .collect()
}

/// Primary rays of a pinhole camera looking at the octree, in 4×2 packets (row-major lanes).
fn camera_rays(side: u32) -> Vec<Ray> {
    let (eye, at, fov_y) = (Vec3::new(1.5, 1.5, -1.0), Vec3::splat(1.5), 0.45f32);
    let forward = (at - eye).normalize();
    let right = forward.cross(Vec3::Y).normalize();
    let up = right.cross(forward);
    let tan = (fov_y * 0.5).tan();
    let mut out = Vec::with_capacity((side * side) as usize);
    for by in (0..side).step_by(2) {
        for bx in (0..side).step_by(4) {
            for i in 0..8 {
                let (x, y) = (bx + i % 4, by + i / 4);
                let u = ((x as f32 + 0.5) / side as f32 * 2.0 - 1.0) * tan;
                let v = (1.0 - (y as f32 + 0.5) / side as f32 * 2.0) * tan;
                out.push(Ray::new(eye, forward + right * u + up * v));
            }
        }
    }
    out
}

fn traverse(c: &mut Criterion) {
    let mut rng = Rng(1234);
    let random = random_rays(&mut rng, 16384);
    let camera = camera_rays(128);
    for contours in [false, true] {
        let o = sphere(9, contours);
        let opts = TraceOptions {
            contours,
            ..Default::default()
        };
        let tag = if contours { "contours" } else { "cubes" };
        for (name, rays) in [("random", &random), ("camera", &camera)] {
            let mut g = short(c, &format!("traverse/{tag}/{name}"));
            g.throughput(Throughput::Elements(rays.len() as u64));
            g.bench_function("scalar", |b| {
                b.iter(|| {
                    rays.iter()
                        .filter(|r| trace(&o, black_box(r), &opts).is_some())
                        .count()
                })
            });
            let mut out = vec![None; rays.len()];
            for backend in PacketBackend::available() {
                g.bench_function(format!("packet {backend:?}"), |b| {
                    b.iter(|| {
                        let mut stats = PacketStats::default();
                        trace_rays_with(
                            backend,
                            &o,
                            black_box(rays),
                            &opts,
                            &mut out,
                            &mut stats,
                            None,
                        );
                        out.iter().filter(|h| h.is_some()).count()
                    })
                });
            }
            g.finish();
        }
    }
}

fn contour_fit(c: &mut Criterion) {
    let mut rng = Rng(7);
    // Per voxel: a quantised normal and the 8..24 voxel-local points of a surface patch.
    let sets: Vec<([i32; 3], Vec<Vec3>)> = (0..4096)
        .map(|_| {
            let dir = rng.direction();
            let n = Contour::quantize_normal(dir).expect("normal");
            let count = 8 + (rng.next() % 17) as usize;
            let pts = (0..count)
                .map(|_| {
                    let p = rng.point_in(0.0, 1.0);
                    // Flatten towards the plane through the centre: a thin slab, as on a surface.
                    p - dir * (dir.dot(p - Vec3::splat(0.5)) * 0.9)
                })
                .collect();
            (n, pts)
        })
        .collect();
    let dirs: Vec<Vec3> = (0..4096).map(|_| rng.direction()).collect();
    let mut g = short(c, "contour");
    g.throughput(Throughput::Elements(sets.len() as u64));
    g.bench_function("quantize_normal", |b| {
        b.iter(|| {
            dirs.iter()
                .filter_map(|&d| Contour::quantize_normal(black_box(d)))
                .count()
        })
    });
    g.bench_function("enclosing", |b| {
        b.iter(|| {
            sets.iter()
                .filter_map(|(n, p)| Contour::enclosing(*n, black_box(p)))
                .map(|c| c.thickness())
                .sum::<u32>()
        })
    });
    g.finish();
}

fn clipping(c: &mut Criterion) {
    let mut rng = Rng(99);
    // Triangles of about a quarter of the unit cube, anywhere in it.
    let tris: Vec<[DVec3; 3]> = (0..4096)
        .map(|_| {
            let a = rng.dpoint();
            let e = |r: &mut Rng| (r.dpoint() - DVec3::splat(0.5)) * 0.5;
            [
                a,
                (a + e(&mut rng)).clamp(DVec3::ZERO, DVec3::ONE),
                (a + e(&mut rng)).clamp(DVec3::ZERO, DVec3::ONE),
            ]
        })
        .collect();
    let pieces: Vec<Piece> = tris
        .iter()
        .enumerate()
        .map(|(i, &t)| Piece::triangle(i as u32, t))
        .collect();
    let mut g = short(c, "clip");
    g.throughput(Throughput::Elements(tris.len() as u64));
    g.bench_function("split8", |b| {
        b.iter(|| {
            split8(black_box(&pieces), DVec3::ZERO, 1.0)
                .iter()
                .map(Vec::len)
                .sum::<usize>()
        })
    });
    let (lo, hi) = (DVec3::splat(0.25), DVec3::splat(0.5));
    g.bench_function("triangle_overlaps_box", |b| {
        b.iter(|| {
            tris.iter()
                .filter(|&&t| triangle_overlaps_box(black_box(t), lo, hi))
                .count()
        })
    });
    g.finish();
}

fn dxt(c: &mut Criterion) {
    let mut rng = Rng(12);
    let color = |r: &mut Rng| [r.next() as u8, r.next() as u8, r.next() as u8];
    // Random colours, normals in a 0.5 rad cone around a random axis (as dxt::tests).
    let random: Vec<[Option<Texel>; 16]> = (0..2048)
        .map(|_| {
            let axis = rng.direction();
            std::array::from_fn(|_| {
                Some(Texel {
                    color: color(&mut rng),
                    normal: (axis + rng.direction() * 0.5f32.sin()).normalize(),
                })
            })
        })
        .collect();
    // One colour and a smooth normal patch, a quarter of the slots empty.
    let smooth: Vec<[Option<Texel>; 16]> = (0..2048)
        .map(|_| {
            let (axis, tilt, c) = (rng.direction(), rng.direction() * 0.1, color(&mut rng));
            std::array::from_fn(|i| {
                (i % 4 != 3).then(|| Texel {
                    color: c,
                    normal: (axis + tilt * (i as f32 / 15.0 - 0.5)).normalize(),
                })
            })
        })
        .collect();
    let mut g = short(c, "dxt");
    for (name, blocks) in [
        ("encode_block random", &random),
        ("encode_block smooth", &smooth),
    ] {
        g.throughput(Throughput::Elements(blocks.len() as u64));
        g.bench_function(name, |b| {
            b.iter(|| {
                blocks
                    .iter()
                    .fold(0u32, |acc, t| acc ^ encode_block(black_box(t)).0[4])
            })
        });
    }
    let texels: Vec<Texel> = random.iter().flatten().flatten().copied().collect();
    g.throughput(Throughput::Elements(texels.len() as u64));
    g.bench_function("encode_normal", |b| {
        b.iter(|| {
            texels
                .iter()
                .fold(0u32, |acc, t| acc ^ encode_normal(black_box(t.normal)))
        })
    });
    g.bench_function("encode_color", |b| {
        b.iter(|| {
            texels.iter().fold(0u32, |acc, t| {
                let [r, gg, bb] = t.color;
                acc ^ encode_color(black_box([r, gg, bb, 255]))
            })
        })
    });
    // The decoders the CPU shading and the shader share (dxt::layout's fields).
    let encoded: Vec<DxtBlock> = random.iter().map(encode_block).collect();
    g.throughput(Throughput::Elements(16 * encoded.len() as u64));
    g.bench_function("decode_block", |b| {
        b.iter(|| {
            encoded.iter().fold(0u32, |acc, blk| {
                (0..16).fold(acc, |acc, t| {
                    let c = decode_block_color(black_box(blk), t);
                    let n = decode_block_normal(black_box(blk), t);
                    acc ^ u32::from(c[0]) ^ n.x.to_bits()
                })
            })
        })
    });
    let words: Vec<u32> = texels.iter().map(|t| encode_normal(t.normal)).collect();
    g.throughput(Throughput::Elements(words.len() as u64));
    g.bench_function("decode_normal", |b| {
        b.iter(|| {
            words.iter().fold(0u32, |acc, &w| {
                acc ^ decode_normal(black_box(w)).y.to_bits()
            })
        })
    });
    g.finish();
}

criterion_group!(benches, traverse, contour_fit, clipping, dxt);
criterion_main!(benches);
