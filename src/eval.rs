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
            let learner = crate::run_dir::load_policy(std::path::Path::new(dir), device)?;
            return Ok(Self::Learned {
                learner: Box::new(learner),
                renderer: Box::new(Renderer::new(device, scene)?),
                frames: Vec::new(),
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
            } => {
                env.render(renderer, frames)?;
                let phi = learner.encode(frames)?;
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

#[cfg(test)]
mod tests {
    use super::*;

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
