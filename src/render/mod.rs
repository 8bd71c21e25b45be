//! Rendering an octree on the CPU: rays from a camera, traced in 8×8 tiles in Morton order on
//! all cores, optionally started by the beam pass (paper §5), then shaded and optionally blurred
//! (paper §6). The output buffers (hits, depths, normals) feed the PNG, the auxiliary EXR and
//! `esvo diff`.

pub mod camera;
pub mod output;
pub mod triangles;

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use crate::cpu_trace::{self, Counters, Hit, PacketBackend, PacketStats, Ray, TraceOptions};
use crate::octree::Octree;

pub use camera::{Camera, RayGen};

/// Which ray caster runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backend {
    /// The SIMD packet traversal (16 lanes with AVX-512, 8 with AVX2, portable otherwise).
    Cpu,
    /// The scalar reference traversal.
    CpuScalar,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::CpuScalar => "cpu-scalar",
        }
    }
}

/// What to show.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shade {
    /// Voxel colour with headlight Lambert shading.
    Color,
    Normal,
    Depth,
    Iterations,
    Level,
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

/// Side of a beam block in pixels.
pub const BEAM_BLOCK: u32 = 4;
// The packet loop of `render` takes one beam distance per 4x4 block of a tile.
const _: () = assert!(BEAM_BLOCK == 4 && TILE.is_multiple_of(BEAM_BLOCK));
/// LOD footprint of beam rays in pixels: 2·√2 block sizes, so geometry cannot slip between
/// the corner rays.
pub const BEAM_LOD: f32 = BEAM_BLOCK as f32 * 2.83;
const TILE: u32 = 8;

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

/// `ray` re-parameterised to start at `t0`: origin moved there, footprint kept consistent.
fn moved(ray: &Ray, t0: f32) -> Ray {
    if t0 <= 0.0 {
        return *ray;
    }
    Ray {
        origin: ray.origin + ray.dir * t0,
        origin_size: ray.origin_size + t0 * ray.dir_size,
        t_max: ray.t_max - t0,
        ..*ray
    }
}

/// Trace `ray` starting at `t0` (its origin moved there, footprint kept consistent).
fn trace_from(
    o: &Octree,
    ray: &Ray,
    t0: f32,
    opts: &TraceOptions,
    c: &mut Counters,
) -> (Option<Hit>, bool) {
    let t0 = t0.max(0.0);
    let (hit, capped) = cpu_trace::trace_counted(o, &moved(ray, t0), opts, c);
    (hit.map(|h| Hit { t: h.t + t0, ..h }), capped)
}

