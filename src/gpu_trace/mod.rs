//! The Vulkan compute ray caster (through `ash`): the traversal of [`crate::cpu_trace`] over the
//! same octree words, uploaded as they are.
//!
//! - The shader is `shaders/trace.wgsl`, compiled to SPIR-V by naga in build.rs (nothing to
//!   install), with every float operation marked `NoContraction`.
//! - Rays are generated on the host by the same [`RayGen`] as the CPU backends, so both ray
//!   casters trace bit-identical rays; the beam pass runs on the device as a first dispatch.
//! - The octree words are spread over up to [`WORD_BINDINGS`] storage-buffer bindings of at most
//!   the device's `maxStorageBufferRange` each (lavapipe: 128 MiB).
//! - Only octrees that pass [`validate`](crate::octree::validate::validate) are uploaded
//!   ([`VulkanTracer::new`] runs it); the shader bounds every read and its loop, robust buffer
//!   access is enabled where the device has it, and every wait has a timeout.
//!
//! docs/GPU.md says what makes the two ray casters agree and what may still differ.

mod context;
pub(crate) mod frame;
mod pass;

use std::time::Instant;

use ash::vk;

pub use context::DeviceInfo;
pub(crate) use context::{raygen_words, shader_words};
use context::{Buffer, Gpu, Instance};

use crate::interface::{Params, HIT_WORDS};
use crate::octree::Octree;
use crate::render::{Frame, RenderOptions, Shade};
use frame::{DeviceCopy, COUNTER_BYTES};
pub use frame::{DeviceCounts, Readback};
use pass::ComputePass;

/// A Vulkan failure, with what was being done.
#[derive(Debug, Clone, thiserror::Error)]
#[error("vulkan: {0}")]
pub struct GpuError(pub String);

/// Storage-buffer bindings for the octree words.
pub const WORD_BINDINGS: usize = 6;
/// Bindings of the frame: params, dirs, beam dirs, beam t, hits, colours, and after the word
/// bindings the counters.
const FRAME_BINDINGS: u32 = 7;
/// Longest wait for one submission.
const TIMEOUT_S: u64 = 120;

/// The `--json` object of `esvo devices` (docs/CLI.md).
#[derive(Clone, Debug, serde::Serialize)]
pub struct DevicesReport {
    /// The Vulkan devices (`--backend vulkan`).
    pub devices: Vec<DeviceInfo>,
    /// Why the Vulkan devices could not be listed (no loader); `None` when they could.
    pub vulkan_error: Option<String>,
    /// The wgpu adapters (`--backend wgpu`).
    pub adapters: Vec<crate::wgpu_trace::AdapterInfo>,
}

impl DevicesReport {
    /// Every Vulkan device and every wgpu adapter this machine has.
    pub fn find() -> DevicesReport {
        let (devices, vulkan_error) = match list_devices() {
            Ok(d) => (d, None),
            Err(e) => (Vec::new(), Some(e.to_string())),
        };
        DevicesReport {
            devices,
            vulkan_error,
            adapters: crate::wgpu_trace::list_adapters(),
        }
    }
}

/// Every Vulkan device the loader sees.
pub fn list_devices() -> Result<Vec<DeviceInfo>, GpuError> {
    let inst = Instance::new()?;
    Ok(inst.devices()?.into_iter().map(|(_, d)| d).collect())
}

// SAFETY: `Params` is `repr(C)` of `f32`/`u32` scalars and arrays, without padding (the
// fields are 4-byte values laid out back to back up to `srgb`, which starts at a 16-byte
// boundary; tests/shader_interface.rs checks the offsets against the shader's), so every bit
// pattern is valid and it has no uninitialised bytes.
unsafe impl bytemuck::Zeroable for Params {}
// SAFETY: as above.
unsafe impl bytemuck::Pod for Params {}

/// Per-resolution buffers.
struct FrameBuffers {
    width: u32,
    height: u32,
    dirs: Buffer,
    beam_dirs: Buffer,
    beam_t: Buffer,
    hits: Buffer,
    colors: Buffer,
    counters: Buffer,
    up: Buffer,
    down: Buffer,
}

