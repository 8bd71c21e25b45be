//! The Vulkan layer: loader, instance, device choice, buffers and one-shot command submission.
//! Every `unsafe` block of the crate's GPU code is here or in [`super`], each with its reason.

use std::ffi::CStr;

use ash::vk;

use super::GpuError;

/// One physical device as `esvo devices` lists it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DeviceInfo {
    /// Position in the loader's enumeration (what `--device N` takes).
    pub index: usize,
    pub name: String,
    /// `discrete`, `integrated`, `virtual`, `cpu` or `other`.
    pub kind: &'static str,
    pub api_version: String,
    pub driver_version: u32,
    /// Largest storage-buffer binding in bytes.
    pub max_storage_buffer_range: u64,
    pub max_storage_buffers_per_stage: u32,
    pub max_compute_workgroup_count: [u32; 3],
    pub max_compute_invocations: u32,
    /// Device-local memory, largest heap, bytes.
    pub device_local_bytes: u64,
    /// Nanoseconds per timestamp tick; `None` when compute queues cannot write timestamps.
    pub timestamp_period_ns: Option<f32>,
    /// Whether it has a compute queue (a device without one cannot run esvo).
    pub compute: bool,
    /// Preference of its kind (0 best).
    #[serde(skip)]
    pub(crate) rank: u32,
}

fn kind_name(t: vk::PhysicalDeviceType) -> &'static str {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => "discrete",
        vk::PhysicalDeviceType::INTEGRATED_GPU => "integrated",
        vk::PhysicalDeviceType::VIRTUAL_GPU => "virtual",
        vk::PhysicalDeviceType::CPU => "cpu",
        _ => "other",
    }
}

/// Preference order of device kinds: discrete, integrated, virtual, CPU, other.
fn kind_rank(t: vk::PhysicalDeviceType) -> u32 {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => 0,
        vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
        vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
        vk::PhysicalDeviceType::CPU => 3,
        _ => 4,
    }
}

fn vk_err(what: &'static str) -> impl Fn(vk::Result) -> GpuError {
    move |e| GpuError(format!("{what}: {e}"))
}

/// The loader and an instance.
pub struct Instance {
    _entry: ash::Entry,
    pub instance: ash::Instance,
}

impl Instance {
    pub fn new() -> Result<Instance, GpuError> {
        // SAFETY: loading libvulkan runs its initialisers; the loader is the system's Vulkan
        // loader, and the Entry is kept alive as long as the instance (field order drops the
        // instance first, in Drop below).
        let entry = unsafe { ash::Entry::load() }.map_err(|e| {
            GpuError(format!(
                "no Vulkan loader ({e}); install libvulkan1 and a driver (mesa-vulkan-drivers \
                 gives the CPU device lavapipe)"
            ))
        })?;
        let app = vk::ApplicationInfo::default()
            .application_name(c"esvo")
            .api_version(vk::API_VERSION_1_1);
        let info = vk::InstanceCreateInfo::default().application_info(&app);
        // SAFETY: the create info and the application info it points to live until the call
        // returns; no extensions or layers are requested.
        let instance =
            unsafe { entry.create_instance(&info, None) }.map_err(vk_err("vkCreateInstance"))?;
        Ok(Instance {
            _entry: entry,
            instance,
        })
    }

    pub fn devices(&self) -> Result<Vec<(vk::PhysicalDevice, DeviceInfo)>, GpuError> {
        // SAFETY: the instance is valid for the lifetime of self.
        let pds = unsafe { self.instance.enumerate_physical_devices() }
            .map_err(vk_err("vkEnumeratePhysicalDevices"))?;
        Ok(pds
            .into_iter()
            .enumerate()
            .map(|(index, pd)| (pd, self.describe(index, pd)))
            .collect())
    }

