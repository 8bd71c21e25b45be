//! The host side of one device frame, shared by both GPU back ends (ash here, wgpu in
//! [`crate::wgpu_trace`]): the uniform block, the rays, the hit records read back, and the
//! octree facts the shader needs. Nothing here touches a device.

use glam::Vec3;
use rayon::prelude::*;

use super::{GpuError, WORD_BINDINGS};

use crate::cpu_trace::{Hit, MAX_ITERATIONS};
use crate::interface::{counters, flags, hit_flags, order_key, Params, HIT_WORDS, NO_ROOT};
use crate::octree::transform::Transform;
use crate::octree::validate::Validator;
use crate::octree::{AttributeKind, Octree};
use crate::render::beam::corner_coordinate;
use crate::render::{BeamPlan, CounterSums, Frame, RayGen, RenderOptions, Shade};

/// Bytes per pixel of the shaded colours (linear RGB, f32).
pub const COLOR_BYTES: u64 = 12;
/// Bytes of the counters buffer.
pub const COUNTER_BYTES: u64 = 4 * counters::WORDS as u64;

/// What a device frame copies back to the host.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Readback {
    /// Every hit record, the shaded image and the counters: a [`Frame`] with one hit per
    /// pixel, as the CPU back ends return it (what the aux EXR, the blur, comparisons with
    /// the CPU and callers of the hits need).
    #[default]
    Hits,
    /// The shaded image and the counters only: the [`Frame`]'s `hits` is empty, its counters
    /// and capped rays come from the device's sums
    /// ([`GpuFrame::counts`](super::GpuFrame::counts)).
    Image,
    /// The counters only: the image stays on the device, in the tracer's colour buffer, for
    /// whatever draws it there (the viewer's window, [`crate::wgpu_trace::WgpuTracer::image`]).
    Counters,
}

impl Readback {
    /// Whether the image comes back to the host.
    pub fn image(self) -> bool {
        self != Readback::Counters
    }
}

/// The frame's sums the trace pass made on the device (`interface::counters`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DeviceCounts {
    pub iterations: u64,
    pub hits: u64,
    pub capped: u64,
    /// The least and greatest hit distance (+inf and 0 without hits).
    pub t_min: f32,
    pub t_max: f32,
}

impl DeviceCounts {
    /// The counters buffer's dwords as read back.
    pub fn of(words: &[u32]) -> DeviceCounts {
        let at = |i: u32| words[i as usize];
        DeviceCounts {
            iterations: at(counters::ITERATIONS_LO) as u64
                | (at(counters::ITERATIONS_HI) as u64) << 32,
            hits: at(counters::HITS) as u64,
            capped: at(counters::CAPPED) as u64,
            t_min: crate::interface::from_order_key(at(counters::T_MIN)),
            t_max: crate::interface::from_order_key(at(counters::T_MAX)),
        }
    }
}

/// What the shader needs to know of an octree besides its words.
#[derive(Clone, Copy, Debug)]
pub struct OctreeFacts {
    /// Dword address of the root descriptor; [`NO_ROOT`] for an empty octree.
    pub root: u32,
    /// `Params::attributes`.
    pub attributes: u32,
    pub uniform_color: u32,
    pub transform: Transform,
}

impl OctreeFacts {
    pub fn of(octree: &Octree) -> OctreeFacts {
        OctreeFacts {
            root: octree.root.unwrap_or(NO_ROOT),
            attributes: match (octree.attributes, octree.uniform_color) {
                (AttributeKind::None, _) => 0,
                (AttributeKind::Dxt, None) => 1,
                (AttributeKind::Raw, None) => 2,
                (AttributeKind::Dxt, Some(_)) => 3,
                (AttributeKind::Raw, Some(_)) => 4,
            },
            uniform_color: octree.uniform_color.map_or(0, crate::dxt::encode_color),
            transform: octree.transform,
        }
    }
}

