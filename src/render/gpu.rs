//! The GPU batch renderer: host side of `shaders/render.wgsl`, the twin of [`super::cpu`].
//!
//! Each call uploads the primitives of all N environments in one storage buffer and renders all
//! frames in one dispatch into one `[N, 3, 32, 64]` u8 buffer (packed four pixels per u32), which
//! stays on the GPU ([`GpuRenderer::frames_buffer`]) and can be read back
//! ([`GpuRenderer::read_frames`]). Buffers grow to the largest N seen; there is no per-environment
//! buffer or dispatch.

use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use bytemuck::{Pod, Zeroable};

use super::{Camera, Light, Primitive, FRAME_H, FRAME_LEN, FRAME_W};
use crate::gpu::GpuContext;
use crate::scene::SceneSpec;

/// Most primitives one environment may have (`MAX_PRIMS` in the shader).
pub const MAX_PRIMS_PER_ENV: usize = 32;
/// Invocations per workgroup (`@workgroup_size` in the shader).
const WORKGROUP: u64 = 256;
/// Workgroups per frame: each renders 16 of the 32 rows.
const GROUPS_PER_ENV: u64 = 2;

/// The device limits the renderer needs (`Limits::default()`, WebGPU's portable set, has them).
pub const REQUIRED_LIMITS: [(&str, u64); 4] = [
    ("max_storage_buffers_per_shader_stage", 3),
    ("max_compute_invocations_per_workgroup", WORKGROUP),
    ("max_compute_workgroup_size_x", WORKGROUP),
    (
        "max_compute_workgroup_storage_size",
        (MAX_PRIMS_PER_ENV * (80 + 16)) as u64,
    ),
];

/// The shader's `Params` uniform.
#[repr(C)]
#[derive(Clone, Copy, Debug, Pod, Zeroable)]
struct Params {
    eye: [f32; 3],
    n_envs: u32,
    light_dir: [f32; 3],
    per_env: u32,
    background: [f32; 3],
    ambient: f32,
    diffuse: f32,
    _pad: [f32; 3],
}

/// Renders the frames of many environments in one compute dispatch.
pub struct GpuRenderer {
    ctx: Arc<GpuContext>,
    camera: Camera,
    light: Light,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    params: wgpu::Buffer,
    dirs: wgpu::Buffer,
    /// Capacity (environments) of `prims`, `frames` and `readback`.
    capacity: usize,
    prims: Option<wgpu::Buffer>,
    frames: Option<wgpu::Buffer>,
    readback: Option<wgpu::Buffer>,
    bind_group: Option<wgpu::BindGroup>,
    /// Environments in the latest render.
    rendered: usize,
}

impl GpuRenderer {
    /// Compiles the pipeline on `ctx` for the scene's camera and light.
    pub fn new(ctx: Arc<GpuContext>, scene: &SceneSpec) -> Result<Self> {
        ctx.require(&REQUIRED_LIMITS)
            .context("the GPU renderer cannot run on this adapter")?;
        use wgpu::BufferBindingType as B;
        let storage = |read_only| B::Storage { read_only };
        let (pipeline, layout) = ctx.compute_pipeline(
            "render",
            include_str!("../../shaders/render.wgsl"),
            &[B::Uniform, storage(true), storage(true), storage(false)],
        );
        let device = &ctx.device;
        let camera = Camera::from_scene(scene);
        let light = Light::from_scene(scene);
        // The exact per-pixel ray directions of the CPU renderer.
        let mut dirs = Vec::with_capacity(FRAME_W * FRAME_H * 4);
        for y in 0..FRAME_H {
            for x in 0..FRAME_W {
                let d = camera.ray_dir(x, y);
                dirs.extend_from_slice(&[d.x, d.y, d.z, 0.0]);
            }
        }
        let dirs = buffer_init(device, "ray dirs", &dirs, wgpu::BufferUsages::STORAGE);
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("render params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Self {
            ctx,
            camera,
            light,
            pipeline,
            layout,
            params,
            dirs,
            capacity: 0,
            prims: None,
            frames: None,
            readback: None,
            bind_group: None,
            rendered: 0,
        })
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Grows the buffers to hold `n` environments of `per_env` primitives.
    fn ensure_capacity(&mut self, n: usize, per_env: usize) -> Result<()> {
        if n <= self.capacity
            && self.prims.as_ref().map(|b| b.size())
                >= Some((n * per_env * std::mem::size_of::<Primitive>()) as u64)
        {
            return Ok(());
        }
        let cap = n.max(self.capacity);
        let prim_bytes = (cap * per_env * std::mem::size_of::<Primitive>()) as u64;
        let frame_bytes = (cap * FRAME_LEN) as u64;
        self.ctx
            .require(&[
                (
                    "max_storage_buffer_binding_size",
                    frame_bytes.max(prim_bytes),
                ),
                ("max_buffer_size", frame_bytes.max(prim_bytes)),
            ])
            .with_context(|| format!("cannot render {cap} environments on this GPU"))?;
        let device = &self.ctx.device;
        let prims = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("primitives"),
            size: prim_bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let frames = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("frames [N,3,32,64] u8"),
            size: frame_bytes,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("frames readback"),
            size: frame_bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.bind_group = Some(self.ctx.bind_group(
            "render",
            &self.layout,
            &[&self.params, &prims, &self.dirs, &frames],
        ));
        self.capacity = cap;
        self.prims = Some(prims);
        self.frames = Some(frames);
        self.readback = Some(readback);
        Ok(())
    }

