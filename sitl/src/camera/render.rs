//! wgpu offscreen renderer for the student's camera rig.
//!
//! The room is a set of axis-aligned boxes drawn as instances of one unit cube. Materials
//! are procedural (evaluated in the fragment shader from world position), lighting is
//! ambient + a directional sun + a point lamp, so RC2's lighting and texture changes show.
//! All cameras of the rig render side by side into one texture (one viewport each) and come
//! back in a single readback.
//!
//! A renderer holds one or more *slots* ([`Renderer::with_slots`]), each with its own room:
//! slot k renders into layer k of a texture array, with the same viewports, uniforms and
//! draw calls as a one-slot renderer, so its images are bit-identical to those; all the
//! slots asked for in one [`Renderer::render_slots`] go out in one submit and come back in
//! one readback (lavapipe spends about 0.5 ms per submit and readback whatever the size).

use bytemuck::{Pod, Zeroable};
use nalgebra::UnitQuaternion;
use wgpu::util::DeviceExt;

use super::{CameraConfig, camera_rotation, projection, view_matrix};
use crate::room::Room;

/// Most materials a room may have (floor, ceiling, walls + 13 obstacles).
pub const MAX_MATERIALS: usize = 16;
/// Most boxes a room may have.
pub const MAX_BOXES: usize = 64;
/// Most slots (rooms rendered in one submit) a renderer may have: wgpu's downlevel limit on
/// texture array layers.
pub const MAX_SLOTS: usize = 256;
const UNIFORM_STRIDE: u64 = 256;
const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;

/// Rendering errors.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No adapter: no GPU and no software Vulkan driver.
    #[error(
        "no graphics adapter found ({0}). On a machine without a GPU install Mesa's lavapipe \
         Vulkan driver: `apt-get install mesa-vulkan-drivers libvulkan1` (the README's commands do this)"
    )]
    NoAdapter(String),
    /// The adapter refused to create a device.
    #[error("graphics device creation failed: {0}")]
    Device(String),
    /// The camera configuration is invalid.
    #[error("invalid camera configuration: {0}")]
    Config(String),
    /// The room does not fit the renderer's fixed tables.
    #[error("room {room} has {what}, more than the renderer's limit of {limit}")]
    RoomTooLarge {
        /// Room name.
        room: String,
        /// What overflowed.
        what: &'static str,
        /// The limit.
        limit: usize,
    },
    /// Reading the image back failed.
    #[error("frame readback failed: {0}")]
    Readback(String),
    /// A slot the renderer does not have.
    #[error("render slot {slot} asked for, but the renderer has {slots}")]
    NoSuchSlot {
        /// The slot asked for.
        slot: usize,
        /// The renderer's slots.
        slots: usize,
    },
    /// The same slot asked for twice in one `render_slots` call.
    #[error("render slot {0} asked for twice in one render")]
    DuplicateSlot(usize),
    /// More slots than the renderer can hold, or than fit the device's buffers.
    #[error("{slots} render slots asked for: {why}")]
    TooManySlots {
        /// The slots asked for.
        slots: usize,
        /// Which limit they pass.
        why: String,
    },
}

/// Where a renderer's time went since it was built: the GPU's part (upload, draws and the
/// copy to the readback buffer, submit to completion) and the CPU's copy of the mapped
/// pixels into [`RgbImage`]s.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RenderTimings {
    /// Submits (one per `render_slots` call).
    pub submits: u64,
    /// Images rendered.
    pub images: u64,
    /// Seconds from upload to the GPU's completion.
    pub render_s: f64,
    /// Seconds mapping the readback buffer and copying the pixels out.
    pub readback_s: f64,
}

