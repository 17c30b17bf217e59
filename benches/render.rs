//! Criterion bench of the CPU renderer: one 64x32 frame of the default scene.

use criterion::{criterion_group, criterion_main, Criterion};
use lagrasp::render::{cpu::CpuRenderer, FRAME_LEN};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::VecEnv;

fn bench(c: &mut Criterion) {
    let sc = SceneSpec::default_scene();
    let r = CpuRenderer::new(&sc);
    let env = VecEnv::new(&sc, 1, 1, 1).expect("one env");
    let prims = env.primitives().to_vec();
    let mut frame = vec![0u8; FRAME_LEN];
    c.bench_function("render_frame (cpu, 64x32)", |b| {
        b.iter(|| r.render_frame(&prims, &mut frame))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
