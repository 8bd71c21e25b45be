//! The portable GPU ray caster (through `wgpu`): the traversal and shading of
//! `shaders/trace.wgsl`, the shader the Vulkan back end ([`crate::gpu_trace`]) runs, on
//! whatever adapter wgpu finds: Vulkan, Metal, DX12 or GL.
//!
//! - On a Vulkan adapter the shader is the SPIR-V build.rs made (every float operation marked
//!   `NoContraction`, as the ash back end runs it), handed to the driver as it is; elsewhere
//!   wgpu translates the WGSL (the same source) for the platform, with its bounds checks on.
//! - Rays, the uniform block and the hit records are the ash back end's
//!   ([`crate::gpu_trace::frame`]), so the two back ends trace bit-identical rays and return the
//!   same records.
//! - The octree words are spread over up to [`WORD_BINDINGS`] storage-buffer bindings of at most
//!   the adapter's `max_storage_buffer_binding_size` each (lavapipe: 128 MiB).
//! - Only octrees that pass [`validate`](crate::octree::validate::validate) are uploaded
//!   ([`WgpuTracer::new`] runs it; [`WgpuTracer::update`] checks what changed), and every wait
//!   has a timeout.

use std::borrow::Cow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use crate::gpu_trace::frame::{self, DeviceCopy, COUNTER_BYTES};
use crate::gpu_trace::{DeviceCounts, DeviceInfo, GpuError, GpuFrame, Readback, WORD_BINDINGS};
use crate::interface::{Params, HIT_WORDS};
use crate::octree::Octree;
use crate::render::{RenderOptions, Shade};

/// Bindings of the frame: params, dirs, beam dirs, beam t, hits, colours, and after the word
/// bindings the counters.
const FRAME_BINDINGS: u32 = 7;
/// Storage buffers the shader binds.
const STORAGE_BINDINGS: u32 = FRAME_BINDINGS - 1 + WORD_BINDINGS as u32;
/// Longest wait for one submission.
const TIMEOUT: Duration = Duration::from_secs(120);

fn err(what: &str, e: impl std::fmt::Display) -> GpuError {
    GpuError(format!("wgpu: {what}: {e}"))
}

/// One wgpu adapter as `esvo devices` lists it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterInfo {
    /// Position in wgpu's enumeration (what `--device N` takes with `--backend wgpu`).
    pub index: usize,
    pub name: String,
    /// The API wgpu drives it through: `vulkan`, `metal`, `dx12` or `gl`.
    pub api: &'static str,
    /// `discrete`, `integrated`, `virtual`, `cpu` or `other`.
    pub kind: &'static str,
    pub driver: String,
    pub driver_info: String,
    /// Largest storage-buffer binding in bytes.
    pub max_storage_buffer_binding_size: u64,
    pub max_storage_buffers_per_stage: u32,
    /// Largest buffer in bytes.
    pub max_buffer_size: u64,
    /// Whether compute passes can write timestamps (the kernel time of `esvo render --json`).
    pub timestamps: bool,
    /// Whether shaders may use f64: the adapter then generates the primary rays itself
    /// (`shaders/raygen.wgsl`); otherwise the host uploads them each frame.
    pub float64: bool,
    /// Whether esvo can trace on it (compute shaders and enough storage buffers).
    pub usable: bool,
    /// Preference: kind, then API (Vulkan, Metal, DX12, GL).
    #[serde(skip)]
    rank: (u32, u32),
}

fn kind_name(t: wgpu::DeviceType) -> (&'static str, u32) {
    match t {
        wgpu::DeviceType::DiscreteGpu => ("discrete", 0),
        wgpu::DeviceType::IntegratedGpu => ("integrated", 1),
        wgpu::DeviceType::VirtualGpu => ("virtual", 2),
        wgpu::DeviceType::Cpu => ("cpu", 3),
        _ => ("other", 4),
    }
}

fn api_name(b: wgpu::Backend) -> (&'static str, u32) {
    match b {
        wgpu::Backend::Vulkan => ("vulkan", 0),
        wgpu::Backend::Metal => ("metal", 1),
        wgpu::Backend::Dx12 => ("dx12", 2),
        wgpu::Backend::Gl => ("gl", 3),
        _ => ("other", 4),
    }
}