    /// Uploads `prims` (`per_env` per environment) and renders every frame in one dispatch.
    /// The frames stay on the GPU; this returns once the work is submitted.
    pub fn render(&mut self, prims: &[Primitive], per_env: usize) -> Result<()> {
        ensure!(
            (1..=MAX_PRIMS_PER_ENV).contains(&per_env),
            "the GPU renderer takes 1..={MAX_PRIMS_PER_ENV} primitives per environment, not {per_env}"
        );
        ensure!(
            prims.len().is_multiple_of(per_env),
            "{} primitives do not split into environments of {per_env}",
            prims.len()
        );
        let n = prims.len() / per_env;
        self.rendered = n;
        if n == 0 {
            return Ok(());
        }
        self.ensure_capacity(n, per_env)?;
        let grid = self
            .ctx
            .grid(n as u64 * GROUPS_PER_ENV)
            .with_context(|| format!("cannot render {n} environments in one dispatch"))?;
        let p = Params {
            eye: self.camera.eye.into(),
            n_envs: n as u32,
            light_dir: self.light.dir.into(),
            per_env: per_env as u32,
            background: self.light.background,
            ambient: self.light.ambient,
            diffuse: self.light.diffuse,
            _pad: [0.0; 3],
        };
        let q = &self.ctx.queue;
        q.write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
        q.write_buffer(
            self.prims.as_ref().expect("sized"),
            0,
            bytemuck::cast_slice(prims),
        );
        let bg = self.bind_group.as_ref().expect("sized");
        self.ctx
            .dispatch("render", &self.pipeline, bg, grid, |_| {});
        Ok(())
    }

    /// The `[N, 3, 32, 64]` u8 frames of the latest render (packed in u32 words), on the GPU.
    pub fn frames_buffer(&self) -> Option<&wgpu::Buffer> {
        self.frames.as_ref()
    }

    /// Environments in the latest render.
    pub fn rendered(&self) -> usize {
        self.rendered
    }

    /// Copies the latest frames back into `out` (`[N, 3, 32, 64]` u8), waiting for the GPU.
    pub fn read_frames(&mut self, out: &mut Vec<u8>) -> Result<()> {
        let bytes = (self.rendered * FRAME_LEN) as u64;
        out.resize(bytes as usize, 0);
        if bytes == 0 {
            return Ok(());
        }
        let (frames, readback) = (
            self.frames.as_ref().expect("rendered"),
            self.readback.as_ref().expect("rendered"),
        );
        let mut enc = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frames readback"),
            });
        enc.copy_buffer_to_buffer(frames, 0, readback, 0, bytes);
        self.ctx.queue.submit([enc.finish()]);
        self.ctx
            .read_mapped(readback, bytes, |v| out.copy_from_slice(v))
            .context("cannot read the frames back")?;
        Ok(())
    }

    /// Renders and reads back: the same contract as [`super::cpu::CpuRenderer::render_batch`].
    pub fn render_batch(
        &mut self,
        prims: &[Primitive],
        per_env: usize,
        out: &mut Vec<u8>,
    ) -> Result<()> {
        self.render(prims, per_env)?;
        self.read_frames(out)
    }
}

fn buffer_init(
    device: &wgpu::Device,
    label: &str,
    data: &[f32],
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    use wgpu::util::DeviceExt;
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::cast_slice(data),
        usage,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::check_limits;

    #[test]
    fn the_portable_limits_suffice_and_a_short_one_is_named() {
        check_limits(&wgpu::Limits::default(), &REQUIRED_LIMITS).unwrap();
        check_limits(&wgpu::Limits::downlevel_defaults(), &REQUIRED_LIMITS).unwrap();
        let small = wgpu::Limits {
            max_compute_invocations_per_workgroup: 128,
            ..wgpu::Limits::default()
        };
        let e = check_limits(&small, &REQUIRED_LIMITS)
            .unwrap_err()
            .to_string();
        assert!(e.contains("max_compute_invocations_per_workgroup"), "{e}");
    }

    #[test]
    fn params_match_the_shader_layout() {
        // eye+n, light+per, background+ambient, diffuse+3 pads: 4 x 16 bytes.
        assert_eq!(std::mem::size_of::<Params>(), 64);
        assert_eq!(std::mem::size_of::<Primitive>(), 80);
    }
}
