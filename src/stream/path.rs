//! A camera path rendered from a streamed file: before each frame the [`Streamer`] updates for
//! the frame's view and prefetches for the next one, the tracer's device copy takes the pages
//! that changed, and the frame is traced on any back end ([`crate::render::Tracer`]) and
//! written. [`render_path`] is `esvo render --memory-budget`/`--path`; its [`PathReport`] is
//! that command's `--json`.
//!
//! ```no_run
//! use esvo::render::{Backend, TracerOptions};
//! use esvo::stream::path::{render_path, PathOptions, PathOutput, StreamedRenderer};
//!
//! let cameras = esvo::stream::read_path("path.json".as_ref()).unwrap();
//! let opts = PathOptions {
//!     tracer: TracerOptions { backend: Backend::Vulkan, ..Default::default() },
//!     ..PathOptions::new(640, 480)
//! };
//! let mut r = StreamedRenderer::open("scene.esvo".as_ref(), opts).unwrap();
//! let out = PathOutput::numbered("frames/%04d.png".into(), None).unwrap();
//! let report = render_path(&mut r, &cameras, &out, &mut |_| {}).unwrap();
//! println!("{} frames, peak {} bytes", report.frames, report.resident_bytes);
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{StreamOptions, Streamer, UpdateStats, View};
use crate::octree::validate::Validator;
use crate::octree::{Octree, Transform};
use crate::render::{Backend, Camera, Rendered, Tracer, TracerOptions};

/// How to stream and render.
#[derive(Clone, Debug)]
pub struct PathOptions {
    /// Largest resident size in bytes ([`StreamOptions::budget_bytes`]).
    pub budget_bytes: u64,
    /// Threads reading slices at once.
    pub io_threads: usize,
    /// Wall-time budget of the slice updates per frame (`None`: until nothing more improves).
    pub update_seconds: Option<f64>,
    pub tracer: TracerOptions,
    /// Output size of every frame.
    pub width: u32,
    pub height: u32,
}

impl PathOptions {
    /// `width`×`height` frames within 256 MiB, 4 reader threads, updates until converged, the
    /// default tracer.
    pub fn new(width: u32, height: u32) -> PathOptions {
        PathOptions {
            budget_bytes: 256 << 20,
            io_threads: 4,
            update_seconds: None,
            tracer: TracerOptions::default(),
            width,
            height,
        }
    }
}

/// A streamed file and a tracer of its resident octree.
pub struct StreamedRenderer {
    streamer: Streamer,
    tracer: Tracer,
    /// The tracer's options (to make it again when the arena is laid out again).
    tracer_opts: TracerOptions,
    /// Checks the octree after every update before the CPU back end traces it (the Vulkan
    /// tracer checks what it copies itself), incrementally: the blocks that changed in full.
    validator: Validator,
    /// The last check failed, or nothing was checked yet: the next one checks everything.
    stale: bool,
    width: u32,
    height: u32,
}

impl StreamedRenderer {
    /// Open `file` for streaming and prepare the tracer (Vulkan: upload the trunk).
    pub fn open(file: &Path, opts: PathOptions) -> Result<StreamedRenderer, String> {
        if let Some(s) = opts.update_seconds {
            if !(s > 0.0 && s.is_finite()) {
                return Err(format!(
                    "--update-ms {}: expected a positive number",
                    s * 1e3
                ));
            }
        }
        opts.tracer.check().map_err(|e| e.to_string())?;
        opts.tracer
            .traced_size(opts.width, opts.height)
            .map_err(|e| e.to_string())?;
        let stream = StreamOptions {
            budget_bytes: opts.budget_bytes,
            io_threads: opts.io_threads.clamp(1, 64),
            update_seconds: opts.update_seconds,
            lod: opts.tracer.sample_lod(),
        };
        let mut streamer = Streamer::open(file, stream).map_err(|e| e.to_string())?;
        // The device copy starts from the octree as it is now.
        streamer.take_dirty_pages();
        let tracer =
            Tracer::new(streamer.octree(), opts.tracer.clone()).map_err(|e| e.to_string())?;
        Ok(StreamedRenderer {
            streamer,
            tracer,
            tracer_opts: opts.tracer,
            validator: Validator::default(),
            stale: true,
            width: opts.width,
            height: opts.height,
        })
    }

