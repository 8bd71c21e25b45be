//! One interface to every ray caster: a [`Tracer`] made from [`TracerOptions`] (back end, beam,
//! blur, LOD, supersampling, shading) renders a frame of an octree, loaded whole or streamed
//! (`crate::stream::path`), on the CPU (scalar or SIMD packets), on a Vulkan device (ash) or on
//! any wgpu adapter, and [`Rendered`] writes it out and reports it ([`RenderReport`], the
//! `--json` of `esvo render`).
//!
//! ```
//! use esvo::octree::layout;
//! use esvo::shapes;
//! use esvo::render::{Camera, Tracer, TracerOptions};
//!
//! let tree = shapes::generate(&shapes::Sphere { center: glam::DVec3::splat(0.5), radius: 0.3 },
//!     shapes::ShapeOptions::new(5));
//! let octree = layout(&tree, Default::default()).unwrap();
//! let mut tracer = Tracer::new(&octree, TracerOptions::default()).unwrap();
//! let camera = Camera::framing(&octree.transform);
//! let frame = tracer.render(&octree, &camera, 64, 48).unwrap();
//! assert!(frame.hits() > 0);
//! ```

use std::borrow::Cow;
use std::path::Path;

use super::triangles::{self as tr, TriangleFrame, TriangleScene};
use super::{Backend, Camera, Frame, RayGen, RenderOptions, Shade};
use crate::gpu_trace::{DeviceInfo, GpuError, Readback, VulkanTracer};
use crate::mesh::Mesh;
use crate::octree::Octree;
use crate::wgpu_trace::{WgpuDevice, WgpuTracer};

/// Largest traced image side (output side × supersampling).
pub const MAX_SIDE: u32 = 16384;

/// Why a frame cannot be rendered: bad options (naming the flag) or a device failure.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{0}")]
pub struct TraceError(pub String);

impl From<GpuError> for TraceError {
    fn from(e: GpuError) -> Self {
        TraceError(e.to_string())
    }
}

/// How every frame of a [`Tracer`] is made.
#[derive(Clone, Debug)]
pub struct TracerOptions {
    pub backend: Backend,
    /// The device: an index or part of a name from [`crate::gpu_trace::list_devices`]
    /// (Vulkan) or [`crate::wgpu_trace::list_adapters`] (wgpu); `None`: a discrete GPU, then
    /// integrated, then a CPU device such as lavapipe.
    pub device: Option<String>,
    /// Start each ray from the beam pass (paper §5).
    pub beam: bool,
    /// The post-process blur by projected voxel size (paper §6), before the resolve.
    pub blur: bool,
    pub shade: Shade,
    /// Stop at voxels smaller than this many output pixels (0: trace to the leaves).
    pub lod: f32,
    /// N×N samples per output pixel (1..=8), averaged in linear light.
    pub supersample: u32,
    /// Intersect the voxels' contours.
    pub contours: bool,
    /// Bring every hit record back to the host ([`Rendered::frame`]`.hits`, what the aux EXR
    /// and comparisons with other ray casters need). `false`: a device back end reads back
    /// only the shaded image and the frame's counters (the frame's `hits` is then empty),
    /// unless `blur` needs the hits. The CPU back ends always have the hits.
    pub read_hits: bool,
    /// The wgpu device to trace on with [`Backend::Wgpu`] (one shared with a window, whose
    /// presenter then draws the image where the tracer left it); `None`: the tracer opens a
    /// device of its own on the adapter [`TracerOptions::device`] names.
    pub wgpu_device: Option<WgpuDevice>,
}

impl Default for TracerOptions {
    fn default() -> Self {
        TracerOptions {
            backend: Backend::Cpu,
            device: None,
            beam: true,
            blur: false,
            shade: Shade::Color,
            lod: 1.0,
            supersample: 1,
            contours: true,
            read_hits: true,
            wgpu_device: None,
        }
    }
}

