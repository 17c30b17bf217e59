//! The CPU reference renderer: one ray per pixel against each environment's primitives.
//!
//! For each primitive, in order, the rays of the pixels inside its screen rectangle
//! ([`Camera::screen_rect`]) are moved into the primitive's local frame and intersected
//! analytically; a pixel keeps the nearest hit (strictly nearer wins, so ties go to the earlier
//! primitive). Then each pixel is shaded with Lambert's law, or gets the background colour.
//! Everything is f32 and written as straight-line math on plain arrays so the WGSL twin
//! (`shaders/render.wgsl`) can follow it line by line.

use glam::Vec3;
use rayon::prelude::*;

use super::{
    to_u8, Camera, Light, Primitive, FRAME_H, FRAME_LEN, FRAME_W, KIND_BOX, KIND_CAPSULE,
    KIND_CYLINDER, KIND_SPHERE,
};
use crate::scene::SceneSpec;

const NO_HIT: f32 = f32::INFINITY;
/// Parallel rays (|d_i| below this) are handled without division.
const EPS_DIR: f32 = 1e-9;

/// Renders frames of many environments on the CPU, in parallel over environments.
#[derive(Clone, Debug)]
pub struct CpuRenderer {
    pub camera: Camera,
    pub light: Light,
    /// World-space ray direction of each pixel, row-major.
    dirs: Vec<Vec3>,
}

/// Per-frame scratch buffers (depth and world normal of the nearest hit, and its primitive).
struct Scratch {
    depth: Vec<f32>,
    normal: Vec<Vec3>,
    prim: Vec<u16>,
}

impl Scratch {
    fn new() -> Self {
        let n = FRAME_W * FRAME_H;
        Self {
            depth: vec![NO_HIT; n],
            normal: vec![Vec3::ZERO; n],
            prim: vec![u16::MAX; n],
        }
    }
}

impl CpuRenderer {
    pub fn new(scene: &SceneSpec) -> Self {
        let camera = Camera::from_scene(scene);
        let mut dirs = Vec::with_capacity(FRAME_W * FRAME_H);
        for y in 0..FRAME_H {
            for x in 0..FRAME_W {
                dirs.push(camera.ray_dir(x, y));
            }
        }
        Self {
            light: Light::from_scene(scene),
            camera,
            dirs,
        }
    }

    /// Renders one frame `[3, H, W]` into `out` (length [`FRAME_LEN`]).
    pub fn render_frame(&self, prims: &[Primitive], out: &mut [u8]) {
        let mut s = Scratch::new();
        self.render_into(prims, out, &mut s);
    }

    /// Renders `prims.len() / per_env` environments, `per_env` primitives each, into the
    /// `[N, 3, H, W]` buffer `out`, in parallel over environments on the current rayon pool.
    pub fn render_batch(&self, prims: &[Primitive], per_env: usize, out: &mut [u8]) {
        assert!(per_env > 0 && prims.len().is_multiple_of(per_env));
        let n = prims.len() / per_env;
        assert_eq!(
            out.len(),
            n * FRAME_LEN,
            "output buffer must be [N, 3, 32, 64]"
        );
        let chunk = n.div_ceil(rayon::current_num_threads().max(1)).max(1);
        out.par_chunks_mut(chunk * FRAME_LEN)
            .zip(prims.par_chunks(chunk * per_env))
            .for_each(|(frames, prims)| {
                let mut s = Scratch::new();
                for (f, p) in frames
                    .chunks_exact_mut(FRAME_LEN)
                    .zip(prims.chunks(per_env))
                {
                    self.render_into(p, f, &mut s);
                }
            });
    }

