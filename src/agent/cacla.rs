//! The learner of Deep ICAC: the jointly trained autoencoder + critic (Eq. 5) and the CACLA actor
//! (Eq. 2-4), with a Polyak-averaged target copy (f′, V′) of the encoder and critic.
//!
//! - TD target: y = r + γ V′(s′) (Eq. 2), no bootstrap past a terminal; δ = y − V(s).
//! - Pixel update (Eq. 5): L = λ_rec·L_rec + λ_critic·L_critic on a minibatch of B_pixel, with
//!   L_rec the squared reconstruction error per frame (summed, or averaged: `rec_reduction`) and L_critic the importance-weighted mean of δ².
//! - Latent update: the critic head on φ from B_latent (weighted δ²), and CACLA (Eq. 4): the actor
//!   regresses toward the taken action only where δ > 0.
//! - Targets: V′ = (f′, V′) is a copy of the encoder and the critic head, θ′ ← τθ + (1−τ)θ′.
//!
//! This module holds what both learners share: the config, the minibatch types and what an update
//! reports. Two learners compute the updates: `agent::cpu_learner` (hand-written, the CPU path)
//! and `agent::burn_learner` (burn's autodiff, the GPU path, also runnable on burn's `flex` CPU
//! backend as a reference); `agent::learner::Learner` is whichever the device gives.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use std::borrow::Cow;

use super::nets::LATENT;
use crate::render::FRAME_LEN;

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
    /// Bound b of the actor's output layer at initialisation: its weights and biases are drawn
    /// from U(-b, b), so the initial policy's mean is ≈ 0 for every state. Not in the paper; the
    /// DDPG paper's choice (Lillicrap et al. 2016, §7: 3e-3). With the framework's default
    /// initialisation (`0` keeps it) the untrained actor is a near-constant function whose
    /// output (|a| up to 0.25 by seed) drifts the shoulder to a joint limit and away from the
    /// glass for whole runs: the seed, not the method, decided whether a run ever met the glass.
    pub actor_out_init: f32,
    /// How L_rec of Eq. 5 reduces over a frame's 3·32·64 values (the minibatch is averaged
    /// either way). Eq. 5 prints the squared L2 norm ‖g(φ) − s‖², a sum (`sum`, the default);
    /// `mean` is the per-value mean (Keras's `mse`), 6144 times smaller. Measured: with `mean`
    /// and λ_rec = 0.1 the critic's gradient dominates the encoder and its latent collapses to
    /// one φ for every frame within ten episodes (docs/RESULTS.md).
    pub rec_reduction: RecReduction,
    /// A factor on the Adam learning rate (`lr_critic`) of φ's dense layer alone (the encoder's
    /// last: weights and biases); 1 (the default, the paper's single rate) changes nothing.
    /// Not in the paper. Measured (issue 37, docs/RESULTS.md "why φ dies in the first Eq. 5 updates"): that layer reads
    /// 4·32·64 = 8192 ReLU features, all ≥ 0, so Adam's early steps (≈ lr·sign(g) per weight)
    /// move a unit's pre-activation by ≈ lr·Σ h3 ≈ 0.3-0.7 per update, for every frame alike,
    /// whenever its gradient keeps one sign over the minibatch (the decoder's pull towards a
    /// smaller φ in the first updates, a ±10 reward's TD error): with `latent_bias_init = 1` φ
    /// lost 4 to 15 of its 16 units in 12 of 20 seeds within 500 updates. Adam's rate per
    /// layer scaled with its fan-in is μP's rule (Yang et al. 2022, "Tensor Programs V",
    /// Table 3). Measured, it is not a fix alone: at 0.1 (bias 1.0) seeds 6 and 8 of 1-8 still
    /// ended with 10 and 11 live units after 500 updates, and with `latent_bias_init = 3` seed
    /// 1's conv3 died instead (φ constant); `encoder_delay` is the fix. Run by the CPU
    /// learner only (`--device gpu` refuses a value other than 1).
    /// The checkpoint does not hold it (its format is unchanged): a resumed run takes it from
    /// its `config.toml`.
    #[serde(
        serialize_with = "crate::text_only::serialize",
        deserialize_with = "lr_scale_or_default"
    )]
    pub latent_lr_scale: f32,
    /// Eq. 5 updates in which the encoder f takes no step (the decoder and the critic head
    /// do), before it trains like the rest; 0 (the default, the paper) trains it from the
    /// first. Not in the paper. Why (issue 37, docs/RESULTS.md "why φ dies in the first Eq. 5 updates"): a random decoder
    /// turns any variation of φ into noise on every pixel, so L_rec's first gradients push the
    /// encoder towards a constant φ, and Adam's ≈ lr-sized steps kill the ReLU layer nearest to
    /// 0 (φ's units, or with a large `latent_bias_init` conv3's channels); a decoder that has
    /// first learned to read φ pushes no longer one way. Measured over 20 seeds of the v7 pixel
    /// config (`examples/latent_probe.rs probe --set cacla.encoder_delay=100`): 100 leaves every
    /// seed 15-16 live units of 16 after 500 Eq. 5 updates, all varying (0 leaves 12 seeds
    /// below 12). A pixel preset should set 100. Both learners run it (the burn learner since
    /// 2026-12-25, by cutting φ from the graph of f until then). Not in the checkpoint (its
    /// format is unchanged): a resumed run takes it from its `config.toml`, and the count of
    /// Eq. 5 updates from the trainer's.
    #[serde(
        serialize_with = "crate::text_only::serialize",
        deserialize_with = "delay_or_default"
    )]
    pub encoder_delay: u32,
}

