//! Whole behaviours of the grasp world (§V): grasps are held by contacts, fast sweeps topple,
//! episodes end on time, auto-reset, determinism, scene-file errors.

use std::sync::Arc;

use lagrasp::eval::{run_episodes, run_episodes_with, EvalPolicy};
use lagrasp::policy::{
    aimed_action, scripted_action, BaselinePolicy, SCRIPTED_CLOSE_TOLERANCE_DEG,
};
use lagrasp::render::cpu::CpuRenderer;
use lagrasp::scene::{SceneSpec, SuccessTest, DEFAULT_SCENE_TOML, EMBEDDED_SCENES};
use lagrasp::sim::{GraspWorld, Phase, Schedule, VecEnv};

fn scene() -> Arc<SceneSpec> {
    Arc::new(SceneSpec::default_scene())
}

/// The embedded scenes whose grasps must be held by contacts: the default one and the
/// reproduction's calibrated one (its hand is at reach 0.17 m and holds still while closing).
const GRASP_SCENES: [&str; 2] = ["nico_grasp", "nico_grasp_calibrated"];

/// Runs the scripted oracle on `w` until the episode ends; returns (success, trace of the
/// last step).
fn scripted_episode(w: &mut GraspWorld) -> (bool, Vec<lagrasp::sim::TraceRow>) {
    w.set_tracing(true);
    loop {
        let a = scripted_action(&w.privileged(), w.scene().arm.max_step_deg);
        w.take_trace();
        let o = w.step(a);
        if o.done {
            return (o.success, w.take_trace());
        }
    }
}

#[test]
fn scripted_grasp_holds_the_glass_through_finger_contacts() {
    // The oracle succeeds in 99.7% of the default scene's episodes and 98.3% of the calibrated
    // one's (`lagrasp eval`, 300 episodes): of seeds 0-4, all and at least 4.
    for (name, least) in [(GRASP_SCENES[0], 5), (GRASP_SCENES[1], 4)] {
        let held = scripted_grasps_are_held(name);
        assert!(
            held >= least,
            "{name}: {held} of 5 scripted grasps succeeded"
        );
    }
}

/// Checks that every successful scripted grasp of seeds 0-4 was carried by finger contacts;
/// returns how many succeeded.
fn scripted_grasps_are_held(name: &str) -> usize {
    let sc = Arc::new(SceneSpec::embedded(name).unwrap());
    let mut held = 0;
    for seed in 0..5 {
        let mut w = GraspWorld::new(sc.clone(), seed);
        let (success, trace) = scripted_episode(&mut w);
        if !success {
            continue;
        }
        held += 1;
        let check: Vec<_> = trace.iter().filter(|r| r.phase == Phase::Check).collect();
        let before = trace
            .iter()
            .rev()
            .find(|r| r.phase == Phase::Close)
            .expect("the hand closed before the check");
        let last = check.last().expect("the check rotation ran");
        // The check turned the hand (by up to 20°: 0.10 m at reach 0.3 m, 0.06 m at 0.17 m) and
        // the glass went with it (it slips a little in the grip: ~70% of the hand's travel on
        // the default scene).
        let hand_travel = before.hand_centre.distance(last.hand_centre);
        let glass_travel = before.glass.distance(last.glass);
        // Of the commanded arc (0.10 m at reach 0.3 m, 0.06 m at 0.17 m) a held glass dragging
        // on the table lets the arm turn only part: seeds 0-9 of the calibrated scene moved the
        // hand 2.2-4.6 cm and the glass 2.0-4.7 cm with it, with all three fingers on it
        // (the default scene: 9.3 and 6.7 cm). At least half the success distance, so the check
        // tests something: a glass left standing would not move at all.
        let half = 0.5 * sc.task.success_distance;
        assert!(
            hand_travel > half,
            "{name}, seed {seed}: the hand moved only {hand_travel} m"
        );
        assert!(
            glass_travel > 0.6 * hand_travel,
            "{name}, seed {seed}: glass moved {glass_travel} m, hand {hand_travel} m"
        );
        // The check turns back towards the start, where the approach came from: the glass
        // goes back with the hand (so where it ends is not a measure; how far it went is).
        assert!(
            glass_travel > half,
            "{name}, seed {seed}: the glass moved {glass_travel} m in the check"
        );
        // ... staying in the hand ...
        for r in &check {
            assert!(
                r.glass.distance(r.hand_centre) < sc.task.success_distance,
                "{name}, seed {seed}: the glass left the hand during the check"
            );
        }
        // ... because fingers touch it: contacts on every step of the check.
        assert!(
            check.iter().all(|r| r.finger_contacts >= 2),
            "{name}, seed {seed}: fewer than two fingers held the glass during the check: {:?}",
            check.iter().map(|r| r.finger_contacts).collect::<Vec<_>>()
        );
    }
    held
}

