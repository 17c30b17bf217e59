//! `lagrasp inspect`: can a trained run's networks tell states apart?
//!
//! It renders a fixed, seeded set of states (E environments after 0..K uniform random steps,
//! the hand kept open), encodes them and reports how alive the encoder is, how much φ varies
//! across the states, and how much the critic's V(φ) and the actor's mean action vary with them.
//! An encoder whose φ is the same for every frame leaves the critic and actor blind: V and
//! Ac are then constants, and CACLA can only reinforce whatever the policy already does.
//!
//! It measures on the CPU twin of the networks (the same maths on every device, tested), in
//! one encoding pass.

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

use crate::agent::cacla::CaclaConfig;
use crate::agent::cpu_learner::CpuLearner;
use crate::agent::learner::Learner;
use crate::gpu::ComputeDevice;
use crate::render::Renderer;
use crate::run_state::latent_health;
use crate::scene::SceneSpec;
use crate::sim::VecEnv;

/// What [`inspect`] measured over its frames.
#[derive(Clone, Debug, Serialize)]
pub struct Inspection {
    pub frames: usize,
    /// Shares of live channels of conv 1-3 ([`CpuLearner::encoder_activity`]); `None` for a
    /// run of `observation = "state"`, which has no encoder (φ is the worlds' state).
    pub conv_live: Option<[f32; 3]>,
    /// φ's live share, spread and relative spread over the frames ([`latent_health`]).
    pub latent_live: f32,
    pub latent_spread: f32,
    pub latent_cv: f32,
    pub value_mean: f32,
    pub value_std: f32,
    /// The share of the critic head's 20 hidden units that are > 0 for some of the states
    /// ([`Learner::critic_live`]; 0: V is one constant on them).
    pub critic_live: f32,
    /// The actor's mean action Ac(φ): its mean and std over the frames, per action dimension.
    pub action_mean: [f32; 2],
    pub action_std: [f32; 2],
}

/// Encodes the states of `envs` environments after each of `0..steps` random steps (seeded)
/// and measures the networks of `learner` on them; with `state` (a run of `observation =
/// "state"`) φ is the worlds' state observation instead of the frames' encoding.
pub fn inspect(
    learner: &Learner,
    scene: &SceneSpec,
    envs: usize,
    steps: usize,
    seed: u64,
    state: Option<crate::sim::state::StateSpec>,
) -> Result<Inspection> {
    let mut env = VecEnv::new(scene, envs, seed, 1)?;
    let mut renderer = Renderer::new(&ComputeDevice::Cpu, scene)?;
    let mut rng = Pcg64::seed_from_u64(seed ^ 0x1A5_9EC7);
    let mut frames = Vec::new();
    let mut states = Vec::new();
    let mut outs = Vec::new();
    for step in 0..steps.max(1) {
        match state {
            Some(spec) => states.extend(env.states(spec)),
            None => {
                let mut f = Vec::new();
                env.render(&mut renderer, &mut f)?;
                frames.extend_from_slice(&f);
            }
        }
        if step + 1 < steps {
            let actions: Vec<[f32; 2]> = (0..envs)
                .map(|_| [rng.random_range(-1.0..1.0), -1.0])
                .collect();
            env.step(&actions, &mut outs);
        }
    }
    let cpu = CpuLearner::new(CaclaConfig::default(), learner.networks())?;
    let (conv_live, phi) = match state {
        Some(_) => (None, states),
        None => {
            let e = cpu.encoder_activity(&frames);
            (Some(e.conv_live), e.phi)
        }
    };
    let phi = &phi;
    let (latent_live, latent_spread, latent_cv) = latent_health(phi);
    let (value_mean, value_std) = mean_std(&cpu.value(phi));
    let critic_live = cpu.critic_live(phi) as f32 / crate::agent::nets::HEAD_HIDDEN as f32;
    let acts = cpu.act_mean(phi);
    let dims: [(f32, f32); 2] =
        std::array::from_fn(|k| mean_std(&acts.iter().map(|a| a[k]).collect::<Vec<_>>()));
    Ok(Inspection {
        frames: phi.len(),
        conv_live,
        latent_live,
        latent_spread,
        latent_cv,
        value_mean,
        value_std,
        critic_live,
        action_mean: dims.map(|d| d.0),
        action_std: dims.map(|d| d.1),
    })
}

fn mean_std(v: &[f32]) -> (f32, f32) {
    let n = v.len().max(1) as f32;
    let m = v.iter().sum::<f32>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / n).sqrt(),
    )
}