fn describe(index: usize, a: &wgpu::Adapter) -> AdapterInfo {
    let info = a.get_info();
    let limits = a.limits();
    let (kind, kr) = kind_name(info.device_type);
    let (api, ar) = api_name(info.backend);
    let compute = a
        .get_downlevel_capabilities()
        .flags
        .contains(wgpu::DownlevelFlags::COMPUTE_SHADERS);
    AdapterInfo {
        index,
        name: info.name,
        api,
        kind,
        driver: info.driver,
        driver_info: info.driver_info,
        max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
        max_storage_buffers_per_stage: limits.max_storage_buffers_per_shader_stage,
        max_buffer_size: limits.max_buffer_size,
        timestamps: a.features().contains(wgpu::Features::TIMESTAMP_QUERY),
        float64: a.features().contains(wgpu::Features::SHADER_F64),
        usable: compute && limits.max_storage_buffers_per_shader_stage >= STORAGE_BINDINGS,
        rank: (kr, ar),
    }
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

fn adapters(instance: &wgpu::Instance) -> Vec<(wgpu::Adapter, AdapterInfo)> {
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()))
        .into_iter()
        .enumerate()
        .map(|(i, a)| {
            let d = describe(i, &a);
            (a, d)
        })
        .collect()
}

/// Every adapter wgpu finds.
pub fn list_adapters() -> Vec<AdapterInfo> {
    adapters(&instance()).into_iter().map(|(_, d)| d).collect()
}

/// Which adapter to use: `None` picks the best (discrete, integrated, virtual, CPU; then Vulkan,
/// Metal, DX12, GL); a number is the enumeration index, anything else a case-insensitive part of
/// the name. Only usable adapters are chosen.
fn choose(
    list: Vec<(wgpu::Adapter, AdapterInfo)>,
    want: Option<&str>,
) -> Result<(wgpu::Adapter, AdapterInfo), GpuError> {
    let names = list
        .iter()
        .map(|(_, d)| {
            format!(
                "{}: {} ({}, {}{})",
                d.index,
                d.name,
                d.api,
                d.kind,
                if d.usable { "" } else { ", not usable" }
            )
        })
        .collect::<Vec<_>>()
        .join(", ");
    let mut usable: Vec<_> = list.into_iter().filter(|(_, d)| d.usable).collect();
    let pos = match want {
        None => usable
            .iter()
            .enumerate()
            .min_by_key(|(_, (_, d))| (d.rank, d.index))
            .map(|(i, _)| i),
        Some(w) => match w.parse::<usize>() {
            Ok(n) => usable.iter().position(|(_, d)| d.index == n),
            Err(_) => {
                let w = w.to_lowercase();
                usable
                    .iter()
                    .position(|(_, d)| d.name.to_lowercase().contains(&w))
            }
        },
    };
    let names = if names.is_empty() {
        "none".to_string()
    } else {
        names
    };
    match pos {
        Some(i) => Ok(usable.swap_remove(i)),
        None => Err(GpuError(match want {
            None => format!(
                "wgpu: no adapter with compute shaders and {STORAGE_BINDINGS} storage buffers per \
                 stage (adapters: {names}; on Linux, mesa-vulkan-drivers gives the CPU device \
                 lavapipe)"
            ),
            Some(w) => format!("--device {w}: no such usable wgpu adapter (there are: {names})"),
        })),
    }
}

/// wgpu devices esvo opened in this process (tracers' and windows').
static DEVICES_OPENED: AtomicU64 = AtomicU64::new(0);

/// How many wgpu devices esvo opened in this process so far, for tracers and windows alike
/// (the viewer reports it: one when the tracer shares the window's device).
pub fn devices_opened() -> u64 {
    DEVICES_OPENED.load(Ordering::Relaxed)
}

/// Open a device on `adapter` (counted by [`devices_opened`]); errors name the adapter.
pub(crate) fn request_device(
    adapter: &wgpu::Adapter,
    name: &str,
    label: &str,
    features: wgpu::Features,
    limits: wgpu::Limits,
) -> Result<(wgpu::Device, wgpu::Queue), GpuError> {
    let r = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some(label),
        required_features: features,
        required_limits: limits,
        experimental_features: wgpu::ExperimentalFeatures::disabled(),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .map_err(|e| err(&format!("opening {name}"), e))?;
    DEVICES_OPENED.fetch_add(1, Ordering::Relaxed);
    Ok(r)
}

/// A wgpu device opened for tracing: its adapter, the adapter's description, the device and
/// its queue (handles: clones share the one device). [`WgpuTracer::on_device`] traces on it,
/// and anything else may use it too (the viewer draws the tracer's image on its window with
/// it, without the image leaving the device).
#[derive(Clone, Debug)]
pub struct WgpuDevice {
    pub adapter: wgpu::Adapter,
    pub info: AdapterInfo,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
}

