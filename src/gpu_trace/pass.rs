//! One compute pass's Vulkan objects, made and freed the same way for the trace passes (beam and
//! trace) and the ray generation pass.

use std::ffi::CStr;

use ash::vk;

use super::GpuError;

/// A compute pass: the descriptor set layout (binding 0 a uniform buffer, the others storage
/// buffers, all for the compute stage), the pipeline layout, one pipeline per entry point of one
/// shader module, and one descriptor set from a pool of its own. Null handles until
/// [`ComputePass::create`] fills them in.
pub(super) struct ComputePass<const N: usize> {
    pub set_layout: vk::DescriptorSetLayout,
    pub layout: vk::PipelineLayout,
    pub pipelines: [vk::Pipeline; N],
    pub pool: vk::DescriptorPool,
    pub set: vk::DescriptorSet,
}

impl<const N: usize> ComputePass<N> {
    /// Every handle null (what [`ComputePass::destroy`] may be given too).
    pub const NULL: Self = ComputePass {
        set_layout: vk::DescriptorSetLayout::null(),
        layout: vk::PipelineLayout::null(),
        pipelines: [vk::Pipeline::null(); N],
        pool: vk::DescriptorPool::null(),
        set: vk::DescriptorSet::null(),
    };

    /// Create the objects of a pass of `bindings` bindings running the `entries` of the SPIR-V
    /// `code` (`label` follows `vkCreateComputePipelines` in an error). Each handle is stored in
    /// `self` as soon as it exists, so [`ComputePass::destroy`] frees whatever was created when
    /// a later step fails.
    pub fn create(
        &mut self,
        dev: &ash::Device,
        bindings: u32,
        code: &[u32],
        entries: [&CStr; N],
        label: &str,
    ) -> Result<(), GpuError> {
        let e = |what: &'static str| move |r: vk::Result| GpuError(format!("{what}: {r}"));
        let layout_bindings: Vec<_> = (0..bindings)
            .map(|b| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(b)
                    .descriptor_type(descriptor_type(b))
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        // SAFETY: the create infos live until each call returns; every handle is stored in self
        // at once (see above). The SPIR-V is what naga produced and validated at build time.
        unsafe {
            self.set_layout = dev
                .create_descriptor_set_layout(
                    &vk::DescriptorSetLayoutCreateInfo::default().bindings(&layout_bindings),
                    None,
                )
                .map_err(e("vkCreateDescriptorSetLayout"))?;
            let layouts = [self.set_layout];
            self.layout = dev
                .create_pipeline_layout(
                    &vk::PipelineLayoutCreateInfo::default().set_layouts(&layouts),
                    None,
                )
                .map_err(e("vkCreatePipelineLayout"))?;
            let module = dev
                .create_shader_module(&vk::ShaderModuleCreateInfo::default().code(code), None)
                .map_err(e("vkCreateShaderModule"))?;
            let infos = entries.map(|name| {
                vk::ComputePipelineCreateInfo::default()
                    .stage(
                        vk::PipelineShaderStageCreateInfo::default()
                            .stage(vk::ShaderStageFlags::COMPUTE)
                            .module(module)
                            .name(name),
                    )
                    .layout(self.layout)
            });
            let pipes = dev.create_compute_pipelines(vk::PipelineCache::null(), &infos, None);
            dev.destroy_shader_module(module, None);
            let pipes = pipes.map_err(|(p, r)| {
                for p in p {
                    dev.destroy_pipeline(p, None);
                }
                GpuError(format!("vkCreateComputePipelines{label}: {r}"))
            })?;
            self.pipelines.copy_from_slice(&pipes);
            let sizes = [
                vk::DescriptorPoolSize::default()
                    .ty(vk::DescriptorType::UNIFORM_BUFFER)
                    .descriptor_count(1),
                vk::DescriptorPoolSize::default()
                    .ty(vk::DescriptorType::STORAGE_BUFFER)
                    .descriptor_count(bindings - 1),
            ];
            self.pool = dev
                .create_descriptor_pool(
                    &vk::DescriptorPoolCreateInfo::default()
                        .max_sets(1)
                        .pool_sizes(&sizes),
                    None,
                )
                .map_err(e("vkCreateDescriptorPool"))?;
            self.set = dev
                .allocate_descriptor_sets(
                    &vk::DescriptorSetAllocateInfo::default()
                        .descriptor_pool(self.pool)
                        .set_layouts(&layouts),
                )
                .map_err(e("vkAllocateDescriptorSets"))?[0];
        }
        Ok(())
    }

    /// Point binding `b` of the set at `infos[b]`.
    ///
    /// # Safety
    /// The set is not in use by a pending submission, and every buffer named stays live until
    /// the set is written again or destroyed.
    pub unsafe fn write(&self, dev: &ash::Device, infos: &[vk::DescriptorBufferInfo]) {
        let writes: Vec<_> = infos
            .iter()
            .enumerate()
            .map(|(b, info)| {
                vk::WriteDescriptorSet::default()
                    .dst_set(self.set)
                    .dst_binding(b as u32)
                    .descriptor_type(descriptor_type(b as u32))
                    .buffer_info(std::slice::from_ref(info))
            })
            .collect();
        // SAFETY: the caller's promise; `writes` lives until the call returns.
        unsafe { dev.update_descriptor_sets(&writes, &[]) };
    }

    /// Destroy every object (null handles are allowed).
    ///
    /// # Safety
    /// No submission that uses the pass is pending.
    pub unsafe fn destroy(&self, dev: &ash::Device) {
        // SAFETY: the caller's promise; destroying null handles is allowed.
        unsafe {
            for p in self.pipelines {
                dev.destroy_pipeline(p, None);
            }
            dev.destroy_descriptor_pool(self.pool, None);
            dev.destroy_pipeline_layout(self.layout, None);
            dev.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}

/// Binding 0 is the uniform block, every other binding a storage buffer.
fn descriptor_type(binding: u32) -> vk::DescriptorType {
    if binding == 0 {
        vk::DescriptorType::UNIFORM_BUFFER
    } else {
        vk::DescriptorType::STORAGE_BUFFER
    }
}
