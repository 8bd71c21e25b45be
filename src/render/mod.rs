//! Rendering an octree on the CPU: rays from a camera, traced in 8×8 tiles in Morton order on
//! all cores, optionally started by the beam pass (paper §5), then shaded and optionally blurred
//! (paper §6). The output buffers (hits, depths, normals) feed the PNG, the auxiliary EXR and
//! `esvo diff`.

pub mod beam;
pub mod blur;
pub mod camera;
pub mod output;
pub mod shade;
pub mod tracer;
pub mod triangles;

use glam::DVec3;
use rayon::prelude::*;

use crate::cpu_trace::{self, Counters, Hit, PacketBackend, PacketStats, Ray, TraceOptions};
use crate::octree::Octree;

use beam::beam_pass;
pub use beam::{BeamPlan, BEAM_BLOCK, BEAM_MARGIN};
pub use blur::blur;
pub use camera::{Camera, RayGen};
pub use shade::{hit_attributes, shade, to_srgb8, Shade, BACKGROUND};
pub use tracer::{load_octree, RenderReport, Rendered, TraceError, Traced, Tracer, TracerOptions};

/// Which ray caster runs. [`Tracer`] runs each; [`render`] is the CPU frame loop, which
/// traces [`Backend::Vulkan`] frames with the packet traversal (the rays and hit records the
/// device makes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// The SIMD packet traversal (16 lanes with AVX-512, 8 with AVX2, portable otherwise).
    Cpu,
    /// The scalar reference traversal.
    CpuScalar,
    /// The Vulkan compute ray caster ([`crate::gpu_trace`]).
    Vulkan,
    /// The same shader through wgpu, on any adapter ([`crate::wgpu_trace`]).
    Wgpu,
}

impl Backend {
    /// The name the command line and the reports use.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::CpuScalar => "cpu-scalar",
            Backend::Vulkan => "vulkan",
            Backend::Wgpu => "wgpu",
        }
    }
}

/// How to render.
#[derive(Clone, Copy, Debug)]
pub struct RenderOptions {
    pub width: u32,
    pub height: u32,
    pub camera: Camera,
    pub backend: Backend,
    pub beam: bool,
    pub contours: bool,
    /// Stop at voxels smaller than this many pixels (0: always go to the leaves).
    pub lod: f32,
}

const TILE: u32 = 8;
// The packet loop of `render` takes one beam distance per 4x4 block of a tile.
const _: () = assert!(BEAM_BLOCK == 4 && TILE.is_multiple_of(BEAM_BLOCK));

/// One tile's counters, capped-ray count and packet statistics.
type TileResult = (CounterSums, u64, PacketStats);

/// One traced frame.
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub hits: Vec<Option<Hit>>,
    pub counters: CounterSums,
    pub seconds: f64,
    /// CPU seconds of all threads while tracing ([`process_cpu_seconds`]; `None` off Linux).
    pub cpu_seconds: Option<f64>,
    /// World units per octree unit (t of hits × scale = world distance).
    pub scale: f64,
    pub pixel_angle: f32,
    pub capped: u64,
    /// SIMT model of the packet backend: active lanes per step / 8 (`None` for scalar).
    pub simd_efficiency: Option<f64>,
}

/// Per-frame sums of the per-ray counters (the paper's table 6).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct CounterSums {
    pub rays: u64,
    pub iterations: u64,
    pub intersect: u64,
    pub push: u64,
    pub stores: u64,
    pub advance: u64,
    pub pop: u64,
    pub beam_rays: u64,
}

impl CounterSums {
    fn add(&mut self, c: &Counters) {
        self.iterations += c.iterations as u64;
        self.intersect += c.intersect as u64;
        self.push += c.push as u64;
        self.stores += c.stores as u64;
        self.advance += c.advance as u64;
        self.pop += c.pop as u64;
    }
    fn merge(&mut self, o: &CounterSums) {
        self.rays += o.rays;
        self.iterations += o.iterations;
        self.intersect += o.intersect;
        self.push += o.push;
        self.stores += o.stores;
        self.advance += o.advance;
        self.pop += o.pop;
        self.beam_rays += o.beam_rays;
    }
}

