//! `lagrasp bench`: throughput figures, one JSON object per line with `--json`
//! (`name`, `envs`, `threads`, `per_s`, and extra keys per bench).
//!
//! Speed is measured here and in `benches/` (criterion), never in a timed test.

use std::time::Instant;

use serde_json::json;

use crate::policy::BaselinePolicy;
use crate::render::cpu::CpuRenderer;
use crate::scene::SceneSpec;
use crate::sim::VecEnv;
use crate::vector_env::PixelVecEnv;

/// Agent steps/s of a VecEnv of `envs` worlds on `threads` threads under the random policy,
/// and how an agent step compares with the rapier steps inside it.
pub fn physics(
    scene: &SceneSpec,
    envs: usize,
    threads: usize,
    seconds: f64,
    seed: u64,
    schedule: crate::sim::Schedule,
) -> anyhow::Result<serde_json::Value> {
    let (mut env, mut policy) = warmed_env(scene, envs, threads, seed, 0)?;
    env.schedule = schedule;
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    for _ in 0..10 {
        policy.act(&env, &mut actions);
        env.step(&actions, &mut outs);
    }
    for w in env.worlds_mut() {
        w.profile = true;
        w.physics_nanos = 0;
    }
    let steps0: u64 = env.worlds().iter().map(|w| w.physics_steps).sum();
    let (mut agent_steps, t0) = (0u64, Instant::now());
    let mut stepping = 0f64;
    while t0.elapsed().as_secs_f64() < seconds || agent_steps == 0 {
        policy.act(&env, &mut actions);
        let ts = Instant::now();
        env.step(&actions, &mut outs);
        stepping += ts.elapsed().as_secs_f64();
        agent_steps += envs as u64;
    }
    let physics_steps: u64 = env.worlds().iter().map(|w| w.physics_steps).sum::<u64>() - steps0;
    let rapier_s: f64 = env
        .worlds()
        .iter()
        .map(|w| w.physics_nanos as f64 * 1e-9)
        .sum();
    // Work per thread: the stepping wall time times the threads that shared it.
    let agent_thread_s = stepping * threads as f64;
    Ok(json!({
        "name": "physics",
        "schedule": format!("{schedule:?}").to_lowercase(),
        "envs": envs,
        "threads": threads,
        "per_s": agent_steps as f64 / stepping,
        "physics_steps_per_agent_step": physics_steps as f64 / agent_steps as f64,
        "rapier_step_us": rapier_s / physics_steps as f64 * 1e6,
        "agent_step_us_per_thread": agent_thread_s / agent_steps as f64 * 1e6,
        // An agent step's cost over (its physics steps x one bare rapier step), measured in this
        // run; meaningful on 1 thread (on more, it includes waiting for the slowest chunk).
        "agent_over_rapier": agent_thread_s / rapier_s,
    }))
}

/// Agent steps/s of what an agent outside lagrasp gets per step ([`PixelVecEnv::step`]: the
/// physics, then every frame rendered on the CPU, final frames where an episode ended) under
/// the random policy: the Rust side of `python/bench.py`.
pub fn env(
    scene: &SceneSpec,
    envs: usize,
    threads: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    let mut env = PixelVecEnv::new(scene, envs, seed, threads, crate::gpu::ComputeDevice::Cpu)?;
    let mut policy = BaselinePolicy::parse("random", envs, seed)?;
    let mut actions = Vec::new();
    for _ in 0..10 {
        policy.act(env.vec_env(), &mut actions);
        env.step(&actions)?;
    }
    let (mut agent_steps, mut stepping) = (0u64, 0f64);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds || agent_steps == 0 {
        policy.act(env.vec_env(), &mut actions);
        let ts = Instant::now();
        env.step(&actions)?;
        stepping += ts.elapsed().as_secs_f64();
        agent_steps += envs as u64;
    }
    Ok(json!({
        "name": "env",
        "envs": envs,
        "threads": threads,
        "per_s": agent_steps as f64 / stepping,
    }))
}

/// Independent accumulators of [`fma_peak`]: FMA latency (4 cycles) × up to 2 FMA ports = 8
/// chains keep every port busy; 12 give slack and fit the registers (AVX-512 has 32, AVX2 16).
const PEAK_CHAINS: usize = 12;