/// Episodes of every control below: "never" is measured over at least this many.
const CONTROL_EPISODES: usize = 1000;

/// Successes of `episodes` episodes on `sc`, with actions from `act` (16 environments, 2
/// threads, seed 11).
fn successes(
    sc: &SceneSpec,
    episodes: usize,
    act: impl FnMut(&VecEnv, &mut Vec<[f32; 2]>) -> anyhow::Result<()>,
) -> usize {
    let rec = run_episodes_with(sc, episodes, 16, 11, 2, act).unwrap();
    assert_eq!(rec.len(), episodes);
    rec.iter().filter(|r| r.success).count()
}

/// The shipped scene `name` with exactly one change: the fingers' close target is the open
/// angle, so the hand never closes (the check direction and success test stay as shipped).
fn open_hand(name: &str) -> SceneSpec {
    let mut sc = SceneSpec::embedded(name).unwrap();
    sc.hand.close_deg = -sc.hand.open_deg;
    sc
}

fn random(envs: usize) -> impl FnMut(&VecEnv, &mut Vec<[f32; 2]>) -> anyhow::Result<()> {
    let mut pol = BaselinePolicy::parse("random", envs, 11).unwrap();
    move |env, out| {
        pol.act(env, out);
        Ok(())
    }
}

fn scripted(env: &VecEnv, out: &mut Vec<[f32; 2]>) -> anyhow::Result<()> {
    BaselinePolicy::Scripted.act(env, out);
    Ok(())
}

#[test]
fn a_hand_that_never_closes_never_succeeds_on_any_embedded_scene() {
    // The control changes one thing from each shipped scene: the fingers stay open. Under
    // uniform random actions and under the scripted oracle it must never succeed, in 1,000
    // episodes each: success is decided by a grip, not by a palm that pushed the glass along.
    for (name, _) in EMBEDDED_SCENES {
        let sc = open_hand(name);
        let wins = successes(&sc, CONTROL_EPISODES, random(16));
        assert_eq!(
            wins, 0,
            "{name}: an open hand succeeded under random actions"
        );
        let wins = successes(&sc, CONTROL_EPISODES, scripted);
        assert_eq!(
            wins, 0,
            "{name}: an open hand succeeded under the scripted oracle"
        );
    }
}

#[test]
fn the_distance_test_alone_credits_an_open_hand() {
    // Why the shipped scenes use `success_test = "grip"`: the same open-hand control on the
    // calibrated scene under §V's distance test read alone (the one change back) "succeeds"
    // (73% under random actions and the literal check direction, 4% with the check turned
    // towards the start; docs/RESULTS.md). So the control above can fail.
    let mut sc = open_hand("nico_grasp_calibrated");
    assert_eq!(sc.task.success_test, SuccessTest::Grip);
    sc.task.success_test = SuccessTest::Distance;
    let wins = successes(&sc, 300, random(16));
    assert!(wins > 0, "the distance test never credited an open hand");
}

#[test]
fn a_hand_that_closes_before_the_glass_is_between_its_fingers_never_succeeds() {
    // The scripted oracle aimed short of the glass, far enough that the glass's near edge is
    // still beyond the finger tips when the hand closes (the fingers reach `finger_length`
    // from their hinges, `glass.radius + palm_gap` behind the hand centre). One change from the
    // oracle: its aim. With the glass between the fingers (aim 0) it succeeds (the test below).
    for (name, _) in EMBEDDED_SCENES {
        let sc = SceneSpec::embedded(name).unwrap();
        let h = &sc.hand;
        let margin = ((h.finger_length - h.palm_gap) / h.reach).to_degrees() + 1.0;
        let wins = successes(&sc, CONTROL_EPISODES, |env, out| {
            out.clear();
            out.extend(env.worlds().iter().map(|w| {
                let max_step = w.scene().arm.max_step_deg;
                aimed_action(
                    &w.privileged(),
                    max_step,
                    margin,
                    SCRIPTED_CLOSE_TOLERANCE_DEG,
                )
            }));
            Ok(())
        });
        assert_eq!(
            wins, 0,
            "{name}: a hand closed {margin}° short of the glass succeeded"
        );
    }
}