/// What a device tracer knows of its copy of an octree: the facts the shader needs, what the
/// last validation proved (an update checks again only the blocks that changed), and whether
/// the copy lags behind (an update was refused: the next one checks and copies everything).
pub struct DeviceCopy {
    pub facts: OctreeFacts,
    validator: Validator,
    stale: bool,
}

impl DeviceCopy {
    /// Validate `octree` in full before its first upload.
    pub fn new(octree: &Octree) -> Result<DeviceCopy, GpuError> {
        let mut validator = Validator::default();
        validator.check_all(octree).map_err(refused)?;
        Ok(DeviceCopy {
            facts: OctreeFacts::of(octree),
            validator,
            stale: false,
        })
    }

    /// Begin bringing the copy, in bindings of `chunk` dwords, up to date with `octree` (which
    /// must `fit` the uploaded words): validate what `dirty_pages` changed (everything after a
    /// refused update) and return the runs of words to copy ([`dirty_runs`] of those pages).
    /// The copy counts as stale until [`DeviceCopy::copied`] reports the runs on the device.
    pub fn begin_update(
        &mut self,
        octree: &Octree,
        dirty_pages: &[u32],
        fits: bool,
        chunk: usize,
    ) -> Result<Vec<(usize, usize)>, GpuError> {
        if !fits {
            self.stale = true;
            return Err(GpuError(
                "update: the octree's word count differs from the uploaded one".into(),
            ));
        }
        let stale = self.stale;
        self.stale = true;
        let checked = if stale {
            self.validator.check_all(octree)
        } else {
            self.validator.update(octree, dirty_pages)
        };
        checked.map_err(refused)?;
        let all: Vec<u32> = if stale {
            (0..octree.words.len().div_ceil(crate::octree::PAGE_DWORDS) as u32).collect()
        } else {
            Vec::new()
        };
        let dirty_pages = if stale { &all[..] } else { dirty_pages };
        self.facts.root = octree.root.unwrap_or(NO_ROOT);
        Ok(dirty_runs(dirty_pages, octree.words.len(), chunk))
    }

    /// Whether the runs [`DeviceCopy::begin_update`] returned reached the device.
    pub fn copied(&mut self, ok: bool) {
        self.stale = !ok;
    }
}

fn refused(e: impl std::fmt::Display) -> GpuError {
    GpuError(format!("the octree failed validation, not uploaded: {e}"))
}

/// log2 of the dwords per binding of an octree of `n_words` words on a device (named `device`)
/// whose largest storage-buffer binding is `range` bytes: bindings of at most `range` and
/// 2 GiB, and of at most `limit` bytes where given (at least 4 KiB; how tests split small
/// octrees). An error where the words need more than [`WORD_BINDINGS`] bindings.
pub fn word_chunks(
    n_words: usize,
    range: u64,
    limit: Option<u64>,
    device: &str,
) -> Result<u32, String> {
    let range = range.min(1 << 31).min(limit.unwrap_or(u64::MAX).max(4096));
    let shift = chunk_shift(range);
    let chunk = 1usize << shift;
    if n_words.div_ceil(chunk) > WORD_BINDINGS {
        return Err(format!(
            "the octree ({} MiB) exceeds {WORD_BINDINGS} storage-buffer bindings of {} MiB on {}",
            n_words >> 18,
            (chunk * 4) >> 20,
            device
        ));
    }
    Ok(shift)
}

/// log2 of the dwords per word binding for a largest binding of `range` bytes: a power of two,
/// at most 2^29 dwords (2 GiB).
pub fn chunk_shift(range: u64) -> u32 {
    (63 - (range / 4).max(1).leading_zeros()).min(29)
}

