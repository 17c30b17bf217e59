//! The resident memory of one environment, measured: the RSS growth of 4,096 grasp worlds
//! (rapier world, draw list, episode record), divided by their count. The source of
//! `memory::ENV_BYTES`.
//!
//! `cargo run --release --example env_memory`

use lagrasp::scene::SceneSpec;

fn main() -> anyhow::Result<()> {
    let scene = SceneSpec::default_scene();
    let n = 4096;
    let before = lagrasp::memory::rss().unwrap_or(0);
    let mut env = lagrasp::sim::VecEnv::new(&scene, n, 1, 1)?;
    // A few steps, so contact graphs and solver buffers exist.
    let mut out = Vec::new();
    for a in [[0.5, -1.0], [0.5, 1.0], [-0.5, 1.0]] {
        env.step(&vec![a; n], &mut out);
    }
    let after = lagrasp::memory::rss().unwrap_or(0);
    let per = after.saturating_sub(before) / n as u64;
    println!(
        "{n} environments: RSS {} -> {}, {} per environment (memory::ENV_BYTES = {})",
        lagrasp::memory::human(before),
        lagrasp::memory::human(after),
        lagrasp::memory::human(per),
        lagrasp::memory::human(lagrasp::memory::ENV_BYTES)
    );
    Ok(())
}
