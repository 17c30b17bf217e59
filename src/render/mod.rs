//! The camera: turning each environment's primitives into a 64x32 RGB frame.
//!
//! Architecture Invariant: `render` knows nothing of rapier. It takes flat arrays of plain-data
//! [`Primitive`]s (pose, shape, colour), so the same math runs on the CPU ([`cpu`]) and in one
//! WGSL compute dispatch for all environments ([`gpu`], `shaders/render.wgsl`). [`Renderer`] is
//! whichever of the two the device choice gives.
//!
//! Frame layout: one frame is `[3, 32, 64]` u8 (channel-major, row 0 at the top), values
//! 0..=255; a batch of N frames is one contiguous `[N, 3, 32, 64]` u8 buffer. The learner scales
//! to [0, 1] itself (PAPER-NOTES: pixels scaled to [0,1]); u8 keeps replay memory small.

pub mod cpu;
pub mod gpu;

use bytemuck::{Pod, Zeroable};
use glam::Vec3;

use crate::gpu::ComputeDevice;
use crate::scene::SceneSpec;

/// The renderer the device choice gives: the CPU ray caster or the GPU batch renderer.
pub enum Renderer {
    Cpu(cpu::CpuRenderer),
    Gpu(Box<gpu::GpuRenderer>),
}

impl Renderer {
    /// The GPU renderer on a GPU device, else the CPU one.
    pub fn new(device: &ComputeDevice, scene: &SceneSpec) -> anyhow::Result<Self> {
        Ok(match device {
            ComputeDevice::Cpu => Self::Cpu(cpu::CpuRenderer::new(scene)),
            ComputeDevice::Gpu(ctx) => {
                Self::Gpu(Box::new(gpu::GpuRenderer::new(ctx.clone(), scene)?))
            }
        })
    }

    /// Renders `prims.len() / per_env` environments into `out` (`[N, 3, 32, 64]` u8). The CPU
    /// renderer runs on the current rayon pool; the GPU one renders in one dispatch and reads back.
    pub fn render_batch(
        &mut self,
        prims: &[Primitive],
        per_env: usize,
        out: &mut Vec<u8>,
    ) -> anyhow::Result<()> {
        match self {
            Self::Cpu(r) => {
                out.resize(prims.len() / per_env.max(1) * FRAME_LEN, 0);
                r.render_batch(prims, per_env, out);
                Ok(())
            }
            Self::Gpu(r) => r.render_batch(prims, per_env, out),
        }
    }

    /// `cpu` or `gpu`.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Cpu(_) => "cpu",
            Self::Gpu(_) => "gpu",
        }
    }
}

/// Frame width in pixels (§V: 64x32 RGB).
pub const FRAME_W: usize = 64;
/// Frame height in pixels.
pub const FRAME_H: usize = 32;
/// Bytes (= values) in one `[3, H, W]` frame.
pub const FRAME_LEN: usize = 3 * FRAME_W * FRAME_H;

/// `Primitive::kind`: an oriented box with half extents `half`.
pub const KIND_BOX: u32 = 0;
/// `Primitive::kind`: a sphere of radius `half.x`.
pub const KIND_SPHERE: u32 = 1;
/// `Primitive::kind`: a capped cylinder along local y, radius `half.x`, half height `half.y`.
pub const KIND_CYLINDER: u32 = 2;
/// `Primitive::kind`: a capsule along local y, radius `half.x`, segment half length `half.y`.
pub const KIND_CAPSULE: u32 = 3;

/// One shape in world space, as plain data (80 bytes; the WGSL struct has the same layout:
/// each `vec3<f32>` is followed by one `f32`/`u32`).
///
/// The rotation is stored as its three columns: `axis_x` is the primitive's local x axis in
/// world coordinates, and so on.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Primitive {
    pub center: [f32; 3],
    pub kind: u32,
    pub axis_x: [f32; 3],
    pub half_x: f32,
    pub axis_y: [f32; 3],
    pub half_y: f32,
    pub axis_z: [f32; 3],
    pub half_z: f32,
    pub colour: [f32; 3],
    pub _pad: f32,
}

