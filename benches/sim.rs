//! Criterion benches of the grasp world: one bare physics step, one agent step.

use std::sync::Arc;

use criterion::{criterion_group, criterion_main, Criterion};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::GraspWorld;

fn bench(c: &mut Criterion) {
    let sc = Arc::new(SceneSpec::default_scene());
    let mut w = GraspWorld::new(sc.clone(), 1);
    c.bench_function("physics_step (one rapier step of a grasp world)", |b| {
        b.iter(|| w.physics_step())
    });
    // Agent steps alternate direction so the arm keeps moving; no grasp attempt (a_hand < 0),
    // so each step is exactly `steps_per_action` physics steps.
    let mut w = GraspWorld::new(sc.clone(), 1);
    let mut k = 0u32;
    c.bench_function("agent_step (move, no grasp attempt)", |b| {
        b.iter(|| {
            k += 1;
            let a = if (k / 3).is_multiple_of(2) { 0.5 } else { -0.5 };
            let o = w.step([a, -1.0]);
            if o.done {
                w.reset();
            }
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
