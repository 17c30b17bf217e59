//! Whole behaviours of the grasp world (§V): grasps are held by contacts, fast sweeps topple,
//! episodes end on time, auto-reset, determinism, scene-file errors.

use std::sync::Arc;

use lagrasp::eval::{run_episodes, EvalPolicy};
use lagrasp::policy::{scripted_action, BaselinePolicy};
use lagrasp::render::cpu::CpuRenderer;
use lagrasp::scene::{SceneSpec, DEFAULT_SCENE_TOML};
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
        let start = w.glass_centre();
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
        // At least half the commanded arc (a held glass slows the arm), and more than the
        // success distance minus the hand-glass height offset, so an unheld glass would fail.
        let arc = sc.hand.reach * sc.task.check_rotation_deg.to_radians();
        assert!(
            hand_travel > 0.5 * arc && hand_travel > 0.03,
            "{name}, seed {seed}: the hand moved only {hand_travel} m"
        );
        assert!(
            glass_travel > 0.6 * hand_travel,
            "{name}, seed {seed}: glass moved {glass_travel} m, hand {hand_travel} m"
        );
        assert!(
            last.glass.distance(start) > 0.4 * arc,
            "{name}, seed {seed}: the glass ended {} m from its start",
            last.glass.distance(start)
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

#[test]
fn without_closing_fingers_the_glass_does_not_follow() {
    // Control for the test above: the same scripted policy with fingers that stay open (the
    // close target equals the open angle) and a check that always drags out of the opening
    // never succeeds: success is not decided by anything but contacts.
    for name in GRASP_SCENES {
        let text = SceneSpec::embedded_toml(name)
            .unwrap()
            .replace("close_deg = 40.0", "close_deg = -16.0")
            .replace(
                "check_direction = \"opposite_last_move\"",
                "check_direction = \"toward_start\"",
            );
        assert_ne!(text, SceneSpec::embedded_toml(name).unwrap());
        let sc = Arc::new(SceneSpec::from_toml_str(&text, "open-hand").unwrap());
        for seed in 0..5 {
            let mut w = GraspWorld::new(sc.clone(), seed);
            let (success, _) = scripted_episode(&mut w);
            assert!(
                !success,
                "{name}, seed {seed}: an open hand 'grasped' the glass"
            );
        }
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