/// One frame from the device.
pub struct GpuFrame {
    /// The hit buffer, as the CPU backends return it (`counters` has rays, iterations and
    /// beam rays; the per-step counts are not collected on the device). Read back with
    /// [`Readback::Image`], its `hits` is empty and its counters are the device's sums.
    pub frame: Frame,
    /// Shaded linear RGB of every pixel, computed on the device (every [`Shade`] mode);
    /// `None` where it stayed there ([`Readback::Counters`]).
    pub rgb: Option<Vec<[f32; 3]>>,
    /// The frame's sums made on the device (iterations, hits, capped rays, hit range).
    pub counts: DeviceCounts,
    /// Bytes copied from the device to the host for this frame (image, counters, and the hit
    /// records with [`Readback::Hits`]; timestamps not counted).
    pub readback_bytes: u64,
    /// Device time of the ray generation, beam and trace dispatches (timestamp queries);
    /// `None` where the queue has no timestamps.
    pub kernel_seconds: Option<f64>,
    /// Whether the device generated the primary rays (else the host uploaded them).
    pub device_rays: bool,
}

/// The ray generation pass: its pipeline, descriptor set and the f64 camera basis
/// ([`crate::render::RayGen::basis`]).
struct RayGenPass {
    pass: ComputePass<1>,
    basis: Buffer,
}

/// An octree uploaded to one Vulkan device, ready to render frames.
pub struct VulkanTracer {
    words: Vec<Buffer>,
    dummy: Buffer,
    params: Buffer,
    frame: Option<FrameBuffers>,
    /// The beam, trace, depth and count pipelines (in that order) and their descriptor set.
    pass: ComputePass<4>,
    queries: Option<vk::QueryPool>,
    /// The ray generation pass, where the device has f64 (else the host uploads the rays).
    raygen: Option<RayGenPass>,
    chunk_shift: u32,
    copy: DeviceCopy,
    // Drop order: the device before the instance.
    gpu: Gpu,
    _instance: Instance,
}

/// The whole of `b`, for a descriptor set.
fn whole(b: &Buffer) -> vk::DescriptorBufferInfo {
    vk::DescriptorBufferInfo::default()
        .buffer(b.buffer)
        .offset(0)
        .range(vk::WHOLE_SIZE)
}

impl VulkanTracer {
    /// Validate `octree`, pick a device (`device`: index or part of a name, see
    /// `esvo devices`; `None`: the best kind there is) and upload the words.
    pub fn new(octree: &Octree, device: Option<&str>) -> Result<VulkanTracer, GpuError> {
        Self::with_binding_limit(octree, device, None)
    }

    /// [`VulkanTracer::new`] with the rays generated on the host and uploaded each frame even
    /// where the device could generate them (what a device without f64 does): how tests reach
    /// that path.
    pub fn with_host_rays(octree: &Octree, device: Option<&str>) -> Result<VulkanTracer, GpuError> {
        Self::make(octree, device, None, true)
    }

    /// [`VulkanTracer::new`] with the words split into bindings of at most `max_binding_bytes`
    /// (rounded down to a power of two; at least 4 KiB) even where the device allows larger
    /// ones: how tests exercise the split of large octrees on small data.
    pub fn with_binding_limit(
        octree: &Octree,
        device: Option<&str>,
        max_binding_bytes: Option<u64>,
    ) -> Result<VulkanTracer, GpuError> {
        Self::make(octree, device, max_binding_bytes, false)
    }

    fn make(
        octree: &Octree,
        device: Option<&str>,
        max_binding_bytes: Option<u64>,
        host_rays: bool,
    ) -> Result<VulkanTracer, GpuError> {
        let copy = DeviceCopy::new(octree)?;
        let instance = Instance::new()?;
        let devices = instance.devices()?;
        let (pd, info) = context::choose(&devices, device)?;
        if info.max_storage_buffers_per_stage < WORD_BINDINGS as u32 + FRAME_BINDINGS - 1 {
            return Err(GpuError(format!(
                "{}: {} storage buffers per shader stage, esvo needs {}",
                info.name,
                info.max_storage_buffers_per_stage,
                WORD_BINDINGS as u32 + FRAME_BINDINGS - 1
            )));
        }
        let gpu = Gpu::new(&instance, *pd, info.clone())?;
        let chunk_shift = frame::word_chunks(
            octree.words.len(),
            gpu.info.max_storage_buffer_range,
            max_binding_bytes,
            &gpu.info.name,
        )
        .map_err(GpuError)?;
        let chunk = 1usize << chunk_shift;
        let mut t = VulkanTracer {
            words: Vec::new(),
            dummy: Buffer::null(),
            params: Buffer::null(),
            frame: None,
            pass: ComputePass::NULL,
            queries: None,
            raygen: None,
            chunk_shift,
            copy,
            gpu,
            _instance: instance,
        };
        t.create_pipelines()?;
        if t.gpu.float64 && !host_rays {
            t.create_raygen()?;
        }
        t.upload_words(&octree.words, chunk)?;
        Ok(t)
    }