impl TracerOptions {
    /// Check the options that do not depend on the image size (the supersampling is checked
    /// with it: [`TracerOptions::traced_size`]).
    pub fn check(&self) -> Result<(), TraceError> {
        if !(self.lod >= 0.0 && self.lod.is_finite()) {
            return Err(TraceError(format!(
                "--lod {}: expected a number of pixels >= 0",
                self.lod
            )));
        }
        Ok(())
    }

    /// The traced size of a `width`×`height` image: each side times the supersampling, at most
    /// [`MAX_SIDE`].
    pub fn traced_size(&self, width: u32, height: u32) -> Result<(u32, u32), TraceError> {
        let n = self.supersample;
        let (tw, th) = (width.saturating_mul(n), height.saturating_mul(n));
        if !(1..=8).contains(&n) || tw > MAX_SIDE || th > MAX_SIDE {
            return Err(TraceError(format!(
                "--supersample {n}: expected 1..=8 with {width}x{height} times it at most {MAX_SIDE} a side"
            )));
        }
        Ok((tw, th))
    }

    /// The LOD of a traced sample in traced pixels.
    pub fn sample_lod(&self) -> f32 {
        self.lod * self.supersample as f32
    }

    /// The options of one traced frame of `camera` at output size `width`×`height`.
    pub fn frame(
        &self,
        camera: &Camera,
        width: u32,
        height: u32,
    ) -> Result<RenderOptions, TraceError> {
        let (tw, th) = self.traced_size(width, height)?;
        Ok(RenderOptions {
            width: tw,
            height: th,
            camera: *camera,
            backend: self.backend,
            beam: self.beam,
            contours: self.contours,
            lod: self.sample_lod(),
        })
    }
}

/// What traces the rays.
enum Engine {
    /// [`super::render`] with the scalar or packet traversal.
    Cpu,
    Vulkan(Box<VulkanTracer>),
    Wgpu(Box<WgpuTracer>),
}

/// A ray caster ready to render frames of one octree (on a device: uploaded there).
pub struct Tracer {
    opts: TracerOptions,
    engine: Engine,
    /// Leave the image on the device (wgpu): [`Tracer::set_image_on_device`].
    image_on_device: bool,
}

impl Tracer {
    /// Check `opts` and prepare the back end (Vulkan: pick the device, validate and upload
    /// `octree`).
    pub fn new(octree: &Octree, opts: TracerOptions) -> Result<Tracer, TraceError> {
        opts.check()?;
        let engine = match opts.backend {
            Backend::Cpu | Backend::CpuScalar => Engine::Cpu,
            Backend::Vulkan => {
                Engine::Vulkan(Box::new(VulkanTracer::new(octree, opts.device.as_deref())?))
            }
            Backend::Wgpu => Engine::Wgpu(Box::new(match &opts.wgpu_device {
                Some(d) => WgpuTracer::on_device(octree, d, Default::default())?,
                None => WgpuTracer::new(octree, opts.device.as_deref())?,
            })),
        };
        Ok(Tracer {
            opts,
            engine,
            image_on_device: false,
        })
    }

    pub fn options(&self) -> &TracerOptions {
        &self.opts
    }

    /// The device that traces (`None` on the CPU).
    pub fn device(&self) -> Option<&DeviceInfo> {
        match &self.engine {
            Engine::Cpu => None,
            Engine::Vulkan(g) => Some(g.device()),
            Engine::Wgpu(g) => Some(g.device()),
        }
    }

    /// `octree` changed in `dirty_pages` (a streamed octree after an update): bring the
    /// device's copy up to date. Nothing to do on the CPU.
    pub fn update(&mut self, octree: &Octree, dirty_pages: &[u32]) -> Result<(), TraceError> {
        match &mut self.engine {
            Engine::Cpu => Ok(()),
            Engine::Vulkan(g) => Ok(g.update(octree, dirty_pages)?),
            Engine::Wgpu(g) => Ok(g.update(octree, dirty_pages)?),
        }
    }

    /// Change the per-frame options (beam, blur, shading, LOD, supersampling, contours) of this
    /// tracer; the back end and the device stay.
    pub fn set_options(&mut self, opts: TracerOptions) -> Result<(), TraceError> {
        if opts.backend != self.opts.backend || opts.device != self.opts.device {
            return Err(TraceError(format!(
                "a {} tracer cannot become a {} one: make a new tracer",
                self.opts.backend.name(),
                opts.backend.name()
            )));
        }
        opts.check()?;
        self.opts = opts;
        Ok(())
    }

