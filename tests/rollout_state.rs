//! `lagrasp rollout --obs-mode state` (issue 35): its `obs.f32` and `final_obs.f32` are the
//! state observations (`VecEnv::states`, `StepOutcome::state`) of a `VecEnv` stepped through the
//! same actions, bit for bit, and its rewards and flags are those of the rgb mode.

use std::path::{Path, PathBuf};
use std::process::Command;

use lagrasp::policy::scripted_action;
use lagrasp::scene::SceneSpec;
use lagrasp::sim::state::{StateObs, StateSpec, STATE_DIM};
use lagrasp::sim::VecEnv;

fn le_bytes(states: &[StateObs]) -> Vec<u8> {
    states
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lagrasp-rollout-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(name).display()))
}

/// Runs `lagrasp rollout` on `actions` into `out`; returns its stdout (the JSON summary).
fn rollout(n: usize, seed: u64, actions: &Path, out: &Path, extra: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args([
            "rollout",
            "--envs",
            &n.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .args(["--threads", "2", "--device", "cpu", "--actions"])
        .arg(actions)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "lagrasp rollout {extra:?}: {err}");
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// What a VecEnv (one thread) reports when env 0 follows the scripted oracle, env 1 holds still
/// with the hand open (T-step truncations) and the others cycle through actions that close the
/// hand now and then: the actions, `[steps + 1, N, 16]` states, `[steps, N, 16]` final states
/// (zeros where no episode ended), rewards and flags as `lagrasp rollout` writes them.
struct Recorded {
    actions: Vec<u8>,
    obs: Vec<u8>,
    final_obs: Vec<u8>,
    reward: Vec<u8>,
    flags: Vec<u8>,
    episodes: usize,
    successes: usize,
}

fn record(n: usize, seed: u64, steps: usize, spec: StateSpec) -> Recorded {
    let scene = SceneSpec::default_scene();
    let mut env = VecEnv::new(&scene, n, seed, 1).unwrap();
    env.state_spec = Some(spec);
    let mut obs = le_bytes(&env.states(spec));
    let mut final_states = vec![[0.0; STATE_DIM]; steps * n];
    let (mut actions, mut reward, mut flags, mut outs) = (vec![], vec![], vec![], vec![]);
    let (mut episodes, mut successes) = (0, 0);
    for t in 0..steps {
        let a: Vec<[f32; 2]> = env
            .worlds()
            .iter()
            .enumerate()
            .map(|(i, w)| match i {
                0 => scripted_action(&w.privileged(), scene.arm.max_step_deg),
                1 => [0.0, -1.0],
                _ => {
                    let k = (t * 7 + i * 3) % 11;
                    [k as f32 / 5.0 - 1.0, if k == 4 { 1.0 } else { -1.0 }]
                }
            })
            .collect();
        actions.extend(a.iter().flatten().flat_map(|v| v.to_le_bytes()));
        env.step(&a, &mut outs);
        for (i, o) in outs.iter().enumerate() {
            reward.extend(o.reward.to_le_bytes());
            let truncated = o.done && !o.terminal;
            flags.extend([o.terminal, truncated, o.success, o.toppled].map(u8::from));
            if o.done {
                final_states[t * n + i] = o.state;
                episodes += 1;
                successes += o.success as usize;
            }
        }
        obs.extend(le_bytes(&env.states(spec)));
    }
    Recorded {
        actions,
        obs,
        final_obs: le_bytes(&final_states),
        reward,
        flags,
        episodes,
        successes,
    }
}

#[test]
fn rollout_state_obs_are_the_vecenv_states_bit_for_bit() {
    let (n, seed, steps) = (4, 13, 150);
    let dir = tmp("state");
    for time in [true, false] {
        let want = record(n, seed, steps, StateSpec { time });
        // Every kind of row is tested: episodes ended (final states written), grasps among them.
        assert!(
            want.episodes >= 6 && want.successes >= 1,
            "{}",
            want.episodes
        );
        let actions = dir.join("actions.f32");
        std::fs::write(&actions, &want.actions).unwrap();
        let out = dir.join(format!("time-{time}"));
        let time_arg = time.to_string();
        let summary = rollout(
            n,
            seed,
            &actions,
            &out,
            &["--obs-mode", "state", "--state-time", &time_arg],
        );
        assert!(summary.contains(r#""obs_mode":"state""#), "{summary}");
        assert!(
            summary.contains(&format!(r#""episodes":{}"#, want.episodes)),
            "{summary}"
        );
        let obs = read(&out, "obs.f32");
        assert_eq!(obs.len(), (steps + 1) * n * STATE_DIM * 4);
        assert!(
            obs == want.obs,
            "obs.f32 differs from VecEnv::states (time {time})"
        );
        assert!(
            read(&out, "final_obs.f32") == want.final_obs,
            "final_obs.f32 (time {time})"
        );
        assert_eq!(read(&out, "reward.f32"), want.reward);
        assert_eq!(read(&out, "flags.u8"), want.flags);
        assert!(!out.join("obs.u8").exists() && !out.join("final_obs.u8").exists());
        // Entry 7 is t / T only with the time: some state has it above 0 exactly then.
        let entry7 = obs.chunks_exact(4).skip(7).step_by(STATE_DIM);
        let above = entry7.filter(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) > 0.0);
        assert_eq!(above.count() > 0, time);
    }
    // The rgb mode steps the same worlds: the same rewards and flags, its frames instead.
    let rgb = dir.join("rgb");
    rollout(n, seed, &dir.join("actions.f32"), &rgb, &[]);
    let state = dir.join("time-true");
    assert_eq!(read(&rgb, "reward.f32"), read(&state, "reward.f32"));
    assert_eq!(read(&rgb, "flags.u8"), read(&state, "flags.u8"));
    assert_eq!(read(&rgb, "obs.u8").len(), (steps + 1) * n * 3 * 32 * 64);
    assert!(!rgb.join("obs.f32").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unknown_obs_mode_is_refused_by_name() {
    let o = Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(["rollout", "--envs", "1", "--actions", "a.f32", "--out", "x"])
        .args(["--obs-mode", "pixels"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "clap's usage error: {err}");
    assert!(
        err.contains("--obs-mode") && err.contains("pixels"),
        "{err}"
    );
    assert!(err.contains("rgb") && err.contains("state"), "{err}");
}