    /// Change the memory budget ([`Streamer::set_budget`]: evicting down to a lower one, and
    /// the arena laid out again at the new size, its old pages given back). The tracer's
    /// device copy is made again.
    pub fn set_budget(&mut self, budget_bytes: u64) -> Result<(), String> {
        self.streamer
            .set_budget(budget_bytes)
            .map_err(|e| e.to_string())?;
        self.streamer.take_dirty_pages();
        if self.tracer_opts.backend != Backend::Cpu {
            // (The word count changed: a new device copy.)
            self.tracer = Tracer::new(self.streamer.octree(), self.tracer_opts.clone())
                .map_err(|e| e.to_string())?;
        }
        self.stale = true;
        Ok(())
    }

    /// Bring the tracer up to date with the streamer's octree: the pages an update changed
    /// are checked (CPU back end: by the validator here; Vulkan: by the tracer) and copied.
    /// A refused check leaves the tracer behind and names what failed; the next call checks
    /// everything.
    fn sync(&mut self) -> Result<(), String> {
        let dirty = self.streamer.take_dirty_pages();
        let o = self.streamer.octree();
        if self.tracer_opts.backend == Backend::Cpu {
            let stale = std::mem::replace(&mut self.stale, true);
            let checked = if stale {
                self.validator.check_all(o)
            } else {
                self.validator.update(o, &dirty)
            };
            checked.map_err(|e| {
                format!(
                    "{}: the streamed octree failed validation, not rendered: {e}",
                    self.streamer.path().display()
                )
            })?;
            self.stale = false;
        }
        self.tracer.update(o, &dirty).map_err(|e| e.to_string())
    }

    /// Trace with a new tracer made from `opts` (another back end or device, such as a wgpu
    /// device shared with a window: [`TracerOptions::wgpu_device`]); its device copy starts
    /// from the resident octree.
    pub fn replace_tracer(&mut self, opts: TracerOptions) -> Result<(), String> {
        opts.traced_size(self.width, self.height)
            .map_err(|e| e.to_string())?;
        self.streamer.take_dirty_pages();
        self.tracer =
            Tracer::new(self.streamer.octree(), opts.clone()).map_err(|e| e.to_string())?;
        self.tracer_opts = opts;
        self.stale = true;
        Ok(())
    }

    /// Leave the frames' image on the device (a wgpu tracer: [`Tracer::set_image_on_device`]).
    pub fn set_image_on_device(&mut self, on: bool) {
        self.tracer.set_image_on_device(on);
    }

    /// Change the output size of the next frames.
    pub fn set_size(&mut self, width: u32, height: u32) -> Result<(), String> {
        self.tracer_opts
            .traced_size(width, height)
            .map_err(|e| e.to_string())?;
        self.width = width;
        self.height = height;
        Ok(())
    }

    /// Change the per-frame tracer options (beam, blur, shading, LOD, supersampling); the back
    /// end and the device stay ([`Tracer::set_options`]).
    pub fn set_tracer_options(&mut self, opts: TracerOptions) -> Result<(), String> {
        self.tracer
            .set_options(opts.clone())
            .map_err(|e| e.to_string())?;
        self.tracer_opts = opts;
        Ok(())
    }

    /// The octree-to-world transform (for a default camera).
    pub fn transform(&self) -> Transform {
        self.streamer.header.transform
    }

    pub fn streamer(&self) -> &Streamer {
        &self.streamer
    }

    pub fn tracer(&self) -> &Tracer {
        &self.tracer
    }

    /// The resident octree.
    pub fn octree(&self) -> &Octree {
        self.streamer.octree()
    }

    /// Warnings of the updates since the last call (a slice that failed its checksum, ...).
    pub fn take_warnings(&mut self) -> Vec<String> {
        self.streamer.take_warnings()
    }

    /// One frame of `camera`: update the resident slices for its view (and prefetch for
    /// `next`, the following frame's), bring the device copy up to date, trace.
    pub fn frame(
        &mut self,
        camera: &Camera,
        next: Option<&Camera>,
    ) -> Result<(Rendered, UpdateStats), String> {
        let (tw, th) = self
            .tracer
            .options()
            .traced_size(self.width, self.height)
            .map_err(|e| e.to_string())?;
        let transform = self.transform();
        let mut views = vec![View::new(camera, &transform, tw, th)];
        if let Some(next) = next {
            views.push(View::new(next, &transform, tw, th));
        }
        let st = self.streamer.update(&views);
        self.sync()?;
        let o = self.streamer.octree();
        let r = self
            .tracer
            .render(o, camera, self.width, self.height)
            .map_err(|e| e.to_string())?;
        Ok((r, st))
    }
}