    /// What a device frame reads back: the hits where [`TracerOptions::read_hits`] or the blur
    /// needs them, else the image and the counters.
    pub fn readback(&self) -> Readback {
        if self.opts.read_hits || self.opts.blur {
            Readback::Hits
        } else if self.image_on_device && matches!(self.engine, Engine::Wgpu(_)) {
            Readback::Counters
        } else {
            Readback::Image
        }
    }

    /// With `true`, the frames of a wgpu tracer leave their image on the device (only the
    /// counters come back; [`Rendered::rgb`] is empty) for [`Tracer::device_image`]'s reader,
    /// unless the hits are read back ([`TracerOptions::read_hits`], the blur). Other back ends
    /// ignore it.
    pub fn set_image_on_device(&mut self, on: bool) {
        self.image_on_device = on;
    }

    /// The last frame's image on the device (wgpu): the colour buffer (linear RGB, three f32
    /// a traced sample, row by row) and the traced size. `None` on other back ends and before
    /// the first frame.
    pub fn device_image(&self) -> Option<(&wgpu::Buffer, u32, u32)> {
        match &self.engine {
            Engine::Wgpu(g) => g.image(),
            _ => None,
        }
    }

    /// Trace one frame of `camera` at output size `width`×`height`, unshaded but for what the
    /// device shades ([`Traced::device_rgb`]). Runs on the current rayon pool.
    pub fn trace(
        &mut self,
        octree: &Octree,
        camera: &Camera,
        width: u32,
        height: u32,
    ) -> Result<Traced, TraceError> {
        let options = self.opts.frame(camera, width, height)?;
        let readback = self.readback();
        let gf = match &mut self.engine {
            Engine::Cpu => {
                let frame = super::render(octree, &options);
                return Ok(Traced {
                    hit_count: frame.hits.iter().filter(|h| h.is_some()).count(),
                    frame,
                    options,
                    kernel_seconds: None,
                    device_rgb: None,
                    device_rays: false,
                    readback_bytes: None,
                });
            }
            Engine::Vulkan(g) => g.render_with(&options, self.opts.shade, readback)?,
            Engine::Wgpu(g) => g.render_with(&options, self.opts.shade, readback)?,
        };
        Ok(Traced {
            frame: gf.frame,
            hit_count: gf.counts.hits as usize,
            options,
            kernel_seconds: gf.kernel_seconds,
            device_rgb: gf.rgb,
            device_rays: gf.device_rays,
            readback_bytes: Some(gf.readback_bytes),
        })
    }

    /// Trace one frame of `camera` at output size `width`×`height`, shade it (on the device
    /// for the modes it shades, on the host otherwise) and blur it when asked. Runs on the
    /// current rayon pool.
    pub fn render(
        &mut self,
        octree: &Octree,
        camera: &Camera,
        width: u32,
        height: u32,
    ) -> Result<Rendered, TraceError> {
        let t = self.trace(octree, camera, width, height)?;
        let rgb = match t.device_rgb {
            Some(rgb) => rgb,
            // The image stayed on the device.
            None if t.readback_bytes.is_some() => Vec::new(),
            None => super::shade(octree, &t.frame, &t.options, self.opts.shade),
        };
        let rgb = if self.opts.blur {
            super::blur(&t.frame, &rgb)
        } else {
            rgb
        };
        Ok(Rendered {
            frame: t.frame,
            hit_count: t.hit_count,
            options: t.options,
            rgb,
            kernel_seconds: t.kernel_seconds,
            supersample: self.opts.supersample,
            device_rays: t.device_rays,
            readback_bytes: t.readback_bytes,
        })
    }
}