    fn render_into(&self, prims: &[Primitive], out: &mut [u8], s: &mut Scratch) {
        assert_eq!(out.len(), FRAME_LEN);
        s.depth.fill(NO_HIT);
        s.prim.fill(u16::MAX);
        let eye = self.camera.eye;
        for (k, p) in prims.iter().enumerate() {
            let [x0, x1, y0, y1] = self.camera.screen_rect(p);
            let (ax, ay, az) = (
                Vec3::from(p.axis_x),
                Vec3::from(p.axis_y),
                Vec3::from(p.axis_z),
            );
            let rel = eye - Vec3::from(p.center);
            // The ray origin in the primitive's frame is the same for every pixel.
            let o = Vec3::new(ax.dot(rel), ay.dot(rel), az.dot(rel));
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = y * FRAME_W + x;
                    let dw = self.dirs[i];
                    let d = Vec3::new(ax.dot(dw), ay.dot(dw), az.dot(dw));
                    let (t, n) = intersect(p, o, d);
                    if t < s.depth[i] {
                        s.depth[i] = t;
                        s.prim[i] = k as u16;
                        s.normal[i] = ax * n.x + ay * n.y + az * n.z;
                    }
                }
            }
        }
        let plane = FRAME_W * FRAME_H;
        for i in 0..plane {
            let rgb = if s.prim[i] == u16::MAX {
                self.light.background
            } else {
                let p = &prims[s.prim[i] as usize];
                shade(p.colour, s.normal[i], self.dirs[i], &self.light)
            };
            out[i] = to_u8(rgb[0]);
            out[plane + i] = to_u8(rgb[1]);
            out[2 * plane + i] = to_u8(rgb[2]);
        }
    }
}

/// Lambert shading of a hit with world normal `n` seen along ray direction `d`.
#[inline]
pub fn shade(albedo: [f32; 3], n: Vec3, d: Vec3, light: &Light) -> [f32; 3] {
    // Face the normal towards the camera (it already does for hits from outside).
    let n = if n.dot(d) > 0.0 { -n } else { n };
    let k = light.ambient + light.diffuse * n.dot(light.dir).max(0.0);
    [albedo[0] * k, albedo[1] * k, albedo[2] * k]
}

/// Nearest hit `t > 0` of the ray `o + t d` (primitive-local frame) and its local unit normal;
/// `t = inf` for a miss.
#[inline]
pub fn intersect(p: &Primitive, o: Vec3, d: Vec3) -> (f32, Vec3) {
    match p.kind {
        KIND_BOX => ray_box(o, d, Vec3::new(p.half_x, p.half_y, p.half_z)),
        KIND_SPHERE => ray_sphere(o, d, p.half_x),
        KIND_CYLINDER => ray_cylinder(o, d, p.half_x, p.half_y),
        KIND_CAPSULE => ray_capsule(o, d, p.half_x, p.half_y),
        _ => (NO_HIT, Vec3::ZERO),
    }
}

/// Slab test against the box `[-h, h]`; the normal is that of the slab entered last.
#[inline]
pub fn ray_box(o: Vec3, d: Vec3, h: Vec3) -> (f32, Vec3) {
    let (oa, da, ha) = (o.to_array(), d.to_array(), h.to_array());
    let mut t_near = f32::MIN;
    let mut t_far = f32::MAX;
    let mut axis = 0usize;
    let mut sign = 1.0f32;
    for i in 0..3 {
        if da[i].abs() < EPS_DIR {
            if oa[i].abs() > ha[i] {
                return (NO_HIT, Vec3::ZERO);
            }
            continue;
        }
        let inv = 1.0 / da[i];
        let mut t0 = (-ha[i] - oa[i]) * inv;
        let mut t1 = (ha[i] - oa[i]) * inv;
        let mut s = -1.0;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
            s = 1.0;
        }
        if t0 > t_near {
            t_near = t0;
            axis = i;
            sign = s;
        }
        t_far = t_far.min(t1);
    }
    if t_near > t_far || t_near <= 0.0 {
        return (NO_HIT, Vec3::ZERO);
    }
    let mut n = [0.0f32; 3];
    n[axis] = sign;
    (t_near, Vec3::from(n))
}

#[inline]
pub fn ray_sphere(o: Vec3, d: Vec3, r: f32) -> (f32, Vec3) {
    let b = o.dot(d);
    let c = o.dot(o) - r * r;
    let disc = b * b - c;
    if disc < 0.0 {
        return (NO_HIT, Vec3::ZERO);
    }
    let t = -b - disc.sqrt();
    if t <= 0.0 {
        return (NO_HIT, Vec3::ZERO);
    }
    (t, (o + d * t) / r)
}