/// Where frames go: one PNG (and aux EXR), or a frame-number pattern for each.
#[derive(Clone, Debug)]
pub struct PathOutput {
    png: PathBuf,
    aux: Option<PathBuf>,
    numbered: bool,
}

impl PathOutput {
    /// One frame to `png` (and `aux`).
    pub fn single(png: PathBuf, aux: Option<PathBuf>) -> PathOutput {
        PathOutput {
            png,
            aux,
            numbered: false,
        }
    }

    /// Frame `i` to `png` and `aux` with their `%d` or `%0Nd` replaced by `i`.
    pub fn numbered(png: PathBuf, aux: Option<PathBuf>) -> Result<PathOutput, String> {
        let out = PathOutput {
            png,
            aux,
            numbered: true,
        };
        out.at(0)?;
        Ok(out)
    }

    /// Whether frames are numbered (a path) or one (a single view).
    pub fn is_numbered(&self) -> bool {
        self.numbered
    }

    /// The PNG and aux paths of frame `i`.
    pub fn at(&self, i: usize) -> Result<(PathBuf, Option<PathBuf>), String> {
        let at = |pattern: &Path, flag: &str| -> Result<PathBuf, String> {
            if !self.numbered {
                return Ok(pattern.to_path_buf());
            }
            frame_path(pattern, i).ok_or_else(|| {
                format!(
                    "{flag} {}: a camera path needs a frame-number pattern such as frames/%04d.png",
                    pattern.display()
                )
            })
        };
        Ok((
            at(&self.png, "-o")?,
            self.aux.as_deref().map(|a| at(a, "--aux")).transpose()?,
        ))
    }
}

/// A camera per frame: a JSON list of cameras, or `{"keyframes": [...], "frames": N}` whose
/// eye, look-at, up and field of view are interpolated linearly into N frames.
pub fn read_path(path: &Path) -> Result<Vec<Camera>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let at = |e: String| format!("{}: {e}", path.display());
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| at(e.to_string()))?;
    let parse = |v: &serde_json::Value| -> Result<Vec<Camera>, String> {
        serde_json::from_value::<Vec<Camera>>(v.clone())
            .map_err(|e| at(format!("expected a list of cameras: {e}")))
    };
    let cams = if v.is_array() {
        parse(&v)?
    } else {
        let keys = parse(&v["keyframes"])?;
        let frames = v["frames"]
            .as_u64()
            .filter(|&n| (1..=1_000_000).contains(&n))
            .ok_or_else(|| at("\"frames\": expected a frame count 1..=1000000".into()))?;
        if keys.is_empty() {
            return Err(at("no keyframes".into()));
        }
        (0..frames)
            .map(|f| {
                let x = if frames == 1 {
                    0.0
                } else {
                    f as f64 * (keys.len() - 1) as f64 / (frames - 1) as f64
                };
                let i = (x.floor() as usize).min(keys.len() - 1);
                let j = (i + 1).min(keys.len() - 1);
                let t = x - i as f64;
                let lerp =
                    |a: [f64; 3], b: [f64; 3]| std::array::from_fn(|k| a[k] + (b[k] - a[k]) * t);
                Camera {
                    eye: lerp(keys[i].eye, keys[j].eye),
                    look_at: lerp(keys[i].look_at, keys[j].look_at),
                    up: lerp(keys[i].up, keys[j].up),
                    fov: keys[i].fov + (keys[j].fov - keys[i].fov) * t,
                }
            })
            .collect()
    };
    if cams.is_empty() {
        return Err(at("no cameras".into()));
    }
    for (i, c) in cams.iter().enumerate() {
        c.check().map_err(|e| at(format!("camera {i}: {e}")))?;
    }
    Ok(cams)
}

/// `frames/%04d.png` with frame `i`: the first `%d` or `%0Nd` replaced by the number.
pub fn frame_path(pattern: &Path, i: usize) -> Option<PathBuf> {
    let s = pattern.to_str()?;
    let at = s.find('%')?;
    let rest = &s[at + 1..];
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    if !rest[digits.len()..].starts_with('d') {
        return None;
    }
    let width: usize = digits.parse().unwrap_or(0);
    Some(PathBuf::from(format!(
        "{}{i:0width$}{}",
        &s[..at],
        &rest[digits.len() + 1..]
    )))
}

/// What [`render_path`] tells its caller while it runs.
pub enum Event<'a> {
    /// A streaming warning (printed by the command line on stderr).
    Warning(String),
    /// A frame was written.
    Frame(&'a FrameReport),
}

