//! `lagrasp eval`: run a policy for a number of episodes and summarise them.

use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::Serialize;

use crate::agent::learner::Learner;
use crate::gpu::ComputeDevice;
use crate::policy::BaselinePolicy;
use crate::render::Renderer;
use crate::scene::SceneSpec;
use crate::sim::{StepOutcome, VecEnv};

/// The policies `eval` and `render` run: a baseline, or a trained actor (its mean action) that
/// sees only the camera frames.
pub enum EvalPolicy {
    Baseline(BaselinePolicy),
    Learned {
        learner: Box<Learner>,
        renderer: Box<Renderer>,
        frames: Vec<u8>,
        /// The run's state observation, when it trained on `observation = "state"` (then the
        /// actor sees the worlds' state, not frames).
        state: Option<crate::sim::state::StateSpec>,
    },
}

impl EvalPolicy {
    /// `scripted`, `random` or `checkpoint:DIR` (the `policy.bin` of a `train` run).
    pub fn parse(
        spec: &str,
        envs: usize,
        seed: u64,
        scene: &SceneSpec,
        device: &ComputeDevice,
    ) -> anyhow::Result<Self> {
        if let Some(dir) = spec.strip_prefix("checkpoint:") {
            let dir = std::path::Path::new(dir);
            let learner = crate::run_dir::load_policy(dir, device)?;
            return Ok(Self::Learned {
                learner: Box::new(learner),
                renderer: Box::new(Renderer::new(device, scene)?),
                frames: Vec::new(),
                state: crate::config::TrainConfig::state_spec_of_run(dir)?,
            });
        }
        Ok(Self::Baseline(BaselinePolicy::parse(spec, envs, seed)?))
    }

    /// One action per environment of `env`.
    pub fn act(&mut self, env: &VecEnv, out: &mut Vec<[f32; 2]>) -> anyhow::Result<()> {
        match self {
            Self::Baseline(p) => p.act(env, out),
            Self::Learned {
                learner,
                renderer,
                frames,
                state,
            } => {
                let phi = match state {
                    Some(spec) => env.states(*spec),
                    None => {
                        env.render(renderer, frames)?;
                        learner.encode(frames)?
                    }
                };
                *out = learner.act_mean(&phi)?;
            }
        }
        Ok(())
    }
}

/// §V's exploration around any policy: a ← clip(a + N(0, σ²), −1, 1) per component, from one
/// seeded stream (`eval --noise σ`: what a policy is worth under the training behaviour's
/// noise, σ = 0.35 in §V).
pub struct ActionNoise {
    sigma: f32,
    rng: Pcg64,
}

impl ActionNoise {
    pub fn new(sigma: f32, seed: u64) -> Self {
        Self {
            sigma,
            rng: Pcg64::seed_from_u64(crate::sim::env_seed(seed ^ 0x6E6F_6973_6531, 0)),
        }
    }

    /// Adds the noise to every component of `actions` (nothing when σ = 0).
    pub fn apply(&mut self, actions: &mut [[f32; 2]]) {
        if self.sigma == 0.0 {
            return;
        }
        for a in actions {
            *a = crate::policy::explore(a, self.sigma, &mut self.rng);
        }
    }
}

/// One finished episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EpisodeRecord {
    pub env: usize,
    pub ext_return: f32,
    pub steps: u32,
    pub success: bool,
    pub toppled: bool,
    /// The episode's final step was a grasp attempt with fingers on both sides of the glass
    /// through the check ([`crate::sim::StepOutcome::gripped`]); for a success, whether it was
    /// a grip.
    pub gripped: bool,
}

/// The summary `eval --json` prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalSummary {
    pub episodes: usize,
    pub success_rate: f64,
    pub topple_rate: f64,
    pub mean_return: f64,
    pub mean_steps: f64,
    /// Of the successes, the share with fingers on both sides of the glass through the check
    /// (`null` without successes): 1.0 under `success_test = "grip"` by construction; under
    /// `distance` it says how many "successes" were grips and not pushes.
    pub gripped_share: Option<f64>,
}

impl EvalSummary {
    pub fn from_records(r: &[EpisodeRecord]) -> Self {
        let n = r.len().max(1) as f64;
        Self {
            episodes: r.len(),
            success_rate: r.iter().filter(|e| e.success).count() as f64 / n,
            topple_rate: r.iter().filter(|e| e.toppled).count() as f64 / n,
            mean_return: r.iter().map(|e| e.ext_return as f64).sum::<f64>() / n,
            mean_steps: r.iter().map(|e| e.steps as f64).sum::<f64>() / n,
            gripped_share: {
                let wins = r.iter().filter(|e| e.success).count();
                let grips = r.iter().filter(|e| e.success && e.gripped).count();
                (wins > 0).then(|| grips as f64 / wins as f64)
            },
        }
    }
}