/// A traced frame before shading ([`Tracer::trace`]).
pub struct Traced {
    /// One hit per traced sample (none where a device read back only the image:
    /// [`TracerOptions::read_hits`]).
    pub frame: Frame,
    /// Samples that hit a voxel.
    pub hit_count: usize,
    /// The options it was traced with (the traced size).
    pub options: RenderOptions,
    /// Device time of the beam and trace dispatches (Vulkan with timestamps).
    pub kernel_seconds: Option<f64>,
    /// Linear RGB per sample where the device shaded them (every [`Shade`] mode).
    pub device_rgb: Option<Vec<[f32; 3]>>,
    /// Whether the device generated the primary rays (else the host made them).
    pub device_rays: bool,
    /// Bytes the device copied back for this frame (`None` on the CPU).
    pub readback_bytes: Option<u64>,
}

impl Traced {
    /// Millions of rays per second: of the kernel time on a device with timestamps, else of
    /// the frame's wall time.
    pub fn mrays_per_s(&self) -> f64 {
        let secs = self.kernel_seconds.unwrap_or(self.frame.seconds);
        self.frame.counters.rays as f64 / secs / 1e6
    }
}

/// One rendered frame: the traced samples, their shaded (and blurred) linear RGB, and the
/// device's kernel time.
pub struct Rendered {
    /// One hit per traced sample (none where a device read back only the image:
    /// [`TracerOptions::read_hits`]).
    pub frame: Frame,
    /// Samples that hit a voxel.
    pub hit_count: usize,
    /// The options it was traced with (the traced size).
    pub options: RenderOptions,
    /// Linear RGB per traced sample (empty where the image stayed on the device:
    /// [`Tracer::set_image_on_device`]).
    pub rgb: Vec<[f32; 3]>,
    /// Device time of the ray generation, beam and trace dispatches (a device with
    /// timestamps).
    pub kernel_seconds: Option<f64>,
    pub supersample: u32,
    /// Whether the device generated the primary rays (else the host made them).
    pub device_rays: bool,
    /// Bytes the device copied back for this frame (`None` on the CPU).
    pub readback_bytes: Option<u64>,
}

impl Rendered {
    /// The output image: the samples averaged `supersample`² into a pixel.
    pub fn image(&self) -> Cow<'_, [[f32; 3]]> {
        super::downsample(
            &self.rgb,
            self.options.width,
            self.options.height,
            self.supersample,
        )
    }

    /// Output size in pixels.
    pub fn size(&self) -> (u32, u32) {
        (
            self.options.width / self.supersample,
            self.options.height / self.supersample,
        )
    }

    /// Pixels (samples) that hit a voxel.
    pub fn hits(&self) -> usize {
        self.hit_count
    }

    /// Write the output image as an sRGB PNG and, when asked, the aux EXR of the hit data (one
    /// pixel per traced sample; the frame must have its hits: [`TracerOptions::read_hits`]).
    /// Errors name the file.
    pub fn write(&self, octree: &Octree, png: &Path, aux: Option<&Path>) -> Result<(), String> {
        if let Some(aux) = aux.filter(|_| self.frame.hits.len() != self.rgb.len()) {
            return Err(format!(
                "{}: the frame was read back without its hits (read_hits: false)",
                aux.display()
            ));
        }
        write_resolved(
            png,
            &self.rgb,
            self.options.width,
            self.options.height,
            self.supersample,
        )?;
        if let Some(aux) = aux {
            let gen = RayGen::new(
                &self.options.camera,
                &octree.transform,
                self.options.width,
                self.options.height,
            );
            super::output::write_aux(aux, octree, &self.frame, &gen)
                .map_err(|e| format!("{}: {e}", aux.display()))?;
        }
        Ok(())
    }

    /// The `esvo render --json` object of this frame, traced on `threads` threads (CPU) or on
    /// `device`.
    pub fn report(&self, threads: usize, device: Option<&DeviceInfo>) -> RenderReport {
        let f = &self.frame;
        let c = f.counters;
        let rays = c.rays;
        let mean = |v: u64| v as f64 / rays.max(1) as f64;
        let wall_mrays = rays as f64 / f.seconds / 1e6;
        let (width, height) = self.size();
        let beam = Some(BeamFields {
            beam: self.options.beam,
            beam_rays: c.beam_rays,
            capped: f.capped,
        });
        match device {
            Some(d) => RenderReport {
                backend: self.options.backend.name().into(),
                device: Some(DeviceFields {
                    device: d.name.clone(),
                    device_kind: d.kind,
                    kernel_seconds: self.kernel_seconds,
                    wall_mrays_per_s: wall_mrays,
                    device_rays: self.device_rays,
                    readback_bytes: self.readback_bytes.unwrap_or(0),
                }),
                width,
                height,
                supersample: self.supersample,
                rays,
                seconds: f.seconds,
                mrays_per_s: self.kernel_seconds.map(|k| rays as f64 / k / 1e6),
                mrays_per_s_per_core: None,
                threads: None,
                hits: self.hits(),
                cpu_seconds: None,
                mrays_per_cpu_s: None,
                triangles: None,
                beam,
                steps: StepFields {
                    iterations: Some(mean(c.iterations)),
                    ..Default::default()
                },
            },
            None => RenderReport {
                backend: self.options.backend.name().into(),
                device: None,
                width,
                height,
                supersample: self.supersample,
                rays,
                seconds: f.seconds,
                mrays_per_s: Some(wall_mrays),
                mrays_per_s_per_core: Some(wall_mrays / threads as f64),
                threads: Some(threads),
                hits: self.hits(),
                cpu_seconds: f.cpu_seconds,
                mrays_per_cpu_s: f.cpu_seconds.map(|s| rays as f64 / s.max(1e-12) / 1e6),
                triangles: None,
                beam,
                steps: StepFields {
                    iterations: Some(mean(c.iterations)),
                    intersect: Some(mean(c.intersect)),
                    push: Some(mean(c.push)),
                    stores: Some(mean(c.stores)),
                    advance: Some(mean(c.advance)),
                    pop: Some(mean(c.pop)),
                    simd_efficiency: f.simd_efficiency,
                },
            },
        }
    }
}