/// A frame's `n` pixels, all `None`, written by all threads at once: a frame is tens of MB of
/// fresh pages whose faults would otherwise be taken one thread at a time.
pub(crate) fn frame_buffer<T: Clone + Send + Sync>(n: usize) -> Vec<Option<T>> {
    let mut v = Vec::with_capacity(n);
    v.par_extend(rayon::iter::repeat_n(None, n));
    v
}

/// Trace every pixel.
pub fn render(o: &Octree, opts: &RenderOptions) -> Frame {
    let start = std::time::Instant::now();
    let cpu_start = process_cpu_seconds();
    let (w, h) = (opts.width, opts.height);
    let gen = RayGen::new(&opts.camera, &o.transform, w, h);
    let mut sums = CounterSums::default();
    // Each 4x4 block's start distance (row by row), where the beam can bound it.
    let beam = opts
        .beam
        .then(|| BeamPlan::new(&gen, opts.lod))
        .flatten()
        .map(|plan| beam_pass(o, &gen, &plan, opts.backend, w, h, &mut sums));
    let bw = w.div_ceil(BEAM_BLOCK);
    let topts = TraceOptions {
        contours: opts.contours,
        ..Default::default()
    };
    let corner_t = |x: u32, y: u32| match &beam {
        Some(t) => t[((y / BEAM_BLOCK) * bw + x / BEAM_BLOCK) as usize],
        None => 0.0,
    };
    // Trace tile (tx, ty) into `strip`, the frame's rows of tile row ty.
    let trace_tile = |tx: u32, ty: u32, strip: &mut [Option<Hit>]| -> TileResult {
        let mut s = CounterSums::default();
        let mut c = Counters::default();
        let mut stats = PacketStats::default();
        let mut capped = 0;
        let at = |x: u32, y: u32| ((y - ty * TILE) * w + x) as usize;
        match opts.backend {
            Backend::CpuScalar => {
                for y in ty * TILE..((ty + 1) * TILE).min(h) {
                    for x in tx * TILE..((tx + 1) * TILE).min(w) {
                        let ray = gen.ray(x as f64 + 0.5, y as f64 + 0.5, opts.lod);
                        let t0 = corner_t(x, y);
                        s.rays += 1;
                        let hit = if t0.is_finite() {
                            // From the block's start, the origin unmoved: the hit of the ray
                            // from 0, bit for bit.
                            let ray = Ray { t_min: t0, ..ray };
                            let (hit, cap) = cpu_trace::trace_counted(o, &ray, &topts, &mut c);
                            capped += cap as u64;
                            hit
                        } else {
                            None
                        };
                        strip[at(x, y)] = hit;
                    }
                }
            }
            Backend::Cpu | Backend::Vulkan | Backend::Wgpu => {
                // Blocks of 4x4 pixels (one 16-lane packet, or two 8-lane packets of
                // 4x2), traced with several packets in flight; lanes outside the image or
                // skipped by the beam idle.
                const N: usize = (TILE * TILE) as usize;
                let mut rays = [Ray::idle(); N];
                // Per ray: its pixel in the tile.
                let mut lanes: [Option<usize>; N] = [None; N];
                let mut n = 0;
                let x0 = tx * TILE;
                let columns: [DVec3; TILE as usize] =
                    std::array::from_fn(|i| gen.column((x0 + i as u32) as f64 + 0.5));
                for py in (ty * TILE..(ty + 1) * TILE).step_by(4) {
                    let rows: [DVec3; 4] =
                        std::array::from_fn(|j| gen.row((py + j as u32) as f64 + 0.5));
                    for qx in (x0..x0 + TILE).step_by(4) {
                        // One beam distance per 4x4 block (BEAM_BLOCK = 4). A block wholly
                        // outside the image (a side of 4 mod 8) has no beam corners: it idles.
                        let t0 = if qx < w && py < h {
                            corner_t(qx, py)
                        } else {
                            f32::INFINITY
                        };
                        let c = (qx - x0) as usize;
                        let dirs = t0.is_finite().then(|| {
                            RayGen::block_dirs(&columns[c..c + 4].try_into().unwrap(), &rows)
                        });
                        for l in 0..16u32 {
                            let (x, y) = (qx + l % 4, py + l / 4);
                            if x < w && y < h {
                                s.rays += 1;
                                // A block the beam found empty stays idle (a miss).
                                if let Some(dirs) = &dirs {
                                    rays[n] = Ray {
                                        t_min: t0,
                                        ..gen.ray_along(dirs[l as usize], opts.lod)
                                    };
                                    lanes[n] = Some(at(x, y));
                                }
                            }
                            n += 1;
                        }
                    }
                }
                let mut out = [None; N];
                capped += cpu_trace::trace_rays_with(
                    PacketBackend::detect(),
                    o,
                    &rays,
                    &topts,
                    &mut out,
                    &mut stats,
                    Some(&mut c),
                );
                for (lane, hit) in lanes.into_iter().zip(out) {
                    if let Some(i) = lane {
                        strip[i] = hit;
                    }
                }
            }
        }
        s.add(&c);
        (s, capped, stats)
    };
    // Rows of tiles in parallel, each tile traced left to right and copied straight into the
    // frame (no per-tile results held for a second pass: that was a frame-sized allocation,
    // page faults and all, on every render).
    let tw = w.div_ceil(TILE);
    let mut hits = frame_buffer((w * h) as usize);
    let strips: Vec<(CounterSums, u64, PacketStats)> = hits
        .par_chunks_mut((w * TILE) as usize)
        .enumerate()
        .map(|(ty, rows)| {
            let mut acc = (CounterSums::default(), 0u64, PacketStats::default());
            for tx in 0..tw {
                let (s, cap, st) = trace_tile(tx, ty as u32, rows);
                acc.0.merge(&s);
                acc.1 += cap;
                acc.2 += st;
            }
            acc
        })
        .collect();
    let mut capped = 0;
    let mut stats = PacketStats::default();
    for (s, cap, st) in &strips {
        sums.merge(s);
        capped += cap;
        stats += *st;
    }
    Frame {
        width: w,
        height: h,
        hits,
        counters: sums,
        seconds: start.elapsed().as_secs_f64(),
        cpu_seconds: process_cpu_seconds().zip(cpu_start).map(|(b, a)| b - a),
        scale: gen.scale,
        pixel_angle: gen.pixel_angle,
        capped,
        simd_efficiency: (opts.backend != Backend::CpuScalar).then(|| stats.simd_efficiency()),
    }
}

