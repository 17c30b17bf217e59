//! Baseline policies for `eval`: the scripted oracle and uniform random actions; and π's
//! Gaussian exploration around any action ([`explore`]), which training, imagination and
//! `eval --noise` share.
//!
//! The scripted policy reads privileged state (where the glass is), which the learner never
//! sees: it turns the shoulder until the hand centre is at the glass, then closes the hand.
//! It is the proof that the task is solvable in this physics.

use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_pcg::Pcg64;

use crate::sim::{env_seed, PrivilegedState, VecEnv};

/// a ~ π: `mean` plus N(0, σ²) noise per component (§IV-A, §V: σ = 0.35), clipped to [-1, 1]
/// (PAPER-NOTES); the components' draws come from `rng` in order.
pub fn explore(mean: &[f32; 2], sigma: f32, rng: &mut impl Rng) -> [f32; 2] {
    std::array::from_fn(|k| {
        let z: f32 = rng.sample(StandardNormal);
        (mean[k] + sigma * z).clamp(-1.0, 1.0)
    })
}

/// Angle error [deg] below which the scripted policy closes the hand.
pub const SCRIPTED_CLOSE_TOLERANCE_DEG: f32 = 1.0;

/// The oracle's action: a = (a_shoulder, a_hand).
pub fn scripted_action(p: &PrivilegedState, max_step_deg: f32) -> [f32; 2] {
    aimed_action(p, max_step_deg, 0.0, SCRIPTED_CLOSE_TOLERANCE_DEG)
}

/// The oracle aimed `margin_deg` short of the glass: it turns the shoulder towards that aim and
/// closes the hand once within `tol_deg` of it (the scripted oracle is margin 0, tolerance
/// [`SCRIPTED_CLOSE_TOLERANCE_DEG`]; `examples/careful_oracle.rs` and `calibrate_scene.rs` try
/// others under §V's noise).
pub fn aimed_action(
    p: &PrivilegedState,
    max_step_deg: f32,
    margin_deg: f32,
    tol_deg: f32,
) -> [f32; 2] {
    let err = p.glass_deg - margin_deg - p.shoulder_deg;
    if err.abs() < tol_deg {
        [0.0, 1.0]
    } else {
        [(err / max_step_deg).clamp(-1.0, 1.0), -1.0]
    }
}

/// A policy that `eval` can run over a [`VecEnv`].
pub enum BaselinePolicy {
    Scripted,
    /// Uniform actions in [-1, 1]^2, one RNG per environment (independent of thread count).
    Random(Vec<Pcg64>),
}

impl BaselinePolicy {
    /// Parses `scripted` or `random`.
    pub fn parse(name: &str, envs: usize, seed: u64) -> anyhow::Result<Self> {
        match name {
            "scripted" => Ok(Self::Scripted),
            "random" => Ok(Self::Random(
                (0..envs as u64)
                    .map(|i| Pcg64::seed_from_u64(env_seed(seed ^ 0x5241_4e44, i)))
                    .collect(),
            )),
            other => anyhow::bail!("unknown policy `{other}`: expected `scripted` or `random`"),
        }
    }

    /// Actions for every environment of `env`.
    pub fn act(&mut self, env: &VecEnv, out: &mut Vec<[f32; 2]>) {
        out.clear();
        match self {
            Self::Scripted => out.extend(
                env.worlds()
                    .iter()
                    .map(|w| scripted_action(&w.privileged(), w.scene().arm.max_step_deg)),
            ),
            Self::Random(rngs) => out.extend(
                rngs.iter_mut()
                    .map(|r| [r.random_range(-1.0..=1.0), r.random_range(-1.0..=1.0)]),
            ),
        }
    }
}
