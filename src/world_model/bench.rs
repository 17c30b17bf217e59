//! `lagrasp bench local-models` and `lagrasp bench itm`: world-model throughput, one JSON object
//! per result (`name`, `per_s`, and the sizes), like `crate::bench`.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde_json::json;

use super::itm::{Itm, NodeId};
use super::local_models::{LocalModels, Query, Transition, PARAMS};
use super::{Latent, WorldModelConfig, LATENT_DIM};
use crate::sim::env_seed;

/// `nodes` fresh local models and `batch` random queries over them (uniform nodes, φ ∈ [0, 2)^16,
/// a ∈ [-1, 1)^2).
pub fn models_and_queries(nodes: usize, batch: usize, seed: u64) -> (LocalModels, Vec<Query>) {
    let cfg = WorldModelConfig::default();
    let mut lm = LocalModels::new(&cfg);
    for s in 0..nodes {
        lm.init_fresh(s as NodeId, Pcg64::seed_from_u64(env_seed(seed, s as u64)));
    }
    let mut rng = Pcg64::seed_from_u64(seed);
    let queries = (0..batch)
        .map(|_| {
            Query::new(
                rng.random_range(0..nodes as NodeId),
                std::array::from_fn(|_| rng.random_range(0.0..2.0)),
                std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            )
        })
        .collect();
    (lm, queries)
}

fn pool(threads: usize) -> anyhow::Result<rayon::ThreadPool> {
    Ok(rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()?)
}

/// Fills the transition buffers of slots `0..slots` with `per_slot` random transitions
/// (φ, φ′ ∈ [0, 2)^16, a, r ∈ [-1, 1)).
pub fn fill_buffers(lm: &mut LocalModels, slots: NodeId, per_slot: usize, rng: &mut Pcg64) {
    for s in 0..slots {
        for _ in 0..per_slot {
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
}

/// Local-model evaluations/s: batches of `batch` queries over `nodes` models on `threads` threads.
pub fn local_models_eval(
    nodes: usize,
    batch: usize,
    threads: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(
        nodes > 0 && batch > 0,
        "--nodes and --batch must be at least 1"
    );
    let (lm, queries) = models_and_queries(nodes, batch, seed);
    let pool = pool(threads)?;
    let mut out = Vec::new();
    let (n, secs) = pool.install(|| {
        for _ in 0..3 {
            lm.evaluate_into(&queries, &mut out);
        }
        let (mut n, t0) = (0u64, Instant::now());
        while t0.elapsed().as_secs_f64() < seconds || n == 0 {
            lm.evaluate_into(&queries, &mut out);
            n += batch as u64;
        }
        (n, t0.elapsed().as_secs_f64())
    });
    // ~ (18·20 + 20·17) multiply-adds per evaluation.
    let macs = 18 * 20 + 20 * 17;
    Ok(json!({
        "name": "local-models-eval",
        "nodes": nodes,
        "batch": batch,
        "threads": threads,
        "per_s": n as f64 / secs,
        "gmac_per_s": n as f64 * macs as f64 / secs * 1e-9,
        "batch_us": secs / (n / batch as u64) as f64 * 1e6,
    }))
}

/// Local-model training: each call trains `nodes` nodes (all of them, as if `nodes`
/// environments touched distinct nodes in one timestep) for the config's 10 steps on minibatches
/// of 16 from full buffers. `per_s` counts optimisation steps (one node, one minibatch).
pub fn local_models_train(
    nodes: usize,
    threads: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(nodes > 0, "--nodes must be at least 1");
    let cfg = WorldModelConfig::default();
    let (mut lm, _) = models_and_queries(nodes, 1, seed);
    let mut rng = Pcg64::seed_from_u64(seed ^ 1);
    fill_buffers(&mut lm, nodes as NodeId, cfg.buffer_size, &mut rng);
    let all: Vec<NodeId> = (0..nodes as NodeId).collect();
    let pool = pool(threads)?;
    let (calls, secs) = pool.install(|| {
        lm.train(&all, cfg.train_steps);
        let (mut calls, t0) = (0u64, Instant::now());
        while t0.elapsed().as_secs_f64() < seconds || calls == 0 {
            lm.train(&all, cfg.train_steps);
            calls += 1;
        }
        (calls, t0.elapsed().as_secs_f64())
    });
    let steps = calls * nodes as u64 * cfg.train_steps as u64;
    Ok(json!({
        "name": "local-models-train",
        "nodes": nodes,
        "minibatch": cfg.minibatch,
        "threads": threads,
        "per_s": steps as f64 / secs,
        "samples_per_s": (steps * cfg.minibatch as u64) as f64 / secs,
        "timestep_ms": secs / calls as f64 * 1e3,
        "params": PARAMS,
    }))
}

/// Nearest-node queries/s (one thread) among `nodes` random 16-D nodes (uniform in [0, 4)^16).
pub fn itm_nearest(nodes: usize, seconds: f64, seed: u64) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(nodes > 0, "--nodes must be at least 1");
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut point = || -> Latent { std::array::from_fn(|_| rng.random_range(0.0..4.0)) };
    let weights: Vec<Latent> = (0..nodes).map(|_| point()).collect();
    let queries: Vec<Latent> = (0..1024).map(|_| point()).collect();
    let itm = Itm::with_nodes(6.0, &weights);
    let (mut n, mut sink, t0) = (0u64, 0u64, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || n == 0 {
        for q in &queries {
            sink =
                sink.wrapping_add(itm.nearest(std::hint::black_box(q)).map_or(0, |x| x.0) as u64);
        }
        n += queries.len() as u64;
    }
    let secs = t0.elapsed().as_secs_f64();
    std::hint::black_box(sink);
    Ok(json!({
        "name": "itm-nearest",
        "nodes": nodes,
        "dim": LATENT_DIM,
        "per_s": n as f64 / secs,
        "us_per_query": secs / n as f64 * 1e6,
    }))
}

/// Local-model evaluations/s of the GPU twin (`shaders/local_models.wgsl`): upload of the
/// queries, one dispatch, readback of the outputs, per batch.
pub fn local_models_eval_gpu(
    ctx: std::sync::Arc<crate::gpu::GpuContext>,
    nodes: usize,
    batch: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    anyhow::ensure!(
        nodes > 0 && batch > 0,
        "--nodes and --batch must be at least 1"
    );
    let (lm, queries) = models_and_queries(nodes, batch, seed);
    let mut g = super::gpu::GpuLocalModels::new(ctx.clone())?;
    g.sync(&lm, &[])?;
    let mut out = Vec::new();
    g.evaluate_into(&queries, &mut out)?;
    let (mut n, t0) = (0u64, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || n == 0 {
        g.evaluate_into(&queries, &mut out)?;
        n += batch as u64;
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(json!({
        "name": "local-models-eval-gpu",
        "nodes": nodes,
        "batch": batch,
        "threads": 1,
        "per_s": n as f64 / secs,
        "batch_us": secs / (n / batch as u64) as f64 * 1e6,
        "adapter": ctx.info.name,
        "software_adapter": ctx.is_software(),
    }))
}
