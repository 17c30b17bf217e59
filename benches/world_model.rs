//! Criterion benches of the world model: a batched local-model evaluation (B = 4096 over 1000
//! nodes), one timestep of local-model training (64 touched nodes × 10 steps), one nearest-node
//! query among 1000 16-D ITM nodes. On rayon's global pool (all cores).

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lagrasp::world_model::bench::{fill_buffers, models_and_queries};
use lagrasp::world_model::itm::{Itm, NodeId};
use lagrasp::world_model::{Latent, WorldModelConfig};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn bench(c: &mut Criterion) {
    let cfg = WorldModelConfig::default();
    let mut rng = Pcg64::seed_from_u64(1);
    let (mut lm, queries) = models_and_queries(1000, 4096, 1);
    let mut out = Vec::new();
    let mut g = c.benchmark_group("local_models");
    g.throughput(Throughput::Elements(queries.len() as u64));
    g.bench_function("evaluate B=4096, 1000 nodes", |b| {
        b.iter(|| lm.evaluate_into(&queries, &mut out))
    });
    g.finish();

    fill_buffers(&mut lm, 64, cfg.buffer_size, &mut rng);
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