/// Runs `policy` until `episodes` episodes have finished. Each environment runs its own quota
/// (episodes split evenly over environments, the first ones taking the remainder), so short
/// episodes are not over-represented; the records come back in (env, episode) order.
pub fn run_episodes(
    scene: &SceneSpec,
    policy: &mut EvalPolicy,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<EpisodeRecord>> {
    run_episodes_with(scene, episodes, envs, seed, threads, |env, out| {
        policy.act(env, out)
    })
}

/// [`run_episodes`] with the actions of every environment chosen by `act` (e.g. the mean
/// action of a learner in training: `train`'s greedy evaluation).
pub fn run_episodes_with(
    scene: &SceneSpec,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
    mut act: impl FnMut(&VecEnv, &mut Vec<[f32; 2]>) -> anyhow::Result<()>,
) -> anyhow::Result<Vec<EpisodeRecord>> {
    let envs = envs.clamp(1, episodes.max(1));
    let mut env = VecEnv::new(scene, envs, seed, threads)?;
    let quota: Vec<usize> = (0..envs)
        .map(|i| episodes / envs + usize::from(i < episodes % envs))
        .collect();
    let mut per_env: Vec<Vec<EpisodeRecord>> = vec![Vec::new(); envs];
    let (mut actions, mut outs) = (Vec::new(), Vec::new());
    while per_env.iter().zip(&quota).any(|(r, &q)| r.len() < q) {
        act(&env, &mut actions)?;
        env.step(&actions, &mut outs);
        for (i, o) in outs.iter().enumerate() {
            if o.done && per_env[i].len() < quota[i] {
                per_env[i].push(EpisodeRecord {
                    env: i,
                    ext_return: o.episode_return,
                    steps: o.episode_steps,
                    success: o.success,
                    toppled: o.toppled,
                    gripped: o.gripped,
                });
            }
        }
    }
    Ok(per_env.into_iter().flatten().collect())
}

/// One episode of `policy` in one environment seeded with `seed`, recorded: its frames
/// `[T + 1, 3, 32, 64]` (the first observation, then the one after each step; the last is the
/// world as the episode ended, before the reset), the reward of the step before each frame (0
/// for the first) and the last step's outcome.
pub fn record_episode(
    scene: &SceneSpec,
    policy: &mut EvalPolicy,
    seed: u64,
    renderer: &mut Renderer,
) -> anyhow::Result<(Vec<u8>, Vec<f32>, StepOutcome)> {
    let mut env = VecEnv::new(scene, 1, seed, 1)?;
    let (mut frames, mut rewards) = (Vec::new(), vec![0.0]);
    let (mut actions, mut outs, mut frame) = (Vec::new(), Vec::new(), Vec::new());
    env.render(renderer, &mut frames)?;
    loop {
        policy.act(&env, &mut actions)?;
        env.step(&actions, &mut outs);
        let o = outs[0];
        rewards.push(o.reward);
        if o.done {
            env.render_final(renderer, &mut frame)?;
            frames.extend_from_slice(&frame);
            return Ok((frames, rewards, o));
        }
        env.render(renderer, &mut frame)?;
        frames.extend_from_slice(&frame);
    }
}

/// Each of `records` (in [`run_episodes_with`]'s (env, episode) order) with its key
/// (env, episode index within that env), the key of its [`TraceStep`]s.
fn keyed(records: &[EpisodeRecord]) -> impl Iterator<Item = ((usize, usize), EpisodeRecord)> + '_ {
    let mut count = std::collections::HashMap::<usize, usize>::new();
    records.iter().map(move |r| {
        let ep = count.entry(r.env).or_insert(0);
        *ep += 1;
        ((r.env, *ep - 1), *r)
    })
}

/// One step of a traced evaluation (`eval --trace`): the state an action was chosen in, the
/// action, and the critic's V(φ_t) of that state where a critic was given (`--critic DIR`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceStep {
    pub env: usize,
    /// The episode's index within its environment (0, 1, ...).
    pub episode: usize,
    /// t, the step within the episode.
    pub step: u32,
    pub shoulder_deg: f32,
    /// Shoulder angle at which the hand centre would sit at the glass.
    pub glass_deg: f32,
    /// Distance from the hand centre to the glass centre in the table plane [m].
    pub hand_glass_m: f32,
    pub glass_tilt_deg: f32,
    pub finger_contacts: u32,
    pub action: [f32; 2],
    pub value: Option<f32>,
}

