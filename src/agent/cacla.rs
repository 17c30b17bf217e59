//! The learner of Deep ICAC: the jointly trained autoencoder + critic (Eq. 5) and the CACLA actor
//! (Eq. 2-4), with a Polyak-averaged target critic.
//!
//! - TD target: y = r + γ V′(s′) (Eq. 2), no bootstrap past a terminal; δ = y − V(s).
//! - Pixel update (Eq. 5): L = λ_rec·L_rec + λ_critic·L_critic on a minibatch of B_pixel, with
//!   L_rec the mean squared reconstruction error and L_critic the importance-weighted mean of δ².
//! - Latent update: the critic head on φ from B_latent (weighted δ²), and CACLA (Eq. 4): the actor
//!   regresses toward the taken action only where δ > 0.
//! - Targets: V′ = (f′, V′) is a copy of the encoder and the critic head, θ′ ← τθ + (1−τ)θ′.

use anyhow::{bail, Result};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::nets::{
    actor, frames_to_tensor, initialise_now, polyak_update, rows_to_tensor, tensor_to_rows,
    tensor_to_vec, AutoencoderCritic, Head, ACTIONS, LATENT,
};

/// Hyperparameters of the learner (paper §V unless said otherwise).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CaclaConfig {
    /// Discount γ (§V: 0.99).
    pub gamma: f32,
    /// Target-network rate τ (§V: 1e-3).
    pub tau: f32,
    /// Adam learning rate of the encoder, decoder and critic (§V: 1e-3).
    pub lr_critic: f64,
    /// Adam learning rate of the actor (§V: 1e-4).
    pub lr_actor: f64,
    /// λ_rec of Eq. 5 (§V: 0.1).
    pub lambda_rec: f32,
    /// λ_critic of Eq. 5 (§V: 1).
    pub lambda_critic: f32,
    /// Adam's ε (burn's default 1e-5; Keras, the author's framework, uses 1e-7: open).
    pub adam_eps: f32,
}

impl Default for CaclaConfig {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            tau: 1e-3,
            lr_critic: 1e-3,
            lr_actor: 1e-4,
            lambda_rec: 0.1,
            lambda_critic: 1.0,
            adam_eps: 1e-5,
        }
    }
}

/// A pixel minibatch: frames `[B, 3, 32, 64]` u8, s′ the same, and per-row data.
pub struct PixelBatch<'a> {
    pub s: &'a [u8],
    pub s_next: &'a [u8],
    pub a: &'a [[f32; 2]],
    pub r: &'a [f32],
    pub terminal: &'a [bool],
    /// Importance weights (PER); all 1 for uniform replay.
    pub weight: &'a [f32],
}

/// A latent minibatch.
pub struct LatentBatch<'a> {
    pub phi: &'a [[f32; LATENT]],
    pub phi_next: &'a [[f32; LATENT]],
    pub a: &'a [[f32; 2]],
    pub r: &'a [f32],
    pub terminal: &'a [bool],
    pub weight: &'a [f32],
}

/// What one update reports.
#[derive(Clone, Debug, Default)]
pub struct UpdateStats {
    pub rec_loss: f32,
    pub critic_loss: f32,
    pub actor_loss: f32,
    /// δ = y − V(s) of each row, before the update (new PER priorities).
    pub td_error: Vec<f32>,
    /// Rows where δ > 0 (CACLA's actor targets).
    pub positive: usize,
}

/// A learner's state as burnpack blobs (see [`Learner::to_bytes`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerBytes {
    pub net: Vec<u8>,
    pub actor: Vec<u8>,
    pub target: Vec<u8>,
    pub net_opt: Vec<u8>,
    pub actor_opt: Vec<u8>,
}

/// The networks, their optimisers and the target critic.
pub struct Learner {
    pub cfg: CaclaConfig,
    /// The autodiff device everything trains on.
    pub device: Device,
    pub net: AutoencoderCritic,
    pub actor: Head,
    /// (f′, g, V′): the target copy; only its encoder and critic are used.
    pub target: AutoencoderCritic,
    net_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
}

fn adam(eps: f32) -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(eps).init()
}

fn column(v: &[f32], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v.to_vec(), [v.len(), 1]), device)
}