/// The `--json` object of `esvo render` (docs/CLI.md): voxels on the CPU or a device, or the
/// triangle baseline. Fields a back end does not measure are `null`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RenderReport {
    /// `cpu`, `cpu-scalar`, `vulkan`, `wgpu` or `triangles`.
    pub backend: String,
    #[serde(flatten)]
    pub device: Option<DeviceFields>,
    /// Output size.
    pub width: u32,
    pub height: u32,
    pub supersample: u32,
    /// Samples traced.
    pub rays: u64,
    pub seconds: f64,
    /// Rays per second of `seconds` (CPU) or of `kernel_seconds` (a device).
    pub mrays_per_s: Option<f64>,
    pub mrays_per_s_per_core: Option<f64>,
    pub threads: Option<usize>,
    pub hits: usize,
    pub cpu_seconds: Option<f64>,
    pub mrays_per_cpu_s: Option<f64>,
    #[serde(flatten)]
    pub triangles: Option<TriangleFields>,
    #[serde(flatten)]
    pub beam: Option<BeamFields>,
    #[serde(flatten)]
    pub steps: StepFields,
}

/// [`RenderReport`]'s mean per-ray counters and SIMD efficiency (`null` where a back end does
/// not count them).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StepFields {
    pub iterations: Option<f64>,
    pub intersect: Option<f64>,
    pub push: Option<f64>,
    pub stores: Option<f64>,
    pub advance: Option<f64>,
    pub pop: Option<f64>,
    pub simd_efficiency: Option<f64>,
}

/// [`RenderReport`] fields of a device render.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DeviceFields {
    pub device: String,
    pub device_kind: &'static str,
    pub kernel_seconds: Option<f64>,
    pub wall_mrays_per_s: f64,
    /// Whether the device generated the primary rays (f64 on the device), else the host
    /// uploaded them.
    pub device_rays: bool,
    /// Bytes copied from the device to the host for the frame: the linear RGB image (12 per
    /// traced sample), the 24 bytes of counters, and the hit records (32 per sample) when
    /// they were read back (`--aux`, `--blur`).
    pub readback_bytes: u64,
}

/// [`RenderReport`] fields of the triangle baseline.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TriangleFields {
    pub triangles: usize,
    pub bvh_build_seconds: f64,
}

