//! Puts a rendered frame on the window, drawn over the window's surface by one full-window
//! triangle (wgpu, on whatever adapter presents to the window):
//! - from the host ([`Presenter::present`]): the sRGB bytes of the image into a texture;
//! - from the device ([`Presenter::present_device`]): where the presenter's device is the
//!   tracer's too ([`Presenter::tracer_device`]), straight from the tracer's colour buffer,
//!   encoded to sRGB bytes in the fragment shader as the host encodes them
//!   ([`crate::srgb::encode_steps`]): no host round trip.

use std::borrow::Cow;
use std::sync::Arc;

use winit::window::Window;

use crate::wgpu_trace::{choose_adapter, request_device, WgpuDevice};

/// The vertex stage of both blits: one triangle over the whole target, `uv` 0..1 across it.
const FULL_SCREEN_VS: &str = "
struct Out {
    @builtin(position) pos: vec4<f32>,
    @location(0) uv: vec2<f32>,
}

@vertex
fn vs(@builtin(vertex_index) i: u32) -> Out {
    let uv = vec2<f32>(f32((i << 1u) & 2u), f32(i & 2u));
    var o: Out;
    o.pos = vec4<f32>(uv.x * 2.0 - 1.0, 1.0 - uv.y * 2.0, 0.0, 1.0);
    o.uv = uv;
    return o;
}
";

/// Draws the texture over the whole target, texel for pixel when the sizes agree (after
/// [`FULL_SCREEN_VS`]).
const BLIT: &str = "
@group(0) @binding(0) var image: texture_2d<f32>;

@fragment
fn fs(o: Out) -> @location(0) vec4<f32> {
    let size = textureDimensions(image);
    let p = min(vec2<u32>(o.uv * vec2<f32>(size)), size - vec2<u32>(1u));
    return textureLoad(image, p, 0);
}
";

/// Draws the tracer's colour buffer (linear RGB, three f32 a pixel) over the whole target,
/// pixel for pixel when the sizes agree, with the host's sRGB bytes (`srgb::encode`, by its
/// steps: a byte is the number of steps at or below the value, found from a guess).
const BLIT_DEVICE: &str = "
struct Frame {
    width: u32,
    height: u32,
    // The target encodes (an sRGB surface): write linear values.
    srgb_target: u32,
    pad: u32,
}

@group(0) @binding(0) var<storage, read> rgb: array<f32>;
@group(0) @binding(1) var<uniform> frame: Frame;
@group(0) @binding(2) var<storage, read> steps: array<f32>;

// srgb::encode_by_steps: how many of the 255 steps are at or below c, over 255. The transfer
// function (this device's pow, which may differ from the host's) only guesses the count; the
// steps around the guess make it exact, whatever the guess.
fn encode(c: f32) -> f32 {
    if !(c > 0.0) {
        return 0.0;
    }
    if c >= 1.0 {
        return 1.0;
    }
    var s = c * 12.92;
    if c > 0.0031308 {
        s = 1.055 * pow(c, 1.0 / 2.4) - 0.055;
    }
    var b = u32(clamp(s * 255.0 + 0.5, 0.0, 255.0));
    loop {
        if b >= 255u || steps[b] > c {
            break;
        }
        b += 1u;
    }
    loop {
        if b == 0u || steps[b - 1u] <= c {
            break;
        }
        b -= 1u;
    }
    return f32(b) / 255.0;
}