/// One RGB8 image, row-major, top row first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Pixel at column `u`, row `v`.
    pub fn pixel(&self, u: u32, v: u32) -> [u8; 3] {
        let i = ((v * self.width + u) * 3) as usize;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Write as PNG (crash-consistently, through [`crossroom_io::write_atomic_with`]).
    pub fn save_png(&self, path: &std::path::Path) -> std::io::Result<()> {
        crossroom_io::write_atomic_with(path, |tmp| -> std::io::Result<()> {
            let file = std::io::BufWriter::new(std::fs::File::create(tmp)?);
            let mut enc = png::Encoder::new(file, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().map_err(std::io::Error::other)?;
            w.write_image_data(&self.data).map_err(std::io::Error::other)?;
            w.finish().map_err(std::io::Error::other)
        })
        .map_err(std::io::Error::other)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    pos: [f32; 3],
    normal: [f32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Instance {
    center: [f32; 3],
    material: u32,
    half: [f32; 3],
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CameraUniform {
    view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct MaterialUniform {
    color_a: [f32; 4],
    color_b: [f32; 4],
    params: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct SceneUniform {
    ambient: [f32; 4],
    sun_dir: [f32; 4],
    sun_color: [f32; 4],
    lamp_pos: [f32; 4],
    lamp_color: [f32; 4],
    materials: [MaterialUniform; MAX_MATERIALS],
}

fn cube() -> Vec<Vertex> {
    // Each face: normal, and two in-plane axes (u, v) with u × v = normal, so the triangles
    // wind counter-clockwise seen from outside.
    let faces: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
        ([1., 0., 0.], [0., 1., 0.], [0., 0., 1.]),
        ([-1., 0., 0.], [0., 0., 1.], [0., 1., 0.]),
        ([0., 1., 0.], [0., 0., 1.], [1., 0., 0.]),
        ([0., -1., 0.], [1., 0., 0.], [0., 0., 1.]),
        ([0., 0., 1.], [1., 0., 0.], [0., 1., 0.]),
        ([0., 0., -1.], [0., 1., 0.], [1., 0., 0.]),
    ];
    let mut v = Vec::with_capacity(36);
    for (n, a, b) in faces {
        let corner = |su: f32, sv: f32| Vertex { pos: [0, 1, 2].map(|i| n[i] + su * a[i] + sv * b[i]), normal: n };
        for (su, sv) in [(-1., -1.), (1., -1.), (1., 1.), (-1., -1.), (1., 1.), (-1., 1.)] {
            v.push(corner(su, sv));
        }
    }
    v
}

/// The offscreen renderer.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    bind_group: wgpu::BindGroup,
    camera_buf: wgpu::Buffer,
    scene_buf: wgpu::Buffer,
    scene_stride: u64,
    vertices: wgpu::Buffer,
    instances: wgpu::Buffer,
    /// Boxes of each slot's room (0 before its first `set_room_at`).
    n_instances: Vec<u32>,
    color: wgpu::Texture,
    /// One view per slot: layer k of `color`.
    color_views: Vec<wgpu::TextureView>,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    padded_row: u32,
    config: CameraConfig,
    n_cameras: u32,
    adapter: String,
    timings: RenderTimings,
}

impl Renderer {
    /// Open the first adapter wgpu finds (a GPU, or lavapipe on CPU) and set up the rig.
    pub fn new(config: CameraConfig) -> Result<Self, RenderError> {
        Self::with_slots(config, 1)
    }

    /// [`Renderer::new`] with `slots` rooms (1..=[`MAX_SLOTS`]) rendered in one submit.
    pub fn with_slots(config: CameraConfig, slots: usize) -> Result<Self, RenderError> {
        config.validate().map_err(RenderError::Config)?;
        if !(1..=MAX_SLOTS).contains(&slots) {
            return Err(RenderError::TooManySlots { slots, why: format!("1..={MAX_SLOTS} allowed") });
        }
        // Vulkan/Metal/DX12 (lavapipe on a CPU-only machine); WGPU_BACKEND overrides. GL is
        // left out by default: its EGL probing complains about missing display servers.
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = wgpu::Backends::PRIMARY;
        let instance = wgpu::Instance::new(desc.with_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let adapter_name = format!("{} ({:?}, {})", info.name, info.backend, info.driver);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("crossroom-camera"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;

        let n_cameras = config.yaw_offsets().len() as u32;
        // wgpu reports a resource past the device's limits to its error handler, which
        // panics: check them here and say which one a request passes.
        let limits = device.limits();
        let row = (config.width * n_cameras * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback_bytes = row as u64 * config.height as u64 * slots as u64;
        if config.width * n_cameras > limits.max_texture_dimension_2d {
            return Err(RenderError::Config(format!(
                "{} cameras of {} pixels side by side are wider than the device's {}-pixel textures",
                n_cameras, config.width, limits.max_texture_dimension_2d
            )));
        }
        if slots as u32 > limits.max_texture_array_layers {
            let why = format!("the device holds {} texture layers", limits.max_texture_array_layers);
            return Err(RenderError::TooManySlots { slots, why });
        }
        if readback_bytes > limits.max_buffer_size {
            let why = format!(
                "their readback would take {readback_bytes} bytes, more than the device's {}-byte buffers",
                limits.max_buffer_size
            );
            return Err(RenderError::TooManySlots { slots, why });
        }
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("camera.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("render.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("camera-bgl"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(size_of::<CameraUniform>() as u64),
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: wgpu::BufferSize::new(size_of::<SceneUniform>() as u64),
                    },
                    count: None,
                },
            ],
        });
        let camera_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("cameras"),
            size: UNIFORM_STRIDE * n_cameras as u64 * slots as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let scene_stride = (size_of::<SceneUniform>() as u64).div_ceil(UNIFORM_STRIDE) * UNIFORM_STRIDE;
        let scene_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("scene"),
            size: scene_stride * slots as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("camera-bg"),
            layout: &layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &camera_buf,
                        offset: 0,
                        size: wgpu::BufferSize::new(size_of::<CameraUniform>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &scene_buf,
                        offset: 0,
                        size: wgpu::BufferSize::new(size_of::<SceneUniform>() as u64),
                    }),
                },
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("camera-pl"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("camera-pipeline"),
            layout: Some(&pl),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &[
                    Some(wgpu::VertexBufferLayout {
                        array_stride: size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3],
                    }),
                    Some(wgpu::VertexBufferLayout {
                        array_stride: size_of::<Instance>() as u64,
                        step_mode: wgpu::VertexStepMode::Instance,
                        attributes: &wgpu::vertex_attr_array![2 => Float32x3, 3 => Uint32, 4 => Float32x3],
                    }),
                ],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                front_face: wgpu::FrontFace::Ccw,
                cull_mode: Some(wgpu::Face::Back),
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("cube"),
            contents: bytemuck::cast_slice(&cube()),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let instances = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("boxes"),
            size: (size_of::<Instance>() * MAX_BOXES * slots) as u64,
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let extent =
            wgpu::Extent3d { width: config.width * n_cameras, height: config.height, depth_or_array_layers: 1 };
        let color = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("rig-color"),
            size: wgpu::Extent3d { depth_or_array_layers: slots as u32, ..extent },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let depth = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("rig-depth"),
            size: extent,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH_FORMAT,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let padded_row =
            (extent.width * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: padded_row as u64 * config.height as u64 * slots as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let color_views = (0..slots as u32)
            .map(|k| {
                color.create_view(&wgpu::TextureViewDescriptor {
                    dimension: Some(wgpu::TextureViewDimension::D2),
                    base_array_layer: k,
                    array_layer_count: Some(1),
                    ..Default::default()
                })
            })
            .collect();
        Ok(Renderer {
            depth_view: depth.create_view(&Default::default()),
            color_views,
            scene_stride,
            device,
            queue,
            pipeline,
            bind_group,
            camera_buf,
            scene_buf,
            vertices,
            instances,
            n_instances: vec![0; slots],
            color,
            readback,
            padded_row,
            config,
            n_cameras,
            adapter: adapter_name,
            timings: RenderTimings::default(),
        })
    }

    /// How many rooms this renderer holds.
    pub fn slots(&self) -> usize {
        self.n_instances.len()
    }

    /// Where the time went so far.
    pub fn timings(&self) -> RenderTimings {
        self.timings
    }

    /// The adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, llvmpipe)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    /// The rig configuration.
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// Upload a room's geometry, materials and lighting (into slot 0).
    pub fn set_room(&mut self, room: &Room) -> Result<(), RenderError> {
        self.set_room_at(0, room)
    }

    /// Whether `room` fits the renderer's fixed tables (what [`Renderer::set_room_at`]
    /// checks first).
    pub fn check_room(room: &Room) -> Result<(), RenderError> {
        if room.boxes().len() > MAX_BOXES {
            return Err(RenderError::RoomTooLarge { room: room.name.clone(), what: "boxes", limit: MAX_BOXES });
        }
        if room.materials.len() > MAX_MATERIALS {
            return Err(RenderError::RoomTooLarge { room: room.name.clone(), what: "materials", limit: MAX_MATERIALS });
        }
        Ok(())
    }

    /// Upload a room's geometry, materials and lighting into `slot`.
    pub fn set_room_at(&mut self, slot: usize, room: &Room) -> Result<(), RenderError> {
        if slot >= self.slots() {
            return Err(RenderError::NoSuchSlot { slot, slots: self.slots() });
        }
        Self::check_room(room)?;
        let boxes = room.boxes();
        // Obstacles first, then the shell: nearer surfaces drawn first let the depth test
        // reject most of the shell's fragments before shading (lavapipe shades per fragment).
        let shell = boxes.len().min(6);
        let inst: Vec<Instance> = boxes[shell..]
            .iter()
            .chain(&boxes[..shell])
            .map(|(b, m)| Instance { center: b.center(), material: *m as u32, half: b.half_extents(), _pad: 0 })
            .collect();
        let at = (slot * MAX_BOXES * size_of::<Instance>()) as u64;
        self.queue.write_buffer(&self.instances, at, bytemuck::cast_slice(&inst));
        self.n_instances[slot] = inst.len() as u32;
        let l = &room.lighting;
        let v4 = |v: [f32; 3]| [v[0], v[1], v[2], 0.0];
        let mut scene = SceneUniform {
            ambient: v4(l.ambient),
            sun_dir: v4(l.sun_direction),
            sun_color: v4(l.sun_color),
            lamp_pos: v4(l.lamp_position),
            lamp_color: v4(l.lamp_color),
            materials: [MaterialUniform::zeroed(); MAX_MATERIALS],
        };
        for (dst, m) in scene.materials.iter_mut().zip(&room.materials) {
            *dst = MaterialUniform {
                color_a: v4(m.color_a),
                color_b: v4(m.color_b),
                params: [m.pattern as u32 as f32, m.scale, 0.0, 0.0],
            };
        }
        self.queue.write_buffer(&self.scene_buf, slot as u64 * self.scene_stride, bytemuck::bytes_of(&scene));
        Ok(())
    }

    /// Render every camera of the rig from a body at `eye` with rotation `body` (body →
    /// world), in slot 0's room. Returns one image per camera: centre, then left and right
    /// recovery cameras.
    pub fn render(&mut self, eye: [f32; 3], body: &UnitQuaternion<f32>) -> Result<Vec<RgbImage>, RenderError> {
        Ok(self.render_slots(&[(0, eye, *body)])?.pop().unwrap_or_default())
    }

    /// Render the rig in each `(slot, eye, body)` asked for, all in one submit and one
    /// readback; returns each request's images (as [`Renderer::render`] does) in order. A slot
    /// may be asked for once per call.
    pub fn render_slots(
        &mut self,
        requests: &[(usize, [f32; 3], UnitQuaternion<f32>)],
    ) -> Result<Vec<Vec<RgbImage>>, RenderError> {
        let slots = self.slots();
        let mut seen = vec![false; slots];
        for &(slot, _, _) in requests {
            if slot >= slots {
                return Err(RenderError::NoSuchSlot { slot, slots });
            }
            if std::mem::replace(&mut seen[slot], true) {
                return Err(RenderError::DuplicateSlot(slot));
            }
        }
        if requests.is_empty() {
            return Ok(Vec::new());
        }
        let t0 = std::time::Instant::now();
        let (w, h) = (self.config.width, self.config.height);
        let cams_per = self.n_cameras as usize;
        let proj = projection(self.config.vfov(), w as f32 / h as f32, 0.05, 80.0);
        let yaws = self.config.yaw_offsets();
        // Uniforms up to the highest slot asked for only: a one-room render of a large
        // renderer uploads one rig's, not every slot's.
        let used = requests.iter().map(|r| r.0 + 1).max().unwrap_or(0);
        let mut cams = vec![0u8; UNIFORM_STRIDE as usize * cams_per * used];
        for &(slot, eye, body) in requests {
            for (i, &yaw) in yaws.iter().enumerate() {
                let rot = camera_rotation(&body, yaw);
                let vp = proj * view_matrix(eye, &rot);
                let u = CameraUniform { view_proj: vp.into(), eye: [eye[0], eye[1], eye[2], 1.0] };
                let off = (slot * cams_per + i) * UNIFORM_STRIDE as usize;
                cams[off..off + size_of::<CameraUniform>()].copy_from_slice(bytemuck::bytes_of(&u));
            }
        }
        self.queue.write_buffer(&self.camera_buf, 0, &cams);
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("frame") });
        let layer_bytes = self.padded_row as u64 * h as u64;
        for (n, &(slot, _, _)) in requests.iter().enumerate() {
            {
                let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("rig"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &self.color_views[slot],
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                        view: &self.depth_view,
                        depth_ops: Some(wgpu::Operations {
                            load: wgpu::LoadOp::Clear(1.0),
                            store: wgpu::StoreOp::Discard,
                        }),
                        stencil_ops: None,
                    }),
                    timestamp_writes: None,
                    occlusion_query_set: None,
                    multiview_mask: None,
                });
                pass.set_pipeline(&self.pipeline);
                pass.set_vertex_buffer(0, self.vertices.slice(..));
                let first = (slot * MAX_BOXES * size_of::<Instance>()) as u64;
                pass.set_vertex_buffer(1, self.instances.slice(first..));
                let scene = (slot as u64 * self.scene_stride) as u32;
                for i in 0..self.n_cameras {
                    pass.set_viewport((i * w) as f32, 0.0, w as f32, h as f32, 0.0, 1.0);
                    let cam = ((slot * cams_per + i as usize) * UNIFORM_STRIDE as usize) as u32;
                    pass.set_bind_group(0, &self.bind_group, &[cam, scene]);
                    pass.draw(0..36, 0..self.n_instances[slot]);
                }
            }
            enc.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.color,
                    mip_level: 0,
                    origin: wgpu::Origin3d { x: 0, y: 0, z: slot as u32 },
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: n as u64 * layer_bytes,
                        bytes_per_row: Some(self.padded_row),
                        rows_per_image: Some(h),
                    },
                },
                wgpu::Extent3d { width: w * self.n_cameras, height: h, depth_or_array_layers: 1 },
            );
        }
        self.queue.submit([enc.finish()]);
        let slice = self.readback.slice(..requests.len() as u64 * layer_bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            // The receiver outlives this callback; a send error cannot happen while we wait.
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| RenderError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let t1 = std::time::Instant::now();
        let mut all = Vec::with_capacity(requests.len());
        {
            let bytes = slice.get_mapped_range().map_err(|e| RenderError::Readback(e.to_string()))?;
            for n in 0..requests.len() {
                let layer = &bytes[n * layer_bytes as usize..];
                let mut out: Vec<RgbImage> = (0..self.n_cameras)
                    .map(|_| RgbImage { width: w, height: h, data: Vec::with_capacity((w * h * 3) as usize) })
                    .collect();
                for row in 0..h as usize {
                    let line = &layer[row * self.padded_row as usize..];
                    for (c, img) in out.iter_mut().enumerate() {
                        let px = &line[c * w as usize * 4..(c + 1) * w as usize * 4];
                        for p in px.chunks_exact(4) {
                            img.data.extend_from_slice(&p[..3]);
                        }
                    }
                }
                all.push(out);
            }
        }
        self.readback.unmap();
        let t = &mut self.timings;
        t.submits += 1;
        t.images += (requests.len() * cams_per) as u64;
        t.render_s += (t1 - t0).as_secs_f64();
        t.readback_s += t1.elapsed().as_secs_f64();
        Ok(all)
    }
}

/// Mesa's Vulkan WSI prints `error: XDG_RUNTIME_DIR is invalid` at instance creation when
/// the variable is unset (headless machines, CI); point it at a private directory instead.
/// Call it first thing in `main`, before any other thread exists.
#[allow(unsafe_code)]
pub fn quiet_headless_vulkan() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let dir = std::env::temp_dir().join("crossroom-xdg");
        if std::fs::create_dir_all(&dir).is_ok() {
            // SAFETY: documented to be called at the start of main, before other threads.
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
        }
    }
}