/// Records every step of an evaluation, to find out what a policy does (where the arm goes,
/// whether the hand closes, what the critic thinks of the states on the way), for example why
/// a run parks. The critic is any run's networks: its own encoder maps the frame to its φ.
pub struct Tracer {
    critic: Option<(Box<Learner>, Box<Renderer>)>,
    /// The critic's run's state observation (`observation = "state"`): V of the worlds' state.
    pub critic_state: Option<crate::sim::state::StateSpec>,
    frames: Vec<u8>,
    last_step: Vec<Option<u32>>,
    episode: Vec<usize>,
    pub steps: Vec<TraceStep>,
}

impl Tracer {
    pub fn new(critic: Option<(Learner, Renderer)>) -> Self {
        Self {
            critic: critic.map(|(l, r)| (Box::new(l), Box::new(r))),
            critic_state: None,
            frames: Vec::new(),
            last_step: Vec::new(),
            episode: Vec::new(),
            steps: Vec::new(),
        }
    }

    /// Records the state of every environment of `env` before it takes `actions`.
    pub fn record(&mut self, env: &VecEnv, actions: &[[f32; 2]]) -> anyhow::Result<()> {
        let n = env.len();
        self.last_step.resize(n, None);
        self.episode.resize(n, 0);
        let values = match &mut self.critic {
            Some((learner, renderer)) => {
                let phi = match self.critic_state {
                    Some(spec) => env.states(spec),
                    None => {
                        env.render(renderer, &mut self.frames)?;
                        learner.encode(&self.frames)?
                    }
                };
                Some(learner.value(&phi)?)
            }
            None => None,
        };
        for (i, w) in env.worlds().iter().enumerate() {
            let t = w.episode_steps();
            if self.last_step[i].is_some_and(|last| t <= last) {
                self.episode[i] += 1;
            }
            self.last_step[i] = Some(t);
            let p = w.privileged();
            let d = p.hand_centre - p.glass;
            self.steps.push(TraceStep {
                env: i,
                episode: self.episode[i],
                step: t,
                shoulder_deg: p.shoulder_deg,
                glass_deg: p.glass_deg,
                hand_glass_m: (d.x * d.x + d.z * d.z).sqrt(),
                glass_tilt_deg: p.glass_tilt_deg,
                finger_contacts: w.finger_contacts(),
                action: actions[i],
                value: values.as_ref().map(|v| v[i]),
            });
        }
        Ok(())
    }

    /// The share of the episodes in `records` (those [`run_episodes_with`] kept) whose shoulder
    /// stayed within `tol_deg` of its angle at t = 0 in every recorded state: a policy parked at
    /// its start (docs/history/2026-12-17-why-v7-runs-park.md: a mean action that closes the hand
    /// under `close_motion = "hold"`, or pushes into the joint limit, is a fixed point there).
    pub fn parked_share(&self, records: &[EpisodeRecord], tol_deg: f32) -> f64 {
        let mut moved = std::collections::HashMap::<(usize, usize), (f32, f32)>::new();
        for s in &self.steps {
            let e = moved
                .entry((s.env, s.episode))
                .or_insert((s.shoulder_deg, 0.0));
            e.1 = e.1.max((s.shoulder_deg - e.0).abs());
        }
        let parked = keyed(records)
            .filter(|(key, _)| moved.get(key).is_some_and(|m| m.1 <= tol_deg))
            .count();
        parked as f64 / records.len().max(1) as f64
    }