fn not_done(t: &[bool], device: &Device) -> Tensor<2> {
    let v: Vec<f32> = t.iter().map(|&d| if d { 0.0 } else { 1.0 }).collect();
    column(&v, device)
}

fn scalar(t: Tensor<1>, what: &str) -> Result<f32> {
    let v: f32 = t.into_scalar::<f32>();
    if !v.is_finite() {
        bail!("the {what} is {v}: training diverged");
    }
    Ok(v)
}

impl Learner {
    /// Fresh networks on `device` (made autodiff here), seeded by `seed`.
    pub fn new(cfg: CaclaConfig, device: &Device, seed: u64) -> Self {
        // burn draws initial weights from the device's one global RNG: seed it and initialise
        // under a lock, so learners built on other threads at the same time (parallel tests,
        // several runs in one process) cannot interleave their draws.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _guard = INIT.lock().unwrap_or_else(|p| p.into_inner());
        device.seed(seed);
        let device = device.clone().autodiff();
        let net = AutoencoderCritic::new(&device);
        initialise_now(&net);
        let actor = actor(&device);
        initialise_now(&actor);
        let target = net.valid();
        Self {
            actor,
            net_opt: adam(cfg.adam_eps),
            actor_opt: adam(cfg.adam_eps),
            cfg,
            device,
            net,
            target,
        }
    }

    /// φ = f(s) for u8 frames `[N, 3, 32, 64]`, without gradients.
    pub fn encode(&self, frames: &[u8]) -> Result<Vec<[f32; LATENT]>> {
        let enc = self.net.encoder.valid();
        let d = self.device.clone().inner();
        tensor_to_rows(enc.forward(frames_to_tensor(frames, &d)))
    }

    /// The actor's mean action Ac(φ) ∈ (−1, 1)² for each latent.
    pub fn act_mean(&self, phi: &[[f32; LATENT]]) -> Result<Vec<[f32; ACTIONS]>> {
        let a = self.actor.valid();
        let d = self.device.clone().inner();
        tensor_to_rows(a.forward_tanh(rows_to_tensor(phi, &d)))
    }

    /// V(φ) of the online critic head.
    pub fn value(&self, phi: &[[f32; LATENT]]) -> Result<Vec<f32>> {
        let c = self.net.critic.valid();
        let d = self.device.clone().inner();
        tensor_to_vec(c.forward(rows_to_tensor(phi, &d)))
    }

    /// One Adam step of Eq. 5 on a pixel minibatch: reconstruction + weighted TD on V(f(s)).
    pub fn pixel_update(&mut self, b: &PixelBatch) -> Result<UpdateStats> {
        let inner = self.device.clone().inner();
        // y = r + γ (1 − terminal) V′(f′(s′)), from the target networks (no gradients).
        let phi_next = self
            .target
            .encoder
            .forward(frames_to_tensor(b.s_next, &inner));
        let v_next = self.target.critic.forward(phi_next);
        let y = column(b.r, &inner)
            + v_next
                .mul(not_done(b.terminal, &inner))
                .mul_scalar(self.cfg.gamma);
        let y = Tensor::from_inner(y);

        let s = frames_to_tensor(b.s, &self.device);
        let phi = self.net.encoder.forward(s.clone());
        let rec = self.net.decoder.forward(phi.clone());
        let v = self.net.critic.forward(phi);
        let delta = y - v;
        let w = column(b.weight, &self.device);
        let l_critic = delta.clone().powi_scalar(2).mul(w).mean();
        let l_rec = (rec - s).powi_scalar(2).mean();
        let loss = l_rec.clone().mul_scalar(self.cfg.lambda_rec)
            + l_critic.clone().mul_scalar(self.cfg.lambda_critic);
        let td_error = tensor_to_vec(delta.detach().inner())?;
        let mut grads = loss.backward();
        let rec_loss = scalar(l_rec.detach().inner(), "reconstruction loss")?;
        let critic_loss = scalar(l_critic.detach().inner(), "critic loss")?;
        let g = GradientsParams::from_module(&mut grads, &self.net);
        self.net = self.net_opt.step(self.cfg.lr_critic, self.net.clone(), g);
        Ok(UpdateStats {
            positive: td_error.iter().filter(|&&d| d > 0.0).count(),
            rec_loss,
            critic_loss,
            td_error,
            actor_loss: 0.0,
        })
    }