impl Primitive {
    /// Builds a primitive from a pose (translation + rotation) and its shape parameters.
    pub fn new(kind: u32, center: Vec3, rot: glam::Quat, half: Vec3, colour: [f32; 3]) -> Self {
        let m = glam::Mat3::from_quat(rot);
        Self {
            center: center.into(),
            kind,
            axis_x: m.x_axis.into(),
            half_x: half.x,
            axis_y: m.y_axis.into(),
            half_y: half.y,
            axis_z: m.z_axis.into(),
            half_z: half.z,
            colour,
            _pad: 0.0,
        }
    }

    /// Half extents of the primitive's bounding box in its local frame.
    pub fn local_bound(&self) -> Vec3 {
        match self.kind {
            KIND_SPHERE => Vec3::splat(self.half_x),
            KIND_CYLINDER => Vec3::new(self.half_x, self.half_y, self.half_x),
            KIND_CAPSULE => Vec3::new(self.half_x, self.half_y + self.half_x, self.half_x),
            _ => Vec3::new(self.half_x, self.half_y, self.half_z),
        }
    }
}

/// A pinhole camera, with the per-pixel ray directions precomputed.
#[derive(Clone, Debug)]
pub struct Camera {
    pub eye: Vec3,
    pub forward: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    /// tan(fov_y / 2).
    pub tan_half_y: f32,
    /// width / height.
    pub aspect: f32,
}

impl Camera {
    pub fn from_scene(scene: &SceneSpec) -> Self {
        let c = &scene.camera;
        let eye = Vec3::from(c.eye);
        let forward = (Vec3::from(c.target) - eye).normalize();
        let right = forward.cross(Vec3::from(c.up)).normalize();
        let up = right.cross(forward);
        Self {
            eye,
            forward,
            right,
            up,
            tan_half_y: (c.fov_y_deg.to_radians() * 0.5).tan(),
            aspect: FRAME_W as f32 / FRAME_H as f32,
        }
    }

    /// World-space unit direction of the ray through the centre of pixel (x, y).
    pub fn ray_dir(&self, x: usize, y: usize) -> Vec3 {
        let sx = (2.0 * (x as f32 + 0.5) / FRAME_W as f32 - 1.0) * self.tan_half_y * self.aspect;
        let sy = (1.0 - 2.0 * (y as f32 + 0.5) / FRAME_H as f32) * self.tan_half_y;
        (self.forward + self.right * sx + self.up * sy).normalize()
    }

    /// Pixel coordinates of a world point, or `None` if it is not in front of the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        let v = p - self.eye;
        let z = v.dot(self.forward);
        if z <= 1e-4 {
            return None;
        }
        let sx = v.dot(self.right) / (z * self.tan_half_y * self.aspect);
        let sy = v.dot(self.up) / (z * self.tan_half_y);
        Some((
            (sx + 1.0) * 0.5 * FRAME_W as f32,
            (1.0 - sy) * 0.5 * FRAME_H as f32,
        ))
    }

    /// The screen rectangle `[x0, x1) x [y0, y1)` that holds every pixel whose ray can hit `p`
    /// (the projected corners of its bounding box, widened by one pixel), clamped to the frame.
    pub fn screen_rect(&self, p: &Primitive) -> [usize; 4] {
        let b = p.local_bound();
        let c = Vec3::from(p.center);
        let (ax, ay, az) = (
            Vec3::from(p.axis_x) * b.x,
            Vec3::from(p.axis_y) * b.y,
            Vec3::from(p.axis_z) * b.z,
        );
        let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
        for i in 0..8 {
            let s = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
            let corner = c + ax * s(1) + ay * s(2) + az * s(4);
            match self.project(corner) {
                Some((px, py)) => {
                    x0 = x0.min(px);
                    y0 = y0.min(py);
                    x1 = x1.max(px);
                    y1 = y1.max(py);
                }
                // A corner behind the camera: the projection is unbounded, test every pixel.
                None => return [0, FRAME_W, 0, FRAME_H],
            }
        }
        let clamp = |v: f32, n: usize| v.max(0.0).min(n as f32) as usize;
        [
            clamp(x0.floor() - 1.0, FRAME_W),
            clamp(x1.ceil() + 1.0, FRAME_W),
            clamp(y0.floor() - 1.0, FRAME_H),
            clamp(y1.ceil() + 1.0, FRAME_H),
        ]
    }
}

