//! Training end to end on the CPU: a short run writes its files with finite losses.

use lagrasp::config::TrainConfig;
use lagrasp::gpu::ComputeDevice;
use lagrasp::imagination::ImaginationKind;
use lagrasp::run_dir::CHECKPOINT_FILE;
use lagrasp::scene::SceneSpec;
use lagrasp::train::RunOptions;

/// A small, fast configuration: the paper's networks and world model, fewer pixel updates.
pub fn small_config(seed: u64) -> TrainConfig {
    TrainConfig {
        seed,
        envs: 4,
        episodes: 8,
        batch: 16,
        pixel_buffer: 400,
        latent_buffer: 4000,
        ae_updates_per_transition: 0.05,
        latent_updates_per_transition: 1.0,
        learning_starts: 16,
        checkpoint_every: 4,
        eval_every: 4,
        eval_episodes: 4,
        threads: 2,
        ..Default::default()
    }
}

fn read_csv(path: &std::path::Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn a_short_cpu_run_writes_metrics_and_finite_losses() {
    let dir = std::env::temp_dir().join(format!("lagrasp-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = small_config(3);
    let s = lagrasp::train::run(
        cfg.clone(),
        &SceneSpec::default_scene(),
        &ComputeDevice::Cpu,
        &dir,
        &RunOptions::default(),
    )
    .unwrap();
    assert!(
        dir.join(CHECKPOINT_FILE).is_file(),
        "no checkpoint at the end"
    );
    assert_eq!(s.episodes, 8);
    assert!(s.env_steps >= 8, "{s:?}");
    // eval.csv's last row (evaluations after 4 and 8 episodes).
    let evals = read_csv(&dir.join("eval.csv"));
    assert_eq!(evals.len(), 2, "{evals:?}");
    let last = evals.last().unwrap();
    assert_eq!(s.greedy_success_rate, Some(last[2].parse().unwrap()));
    assert_eq!(s.greedy_mean_return, Some(last[4].parse().unwrap()));
    let back = TrainConfig::load(&dir.join("config.toml")).unwrap();
    assert_eq!(
        back.beta_anneal_episodes, 8,
        "β's horizon is the first target"
    );
    assert_eq!(back, cfg.clone().resolved());
    let header = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert_eq!(
        header.lines().next(),
        Some(lagrasp::run_dir::METRICS_HEADER)
    );
    let rows = read_csv(&dir.join("metrics.csv"));
    assert_eq!(rows.len(), 8);
    let d_max = cfg.world_model.d_max as u64;
    for r in &rows {
        assert_eq!(r.len(), 12);
        // LA's rollouts: a capped one has D_max imagined steps, any other 1..D_max-1.
        let [imagined, rollouts, capped] = [7, 10, 11].map(|k| r[k].parse::<u64>().unwrap());
        assert!(
            capped <= rollouts
                && imagined >= d_max * capped + (rollouts - capped)
                && imagined <= d_max * capped + (d_max - 1) * (rollouts - capped),
            "{r:?}"
        );
        let steps: u32 = r[6].parse().unwrap();
        assert!((1..=50).contains(&steps));
        let ret: f32 = r[2].parse().unwrap();
        assert!([-10.0, 0.0, 10.0].contains(&ret), "ext return {ret}");
        let r_int: f32 = r[3].parse().unwrap();
        assert!(
            r_int.is_finite() && r_int.abs() <= steps as f32,
            "r_int sum {r_int}"
        );
    }
    let losses = read_csv(&dir.join("losses.csv"));
    assert!(!losses.is_empty());
    let last = losses.last().unwrap();
    let ae_updates: u64 = last[6].parse().unwrap();
    let latent_updates: u64 = last[7].parse().unwrap();
    assert!(ae_updates > 0 && latent_updates > 0, "{last:?}");
    // Each row holds the means since the previous row: the four losses (empty where that
    // window had no update of the kind), then φ's live share in [0, 1], its spread and its
    // relative spread, and the ITM's threshold at the row's step; then `latent_low` (0 or 1);
    // last, `critic_live`, a share of the critic's 20 hidden units.
    let mut with_losses = 0;
    for r in &losses {
        assert_eq!(r.len(), 17, "{r:?}");
        assert!(r[15] == "0" || r[15] == "1", "{r:?}");
        let c: f32 = r[16].parse().unwrap();
        assert!((0.0..=1.0).contains(&c), "critic_live {c}");
        for v in r[2..6].iter().filter(|v| !v.is_empty()) {
            let x: f32 = v.parse().unwrap();
            assert!(x.is_finite() && x >= 0.0, "loss {x}");
        }
        with_losses += r[2..6].iter().all(|v| !v.is_empty()) as usize;
        let live: f32 = r[8].parse().unwrap();
        let spread: f32 = r[9].parse().unwrap();
        let cv: f32 = r[10].parse().unwrap();
        let threshold: f32 = r[11].parse().unwrap();
        assert!(
            (0.0..=1.0).contains(&live)
                && spread >= 0.0
                && cv >= 0.0
                && threshold > 0.0
                && threshold.is_finite(),
            "{r:?}"
        );
    }
    assert!(with_losses > 0, "{losses:?}");
}

/// A run stopped right after a checkpoint (as a kill would) and resumed gives the same episodes
/// as one that ran through, with the same seed.
#[test]
fn resume_continues_exactly_where_the_run_stopped() {
    let base = std::env::temp_dir().join(format!("lagrasp-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (a, b) = (base.join("through"), base.join("killed"));
    let cfg = TrainConfig {
        episodes: 12,
        ..small_config(5)
    };
    let sc = SceneSpec::default_scene();
    let dev = ComputeDevice::Cpu;
    lagrasp::train::run(cfg.clone(), &sc, &dev, &a, &RunOptions::default()).unwrap();
    let halted = RunOptions {
        halt_after_checkpoint: Some(4),
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &b, &halted).unwrap();
    let partial = read_csv(&b.join("metrics.csv"));
    assert!(
        partial.len() >= 4 && partial.len() < 12,
        "{} rows",
        partial.len()
    );
    // Rows written after the checkpoint but before the "kill" are redone on resume.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(b.join("metrics.csv"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"999,0,10,0,1,0,1,0,1,0.0\n").unwrap();
    drop(f);
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    // The run saved its scene; resuming it on another is refused, naming the saved file.
    assert_eq!(
        SceneSpec::load(&b.join(lagrasp::run_dir::SCENE_FILE)).unwrap(),
        sc
    );
    let other = SceneSpec::embedded("nico_grasp_author").unwrap();
    assert_ne!(other, sc);
    let err = lagrasp::train::run(cfg.clone(), &other, &dev, &b, &resumed).unwrap_err();
    assert!(format!("{err:#}").contains("scene.toml"), "{err:#}");
    lagrasp::train::run(cfg, &sc, &dev, &b, &resumed).unwrap();
    let (ra, rb) = (
        read_csv(&a.join("metrics.csv")),
        read_csv(&b.join("metrics.csv")),
    );
    assert_eq!(ra.len(), 12);
    assert_eq!(rb.len(), 12);
    for (x, y) in ra.iter().zip(&rb) {
        // Every column but the wall time.
        assert_eq!(x[..9], y[..9], "episode rows differ");
    }
    // The greedy evaluations (after 4, 8 and 12 episodes) too, the one before the kill kept
    // and those after it made once.
    let (ea, eb) = (read_csv(&a.join("eval.csv")), read_csv(&b.join("eval.csv")));
    assert_eq!(ea.len(), 3, "{ea:?}");
    assert_eq!(ea, eb);
}

/// The greedy evaluation draws on no RNG of the run and trains nothing: a run with it has the
/// same episodes as one without it. Its rows are at the multiples of `eval_every`.
#[test]
fn greedy_evaluation_changes_no_training_episode() {
    let base = std::env::temp_dir().join(format!("lagrasp-greedy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let sc = SceneSpec::default_scene();
    let dev = ComputeDevice::Cpu;
    let run = |eval_every: usize, name: &str| {
        let cfg = TrainConfig {
            eval_every,
            ..small_config(6)
        };
        let dir = base.join(name);
        lagrasp::train::run(cfg, &sc, &dev, &dir, &RunOptions::default()).unwrap();
        let eps: Vec<Vec<String>> = read_csv(&dir.join("metrics.csv"))
            .into_iter()
            .map(|r| r[..9].to_vec())
            .collect();
        (eps, read_csv(&dir.join("eval.csv")))
    };
    let (with, evals) = run(3, "with");
    let (without, none) = run(0, "without");
    assert_eq!(with, without);
    assert!(none.is_empty());
    // Multiples of 3, increasing, the last at 6 (two may pass in one lockstep: one row).
    let marks: Vec<u64> = evals.iter().map(|r| r[0].parse().unwrap()).collect();
    assert!(marks.windows(2).all(|w| w[0] < w[1]), "{marks:?}");
    assert!(marks.iter().all(|m| m % 3 == 0), "{marks:?}");
    assert_eq!(marks.last(), Some(&6), "{marks:?}");
    for r in &evals {
        let success: f64 = r[2].parse().unwrap();
        let steps: f64 = r[5].parse().unwrap();
        assert!(
            (0.0..=1.0).contains(&success) && (1.0..=50.0).contains(&steps),
            "{r:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// `random_steps`: while it lasts the behaviour does not depend on the actor (two different
/// initial actors give the same episodes); with 0 it does.
#[test]
fn random_steps_act_without_the_actor() {
    let base = std::env::temp_dir().join(format!("lagrasp-random-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let sc = SceneSpec::embedded("nico_grasp_author").unwrap();
    let dev = ComputeDevice::Cpu;
    let outcomes = |random_steps: u64, actor_out_init: f32, name: &str| {
        let mut cfg = TrainConfig {
            episodes: 6,
            random_steps,
            ..small_config(3)
        };
        cfg.cacla.actor_out_init = actor_out_init;
        let dir = base.join(name);
        lagrasp::train::run(cfg, &sc, &dev, &dir, &RunOptions::default()).unwrap();
        // (ext_return, steps) of each episode.
        read_csv(&dir.join("metrics.csv"))
            .into_iter()
            .map(|r| (r[2].clone(), r[6].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        outcomes(1_000_000, 3e-3, "random-a"),
        outcomes(1_000_000, 0.0, "random-b")
    );
    assert_ne!(outcomes(0, 3e-3, "actor-a"), outcomes(0, 0.0, "actor-b"));
    let _ = std::fs::remove_dir_all(&base);
}

/// An 8-episode run whose actions are random throughout (`random_steps` past its end).
fn random_warm_up_config(seed: u64) -> TrainConfig {
    TrainConfig {
        episodes: 8,
        random_steps: 1_000_000,
        ..small_config(seed)
    }
}

/// Trains `cfg` into `dir` on the CPU; returns (env, ext_return, steps) of each episode and
/// the imagined transitions of all of them.
fn episodes_and_imagined(
    cfg: TrainConfig,
    sc: &SceneSpec,
    dir: &std::path::Path,
) -> (Vec<(String, String, String)>, u64) {
    lagrasp::train::run(cfg, sc, &ComputeDevice::Cpu, dir, &RunOptions::default()).unwrap();
    let rows = read_csv(&dir.join("metrics.csv"));
    let imagined: u64 = rows.iter().map(|r| r[7].parse::<u64>().unwrap()).sum();
    let eps = rows
        .into_iter()
        .map(|r| (r[1].clone(), r[2].clone(), r[6].clone()))
        .collect();
    (eps, imagined)
}

/// Common random numbers: the behaviour's actions have a random stream of their own, so the
/// variants of one seed act alike while the actions are random (`random_steps`), although
/// `static` fills B_latent faster and so starts drawing PER minibatches earlier.
#[test]
fn every_variant_of_a_seed_sees_the_same_random_warm_up() {
    let base = std::env::temp_dir().join(format!("lagrasp-crn-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let sc = SceneSpec::embedded("nico_grasp_author").unwrap();
    let outcomes = |variant: ImaginationKind| {
        let cfg = TrainConfig {
            variant,
            ..random_warm_up_config(4)
        };
        episodes_and_imagined(cfg, &sc, &base.join(variant.name()))
    };
    let (none, none_imagined) = outcomes(ImaginationKind::None);
    let (stat, stat_imagined) = outcomes(ImaginationKind::Static);
    assert_eq!(none_imagined, 0);
    assert!(stat_imagined > 0, "static imagined nothing");
    assert_eq!(none, stat);
    // Static imagination's gate is always open: every real step starts a rollout, and a
    // rollout stops short of D_max only at a predicted terminal reward. `none` starts none.
    let rollouts = |variant: ImaginationKind| {
        read_csv(&base.join(variant.name()).join("metrics.csv"))
            .iter()
            .map(|r| [6, 7, 10, 11].map(|k| r[k].parse::<u64>().unwrap()))
            .collect::<Vec<_>>()
    };
    assert!(rollouts(ImaginationKind::None)
        .iter()
        .all(|&[_, _, rollouts, capped]| rollouts == 0 && capped == 0));
    let d_max = TrainConfig::default().world_model.d_max as u64;
    for [steps, imagined, rollouts, capped] in rollouts(ImaginationKind::Static) {
        assert_eq!(rollouts, steps);
        assert!(capped <= rollouts && imagined >= d_max * capped + (rollouts - capped));
    }
    let _ = std::fs::remove_dir_all(&base);
}

/// `imagination_starts`: no imagined transition before that many environment steps, and the
/// same real episodes either way while the actions are random.
#[test]
fn imagination_waits_for_imagination_starts() {
    let base = std::env::temp_dir().join(format!("lagrasp-imstart-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let sc = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
    let outcomes = |imagination_starts: u64| {
        let cfg = TrainConfig {
            imagination_starts,
            variant: ImaginationKind::Static,
            ..random_warm_up_config(5)
        };
        episodes_and_imagined(cfg, &sc, &base.join(imagination_starts.to_string()))
    };
    let (eps_0, from_0) = outcomes(0);
    let (eps_40, from_40) = outcomes(40);
    let (eps_never, never) = outcomes(1_000_000);
    assert_eq!(never, 0);
    assert!(0 < from_40 && from_40 < from_0, "{from_40} vs {from_0}");
    assert_eq!(eps_0, eps_40);
    assert_eq!(eps_0, eps_never);
    let _ = std::fs::remove_dir_all(&base);
}

/// Raising the target of a finished run (`--resume DIR --episodes N`) logs the episodes that
/// ended past the first target, in its last lockstep, from `beyond.csv`: every episode index
/// appears once, and those rows are the ones the first call ended. Its config.toml then says
/// the new target, with β's horizon the first call's.
#[test]
fn raising_a_finished_runs_target_loses_no_episode() {
    let dir = std::env::temp_dir().join(format!("lagrasp-raise-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (sc, dev) = (SceneSpec::default_scene(), ComputeDevice::Cpu);
    // The path under test needs a run whose last lockstep ends more episodes than its target
    // needs: the first seed that does.
    let (cfg, first, beyond) = (1..=20)
        .find_map(|seed| {
            let cfg = TrainConfig {
                episodes: 7,
                envs: 8,
                ..small_config(seed)
            };
            lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &RunOptions::default()).unwrap();
            let first = read_csv(&dir.join("metrics.csv"));
            assert_eq!(first.len(), 7);
            let text = std::fs::read_to_string(dir.join(lagrasp::run_dir::BEYOND_FILE)).ok()?;
            let beyond: Vec<Vec<String>> = text
                .lines()
                .map(|l| l.split(',').map(str::to_string).collect())
                .collect();
            Some((cfg, first, beyond))
        })
        .expect("no seed in 1..=20 ends more than 7 episodes in its last lockstep");
    assert!(!beyond.is_empty());
    assert_eq!(beyond[0][0], "7");
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    let raised = TrainConfig {
        episodes: 14,
        ..cfg
    };
    lagrasp::train::run(raised, &sc, &dev, &dir, &resumed).unwrap();
    let rows = read_csv(&dir.join("metrics.csv"));
    assert_eq!(rows.len(), 14);
    assert_eq!(rows[..7], first[..]);
    assert_eq!(rows[7..7 + beyond.len()], beyond[..]);
    let mut episodes: Vec<usize> = rows.iter().map(|r| r[0].parse().unwrap()).collect();
    episodes.sort();
    assert_eq!(episodes, (0..14).collect::<Vec<_>>());
    let saved = TrainConfig::load(&dir.join("config.toml")).unwrap();
    assert_eq!((saved.episodes, saved.beta_anneal_episodes), (14, 7));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The last row of `losses.csv` of a short run of `cfg`, by column name.
fn last_losses(cfg: TrainConfig, name: &str) -> std::collections::HashMap<String, u64> {
    let dir = std::env::temp_dir().join(format!("lagrasp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sc = SceneSpec::default_scene();
    lagrasp::train::run(cfg, &sc, &ComputeDevice::Cpu, &dir, &RunOptions::default()).unwrap();
    let text = std::fs::read_to_string(dir.join("losses.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = text.lines().last().unwrap().split(',').collect();
    let _ = std::fs::remove_dir_all(&dir);
    header
        .iter()
        .zip(&last)
        .filter_map(|(h, v)| v.parse().ok().map(|v| (h.to_string(), v)))
        .collect()
}

#[test]
fn updates_follow_algorithm_2_per_real_transition() {
    // §V's ratios per real transition over N = 4 environments, no imagination (so B_latent
    // holds only real transitions): learning starts in the lockstep that brings B_pixel to
    // `learning_starts` = 16, i.e. after 12 earlier transitions, and from then on each real
    // transition gets one Eq. 5 update, 15 latent updates and one target update (Algorithm 2
    // lines 18-20), with nothing banked from before; every transition gives its node 10
    // local-model steps.
    let cfg = TrainConfig {
        episodes: 4,
        variant: ImaginationKind::None,
        ae_updates_per_transition: 1.0,
        latent_updates_per_transition: 15.0,
        checkpoint_every: 100,
        eval_every: 0,
        ..small_config(9)
    };
    let before = (cfg.learning_starts - cfg.envs) as u64;
    let l = last_losses(cfg.clone(), "ratios");
    let learning = l["env_steps"] - before;
    assert!(learning > 0, "{l:?}");
    assert_eq!(l["target_updates"], learning, "{l:?}");
    assert_eq!(l["ae_updates"], learning, "{l:?}");
    assert_eq!(l["latent_updates"], 15 * learning, "{l:?}");
    assert_eq!(l["model_steps"], 10 * l["env_steps"], "{l:?}");
    assert_eq!(l["imagined_rejected"], 0, "{l:?}");
    // The readings before 2026-12-15: a target update after every update, 10 model steps per
    // node touched in a lockstep (fewer than 10 per transition when environments share a node).
    let old = TrainConfig {
        target_updates: lagrasp::config::TargetUpdates::PerUpdate,
        world_model: lagrasp::world_model::WorldModelConfig {
            model_steps: lagrasp::world_model::ModelSteps::PerNode,
            ..cfg.world_model.clone()
        },
        ..cfg
    };
    let l = last_losses(old, "ratios-old");
    assert_eq!(
        l["target_updates"],
        l["ae_updates"] + l["latent_updates"],
        "{l:?}"
    );
    assert!(l["model_steps"] < 10 * l["env_steps"], "{l:?}");
}

#[test]
fn bench_train_measures_a_full_buffer_or_a_runs_checkpoint_by_stage() {
    let sc = SceneSpec::default_scene();
    let cfg = TrainConfig {
        pixel_buffer: 64,
        ..small_config(13)
    };
    let check = |v: &serde_json::Value| {
        assert!(v["per_s"].as_f64().unwrap() > 0.0, "{v}");
        let stages = v["ms_per_lockstep"].as_object().unwrap();
        assert_eq!(stages.len(), 7, "{v}");
        assert!(stages.values().all(|x| x.as_f64().unwrap() >= 0.0), "{v}");
        // Physics, rendering and encoding run in every lockstep.
        for k in ["physics", "render", "encode"] {
            assert!(stages[k].as_f64().unwrap() > 0.0, "{k}: {v}");
        }
    };
    let filled = lagrasp::bench::train(&sc, &ComputeDevice::Cpu, cfg.clone(), 0.5, None).unwrap();
    check(&filled);
    assert_eq!(filled["b_pixel"], 64, "{filled}");
    // From a short run's checkpoint: its own buffers and map.
    let dir = std::env::temp_dir().join(format!("lagrasp-bench-from-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    lagrasp::train::run(cfg, &sc, &ComputeDevice::Cpu, &dir, &RunOptions::default()).unwrap();
    let from =
        lagrasp::bench::train(&sc, &ComputeDevice::Cpu, small_config(1), 0.5, Some(&dir)).unwrap();
    check(&from);
    assert!(from["start_env_steps"].as_u64().unwrap() > 0, "{from}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run directory holds one run: a fresh run in a directory with a checkpoint is refused
/// unless `overwrite`, which replaces it whole; a resume of a run killed before its first
/// checkpoint starts it again; a second process on a directory in use is refused.
#[test]
fn a_run_directory_is_never_overwritten_or_shared_by_accident() {
    let dir = std::env::temp_dir().join(format!("lagrasp-rundir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let sc = SceneSpec::default_scene();
    let dev = ComputeDevice::Cpu;
    let cfg = TrainConfig {
        episodes: 4,
        ..small_config(8)
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &RunOptions::default()).unwrap();
    let first = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let e = lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &RunOptions::default()).unwrap_err();
    assert!(format!("{e:#}").contains("--resume"), "{e:#}");
    assert_eq!(
        std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
        first
    );

    // Killed before its first checkpoint: a config and CSVs, no checkpoint.
    std::fs::remove_file(dir.join(CHECKPOINT_FILE)).unwrap();
    std::fs::write(dir.join("metrics.csv"), "episode\n999\n").unwrap();
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &dir, &resumed).unwrap();
    let no_wall = |text: &str| -> Vec<String> {
        text.lines()
            .map(|l| {
                let mut f: Vec<&str> = l.split(',').collect();
                f.remove(9); // wall_s
                f.join(",")
            })
            .collect()
    };
    let again = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    assert_eq!(
        no_wall(&again),
        no_wall(&first),
        "the run did not start again"
    );

    let other = TrainConfig {
        seed: 9,
        ..cfg.clone()
    };
    let overwrite = RunOptions {
        overwrite: true,
        ..Default::default()
    };
    lagrasp::train::run(other, &sc, &dev, &dir, &overwrite).unwrap();
    assert_ne!(
        std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
        first
    );

    let lock = lagrasp::run_dir::lock_run_dir(&dir).unwrap();
    let e = lagrasp::train::run(cfg, &sc, &dev, &dir, &resumed).unwrap_err();
    assert!(format!("{e:#}").contains("in use by another"), "{e:#}");
    drop(lock);
}

/// Issue 37: `losses.csv` flags the rows whose φ has fewer live units than
/// `latent_live_floor` (`latent_low`) and gives the critic head's live hidden units
/// (`critic_live`); a run whose file has a header from before either column resumes without
/// it, its rows the same as a run's that never stopped.
#[test]
fn latent_low_flags_rows_and_old_headers_resume_without_it() {
    use lagrasp::run_dir::{LOSSES_HEADER_BEFORE_CRITIC_LIVE, LOSSES_HEADER_BEFORE_LOW};
    let base = std::env::temp_dir().join(format!("lagrasp-latent-low-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let a = base.join("through");
    // A floor of 16: a row is flagged as soon as one unit is 0 in every environment.
    let cfg = TrainConfig {
        episodes: 12,
        latent_live_floor: 16,
        ..small_config(5)
    };
    let sc = SceneSpec::default_scene();
    let dev = ComputeDevice::Cpu;
    lagrasp::train::run(cfg.clone(), &sc, &dev, &a, &RunOptions::default()).unwrap();
    let text = std::fs::read_to_string(a.join("losses.csv")).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    assert_eq!(header[header.len() - 2..], ["latent_low", "critic_live"]);
    let col = |name: &str| header.iter().position(|&h| h == name).unwrap();
    let (live, low, critic) = (col("latent_live"), col("latent_low"), col("critic_live"));
    for r in read_csv(&a.join("losses.csv")) {
        assert_eq!(r.len(), header.len(), "{r:?}");
        // A window whose steps all had 16 live units has the row's step among them.
        assert!(r[low] == "0" || r[low] == "1", "{r:?}");
        let share: f64 = r[live].parse().unwrap();
        if share == 1.0 {
            assert_eq!(r[low], "0", "{r:?}");
        }
        // Every row is at a step that ended an episode, so each has its critic's share.
        let c: f64 = r[critic].parse().unwrap();
        assert!(
            (0.0..=1.0).contains(&c) && (c * 20.0).fract() == 0.0,
            "{r:?}"
        );
    }
    // The same run halted at its first checkpoint, its losses.csv rewritten to an old header
    // (the last one or two columns dropped), then resumed: the old layout goes on.
    let halted = RunOptions {
        halt_after_checkpoint: Some(4),
        ..Default::default()
    };
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    let drop_last = |text: &str, k: usize| -> String {
        text.lines()
            .map(|l| {
                let f: Vec<&str> = l.split(',').collect();
                format!("{}\n", f[..f.len() - k].join(","))
            })
            .collect()
    };
    for (k, old_header) in [
        (1, LOSSES_HEADER_BEFORE_CRITIC_LIVE),
        (2, LOSSES_HEADER_BEFORE_LOW),
    ] {
        let b = base.join(format!("old-header-{k}"));
        lagrasp::train::run(cfg.clone(), &sc, &dev, &b, &halted).unwrap();
        let p = b.join("losses.csv");
        let old = drop_last(&std::fs::read_to_string(&p).unwrap(), k);
        assert_eq!(old.lines().next(), Some(old_header));
        std::fs::write(&p, old).unwrap();
        lagrasp::train::run(cfg.clone(), &sc, &dev, &b, &resumed).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            drop_last(&text, k),
            "{old_header}"
        );
    }
    // A header this version never wrote is refused, naming the file, before any file changes.
    let c = base.join("unknown-header");
    lagrasp::train::run(cfg.clone(), &sc, &dev, &c, &halted).unwrap();
    let p = c.join("losses.csv");
    let bad = std::fs::read_to_string(&p)
        .unwrap()
        .replacen("rec_loss", "reconstruction", 1);
    std::fs::write(&p, &bad).unwrap();
    let before = std::fs::read_to_string(c.join("metrics.csv")).unwrap();
    let e = lagrasp::train::run(cfg, &sc, &dev, &c, &resumed).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("losses.csv") && e.contains("header"), "{e}");
    assert_eq!(std::fs::read_to_string(&p).unwrap(), bad);
    assert_eq!(
        std::fs::read_to_string(c.join("metrics.csv")).unwrap(),
        before
    );
}