/// `iters` rounds of a ← a·m + c on `PEAK_CHAINS` registers of the level's width; returns
/// (lanes per register, every lane's final value). Written with intrinsics: LLVM turns the
/// same loop over plain arrays into one serial chain per lane (it may interchange the loops),
/// which measures FMA latency instead of throughput.
fn fma_loop(simd: crate::agent::conv::Simd, iters: u64) -> (usize, Vec<f32>) {
    use crate::agent::conv::Simd;
    let (m, c) = (
        std::hint::black_box(0.999f32),
        std::hint::black_box(1e-4f32),
    );
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        /// One copy of the loop per register width: `$lanes` lanes by the given intrinsics.
        macro_rules! fma_copy {
            ($name:ident, $feat:literal, $lanes:literal, $set1:ident, $fmadd:ident, $store:ident) => {
                #[target_feature(enable = $feat)]
                fn $name(iters: u64, m: f32, c: f32) -> Vec<f32> {
                    let (mv, cv) = ($set1(m), $set1(c));
                    let mut a = [$set1(1.0); PEAK_CHAINS];
                    for _ in 0..iters {
                        for r in a.iter_mut() {
                            *r = $fmadd(*r, mv, cv);
                        }
                    }
                    let mut out = vec![0.0f32; $lanes * PEAK_CHAINS];
                    for (lanes, r) in out.chunks_exact_mut($lanes).zip(a) {
                        // SAFETY: `lanes` holds one register's worth of f32s.
                        unsafe { $store(lanes.as_mut_ptr(), r) };
                    }
                    out
                }
            };
        }
        fma_copy!(
            avx512,
            "avx512f",
            16,
            _mm512_set1_ps,
            _mm512_fmadd_ps,
            _mm512_storeu_ps
        );
        fma_copy!(
            avx2,
            "avx2,fma",
            8,
            _mm256_set1_ps,
            _mm256_fmadd_ps,
            _mm256_storeu_ps
        );
        match simd {
            // SAFETY: `supported` checked that this CPU has the features.
            Simd::Avx512 if simd.supported() => return (16, unsafe { avx512(iters, m, c) }),
            // SAFETY: as above.
            Simd::Avx2 if simd.supported() => return (8, unsafe { avx2(iters, m, c) }),
            _ => {}
        }
    }
    let mut a = [1.0f32; PEAK_CHAINS];
    for _ in 0..iters {
        for r in a.iter_mut() {
            *r = std::hint::black_box(*r * m + c);
        }
    }
    (1, a.to_vec())
}

/// The FP32 FLOP limit of this CPU on `threads` threads: a compute-bound loop of fused
/// multiply-adds compiled for the learner's SIMD level, every thread at once (2 FLOP per FMA).
/// What `learner`'s GFLOP/s compare with.
pub fn fma_peak(threads: usize, seconds: f64) -> anyhow::Result<serde_json::Value> {
    fma_peak_at(crate::agent::conv::Simd::detect(), threads, seconds)
}

/// [`fma_peak`] at the given SIMD level (`learner` measures each level's own peak).
fn fma_peak_at(
    simd: crate::agent::conv::Simd,
    threads: usize,
    seconds: f64,
) -> anyhow::Result<serde_json::Value> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    // Calibrate: rounds per call that take ~10 ms on one thread.
    let mut iters = 1u64 << 14;
    while {
        let t = Instant::now();
        fma_loop(simd, iters);
        t.elapsed().as_secs_f64() < 0.01
    } {
        iters *= 2;
    }
    let t0 = Instant::now();
    let per_thread: Vec<(u64, usize, bool)> = pool.broadcast(|_| {
        let (mut calls, mut lanes, mut fixed_point) = (0u64, 1, true);
        while t0.elapsed().as_secs_f64() < seconds || calls == 0 {
            let (l, out) = fma_loop(simd, iters);
            // a converges to c / (1 − m) = 0.1: no overflow, no denormals, nothing skipped.
            fixed_point &= out.iter().all(|v| (v - 0.1).abs() < 1e-3);
            (lanes, calls) = (l, calls + 1);
        }
        (calls, lanes, fixed_point)
    });
    let wall = t0.elapsed().as_secs_f64();
    anyhow::ensure!(
        per_thread.iter().all(|t| t.2),
        "the FMA loop did not reach its fixed point"
    );
    let flop: f64 = per_thread
        .iter()
        .map(|&(calls, lanes, _)| (calls * iters) as f64 * (2 * PEAK_CHAINS * lanes) as f64)
        .sum();
    Ok(json!({
        "name": "fma-peak",
        "simd": simd.name(),
        "threads": threads,
        "gflop_per_s": flop / wall * 1e-9,
        "gflop_per_s_per_thread": flop / wall * 1e-9 / threads as f64,
    }))
}