#[test]
fn the_scripted_oracle_succeeds_in_95_percent_without_noise() {
    for name in GRASP_SCENES {
        let sc = SceneSpec::embedded(name).unwrap();
        let wins = successes(&sc, 300, scripted);
        assert!(
            wins >= 285,
            "{name}: the oracle succeeded in {wins} of 300 episodes"
        );
    }
}

#[test]
fn a_hold_scene_ignores_the_shoulder_action_while_the_hand_closes() {
    // nico_grasp_calibrated's `close_motion = "hold"`: a closing step keeps the shoulder
    // target; a step that does not close still moves it. The default scene moves in both.
    for (name, holds) in [("nico_grasp", false), ("nico_grasp_calibrated", true)] {
        let sc = Arc::new(SceneSpec::embedded(name).unwrap());
        let mut w = GraspWorld::new(sc.clone(), 3);
        // The glass far ahead, so the closing step grasps nothing and the episode goes on.
        w.reset_with_glass(sc.arm.limits_deg[1], sc.hand.reach);
        let t0 = w.privileged().shoulder_target_deg;
        let o = w.step([1.0, 1.0]);
        assert!(o.grasp_attempt && !o.done, "{name}: {o:?}");
        let t1 = w.privileged().shoulder_target_deg;
        let moved = (t1 - t0).abs() > 1.0;
        assert_eq!(moved, !holds, "{name}: target {t0} -> {t1}");
        w.step([1.0, -1.0]);
        let t2 = w.privileged().shoulder_target_deg;
        assert!(
            (t2 - t1 - sc.arm.max_step_deg).abs() < 1e-3,
            "{name}: {t1} -> {t2}"
        );
    }
}

#[test]
fn sweeping_fast_through_the_glass_topples_it() {
    let sc = scene();
    let mut toppled = 0;
    for (k, glass_deg) in [-10.0f32, 10.0, 30.0].into_iter().enumerate() {
        let mut w = GraspWorld::new(sc.clone(), k as u64);
        w.reset_with_glass(glass_deg, sc.hand.reach);
        for _ in 0..sc.task.max_steps {
            let o = w.step([1.0, -1.0]);
            if o.done {
                if o.toppled {
                    assert_eq!(o.reward, sc.task.topple_reward);
                    assert!(o.terminal);
                    toppled += 1;
                }
                break;
            }
        }
    }
    assert_eq!(toppled, 3, "full-speed sweeps must knock the glass over");
}

#[test]
fn episodes_never_exceed_max_steps() {
    let sc = SceneSpec::default_scene();
    let mut pol = EvalPolicy::Baseline(BaselinePolicy::parse("random", 4, 7).unwrap());
    let rec = run_episodes(&sc, &mut pol, 40, 4, 7, 2).unwrap();
    assert_eq!(rec.len(), 40);
    assert!(rec.iter().all(|r| r.steps >= 1 && r.steps <= 50));
    assert!(
        rec.iter().any(|r| r.steps == 50),
        "some random episode should time out"
    );
}

#[test]
fn auto_reset_starts_a_new_episode_in_the_same_call() {
    let sc = SceneSpec::default_scene();
    let mut env = VecEnv::new(&sc, 3, 11, 2).unwrap();
    let mut pol = BaselinePolicy::parse("random", 3, 11).unwrap();
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    let mut seen_done = 0;
    for _ in 0..120 {
        pol.act(&env, &mut actions);
        env.step(&actions, &mut outs);
        for (i, o) in outs.iter().enumerate() {
            if o.done {
                seen_done += 1;
                let w = &env.worlds()[i];
                assert_eq!(w.episode_steps(), 0, "a done env must start a new episode");
                let p = w.privileged();
                assert!(
                    p.glass_tilt_deg < 1.0,
                    "new episode: the glass stands upright"
                );
                assert!((p.shoulder_deg - sc.arm.start_deg).abs() < 0.01);
                let per = env.primitives_per_env();
                assert_ne!(
                    env.final_primitives()[i * per..(i + 1) * per],
                    env.primitives()[i * per..(i + 1) * per],
                    "the final state is reported apart from the new episode's first"
                );
            } else {
                assert_eq!(env.worlds()[i].episode_steps(), o.episode_steps);
            }
        }
    }
    assert!(seen_done >= 3, "random episodes end within 120 steps");
}