@fragment
fn fs(o: Out) -> @location(0) vec4<f32> {
    let size = vec2<u32>(frame.width, frame.height);
    let p = min(vec2<u32>(o.uv * vec2<f32>(size)), size - vec2<u32>(1u));
    let i = 3u * (p.y * frame.width + p.x);
    let c = vec3<f32>(rgb[i], rgb[i + 1u], rgb[i + 2u]);
    if frame.srgb_target != 0u {
        return vec4<f32>(clamp(c, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
    }
    return vec4<f32>(encode(c.x), encode(c.y), encode(c.z), 1.0);
}
";

/// What draws the tracer's colour buffer (where the presenter's device is the tracer's).
struct DeviceBlit {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::RenderPipeline,
    /// The frame's size (`Frame` in [`BLIT_DEVICE`]).
    frame: wgpu::Buffer,
    steps: wgpu::Buffer,
}

/// The window's surface and what draws the image on it.
pub struct Presenter {
    surface: wgpu::Surface<'static>,
    device: wgpu::Device,
    queue: wgpu::Queue,
    config: wgpu::SurfaceConfiguration,
    /// The image texture's format: sRGB exactly when the surface's is, so the bytes reach the
    /// window unchanged.
    image_format: wgpu::TextureFormat,
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::RenderPipeline,
    image: Option<(wgpu::Texture, wgpu::BindGroup, u32, u32)>,
    /// Drawing from the tracer's buffer, where the device is shared with the tracer.
    device_blit: Option<DeviceBlit>,
    /// The device opened for tracing too (`None`: the presenter's own).
    shared: Option<WgpuDevice>,
    /// The adapter that presents.
    pub adapter_name: String,
}

fn err(what: &str, e: impl std::fmt::Display) -> String {
    format!("window: {what}: {e}")
}

impl Presenter {
    /// A surface for `window` on the first adapter that can present to it; with `tracing`
    /// (the tracer's `--device` choice, `Some(None)` for the best kind), on the adapter a wgpu
    /// tracer would choose among those that present to it, opened for tracing too
    /// ([`Presenter::tracer_device`]).
    pub fn new(
        window: Arc<Window>,
        display: winit::event_loop::OwnedDisplayHandle,
        tracing: Option<Option<&str>>,
    ) -> Result<Presenter, String> {
        let instance = wgpu::Instance::new(
            wgpu::InstanceDescriptor::new_with_display_handle_from_env(Box::new(display)),
        );
        let size = window.inner_size();
        let surface = instance
            .create_surface(window)
            .map_err(|e| err("creating the surface", e))?;
        let (adapter, device, queue, shared) = match tracing {
            Some(want) => {
                let (adapter, info) =
                    choose_adapter(&instance, want, |a| a.is_surface_supported(&surface)).map_err(
                        |e| err("no adapter both traces and presents to this window", e),
                    )?;
                let d = WgpuDevice::open(adapter, info, &Default::default())
                    .map_err(|e| err("opening the device", e))?;
                (
                    d.adapter.clone(),
                    d.device.clone(),
                    d.queue.clone(),
                    Some(d),
                )
            }
            None => {
                let adapter =
                    pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                        power_preference: wgpu::PowerPreference::HighPerformance,
                        force_fallback_adapter: false,
                        compatible_surface: Some(&surface),
                        apply_limit_buckets: false,
                    }))
                    .map_err(|e| err("no adapter presents to this window", e))?;
                let name = adapter.get_info().name;
                let (device, queue) = request_device(
                    &adapter,
                    &name,
                    "esvo view",
                    wgpu::Features::empty(),
                    wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
                )
                .map_err(|e| err("opening the presenting device", e))?;
                (adapter, device, queue, None)
            }
        };
        let config = surface
            .get_default_config(&adapter, size.width.max(1), size.height.max(1))
            .ok_or_else(|| err("surface", "not supported by the adapter"))?;
        let formats = surface.get_capabilities(&adapter).formats;
        // Prefer a plain 8-bit format (bytes pass through), else an sRGB one (the texture is
        // sRGB too: decoded on load, encoded on store).
        let format = formats
            .iter()
            .copied()
            .find(|f| {
                matches!(
                    f,
                    wgpu::TextureFormat::Bgra8Unorm | wgpu::TextureFormat::Rgba8Unorm
                )
            })
            .unwrap_or(config.format);
        let config = wgpu::SurfaceConfiguration { format, ..config };
        surface.configure(&device, &config);
        let image_format = if format.is_srgb() {
            wgpu::TextureFormat::Rgba8UnormSrgb
        } else {
            wgpu::TextureFormat::Rgba8Unorm
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("image"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::FRAGMENT,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                },
                count: None,
            }],
        });
        let pipeline = blit_pipeline(&device, &layout, BLIT, "blit", format);
        let device_blit = shared
            .is_some()
            .then(|| Self::device_blit(&device, &queue, format));
        Ok(Presenter {
            surface,
            device,
            queue,
            config,
            image_format,
            layout,
            pipeline,
            image: None,
            device_blit,
            shared,
            adapter_name: adapter.get_info().name,
        })
    }

    /// The device the presenter opened for the tracer too (`None`: a device of its own).
    pub fn tracer_device(&self) -> Option<&WgpuDevice> {
        self.shared.as_ref()
    }

    fn device_blit(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        format: wgpu::TextureFormat,
    ) -> DeviceBlit {
        let storage = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: true },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("device image"),
            entries: &[
                storage(0),
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                storage(2),
            ],
        });
        let pipeline = blit_pipeline(device, &layout, BLIT_DEVICE, "device blit", format);
        let frame = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("device image size"),
            size: 16,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let steps = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("sRGB steps"),
            size: 255 * 4,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(
            &steps,
            0,
            bytemuck::cast_slice(&crate::srgb::encode_steps()[..]),
        );
        DeviceBlit {
            layout,
            pipeline,
            frame,
            steps,
        }
    }

    /// Draw the tracer's colour buffer `rgb` (`width`×`height` linear pixels, three f32 each,
    /// on this presenter's device: [`Presenter::tracer_device`]) over the window and present
    /// it; nothing passes through the host.
    pub fn present_device(
        &mut self,
        rgb: &wgpu::Buffer,
        width: u32,
        height: u32,
    ) -> Result<(), String> {
        let Some(blit) = &self.device_blit else {
            return Err(err(
                "drawing from the device",
                "the presenter does not share the tracer's device",
            ));
        };
        let srgb_target = self.config.format.is_srgb() as u32;
        self.queue.write_buffer(
            &blit.frame,
            0,
            bytemuck::cast_slice(&[width, height, srgb_target, 0]),
        );
        let group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("device image"),
            layout: &blit.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: rgb.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: blit.frame.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: blit.steps.as_entire_binding(),
                },
            ],
        });
        let pipeline = blit.pipeline.clone();
        self.draw(&pipeline, &group)
    }

    /// The window changed size.
    pub fn resize(&mut self, width: u32, height: u32) {
        if width > 0 && height > 0 {
            self.config.width = width;
            self.config.height = height;
            self.surface.configure(&self.device, &self.config);
        }
    }

    /// Draw `rgb` (`width`×`height` linear pixels, encoded to sRGB bytes as `esvo render`
    /// writes them) over the window and present it.
    pub fn present(&mut self, rgb: &[[f32; 3]], width: u32, height: u32) -> Result<(), String> {
        if self
            .image
            .as_ref()
            .is_none_or(|i| (i.2, i.3) != (width, height))
        {
            let texture = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("image"),
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: self.image_format,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let view = texture.create_view(&Default::default());
            let group = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("image"),
                layout: &self.layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::TextureView(&view),
                }],
            });
            self.image = Some((texture, group, width, height));
        }
        let (texture, group, ..) = self.image.as_ref().expect("made above");
        let rgba: Vec<u8> = rgb
            .iter()
            .flat_map(|c| {
                let [r, g, b] = c.map(crate::srgb::encode);
                [r, g, b, 255]
            })
            .collect();
        self.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &rgba,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(4 * width),
                rows_per_image: Some(height),
            },
            wgpu::Extent3d {
                width,
                height,
                depth_or_array_layers: 1,
            },
        );
        let (pipeline, group) = (self.pipeline.clone(), group.clone());
        self.draw(&pipeline, &group)
    }

    /// Draw one full-window triangle with `pipeline` and `group` on the surface's next
    /// texture and present it (a lost or occluded surface skips the frame).
    fn draw(
        &mut self,
        pipeline: &wgpu::RenderPipeline,
        group: &wgpu::BindGroup,
    ) -> Result<(), String> {
        let frame = match self.surface.get_current_texture() {
            wgpu::CurrentSurfaceTexture::Success(t)
            | wgpu::CurrentSurfaceTexture::Suboptimal(t) => t,
            wgpu::CurrentSurfaceTexture::Timeout | wgpu::CurrentSurfaceTexture::Occluded => {
                return Ok(());
            }
            wgpu::CurrentSurfaceTexture::Outdated => {
                self.surface.configure(&self.device, &self.config);
                return Ok(());
            }
            other => return Err(err("the surface", format!("{other:?}"))),
        };
        let target = frame.texture.create_view(&Default::default());
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("blit"),
            });
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("blit"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &target,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: None,
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, group, &[]);
            pass.draw(0..3, 0..1);
        }
        self.queue.submit([enc.finish()]);
        self.queue.present(frame);
        Ok(())
    }
}

/// The render pipeline drawing [`FULL_SCREEN_VS`]'s `vs` and `fragment`'s `fs` into `format`
/// with `layout`.
fn blit_pipeline(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    fragment: &str,
    label: &str,
    format: wgpu::TextureFormat,
) -> wgpu::RenderPipeline {
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(Cow::Owned(format!("{FULL_SCREEN_VS}{fragment}"))),
    });
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some(label),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module: &module,
            entry_point: Some("vs"),
            compilation_options: Default::default(),
            buffers: &[],
        },
        primitive: wgpu::PrimitiveState::default(),
        depth_stencil: None,
        multisample: wgpu::MultisampleState::default(),
        fragment: Some(wgpu::FragmentState {
            module: &module,
            entry_point: Some("fs"),
            compilation_options: Default::default(),
            targets: &[Some(wgpu::ColorTargetState {
                format,
                blend: None,
                write_mask: wgpu::ColorWrites::ALL,
            })],
        }),
        multiview_mask: None,
        cache: None,
    })
}