    /// The device this tracer runs on.
    pub fn device(&self) -> &DeviceInfo {
        &self.gpu.info
    }

    /// Bring the device copy up to date with `octree` after a streaming update, copying only
    /// `dirty_pages` (8 KiB pages of the words, as
    /// [`Streamer::take_dirty_pages`](crate::stream::Streamer::take_dirty_pages) lists them).
    /// The octree must have as many words as the uploaded one and is validated first: the
    /// blocks whose pages changed in full, the others only where pointers lead into or out of
    /// them ([`Validator`](crate::octree::validate::Validator)); `dirty_pages` must list every
    /// page changed since the last update. After a refused update the next one checks and
    /// copies everything.
    pub fn update(&mut self, octree: &Octree, dirty_pages: &[u32]) -> Result<(), GpuError> {
        let total: usize = self.words.iter().map(|b| b.size as usize / 4).sum();
        let chunk = 1usize << self.chunk_shift;
        let fits =
            octree.words.len().div_ceil(chunk) == self.words.len() && octree.words.len() <= total;
        let split = self.copy.begin_update(octree, dirty_pages, fits, chunk)?;
        if split.is_empty() {
            self.copy.copied(true);
            return Ok(());
        }
        let bytes: usize = split.iter().map(|(a, b)| 4 * (b - a)).sum();
        let mut staging =
            self.gpu
                .buffer(bytes as u64, vk::BufferUsageFlags::TRANSFER_SRC, true)?;
        let mut regions: Vec<(vk::Buffer, vk::BufferCopy)> = Vec::new();
        let mut off = 0u64;
        for (a, b) in split {
            self.gpu
                .write(&staging, off, bytemuck::cast_slice(&octree.words[a..b]));
            let dst = self.words[a / chunk].buffer;
            regions.push((
                dst,
                vk::BufferCopy::default()
                    .src_offset(off)
                    .dst_offset(4 * (a % chunk) as u64)
                    .size(4 * (b - a) as u64),
            ));
            off += 4 * (b - a) as u64;
        }
        let src = staging.buffer;
        let r = self.gpu.submit(TIMEOUT_S, |dev, cb| {
            for (dst, region) in &regions {
                // SAFETY: the staging and word buffers are live; each region lies inside both
                // (runs were cut at binding boundaries and the word count was checked).
                unsafe { dev.cmd_copy_buffer(cb, src, *dst, std::slice::from_ref(region)) };
            }
        });
        self.gpu.free(&mut staging);
        self.copy.copied(r.is_ok());
        r
    }

    /// How many storage-buffer bindings the octree words occupy.
    pub fn word_bindings(&self) -> usize {
        self.words.len()
    }

    /// Whether the device generates the primary rays (`shaders/raygen.wgsl`; it needs f64),
    /// rather than the host uploading them.
    pub fn device_rays(&self) -> bool {
        self.raygen.is_some()
    }

    fn create_raygen(&mut self) -> Result<(), GpuError> {
        let mut pass = RayGenPass {
            pass: ComputePass::NULL,
            basis: Buffer::null(),
        };
        // `pass` is stored in self before any error is returned, so Drop destroys whatever was
        // created.
        let r = pass.pass.create(
            &self.gpu.device,
            4,
            &context::raygen_words(),
            [context::RAYGEN_ENTRY],
            " (raygen)",
        );
        let basis = self
            .gpu
            .buffer(11 * 8, vk::BufferUsageFlags::STORAGE_BUFFER, true);
        let r = match basis {
            Ok(b) => {
                pass.basis = b;
                r
            }
            Err(e) => r.and(Err(e)),
        };
        self.raygen = Some(pass);
        if r.is_err() {
            self.drop_raygen();
        }
        r
    }

