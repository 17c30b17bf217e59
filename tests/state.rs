//! `observation = "state"` (issue 35): φ is the world's true state through the documented
//! scaling (`lagrasp::sim::state`), and a state run resumes to the same episodes.

use lagrasp::config::{Observation, TimeLimit, TrainConfig};
use lagrasp::gpu::ComputeDevice;
use lagrasp::imagination::ImaginationKind;
use lagrasp::scene::SceneSpec;
use lagrasp::sim::state::STATE_DIM;
use lagrasp::train::{RunOptions, Trainer};

fn state_config(seed: u64) -> TrainConfig {
    let mut c = TrainConfig {
        seed,
        envs: 4,
        episodes: 24,
        batch: 16,
        pixel_buffer: 2_000,
        latent_buffer: 8_000,
        learning_starts: 16,
        checkpoint_every: 8,
        eval_every: 8,
        eval_episodes: 4,
        threads: 2,
        observation: Observation::State,
        ..Default::default()
    };
    c.world_model.e_max = 0.05;
    c
}

fn read_csv(path: &std::path::Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

/// The state observation, computed here from the privileged state and the scene as the module
/// doc of `lagrasp::sim::state` describes it.
fn expected(w: &lagrasp::sim::GraspWorld) -> [f32; STATE_DIM] {
    let sc = w.scene();
    let p = w.privileged();
    let [lo, hi] = sc.arm.limits_deg;
    let s = sc.arm.shoulder;
    let mut o = [0.0f32; STATE_DIM];
    o[0] = (p.shoulder_deg - lo) / (hi - lo);
    o[1] = (p.shoulder_target_deg - lo) / (hi - lo);
    o[2] = (p.glass_deg - lo) / (hi - lo);
    o[3] = 0.5 + 0.5 * (p.glass_deg - p.shoulder_deg) / (hi - lo);
    o[4] = p.glass_tilt_deg / sc.task.topple_tilt_deg;
    o[5] = if w.hand_closed() { 1.0 } else { 0.0 };
    o[6] = ((p.glass.x - s[0]).powi(2) + (p.glass.z - s[2]).powi(2)).sqrt() / sc.hand.reach;
    o[7] = w.episode_steps() as f32 / sc.task.max_steps as f32;
    o.map(|v| v.max(0.0))
}

#[test]
fn the_phi_a_state_run_stores_is_the_worlds_privileged_state() {
    let cfg = TrainConfig {
        variant: ImaginationKind::None,
        random_steps: u64::MAX,
        ..state_config(3)
    };
    let n = cfg.envs;
    let scene = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
    let mut t = Trainer::new(cfg, &scene, &ComputeDevice::Cpu).unwrap();
    let mut stored = 0;
    let mut ends = 0;
    for _ in 0..120 {
        let before: Vec<_> = t.env().worlds().iter().map(expected).collect();
        let rows = t.step().unwrap();
        ends += rows.len();
        for (e, want) in before.iter().enumerate() {
            let got = t.b_latent().get(stored + e);
            for (k, (g, w)) in got.phi.iter().zip(want).enumerate() {
                assert!(
                    (g - w).abs() < 1e-5,
                    "env {e}, entry {k}: stored {g} against {w}"
                );
            }
            // φ′ is the state after the step: the next φ where the episode goes on.
            if !got.terminal && t.env().worlds()[e].episode_steps() > 0 {
                let now = expected(&t.env().worlds()[e]);
                assert_eq!(
                    got.phi_next, now,
                    "env {e}: φ′ is not the state after the step"
                );
            }
        }
        stored += n;
    }
    assert!(ends > 0, "no episode ended in 120 locksteps");
    // The entries move: the shoulder, the glass's place, the time.
    let spread = |k: usize| {
        let v: Vec<f32> = (0..stored).map(|i| t.b_latent().get(i).phi[k]).collect();
        let m = v.iter().sum::<f32>() / v.len() as f32;
        v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / v.len() as f32
    };
    for k in [0, 1, 2, 3, 7] {
        assert!(spread(k) > 1e-4, "entry {k} never moves");
    }
}

#[test]
fn a_state_run_resumes_to_the_same_episodes_and_its_policy_evaluates() {
    let base = std::env::temp_dir().join(format!("lagrasp-state-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (a, b) = (base.join("through"), base.join("killed"));
    let cfg = state_config(7);
    let sc = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
    let dev = ComputeDevice::Cpu;
    lagrasp::train::run(cfg.clone(), &sc, &dev, &a, &RunOptions::default()).unwrap();
    let halted = RunOptions {
        halt_after_checkpoint: Some(8),
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &b, &halted).unwrap();
    assert!(read_csv(&b.join("metrics.csv")).len() < 24);
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    lagrasp::train::run(cfg, &sc, &dev, &b, &resumed).unwrap();
    let (ra, rb) = (
        read_csv(&a.join("metrics.csv")),
        read_csv(&b.join("metrics.csv")),
    );
    assert_eq!(ra.len(), 24);
    assert_eq!(rb.len(), 24);
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(x[..9], y[..9], "episode rows differ");
    }
    assert_eq!(read_csv(&a.join("eval.csv")), read_csv(&b.join("eval.csv")));
    // Updates ran: the critic head's stand-in for Eq. 5, and the latent ones.
    let losses = read_csv(&a.join("losses.csv"));
    assert!(!losses.is_empty());
    // `eval --policy checkpoint:DIR` acts on the state, as the run did.
    let mut pol =
        lagrasp::eval::EvalPolicy::parse(&format!("checkpoint:{}", a.display()), 4, 1, &sc, &dev)
            .unwrap();
    assert!(matches!(
        pol,
        lagrasp::eval::EvalPolicy::Learned { state: Some(_), .. }
    ));
    let rec = lagrasp::eval::run_episodes(&sc, &mut pol, 4, 4, 1, 2).unwrap();
    assert_eq!(rec.len(), 4);
}

/// The critic's target at the 50-step limit: `time_limit = "terminal"` stores the truncating
/// transition as terminal (y = r), `bootstrap` does not (y = r + γV′(s_T)); the absorbing ends
/// are terminal under both. φ′'s time entry is 1 exactly at the limit.
#[test]
fn the_time_limit_is_terminal_only_where_the_config_says() {
    for limit in [TimeLimit::Bootstrap, TimeLimit::Terminal] {
        let cfg = TrainConfig {
            variant: ImaginationKind::None,
            random_steps: u64::MAX,
            time_limit: limit,
            ..state_config(5)
        };
        let scene = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
        let mut t = Trainer::new(cfg, &scene, &ComputeDevice::Cpu).unwrap();
        // 60 locksteps: every environment reaches its first 50-step limit unless it ended.
        for _ in 0..60 {
            t.step().unwrap();
        }
        let mut at_limit = 0;
        for i in 0..t.b_latent().len() {
            let tr = t.b_latent().get(i);
            let ended_by_reward = tr.r.abs() >= 5.0;
            if ended_by_reward {
                assert!(tr.terminal, "a grasp or a topple is terminal");
            } else if tr.phi_next[7] == 1.0 {
                at_limit += 1;
                assert_eq!(tr.terminal, limit == TimeLimit::Terminal, "{limit:?}");
            } else {
                assert!(
                    !tr.terminal,
                    "{limit:?}: a step inside the episode is not terminal"
                );
            }
        }
        assert!(at_limit > 0, "no episode reached the limit");
    }
}

/// `imagined_time_limit`: a rollout from step t takes at most T − t steps, and under
/// `time_limit = "terminal"` the imagined step that reaches T is stored terminal; without it
/// only a predicted grasp or topple (|r̂| ≥ 5) ends a rollout as terminal. Random actions keep
/// the real episodes the same in both runs.
#[test]
fn imagination_keeps_the_episodes_clock_where_the_config_says() {
    let run = |clocked: bool| {
        let cfg = TrainConfig {
            variant: ImaginationKind::Static,
            random_steps: u64::MAX,
            time_limit: TimeLimit::Terminal,
            imagined_time_limit: clocked,
            ..state_config(7)
        };
        let scene = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
        let mut t = Trainer::new(cfg, &scene, &ComputeDevice::Cpu).unwrap();
        let mut rows = Vec::new();
        for _ in 0..110 {
            rows.extend(t.step().unwrap());
        }
        let (mut at_limit, mut imagined) = (0, 0);
        for i in 0..t.b_latent().len() {
            let tr = t.b_latent().get(i);
            if tr.imagined {
                imagined += 1;
                at_limit += (tr.terminal && tr.r.abs() < 5.0) as usize;
            }
        }
        (rows, imagined, at_limit)
    };
    let (free, free_imagined, free_at_limit) = run(false);
    let (clocked, clocked_imagined, clocked_at_limit) = run(true);
    assert_eq!(
        free_at_limit, 0,
        "no clock: only a predicted reward is terminal"
    );
    assert!(clocked_at_limit > 0, "no rollout reached the time limit");
    assert!(clocked_imagined < free_imagined);
    let d_max = 7u32;
    let mut long = 0;
    for (f, c) in free.iter().zip(&clocked) {
        assert_eq!((f.env, f.steps), (c.env, c.steps), "the same real episodes");
        // Σ over the episode's steps t of min(D_max, T − t).
        let bound: u32 = (0..c.steps).map(|t| d_max.min(50 - t)).sum();
        assert!(
            c.imagined as u32 <= bound,
            "{} imagined in {} steps",
            c.imagined,
            c.steps
        );
        long += (c.steps == 50) as usize;
    }
    assert!(long > 0, "no episode reached the limit");
}