/// The beam pass: for each 4×4 block corner, a conservative distance that no geometry of the
/// block's rays lies before (`+∞` where the corner ray misses). Traced by the frame's backend,
/// a row of corners at a time.
fn beam_pass(
    o: &Octree,
    gen: &RayGen,
    backend: Backend,
    w: u32,
    h: u32,
    sums: &mut CounterSums,
) -> (Vec<f32>, u32) {
    let cw = w.div_ceil(BEAM_BLOCK) + 1;
    let ch = h.div_ceil(BEAM_BLOCK) + 1;
    let opts = TraceOptions {
        contours: false,
        ..Default::default()
    };
    // Bands of 4 corner rows, traced in 4x4 blocks of corners (one 16-lane packet, or two of
    // 8), as the fine pass traces pixels: coherent packets.
    let bands: Vec<(Vec<f32>, CounterSums)> = (0..ch.div_ceil(4))
        .into_par_iter()
        .map(|band| {
            let mut s = CounterSums::default();
            let mut c = Counters::default();
            let j0 = band * 4;
            let rows = (ch - j0).min(4);
            // Lane l of block b holds corner (i, j0 + jj).
            let corner = |k: usize| {
                let (b, l) = (k as u32 / 16, k as u32 % 16);
                (b * 4 + l % 4, l / 4)
            };
            let mut rays = vec![Ray::idle(); (cw.div_ceil(4) * 16) as usize];
            let corner_rows: [DVec3; 4] =
                std::array::from_fn(|k| gen.row(((j0 + k as u32) * BEAM_BLOCK) as f64));
            for (b, block) in rays.chunks_mut(16).enumerate() {
                let columns: [DVec3; 4] = std::array::from_fn(|k| {
                    gen.column(((b as u32 * 4 + k as u32) * BEAM_BLOCK) as f64)
                });
                let dirs = RayGen::block_dirs(&columns, &corner_rows);
                for (l, ray) in block.iter_mut().enumerate() {
                    let (i, jj) = corner(b * 16 + l);
                    if i < cw && jj < rows {
                        *ray = gen.ray_along(dirs[l], BEAM_LOD);
                    }
                }
            }
            s.beam_rays += (cw * rows) as u64;
            let hits: Vec<Option<Hit>> = match backend {
                Backend::CpuScalar => rays
                    .iter()
                    .map(|ray| {
                        if ray.t_max < 0.0 {
                            None
                        } else {
                            cpu_trace::trace_counted(o, ray, &opts, &mut c).0
                        }
                    })
                    .collect(),
                Backend::Cpu => {
                    let mut out = vec![None; rays.len()];
                    let mut stats = PacketStats::default();
                    cpu_trace::trace_rays_with(
                        PacketBackend::detect(),
                        o,
                        &rays,
                        &opts,
                        &mut out,
                        &mut stats,
                        Some(&mut c),
                    );
                    out
                }
            };
            let mut t = vec![f32::INFINITY; (cw * rows) as usize];
            for (k, hit) in hits.into_iter().enumerate() {
                let (i, jj) = corner(k);
                if i < cw && jj < rows {
                    if let Some(hit) = hit {
                        t[(jj * cw + i) as usize] =
                            (hit.t - 0.5 * (-(hit.level as f32)).exp2()).max(0.0);
                    }
                }
            }
            s.add(&c);
            (t, s)
        })
        .collect();
    let mut out = Vec::with_capacity((cw * ch) as usize);
    for (t, s) in bands {
        out.extend(t);
        sums.merge(&s);
    }
    (out, cw)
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
    let beam = opts
        .beam
        .then(|| beam_pass(o, &gen, opts.backend, w, h, &mut sums));
    let topts = TraceOptions {
        contours: opts.contours,
        ..Default::default()
    };
    let corner_t = |x: u32, y: u32| match &beam {
        Some((t, cw)) => {
            let (bx, by) = (x / BEAM_BLOCK, y / BEAM_BLOCK);
            let at = |i: u32, j: u32| t[(j * cw + i) as usize];
            at(bx, by)
                .min(at(bx + 1, by))
                .min(at(bx, by + 1))
                .min(at(bx + 1, by + 1))
        }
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
                            let (hit, cap) = trace_from(o, &ray, t0, &topts, &mut c);
                            capped += cap as u64;
                            hit
                        } else {
                            None
                        };
                        strip[at(x, y)] = hit;
                    }
                }
            }
            Backend::Cpu => {
                // Blocks of 4x4 pixels (one 16-lane packet, or two 8-lane packets of
                // 4x2), traced with several packets in flight; lanes outside the image or
                // skipped by the beam idle.
                const N: usize = (TILE * TILE) as usize;
                let mut rays = [Ray::idle(); N];
                // Per ray: its pixel in the tile and the beam distance it starts at.
                let mut lanes: [Option<(usize, f32)>; N] = [None; N];
                let mut n = 0;
                let x0 = tx * TILE;
                let columns: [DVec3; TILE as usize] =
                    std::array::from_fn(|i| gen.column((x0 + i as u32) as f64 + 0.5));
                for py in (ty * TILE..(ty + 1) * TILE).step_by(4) {
                    let rows: [DVec3; 4] =
                        std::array::from_fn(|j| gen.row((py + j as u32) as f64 + 0.5));
                    for qx in (x0..x0 + TILE).step_by(4) {
                        // One beam distance per 4x4 block (BEAM_BLOCK = 4).
                        let t0 = corner_t(qx, py);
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
                                    let ray = gen.ray_along(dirs[l as usize], opts.lod);
                                    rays[n] = moved(&ray, t0);
                                    lanes[n] = Some((at(x, y), t0.max(0.0)));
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
                    if let Some((i, t0)) = lane {
                        strip[i] = hit.map(|h| Hit { t: h.t + t0, ..h });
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
        simd_efficiency: (opts.backend == Backend::Cpu).then(|| stats.simd_efficiency()),
    }
}

/// Colour and normal of a hit voxel (white and the view-facing normal without attributes).
pub fn hit_attributes(o: &Octree, hit: &Hit, view: Vec3) -> ([u8; 4], Vec3) {
    o.voxel_attributes(hit.node, hit.child)
        .unwrap_or(([255, 255, 255, 255], -view))
}

fn heat(v: f32) -> [f32; 3] {
    let v = v.clamp(0.0, 1.0);
    [
        (1.5 - (4.0 * v - 3.0).abs()).clamp(0.0, 1.0),
        (1.5 - (4.0 * v - 2.0).abs()).clamp(0.0, 1.0),
        (1.5 - (4.0 * v - 1.0).abs()).clamp(0.0, 1.0),
    ]
}

/// Headlight Lambert factor of the colour shading: `0.15 + 0.85·|n·(−d)|`.
pub(crate) fn lambert(n: Vec3, d: Vec3) -> f32 {
    0.15 + 0.85 * n.dot(-d).abs()
}

/// False colour of a unit normal: `(n + 1) / 2` as sRGB bytes, back in linear RGB.
pub(crate) fn normal_color(n: Vec3) -> [f32; 3] {
    let n = n * 0.5 + 0.5;
    [n.x, n.y, n.z].map(|c| crate::srgb::decode((c * 255.0) as u8))
}

/// Grey of the depth shading: near white, far dark, over the frame's hit range.
pub(crate) fn depth_gray(t: f32, tmin: f32, tmax: f32) -> [f32; 3] {
    let v = if tmax > tmin {
        1.0 - (t - tmin) / (tmax - tmin)
    } else {
        1.0
    };
    [v * v; 3]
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

/// Shade a frame into linear RGB (background: dark grey-blue).
pub fn shade(o: &Octree, f: &Frame, opts: &RenderOptions, mode: Shade) -> Vec<[f32; 3]> {
    let gen = RayGen::new(&opts.camera, &o.transform, f.width, f.height);
    let (mut tmin, mut tmax) = (f32::INFINITY, 0.0f32);
    for h in f.hits.iter().flatten() {
        tmin = tmin.min(h.t);
        tmax = tmax.max(h.t);
    }
    f.hits
        .par_iter()
        .enumerate()
        .map(|(i, hit)| {
            let Some(hit) = hit else {
                return [0.05, 0.06, 0.09];
            };
            let (x, y) = (i as u32 % f.width, i as u32 / f.width);
            let d = gen.ray(x as f64 + 0.5, y as f64 + 0.5, 0.0).dir;
            match mode {
                Shade::Color => {
                    let (c, n) = hit_attributes(o, hit, d);
                    let lambert = lambert(n, d);
                    [
                        crate::srgb::decode(c[0]) * lambert,
                        crate::srgb::decode(c[1]) * lambert,
                        crate::srgb::decode(c[2]) * lambert,
                    ]
                }
                Shade::Normal => normal_color(hit_attributes(o, hit, d).1),
                Shade::Depth => depth_gray(hit.t, tmin, tmax),
                Shade::Iterations => heat(hit.iterations as f32 / 100.0),
                Shade::Level => heat(hit.level as f32 / 16.0),
            }
        })
        .collect()
}

/// The post-process blur of paper §6: each pixel averages a disc whose radius is its voxel's
/// projected size in pixels, shrunk to any smaller radius it meets (no bleeding from finer
/// voxels). Pixels whose voxel is at most one pixel wide are copied.
pub fn blur(f: &Frame, rgb: &[[f32; 3]]) -> Vec<[f32; 3]> {
    const MAX_R: i32 = 24;
    let radius: Vec<f32> = f
        .hits
        .iter()
        .map(|h| match h {
            Some(h) => ((-(h.level as f32)).exp2() / (h.t.max(1e-30) * f.pixel_angle))
                .clamp(1.0, MAX_R as f32),
            None => 1.0,
        })
        .collect();
    let mut offsets: Vec<(i32, i32, f32)> = Vec::new();
    for dy in -MAX_R..=MAX_R {
        for dx in -MAX_R..=MAX_R {
            let d = ((dx * dx + dy * dy) as f32).sqrt();
            if d <= MAX_R as f32 {
                offsets.push((dx, dy, d));
            }
        }
    }
    offsets.sort_by(|a, b| a.2.total_cmp(&b.2));
    let (w, h) = (f.width as i32, f.height as i32);
    (0..(w * h) as usize)
        .into_par_iter()
        .map(|i| {
            let mut r = radius[i];
            if r <= 1.0 || f.hits[i].is_none() {
                return rgb[i];
            }
            let (x, y) = (i as i32 % w, i as i32 / w);
            let (mut acc, mut wsum) = ([0.0f32; 3], 0.0f32);
            for &(dx, dy, d) in &offsets {
                if d >= r {
                    break;
                }
                let (sx, sy) = (x + dx, y + dy);
                if sx < 0 || sy < 0 || sx >= w || sy >= h {
                    continue;
                }
                let j = (sy * w + sx) as usize;
                if f.hits[j].is_none() {
                    continue;
                }
                r = r.min(radius[j].max(d + 0.5));
                let wt = (r - d).clamp(0.0, 1.0);
                for k in 0..3 {
                    acc[k] += rgb[j][k] * wt;
                }
                wsum += wt;
            }
            if wsum > 0.0 {
                acc.map(|a| a / wsum)
            } else {
                rgb[i]
            }
        })
        .collect()
}

/// Linear RGB to sRGB bytes.
pub fn to_srgb8(rgb: &[[f32; 3]]) -> Vec<u8> {
    rgb.iter()
        .flat_map(|c| c.map(crate::srgb::encode))
        .collect()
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
