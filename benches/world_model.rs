//! Criterion benches of the world model: a batched local-model evaluation (B = 4096 over 1000
//! nodes), one timestep of local-model training (64 touched nodes × 10 steps), one nearest-node
//! query among 1000 16-D ITM nodes. On rayon's global pool (all cores).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lagrasp::world_model::itm::{Itm, NodeId};
use lagrasp::world_model::local_models::{LocalModels, Query, Transition};
use lagrasp::world_model::{Latent, WorldModelConfig};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn bench(c: &mut Criterion) {
    let cfg = WorldModelConfig::default();
    let mut rng = Pcg64::seed_from_u64(1);
    let mut lm = LocalModels::new(&cfg);
    for s in 0..1000 {
        lm.init_fresh(s, Pcg64::seed_from_u64(s as u64));
    }
    let queries: Vec<Query> = (0..4096)
        .map(|_| {
            Query::new(
                rng.random_range(0..1000),
                std::array::from_fn(|_| rng.random_range(0.0..2.0)),
                std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            )
        })
        .collect();
    let mut out = Vec::new();
    let mut g = c.benchmark_group("local_models");
    g.throughput(Throughput::Elements(queries.len() as u64));
    g.bench_function("evaluate B=4096, 1000 nodes", |b| {
        b.iter(|| lm.evaluate_into(&queries, &mut out))
    });
    g.finish();

    for s in 0..64 {
        for _ in 0..cfg.buffer_size {
            lm.push_transition(
                s,
                Transition {
                    phi: std::array::from_fn(|_| rng.random_range(0.0..2.0)),
                    action: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
                    reward: rng.random_range(-1.0..1.0),
                    next_phi: std::array::from_fn(|_| rng.random_range(0.0..2.0)),
                },
            );
        }
    }
    let touched: Vec<NodeId> = (0..64).collect();
    c.bench_function(
        "local_models train 64 nodes x 10 steps (minibatch 16)",
        |b| b.iter(|| lm.train(&touched, cfg.train_steps)),
    );

    let nodes: Vec<Latent> = (0..1000)
        .map(|_| std::array::from_fn(|_| rng.random_range(0.0..4.0)))
        .collect();
    let itm = Itm::with_nodes(6.0, &nodes);
    let q: Latent = std::array::from_fn(|_| rng.random_range(0.0..4.0));
    c.bench_function("itm nearest among 1000 16-D nodes", |b| {
        b.iter(|| itm.nearest(std::hint::black_box(&q)))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