/// Render `cameras` in order into `out`, streaming; `on` hears every warning and frame.
/// Runs on the current rayon pool.
pub fn render_path(
    r: &mut StreamedRenderer,
    cameras: &[Camera],
    out: &PathOutput,
    on: &mut dyn FnMut(Event),
) -> Result<PathReport, String> {
    let mut frames = Vec::new();
    let mut total = UpdateStats::default();
    let start = Instant::now();
    let budget = r.streamer.budget_bytes();
    for (i, cam) in cameras.iter().enumerate() {
        let frame_start = Instant::now();
        let (rendered, st) = r.frame(cam, cameras.get(i + 1))?;
        for w in r.take_warnings() {
            on(Event::Warning(w));
        }
        total += st;
        let (png, aux) = out.at(i)?;
        if let Some(dir) = png.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        rendered.write(r.octree(), &png, aux.as_deref())?;
        let s = &r.streamer;
        let f = FrameReport {
            frame: i,
            output: png,
            seconds: frame_start.elapsed().as_secs_f64(),
            render_seconds: rendered.frame.seconds,
            kernel_seconds: rendered.kernel_seconds,
            update_seconds: st.seconds,
            resident_bytes: s.resident_bytes(),
            peak_resident_bytes: s.peak_bytes(),
            budget_bytes: budget,
            slices_resident: s.resident_slices().len(),
            slices_loaded: st.slices_loaded,
            slices_evicted: st.slices_evicted,
            io_bytes: st.io_bytes,
            loaded_bytes: st.loaded_bytes,
            io_seconds: st.io_seconds,
            place_seconds: st.place_seconds,
            load_cpu_seconds: st.load_cpu_seconds,
            feedback_seconds: st.feedback_seconds,
            blocks_moved: st.blocks_moved,
            converged: st.converged,
            hits: rendered.hits(),
        };
        on(Event::Frame(&f));
        frames.push(f);
    }
    let seconds = start.elapsed().as_secs_f64();
    let s = &r.streamer;
    let rate = |bytes: u64, secs: f64| {
        if secs > 0.0 {
            bytes as f64 / secs / 1e6
        } else {
            0.0
        }
    };
    let (frame, per_frame) = if out.numbered {
        (None, Some(frames))
    } else {
        (frames.pop().map(SingleFrame::from), None)
    };
    let opts = r.tracer.options();
    Ok(PathReport {
        backend: opts.backend.name(),
        width: r.width,
        height: r.height,
        supersample: opts.supersample,
        frames: cameras.len(),
        seconds,
        resident_bytes: s.peak_bytes(),
        budget_bytes: budget,
        arena_bytes: s.arena_bytes(),
        slices: s.slice_count(),
        slices_loaded: total.slices_loaded,
        slices_evicted: total.slices_evicted,
        io_bytes: total.io_bytes,
        io_seconds: total.io_seconds,
        io_mb_per_s: rate(total.io_bytes, total.io_seconds),
        place_seconds: total.place_seconds,
        feedback_seconds: total.feedback_seconds,
        loaded_bytes: total.loaded_bytes,
        load_mb_per_s: rate(total.loaded_bytes, total.io_seconds + total.place_seconds),
        load_cpu_seconds: total.load_cpu_seconds,
        load_mb_per_cpu_s: rate(total.loaded_bytes, total.load_cpu_seconds),
        update_seconds: total.seconds,
        blocks_moved: total.blocks_moved,
        failed_slices: s.failed_slices().into_iter().map(|f| f.1).collect(),
        merges: total.merges,
        splits: total.splits,
        unmerges: total.unmerges,
        trunk_bytes: s.trunk_bytes(),
        device: r.tracer.device().map(|d| d.name.clone()),
        frame,
        per_frame,
    })
}

/// One frame of a streamed render (`per_frame` of [`PathReport`]).
#[derive(Clone, Debug, serde::Serialize)]
pub struct FrameReport {
    pub frame: usize,
    pub output: PathBuf,
    /// Wall time of the frame: update, trace, shading, writing.
    pub seconds: f64,
    pub render_seconds: f64,
    pub kernel_seconds: Option<f64>,
    pub update_seconds: f64,
    pub resident_bytes: u64,
    pub peak_resident_bytes: u64,
    pub budget_bytes: u64,
    pub slices_resident: usize,
    pub slices_loaded: u64,
    pub slices_evicted: u64,
    pub io_bytes: u64,
    pub loaded_bytes: u64,
    pub io_seconds: f64,
    pub place_seconds: f64,
    pub load_cpu_seconds: f64,
    pub feedback_seconds: f64,
    pub blocks_moved: u64,
    pub converged: bool,
    pub hits: usize,
}