/// The host's half of one frame: the uniform block and the rays to upload.
pub struct FrameSetup {
    pub gen: RayGen,
    /// Beam corners per row and column.
    pub cw: u32,
    pub ch: u32,
    /// The pixel-centre directions (xyz per pixel, row by row), then the beam corners', for a
    /// device that does not generate them (empty where it does).
    pub dirs: Vec<f32>,
    /// [`RayGen::basis`]: what a device generates the directions from.
    pub basis: [f64; 11],
    pub params: Params,
}

impl FrameSetup {
    /// Bytes of the pixel directions (the first part of `dirs`).
    pub fn pixel_dir_bytes(&self) -> u64 {
        self.params.width as u64 * self.params.height as u64 * 12
    }

    /// Whether the frame runs the beam pass (asked for, and able to bound the rays' start).
    pub fn beam(&self) -> bool {
        self.params.flags & flags::BEAM != 0
    }

    /// Whether the depth pass runs after the trace pass (the depth grey needs the frame's hit
    /// range, which the trace pass sums).
    pub fn depth(&self) -> bool {
        self.params.flags & flags::DEPTH_COLORS != 0
    }

    /// Workgroups (of 64 invocations, each summing [`counters::CHUNK`] pixels) of the `count`
    /// pass, which sums the frame's counters after the trace pass.
    pub fn count_groups(&self) -> u32 {
        let n = self.params.width * self.params.height;
        n.div_ceil(counters::CHUNK).div_ceil(64)
    }

    /// The counters buffer's value before the frame: zero sums, the hit range's keys at +inf
    /// and 0 (what the host's reduction starts from).
    pub fn counters_start(&self) -> [u32; counters::WORDS as usize] {
        let mut c = [0u32; counters::WORDS as usize];
        c[counters::T_MIN as usize] = order_key(f32::INFINITY);
        c[counters::T_MAX as usize] = order_key(0.0);
        c
    }

    /// Bytes of the pixels' linear RGB (three f32 each).
    pub fn color_bytes(&self) -> u64 {
        self.params.width as u64 * self.params.height as u64 * COLOR_BYTES
    }

    /// Bytes of the hit records.
    pub fn hit_bytes(&self) -> u64 {
        self.params.width as u64 * self.params.height as u64 * HIT_WORDS as u64 * 4
    }

    /// Bytes copied back to the host for this frame with or without the hit records (the
    /// image, the counters, and the hits when asked; the timestamps are not counted).
    pub fn readback_bytes(&self, readback: Readback) -> u64 {
        match readback {
            Readback::Hits => self.color_bytes() + COUNTER_BYTES + self.hit_bytes(),
            Readback::Image => self.color_bytes() + COUNTER_BYTES,
            Readback::Counters => COUNTER_BYTES,
        }
    }

    /// Bytes of the beam corner directions (the second part of `dirs`).
    pub fn corner_dir_bytes(&self) -> u64 {
        self.cw as u64 * self.ch as u64 * 12
    }
}

pub use crate::render::beam::beam_corners;

