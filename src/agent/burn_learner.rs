//! The burn learner: Deep ICAC's updates (Eq. 2-5) on burn's autodiff, for a GPU (burn-wgpu on
//! the shared [`crate::gpu::GpuContext`]) or burn's `flex` CPU backend.
//!
//! It is the reference the hand-written [`super::cpu_learner::CpuLearner`] is checked against
//! (`tests/learner.rs`): both start from [`initial_networks`] for a seed and apply the same
//! losses, Adam and Polyak rules to the same parameter layout.
//!
//! - TD target: y = r + γ V′(s′) (Eq. 2), no bootstrap past a terminal; δ = y − V(s).
//! - Pixel update (Eq. 5): L = λ_rec·L_rec + λ_critic·L_critic on a minibatch of B_pixel, with
//!   L_rec the squared reconstruction error per frame (summed, or averaged: `rec_reduction`) and L_critic the importance-weighted mean of δ².
//! - Latent update: the critic head on φ from B_latent (weighted δ²), and CACLA (Eq. 4): the actor
//!   regresses toward the taken action only where δ > 0.
//! - Targets: V′ = (f′, V′) is a copy of the encoder and the critic head, θ′ ← τθ + (1−τ)θ′.

use anyhow::Result;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use super::cacla::{CaclaConfig, LatentBatch, PixelBatch, UpdateStats};
use super::cpu_learner::{Networks, ACTOR_SIZES, NET_SIZES};
use super::nets::{
    actor, frames_to_tensor, initialise_now, polyak_update, rows_to_tensor, tensor_to_rows,
    tensor_to_vec, AutoencoderCritic, Head, ACTIONS, HEAD_HIDDEN, LATENT,
};

/// A learner's state as burnpack blobs (see [`BurnLearner::to_bytes`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LearnerBytes {
    pub net: Vec<u8>,
    pub actor: Vec<u8>,
    pub target: Vec<u8>,
    pub net_opt: Vec<u8>,
    pub actor_opt: Vec<u8>,
}

/// The networks, their optimisers and the target critic, on a burn device.
pub struct BurnLearner {
    pub cfg: CaclaConfig,
    /// The autodiff device everything trains on.
    pub device: Device,
    pub net: AutoencoderCritic,
    pub actor: Head,
    /// (f′, g, V′): the target copy; only its encoder and critic are used.
    pub target: AutoencoderCritic,
    net_opt: ModuleOptimizer,
    actor_opt: ModuleOptimizer,
    /// Eq. 5 updates made so far, for `cacla.encoder_delay` (the CPU learner counts them in its
    /// decoder's Adam steps). Not in [`LearnerBytes`]: a restored learner is told it
    /// ([`BurnLearner::set_pixel_updates`]).
    pixel_updates: u64,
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
    super::cacla::finite(t.into_scalar::<f32>(), what)
}

impl BurnLearner {
    /// A learner on `device` (made autodiff here) starting from [`initial_networks`]`(seed)`,
    /// the same networks the CPU learner starts from.
    pub fn new(cfg: CaclaConfig, device: &Device, seed: u64) -> Self {
        Self::with_networks(cfg, device, &initial_networks(seed))
            .expect("initial networks have the layout of Fig. 1")
    }

    /// Networks drawn by burn's initialisers on `device`, seeded by `seed`.
    fn fresh(cfg: CaclaConfig, device: &Device, seed: u64) -> Self {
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
            pixel_updates: 0,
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

    /// The critic head's hidden units (of 20) that are > 0 for some φ.
    pub fn critic_live(&self, phi: &[[f32; LATENT]]) -> Result<usize> {
        if phi.is_empty() {
            return Ok(0);
        }
        let c = self.net.critic.valid();
        let d = self.device.clone().inner();
        let h: Vec<[f32; HEAD_HIDDEN]> = tensor_to_rows(c.hidden(rows_to_tensor(phi, &d)))?;
        Ok((0..HEAD_HIDDEN)
            .filter(|&j| h.iter().any(|r| r[j] > 0.0))
            .count())
    }

    /// One Adam step of Eq. 5 on a pixel minibatch: reconstruction + weighted TD on V(f(s)).
    pub fn pixel_update(&mut self, b: &PixelBatch) -> Result<UpdateStats> {
        let inner = self.device.clone().inner();
        // y = r + γ (1 − terminal) V′(f′(s′)), from the target networks (no gradients).
        let phi_next = self
            .target
            .encoder
            .forward(frames_to_tensor(&b.s_next.packed(), &inner));
        let v_next = self.target.critic.forward(phi_next);
        let y = column(b.r, &inner)
            + v_next
                .mul(not_done(b.terminal, &inner))
                .mul_scalar(self.cfg.gamma);
        let y = Tensor::from_inner(y);

        let s = frames_to_tensor(&b.s.packed(), &self.device);
        // `encoder_delay`: f steps once the decoder has made that many steps. Until then φ is
        // cut from the graph, so f has no gradient and burn's Adam leaves it and its state as
        // they are (its first step is Adam's first, as in the CPU learner).
        let phi = self.net.encoder.forward(s.clone());
        let phi = match self.pixel_updates < self.cfg.encoder_delay as u64 {
            true => phi.detach(),
            false => phi,
        };
        let rec = self.net.decoder.forward(phi.clone());
        let v = self.net.critic.forward(phi);
        let delta = y - v;
        let w = column(b.weight, &self.device);
        let l_critic = delta.clone().powi_scalar(2).mul(w).mean();
        let l_rec = (rec - s)
            .powi_scalar(2)
            .mean()
            .mul_scalar(crate::render::FRAME_LEN as f32 / self.cfg.rec_reduction.per_frame());
        let loss = l_rec.clone().mul_scalar(self.cfg.lambda_rec)
            + l_critic.clone().mul_scalar(self.cfg.lambda_critic);
        let td_error = tensor_to_vec(delta.detach().inner())?;
        let mut grads = loss.backward();
        let rec_loss = scalar(l_rec.detach().inner(), "reconstruction loss")?;
        let critic_loss = scalar(l_critic.detach().inner(), "critic loss")?;
        let g = GradientsParams::from_module(&mut grads, &self.net);
        self.net = self.net_opt.step(self.cfg.lr_critic, self.net.clone(), g);
        self.pixel_updates += 1;
        Ok(UpdateStats::new(td_error, rec_loss, critic_loss, 0.0))
    }

    /// The Eq. 5 updates a restored learner had made (`encoder_delay` counts them).
    pub fn set_pixel_updates(&mut self, n: u64) {
        self.pixel_updates = n;
    }

    /// One latent step: the critic head on (φ, r, φ′) and CACLA's actor step where δ > 0.
    pub fn latent_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        self.latent_step(b, true)
    }