impl WgpuDevice {
    /// Open a device on `adapter` (described by `info`, one of [`list_adapters`]'s or
    /// [`choose_adapter`]'s) with the adapter's limits and what tracing uses of its features:
    /// timestamps, the build's SPIR-V as it is on Vulkan (unless `options` asks for wgpu's
    /// translation) and f64 for the device's ray generation (unless `options` asks for the
    /// host's rays).
    pub fn open(
        adapter: wgpu::Adapter,
        info: AdapterInfo,
        options: &WgpuOptions,
    ) -> Result<WgpuDevice, GpuError> {
        if !info.usable {
            return Err(GpuError(format!(
                "wgpu: {} has no compute shaders or fewer than {STORAGE_BINDINGS} storage \
                 buffers per stage",
                info.name
            )));
        }
        let mut features = wgpu::Features::empty();
        if info.timestamps {
            features |= wgpu::Features::TIMESTAMP_QUERY;
        }
        if info.api == "vulkan"
            && !options.translated_shader
            && adapter
                .features()
                .contains(wgpu::Features::PASSTHROUGH_SHADERS)
        {
            features |= wgpu::Features::PASSTHROUGH_SHADERS;
        }
        if info.float64 && !options.host_rays {
            features |= wgpu::Features::SHADER_F64;
        }
        let (device, queue) =
            request_device(&adapter, &info.name, "esvo", features, adapter.limits())?;
        Ok(WgpuDevice {
            adapter,
            info,
            device,
            queue,
        })
    }
}

/// The adapter of `instance` to trace on, as [`WgpuTracer::new`] chooses it (`device`: an
/// index or part of a name; `None`: the best kind), among the adapters `accept` allows (a
/// window: those that present to its surface).
pub fn choose_adapter(
    instance: &wgpu::Instance,
    device: Option<&str>,
    accept: impl Fn(&wgpu::Adapter) -> bool,
) -> Result<(wgpu::Adapter, AdapterInfo), GpuError> {
    let list = adapters(instance)
        .into_iter()
        .filter(|(a, _)| accept(a))
        .collect();
    choose(list, device)
}

/// How a [`WgpuTracer`] is made beyond the adapter: what tests use to reach the code paths of
/// other adapters on the one they have.
#[derive(Clone, Copy, Debug, Default)]
pub struct WgpuOptions {
    /// Split the words into bindings of at most this many bytes (rounded down to a power of two;
    /// at least 4 KiB) even where the adapter allows larger ones.
    pub max_binding_bytes: Option<u64>,
    /// Run the WGSL through wgpu's translation even on Vulkan (as on Metal, DX12 and GL).
    pub translated_shader: bool,
    /// Generate the rays on the host and upload them each frame even where the adapter could
    /// generate them (what an adapter without f64 does).
    pub host_rays: bool,
}

/// The ray generation pass and its f64 camera basis ([`crate::render::RayGen::basis`]).
struct RayGenPass {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
    basis: wgpu::Buffer,
}

/// Per-resolution buffers and their bind group.
struct FrameBuffers {
    width: u32,
    height: u32,
    dirs: wgpu::Buffer,
    beam_dirs: wgpu::Buffer,
    hits: wgpu::Buffer,
    colors: wgpu::Buffer,
    counters: wgpu::Buffer,
    down: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    raygen_group: Option<wgpu::BindGroup>,
    // Kept alive for the bind group.
    _beam_t: wgpu::Buffer,
}

/// Timestamp queries of the compute pass.
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
    period_ns: f32,
}

/// An octree uploaded to one wgpu adapter, ready to render frames.
pub struct WgpuTracer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: AdapterInfo,
    device_info: DeviceInfo,
    words: Vec<wgpu::Buffer>,
    dummy: wgpu::Buffer,
    params: wgpu::Buffer,
    layout: wgpu::BindGroupLayout,
    beam_pipeline: wgpu::ComputePipeline,
    trace_pipeline: wgpu::ComputePipeline,
    depth_pipeline: wgpu::ComputePipeline,
    count_pipeline: wgpu::ComputePipeline,
    frame: Option<FrameBuffers>,
    timestamps: Option<Timestamps>,
    raygen: Option<RayGenPass>,
    passthrough: bool,
    max_binding: u64,
    chunk_shift: u32,
    n_words: usize,
    copy: DeviceCopy,
}