#[test]
fn same_seed_gives_bit_identical_frames_and_rewards_on_1_and_2_threads() {
    let sc = SceneSpec::default_scene();
    let renderer = CpuRenderer::new(&sc);
    let run = |threads: usize, schedule: Schedule| {
        let mut env = VecEnv::new(&sc, 5, 42, threads).unwrap();
        env.schedule = schedule;
        let mut pol = BaselinePolicy::parse("random", 5, 42).unwrap();
        let (mut actions, mut outs, mut frames) = (Vec::new(), Vec::new(), Vec::new());
        let mut log: Vec<(Vec<u8>, Vec<u32>)> = Vec::new();
        for _ in 0..60 {
            pol.act(&env, &mut actions);
            env.step(&actions, &mut outs);
            env.render_cpu(&renderer, &mut frames);
            let rewards = outs.iter().map(|o| o.reward.to_bits()).collect();
            log.push((frames.clone(), rewards));
        }
        log
    };
    let a = run(1, Schedule::Stealing);
    for b in [run(2, Schedule::Stealing), run(2, Schedule::Pinned)] {
        for (t, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(x.0 == y.0, "frames differ at step {t}");
            assert_eq!(x.1, y.1, "rewards differ at step {t}");
        }
    }
    // And a different seed gives a different world.
    let mut other = VecEnv::new(&sc, 5, 43, 1).unwrap();
    let mut frames = Vec::new();
    other.reset_all();
    other.render_cpu(&renderer, &mut frames);
    assert_ne!(frames, a[0].0);
}

#[test]
fn malformed_scene_files_give_errors_that_name_the_file_and_field() {
    let dir = std::env::temp_dir().join(format!("lagrasp-scene-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        (
            "unknown.toml",
            DEFAULT_SCENE_TOML.replace("\nradius = 0.03\n", "\nradius = 0.03\nradiuss = 1.0\n"),
            "radiuss",
        ),
        (
            "range.toml",
            DEFAULT_SCENE_TOML.replace("max_steps = 50", "max_steps = 0"),
            "task.max_steps",
        ),
        (
            "type.toml",
            DEFAULT_SCENE_TOML.replace("fov_y_deg = 52.0", "fov_y_deg = \"wide\""),
            "fov_y_deg",
        ),
        (
            "missing.toml",
            DEFAULT_SCENE_TOML.replace("finger_mass = 0.03\n", ""),
            "finger_mass",
        ),
        (
            "size.toml",
            DEFAULT_SCENE_TOML.replace("width = 64", "width = 128"),
            "camera.width",
        ),
    ];
    for (name, text, field) in cases {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let err = format!("{:#}", SceneSpec::load(&path).unwrap_err());
        assert!(err.contains(name), "error should name the file: {err}");
        assert!(err.contains(field), "error should name `{field}`: {err}");
    }
    let err = format!(
        "{:#}",
        SceneSpec::load(&dir.join("absent.toml")).unwrap_err()
    );
    assert!(err.contains("absent.toml"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_restored_vecenv_continues_bit_identically_mid_episode() {
    let sc = SceneSpec::default_scene();
    let renderer = CpuRenderer::new(&sc);
    let mut env = VecEnv::new(&sc, 6, 77, 2).unwrap();
    let mut pol = BaselinePolicy::parse("random", 6, 77).unwrap();
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    for _ in 0..23 {
        pol.act(&env, &mut actions);
        env.step(&actions, &mut outs);
    }
    let snaps = env.snapshots();
    assert!(snaps.iter().any(|s| !s.actions.is_empty()), "mid-episode");
    let mut copy = VecEnv::restore(&sc, &snaps, 1).unwrap();
    assert_eq!(copy.snapshots(), snaps);
    let (mut fa, mut fb, mut outs_b) = (Vec::new(), Vec::new(), Vec::new());
    for t in 0..40 {
        env.render_cpu(&renderer, &mut fa);
        copy.render_cpu(&renderer, &mut fb);
        assert!(fa == fb, "frames differ {t} steps after the restore");
        pol.act(&env, &mut actions);
        env.step(&actions, &mut outs);
        copy.step(&actions, &mut outs_b);
        let ra: Vec<u32> = outs.iter().map(|o| o.reward.to_bits()).collect();
        let rb: Vec<u32> = outs_b.iter().map(|o| o.reward.to_bits()).collect();
        assert_eq!(ra, rb, "rewards differ {t} steps after the restore");
        let da: Vec<bool> = outs.iter().map(|o| o.done).collect();
        let db: Vec<bool> = outs_b.iter().map(|o| o.done).collect();
        assert_eq!(da, db);
    }
}