/// The uniform block and rays of one frame of `opts` (the same [`RayGen`] rays as the CPU
/// back ends trace; with `host_rays` their directions, else only what the device generates
/// them from), with the octree words in chunks of 2^`chunk_shift` dwords.
pub fn frame_setup(
    opts: &RenderOptions,
    shade: Shade,
    facts: &OctreeFacts,
    chunk_shift: u32,
    host_rays: bool,
) -> FrameSetup {
    let (w, h) = (opts.width, opts.height);
    let gen = RayGen::new(&opts.camera, &facts.transform, w, h);
    let (cw, ch) = beam_corners(w, h);
    let n = if host_rays {
        w as usize * h as usize + cw as usize * ch as usize
    } else {
        0
    };
    let mut dirs = vec![0f32; 3 * n];
    let (pix, corners) = dirs.split_at_mut(if host_rays {
        3 * w as usize * h as usize
    } else {
        0
    });
    pix.par_chunks_mut(3 * w as usize)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, d) in row.chunks_exact_mut(3).enumerate() {
                let r = gen.ray(x as f64 + 0.5, y as f64 + 0.5, opts.lod);
                d.copy_from_slice(&r.dir.to_array());
            }
        });
    for (k, d) in corners.chunks_exact_mut(3).enumerate() {
        let (i, j) = (k as u32 % cw, k as u32 / cw);
        let r = gen.ray(corner_coordinate(i), corner_coordinate(j), 0.0);
        d.copy_from_slice(&r.dir.to_array());
    }
    let center = gen.ray(0.5, 0.5, opts.lod);
    // The beam runs where it can bound the rays' start (render::beam); elsewhere they start at 0.
    let plan = opts.beam.then(|| BeamPlan::new(&gen, opts.lod)).flatten();
    let mut srgb = [[0f32; 4]; 64];
    for b in 0..256 {
        srgb[b / 4][b % 4] = crate::srgb::decode(b as u8);
    }
    let params = Params {
        origin: center.origin.to_array(),
        origin_size: center.origin_size,
        width: w,
        height: h,
        flags: if opts.contours { flags::CONTOURS } else { 0 }
            | if plan.is_some() { flags::BEAM } else { 0 }
            // Every mode is shaded on the device (depth in a pass of its own after the trace
            // pass: FrameSetup::depth).
            | flags::COLORS
            | match shade {
                Shade::Color => 0,
                Shade::Normal => flags::NORMAL_COLORS,
                Shade::Depth => flags::DEPTH_COLORS,
                Shade::Iterations => flags::ITERATION_COLORS,
                Shade::Level => flags::LEVEL_COLORS,
            },
        max_iterations: MAX_ITERATIONS,
        dir_size: center.dir_size,
        beam_dir_size: plan.map_or(0.0, |p| p.dir_size),
        t_max: center.t_max,
        attributes: facts.attributes,
        root: facts.root,
        beam_cw: cw,
        beam_ch: ch,
        chunk_shift,
        inf: f32::INFINITY,
        uniform_color: facts.uniform_color,
        beam_scale: plan.map_or(0.0, |p| p.scale),
        pad: 0,
        beam_reach: plan.map_or([0; 4], |p| p.reach),
        srgb,
    };
    FrameSetup {
        basis: gen.basis(),
        gen,
        cw,
        ch,
        dirs,
        params,
    }
}

/// The [`Frame`] of a frame read back without its hit records: no hits, the device's
/// counters.
pub fn counted_frame(c: &DeviceCounts, setup: &FrameSetup, beam: bool, seconds: f64) -> Frame {
    let (w, h) = (setup.params.width, setup.params.height);
    Frame {
        width: w,
        height: h,
        hits: Vec::new(),
        counters: CounterSums {
            rays: w as u64 * h as u64,
            beam_rays: if beam {
                setup.cw as u64 * setup.ch as u64
            } else {
                0
            },
            iterations: c.iterations,
            ..Default::default()
        },
        seconds,
        cpu_seconds: None,
        scale: setup.gen.scale,
        pixel_angle: setup.gen.pixel_angle,
        capped: c.capped,
        simd_efficiency: None,
    }
}

/// The [`Frame`] of the hit records `words` read back ([`HIT_WORDS`] dwords per pixel),
/// traced in `seconds` of wall time.
pub fn decode_hits(words: &[u32], setup: &FrameSetup, beam: bool, seconds: f64) -> Frame {
    let (w, h) = (setup.params.width, setup.params.height);
    let mut counters = CounterSums {
        rays: w as u64 * h as u64,
        beam_rays: if beam {
            setup.cw as u64 * setup.ch as u64
        } else {
            0
        },
        ..Default::default()
    };
    let mut capped = 0;
    let hits: Vec<Option<Hit>> = words
        .chunks_exact(HIT_WORDS)
        .map(|r| {
            counters.iterations += r[6] as u64;
            capped += (r[7] & hit_flags::CAPPED != 0) as u64;
            (r[7] & hit_flags::HIT != 0).then(|| Hit {
                t: f32::from_bits(r[0]),
                pos: Vec3::new(
                    f32::from_bits(r[1]),
                    f32::from_bits(r[2]),
                    f32::from_bits(r[3]),
                ),
                node: r[4],
                child: r[5] & 0xff,
                level: r[5] >> 8,
                iterations: r[6],
            })
        })
        .collect();
    Frame {
        width: w,
        height: h,
        hits,
        counters,
        seconds,
        // Host CPU time says nothing about a device's work.
        cpu_seconds: None,
        scale: setup.gen.scale,
        pixel_angle: setup.gen.pixel_angle,
        capped,
        simd_efficiency: None,
    }
}