    /// The critic head's step alone (`observation = "state"`'s Eq. 5 update).
    pub fn critic_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        self.latent_step(b, false)
    }

    fn latent_step(&mut self, b: &LatentBatch, actor: bool) -> Result<UpdateStats> {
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
        let pos: Vec<usize> = (0..td_error.len())
            .filter(|&i| actor && td_error[i] > 0.0)
            .collect();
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
        Ok(UpdateStats::new(td_error, 0.0, critic_loss, actor_loss))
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
        let mut l = Self::fresh(cfg, device, 0);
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

    /// θ′ ← τθ + (1−τ)θ′ for the whole target copy (matched by ParamId: f′, g′ and V′; only f′ and V′ are read).
    pub fn update_target(&mut self) {
        self.target = polyak_update(self.target.clone(), &self.net.valid(), self.cfg.tau);
    }
}

/// A module's float parameters, in visit order, as flat vectors.
fn export<M: Module>(m: &M) -> Vec<Vec<f32>> {
    struct Export(Vec<Vec<f32>>);
    impl ModuleVisitor for Export {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let v = param.val().into_data().convert::<f32>();
            self.0.push(
                v.try_to_vec::<f32>()
                    .expect("float parameters read back as f32"),
            );
        }
    }
    let mut e = Export(Vec::new());
    m.visit(&mut e);
    e.0
}

/// Replaces a module's float parameters, in visit order, keeping their ids and shapes.
fn import<M: Module>(m: M, values: &[f32], sizes: &[usize]) -> M {
    struct Import<'a> {
        values: &'a [f32],
        sizes: &'a [usize],
        next: usize,
        at: usize,
    }
    impl ModuleMapper for Import<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let len = self.sizes[self.next];
            let v = self.values[self.at..self.at + len].to_vec();
            self.next += 1;
            self.at += len;
            param.map(|t| {
                let grad = t.is_require_grad();
                let shape = t.shape();
                assert_eq!(
                    shape.num_elements(),
                    len,
                    "parameter layout differs from burn's"
                );
                let n = Tensor::<D>::from_data(TensorData::new(v, shape), &t.device());
                if grad {
                    n.require_grad()
                } else {
                    n
                }
            })
        }
    }
    let mut i = Import {
        values,
        sizes,
        next: 0,
        at: 0,
    };
    let m = m.map(&mut i);
    assert_eq!(i.next, sizes.len(), "parameter count differs from burn's");
    m
}

fn flatten(v: Vec<Vec<f32>>, sizes: &[usize], what: &str) -> Vec<f32> {
    let got: Vec<usize> = v.iter().map(Vec::len).collect();
    assert_eq!(
        got, sizes,
        "the {what}'s burn layout differs from cpu_learner's"
    );
    v.concat()
}

/// The initial networks of a learner seeded with `seed`: burn's initialisers (Kaiming-uniform
/// convs, uniform dense layers) drawn on the `flex` device under a lock, in a fixed order, so a
/// seed gives the same networks to both learners whatever else runs at the same time.
pub fn initial_networks(seed: u64) -> Networks {
    BurnLearner::fresh(CaclaConfig::default(), &Device::flex(), seed).networks()
}

impl BurnLearner {
    /// The networks as flat vectors (cpu_learner's layout, which is burn's).
    pub fn networks(&self) -> Networks {
        Networks {
            net: flatten(export(&self.net), &NET_SIZES, "networks"),
            actor: flatten(export(&self.actor), &ACTOR_SIZES, "actor"),
            target: flatten(export(&self.target), &NET_SIZES, "target"),
        }
    }

    /// A learner on `device` with the given networks and fresh optimisers.
    pub fn with_networks(cfg: CaclaConfig, device: &Device, n: &Networks) -> Result<Self> {
        n.check()?;
        let mut l = Self::fresh(cfg, device, 0);
        l.net = import(l.net, &n.net, &NET_SIZES);
        l.actor = import(l.actor, &n.actor, &ACTOR_SIZES);
        l.target = import(l.target, &n.target, &NET_SIZES);
        Ok(l)
    }
}