    fn describe(&self, index: usize, pd: vk::PhysicalDevice) -> DeviceInfo {
        // SAFETY: pd comes from this instance's enumeration; the queries only read properties.
        let (props, mem, families) = unsafe {
            (
                self.instance.get_physical_device_properties(pd),
                self.instance.get_physical_device_memory_properties(pd),
                self.instance
                    .get_physical_device_queue_family_properties(pd),
            )
        };
        let name = props
            .device_name_as_c_str()
            .map(|c| c.to_string_lossy().into_owned())
            .unwrap_or_else(|_| "(unnamed)".into());
        let l = &props.limits;
        let family = compute_family(&families);
        let device_local_bytes = mem.memory_heaps[..mem.memory_heap_count as usize]
            .iter()
            .filter(|h| h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL))
            .map(|h| h.size)
            .max()
            .unwrap_or(0);
        let timestamps = family
            .map(|f| families[f as usize].timestamp_valid_bits > 0)
            .unwrap_or(false)
            && l.timestamp_compute_and_graphics == vk::TRUE;
        let v = props.api_version;
        DeviceInfo {
            index,
            name,
            kind: kind_name(props.device_type),
            api_version: format!(
                "{}.{}.{}",
                vk::api_version_major(v),
                vk::api_version_minor(v),
                vk::api_version_patch(v)
            ),
            driver_version: props.driver_version,
            max_storage_buffer_range: l.max_storage_buffer_range as u64,
            max_storage_buffers_per_stage: l.max_per_stage_descriptor_storage_buffers,
            max_compute_workgroup_count: l.max_compute_work_group_count,
            max_compute_invocations: l.max_compute_work_group_invocations,
            device_local_bytes,
            timestamp_period_ns: timestamps.then_some(l.timestamp_period),
            compute: family.is_some(),
            rank: kind_rank(props.device_type),
        }
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        // SAFETY: every object created from the instance (the device) is destroyed before the
        // Instance (the Device owner holds an Arc-free borrow by construction: Gpu drops first).
        unsafe { self.instance.destroy_instance(None) };
    }
}

fn compute_family(families: &[vk::QueueFamilyProperties]) -> Option<u32> {
    // A compute queue without graphics first (a dedicated compute engine), then any.
    let find = |dedicated: bool| {
        families.iter().position(|f| {
            f.queue_flags.contains(vk::QueueFlags::COMPUTE)
                && (!dedicated || !f.queue_flags.contains(vk::QueueFlags::GRAPHICS))
        })
    };
    find(true).or_else(|| find(false)).map(|i| i as u32)
}

/// Which device to use: `None` picks the best kind (discrete, integrated, virtual, CPU);
/// a number is the enumeration index, anything else a case-insensitive part of the name.
pub fn choose<'a>(
    devices: &'a [(vk::PhysicalDevice, DeviceInfo)],
    want: Option<&str>,
) -> Result<&'a (vk::PhysicalDevice, DeviceInfo), GpuError> {
    let usable: Vec<_> = devices.iter().filter(|(_, d)| d.compute).collect();
    let names = || {
        devices
            .iter()
            .map(|(_, d)| format!("{}: {} ({})", d.index, d.name, d.kind))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match want {
        None => usable
            .iter()
            .min_by_key(|(_, d)| (d.rank, d.index))
            .copied()
            .ok_or_else(|| {
                GpuError(
                    "no Vulkan device with a compute queue (install mesa-vulkan-drivers for the \
                     CPU device lavapipe)"
                        .into(),
                )
            }),
        Some(w) => {
            let found = match w.parse::<usize>() {
                Ok(n) => usable.iter().find(|(_, d)| d.index == n),
                Err(_) => {
                    let w = w.to_lowercase();
                    usable
                        .iter()
                        .find(|(_, d)| d.name.to_lowercase().contains(&w))
                }
            };
            found.copied().ok_or_else(|| {
                GpuError(format!(
                    "--device {w}: no such Vulkan device with a compute queue (there are: {})",
                    if devices.is_empty() {
                        "none".into()
                    } else {
                        names()
                    }
                ))
            })
        }
    }
}