/// A bind group layout of `bindings` buffers for the compute stage (binding 0 the uniform
/// block, the others storage buffers, read only where `read_only` says so) and the pipeline
/// layout of it alone, both labelled `label`.
fn layouts(
    device: &wgpu::Device,
    label: &str,
    bindings: u32,
    read_only: impl Fn(u32) -> bool,
) -> (wgpu::BindGroupLayout, wgpu::PipelineLayout) {
    let entries: Vec<_> = (0..bindings)
        .map(|b| wgpu::BindGroupLayoutEntry {
            binding: b,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: if b == 0 {
                    wgpu::BufferBindingType::Uniform
                } else {
                    wgpu::BufferBindingType::Storage {
                        read_only: read_only(b),
                    }
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect();
    let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
        label: Some(label),
        entries: &entries,
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(&layout)],
        immediate_size: 0,
    });
    (layout, pipeline_layout)
}

/// The shader module `name`: the SPIR-V `spirv` handed to the driver as it is (entry points
/// `entries`, workgroups of 8 x 8) where given, else the WGSL `wgsl` for wgpu to translate.
///
/// # Safety
/// `spirv` is valid SPIR-V whose bindings match the layout its pipelines get, binding for
/// binding, and whose every memory access is bounded.
unsafe fn shader_module(
    device: &wgpu::Device,
    spirv: Option<Vec<u32>>,
    name: &str,
    wgsl: &'static str,
    entries: &[&'static str],
) -> wgpu::ShaderModule {
    match spirv {
        Some(spirv) => {
            let entries: Vec<_> = entries
                .iter()
                .map(|&name| wgpu::PassthroughShaderEntryPoint {
                    name: Cow::Borrowed(name),
                    workgroup_size: (8, 8, 1),
                })
                .collect();
            let label = format!("{name}.spv");
            // SAFETY: the caller's promise.
            unsafe {
                device.create_shader_module_passthrough(wgpu::ShaderModuleDescriptorPassthrough {
                    label: Some(&label),
                    entry_points: Cow::Owned(entries),
                    spirv: Some(Cow::Owned(spirv)),
                    ..Default::default()
                })
            }
        }
        None => device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(&format!("{name}.wgsl")),
            source: wgpu::ShaderSource::Wgsl(Cow::Borrowed(wgsl)),
        }),
    }
}

/// A bind group of `layout` with binding `b` the whole of `buffers[b]`.
fn bind_group(
    device: &wgpu::Device,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    buffers: &[&wgpu::Buffer],
) -> wgpu::BindGroup {
    let entries: Vec<_> = buffers
        .iter()
        .enumerate()
        .map(|(b, buf)| wgpu::BindGroupEntry {
            binding: b as u32,
            resource: buf.as_entire_binding(),
        })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

/// The compute pipeline of `module`'s entry point `entry`.
fn pipeline(
    device: &wgpu::Device,
    layout: &wgpu::PipelineLayout,
    module: &wgpu::ShaderModule,
    entry: &str,
) -> wgpu::ComputePipeline {
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: Some(layout),
        module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    })
}

/// Wait for the device's work with [`TIMEOUT`].
fn wait(device: &wgpu::Device) -> Result<(), GpuError> {
    device
        .poll(wgpu::PollType::Wait {
            submission_index: None,
            timeout: Some(TIMEOUT),
        })
        .map(|_| ())
        .map_err(|e| err("waiting for the device", e))
}

/// Run `f` inside validation and out-of-memory error scopes; their errors become `what` errors.
fn scoped<T>(
    device: &wgpu::Device,
    what: &str,
    f: impl FnOnce() -> Result<T, GpuError>,
) -> Result<T, GpuError> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let r = f();
    let v = pollster::block_on(validation.pop());
    let o = pollster::block_on(oom.pop());
    if let Some(e) = v.or(o) {
        return Err(err(what, e));
    }
    r
}

/// Read `len` bytes of the mappable buffer `b` from its start (after the work that wrote it
/// was submitted).
fn read_back(
    device: &wgpu::Device,
    b: &wgpu::Buffer,
    len: u64,
    out: &mut [u8],
) -> Result<(), GpuError> {
    if len == 0 {
        return Ok(());
    }
    let slice = b.slice(0..len);
    let (tx, rx) = mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    wait(device)?;
    rx.recv_timeout(TIMEOUT)
        .map_err(|e| err("mapping the read-back buffer", e))?
        .map_err(|e| err("mapping the read-back buffer", e))?;
    {
        let view = slice
            .get_mapped_range()
            .map_err(|e| err("mapping the read-back buffer", e))?;
        out.copy_from_slice(&view[..out.len()]);
    }
    b.unmap();
    Ok(())
}

