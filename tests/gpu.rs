//! The GPU path against its CPU twin: batch-rendered frames, device listing and choice.
//!
//! These tests need a wgpu adapter (Mesa's lavapipe is enough). Without one they report
//! themselves skipped, except when `CI=true` or `LAGRASP_REQUIRE_GPU=1`: then a missing adapter
//! fails them, so a broken driver install cannot pass silently.

mod common;

use std::sync::Arc;

use lagrasp::gpu::GpuContext;
use lagrasp::policy::BaselinePolicy;
use lagrasp::render::{cpu::CpuRenderer, gpu::GpuRenderer, Primitive, FRAME_LEN};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::VecEnv;

/// The minibatch of every burn-wgpu learner in these tests and in `.ci/run`'s GPU run (which
/// also has 2 environments, as these do): one set of kernel shapes, the set that
/// `tests/fixtures/lavapipe-autotune.db` holds burn's autotune choices for. cubecl's keys round
/// the batch up to a power of 2, and each new set costs over 30 minutes of tuning on lavapipe
/// (docs/history/2026-12-18-ci-out-of-time.md).
const GPU_LEARNER_BATCH: usize = 8;

/// Held by every test here that runs a burn-wgpu learner, so they run one after another. Where
/// the store lacks a shape (a new burn or cubecl, before the seed is regenerated), the first
/// test tunes it and the others find it, where two at once would tune it twice over (on
/// lavapipe the tuning is LLVM compiling candidates, on the calling thread).
fn burn_learner_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn gpu_required() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
        || std::env::var("LAGRASP_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

/// The process's GPU context (software adapters accepted: these are correctness tests).
fn gpu(test: &str) -> Option<Arc<GpuContext>> {
    match GpuContext::shared(true) {
        Ok(c) => Some(c),
        Err(e) if gpu_required() => panic!("{test}: a GPU adapter is required here: {e:#}"),
        Err(e) => {
            eprintln!("{test}: SKIPPED (no GPU adapter: {e:#})");
            None
        }
    }
}

/// `n` environments after `steps` random-policy steps: a mix of episode phases.
fn env_after(sc: &SceneSpec, n: usize, seed: u64, steps: usize) -> VecEnv {
    let mut env = VecEnv::new(sc, n, seed, 2).unwrap();
    let mut pol = BaselinePolicy::parse("random", n, seed).unwrap();
    let (mut a, mut o) = (Vec::new(), Vec::new());
    for _ in 0..steps {
        pol.act(&env, &mut a);
        env.step(&a, &mut o);
    }
    env
}

struct Diff {
    /// Channel values that differ by more than 1/255.
    over_1: usize,
    max: u8,
    total: usize,
}

fn diff(a: &[u8], b: &[u8]) -> Diff {
    assert_eq!(a.len(), b.len());
    let mut d = Diff {
        over_1: 0,
        max: 0,
        total: a.len(),
    };
    for (x, y) in a.iter().zip(b) {
        let e = x.abs_diff(*y);
        d.max = d.max.max(e);
        d.over_1 += (e > 1) as usize;
    }
    d
}

#[test]
fn gpu_frames_equal_cpu_frames_mid_episode() {
    let Some(ctx) = gpu("gpu_frames_equal_cpu_frames_mid_episode") else {
        return;
    };
    let sc = SceneSpec::default_scene();
    let cpu = CpuRenderer::new(&sc);
    let mut gpu = GpuRenderer::new(ctx, &sc).unwrap();
    let n = 96;
    for (seed, steps) in [(11, 3), (12, 7), (13, 15)] {
        let env = env_after(&sc, n, seed, steps);
        let (mut want, mut got) = (Vec::new(), Vec::new());
        env.render_cpu(&cpu, &mut want);
        gpu.render_batch(env.primitives(), env.primitives_per_env(), &mut got)
            .unwrap();
        assert_eq!(got.len(), n * FRAME_LEN);
        let d = diff(&want, &got);
        let frac = d.over_1 as f64 / d.total as f64;
        eprintln!(
            "seed {seed}, {steps} steps: {} of {} values off by > 1/255 ({:.5}%), max {}",
            d.over_1,
            d.total,
            100.0 * frac,
            d.max
        );
        assert!(
            frac <= 0.005,
            "{:.4}% of values differ by > 1/255",
            100.0 * frac
        );
        assert!(d.max <= 8, "a value differs by {}/255", d.max);
        // The frames are not blank: the comparison means something.
        let distinct: std::collections::HashSet<u8> = got.iter().copied().collect();
        assert!(distinct.len() > 20, "GPU frames look blank");
    }
}

#[test]
fn gpu_buffers_are_reused_across_batch_sizes() {
    let Some(ctx) = gpu("gpu_buffers_are_reused_across_batch_sizes") else {
        return;
    };
    let sc = SceneSpec::default_scene();
    let cpu = CpuRenderer::new(&sc);
    let mut gpu = GpuRenderer::new(ctx, &sc).unwrap();
    let env = env_after(&sc, 70, 21, 4);
    let per = env.primitives_per_env();
    let mut big = Vec::new();
    gpu.render_batch(env.primitives(), per, &mut big).unwrap();
    // A smaller batch after a bigger one, then a single frame: same frames as rendering alone.
    for n in [5usize, 1] {
        let mut small = Vec::new();
        gpu.render_batch(&env.primitives()[..n * per], per, &mut small)
            .unwrap();
        assert_eq!(small.len(), n * FRAME_LEN);
        assert!(small[..] == big[..n * FRAME_LEN], "first {n} frames differ");
        let mut want = vec![0u8; FRAME_LEN];
        cpu.render_frame(&env.primitives()[..per], &mut want);
        assert!(diff(&want, &small[..FRAME_LEN]).max <= 8);
    }
    // Moving a primitive changes the frame: nothing is cached between calls.
    let mut moved: Vec<Primitive> = env.primitives()[..per].to_vec();
    let glass = per - 1;
    moved[glass].center[2] += 0.05;
    let mut after = Vec::new();
    gpu.render_batch(&moved, per, &mut after).unwrap();
    assert!(
        after[..] != big[..FRAME_LEN],
        "moving the glass changed nothing"
    );
}

#[test]
fn too_many_primitives_per_env_is_an_error() {
    let Some(ctx) = gpu("too_many_primitives_per_env_is_an_error") else {
        return;
    };
    let sc = SceneSpec::default_scene();
    let mut gpu = GpuRenderer::new(ctx, &sc).unwrap();
    let prims = vec![Primitive::default(); 33];
    let e = gpu.render(&prims, 33).unwrap_err().to_string();
    assert!(e.contains("primitives per environment"), "{e}");
}

#[test]
fn devices_lists_the_adapter_and_auto_skips_software_ones() {
    let Some(ctx) = gpu("devices_lists_the_adapter_and_auto_skips_software_ones") else {
        return;
    };
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(["devices", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (choice, adapters) = lines.split_last().unwrap();
    assert!(
        adapters.iter().any(|a| a["name"] == ctx.info.name.as_str()),
        "{text}"
    );
    let any_hardware = adapters.iter().any(|a| a["device_type"] != "Cpu");
    if any_hardware {
        assert!(
            choice["auto"].as_str().unwrap().starts_with("gpu"),
            "{text}"
        );
    } else {
        assert_eq!(choice["auto"], "cpu", "{text}");
    }
    if gpu_required() && !any_hardware {
        // CI runs on lavapipe: it must be the adapter found.
        assert!(
            adapters
                .iter()
                .any(|a| a["name"].as_str().unwrap().contains("llvmpipe")),
            "{text}"
        );
    }
}

#[test]
fn gpu_without_software_permission_is_refused_on_llvmpipe() {
    let Some(ctx) = gpu("gpu_without_software_permission_is_refused_on_llvmpipe") else {
        return;
    };
    if !ctx.is_software() {
        return; // a hardware adapter is accepted either way
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(["render", "--device", "gpu", "--envs", "1", "--out"])
        .arg(std::env::temp_dir().join("lagrasp-refused.png"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--allow-software-adapter"), "{err}");
}

#[test]
fn an_unknown_device_is_a_clear_error() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(["render", "--device", "tpu", "--out", "x.png"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("tpu") && err.contains("auto, cpu, gpu"),
        "{err}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(["render", "--out", "x.png"])
        .env("LAGRASP_DEVICE", "quantum")
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("quantum"));
}

#[test]
fn burn_computes_on_the_shared_device() {
    let Some(ctx) = gpu("burn_computes_on_the_shared_device") else {
        return;
    };
    use burn::tensor::Tensor;
    let d = ctx.burn_device().unwrap();
    let t = Tensor::<2>::from_floats([[1.0, 2.0], [3.0, 4.0]], &d);
    let s: f32 = t.clone().matmul(t).sum().into_scalar();
    // [[7, 10], [15, 22]] sums to 54.
    assert_eq!(s, 54.0);
    // The same registration again: a clone, not a second device.
    assert!(ctx.burn_device().is_ok());
}

#[test]
fn gpu_local_models_equal_the_cpu_path() {
    let Some(ctx) = gpu("gpu_local_models_equal_the_cpu_path") else {
        return;
    };
    use lagrasp::world_model::bench::models_and_queries;
    use lagrasp::world_model::gpu::GpuLocalModels;
    use lagrasp::world_model::local_models::Transition;
    let (mut lm, queries) = models_and_queries(300, 5000, 17);
    let mut g = GpuLocalModels::new(ctx).unwrap();
    let check = |lm: &lagrasp::world_model::local_models::LocalModels, g: &mut GpuLocalModels| {
        let want = lm.evaluate(&queries);
        let mut got = Vec::new();
        g.evaluate_into(&queries, &mut got).unwrap();
        assert_eq!(got.len(), want.len());
        let mut worst = 0.0f32;
        for (a, b) in want.iter().zip(&got) {
            for (x, y) in a.iter().zip(b) {
                worst = worst.max((x - y).abs());
            }
        }
        eprintln!("max |GPU - CPU| = {worst:e}");
        assert!(worst <= 1e-5, "max |GPU - CPU| = {worst}");
        // Outputs are not trivially zero.
        assert!(want.iter().flatten().any(|v| v.abs() > 0.1));
    };
    let dirty = lm.take_dirty();
    g.sync(&lm, &dirty).unwrap();
    check(&lm, &mut g);
    // Train a few models: only their rows are re-uploaded, and the GPU follows.
    for s in [3u32, 150, 299] {
        for k in 0..32 {
            let x = k as f32 * 0.05;
            lm.push_transition(
                s,
                Transition {
                    phi: [x; 16],
                    action: [0.5, -0.5],
                    reward: 1.0,
                    next_phi: [x + 0.1; 16],
                },
            );
        }
    }
    lm.train(&[3, 150, 299], 10);
    let dirty = lm.take_dirty();
    assert_eq!(dirty, vec![3, 150, 299]);
    g.sync(&lm, &dirty).unwrap();
    check(&lm, &mut g);
}

/// The GPU learner (burn-wgpu on the shared device) against its CPU twin, the hand-written
/// learner: same seed, same minibatches, same TD errors, losses and updated parameters.
#[test]
fn gpu_learner_equals_the_cpu_learner() {
    let Some(ctx) = gpu("gpu_learner_equals_the_cpu_learner") else {
        return;
    };
    let _one_at_a_time = burn_learner_lock();
    let backend = lagrasp::agent::learner::LearnerBackend::Burn(ctx.burn_device().unwrap());
    let p = common::learner_parity(backend, GPU_LEARNER_BATCH, 2);
    eprintln!("cpu vs burn-wgpu ({}): {p:?}", ctx.info.name);
    p.assert_agrees();
}

/// `train` on the GPU path end to end (frames by the GPU renderer, the learner on burn-wgpu):
/// a short run stopped right after a checkpoint, then resumed, writes every row with finite
/// losses, and its policy loads on both devices (the networks are portable between learners).
#[test]
fn a_short_gpu_run_checkpoints_resumes_and_its_policy_loads_on_both_devices() {
    use lagrasp::config::TrainConfig;
    use lagrasp::gpu::ComputeDevice;
    use lagrasp::train::RunOptions;
    let Some(ctx) = gpu("a_short_gpu_run_checkpoints_resumes_and_its_policy_loads_on_both_devices")
    else {
        return;
    };
    let _one_at_a_time = burn_learner_lock();
    let dir = std::env::temp_dir().join(format!("lagrasp-gpu-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = TrainConfig {
        seed: 3,
        envs: 2,
        episodes: 4,
        batch: GPU_LEARNER_BATCH,
        pixel_buffer: 200,
        latent_buffer: 800,
        ae_updates_per_transition: 0.05,
        latent_updates_per_transition: 0.5,
        learning_starts: 8,
        checkpoint_every: 2,
        eval_every: 2,
        eval_episodes: 2,
        threads: 2,
        ..Default::default()
    };
    let (sc, dev) = (SceneSpec::default_scene(), ComputeDevice::Gpu(ctx));
    let halted = RunOptions {
        halt_after_checkpoint: Some(2),
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &halted).unwrap();
    assert!(dir.join(lagrasp::run_dir::CHECKPOINT_FILE).is_file());
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    let s = lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &resumed).unwrap();
    assert_eq!(s.episodes, 4);
    let rows = |name: &str| -> Vec<Vec<String>> {
        std::fs::read_to_string(dir.join(name))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect()
    };
    let metrics = rows("metrics.csv");
    let mut episodes: Vec<usize> = metrics.iter().map(|r| r[0].parse().unwrap()).collect();
    episodes.sort();
    assert_eq!(episodes, vec![0, 1, 2, 3]);
    let losses = rows("losses.csv");
    assert!(!losses.is_empty());
    // Every loss that was computed (a field is empty in a window without updates) is finite,
    // and the pixel and latent updates ran.
    for r in &losses {
        for v in r.iter().filter(|v| !v.is_empty()) {
            let x: f64 = v.parse().unwrap();
            assert!(x.is_finite(), "{r:?}");
        }
    }
    let last = losses.last().unwrap();
    assert!(
        last[6].parse::<u64>().unwrap() > 0,
        "no pixel update: {last:?}"
    );
    assert!(
        last[7].parse::<u64>().unwrap() > 0,
        "no latent update: {last:?}"
    );
    assert_eq!(rows("eval.csv").len(), 2);
    // The policy: on the GPU learner and on the CPU learner, the same networks.
    let on_gpu = lagrasp::run_dir::load_policy(&dir, &dev).unwrap();
    let on_cpu = lagrasp::run_dir::load_policy(&dir, &ComputeDevice::Cpu).unwrap();
    let phi = vec![[0.5f32; 16]; 2]; // the 2 environments' batch, as `eval` runs it
    let (a, b) = (
        on_gpu.act_mean(&phi).unwrap(),
        on_cpu.act_mean(&phi).unwrap(),
    );
    for (x, y) in a.iter().zip(&b) {
        for k in 0..2 {
            assert!((x[k] - y[k]).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Imagination through the GPU twin of the local models (what `train --device gpu` does, one
/// dispatch per depth level) equals the CPU's rollouts to 1e-5 for the same world model, starts,
/// actor and RNG state: every transition, at every depth, for `static` (full D_max rollouts)
/// and `la`; again after the models trained further and only the changed rows were re-synced.
#[test]
fn gpu_imagination_equals_the_cpu_rollouts() {
    use lagrasp::imagination::{Imagination, ImaginationKind, ImaginedTransition};
    use lagrasp::world_model::gpu::GpuLocalModels;
    use lagrasp::world_model::{Action, Latent, StepInputs, WorldModel, WorldModelConfig};
    use rand::{Rng, SeedableRng};
    let Some(ctx) = gpu("gpu_imagination_equals_the_cpu_rollouts") else {
        return;
    };
    let (n, cfg) = (16, WorldModelConfig::default());
    let mut wm = WorldModel::new(cfg.clone(), 4).unwrap();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(8);
    // A contracting linear latent dynamics: several nodes (φ spread over [0, 1.5)^16), each
    // model trained on enough transitions that LA's gate opens.
    let mut observe = |wm: &mut WorldModel, steps: usize| -> Vec<(u32, Latent)> {
        let mut starts = Vec::new();
        for _ in 0..steps {
            let phi: Vec<Latent> = (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.5)))
                .collect();
            let a: Vec<Action> = (0..n)
                .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
                .collect();
            let next: Vec<Latent> = phi
                .iter()
                .zip(&a)
                .map(|(p, a)| std::array::from_fn(|k| 0.6 * p[k] + 0.2 * a[k % 2] + 0.3))
                .collect();
            let r: Vec<f32> = phi.iter().map(|p| 0.1 * p[0] - 0.05 * p[3]).collect();
            let rep = wm
                .observe(&StepInputs {
                    phi: &phi,
                    action: &a,
                    r_ext: &r,
                    next_phi: &next,
                    terminal: &vec![false; n],
                })
                .unwrap();
            starts = rep.nodes.iter().copied().zip(phi).collect();
        }
        starts
    };
    let actor = |b: &[Latent]| -> Vec<Action> {
        b.iter()
            .map(|p| [(p[0] - 1.0).tanh(), (p[5] - 1.0).tanh()])
            .collect()
    };
    let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| (a - b).abs() <= 1e-5);
    let compare = |a: &[ImaginedTransition], b: &[ImaginedTransition], what: &str| {
        assert_eq!(a.len(), b.len(), "{what}: transitions");
        assert!(!a.is_empty(), "{what}: no rollout to compare");
        for (x, y) in a.iter().zip(b) {
            assert_eq!(
                (x.env, x.depth, x.node, x.terminal),
                (y.env, y.depth, y.node, y.terminal),
                "{what}"
            );
            assert!(close(&x.phi, &y.phi), "{what}: φ {x:?} vs {y:?}");
            assert!(close(&x.next_phi, &y.next_phi), "{what}: φ̂ {x:?} vs {y:?}");
            assert!(close(&x.action, &y.action), "{what}: a {x:?} vs {y:?}");
            assert!(
                (x.reward - y.reward).abs() <= 1e-5,
                "{what}: r̂ {x:?} vs {y:?}"
            );
        }
    };
    let mut gpu_models = GpuLocalModels::new(ctx).unwrap();
    let mut starts = observe(&mut wm, 150);
    assert!(wm.nodes() > 3, "{} nodes", wm.nodes());
    let dirty = wm.take_dirty();
    gpu_models.sync(wm.models(), &dirty).unwrap();
    for round in 0..2 {
        for kind in [ImaginationKind::Static, ImaginationKind::La] {
            let mut on_cpu = Imagination::new(kind, &cfg, n, 11 + round);
            let mut on_gpu = on_cpu.clone();
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let da = on_cpu.rollouts(&wm, &starts, actor, &mut a);
            let db = on_gpu.rollouts_with(
                &wm,
                &starts,
                actor,
                |q, o| gpu_models.evaluate_into(q, o).unwrap(),
                &mut b,
            );
            assert_eq!(da, db, "round {round}, {kind:?}: depths");
            compare(&a, &b, &format!("round {round}, {kind:?}"));
            // Static runs every rollout to D_max; LA's gate stops some of them early (measured
            // at round 0: depths 0 to 7 over the 16 environments, 18 nodes).
            assert!(da.iter().any(|&d| d > 1), "round {round}, {kind:?}: {da:?}");
        }
        // The models train on; only the changed rows go up.
        starts = observe(&mut wm, 10);
        let dirty = wm.take_dirty();
        assert!(!dirty.is_empty());
        gpu_models.sync(wm.models(), &dirty).unwrap();
    }

    // A short LA run's own world model, latents and actor: a CPU run's checkpoint.
    use lagrasp::agent::learner::{Learner, LearnerBackend};
    use lagrasp::config::TrainConfig;
    use lagrasp::gpu::ComputeDevice;
    let dir = std::env::temp_dir().join(format!("lagrasp-gpu-imagine-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = TrainConfig {
        seed: 2,
        envs: 8,
        episodes: 8,
        batch: 16,
        pixel_buffer: 400,
        latent_buffer: 4000,
        ae_updates_per_transition: 0.05,
        latent_updates_per_transition: 1.0,
        learning_starts: 16,
        checkpoint_every: 8,
        eval_every: 0,
        threads: 2,
        ..Default::default()
    };
    assert_eq!(run.variant, ImaginationKind::La);
    let sc = SceneSpec::default_scene();
    lagrasp::train::run(run, &sc, &ComputeDevice::Cpu, &dir, &Default::default()).unwrap();
    let st = lagrasp::run_state::TrainerState::load(&dir.join(lagrasp::run_dir::CHECKPOINT_FILE))
        .unwrap();
    let wm = st.world_model.into_owned();
    let learner =
        Learner::from_state(st.cfg.cacla.clone(), &LearnerBackend::Cpu, st.learner).unwrap();
    let phi = learner.encode(&st.frames).unwrap();
    let starts: Vec<(u32, Latent)> = wm
        .itm()
        .nearest_batch(&phi)
        .iter()
        .zip(&phi)
        .map(|(m, p)| (m.unwrap().0, *p))
        .collect();
    let actor = |b: &[Latent]| learner.act_mean(b).unwrap();
    let mut gpu_models =
        GpuLocalModels::new(gpu("gpu_imagination_equals_the_cpu_rollouts").unwrap()).unwrap();
    gpu_models.sync(wm.models(), &[]).unwrap();
    for kind in [ImaginationKind::Static, ImaginationKind::La] {
        let mut on_cpu = st.imagination.clone().into_owned();
        if kind == ImaginationKind::Static {
            on_cpu = Imagination::new(kind, &st.cfg.world_model, 8, 5);
        }
        let mut on_gpu = on_cpu.clone();
        let (mut a, mut b) = (Vec::new(), Vec::new());
        let da = on_cpu.rollouts(&wm, &starts, actor, &mut a);
        let db = on_gpu.rollouts_with(
            &wm,
            &starts,
            actor,
            |q, o| gpu_models.evaluate_into(q, o).unwrap(),
            &mut b,
        );
        assert_eq!(da, db, "the LA run, {kind:?}: depths");
        if kind == ImaginationKind::Static {
            compare(&a, &b, "the LA run, static");
        } else if !a.is_empty() {
            compare(&a, &b, "the LA run, la");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `reproduce --jobs 2 --device gpu`: two trainings at once in one process on the shared GPU
/// device, each with its share of the cores for its VecEnv (`reproduce::job_threads`), give
/// the same runs as one job at a time (every episode row but its wall time, every loss row).
#[test]
fn gpu_reproduce_jobs_share_the_device_and_the_cores() {
    use lagrasp::gpu::ComputeDevice;
    use lagrasp::reproduce::{job_threads, reproduce, Preset, ReproduceOptions};
    let Some(ctx) = gpu("gpu_reproduce_jobs_share_the_device_and_the_cores") else {
        return;
    };
    let _one_at_a_time = burn_learner_lock();
    let mut preset = Preset {
        episodes: 2,
        seeds: 1,
        fig5_d_max: vec![],
        ..Preset::smoke()
    };
    preset.base.envs = 2;
    preset.base.eval_every = 0;
    preset.base.batch = GPU_LEARNER_BATCH;
    let scene = SceneSpec::embedded(&preset.scene).unwrap();
    let dev = ComputeDevice::Gpu(ctx);
    let base = std::env::temp_dir().join(format!("lagrasp-gpu-jobs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let mut outs = Vec::new();
    for jobs in [2, 1] {
        let out = base.join(format!("jobs{jobs}"));
        let opts = ReproduceOptions {
            jobs,
            verbose: false,
            shard: None,
        };
        let s = reproduce(preset.clone(), &scene, &dev, &out, &opts).unwrap();
        assert_eq!((s.runs, s.started), (3, 3), "{s:?}");
        // Each run's VecEnv threads: the cores divided among the jobs.
        let want = job_threads(0, jobs).unwrap();
        for run in ["none-d7-s1", "static-d7-s1", "la-d7-s1"] {
            let cfg =
                std::fs::read_to_string(out.join("runs").join(run).join("config.toml")).unwrap();
            assert!(
                cfg.lines().any(|l| l == format!("threads = {want}")),
                "{run} with {jobs} jobs: want threads = {want}"
            );
        }
        outs.push(out);
    }
    assert_eq!(job_threads(3, 2), None, "a preset's own `threads` stays");
    let without_wall = |p: std::path::PathBuf| -> Vec<String> {
        let text = std::fs::read_to_string(p).unwrap();
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let wall = header.iter().position(|h| *h == "wall_s");
        lines
            .map(|l| {
                l.split(',')
                    .enumerate()
                    .filter(|(i, _)| Some(*i) != wall)
                    .map(|(_, v)| v)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect()
    };
    for run in ["none-d7-s1", "static-d7-s1", "la-d7-s1"] {
        for file in ["metrics.csv", "losses.csv"] {
            let (a, b) = (
                without_wall(outs[0].join("runs").join(run).join(file)),
                without_wall(outs[1].join("runs").join(run).join(file)),
            );
            assert!(!a.is_empty());
            assert_eq!(a, b, "{run}/{file}: 2 jobs and 1 differ");
        }
    }
    let _ = std::fs::remove_dir_all(&base);
}