    fn drop_raygen(&mut self) {
        if let Some(mut p) = self.raygen.take() {
            self.gpu.free(&mut p.basis);
            // SAFETY: no submission is pending (each was waited for).
            unsafe { p.pass.destroy(&self.gpu.device) };
        }
    }

    /// Whether robust buffer access is on.
    pub fn robust_buffer_access(&self) -> bool {
        self.gpu.robust
    }

    fn create_pipelines(&mut self) -> Result<(), GpuError> {
        self.pass.create(
            &self.gpu.device,
            FRAME_BINDINGS + WORD_BINDINGS as u32,
            &context::shader_words(),
            [
                context::BEAM_ENTRY,
                context::TRACE_ENTRY,
                context::DEPTH_ENTRY,
                context::COUNT_ENTRY,
            ],
            "",
        )?;
        if self.gpu.info.timestamp_period_ns.is_some() {
            let info = vk::QueryPoolCreateInfo::default()
                .query_type(vk::QueryType::TIMESTAMP)
                .query_count(2);
            // SAFETY: the create info lives until the call returns; the pool is stored in self
            // at once, so Drop destroys it.
            let q = unsafe { self.gpu.device.create_query_pool(&info, None) }
                .map_err(|r| GpuError(format!("vkCreateQueryPool: {r}")))?;
            self.queries = Some(q);
        }
        self.params = self.gpu.buffer(
            std::mem::size_of::<Params>() as u64,
            vk::BufferUsageFlags::UNIFORM_BUFFER,
            true,
        )?;
        Ok(())
    }

    fn upload_words(&mut self, words: &[u32], chunk: usize) -> Result<(), GpuError> {
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER | vk::BufferUsageFlags::TRANSFER_DST;
        self.dummy = self.gpu.buffer(16, usage, false)?;
        for part in words.chunks(chunk) {
            let bytes: &[u8] = bytemuck::cast_slice(part);
            let b = self.gpu.buffer(bytes.len() as u64, usage, false)?;
            self.words.push(b);
            let mut staging =
                self.gpu
                    .buffer(bytes.len() as u64, vk::BufferUsageFlags::TRANSFER_SRC, true)?;
            self.gpu.write(&staging, 0, bytes);
            let (src, dst, n) = (
                staging.buffer,
                self.words.last().unwrap().buffer,
                bytes.len(),
            );
            let r = self.gpu.submit(TIMEOUT_S, |dev, cb| {
                let region = [vk::BufferCopy::default().size(n as u64)];
                // SAFETY: both buffers are live and at least n bytes long.
                unsafe { dev.cmd_copy_buffer(cb, src, dst, &region) };
            });
            self.gpu.free(&mut staging);
            r?;
        }
        let dummy = self.dummy.buffer;
        self.gpu.submit(TIMEOUT_S, |dev, cb| {
            // SAFETY: the dummy buffer is live and 16 bytes long.
            unsafe { dev.cmd_fill_buffer(cb, dummy, 0, vk::WHOLE_SIZE, 0) };
        })
    }