/// [`RenderReport`] fields of a voxel render.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BeamFields {
    pub beam: bool,
    pub beam_rays: u64,
    pub capped: u64,
}

/// The triangle baseline rendered like a voxel frame: the same camera, traced size, shading
/// and resolve ([`TracerOptions::supersample`], [`TracerOptions::shade`]; the rest does not
/// apply to triangles).
pub struct RenderedTriangles {
    pub frame: TriangleFrame,
    /// Linear RGB per traced sample.
    pub rgb: Vec<[f32; 3]>,
    pub supersample: u32,
}

/// Trace and shade `mesh`'s triangles (in `scene`) for `camera` at output size
/// `width`×`height`.
pub fn render_triangles(
    scene: &TriangleScene,
    mesh: &Mesh,
    camera: &Camera,
    width: u32,
    height: u32,
    opts: &TracerOptions,
) -> Result<RenderedTriangles, TraceError> {
    let (tw, th) = opts.traced_size(width, height)?;
    let frame = tr::render_triangles(scene, mesh, camera, &scene.transform, tw, th);
    let rgb = tr::shade_triangles(mesh, &frame, opts.shade);
    Ok(RenderedTriangles {
        frame,
        rgb,
        supersample: opts.supersample,
    })
}

impl RenderedTriangles {
    /// Output size in pixels.
    pub fn size(&self) -> (u32, u32) {
        (
            self.frame.width / self.supersample,
            self.frame.height / self.supersample,
        )
    }

    /// Write the output image as an sRGB PNG and, when asked, the triangle aux EXR.
    pub fn write(&self, mesh: &Mesh, png: &Path, aux: Option<&Path>) -> Result<(), String> {
        write_resolved(
            png,
            &self.rgb,
            self.frame.width,
            self.frame.height,
            self.supersample,
        )?;
        if let Some(aux) = aux {
            tr::write_triangle_aux(aux, mesh, &self.frame)
                .map_err(|e| format!("{}: {e}", aux.display()))?;
        }
        Ok(())
    }

    /// The `esvo render --json` object of a triangle render on `threads` threads.
    pub fn report(&self, scene: &TriangleScene, threads: usize) -> RenderReport {
        let f = &self.frame;
        let mrays = f.mrays_per_second();
        let (width, height) = self.size();
        RenderReport {
            backend: "triangles".into(),
            device: None,
            width,
            height,
            supersample: self.supersample,
            rays: f.rays,
            seconds: f.seconds,
            mrays_per_s: Some(mrays),
            mrays_per_s_per_core: Some(mrays / threads as f64),
            threads: Some(threads),
            hits: f.hits.iter().filter(|h| h.is_some()).count(),
            cpu_seconds: f.cpu_seconds,
            mrays_per_cpu_s: f.cpu_seconds.map(|c| f.rays as f64 / c.max(1e-12) / 1e6),
            triangles: Some(TriangleFields {
                triangles: scene.triangle_count(),
                bvh_build_seconds: scene.build_seconds,
            }),
            beam: None,
            steps: StepFields::default(),
        }
    }
}

/// Write the `width`×`height` linear RGB samples `rgb`, averaged `n`×`n` into a pixel, as an
/// sRGB PNG; errors name the file.
fn write_resolved(
    png: &Path,
    rgb: &[[f32; 3]],
    width: u32,
    height: u32,
    n: u32,
) -> Result<(), String> {
    let rgb = super::downsample(rgb, width, height, n);
    super::output::write_png(png, width / n, height / n, &super::to_srgb8(&rgb))
        .map_err(|e| format!("{}: {e}", png.display()))
}

/// Read an `.esvo` file whole, lay it out in memory and validate it; errors name the file.
pub fn load_octree(path: &Path) -> Result<Octree, String> {
    let at = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let f = crate::octree::file::read(path).map_err(|e| at(&e))?;
    let o = crate::octree::layout(&f.tree, f.header.transform).map_err(|e| at(&e))?;
    crate::octree::validate::validate(&o).map_err(|e| at(&e))?;
    Ok(o)
}
