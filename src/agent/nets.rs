//! The networks of Deep ICAC (Fig. 1), on burn 0.22.
//!
//! - Encoder f(s|ω): conv 3x3 16 → conv 3x3 8 → conv 3x3 4 (zero-padded "same", stride 1, ReLU, no
//!   pooling) → flatten (4·32·64 = 8192) → dense to the 16-D latent φ (ReLU).
//! - Decoder g(φ|ω̃): dense 8192 (ReLU) → reshape [4, 32, 64] → conv 4 → conv 8 → conv 16 → conv 3
//!   (sigmoid). Encoder + decoder: 7 conv + 2 dense layers, as Fig. 1(a) counts them; the filter
//!   counts are the first author's (PAPER-NOTES), the 16-D latent is the paper's (§V).
//! - Critic head V(φ|θ^V): dense 20 (ReLU) → 1 (linear), on the shared encoder (Fig. 1(b)).
//! - Actor Ac(φ|θ^A): dense 20 (ReLU) → 2 (tanh), on the latent (Fig. 1(b)).
//!
//! Pixels enter as u8 `[N, 3, 32, 64]` and are scaled to [0, 1] here (PAPER-NOTES).
//!
//! Architecture Invariant: burn's networks and autodiff live in `agent::nets` and
//! `agent::burn_learner` (`agent::cacla` only names a burn device to pick a learner); the world
//! model and imagination see the actor as a plain function.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid, tanh};
use burn::tensor::{Device, Tensor, TensorData};

use crate::render::{FRAME_H, FRAME_LEN, FRAME_W};

/// Latent size (§V: "a 16-dimensional latent space").
pub const LATENT: usize = 16;
/// Action size: (a_shoulder, a_hand) (§V).
pub const ACTIONS: usize = 2;
/// Hidden units of the critic and actor heads (Fig. 1(b): dense 20).
pub const HEAD_HIDDEN: usize = 20;
/// Feature maps at the bottleneck of the conv stack (author code: conv 16 → 8 → 4).
const BOTTLENECK_CH: usize = 4;

fn conv(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

/// f(s|ω): frames → φ.
#[derive(Module, Debug)]
pub struct Encoder {
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    fc: Linear,
}

impl Encoder {
    pub fn new(device: &Device) -> Self {
        Self {
            c1: conv(3, 16, device),
            c2: conv(16, 8, device),
            c3: conv(8, BOTTLENECK_CH, device),
            fc: LinearConfig::new(BOTTLENECK_CH * FRAME_H * FRAME_W, LATENT).init(device),
        }
    }

    /// `x`: `[N, 3, 32, 64]` in [0, 1] → φ `[N, 16]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let n = x.dims()[0];
        let h = relu(self.c1.forward(x));
        let h = relu(self.c2.forward(h));
        let h = relu(self.c3.forward(h));
        relu(
            self.fc
                .forward(h.reshape([n, BOTTLENECK_CH * FRAME_H * FRAME_W])),
        )
    }
}

/// g(φ|ω̃): φ → reconstructed frames.
#[derive(Module, Debug)]
pub struct Decoder {
    fc: Linear,
    c1: Conv2d,
    c2: Conv2d,
    c3: Conv2d,
    c4: Conv2d,
}

impl Decoder {
    pub fn new(device: &Device) -> Self {
        Self {
            fc: LinearConfig::new(LATENT, BOTTLENECK_CH * FRAME_H * FRAME_W).init(device),
            c1: conv(BOTTLENECK_CH, 4, device),
            c2: conv(4, 8, device),
            c3: conv(8, 16, device),
            c4: conv(16, 3, device),
        }
    }

    pub fn forward(&self, phi: Tensor<2>) -> Tensor<4> {
        let n = phi.dims()[0];
        let h = relu(self.fc.forward(phi)).reshape([n, BOTTLENECK_CH, FRAME_H, FRAME_W]);
        let h = relu(self.c1.forward(h));
        let h = relu(self.c2.forward(h));
        let h = relu(self.c3.forward(h));
        sigmoid(self.c4.forward(h))
    }
}

/// A dense 20 (ReLU) head: the critic V(φ) (1 linear output) or the actor Ac(φ) (2 tanh outputs).
#[derive(Module, Debug)]
pub struct Head {
    l1: Linear,
    l2: Linear,
}

impl Head {
    pub fn new(outputs: usize, device: &Device) -> Self {
        Self {
            l1: LinearConfig::new(LATENT, HEAD_HIDDEN).init(device),
            l2: LinearConfig::new(HEAD_HIDDEN, outputs).init(device),
        }
    }

    /// The linear output (the critic's V(φ)).
    pub fn forward(&self, phi: Tensor<2>) -> Tensor<2> {
        self.l2.forward(self.hidden(phi))
    }

    /// The hidden layer relu(W1·φ + b1), `[N, 20]`.
    pub fn hidden(&self, phi: Tensor<2>) -> Tensor<2> {
        relu(self.l1.forward(phi))
    }

    /// The tanh output (the actor's mean action Ac(φ) ∈ (-1, 1)²).
    pub fn forward_tanh(&self, phi: Tensor<2>) -> Tensor<2> {
        tanh(self.forward(phi))
    }
}

/// The jointly trained autoencoder and critic (Eq. 5): f, g and V on the shared encoder.
#[derive(Module, Debug)]
pub struct AutoencoderCritic {
    pub encoder: Encoder,
    pub decoder: Decoder,
    pub critic: Head,
}