/// A buffer and its memory.
pub struct Buffer {
    pub buffer: vk::Buffer,
    memory: vk::DeviceMemory,
    pub size: u64,
    /// Mapped pointer for host-visible buffers.
    mapped: Option<*mut u8>,
}

// SAFETY: the mapped pointer is owned by the buffer's memory allocation, which lives as long as
// the Buffer; moving a Buffer to another thread moves that ownership with it. Buffer is not
// Sync: concurrent access through shared references is not allowed.
unsafe impl Send for Buffer {}

impl Buffer {
    /// No buffer (freeing it does nothing).
    pub fn null() -> Buffer {
        Buffer {
            buffer: vk::Buffer::null(),
            memory: vk::DeviceMemory::null(),
            size: 0,
            mapped: None,
        }
    }
}

/// A logical device with one compute queue.
pub struct Gpu {
    pub device: ash::Device,
    pub queue: vk::Queue,
    pub info: DeviceInfo,
    memory: vk::PhysicalDeviceMemoryProperties,
    pool: vk::CommandPool,
    pub robust: bool,
    /// Whether shaders may use f64 (the device generates the rays: `shaders/raygen.wgsl`).
    pub float64: bool,
}

impl Gpu {
    pub fn new(inst: &Instance, pd: vk::PhysicalDevice, info: DeviceInfo) -> Result<Gpu, GpuError> {
        // SAFETY: pd belongs to inst; the create infos below outlive the calls that read them.
        unsafe {
            let families = inst
                .instance
                .get_physical_device_queue_family_properties(pd);
            let family = compute_family(&families)
                .ok_or_else(|| GpuError(format!("{}: no compute queue", info.name)))?;
            let supported = inst.instance.get_physical_device_features(pd);
            let robust = supported.robust_buffer_access == vk::TRUE;
            let float64 = supported.shader_float64 == vk::TRUE;
            let features = vk::PhysicalDeviceFeatures::default()
                .robust_buffer_access(robust)
                .shader_float64(float64);
            let priorities = [1.0f32];
            let queues = [vk::DeviceQueueCreateInfo::default()
                .queue_family_index(family)
                .queue_priorities(&priorities)];
            let dci = vk::DeviceCreateInfo::default()
                .queue_create_infos(&queues)
                .enabled_features(&features);
            let device = inst
                .instance
                .create_device(pd, &dci, None)
                .map_err(vk_err("vkCreateDevice"))?;
            let queue = device.get_device_queue(family, 0);
            let pool = device
                .create_command_pool(
                    &vk::CommandPoolCreateInfo::default()
                        .queue_family_index(family)
                        .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER),
                    None,
                )
                .map_err(vk_err("vkCreateCommandPool"));
            let pool = match pool {
                Ok(p) => p,
                Err(e) => {
                    device.destroy_device(None);
                    return Err(e);
                }
            };
            Ok(Gpu {
                device,
                queue,

                info,
                memory: inst.instance.get_physical_device_memory_properties(pd),
                pool,
                robust,
                float64,
            })
        }
    }

    fn memory_type(&self, bits: u32, want: vk::MemoryPropertyFlags) -> Option<u32> {
        (0..self.memory.memory_type_count).find(|&i| {
            bits >> i & 1 != 0
                && self.memory.memory_types[i as usize]
                    .property_flags
                    .contains(want)
        })
    }

    /// A buffer of `size` bytes: device-local for `host = false` (filled and read through
    /// staging copies), host-visible, coherent and mapped for `host = true`.
    pub fn buffer(
        &self,
        size: u64,
        usage: vk::BufferUsageFlags,
        host: bool,
    ) -> Result<Buffer, GpuError> {
        let size = size.max(16);
        // SAFETY: the device is valid; on every error path the objects created so far are
        // destroyed before returning; the mapping covers the whole allocation.
        unsafe {
            let buffer = self
                .device
                .create_buffer(
                    &vk::BufferCreateInfo::default()
                        .size(size)
                        .usage(usage)
                        .sharing_mode(vk::SharingMode::EXCLUSIVE),
                    None,
                )
                .map_err(vk_err("vkCreateBuffer"))?;
            let req = self.device.get_buffer_memory_requirements(buffer);
            let flags = if host {
                vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT
            } else {
                vk::MemoryPropertyFlags::DEVICE_LOCAL
            };
            let Some(ty) = self.memory_type(req.memory_type_bits, flags).or_else(|| {
                (!host)
                    .then(|| self.memory_type(req.memory_type_bits, Default::default()))
                    .flatten()
            }) else {
                self.device.destroy_buffer(buffer, None);
                return Err(GpuError(format!("no memory type for a {size}-byte buffer")));
            };
            let memory = match self.device.allocate_memory(
                &vk::MemoryAllocateInfo::default()
                    .allocation_size(req.size)
                    .memory_type_index(ty),
                None,
            ) {
                Ok(m) => m,
                Err(e) => {
                    self.device.destroy_buffer(buffer, None);
                    return Err(GpuError(format!(
                        "allocating {} MiB of device memory: {e}",
                        req.size >> 20
                    )));
                }
            };
            let mut b = Buffer {
                buffer,
                memory,
                size,
                mapped: None,
            };
            if let Err(e) = self.device.bind_buffer_memory(buffer, memory, 0) {
                self.free(&mut b);
                return Err(GpuError(format!("vkBindBufferMemory: {e}")));
            }
            if host {
                match self
                    .device
                    .map_memory(memory, 0, vk::WHOLE_SIZE, Default::default())
                {
                    Ok(p) => b.mapped = Some(p as *mut u8),
                    Err(e) => {
                        self.free(&mut b);
                        return Err(GpuError(format!("vkMapMemory: {e}")));
                    }
                }
            }
            Ok(b)
        }
    }

    /// Destroy a buffer (idempotent).
    pub fn free(&self, b: &mut Buffer) {
        if b.buffer == vk::Buffer::null() {
            return;
        }
        // SAFETY: the buffer was created on this device and no submitted work uses it any more
        // (every submission is waited for before its buffers can be freed).
        unsafe {
            self.device.destroy_buffer(b.buffer, None);
            self.device.free_memory(b.memory, None);
        }
        b.buffer = vk::Buffer::null();
        b.mapped = None;
    }

    /// Copy `data` into a host-visible buffer at byte `offset`.
    pub fn write(&self, b: &Buffer, offset: u64, data: &[u8]) {
        let p = b.mapped.expect("write to a host-visible buffer");
        assert!(
            offset + data.len() as u64 <= b.size,
            "write past the buffer"
        );
        // SAFETY: the mapping covers b.size bytes, the range was checked above, and the memory
        // is coherent and not in use by the device (submissions are waited for).
        unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), p.add(offset as usize), data.len()) };
    }

    /// Read `out.len()` bytes of a host-visible buffer from byte `offset`.
    pub fn read(&self, b: &Buffer, offset: u64, out: &mut [u8]) {
        let p = b.mapped.expect("read from a host-visible buffer");
        assert!(offset + out.len() as u64 <= b.size, "read past the buffer");
        // SAFETY: as in `write`; the device finished writing before the fence we waited on.
        unsafe {
            std::ptr::copy_nonoverlapping(p.add(offset as usize), out.as_mut_ptr(), out.len())
        };
    }

    /// Record commands with `record`, submit them and wait (at most `timeout_s` seconds).
    pub fn submit(
        &self,
        timeout_s: u64,
        record: impl FnOnce(&ash::Device, vk::CommandBuffer),
    ) -> Result<(), GpuError> {
        // SAFETY: the command buffer is allocated from this device's pool, recorded, submitted
        // once and freed after its fence signalled (or the device is declared lost).
        unsafe {
            let cb = self
                .device
                .allocate_command_buffers(
                    &vk::CommandBufferAllocateInfo::default()
                        .command_pool(self.pool)
                        .level(vk::CommandBufferLevel::PRIMARY)
                        .command_buffer_count(1),
                )
                .map_err(vk_err("vkAllocateCommandBuffers"))?[0];
            let fence = match self
                .device
                .create_fence(&vk::FenceCreateInfo::default(), None)
            {
                Ok(f) => f,
                Err(e) => {
                    self.device.free_command_buffers(self.pool, &[cb]);
                    return Err(GpuError(format!("vkCreateFence: {e}")));
                }
            };
            let result = (|| {
                self.device
                    .begin_command_buffer(
                        cb,
                        &vk::CommandBufferBeginInfo::default()
                            .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
                    )
                    .map_err(vk_err("vkBeginCommandBuffer"))?;
                record(&self.device, cb);
                self.device
                    .end_command_buffer(cb)
                    .map_err(vk_err("vkEndCommandBuffer"))?;
                let cbs = [cb];
                let submit = [vk::SubmitInfo::default().command_buffers(&cbs)];
                self.device
                    .queue_submit(self.queue, &submit, fence)
                    .map_err(vk_err("vkQueueSubmit"))?;
                match self
                    .device
                    .wait_for_fences(&[fence], true, timeout_s * 1_000_000_000)
                {
                    Ok(()) => Ok(()),
                    Err(vk::Result::TIMEOUT) => {
                        // Do not free what the device may still use.
                        let _ = self.device.device_wait_idle();
                        Err(GpuError(format!(
                            "the device did not finish within {timeout_s} s"
                        )))
                    }
                    Err(e) => Err(GpuError(format!("vkWaitForFences: {e}"))),
                }
            })();
            self.device.destroy_fence(fence, None);
            self.device.free_command_buffers(self.pool, &[cb]);
            result
        }
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        // SAFETY: all work was waited for; the owner freed its buffers and pipelines first.
        unsafe {
            let _ = self.device.device_wait_idle();
            self.device.destroy_command_pool(self.pool, None);
            self.device.destroy_device(None);
        }
    }
}