/// The dword ranges `[a, b)` of `dirty_pages` (8 KiB pages of an octree of `n_words` words),
/// merged where adjacent and cut at the bindings' boundaries (`chunk` dwords each).
pub fn dirty_runs(dirty_pages: &[u32], n_words: usize, chunk: usize) -> Vec<(usize, usize)> {
    let page = crate::octree::PAGE_DWORDS;
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for &p in dirty_pages {
        let (a, b) = (p as usize * page, ((p as usize + 1) * page).min(n_words));
        if a >= b {
            continue;
        }
        match runs.last_mut() {
            Some((_, end)) if *end == a && a % chunk != 0 => *end = b,
            _ => runs.push((a, b)),
        }
    }
    let mut split = Vec::new();
    for (a, b) in runs {
        let mut x = a;
        while x < b {
            let y = b.min((x / chunk + 1) * chunk);
            split.push((x, y));
            x = y;
        }
    }
    split
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dirty_runs_merge_and_cut_at_bindings() {
        let page = crate::octree::PAGE_DWORDS;
        // Pages 0, 1 and 2 with bindings of two pages: [0, 2 pages) and [2 pages, ...).
        let r = dirty_runs(&[0, 1, 2], 3 * page - 5, 2 * page);
        assert_eq!(r, vec![(0, 2 * page), (2 * page, 3 * page - 5)]);
        // A page past the end is skipped.
        assert!(dirty_runs(&[9], page, page).is_empty());
    }

    #[test]
    fn order_keys_sort_as_the_floats() {
        use crate::interface::from_order_key;
        let v = [
            f32::NEG_INFINITY,
            -3.5,
            -1e-30,
            -0.0,
            0.0,
            1e-30,
            1.0,
            2.5e7,
            f32::INFINITY,
        ];
        for w in v.windows(2) {
            assert!(order_key(w[0]) < order_key(w[1]), "{} {}", w[0], w[1]);
        }
        for x in v {
            assert_eq!(from_order_key(order_key(x)).to_bits(), x.to_bits());
        }
    }

    #[test]
    fn readback_bytes_follow_the_formula() {
        let facts = OctreeFacts {
            root: NO_ROOT,
            attributes: 0,
            uniform_color: 0,
            transform: Transform::default(),
        };
        let opts = RenderOptions {
            width: 1024,
            height: 768,
            camera: crate::render::Camera::framing(&facts.transform),
            backend: crate::render::Backend::Wgpu,
            beam: true,
            contours: true,
            lod: 1.0,
        };
        let s = frame_setup(&opts, Shade::Color, &facts, 20, false);
        let px = 1024 * 768;
        assert_eq!(s.readback_bytes(Readback::Image), px * 12 + 24);
        assert_eq!(s.readback_bytes(Readback::Hits), px * (12 + 32) + 24);
        assert_eq!(s.readback_bytes(Readback::Counters), 24);
    }

    #[test]
    fn chunk_shift_is_a_power_of_two_of_the_range() {
        assert_eq!(chunk_shift(128 << 20), 25);
        assert_eq!(chunk_shift(u64::MAX), 29);
        assert_eq!(chunk_shift(4096), 10);
    }
}