/// `encoder_delay` of a binary format (the checkpoint's), which does not hold it:
/// [`crate::text_only`].
fn delay_or_default<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    crate::text_only::deserialize_or(d, 0)
}

/// `latent_lr_scale` of a binary format (the checkpoint's, `policy.bin`'s): 1, the paper's
/// single rate ([`crate::text_only`]).
fn lr_scale_or_default<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
    crate::text_only::deserialize_or(d, 1.0)
}

/// The reduction of L_rec over one frame's values (see [`CaclaConfig::rec_reduction`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RecReduction {
    /// ‖g(φ) − s‖²: summed over the frame's values (Eq. 5 as printed).
    Sum,
    /// The mean over the frame's values.
    Mean,
}

impl RecReduction {
    /// The divisor of a frame's Σ (g(φ) − s)².
    pub fn per_frame(self) -> f32 {
        match self {
            Self::Sum => 1.0,
            Self::Mean => crate::render::FRAME_LEN as f32,
        }
    }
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
            actor_out_init: 3e-3,
            rec_reduction: RecReduction::Sum,
            latent_lr_scale: 1.0,
            encoder_delay: 0,
        }
    }
}

/// The frames of a pixel minibatch, [`FRAME_LEN`] bytes each (`[3, 32, 64]` u8): one buffer of
/// consecutive frames, or one slice per sample (a replay buffer's own storage, gathered without
/// a copy).
#[derive(Clone, Copy, Debug)]
pub enum Frames<'a> {
    Packed(&'a [u8]),
    Each(&'a [&'a [u8]]),
}

impl<'a> Frames<'a> {
    /// The number of frames (a partial frame in a packed buffer is not one).
    pub fn len(&self) -> usize {
        match self {
            Self::Packed(f) => f.len() / FRAME_LEN,
            Self::Each(f) => f.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `i`.
    pub fn get(&self, i: usize) -> &'a [u8] {
        match self {
            Self::Packed(f) => &f[i * FRAME_LEN..(i + 1) * FRAME_LEN],
            Self::Each(f) => f[i],
        }
    }

    /// Whether every frame is whole: a packed buffer of whole frames, slices of FRAME_LEN.
    pub fn whole(&self) -> bool {
        match self {
            Self::Packed(f) => f.len().is_multiple_of(FRAME_LEN),
            Self::Each(f) => f.iter().all(|f| f.len() == FRAME_LEN),
        }
    }

    /// All frames in one buffer (a copy of sliced ones).
    pub fn packed(&self) -> Cow<'a, [u8]> {
        match self {
            Self::Packed(f) => Cow::Borrowed(f),
            Self::Each(f) => Cow::Owned(f.concat()),
        }
    }
}

impl<'a> From<&'a [u8]> for Frames<'a> {
    fn from(f: &'a [u8]) -> Self {
        Self::Packed(f)
    }
}

impl<'a> From<&'a Vec<u8>> for Frames<'a> {
    fn from(f: &'a Vec<u8>) -> Self {
        Self::Packed(f)
    }
}

/// A pixel minibatch: frames s and s′, and per-row data.
pub struct PixelBatch<'a> {
    pub s: Frames<'a>,
    pub s_next: Frames<'a>,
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

impl UpdateStats {
    /// The stats of an update whose TD errors were `td_error` (`positive` counted from them).
    pub fn new(td_error: Vec<f32>, rec_loss: f32, critic_loss: f32, actor_loss: f32) -> Self {
        Self {
            positive: td_error.iter().filter(|&&d| d > 0.0).count(),
            rec_loss,
            critic_loss,
            actor_loss,
            td_error,
        }
    }
}

/// `v` if it is finite, else the error that stops a diverged run (both learners use it).
pub(crate) fn finite(v: f32, what: &str) -> Result<f32> {
    if !v.is_finite() {
        bail!("the {what} is {v}: training diverged");
    }
    Ok(v)
}