/// The fields of a single frame's [`FrameReport`] that the summary does not have, merged into
/// [`PathReport`] when there is no path.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SingleFrame {
    pub frame: usize,
    pub output: PathBuf,
    pub render_seconds: f64,
    pub kernel_seconds: Option<f64>,
    pub peak_resident_bytes: u64,
    pub slices_resident: usize,
    pub converged: bool,
    pub hits: usize,
}

impl From<FrameReport> for SingleFrame {
    fn from(f: FrameReport) -> Self {
        SingleFrame {
            frame: f.frame,
            output: f.output,
            render_seconds: f.render_seconds,
            kernel_seconds: f.kernel_seconds,
            peak_resident_bytes: f.peak_resident_bytes,
            slices_resident: f.slices_resident,
            converged: f.converged,
            hits: f.hits,
        }
    }
}

/// The `--json` object of a streamed `esvo render` (docs/CLI.md, streaming).
#[derive(Clone, Debug, serde::Serialize)]
pub struct PathReport {
    pub backend: &'static str,
    pub width: u32,
    pub height: u32,
    pub supersample: u32,
    pub frames: usize,
    pub seconds: f64,
    /// Peak resident bytes.
    pub resident_bytes: u64,
    pub budget_bytes: u64,
    pub arena_bytes: u64,
    pub slices: usize,
    pub slices_loaded: u64,
    pub slices_evicted: u64,
    pub io_bytes: u64,
    pub io_seconds: f64,
    pub io_mb_per_s: f64,
    pub place_seconds: f64,
    pub feedback_seconds: f64,
    pub loaded_bytes: u64,
    pub load_mb_per_s: f64,
    pub load_cpu_seconds: f64,
    pub load_mb_per_cpu_s: f64,
    pub update_seconds: f64,
    pub blocks_moved: u64,
    pub failed_slices: Vec<String>,
    pub merges: u64,
    pub splits: u64,
    pub unmerges: u64,
    pub trunk_bytes: u64,
    /// The Vulkan device's name.
    pub device: Option<String>,
    /// A single view: its frame's fields.
    #[serde(flatten)]
    pub frame: Option<SingleFrame>,
    /// A path: every frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub per_frame: Option<Vec<FrameReport>>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU back end traces the streamed octree only after it passed validation: a block
    /// an update changed and that is corrupt is refused with a message (it used to be traced
    /// unchecked: only the Vulkan tracer checked what it copied).
    #[test]
    fn the_cpu_streaming_render_validates_after_an_update() {
        let dir = tempfile::tempdir().unwrap();
        let tree = crate::shapes::generate(
            &crate::shapes::Sphere {
                center: glam::DVec3::splat(0.5),
                radius: 0.4,
            },
            crate::shapes::ShapeOptions {
                levels: 9,
                attributes: crate::octree::AttributeKind::Dxt,
                contours: true,
                stop_level: Some(9),
            },
        );
        let t = Transform::default();
        let bytes = crate::octree::file::encode_with_slice_bytes(&tree, t, 4 << 10).unwrap();
        let path = dir.path().join("sphere.esvo");
        std::fs::write(&path, bytes).unwrap();
        let mut r = StreamedRenderer::open(&path, PathOptions::new(64, 48)).unwrap();
        let cam = Camera {
            eye: [0.0, 0.3, 2.5],
            look_at: [0.0, 0.0, 0.0],
            up: [0.0, 1.0, 0.0],
            fov: 50.0,
        };
        r.frame(&cam, None).unwrap();
        assert!(r.streamer().resident_slices().len() > 1);
        // An update changes a block (here by hand: the first descriptor of an ordinary block
        // with an empty valid mask, its page dirty), then the frame is traced.
        let o = r.streamer.octree_mut_for_tests();
        let root = o.root.unwrap();
        let b = *o
            .blocks
            .iter()
            .find(|b| !(b.start..b.start + b.len).contains(&root))
            .unwrap();
        let first = b.start as usize + 2;
        o.words[first] &= !0xff00;
        let page = first / crate::octree::PAGE_DWORDS;
        r.streamer.mark_dirty_for_tests(page as u32);
        let e = r.sync().unwrap_err();
        assert!(e.contains("failed validation"), "{e}");
        // Refused: the next check is a whole one (and still refuses).
        assert!(r.sync().is_err());
    }
}