    /// Writes the steps of the episodes in `records` (those [`run_episodes_with`] kept, in
    /// (env, episode) order) as CSV, each row with its episode's outcome.
    pub fn write_csv(
        &self,
        path: &std::path::Path,
        records: &[EpisodeRecord],
    ) -> anyhow::Result<()> {
        use anyhow::Context;
        use std::io::Write;
        let outcome: std::collections::HashMap<_, _> = keyed(records).collect();
        let mut text = String::from(
            "env,episode,step,shoulder_deg,glass_deg,hand_glass_m,glass_tilt_deg,finger_contacts,\
             a_shoulder,a_hand,value,success,toppled,ext_return\n",
        );
        for s in &self.steps {
            let Some(r) = outcome.get(&(s.env, s.episode)) else {
                continue; // an episode past its environment's quota, or unfinished
            };
            let v = s.value.map_or(String::new(), |v| v.to_string());
            text.push_str(&format!(
                "{},{},{},{},{},{},{},{},{},{},{v},{},{},{}\n",
                s.env,
                s.episode,
                s.step,
                s.shoulder_deg,
                s.glass_deg,
                s.hand_glass_m,
                s.glass_tilt_deg,
                s.finger_contacts,
                s.action[0],
                s.action[1],
                u8::from(r.success),
                u8::from(r.toppled),
                r.ext_return
            ));
        }
        let tmp = path.with_extension("csv.tmp");
        std::fs::File::create(&tmp)
            .and_then(|mut f| f.write_all(text.as_bytes()))
            .with_context(|| format!("cannot write {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trace_numbers_each_kept_episode_step_by_step_and_sees_the_grasps() {
        let scene = SceneSpec::load_or_default(None).unwrap();
        let (envs, episodes, seed) = (2, 6, 5);
        let mut policy =
            EvalPolicy::Baseline(BaselinePolicy::parse("scripted", envs, seed).unwrap());
        let mut tracer = Tracer::new(None);
        let records = run_episodes_with(&scene, episodes, envs, seed, 1, |env, out| {
            policy.act(env, out)?;
            tracer.record(env, out)
        })
        .unwrap();
        let dir = std::env::temp_dir().join(format!("lagrasp-trace-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("trace.csv");
        tracer.write_csv(&path, &records).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        let rows: Vec<Vec<f32>> = text
            .lines()
            .skip(1)
            .map(|l| {
                l.split(',')
                    .map(|x| x.parse().unwrap_or(f32::NAN))
                    .collect()
            })
            .collect();
        // Every kept episode appears with its steps 0..steps in order, and nothing else does.
        let mut per_env = vec![0usize; envs];
        let mut at = 0;
        for r in &records {
            let ep = per_env[r.env];
            per_env[r.env] += 1;
            let mine: Vec<&Vec<f32>> = rows
                .iter()
                .filter(|x| x[0] as usize == r.env && x[1] as usize == ep)
                .collect();
            assert_eq!(mine.len(), r.steps as usize, "env {} episode {ep}", r.env);
            for (t, x) in mine.iter().enumerate() {
                assert_eq!(x[2] as usize, t);
                assert_eq!(x[11] as u8, u8::from(r.success));
                assert!(x[10].is_nan(), "no critic, no value");
            }
            at += mine.len();
        }
        assert_eq!(at, rows.len());
        // The oracle grasps: each success ends with the hand at the glass and a closing action
        // (the fingers touch it only after that last action, so the recorded state has none).
        let wins: Vec<_> = records.iter().filter(|r| r.success).collect();
        assert!(
            !wins.is_empty(),
            "the scripted policy should grasp some of {episodes}"
        );
        for x in rows.iter().filter(|x| x[11] == 1.0) {
            let last = rows
                .iter()
                .filter(|y| y[0] == x[0] && y[1] == x[1])
                .map(|y| y[2])
                .fold(0.0, f32::max);
            if x[2] == last {
                assert!(
                    x[9] > 0.0,
                    "the hand closes on a success's last step: {x:?}"
                );
                assert!(x[5] < 0.05, "hand at the glass before a success: {x:?}");
            }
        }
    }

    #[test]
    fn a_hand_that_closes_at_the_start_parks_and_a_moving_arm_does_not() {
        let scene = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
        let parked = |action: [f32; 2]| {
            let mut tracer = Tracer::new(None);
            let records = run_episodes_with(&scene, 4, 2, 9, 1, |env, out| {
                *out = vec![action; env.len()];
                tracer.record(env, out)
            })
            .unwrap();
            tracer.parked_share(&records, 1.0)
        };
        // `close_motion = "hold"`: closing every step never moves the shoulder.
        assert_eq!(parked([1.0, 1.0]), 1.0);
        // Into the joint limit at the start (the window's low end).
        assert_eq!(parked([-1.0, -1.0]), 1.0);
        assert_eq!(parked([0.5, -1.0]), 0.0);
    }

    #[test]
    fn action_noise_is_seeded_clipped_and_off_at_zero() {
        let base = vec![[0.0f32, 0.9]; 64];
        let noisy = |sigma: f32, seed: u64| {
            let mut a = base.clone();
            ActionNoise::new(sigma, seed).apply(&mut a);
            a
        };
        assert_eq!(noisy(0.0, 1), base);
        let a = noisy(0.35, 1);
        assert_eq!(a, noisy(0.35, 1), "seeded");
        assert_ne!(a, noisy(0.35, 2));
        assert!(a.iter().flatten().all(|x| (-1.0..=1.0).contains(x)));
        // Near the bound some draws clip at 1; the others spread around the action.
        assert!(a.iter().any(|x| x[1] == 1.0) && a.iter().any(|x| x[1] < 0.9));
        let mean = a.iter().map(|x| x[0] as f64).sum::<f64>() / 64.0;
        assert!(mean.abs() < 0.15, "{mean}");
    }
}
