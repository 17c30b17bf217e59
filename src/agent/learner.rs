//! The learner a run uses: [`Learner`] is the hand-written CPU learner or the burn learner,
//! whichever the device gives (both compute the updates of `agent::cacla`, and both start from
//! the same networks for a seed); [`LearnerState`] is its checkpointed state.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::burn_learner::{BurnLearner, LearnerBytes};
use super::cacla::{CaclaConfig, LatentBatch, PixelBatch, UpdateStats};
use super::cpu_learner::{CpuLearner, CpuLearnerState, Networks};
use super::nets::{ACTIONS, LATENT};
use crate::gpu::ComputeDevice;

/// Which learner runs the updates.
#[derive(Clone, Debug)]
pub enum LearnerBackend {
    /// [`CpuLearner`]: the hand-written CPU path.
    Cpu,
    /// [`BurnLearner`] on a burn device (wgpu on a GPU; `flex` for reference runs).
    Burn(burn::tensor::Device),
}

impl LearnerBackend {
    fn kind(&self) -> &'static str {
        match self {
            Self::Cpu => "hand-written CPU",
            Self::Burn(_) => "burn",
        }
    }

    /// The learner of a compute device: hand-written on the CPU, burn-wgpu on the GPU.
    pub fn for_device(d: &ComputeDevice) -> Result<Self> {
        Ok(match d {
            ComputeDevice::Cpu => Self::Cpu,
            ComputeDevice::Gpu(_) => Self::Burn(d.burn_device()?),
        })
    }
}

/// A learner's whole state (checkpoints): networks, optimiser moments, target copy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum LearnerState {
    Cpu(CpuLearnerState),
    Burn(LearnerBytes),
}

impl LearnerState {
    fn kind(&self) -> &'static str {
        match self {
            Self::Cpu(_) => "hand-written CPU",
            Self::Burn(_) => "burn",
        }
    }
}

/// What only the CPU learner runs: `cacla.latent_lr_scale` other than 1.
fn cpu_only(cfg: &CaclaConfig, backend: &LearnerBackend) -> Result<()> {
    if matches!(backend, LearnerBackend::Burn(_)) && cfg.latent_lr_scale != 1.0 {
        bail!(
            "field `cacla.latent_lr_scale` = {} is run by the CPU learner only: train with \
             --device cpu, or leave it at 1",
            cfg.latent_lr_scale
        );
    }
    Ok(())
}

/// The networks, their optimisers and the target critic (see the module doc).
#[allow(clippy::large_enum_variant)] // one per run, never moved in a loop
pub enum Learner {
    Cpu(CpuLearner),
    Burn(Box<BurnLearner>),
}

impl Learner {
    /// Fresh networks on `backend`: [`super::burn_learner::initial_networks`]`(seed)`, with the
    /// actor's output layer redrawn from U(-b, b), b = [`CaclaConfig::actor_out_init`].
    pub fn new(cfg: CaclaConfig, backend: &LearnerBackend, seed: u64) -> Result<Self> {
        let n = Self::initial_networks(&cfg, seed);
        Self::with_networks(cfg, backend, &n)
    }

    /// The networks [`Self::new`] starts from.
    pub fn initial_networks(cfg: &CaclaConfig, seed: u64) -> Networks {
        let mut n = super::burn_learner::initial_networks(seed);
        n.init_actor_output(cfg.actor_out_init, seed);
        n
    }

    /// A learner with the given networks and fresh optimisers (a policy loaded for `eval`).
    pub fn with_networks(cfg: CaclaConfig, backend: &LearnerBackend, n: &Networks) -> Result<Self> {
        cpu_only(&cfg, backend)?;
        Ok(match backend {
            LearnerBackend::Cpu => Self::Cpu(CpuLearner::new(cfg, n.clone())?),
            LearnerBackend::Burn(d) => Self::Burn(Box::new(BurnLearner::with_networks(cfg, d, n)?)),
        })
    }