    /// One latent step: the critic head on (φ, r, φ′) and CACLA's actor step where δ > 0.
    pub fn latent_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        let inner = self.device.clone().inner();
        let v_next = self
            .target
            .critic
            .forward(rows_to_tensor(b.phi_next, &inner));
        let y = column(b.r, &inner)
            + v_next
                .mul(not_done(b.terminal, &inner))
                .mul_scalar(self.cfg.gamma);
        let y = Tensor::from_inner(y);
        let phi = rows_to_tensor(b.phi, &self.device);
        let v = self.net.critic.forward(phi.clone());
        let delta = y - v;
        let w = column(b.weight, &self.device);
        let l_critic = delta.clone().powi_scalar(2).mul(w).mean();
        let td_error = tensor_to_vec(delta.detach().inner())?;
        let mut grads = l_critic.backward();
        let critic_loss = scalar(l_critic.detach().inner(), "latent critic loss")?;
        let g = GradientsParams::from_module(&mut grads, &self.net.critic);
        self.net = self.net_opt.step(self.cfg.lr_critic, self.net.clone(), g);

        // CACLA (Eq. 4): if δ > 0, move Ac(φ) toward the action taken.
        let pos: Vec<usize> = (0..td_error.len()).filter(|&i| td_error[i] > 0.0).collect();
        let mut actor_loss = 0.0;
        if !pos.is_empty() {
            let phi_p: Vec<[f32; LATENT]> = pos.iter().map(|&i| b.phi[i]).collect();
            let a_p: Vec<[f32; ACTIONS]> = pos.iter().map(|&i| b.a[i]).collect();
            let out = self
                .actor
                .forward_tanh(rows_to_tensor(&phi_p, &self.device));
            let l = (out - rows_to_tensor(&a_p, &self.device))
                .powi_scalar(2)
                .mean();
            let mut grads = l.backward();
            actor_loss = scalar(l.detach().inner(), "actor loss")?;
            let g = GradientsParams::from_module(&mut grads, &self.actor);
            self.actor = self
                .actor_opt
                .step(self.cfg.lr_actor, self.actor.clone(), g);
        }
        Ok(UpdateStats {
            positive: pos.len(),
            critic_loss,
            actor_loss,
            td_error,
            rec_loss: 0.0,
        })
    }

    /// Everything the learner knows, as named burnpack blobs: the online networks, the target
    /// copy and both Adam states (for checkpoints).
    pub fn to_bytes(&self) -> Result<LearnerBytes> {
        let e = |what: &str, err: burn::store::RecordError| {
            anyhow::anyhow!("cannot serialise the {what}: {err:?}")
        };
        Ok(LearnerBytes {
            net: self
                .net
                .clone()
                .into_record()
                .into_bytes()
                .map_err(|x| e("networks", x))?
                .to_vec(),
            actor: self
                .actor
                .clone()
                .into_record()
                .into_bytes()
                .map_err(|x| e("actor", x))?
                .to_vec(),
            target: self
                .target
                .clone()
                .into_record()
                .into_bytes()
                .map_err(|x| e("target", x))?
                .to_vec(),
            net_opt: self
                .net_opt
                .into_bytes()
                .map_err(|x| e("critic optimiser", x))?
                .to_vec(),
            actor_opt: self
                .actor_opt
                .into_bytes()
                .map_err(|x| e("actor optimiser", x))?
                .to_vec(),
        })
    }

    /// A learner on `device` restored from [`Self::to_bytes`].
    pub fn from_bytes(cfg: CaclaConfig, device: &Device, b: &LearnerBytes) -> Result<Self> {
        use burn::store::ModuleRecord;
        use burn::tensor::Bytes;
        let mut l = Self::new(cfg, device, 0);
        let rec = |what: &str, v: &[u8]| {
            ModuleRecord::from_bytes(Bytes::from_bytes_vec(v.to_vec()))
                .map_err(|err| anyhow::anyhow!("the checkpoint's {what} is unreadable: {err:?}"))
        };
        let load = |what: &str, err: burn::store::RecordError| {
            anyhow::anyhow!("the checkpoint's {what} does not fit the networks: {err:?}")
        };
        l.net = l
            .net
            .try_load_record(rec("networks", &b.net)?)
            .map_err(|x| load("networks", x))?;
        l.actor = l
            .actor
            .try_load_record(rec("actor", &b.actor)?)
            .map_err(|x| load("actor", x))?;
        l.target = l
            .target
            .try_load_record(rec("target", &b.target)?)
            .map_err(|x| load("target", x))?;
        l.net_opt = adam(l.cfg.adam_eps)
            .from_bytes(Bytes::from_bytes_vec(b.net_opt.clone()))
            .map_err(|x| load("critic optimiser", x))?;
        l.actor_opt = adam(l.cfg.adam_eps)
            .from_bytes(Bytes::from_bytes_vec(b.actor_opt.clone()))
            .map_err(|x| load("actor optimiser", x))?;
        Ok(l)
    }

    /// θ′ ← τθ + (1−τ)θ′ for the target encoder and critic.
    pub fn update_target(&mut self) {
        self.target = polyak_update(self.target.clone(), &self.net.valid(), self.cfg.tau);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_hot(k: usize) -> [f32; LATENT] {
        let mut v = [0.0; LATENT];
        v[k] = 1.0;
        v
    }

    /// A 5-state chain k → k+1 with reward 1 on the terminal step from state 4: V*(k) = γ^(4−k).
    #[test]
    fn the_critic_learns_the_values_of_a_chain() {
        let cfg = CaclaConfig {
            lr_critic: 1e-2,
            tau: 0.1,
            ..Default::default()
        };
        let mut l = Learner::new(cfg, &Device::flex(), 3);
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
            assert!((v - want).abs() < 0.05, "V({k}) = {v}, want {want}");
        }
    }

    /// CACLA (Eq. 4): with δ < 0 everywhere the actor does not move; with δ > 0 it moves toward a.
    #[test]
    fn cacla_moves_the_actor_only_where_delta_is_positive() {
        let mut l = Learner::new(CaclaConfig::default(), &Device::flex(), 5);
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
            assert!(dist(f) < dist(b) - 0.01, "{b:?} -> {f:?}");
        }
    }

    /// Save → load gives a learner that acts, values and learns exactly like the original.
    #[test]
    fn a_restored_learner_continues_bit_identically() {
        let d = Device::flex();
        let mut a = Learner::new(CaclaConfig::default(), &d, 4);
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
        let bytes = a.to_bytes().unwrap();
        let mut b = Learner::from_bytes(CaclaConfig::default(), &d, &bytes).unwrap();
        assert_eq!(b.act_mean(&phi).unwrap(), a.act_mean(&phi).unwrap());
        assert_eq!(
            run(&mut a),
            run(&mut b),
            "Adam state or targets differ after a restore"
        );
        let mut broken = bytes.clone();
        broken.actor.truncate(10);
        let e = Learner::from_bytes(CaclaConfig::default(), &d, &broken)
            .err()
            .expect("a truncated actor must not load")
            .to_string();
        assert!(e.contains("actor"), "{e}");
    }

    /// A NaN reaching a loss stops the update with an error that says so.
    #[test]
    fn a_nan_loss_is_an_error() {
        let mut l = Learner::new(CaclaConfig::default(), &Device::flex(), 2);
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

    #[test]
    fn the_reconstruction_loss_falls_on_real_frames() {
        use crate::render::cpu::CpuRenderer;
        use crate::scene::SceneSpec;
        use crate::sim::VecEnv;
        let sc = SceneSpec::default_scene();
        let env = VecEnv::new(&sc, 16, 9, 2).unwrap();
        let mut frames = Vec::new();
        env.render_cpu(&CpuRenderer::new(&sc), &mut frames);
        let mut l = Learner::new(CaclaConfig::default(), &Device::flex(), 1);
        let n = 16;
        let b = PixelBatch {
            s: &frames,
            s_next: &frames,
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
        assert!(last < 0.8 * first, "L_rec {first} -> {last}");
    }
}