    fn frame_buffers(&mut self, w: u32, h: u32, cw: u32, ch: u32) -> Result<(), GpuError> {
        if let Some(f) = &self.frame {
            if f.width == w && f.height == h {
                return Ok(());
            }
        }
        self.free_frame();
        let px = w as u64 * h as u64;
        let corners = cw as u64 * ch as u64;
        let hit_bytes = px * HIT_WORDS as u64 * 4;
        let color_bytes = px * frame::COLOR_BYTES;
        let max = self.gpu.info.max_storage_buffer_range;
        if hit_bytes > max || color_bytes > max {
            return Err(GpuError(format!(
                "{w}x{h}: the hit buffer ({} MiB) exceeds the largest storage-buffer binding of {} \
                 ({} MiB); render at a lower --res",
                hit_bytes >> 20,
                self.gpu.info.name,
                max >> 20
            )));
        }
        use vk::BufferUsageFlags as U;
        let g = &self.gpu;
        let f = FrameBuffers {
            width: w,
            height: h,
            dirs: g.buffer(px * 12, U::STORAGE_BUFFER | U::TRANSFER_DST, false)?,
            beam_dirs: g.buffer(corners * 12, U::STORAGE_BUFFER | U::TRANSFER_DST, false)?,
            beam_t: g.buffer(corners * 4, U::STORAGE_BUFFER, false)?,
            hits: g.buffer(hit_bytes, U::STORAGE_BUFFER | U::TRANSFER_SRC, false)?,
            colors: g.buffer(color_bytes, U::STORAGE_BUFFER | U::TRANSFER_SRC, false)?,
            counters: g.buffer(
                COUNTER_BYTES,
                U::STORAGE_BUFFER | U::TRANSFER_SRC | U::TRANSFER_DST,
                false,
            )?,
            // Host rays only where the device does not generate them.
            up: g.buffer(
                if self.raygen.is_some() {
                    16
                } else {
                    (px + corners) * 12
                },
                U::TRANSFER_SRC,
                true,
            )?,
            // The colours, the counters, then the hit records.
            down: g.buffer(
                color_bytes + COUNTER_BYTES + hit_bytes,
                U::TRANSFER_DST,
                true,
            )?,
        };
        let mut infos = vec![
            whole(&self.params),
            whole(&f.dirs),
            whole(&f.beam_dirs),
            whole(&f.beam_t),
            whole(&f.hits),
            whole(&f.colors),
        ];
        for i in 0..WORD_BINDINGS {
            infos.push(whole(self.words.get(i).unwrap_or(&self.dummy)));
        }
        infos.push(whole(&f.counters));
        // SAFETY: the set is not in use (every submission was waited for) and all buffers are
        // live; they stay live until the next update or Drop.
        unsafe { self.pass.write(&self.gpu.device, &infos) };
        if let Some(rg) = &self.raygen {
            let infos = [
                whole(&self.params),
                whole(&rg.basis),
                whole(&f.dirs),
                whole(&f.beam_dirs),
            ];
            // SAFETY: as above, for the ray generation pass's set.
            unsafe { rg.pass.write(&self.gpu.device, &infos) };
        }
        self.frame = Some(f);
        Ok(())
    }

    fn free_frame(&mut self) {
        if let Some(mut f) = self.frame.take() {
            for b in [
                &mut f.dirs,
                &mut f.beam_dirs,
                &mut f.beam_t,
                &mut f.hits,
                &mut f.colors,
                &mut f.counters,
                &mut f.up,
                &mut f.down,
            ] {
                self.gpu.free(b);
            }
        }
    }

    /// Render one frame: the same rays, beam pass and hit records as
    /// [`render`](crate::render::render), the pixels shaded on the device in mode `shade`,
    /// everything read back ([`Readback::Hits`]).
    pub fn render(&mut self, opts: &RenderOptions, shade: Shade) -> Result<GpuFrame, GpuError> {
        self.render_with(opts, shade, Readback::Hits)
    }