impl WgpuTracer {
    /// Validate `octree`, pick an adapter (`device`: index or part of a name, see
    /// `esvo devices`; `None`: the best there is) and upload the words.
    pub fn new(octree: &Octree, device: Option<&str>) -> Result<WgpuTracer, GpuError> {
        Self::with_options(octree, device, WgpuOptions::default())
    }

    /// [`WgpuTracer::new`] with [`WgpuOptions`].
    pub fn with_options(
        octree: &Octree,
        device: Option<&str>,
        options: WgpuOptions,
    ) -> Result<WgpuTracer, GpuError> {
        // Validation first: a broken octree never meets an adapter.
        DeviceCopy::new(octree)?;
        let instance = instance();
        let (adapter, info) = choose(adapters(&instance), device)?;
        let dev = WgpuDevice::open(adapter, info, &options)?;
        Self::on_device(octree, &dev, options)
    }

    /// Validate `octree` and upload it to `dev`, a device opened by [`WgpuDevice::open`]
    /// (shared with whatever else uses it, such as the viewer's window).
    pub fn on_device(
        octree: &Octree,
        dev: &WgpuDevice,
        options: WgpuOptions,
    ) -> Result<WgpuTracer, GpuError> {
        let copy = DeviceCopy::new(octree)?;
        let info = dev.info.clone();
        let (device, queue) = (dev.device.clone(), dev.queue.clone());
        let limits = device.limits();
        let features = device.features();
        let passthrough = info.api == "vulkan"
            && !options.translated_shader
            && features.contains(wgpu::Features::PASSTHROUGH_SHADERS);
        let device_rays = features.contains(wgpu::Features::SHADER_F64) && !options.host_rays;
        let timestamps = features.contains(wgpu::Features::TIMESTAMP_QUERY);
        let max_binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let chunk_shift = frame::word_chunks(
            octree.words.len(),
            max_binding,
            options.max_binding_bytes,
            &info.name,
        )
        .map_err(|e| GpuError(format!("wgpu: {e}")))?;
        let chunk = 1usize << chunk_shift;
        let device_info = DeviceInfo {
            index: info.index,
            name: info.name.clone(),
            kind: info.kind,
            api_version: format!("{} ({})", info.api, info.driver_info),
            driver_version: 0,
            max_storage_buffer_range: max_binding,
            max_storage_buffers_per_stage: info.max_storage_buffers_per_stage,
            max_compute_workgroup_count: [limits.max_compute_workgroups_per_dimension; 3],
            max_compute_invocations: limits.max_compute_invocations_per_workgroup,
            device_local_bytes: 0,
            timestamp_period_ns: timestamps.then(|| queue.get_timestamp_period()),
            compute: true,
            rank: info.rank.0,
        };
        let (layout, beam_pipeline, trace_pipeline, depth_pipeline, count_pipeline) =
            scoped(&device, "creating the pipelines", || {
                Ok(Self::pipelines(&device, passthrough))
            })?;
        let raygen = if device_rays {
            Some(scoped(&device, "creating the ray generation pass", || {
                Ok(Self::raygen_pass(&device, passthrough))
            })?)
        } else {
            None
        };
        let (words, dummy, params, timestamps) = scoped(&device, "uploading the octree", || {
            use wgpu::BufferUsages as U;
            let mut words = Vec::new();
            for part in octree.words.chunks(chunk) {
                let b = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("octree words"),
                    size: (part.len() as u64 * 4).max(16),
                    usage: U::STORAGE | U::COPY_DST,
                    mapped_at_creation: false,
                });
                queue.write_buffer(&b, 0, bytemuck::cast_slice(part));
                words.push(b);
            }
            let dummy = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("no words"),
                size: 16,
                usage: U::STORAGE,
                mapped_at_creation: false,
            });
            let params = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: std::mem::size_of::<Params>() as u64,
                usage: U::UNIFORM | U::COPY_DST,
                mapped_at_creation: false,
            });
            let timestamps = timestamps.then(|| Timestamps {
                set: device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("kernel time"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2,
                }),
                resolve: device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps"),
                    size: 16,
                    usage: U::QUERY_RESOLVE | U::COPY_SRC,
                    mapped_at_creation: false,
                }),
                read: device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps read back"),
                    size: 16,
                    usage: U::MAP_READ | U::COPY_DST,
                    mapped_at_creation: false,
                }),
                period_ns: queue.get_timestamp_period(),
            });
            queue.submit([]);
            Ok((words, dummy, params, timestamps))
        })?;
        wait(&device)?;
        Ok(WgpuTracer {
            device,
            queue,
            info,
            device_info,
            words,
            dummy,
            params,
            layout,
            beam_pipeline,
            trace_pipeline,
            depth_pipeline,
            count_pipeline,
            frame: None,
            timestamps,
            raygen,
            passthrough,
            max_binding,
            chunk_shift,
            n_words: octree.words.len(),
            copy,
        })
    }

    fn pipelines(
        device: &wgpu::Device,
        passthrough: bool,
    ) -> (
        wgpu::BindGroupLayout,
        wgpu::ComputePipeline,
        wgpu::ComputePipeline,
        wgpu::ComputePipeline,
        wgpu::ComputePipeline,
    ) {
        // dirs, beam dirs and the words are read only; beam t, hits, colours and the counters
        // (binding 12, after the words) are written.
        let (layout, pipeline_layout) = layouts(
            device,
            "esvo trace",
            FRAME_BINDINGS + WORD_BINDINGS as u32,
            |b| !(3..=5).contains(&b) && b != 12,
        );
        // SAFETY: the SPIR-V is what naga produced from shaders/trace.wgsl and validated at
        // build time (build.rs), with NoContraction decorations added; it is the module the ash
        // back end runs. Its bindings are set 0, bindings 0..13, matching `layout` above binding
        // for binding (uniform params, then storage buffers of the declared access), and every
        // storage read in it is bounded by `arrayLength` or clamped by naga's `Restrict`
        // bounds-check policy.
        let module = unsafe {
            shader_module(
                device,
                passthrough.then(crate::gpu_trace::shader_words),
                "trace",
                WGSL,
                &["beam", "trace", "depth", "count"],
            )
        };
        let beam = pipeline(device, &pipeline_layout, &module, "beam");
        let trace = pipeline(device, &pipeline_layout, &module, "trace");
        let depth = pipeline(device, &pipeline_layout, &module, "depth");
        let count = pipeline(device, &pipeline_layout, &module, "count");
        (layout, beam, trace, depth, count)
    }

    fn raygen_pass(device: &wgpu::Device, passthrough: bool) -> RayGenPass {
        // The basis is read only.
        let (layout, pipeline_layout) = layouts(device, "esvo raygen", 4, |b| b == 1);
        // SAFETY: the SPIR-V is what naga produced from shaders/raygen.wgsl and validated at
        // build time (with f64, which the device was opened with), NoContraction added; its
        // bindings are set 0, bindings 0..4, matching `layout` (uniform params, the read-only
        // basis, the two direction buffers it writes), and every index it writes is checked
        // against the frame's size and clamped by naga's `Restrict` policy.
        let module = unsafe {
            shader_module(
                device,
                passthrough.then(crate::gpu_trace::raygen_words),
                "raygen",
                RAYGEN_WGSL,
                &["raygen"],
            )
        };
        let pipeline = pipeline(device, &pipeline_layout, &module, "raygen");
        let basis = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("camera basis"),
            size: 11 * 8,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        RayGenPass {
            layout,
            pipeline,
            basis,
        }
    }

    /// Whether the adapter generates the primary rays (`shaders/raygen.wgsl`; it needs f64),
    /// rather than the host uploading them.
    pub fn device_rays(&self) -> bool {
        self.raygen.is_some()
    }

    /// The adapter this tracer runs on.
    pub fn adapter(&self) -> &AdapterInfo {
        &self.info
    }

    /// The adapter as [`DeviceInfo`] (what the reports name).
    pub fn device(&self) -> &DeviceInfo {
        &self.device_info
    }

    /// The last frame's image: the colour buffer (linear RGB, three f32 a pixel, row by row)
    /// and the frame's size; `None` before the first frame.
    pub fn image(&self) -> Option<(&wgpu::Buffer, u32, u32)> {
        self.frame.as_ref().map(|f| (&f.colors, f.width, f.height))
    }

    /// Whether the shader is the build's SPIR-V handed to a Vulkan driver as it is (`false`:
    /// wgpu translated the WGSL).
    pub fn passthrough(&self) -> bool {
        self.passthrough
    }

    /// How many storage-buffer bindings the octree words occupy.
    pub fn word_bindings(&self) -> usize {
        self.words.len()
    }

    /// Bring the device copy up to date with `octree` after a streaming update, copying only
    /// `dirty_pages` (as [`crate::gpu_trace::VulkanTracer::update`], whose checks it makes).
    pub fn update(&mut self, octree: &Octree, dirty_pages: &[u32]) -> Result<(), GpuError> {
        let chunk = 1usize << self.chunk_shift;
        let fits = octree.words.len() == self.n_words;
        let runs = self.copy.begin_update(octree, dirty_pages, fits, chunk)?;
        let (device, queue, words) = (&self.device, &self.queue, &self.words);
        scoped(device, "updating the octree", || {
            for (a, b) in runs {
                queue.write_buffer(
                    &words[a / chunk],
                    4 * (a % chunk) as u64,
                    bytemuck::cast_slice(&octree.words[a..b]),
                );
            }
            queue.submit([]);
            Ok(())
        })?;
        wait(&self.device)?;
        self.copy.copied(true);
        Ok(())
    }

    fn frame_buffers(&mut self, w: u32, h: u32, cw: u32, ch: u32) -> Result<(), GpuError> {
        if let Some(f) = &self.frame {
            if f.width == w && f.height == h {
                return Ok(());
            }
        }
        self.frame = None;
        let px = w as u64 * h as u64;
        let corners = cw as u64 * ch as u64;
        let hit_bytes = px * HIT_WORDS as u64 * 4;
        let color_bytes = px * frame::COLOR_BYTES;
        let max = self.max_binding;
        if hit_bytes > max || color_bytes > max {
            return Err(GpuError(format!(
                "{w}x{h}: the hit buffer ({} MiB) exceeds the largest storage-buffer binding of {} \
                 ({} MiB); render at a lower --res",
                hit_bytes >> 20,
                self.info.name,
                max >> 20
            )));
        }
        let device = &self.device;
        let f = scoped(device, "allocating the frame buffers", || {
            use wgpu::BufferUsages as U;
            let buffer = |label: &str, size: u64, usage: U| {
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some(label),
                    size: size.max(16),
                    usage,
                    mapped_at_creation: false,
                })
            };
            let dirs = buffer("dirs", px * 12, U::STORAGE | U::COPY_DST);
            let beam_dirs = buffer("beam dirs", corners * 12, U::STORAGE | U::COPY_DST);
            let beam_t = buffer("beam t", corners * 4, U::STORAGE);
            let hits = buffer("hits", hit_bytes, U::STORAGE | U::COPY_SRC);
            let colors = buffer("colours", color_bytes, U::STORAGE | U::COPY_SRC);
            let counters = buffer(
                "counters",
                COUNTER_BYTES,
                U::STORAGE | U::COPY_SRC | U::COPY_DST,
            );
            // The counters, the colours, then the hit records.
            let down = buffer(
                "read back",
                color_bytes + COUNTER_BYTES + hit_bytes,
                U::MAP_READ | U::COPY_DST,
            );
            let mut buffers = vec![&self.params, &dirs, &beam_dirs, &beam_t, &hits, &colors];
            for i in 0..WORD_BINDINGS {
                buffers.push(self.words.get(i).unwrap_or(&self.dummy));
            }
            buffers.push(&counters);
            let frame_group = bind_group(device, "esvo frame", &self.layout, &buffers);
            let raygen_group = self.raygen.as_ref().map(|rg| {
                let buffers = [&self.params, &rg.basis, &dirs, &beam_dirs];
                bind_group(device, "esvo raygen", &rg.layout, &buffers)
            });
            Ok(FrameBuffers {
                width: w,
                height: h,
                dirs,
                beam_dirs,
                hits,
                colors,
                counters,
                down,
                bind_group: frame_group,
                raygen_group,
                _beam_t: beam_t,
            })
        })?;
        self.frame = Some(f);
        Ok(())
    }

    /// Render one frame: the same rays, beam pass and hit records as
    /// [`render`](crate::render::render), the pixels shaded on the device in mode `shade`,
    /// everything read back ([`Readback::Hits`]).
    pub fn render(&mut self, opts: &RenderOptions, shade: Shade) -> Result<GpuFrame, GpuError> {
        self.render_with(opts, shade, Readback::Hits)
    }

    /// [`WgpuTracer::render`], reading back what `readback` says: with [`Readback::Image`]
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
        let pix_bytes = setup.pixel_dir_bytes() as usize;
        let hit_bytes = setup.hit_bytes();
        let color_bytes = setup.color_bytes();
        let with_hits = readback == Readback::Hits;
        let (device, queue) = (&self.device, &self.queue);
        scoped(device, "tracing a frame", || {
            queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&setup.params));
            queue.write_buffer(
                &f.counters,
                0,
                bytemuck::cast_slice(&setup.counters_start()),
            );
            match &self.raygen {
                Some(rg) => queue.write_buffer(&rg.basis, 0, bytemuck::cast_slice(&setup.basis)),
                None => {
                    let dirs: &[u8] = bytemuck::cast_slice(&setup.dirs);
                    queue.write_buffer(&f.dirs, 0, &dirs[..pix_bytes]);
                    queue.write_buffer(&f.beam_dirs, 0, &dirs[pix_bytes..]);
                }
            }
            let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("esvo frame"),
            });
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("beam and trace"),
                    timestamp_writes: self.timestamps.as_ref().map(|t| {
                        wgpu::ComputePassTimestampWrites {
                            query_set: &t.set,
                            beginning_of_pass_write_index: Some(0),
                            end_of_pass_write_index: Some(1),
                        }
                    }),
                });
                if let (Some(rg), Some(group)) = (&self.raygen, &f.raygen_group) {
                    pass.set_bind_group(0, group, &[]);
                    pass.set_pipeline(&rg.pipeline);
                    pass.dispatch_workgroups(w.max(cw).div_ceil(8), h.max(ch).div_ceil(8), 1);
                }
                pass.set_bind_group(0, &f.bind_group, &[]);
                if setup.beam() {
                    pass.set_pipeline(&self.beam_pipeline);
                    pass.dispatch_workgroups(cw.div_ceil(8), ch.div_ceil(8), 1);
                }
                pass.set_pipeline(&self.trace_pipeline);
                pass.dispatch_workgroups(w.div_ceil(8), h.div_ceil(8), 1);
                // The counters from the hit records.
                pass.set_pipeline(&self.count_pipeline);
                pass.dispatch_workgroups(setup.count_groups(), 1, 1);
                if setup.depth() {
                    // After the whole frame's hit range is summed.
                    pass.set_pipeline(&self.depth_pipeline);
                    pass.dispatch_workgroups(w.div_ceil(8), h.div_ceil(8), 1);
                }
            }
            // The counters first: without the image they are all that comes back.
            enc.copy_buffer_to_buffer(&f.counters, 0, &f.down, 0, COUNTER_BYTES);
            if readback.image() {
                enc.copy_buffer_to_buffer(&f.colors, 0, &f.down, COUNTER_BYTES, color_bytes);
            }
            if with_hits {
                enc.copy_buffer_to_buffer(
                    &f.hits,
                    0,
                    &f.down,
                    COUNTER_BYTES + color_bytes,
                    hit_bytes,
                );
            }
            if let Some(t) = &self.timestamps {
                enc.resolve_query_set(&t.set, 0..2, &t.resolve, 0);
                enc.copy_buffer_to_buffer(&t.resolve, 0, &t.read, 0, 16);
            }
            queue.submit([enc.finish()]);
            Ok(())
        })?;
        let down_len = setup.readback_bytes(readback);
        let mut bytes = vec![0u8; down_len as usize];
        read_back(device, &f.down, down_len, &mut bytes)?;
        let kernel_seconds = match &self.timestamps {
            Some(t) => {
                let mut ts = [0u64; 2];
                read_back(device, &t.read, 16, bytemuck::cast_slice_mut(&mut ts))?;
                Some(ts[1].wrapping_sub(ts[0]) as f64 * t.period_ns as f64 * 1e-9)
            }
            None => None,
        };
        let (counter_part, rest) = bytes.split_at(COUNTER_BYTES as usize);
        let image = readback.image();
        let (color_part, hit_part) = rest.split_at(if image { color_bytes as usize } else { 0 });
        let rgb: Option<Vec<[f32; 3]>> = image.then(|| bytemuck::pod_collect_to_vec(color_part));
        let counts = DeviceCounts::of(&bytemuck::pod_collect_to_vec::<u8, u32>(counter_part));
        let seconds = start.elapsed().as_secs_f64();
        let frame = if with_hits {
            let words: Vec<u32> = bytemuck::pod_collect_to_vec(hit_part);
            frame::decode_hits(&words, &setup, setup.beam(), seconds)
        } else {
            frame::counted_frame(&counts, &setup, setup.beam(), seconds)
        };
        Ok(GpuFrame {
            frame,
            rgb,
            counts,
            readback_bytes: down_len,
            kernel_seconds,
            device_rays: !host_rays,
        })
    }
}

/// The whole WGSL source (the generated declarations and `shaders/trace.wgsl`), as build.rs
/// wrote it.
const WGSL: &str = include_str!(concat!(env!("OUT_DIR"), "/trace.wgsl"));

/// The ray generation pass's whole WGSL source (f64), as build.rs wrote it.
const RAYGEN_WGSL: &str = include_str!(concat!(env!("OUT_DIR"), "/raygen.wgsl"));