/// Average `n`×`n` blocks of a `width`×`height` linear RGB image (a box filter: supersampling's
/// resolve); `width` and `height` are multiples of `n`. `n` = 1 borrows the image unchanged.
pub fn downsample(
    rgb: &[[f32; 3]],
    width: u32,
    height: u32,
    n: u32,
) -> std::borrow::Cow<'_, [[f32; 3]]> {
    if n <= 1 {
        return rgb.into();
    }
    let (w, n) = (width as usize, n as usize);
    let (ow, oh) = (w / n, height as usize / n);
    let inv = 1.0 / (n * n) as f32;
    (0..ow * oh)
        .into_par_iter()
        .map(|i| {
            let (x, y) = (i % ow * n, i / ow * n);
            let mut s = [0.0f32; 3];
            for row in rgb[y * w..].chunks(w).take(n) {
                for p in &row[x..x + n] {
                    for c in 0..3 {
                        s[c] += p[c];
                    }
                }
            }
            s.map(|v| v * inv)
        })
        .collect::<Vec<_>>()
        .into()
}

/// CPU time used so far by every thread of this process, in seconds: the sum of the run times
/// in `/proc/self/task/*/schedstat` (Linux; `None` elsewhere). Frame times in CPU seconds stay
/// meaningful when other work shares the cores, where wall times do not.
pub fn process_cpu_seconds() -> Option<f64> {
    let tasks = std::fs::read_dir("/proc/self/task").ok()?;
    let mut ns = 0u64;
    for t in tasks.flatten() {
        let s = std::fs::read_to_string(t.path().join("schedstat")).ok()?;
        ns += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(ns as f64 * 1e-9)
}