    /// [`VulkanTracer::render`], reading back what `readback` says: with [`Readback::Image`]
    /// only the shaded image and the frame's counters leave the device.
    pub fn render_with(
        &mut self,
        opts: &RenderOptions,
        shade: Shade,
        readback: Readback,
    ) -> Result<GpuFrame, GpuError> {
        let start = Instant::now();
        let (w, h) = (opts.width, opts.height);
        let host_rays = self.raygen.is_none();
        let setup = frame::frame_setup(opts, shade, &self.copy.facts, self.chunk_shift, host_rays);
        let (cw, ch) = (setup.cw, setup.ch);
        self.frame_buffers(w, h, cw, ch)?;
        let f = self.frame.as_ref().expect("frame buffers");
        self.gpu
            .write(&self.params, 0, bytemuck::bytes_of(&setup.params));
        let counters_start = setup.counters_start();
        let raygen = match &self.raygen {
            Some(rg) => {
                self.gpu
                    .write(&rg.basis, 0, bytemuck::cast_slice(&setup.basis));
                Some((rg.pass.pipelines[0], rg.pass.layout, rg.pass.set))
            }
            None => {
                self.gpu.write(&f.up, 0, bytemuck::cast_slice(&setup.dirs));
                None
            }
        };
        let pix_bytes = setup.pixel_dir_bytes();
        let corner_bytes = setup.corner_dir_bytes();
        let hit_bytes = setup.hit_bytes();
        let color_bytes = setup.color_bytes();
        let (set, layout, beam_p, trace_p, depth_p, count_p, queries) = (
            self.pass.set,
            self.pass.layout,
            self.pass.pipelines[0],
            self.pass.pipelines[1],
            self.pass.pipelines[2],
            self.pass.pipelines[3],
            self.queries,
        );
        let count_groups = setup.count_groups();
        let do_beam = setup.beam();
        let do_depth = setup.depth();
        let with_hits = readback == Readback::Hits;
        let with_image = readback.image();
        self.gpu.submit(TIMEOUT_S, |dev, cb| {
            // SAFETY: every buffer, pipeline, set and query pool named here is live until the
            // submission finished (submit waits); the copy regions lie inside the buffers,
            // sized for this resolution by frame_buffers.
            unsafe {
                if raygen.is_none() {
                    dev.cmd_copy_buffer(
                        cb,
                        f.up.buffer,
                        f.dirs.buffer,
                        &[vk::BufferCopy::default().size(pix_bytes)],
                    );
                    dev.cmd_copy_buffer(
                        cb,
                        f.up.buffer,
                        f.beam_dirs.buffer,
                        &[vk::BufferCopy::default()
                            .src_offset(pix_bytes)
                            .size(corner_bytes)],
                    );
                }
                dev.cmd_update_buffer(
                    cb,
                    f.counters.buffer,
                    0,
                    bytemuck::cast_slice(&counters_start),
                );
                let barrier = |dev: &ash::Device,
                               src: vk::PipelineStageFlags,
                               src_a: vk::AccessFlags,
                               dst: vk::PipelineStageFlags,
                               dst_a: vk::AccessFlags| {
                    let m = [vk::MemoryBarrier::default()
                        .src_access_mask(src_a)
                        .dst_access_mask(dst_a)];
                    dev.cmd_pipeline_barrier(cb, src, dst, Default::default(), &m, &[], &[]);
                };
                use vk::AccessFlags as A;
                use vk::PipelineStageFlags as S;
                barrier(
                    dev,
                    S::TRANSFER,
                    A::TRANSFER_WRITE,
                    S::COMPUTE_SHADER,
                    A::SHADER_READ,
                );
                // One 8 x 8 workgroup per tile of a w x h grid, its writes then visible to the
                // next dispatch.
                let dispatch_then_barrier = |pipeline: vk::Pipeline, w: u32, h: u32| {
                    dev.cmd_bind_pipeline(cb, vk::PipelineBindPoint::COMPUTE, pipeline);
                    dev.cmd_dispatch(cb, w.div_ceil(8), h.div_ceil(8), 1);
                    barrier(
                        dev,
                        S::COMPUTE_SHADER,
                        A::SHADER_WRITE,
                        S::COMPUTE_SHADER,
                        A::SHADER_READ,
                    );
                };
                if let Some(q) = queries {
                    dev.cmd_reset_query_pool(cb, q, 0, 2);
                    dev.cmd_write_timestamp(cb, S::ALL_COMMANDS, q, 0);
                }
                if let Some((pipeline, rg_layout, rg_set)) = raygen {
                    dev.cmd_bind_descriptor_sets(
                        cb,
                        vk::PipelineBindPoint::COMPUTE,
                        rg_layout,
                        0,
                        &[rg_set],
                        &[],
                    );
                    dispatch_then_barrier(pipeline, w.max(cw), h.max(ch));
                }
                dev.cmd_bind_descriptor_sets(
                    cb,
                    vk::PipelineBindPoint::COMPUTE,
                    layout,
                    0,
                    &[set],
                    &[],
                );
                if do_beam {
                    dispatch_then_barrier(beam_p, cw, ch);
                }
                dispatch_then_barrier(trace_p, w, h);
                // The counters from the hit records, then (needing the frame's hit range) the
                // depth grey.
                dev.cmd_bind_pipeline(cb, vk::PipelineBindPoint::COMPUTE, count_p);
                dev.cmd_dispatch(cb, count_groups, 1, 1);
                if do_depth {
                    barrier(
                        dev,
                        S::COMPUTE_SHADER,
                        A::SHADER_WRITE,
                        S::COMPUTE_SHADER,
                        A::SHADER_READ,
                    );
                    dev.cmd_bind_pipeline(cb, vk::PipelineBindPoint::COMPUTE, depth_p);
                    dev.cmd_dispatch(cb, w.div_ceil(8), h.div_ceil(8), 1);
                }
                if let Some(q) = queries {
                    dev.cmd_write_timestamp(cb, S::ALL_COMMANDS, q, 1);
                }
                barrier(
                    dev,
                    S::COMPUTE_SHADER,
                    A::SHADER_WRITE,
                    S::TRANSFER,
                    A::TRANSFER_READ,
                );
                if with_image {
                    dev.cmd_copy_buffer(
                        cb,
                        f.colors.buffer,
                        f.down.buffer,
                        &[vk::BufferCopy::default().size(color_bytes)],
                    );
                }
                dev.cmd_copy_buffer(
                    cb,
                    f.counters.buffer,
                    f.down.buffer,
                    &[vk::BufferCopy::default()
                        .dst_offset(color_bytes)
                        .size(COUNTER_BYTES)],
                );
                if with_hits {
                    dev.cmd_copy_buffer(
                        cb,
                        f.hits.buffer,
                        f.down.buffer,
                        &[vk::BufferCopy::default()
                            .dst_offset(color_bytes + COUNTER_BYTES)
                            .size(hit_bytes)],
                    );
                }
                barrier(dev, S::TRANSFER, A::TRANSFER_WRITE, S::HOST, A::HOST_READ);
            }
        })?;
        let kernel_seconds = match (queries, self.gpu.info.timestamp_period_ns) {
            (Some(q), Some(period)) => {
                let mut ts = [0u64; 2];
                // SAFETY: both queries were written by the finished submission.
                unsafe {
                    self.gpu.device.get_query_pool_results(
                        q,
                        0,
                        &mut ts,
                        vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                    )
                }
                .map_err(|e| GpuError(format!("vkGetQueryPoolResults: {e}")))?;
                Some(ts[1].wrapping_sub(ts[0]) as f64 * period as f64 * 1e-9)
            }
            _ => None,
        };
        let rgb = with_image.then(|| {
            let mut rgb = vec![[0f32; 3]; w as usize * h as usize];
            self.gpu
                .read(&f.down, 0, bytemuck::cast_slice_mut(&mut rgb));
            rgb
        });
        let mut c = [0u32; crate::interface::counters::WORDS as usize];
        self.gpu
            .read(&f.down, color_bytes, bytemuck::cast_slice_mut(&mut c));
        let counts = DeviceCounts::of(&c);
        let frame = if with_hits {
            let mut words = vec![0u32; w as usize * h as usize * HIT_WORDS];
            self.gpu.read(
                &f.down,
                color_bytes + COUNTER_BYTES,
                bytemuck::cast_slice_mut(&mut words),
            );
            frame::decode_hits(&words, &setup, setup.beam(), start.elapsed().as_secs_f64())
        } else {
            frame::counted_frame(&counts, &setup, setup.beam(), start.elapsed().as_secs_f64())
        };
        Ok(GpuFrame {
            frame,
            rgb,
            counts,
            readback_bytes: setup.readback_bytes(readback),
            kernel_seconds,
            device_rays: !host_rays,
        })
    }
}

impl Drop for VulkanTracer {
    fn drop(&mut self) {
        self.free_frame();
        self.drop_raygen();
        let mut bufs = std::mem::take(&mut self.words);
        bufs.push(std::mem::replace(&mut self.dummy, Buffer::null()));
        bufs.push(std::mem::replace(&mut self.params, Buffer::null()));
        for b in &mut bufs {
            self.gpu.free(b);
        }
        let dev = &self.gpu.device;
        // SAFETY: no submission is pending (each was waited for); destroying null handles is
        // allowed, so a tracer whose construction failed half-way drops cleanly.
        unsafe {
            let _ = dev.device_wait_idle();
            if let Some(q) = self.queries {
                dev.destroy_query_pool(q, None);
            }
            self.pass.destroy(dev);
        }
    }
}