    /// A learner restored from [`Self::state`] on the same kind of backend.
    pub fn from_state(cfg: CaclaConfig, backend: &LearnerBackend, s: LearnerState) -> Result<Self> {
        cpu_only(&cfg, backend)?;
        Ok(match (backend, s) {
            (LearnerBackend::Cpu, LearnerState::Cpu(s)) => {
                Self::Cpu(CpuLearner::from_state(cfg, s)?)
            }
            (LearnerBackend::Burn(d), LearnerState::Burn(b)) => {
                Self::Burn(Box::new(BurnLearner::from_bytes(cfg, d, &b)?))
            }
            (b, s) => bail!(
                "the checkpoint holds the {} learner's state, but this device runs the {} learner: \
                 resume with the --device the run was trained on",
                s.kind(),
                b.kind()
            ),
        })
    }

    /// Tells a restored learner how many Eq. 5 updates it had made (`cacla.encoder_delay`
    /// counts them): the burn learner's checkpoint holds burn's Adam state, not the count; the
    /// CPU learner has it in its Adam steps, and ignores this.
    pub fn set_pixel_updates(&mut self, n: u64) {
        if let Self::Burn(l) = self {
            l.set_pixel_updates(n);
        }
    }

    /// Everything needed to continue training.
    pub fn state(&self) -> Result<LearnerState> {
        Ok(match self {
            Self::Cpu(l) => LearnerState::Cpu(l.state()),
            Self::Burn(l) => LearnerState::Burn(l.to_bytes()?),
        })
    }

    /// The networks alone (policy files; portable between learners).
    pub fn networks(&self) -> Networks {
        match self {
            Self::Cpu(l) => l.nets.clone(),
            Self::Burn(l) => l.networks(),
        }
    }

    /// Which learner this is, for logs and benches.
    pub fn describe(&self) -> String {
        match self {
            Self::Cpu(l) => format!("cpu (hand-written, {})", l.simd.name()),
            Self::Burn(l) => format!("burn ({:?})", l.device),
        }
    }

    /// φ = f(s) for u8 frames `[N, 3, 32, 64]`, without gradients.
    pub fn encode(&self, frames: &[u8]) -> Result<Vec<[f32; LATENT]>> {
        match self {
            Self::Cpu(l) => Ok(l.encode(frames)),
            Self::Burn(l) => l.encode(frames),
        }
    }

    /// The actor's mean action Ac(φ) ∈ (−1, 1)² for each latent.
    pub fn act_mean(&self, phi: &[[f32; LATENT]]) -> Result<Vec<[f32; ACTIONS]>> {
        match self {
            Self::Cpu(l) => Ok(l.act_mean(phi)),
            Self::Burn(l) => l.act_mean(phi),
        }
    }

    /// V(φ) of the online critic head.
    pub fn value(&self, phi: &[[f32; LATENT]]) -> Result<Vec<f32>> {
        match self {
            Self::Cpu(l) => Ok(l.value(phi)),
            Self::Burn(l) => l.value(phi),
        }
    }

    /// The critic head's hidden ReLUs (of 20) that are > 0 for some φ of `phi`. V is linear in
    /// them, so 0 means V is one constant on these latents: δ then says nothing about the state,
    /// and CACLA's actor steps (taken where δ > 0) follow the noise (`losses.csv`'s
    /// `critic_live`).
    pub fn critic_live(&self, phi: &[[f32; LATENT]]) -> Result<usize> {
        match self {
            Self::Cpu(l) => Ok(l.critic_live(phi)),
            Self::Burn(l) => l.critic_live(phi),
        }
    }

    /// One Adam step of Eq. 5 on a pixel minibatch: reconstruction + weighted TD on V(f(s)).
    pub fn pixel_update(&mut self, b: &PixelBatch) -> Result<UpdateStats> {
        match self {
            Self::Cpu(l) => l.pixel_update(b),
            Self::Burn(l) => l.pixel_update(b),
        }
    }