/// Frames/s of the CPU renderer over `envs` environments on `threads` threads.
pub fn render_cpu(
    scene: &SceneSpec,
    envs: usize,
    threads: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<serde_json::Value> {
    let (env, _) = warmed_env(scene, envs, threads, seed, 3)?;
    let renderer = CpuRenderer::new(scene);
    let mut frames = Vec::new();
    env.render_cpu(&renderer, &mut frames);
    let (mut n, t0) = (0u64, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || n == 0 {
        env.render_cpu(&renderer, &mut frames);
        n += envs as u64;
    }
    Ok(json!({
        "name": "render-cpu",
        "envs": envs,
        "threads": threads,
        "per_s": n as f64 / t0.elapsed().as_secs_f64(),
    }))
}

/// Frames/s of the GPU batch renderer over `envs` environments: one line with upload + dispatch
/// (frames stay on the GPU; each iteration waits for the GPU to finish), one with readback too.
pub fn render_gpu(
    scene: &SceneSpec,
    ctx: std::sync::Arc<crate::gpu::GpuContext>,
    envs: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<Vec<serde_json::Value>> {
    let threads = crate::sim::threads_or_all(0);
    let (env, _) = warmed_env(scene, envs, threads, seed, 3)?;
    let mut r = crate::render::gpu::GpuRenderer::new(ctx.clone(), scene)?;
    let (prims, per) = (env.primitives(), env.primitives_per_env());
    let mut frames = Vec::new();
    r.render_batch(prims, per, &mut frames)?; // compile, allocate, warm up
    let mut lines = Vec::new();
    for readback in [false, true] {
        let (mut n, t0) = (0u64, Instant::now());
        while t0.elapsed().as_secs_f64() < seconds || n == 0 {
            if readback {
                r.render_batch(prims, per, &mut frames)?;
            } else {
                r.render(prims, per)?;
                ctx.wait()?;
            }
            n += envs as u64;
        }
        lines.push(json!({
            "name": if readback { "render-gpu-readback" } else { "render-gpu" },
            "envs": envs,
            "threads": 1,
            "per_s": n as f64 / t0.elapsed().as_secs_f64(),
            "adapter": ctx.info.name,
            "software_adapter": ctx.is_software(),
        }));
    }
    Ok(lines)
}

/// A VecEnv of `envs` worlds and its random policy, after `steps` random steps (warm caches,
/// allocations, and a mix of episode phases).
fn warmed_env(
    scene: &SceneSpec,
    envs: usize,
    threads: usize,
    seed: u64,
    steps: usize,
) -> anyhow::Result<(VecEnv, BaselinePolicy)> {
    let mut env = VecEnv::new(scene, envs, seed, threads)?;
    let mut policy = BaselinePolicy::parse("random", envs, seed)?;
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    for _ in 0..steps {
        policy.act(&env, &mut actions);
        env.step(&actions, &mut outs);
    }
    Ok((env, policy))
}

/// Windows `bench learner` splits its measurement into.
const LEARNER_WINDOWS: usize = 5;

/// Learner updates/s on `device`: Eq. 5 (encoder, decoder, critic) at batch `batch` on real
/// frames (`learner-ae`), and the latent critic + CACLA actor step (`learner-latent`). On the CPU
/// the same two lines follow for burn's `flex` backend (`learner-ae-burn-flex`, ...) with the
/// hand-written learner's speed-up over it, measured in the same run. Each line also has the
/// ms per update of each of [`LEARNER_WINDOWS`] equal windows, and the fastest of them. On the
/// CPU a `learner-ae-simd` line per SIMD level this CPU has follows ([`learner_levels`]), so
/// that one run shows which level is the fastest here.
///
/// With `pool` > 0 every Eq. 5 update draws its s and s′ (uniformly, sliced in place as `train`
/// does) from a buffer of `pool` frames, as large as a replay buffer, instead of using the same
/// `batch` frames each time: what the update costs when its frames come from memory that the
/// cache does not hold.
pub fn learner(
    scene: &SceneSpec,
    device: &crate::gpu::ComputeDevice,
    batch: usize,
    seconds: f64,
    seed: u64,
    pool: usize,
) -> anyhow::Result<Vec<serde_json::Value>> {
    use crate::agent::cacla::{CaclaConfig, Frames, LatentBatch, PixelBatch};
    use crate::agent::learner::{Learner, LearnerBackend};
    use crate::render::FRAME_LEN;
    use rand::{Rng, SeedableRng};
    let threads = crate::sim::threads_or_all(0);
    let (env, _) = warmed_env(scene, batch, threads, seed, 3)?;
    let mut frames = Vec::new();
    env.render_cpu(&CpuRenderer::new(scene), &mut frames);
    let mut backends = vec![("", LearnerBackend::for_device(device)?)];
    if matches!(device, crate::gpu::ComputeDevice::Cpu) {
        backends.push((
            "-burn-flex",
            LearnerBackend::Burn(burn::tensor::Device::flex()),
        ));
    }
    let (a, r, t, w) = (
        vec![[0.1f32, -0.2]; batch],
        vec![0.5f32; batch],
        vec![false; batch],
        vec![1.0f32; batch],
    );
    // The pool: the rendered frames over and over (the update's speed does not depend on the
    // pixels' values, only on where they are).
    let pool_frames: Vec<u8> = (0..pool)
        .flat_map(|i| {
            frames[(i % batch) * FRAME_LEN..][..FRAME_LEN]
                .iter()
                .copied()
        })
        .collect();
    let mut draw = rand_pcg::Pcg64::seed_from_u64(seed ^ 0x9001);
    let mut drawn = |k: usize| -> Vec<&[u8]> {
        (0..k)
            .map(|_| &pool_frames[draw.random_range(0..pool) * FRAME_LEN..][..FRAME_LEN])
            .collect()
    };
    let flop = crate::agent::cpu_learner::pixel_update_flop(batch);
    let mut lines: Vec<serde_json::Value> = Vec::new();
    for (suffix, backend) in backends {
        let mut l = Learner::new(CaclaConfig::default(), &backend, seed)?;
        let phi = l.encode(&frames)?;
        let lb = LatentBatch {
            phi: &phi,
            phi_next: &phi,
            a: &a,
            r: &r,
            terminal: &t,
            weight: &w,
        };
        for (name, ae) in [("learner-ae", true), ("learner-latent", false)] {
            let mut step = |l: &mut Learner| -> anyhow::Result<()> {
                if ae {
                    let each = (pool > 0).then(|| (drawn(batch), drawn(batch)));
                    let (s, s_next) = match &each {
                        Some((s, s_next)) => (Frames::Each(s), Frames::Each(s_next)),
                        None => (Frames::Packed(&frames), Frames::Packed(&frames)),
                    };
                    l.pixel_update(&PixelBatch {
                        s,
                        s_next,
                        a: &a,
                        r: &r,
                        terminal: &t,
                        weight: &w,
                    })?;
                } else {
                    l.latent_update(&lb)?;
                }
                l.update_target();
                Ok(())
            };
            step(&mut l)?; // warm up
                           // Five equal windows: the mean over all of them, and the fastest window's ms per
                           // update, which a shared machine's load disturbs least.
            let (mut n, t0) = (0u64, Instant::now());
            let mut windows = Vec::new();
            for w in 1..=LEARNER_WINDOWS {
                let (n0, tw) = (n, Instant::now());
                while t0.elapsed().as_secs_f64() < seconds * w as f64 / LEARNER_WINDOWS as f64
                    || n == n0
                {
                    step(&mut l)?;
                    n += 1;
                }
                windows.push(tw.elapsed().as_secs_f64() / (n - n0) as f64 * 1e3);
            }
            let secs = t0.elapsed().as_secs_f64();
            let fastest = windows.iter().copied().fold(f64::INFINITY, f64::min);
            let mut line = json!({
                "name": format!("{name}{suffix}"),
                "batch": batch,
                "threads": threads,
                "device": device.describe(),
                "learner": l.describe(),
                "per_s": n as f64 / secs,
                "ms_per_update": secs / n as f64 * 1e3,
                "ms_per_update_windows": windows,
                "ms_per_update_fastest_window": fastest,
                "frame_pool": pool,
            });
            if ae {
                line["gflop_per_update"] = json!(flop / 1e9);
                line["gflop_s"] = json!(flop * n as f64 / secs / 1e9);
            }
            lines.push(line);
        }
    }
    if matches!(device, crate::gpu::ComputeDevice::Cpu) {
        lines.extend(learner_levels(
            &frames, &a, &r, &t, &w, seconds, seed, threads,
        )?);
    }
    // Speed-up of the hand-written learner over burn-flex, from this run's own lines.
    if lines.len() >= 4 {
        for k in 0..2 {
            let ratio = lines[k + 2]["ms_per_update"].as_f64().unwrap_or(f64::NAN)
                / lines[k]["ms_per_update"].as_f64().unwrap_or(f64::NAN);
            lines[k]["speedup_over_burn_flex"] = json!(ratio);
        }
    }
    Ok(lines)
}

/// `bench learner`'s line per SIMD level this CPU has (`learner-ae-simd`): the Eq. 5 update of
/// the hand-written learner with every kernel at that level, the levels taking turns window by
/// window in one run (so a shared machine's load hits them alike), with its GFLOP/s as a share
/// of the level's own FMA peak ([`fma_peak`]'s loop on the learner's threads, 1 s per level;
/// `null` at the portable level, which has no FMA).
/// `default` marks the level the learner picks ([`Simd::detect`](crate::agent::conv::Simd)).
#[allow(clippy::too_many_arguments)]
fn learner_levels(
    frames: &[u8],
    a: &[[f32; 2]],
    r: &[f32],
    t: &[bool],
    w: &[f32],
    seconds: f64,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<serde_json::Value>> {
    use crate::agent::cacla::{CaclaConfig, Frames, PixelBatch};
    use crate::agent::conv::Simd;
    use crate::agent::learner::{Learner, LearnerBackend};
    let default = Simd::detect();
    let levels: Vec<Simd> = [Simd::Avx512, Simd::Avx2, Simd::Portable]
        .into_iter()
        .filter(|s| s.supported())
        .collect();
    let batch = a.len();
    let flop = crate::agent::cpu_learner::pixel_update_flop(batch);
    let mut learners = Vec::new();
    for &simd in &levels {
        let mut l = Learner::new(CaclaConfig::default(), &LearnerBackend::Cpu, seed)?;
        if let Learner::Cpu(c) = &mut l {
            c.simd = simd;
        }
        learners.push(l);
    }
    let step = |l: &mut Learner| -> anyhow::Result<()> {
        l.pixel_update(&PixelBatch {
            s: Frames::Packed(frames),
            s_next: Frames::Packed(frames),
            a,
            r,
            terminal: t,
            weight: w,
        })?;
        l.update_target();
        Ok(())
    };
    for l in learners.iter_mut() {
        step(l)?; // warm up
    }
    // (updates, seconds, each window's ms per update) per level.
    let mut runs = vec![(0u64, 0.0f64, Vec::new()); levels.len()];
    let window = seconds / LEARNER_WINDOWS as f64;
    for _ in 0..LEARNER_WINDOWS {
        for (l, run) in learners.iter_mut().zip(runs.iter_mut()) {
            let (mut n, t0) = (0u64, Instant::now());
            while t0.elapsed().as_secs_f64() < window || n == 0 {
                step(l)?;
                n += 1;
            }
            let secs = t0.elapsed().as_secs_f64();
            run.0 += n;
            run.1 += secs;
            run.2.push(secs / n as f64 * 1e3);
        }
    }
    let mut lines = Vec::new();
    for (&simd, (n, secs, windows)) in levels.iter().zip(runs) {
        let gflop_s = flop * n as f64 / secs / 1e9;
        // The portable level has no FMA, and its loop in `fma_loop` measures latency, not a peak.
        let peak = if simd == Simd::Portable {
            None
        } else {
            fma_peak_at(simd, threads, 1.0)?["gflop_per_s"].as_f64()
        };
        lines.push(json!({
            "name": "learner-ae-simd",
            "simd": simd.name(),
            "default": simd == default,
            "batch": batch,
            "threads": threads,
            "ms_per_update": secs / n as f64 * 1e3,
            "ms_per_update_windows": windows.clone(),
            "ms_per_update_fastest_window": windows.iter().copied().fold(f64::INFINITY, f64::min),
            "gflop_s": gflop_s,
            "fma_peak_gflop_s": peak,
            "share_of_fma_peak": peak.map(|p| gflop_s / p),
        }));
    }
    Ok(lines)
}

/// End-to-end environment steps/s of Algorithm 2 (`lagrasp train`'s loop) at the configured
/// update ratios in a steady state, with the time per lockstep of each stage
/// (`Trainer::stages`): from the checkpoint of the run in `from`, or after a fill that brings
/// B_pixel to its capacity (at 8 environments and the default 60K, 7.5K locksteps).
pub fn train(
    scene: &SceneSpec,
    device: &crate::gpu::ComputeDevice,
    cfg: crate::config::TrainConfig,
    seconds: f64,
    from: Option<&std::path::Path>,
) -> anyhow::Result<serde_json::Value> {
    let t_fill = Instant::now();
    let mut t = match from {
        // A run's own state: its buffers, map, local models and networks as its checkpoint
        // left them, on its own scene and config.
        Some(dir) => {
            let scene = SceneSpec::load(&dir.join(crate::run_dir::SCENE_FILE))?;
            let ckpt = dir.join(crate::run_dir::CHECKPOINT_FILE);
            crate::train::Trainer::resume(&ckpt, &scene, device, None)?
        }
        // Fill: uniform random actions, no network update and no imagination, until B_pixel
        // is full (the world model trains as always), so the measurement sees full buffers,
        // not those of a run's first seconds. The encoder does not train in the fill, so the
        // ITM stays small; `--from` measures a real run's map.
        None => {
            let fill_cfg = crate::config::TrainConfig {
                ae_updates_per_transition: 0.0,
                latent_updates_per_transition: 0.0,
                random_steps: u64::MAX,
                imagination_starts: u64::MAX,
                ..cfg.clone()
            };
            let mut t = crate::train::Trainer::new(fill_cfg, scene, device)?;
            while t.pixel_len() < cfg.pixel_buffer {
                t.step()?;
            }
            // Measure at the run's own ratios, acting with the actor, imagining as configured.
            t.cfg.ae_updates_per_transition = cfg.ae_updates_per_transition;
            t.cfg.latent_updates_per_transition = cfg.latent_updates_per_transition;
            t.cfg.random_steps = 0;
            t.cfg.imagination_starts = 0;
            t
        }
    };
    let fill_s = t_fill.elapsed().as_secs_f64();
    let fill_steps = t.env_steps;
    let cfg = t.cfg.clone();
    for _ in 0..2 {
        t.step()?;
    }
    t.stages = Default::default();
    let (s0, t0) = (t.env_steps, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || t.env_steps == s0 {
        t.step()?;
    }
    let secs = t0.elapsed().as_secs_f64();
    let st = t.stages;
    let per_step = |x: f64| 1e3 * x / ((t.env_steps - s0) as f64 / cfg.envs as f64);
    Ok(json!({
        "name": "train",
        "envs": cfg.envs,
        // `threads` limits the VecEnv's pool (physics and CPU rendering) only; the learner and
        // the local models run on rayon's global pool, every core.
        "vecenv_threads": cfg.threads,
        "learner_threads": rayon::current_num_threads(),
        "variant": cfg.variant,
        "observation": cfg.observation.name(),
        "device": device.describe(),
        "ae_updates_per_transition": cfg.ae_updates_per_transition,
        "latent_updates_per_transition": cfg.latent_updates_per_transition,
        "from": from.map(|d| d.display().to_string()),
        "start_env_steps": fill_steps,
        "start_s": fill_s,
        "b_pixel": t.pixel_len(),
        "b_latent": t.latent_len(),
        "itm_nodes": t.world_model.nodes(),
        "per_s": (t.env_steps - s0) as f64 / secs,
        // Milliseconds per lockstep of all N environments, by stage.
        "ms_per_lockstep": {
            "physics": per_step(st.physics),
            "render": per_step(st.render),
            "encode": per_step(st.encode),
            "world_model": per_step(st.world_model),
            "replay": per_step(st.replay),
            "imagination": per_step(st.imagination),
            "learner": per_step(st.learner),
        },
    }))
}
