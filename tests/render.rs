//! The CPU camera: every part of the scene is visible in the frame and the batch layout holds.

use lagrasp::render::{cpu::CpuRenderer, Primitive, FRAME_H, FRAME_LEN, FRAME_W};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::VecEnv;

/// Pixels that change when primitive `k` is recoloured: how much of it the camera sees.
fn visible_pixels(r: &CpuRenderer, prims: &[Primitive], k: usize) -> usize {
    let mut a = vec![0u8; FRAME_LEN];
    let mut b = vec![0u8; FRAME_LEN];
    r.render_frame(prims, &mut a);
    let mut p = prims.to_vec();
    p[k].colour = [0.0, 1.0, 0.0];
    r.render_frame(&p, &mut b);
    (0..FRAME_W * FRAME_H)
        .filter(|&i| (0..3).any(|c| a[c * FRAME_W * FRAME_H + i] != b[c * FRAME_W * FRAME_H + i]))
        .count()
}

#[test]
fn arm_fingers_and_glass_are_visible_in_every_start_frame() {
    let sc = SceneSpec::default_scene();
    let r = CpuRenderer::new(&sc);
    let env = VecEnv::new(&sc, 16, 3, 2).unwrap();
    let per = env.primitives_per_env();
    // Shape order (sim::world::build): table, pedestal, arm link, palm, thumb, index, index, glass.
    let names = [
        "table", "pedestal", "arm", "palm", "thumb", "index 1", "index 2", "glass",
    ];
    assert_eq!(per, names.len());
    for e in 0..env.len() {
        let prims = &env.primitives()[e * per..(e + 1) * per];
        for (k, name) in names.iter().enumerate() {
            let n = visible_pixels(&r, prims, k);
            let min = if *name == "glass" { 10 } else { 1 };
            assert!(n >= min, "env {e}: {name} covers only {n} pixels");
        }
    }
}

#[test]
fn batch_rendering_equals_frame_by_frame_rendering() {
    let sc = SceneSpec::default_scene();
    let r = CpuRenderer::new(&sc);
    let env = VecEnv::new(&sc, 7, 5, 2).unwrap();
    let mut batch = Vec::new();
    env.render_cpu(&r, &mut batch);
    assert_eq!(batch.len(), 7 * 3 * 32 * 64);
    let per = env.primitives_per_env();
    let mut one = vec![0u8; FRAME_LEN];
    for e in 0..7 {
        r.render_frame(&env.primitives()[e * per..(e + 1) * per], &mut one);
        assert!(
            one[..] == batch[e * FRAME_LEN..(e + 1) * FRAME_LEN],
            "env {e}"
        );
    }
}