    /// One latent step: the critic head on (φ, r, φ′) and CACLA's actor step where δ > 0.
    pub fn latent_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        match self {
            Self::Cpu(l) => l.latent_update(b),
            Self::Burn(l) => l.latent_update(b),
        }
    }

    /// The critic head's step alone on (φ, r, φ′): `observation = "state"`'s Eq. 5 update (no
    /// encoder, no decoder), on real transitions.
    pub fn critic_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        match self {
            Self::Cpu(l) => l.critic_update(b),
            Self::Burn(l) => l.critic_update(b),
        }
    }

    /// θ′ ← τθ + (1−τ)θ′ for the target copy (all of it; only f′ and V′ are read).
    pub fn update_target(&mut self) {
        match self {
            Self::Cpu(l) => l.update_target(),
            Self::Burn(l) => l.update_target(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    /// Both learners: every behaviour below must hold for each.
    fn backends() -> [LearnerBackend; 2] {
        [LearnerBackend::Cpu, LearnerBackend::Burn(Device::flex())]
    }

    fn one_hot(k: usize) -> [f32; LATENT] {
        let mut v = [0.0; LATENT];
        v[k] = 1.0;
        v
    }

    /// `actor_out_init`: the untrained policy's mean is ≈ 0 for every seed and state, where
    /// the framework's initialisation leaves a seed-dependent constant (|a| up to ~0.25).
    #[test]
    fn the_untrained_actor_is_centred() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let phi: Vec<[f32; LATENT]> = (0..32)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..2.0)))
            .collect();
        let mut largest_default = 0.0f32;
        for seed in 1..=6 {
            let l = Learner::new(CaclaConfig::default(), &LearnerBackend::Cpu, seed).unwrap();
            for a in l.act_mean(&phi).unwrap() {
                assert!(a.iter().all(|x| x.abs() < 0.02), "seed {seed}: {a:?}");
            }
            let keep = CaclaConfig {
                actor_out_init: 0.0,
                ..Default::default()
            };
            let l = Learner::new(keep, &LearnerBackend::Cpu, seed).unwrap();
            for a in l.act_mean(&phi).unwrap() {
                largest_default = a.iter().fold(largest_default, |m, x| m.max(x.abs()));
            }
        }
        assert!(largest_default > 0.1, "{largest_default}");
    }

    /// A 5-state chain k → k+1 with reward 1 on the terminal step from state 4: V*(k) = γ^(4−k).
    #[test]
    fn the_critic_learns_the_values_of_a_chain() {
        let cfg = CaclaConfig {
            lr_critic: 1e-2,
            tau: 0.1,
            ..Default::default()
        };
        for be in backends() {
            let mut l = Learner::new(cfg.clone(), &be, 3).unwrap();
            let phi: Vec<_> = (0..5).map(one_hot).collect();
            let phi_next: Vec<_> = (1..6).map(one_hot).collect();
            let r = [0.0, 0.0, 0.0, 0.0, 1.0];
            let terminal = [false, false, false, false, true];
            let a = [[0.0f32; 2]; 5];
            let w = [1.0f32; 5];
            for _ in 0..1500 {
                let b = LatentBatch {
                    phi: &phi,
                    phi_next: &phi_next,
                    a: &a,
                    r: &r,
                    terminal: &terminal,
                    weight: &w,
                };
                l.latent_update(&b).unwrap();
                l.update_target();
            }
            let v = l.value(&phi).unwrap();
            for (k, v) in v.iter().enumerate() {
                let want = 0.99f32.powi(4 - k as i32);
                assert!((v - want).abs() < 0.05, "{be:?}: V({k}) = {v}, want {want}");
            }
        }
    }

    /// `critic_live` counts the hidden units > 0 for some φ, the same in both learners: with
    /// 15 of the 20 biases at −100 (dead for every φ in [0, 1]¹⁶) and 5 at +100, it says 5.
    #[test]
    fn critic_live_counts_the_hidden_units_on_for_some_latent() {
        use super::super::cpu_learner::{t, NET_OFF};
        use super::super::nets::HEAD_HIDDEN;
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let phi: Vec<[f32; LATENT]> = (0..12)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0)))
            .collect();
        let cfg = CaclaConfig::default();
        let mut n = Learner::initial_networks(&cfg, 8);
        let mut counts = Vec::new();
        for be in backends() {
            let l = Learner::with_networks(cfg.clone(), &be, &n).unwrap();
            counts.push(l.critic_live(&phi).unwrap());
            assert_eq!(
                l.critic_live(&[]).unwrap(),
                0,
                "{be:?}: no latent, no live unit"
            );
        }
        assert_eq!(counts[0], counts[1], "the two learners disagree");
        for j in 0..HEAD_HIDDEN {
            n.net[NET_OFF[t::V1B] + j] = if j < 15 { -100.0 } else { 100.0 };
        }
        for be in backends() {
            let l = Learner::with_networks(cfg.clone(), &be, &n).unwrap();
            assert_eq!(l.critic_live(&phi).unwrap(), 5, "{be:?}");
        }
    }

    /// CACLA (Eq. 4): with δ < 0 everywhere the actor does not move; with δ > 0 it moves toward a.
    #[test]
    fn cacla_moves_the_actor_only_where_delta_is_positive() {
        for be in backends() {
            let mut l = Learner::new(CaclaConfig::default(), &be, 5).unwrap();
            let phi: Vec<_> = (0..4).map(one_hot).collect();
            let a = [[0.9f32, -0.9]; 4];
            let before = l.act_mean(&phi).unwrap();
            let batch = |r: &'static [f32; 4]| (phi.clone(), r);
            let (p, r) = batch(&[-100.0; 4]);
            let st = l
                .latent_update(&LatentBatch {
                    phi: &p,
                    phi_next: &p,
                    a: &a,
                    r,
                    terminal: &[true; 4],
                    weight: &[1.0; 4],
                })
                .unwrap();
            assert_eq!(st.positive, 0);
            assert_eq!(
                l.act_mean(&phi).unwrap(),
                before,
                "the actor moved with δ < 0"
            );
            for _ in 0..50 {
                let st = l
                    .latent_update(&LatentBatch {
                        phi: &p,
                        phi_next: &p,
                        a: &a,
                        r: &[100.0; 4],
                        terminal: &[true; 4],
                        weight: &[1.0; 4],
                    })
                    .unwrap();
                assert_eq!(st.positive, 4);
            }
            let after = l.act_mean(&phi).unwrap();
            for (b, f) in before.iter().zip(&after) {
                let dist = |x: &[f32; 2]| (x[0] - 0.9).abs() + (x[1] + 0.9).abs();
                assert!(dist(f) < dist(b) - 0.01, "{be:?}: {b:?} -> {f:?}");
            }
        }
    }

    /// Save → load gives a learner that acts, values and learns exactly like the original.
    #[test]
    fn a_restored_learner_continues_bit_identically() {
        for be in backends() {
            let mut a = Learner::new(CaclaConfig::default(), &be, 4).unwrap();
            let phi: Vec<_> = (0..6).map(one_hot).collect();
            let run = |l: &mut Learner| {
                for _ in 0..3 {
                    l.latent_update(&LatentBatch {
                        phi: &phi,
                        phi_next: &phi,
                        a: &[[0.3, -0.2]; 6],
                        r: &[1.0, -1.0, 0.5, 2.0, 0.0, 1.0],
                        terminal: &[false; 6],
                        weight: &[1.0; 6],
                    })
                    .unwrap();
                    l.update_target();
                }
                (l.act_mean(&phi).unwrap(), l.value(&phi).unwrap())
            };
            run(&mut a);
            let state = a.state().unwrap();
            let mut b = Learner::from_state(CaclaConfig::default(), &be, state.clone()).unwrap();
            assert_eq!(b.act_mean(&phi).unwrap(), a.act_mean(&phi).unwrap());
            assert_eq!(
                run(&mut a),
                run(&mut b),
                "Adam state or targets differ after a restore"
            );
            let mut broken = state.clone();
            match &mut broken {
                LearnerState::Cpu(s) => s.networks.actor.truncate(10),
                LearnerState::Burn(b) => b.actor.truncate(10),
            }
            let e = Learner::from_state(CaclaConfig::default(), &be, broken)
                .err()
                .expect("a truncated actor must not load")
                .to_string();
            assert!(e.contains("actor"), "{e}");
            // A state from the other learner is refused with a message saying so.
            let other = match be {
                LearnerBackend::Cpu => LearnerBackend::Burn(Device::flex()),
                LearnerBackend::Burn(_) => LearnerBackend::Cpu,
            };
            let e = Learner::from_state(CaclaConfig::default(), &other, state)
                .err()
                .expect("a state of the other learner must not load")
                .to_string();
            assert!(e.contains("--device"), "{e}");
        }
    }

    /// A NaN reaching a loss stops the update with an error that says so.
    #[test]
    fn a_nan_loss_is_an_error() {
        for be in backends() {
            let mut l = Learner::new(CaclaConfig::default(), &be, 2).unwrap();
            let phi: Vec<_> = (0..3).map(one_hot).collect();
            let e = l
                .latent_update(&LatentBatch {
                    phi: &phi,
                    phi_next: &phi,
                    a: &[[0.0; 2]; 3],
                    r: &[0.0, f32::NAN, 0.0],
                    terminal: &[false; 3],
                    weight: &[1.0; 3],
                })
                .expect_err("a NaN reward must not train")
                .to_string();
            assert!(e.contains("NaN") && e.contains("diverged"), "{e}");
        }
    }

    /// `cacla.encoder_delay = 2` in both learners: the first two Eq. 5 updates leave f as it
    /// was and train the rest, the third moves f; the two learners agree to float rounding; and
    /// a learner restored after the first update, told its count, goes on bit for bit as the
    /// one that never stopped (the burn learner's checkpoint does not hold the count).
    #[test]
    fn encoder_delay_holds_the_encoder_in_both_learners() {
        use super::super::cpu_learner::{t, NET_OFF};
        use crate::render::cpu::CpuRenderer;
        use crate::scene::SceneSpec;
        use crate::sim::VecEnv;
        let sc = SceneSpec::default_scene();
        let env = VecEnv::new(&sc, 8, 4, 2).unwrap();
        let mut frames = Vec::new();
        env.render_cpu(&CpuRenderer::new(&sc), &mut frames);
        let n = 8;
        let r: Vec<f32> = (0..n).map(|i| [0.0, 10.0, -10.0, 0.3][i % 4]).collect();
        let b = PixelBatch {
            s: (&frames).into(),
            s_next: (&frames).into(),
            a: &vec![[0.0; 2]; n],
            r: &r,
            terminal: &vec![false; n],
            weight: &vec![1.0; n],
        };
        let cfg = CaclaConfig {
            encoder_delay: 2,
            ..Default::default()
        };
        let f = 0..NET_OFF[t::DFW];
        let mut ends = Vec::new();
        for be in backends() {
            let mut l = Learner::new(cfg.clone(), &be, 6).unwrap();
            let mut restored: Option<Learner> = None;
            for k in 0..3 {
                let before = l.networks().net;
                l.pixel_update(&b).unwrap();
                match restored.as_mut() {
                    None => {
                        let mut r = Learner::from_state(cfg.clone(), &be, l.state().unwrap());
                        r.as_mut().unwrap().set_pixel_updates(1);
                        restored = r.ok();
                    }
                    Some(r) => {
                        r.pixel_update(&b).unwrap();
                    }
                }
                let after = l.networks().net;
                assert_eq!(
                    after[f.clone()] != before[f.clone()],
                    k == 2,
                    "{be:?}: update {k}"
                );
                assert!(after[f.end..] != before[f.end..], "{be:?}: update {k}");
            }
            let restored = restored.unwrap().networks();
            assert!(
                restored == l.networks(),
                "{be:?}: the restored learner differs"
            );
            ends.push(l.networks().net);
        }
        let d = ends[0]
            .iter()
            .zip(&ends[1])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(d < 1e-5, "the two learners differ by {d}");
    }

    #[test]
    fn the_reconstruction_loss_falls_on_real_frames() {
        use crate::render::cpu::CpuRenderer;
        use crate::scene::SceneSpec;
        use crate::sim::VecEnv;
        let sc = SceneSpec::default_scene();
        let env = VecEnv::new(&sc, 16, 9, 2).unwrap();
        let mut frames = Vec::new();
        env.render_cpu(&CpuRenderer::new(&sc), &mut frames);
        for be in backends() {
            let mut l = Learner::new(CaclaConfig::default(), &be, 1).unwrap();
            let n = 16;
            let b = PixelBatch {
                s: (&frames).into(),
                s_next: (&frames).into(),
                a: &vec![[0.0; 2]; n],
                r: &vec![0.0; n],
                terminal: &vec![false; n],
                weight: &vec![1.0; n],
            };
            let first = l.pixel_update(&b).unwrap().rec_loss;
            let mut last = first;
            for _ in 0..60 {
                last = l.pixel_update(&b).unwrap().rec_loss;
            }
            // 60 Adam steps at lr 1e-3 with λ_rec = 0.1 (measured: 0.070 -> 0.052 after 40).
            assert!(last < 0.8 * first, "{be:?}: L_rec {first} -> {last}");
        }
    }
}