/// Capped cylinder along y: radius `r`, half height `h`.
#[inline]
pub fn ray_cylinder(o: Vec3, d: Vec3, r: f32, h: f32) -> (f32, Vec3) {
    let mut best = (NO_HIT, Vec3::ZERO);
    let a = d.x * d.x + d.z * d.z;
    if a > EPS_DIR {
        let b = o.x * d.x + o.z * d.z;
        let c = o.x * o.x + o.z * o.z - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let y = o.y + t * d.y;
            if t > 0.0 && y.abs() <= h {
                best = (t, Vec3::new((o.x + t * d.x) / r, 0.0, (o.z + t * d.z) / r));
            }
        }
    }
    if d.y.abs() > EPS_DIR {
        let cap = if o.y > 0.0 { h } else { -h };
        let t = (cap - o.y) / d.y;
        let (x, z) = (o.x + t * d.x, o.z + t * d.z);
        if t > 0.0 && x * x + z * z <= r * r && t < best.0 {
            best = (t, Vec3::new(0.0, cap.signum(), 0.0));
        }
    }
    best
}

/// Capsule along y: segment `[-h, h]`, radius `r`.
#[inline]
pub fn ray_capsule(o: Vec3, d: Vec3, r: f32, h: f32) -> (f32, Vec3) {
    let mut best = (NO_HIT, Vec3::ZERO);
    let a = d.x * d.x + d.z * d.z;
    if a > EPS_DIR {
        let b = o.x * d.x + o.z * d.z;
        let c = o.x * o.x + o.z * o.z - r * r;
        let disc = b * b - a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let y = o.y + t * d.y;
            if t > 0.0 && y.abs() <= h {
                best = (t, Vec3::new((o.x + t * d.x) / r, 0.0, (o.z + t * d.z) / r));
            }
        }
    }
    for cy in [-h, h] {
        let oc = o - Vec3::new(0.0, cy, 0.0);
        let (t, n) = ray_sphere(oc, d, r);
        if t < best.0 {
            best = (t, n);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_hit_from_front() {
        let (t, n) = ray_box(Vec3::new(0.0, 0.0, -5.0), Vec3::Z, Vec3::ONE);
        assert!((t - 4.0).abs() < 1e-6);
        assert_eq!(n, Vec3::new(0.0, 0.0, -1.0));
        let (t, _) = ray_box(Vec3::new(3.0, 0.0, -5.0), Vec3::Z, Vec3::ONE);
        assert!(t.is_infinite());
    }

    #[test]
    fn sphere_and_capsule_hits() {
        let (t, n) = ray_sphere(Vec3::new(0.0, 0.0, -5.0), Vec3::Z, 1.0);
        assert!((t - 4.0).abs() < 1e-6 && (n.z + 1.0).abs() < 1e-6);
        // Capsule end cap: straight down onto the top sphere.
        let (t, n) = ray_capsule(Vec3::new(0.0, 5.0, 0.0), -Vec3::Y, 0.5, 1.0);
        assert!((t - 3.5).abs() < 1e-6 && (n.y - 1.0).abs() < 1e-6);
        // Capsule side.
        let (t, _) = ray_capsule(Vec3::new(-5.0, 0.3, 0.0), Vec3::X, 0.5, 1.0);
        assert!((t - 4.5).abs() < 1e-6);
    }

    #[test]
    fn cylinder_side_and_cap() {
        let (t, n) = ray_cylinder(Vec3::new(-5.0, 0.0, 0.0), Vec3::X, 1.0, 2.0);
        assert!((t - 4.0).abs() < 1e-6 && (n.x + 1.0).abs() < 1e-6);
        let (t, n) = ray_cylinder(Vec3::new(0.2, 5.0, 0.0), -Vec3::Y, 1.0, 2.0);
        assert!((t - 3.0).abs() < 1e-6 && (n.y - 1.0).abs() < 1e-6);
        let (t, _) = ray_cylinder(Vec3::new(-5.0, 2.5, 0.0), Vec3::X, 1.0, 2.0);
        assert!(t.is_infinite());
    }
}