fn spirv(bytes: &[u8]) -> Vec<u32> {
    bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The compiled traversal shader (SPIR-V words, see build.rs).
pub fn shader_words() -> Vec<u32> {
    spirv(include_bytes!(concat!(env!("OUT_DIR"), "/trace.spv")))
}

/// The compiled ray generation shader (f64; SPIR-V words, see build.rs).
pub fn raygen_words() -> Vec<u32> {
    spirv(include_bytes!(concat!(env!("OUT_DIR"), "/raygen.spv")))
}

pub const BEAM_ENTRY: &CStr = c"beam";
pub const TRACE_ENTRY: &CStr = c"trace";
pub const DEPTH_ENTRY: &CStr = c"depth";
pub const COUNT_ENTRY: &CStr = c"count";
pub const RAYGEN_ENTRY: &CStr = c"raygen";

#[cfg(test)]
mod tests {
    /// build.rs marked the float arithmetic NoContraction, and the module is well formed.
    #[test]
    fn shader_has_no_contraction_decorations() {
        let w = super::shader_words();
        assert_eq!(w[0], 0x0723_0203, "SPIR-V magic");
        let (mut i, mut decorated, mut fmul) = (5, 0, 0);
        let mut entries = Vec::new();
        while i < w.len() {
            let (count, op) = ((w[i] >> 16) as usize, w[i] & 0xffff);
            assert!(count > 0 && i + count <= w.len());
            match op {
                71 if w[i + 2] == 42 => decorated += 1,
                133 => fmul += 1,
                15 => entries.push(w[i + 1]),
                _ => {}
            }
            i += count;
        }
        assert!(fmul > 20, "{fmul} float multiplies");
        assert!(
            decorated >= fmul,
            "{decorated} NoContraction for {fmul} multiplies"
        );
        assert_eq!(
            entries.len(),
            4,
            "beam, trace, count and depth entry points"
        );
    }
}