impl AutoencoderCritic {
    pub fn new(device: &Device) -> Self {
        Self {
            encoder: Encoder::new(device),
            decoder: Decoder::new(device),
            critic: Head::new(1, device),
        }
    }
}

/// The actor Ac(φ|θ^A).
pub fn actor(device: &Device) -> Head {
    Head::new(ACTIONS, device)
}

/// u8 frames `[N, 3, 32, 64]` → a float tensor in [0, 1].
pub fn frames_to_tensor(frames: &[u8], device: &Device) -> Tensor<4> {
    assert!(frames.len().is_multiple_of(FRAME_LEN));
    let n = frames.len() / FRAME_LEN;
    let v: Vec<f32> = frames.iter().map(|&b| b as f32 * (1.0 / 255.0)).collect();
    Tensor::from_data(TensorData::new(v, [n, 3, FRAME_H, FRAME_W]), device)
}

/// Rows of `D` floats → a `[rows, D]` tensor.
pub fn rows_to_tensor<const D: usize>(rows: &[[f32; D]], device: &Device) -> Tensor<2> {
    let v: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(v, [rows.len(), D]), device)
}

/// A `[rows, D]` tensor → rows of `D` floats.
pub fn tensor_to_rows<const D: usize>(t: Tensor<2>) -> anyhow::Result<Vec<[f32; D]>> {
    let v = t
        .into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("cannot read a tensor back: {e:?}"))?;
    Ok(v.chunks_exact(D)
        .map(|c| {
            let mut r = [0.0; D];
            r.copy_from_slice(c);
            r
        })
        .collect())
}

/// A column `[N, 1]` or vector tensor → its values.
pub fn tensor_to_vec(t: Tensor<2>) -> anyhow::Result<Vec<f32>> {
    t.into_data()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("cannot read a tensor back: {e:?}"))
}

/// Draws every parameter of `m` now. burn initialises parameters lazily, on first use, from the
/// device's global RNG; forcing them at construction (under the learner's init lock) keeps the
/// draws in a fixed order, so a seed gives the same networks whatever else runs meanwhile.
pub fn initialise_now<M: Module>(m: &M) {
    struct Force;
    impl ModuleVisitor for Force {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    m.visit(&mut Force);
}

/// Collects a module's float parameters by id (the online network of a Polyak update).
struct Collect(std::collections::HashMap<ParamId, TensorData>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.insert(param.id, param.val().into_data());
    }
}

/// θ′ ← τ θ + (1 − τ) θ′ on the target's params, matched by `ParamId` (the target is a `valid()`
/// copy of the online module, so the ids agree and stay stable).
struct Polyak {
    online: std::collections::HashMap<ParamId, TensorData>,
    tau: f32,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(online) = self.online.get(&param.id) else {
            return param;
        };
        let tau = self.tau;
        let online = online.clone();
        param.map(|t| {
            let o = Tensor::<D>::from_data(online, &t.device());
            t.mul_scalar(1.0 - tau).add(o.mul_scalar(tau))
        })
    }
}

/// Polyak averaging of a target module toward its online twin: θ′ ← τθ + (1−τ)θ′ (τ = 1e-3, §V).
/// `online` may live on an autodiff device; `target` is its non-autodiff copy.
pub fn polyak_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut c = Collect(Default::default());
    online.visit(&mut c);
    target.map(&mut Polyak { online: c.0, tau })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_follow_fig1() {
        let d = Device::flex();
        let m = AutoencoderCritic::new(&d);
        let x = Tensor::<4>::ones([2, 3, FRAME_H, FRAME_W], &d);
        let phi = m.encoder.forward(x);
        assert_eq!(phi.dims(), [2, LATENT]);
        let rec = m.decoder.forward(phi.clone());
        assert_eq!(rec.dims(), [2, 3, FRAME_H, FRAME_W]);
        assert_eq!(m.critic.forward(phi.clone()).dims(), [2, 1]);
        let a = tensor_to_rows::<2>(actor(&d).forward_tanh(phi)).unwrap();
        assert!(a.iter().flatten().all(|v| v.abs() < 1.0));
    }

    #[test]
    fn polyak_update_matches_its_formula() {
        let d = Device::flex();
        let online = Head::new(1, &d);
        let target = Head::new(1, &d).valid();
        // Same ids: a `valid()` copy of the online module, then perturbed online.
        let target_same_ids = online.valid();
        let before: Vec<f32> = tensor_to_vec(target_same_ids.l1.weight.val()).unwrap();
        let online = online.map(&mut Shift(0.5));
        let after_online: Vec<f32> = tensor_to_vec(online.l1.weight.val()).unwrap();
        let tau = 0.1;
        let t2 = polyak_update(target_same_ids, &online, tau);
        let got: Vec<f32> = tensor_to_vec(t2.l1.weight.val()).unwrap();
        for ((g, b), o) in got.iter().zip(&before).zip(&after_online) {
            let want = tau * o + (1.0 - tau) * b;
            assert!((g - want).abs() < 1e-6, "{g} vs {want}");
        }
        // A module with other ids is left alone.
        let untouched: Vec<f32> = tensor_to_vec(target.l1.weight.val()).unwrap();
        let t3 = polyak_update(target, &online, tau);
        assert_eq!(tensor_to_vec(t3.l1.weight.val()).unwrap(), untouched);
    }

    struct Shift(f32);
    impl ModuleMapper for Shift {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let s = self.0;
            param.map(|t| t.add_scalar(s))
        }
    }
}