/// Fixed directional light with Lambert shading: `albedo * (ambient + diffuse * max(0, n·l))`.
#[derive(Clone, Debug)]
pub struct Light {
    /// Unit vector towards the light.
    pub dir: Vec3,
    pub ambient: f32,
    pub diffuse: f32,
    pub background: [f32; 3],
}

impl Light {
    pub fn from_scene(scene: &SceneSpec) -> Self {
        let l = &scene.light;
        Self {
            dir: Vec3::from(l.direction).normalize(),
            ambient: l.ambient,
            diffuse: l.diffuse,
            background: l.background,
        }
    }
}

/// Quantises a [0, 1] value to u8 (round half up), the same way the shader does.
#[inline]
pub fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// The border colour of an episode GIF's frame: green after a step that earned a positive
/// reward (a grasp), red after a negative one (a topple), grey otherwise.
fn reward_colour(reward: f32) -> [u8; 4] {
    if reward > 0.0 {
        [40, 200, 60, 255]
    } else if reward < 0.0 {
        [220, 40, 40, 255]
    } else {
        [90, 90, 90, 255]
    }
}

/// Writes an episode's frames `[N, 3, H, W]` as an animated GIF (atomically): each frame
/// upscaled by `scale` inside a 3-pixel border whose colour is the reward of the step that led
/// to it (`rewards[k]` for frame k; see [`reward_colour`]), 100 ms per frame, the last held for
/// a second, looping.
pub fn save_episode_gif(
    frames: &[u8],
    rewards: &[f32],
    scale: usize,
    path: &std::path::Path,
) -> anyhow::Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};
    let n = frames.len() / FRAME_LEN;
    anyhow::ensure!(n > 0, "no frames to write");
    anyhow::ensure!(
        rewards.len() == n,
        "{n} frames but {} rewards",
        rewards.len()
    );
    let (b, scale) = (3usize, scale.max(1));
    let (w, h) = (FRAME_W * scale + 2 * b, FRAME_H * scale + 2 * b);
    crate::checkpoint::write_atomic_with(path, |out| {
        let mut enc = GifEncoder::new_with_speed(out, 10);
        enc.set_repeat(Repeat::Infinite)?;
        for (k, f) in frames.chunks_exact(FRAME_LEN).enumerate() {
            let mut img =
                RgbaImage::from_pixel(w as u32, h as u32, image::Rgba(reward_colour(rewards[k])));
            for y in 0..FRAME_H * scale {
                for x in 0..FRAME_W * scale {
                    let i = (y / scale) * FRAME_W + x / scale;
                    let px = [
                        f[i],
                        f[FRAME_W * FRAME_H + i],
                        f[2 * FRAME_W * FRAME_H + i],
                        255,
                    ];
                    img.put_pixel((b + x) as u32, (b + y) as u32, image::Rgba(px));
                }
            }
            let ms = if k + 1 == n { 1000 } else { 100 };
            enc.encode_frame(Frame::from_parts(
                img,
                0,
                0,
                Delay::from_numer_denom_ms(ms, 1),
            ))?;
        }
        Ok(())
    })
}

/// Writes frames `[N, 3, H, W]` as one PNG grid, each frame upscaled by `scale`.
pub fn save_grid_png(
    frames: &[u8],
    cols: usize,
    scale: usize,
    path: &std::path::Path,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let n = frames.len() / FRAME_LEN;
    anyhow::ensure!(n > 0, "no frames to write");
    let cols = cols.clamp(1, n);
    let rows = n.div_ceil(cols);
    let gap = 2;
    let (cw, ch) = (FRAME_W * scale + gap, FRAME_H * scale + gap);
    let mut img = image::RgbImage::from_pixel(
        (cols * cw + gap) as u32,
        (rows * ch + gap) as u32,
        image::Rgb([40, 40, 40]),
    );
    for (k, f) in frames.chunks_exact(FRAME_LEN).enumerate() {
        let (ox, oy) = ((k % cols) * cw + gap, (k / cols) * ch + gap);
        for y in 0..FRAME_H * scale {
            for x in 0..FRAME_W * scale {
                let i = (y / scale) * FRAME_W + x / scale;
                let px = [f[i], f[FRAME_W * FRAME_H + i], f[2 * FRAME_W * FRAME_H + i]];
                img.put_pixel((ox + x) as u32, (oy + y) as u32, image::Rgb(px));
            }
        }
    }
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
    }
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}
