//! The CPU learner: the networks of Fig. 1 and the updates of Eq. 2-5, written by hand.
//!
//! It computes what [`super::burn_learner::BurnLearner`] computes (the same losses, gradients,
//! Adam and Polyak rules, the same parameter layout and, for a seed, the same initial weights;
//! `tests/learner.rs` compares the two), about 10x faster on a CPU than burn's `flex` backend:
//!
//! - the convolutions are [`super::conv`]'s row kernels, compiled for the CPU's [`Simd`] level;
//! - samples are split into fixed groups of [`GROUP`] ([`pixel_group`]): the convs run sample by
//!   sample, what reads a 512 KiB dense weight once per [`SUB`] samples (the encoder's and
//!   decoder's dense layers and their backward passes; the target pass's dense layer once per
//!   group; with AVX2, and at the AVX-512 level for three of the four, several samples' sums
//!   share each weight load, `dense_avx2`; `conv`'s module doc says which copy runs where), both dense
//!   layers' ∂W once per minibatch ([`dense_weight_grads`]); scratch activations are lent per
//!   concurrent task, so the working set stays near the cores. Every parameter's gradient sums
//!   its samples in order, so the bits are those of a loop over whole samples;
//! - each group accumulates its own gradients, summed in group order; the dense ∂W and Adam are
//!   split over threads element by element: the result does not depend on the number of
//!   threads.
//!
//! Parameters are one flat `Vec<f32>` per network, tensor after tensor in burn's visit order and
//! layout ([`NET_SIZES`], [`ACTOR_SIZES`]): conv weights `[c_out, c_in, 3, 3]`, dense weights
//! `[d_in, d_out]`.

use std::ops::Range;

use anyhow::{bail, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::cacla::{finite, CaclaConfig, LatentBatch, PixelBatch, UpdateStats};
use super::conv::{self, at, madd, per_level, Kernel, Simd, Store, H, PLANE, W};
use super::nets::{ACTIONS, HEAD_HIDDEN, LATENT};
use crate::render::FRAME_LEN;

#[doc(hidden)]
pub mod copies;
#[cfg(target_arch = "x86_64")]
mod dense_avx2;

/// Pixels of one feature map.
const HW: usize = H * W;
/// Bottleneck feature maps (author code: conv 16 → 8 → 4; PAPER-NOTES).
const BOT: usize = 4;
/// Samples per gradient group (fixed, so sums do not depend on the thread count).
pub const GROUP: usize = 8;
/// The parameters of f, g and V but the two dense weights: what each gradient group sums
/// itself ([`dense_weight_grads`] writes the dense ∂W for the whole minibatch).
const NOT_DENSE_W: [Range<usize>; 3] = [
    0..NET_OFF[t::EFW],
    NET_OFF[t::EFW + 1]..NET_OFF[t::DFW],
    NET_OFF[t::DFW + 1]..NET_OFF[22],
];
/// Samples of a gradient group whose encoder activations wait at once for their backward pass
/// ([`pixel_group`]): the dense layers run for SUB samples at a time, reading each weight once
/// for them, while the SUB samples' activations (about 1.1 MiB) stay near the core.
const SUB: usize = 4;
/// Frames per parallel task of a forward-only pass.
const ENCODE_CHUNK: usize = 4;

/// Indices of the autoencoder-critic's tensors in [`NET_SIZES`] (burn's visit order).
pub mod t {
    pub const E1W: usize = 0;
    pub const E1B: usize = 1;
    pub const E2W: usize = 2;
    pub const E2B: usize = 3;
    pub const E3W: usize = 4;
    pub const E3B: usize = 5;
    pub const EFW: usize = 6;
    pub const EFB: usize = 7;
    pub const DFW: usize = 8;
    pub const DFB: usize = 9;
    pub const D1W: usize = 10;
    pub const D1B: usize = 11;
    pub const D2W: usize = 12;
    pub const D2B: usize = 13;
    pub const D3W: usize = 14;
    pub const D3B: usize = 15;
    pub const D4W: usize = 16;
    pub const D4B: usize = 17;
    pub const V1W: usize = 18;
    pub const V1B: usize = 19;
    pub const V2W: usize = 20;
    pub const V2B: usize = 21;
    /// The critic head's tensors (what a latent update trains).
    pub const CRITIC: std::ops::Range<usize> = V1W..V2B + 1;
}

/// Sizes of f (3 convs + dense), g (dense + 4 convs) and V (dense 20 + dense 1), in order.
pub const NET_SIZES: [usize; 22] = [
    16 * 3 * 9,
    16,
    8 * 16 * 9,
    8,
    BOT * 8 * 9,
    BOT,
    BOT * HW * LATENT,
    LATENT,
    LATENT * BOT * HW,
    BOT * HW,
    4 * BOT * 9,
    4,
    8 * 4 * 9,
    8,
    16 * 8 * 9,
    16,
    3 * 16 * 9,
    3,
    LATENT * HEAD_HIDDEN,
    HEAD_HIDDEN,
    HEAD_HIDDEN,
    1,
];
/// Sizes of the actor Ac: dense 20 (ReLU) → 2 (tanh).
pub const ACTOR_SIZES: [usize; 4] = [
    LATENT * HEAD_HIDDEN,
    HEAD_HIDDEN,
    HEAD_HIDDEN * ACTIONS,
    ACTIONS,
];

const fn prefix<const N: usize, const M: usize>(sizes: [usize; N]) -> [usize; M] {
    let mut off = [0; M];
    let mut i = 0;
    while i < N {
        off[i + 1] = off[i] + sizes[i];
        i += 1;
    }
    off
}

/// Offsets of the tensors in a network's flat vector.
pub const NET_OFF: [usize; 23] = prefix::<22, 23>(NET_SIZES);
pub const ACTOR_OFF: [usize; 5] = prefix::<4, 5>(ACTOR_SIZES);

#[inline(always)]
fn ten<'a>(v: &'a [f32], off: &[usize], i: usize) -> &'a [f32] {
    &v[off[i]..off[i + 1]]
}

/// [`CpuLearner::encoder_activity`]: which conv channels are alive, and the latents.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderActivity {
    /// Shares of the channels of conv 1, 2 and 3 that are > 0 somewhere in some frame.
    pub conv_live: [f32; 3],
    /// φ = f(s) of each frame.
    pub phi: Vec<[f32; LATENT]>,
}

/// The three networks as flat vectors: what both learners can export and import.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Networks {
    /// (f, g, V): [`NET_SIZES`].
    pub net: Vec<f32>,
    /// Ac: [`ACTOR_SIZES`].
    pub actor: Vec<f32>,
    /// (f′, g′, V′): the target copy, laid out like `net` (only f′ and V′ are used).
    pub target: Vec<f32>,
}

impl Networks {
    /// Redraws the actor's output layer (weights and biases) from U(-b, b), seeded; `b = 0`
    /// keeps the initialisation as it is.
    pub fn init_actor_output(&mut self, b: f32, seed: u64) {
        if b <= 0.0 {
            return;
        }
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0xAC70_0417);
        for v in &mut self.actor[ACTOR_OFF[2]..ACTOR_OFF[4]] {
            *v = rng.random_range(-b..b);
        }
    }

    /// Sets every bias of the encoder's dense layer (φ's pre-activation) to `b`, in the
    /// networks and their target copy.
    pub fn init_latent_bias(&mut self, b: f32) {
        let r = NET_OFF[t::EFB]..NET_OFF[t::EFB + 1];
        self.net[r.clone()].fill(b);
        self.target[r].fill(b);
    }

    /// Checks the sizes (a checkpoint from another layout must not load).
    pub fn check(&self) -> Result<()> {
        let want = [
            ("networks", self.net.len(), NET_OFF[22]),
            ("actor", self.actor.len(), ACTOR_OFF[4]),
            ("target", self.target.len(), NET_OFF[22]),
        ];
        for (what, got, want) in want {
            if got != want {
                bail!("the {what} tensors hold {got} parameters; Fig. 1's layout needs {want}");
            }
        }
        Ok(())
    }
}

/// Adam as burn 0.22 computes it (β1 = 0.9, β2 = 0.999, no weight decay), with a step count per
/// tensor, since the latent update steps only the critic head:
/// θ ← θ − lr · m·√(1−β2^t)/(1−β1^t) / (√v + ε·√(1−β2^t)).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    steps: Vec<u32>,
}

const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;

impl Adam {
    /// The first moments m, in the parameters' layout (instrumentation: two consecutive m give
    /// the step's gradient, g = (m_t − β1·m_{t−1}) / (1 − β1)).
    pub fn first_moments(&self) -> &[f32] {
        &self.m
    }

    fn new(params: usize, tensors: usize) -> Self {
        Self {
            m: vec![0.0; params],
            v: vec![0.0; params],
            steps: vec![0; tensors],
        }
    }

    /// One step of the tensors `which` (indices into `off`); `g` holds their gradients laid out
    /// from the first one's offset (the whole vector when `which` starts at 0).
    fn step(
        &mut self,
        p: &mut [f32],
        g: &[f32],
        off: &[usize],
        which: Range<usize>,
        lr: f32,
        eps: f32,
    ) {
        let base = off[which.start];
        for i in which {
            self.steps[i] += 1;
            let t = self.steps[i] as i32;
            let bc2 = (1.0 - BETA2.powi(t)).sqrt();
            let factor = bc2 / (1.0 - BETA1.powi(t));
            let e = eps * bc2;
            let r = off[i]..off[i + 1];
            let (p, g) = (&mut p[r.clone()], &g[r.start - base..r.end - base]);
            let (m, v) = (&mut self.m[r.clone()], &mut self.v[r]);
            let step = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
                for k in 0..p.len() {
                    m[k] = m[k] * BETA1 + g[k] * (1.0 - BETA1);
                    v[k] = v[k] * BETA2 + g[k] * g[k] * (1.0 - BETA2);
                    p[k] -= lr * (m[k] * factor / (v[k].sqrt() + e));
                }
            };
            if p.len() <= PAR_CHUNK {
                step(p, g, m, v);
            } else {
                // Element by element, so the split over threads changes no bit.
                p.par_chunks_mut(PAR_CHUNK)
                    .zip(g.par_chunks(PAR_CHUNK))
                    .zip(m.par_chunks_mut(PAR_CHUNK))
                    .zip(v.par_chunks_mut(PAR_CHUNK))
                    .for_each(|(((p, g), m), v)| step(p, g, m, v));
            }
        }
    }
}

/// Elements per parallel task of Adam's element-wise update.
const PAR_CHUNK: usize = 1 << 14;

/// Everything the CPU learner knows (checkpoints).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CpuLearnerState {
    pub networks: Networks,
    pub net_adam: Adam,
    pub actor_adam: Adam,
}

/// The encoder's activations of one sample (padded planes, see [`conv`]).
#[derive(Clone)]
struct EncWork {
    x: Vec<f32>,
    h1: Vec<f32>,
    h2: Vec<f32>,
    h3: Vec<f32>,
    phi: [f32; LATENT],
}

impl EncWork {
    fn new() -> Self {
        Self {
            x: conv::planes(3),
            h1: conv::planes(16),
            h2: conv::planes(8),
            h3: conv::planes(BOT),
            phi: [0.0; LATENT],
        }
    }
}

/// Scratch activations and gradient planes of one running task (a gradient group at a time,
/// [`pixel_group`]). The encoder activations, d0 and ∂h3 of [`SUB`] samples wait in their slots
/// for the dense layers, which read their 512 KiB weight once for the SUB samples; the
/// decoder's planes serve one sample at a time.
struct Work {
    enc: Vec<EncWork>,
    d0: Vec<Vec<f32>>,
    gh3: Vec<Vec<f32>>,
    /// V's hidden layer and δ of each sample.
    vh: [[f32; HEAD_HIDDEN]; SUB],
    delta: [f32; SUB],
    /// ∂φ of each sample (the decoder's part, then V's).
    gphi: [[f32; LATENT]; SUB],
    /// [`dec_dense_back_many`]'s lane sums.
    gphi_lanes: Vec<[[f32; W]; LATENT]>,
    d1: Vec<f32>,
    d2: Vec<f32>,
    d3: Vec<f32>,
    rec: Vec<f32>,
    ga: Vec<f32>,
    gb: Vec<f32>,
    /// h3 of each sample unpadded, for [`enc_dense_many`]: first h3′ of the target pass f′(s′)
    /// (its TD target's φ′), then h3 of f(s).
    h3_flat: Vec<f32>,
}

/// Per sample of a group: φ and ∂(d0's pre-activation) for the decoder dense layer's
/// ∂W[k, j] += φ_k·g_j; h3 and ∂φ (through φ's ReLU) for the encoder's ∂W[i, k] += h3_i·∂φ_k.
/// g and h3 are stored [`blocked`] (the group's samples side by side per block of elements).
/// It outlives the group's task: [`dense_weight_grads`] sums the products once per minibatch,
/// each ∂W element seeing the multiply-adds of a per-sample update in the same order, while the
/// two 512 KiB ∂W tensors are written once per update instead of read and written once per
/// sample.
#[derive(Clone)]
struct DenseKept {
    phi: [[f32; LATENT]; GROUP],
    g_dec: Vec<f32>,
    h3: Vec<f32>,
    gphi: [[f32; LATENT]; GROUP],
}

impl DenseKept {
    fn new() -> Self {
        Self {
            phi: [[0.0; LATENT]; GROUP],
            g_dec: vec![0.0; GROUP * BOT * HW],
            h3: vec![0.0; GROUP * BOT * HW],
            gphi: [[0.0; LATENT]; GROUP],
        }
    }
}

/// Columns of the decoder's ∂W per block of [`dec_dense_weight_tile`]: how `DenseKept::g_dec`
/// is blocked.
const DEC_JB: usize = 16;
/// Rows of the encoder's ∂W per block of [`enc_dense_weight_tile`]: how `DenseKept::h3` is
/// blocked.
const ENC_IB: usize = 8;

/// Where element `i` (unpadded, `(c·H + y)·W + x`) of the group's sample `s` starts in a
/// [`keep_blocked`] buffer: blocks of B elements, the group's samples one after another within a
/// block, so that a pass over the group reads one contiguous stream.
#[inline(always)]
fn blocked<const B: usize>(i: usize, s: usize) -> usize {
    ((i / B) * GROUP + s) * B + i % B
}

/// Copies 4 padded planes into sample `slot`'s elements of a [`blocked`] buffer.
fn keep_blocked<const B: usize>(src: &[f32], dst: &mut [f32], slot: usize) {
    const { assert!(W.is_multiple_of(B)) };
    for c in 0..BOT {
        for y in 0..H {
            let row = &src[c * PLANE + at(y, 0)..][..W];
            for (x0, seg) in row.chunks_exact(B).enumerate() {
                let i = (c * H + y) * W + x0 * B;
                dst[blocked::<B>(i, slot)..][..B].copy_from_slice(seg);
            }
        }
    }
}

/// Copies 4 padded planes into `dst` unpadded.
fn unpad_planes(src: &[f32], dst: &mut [f32]) {
    for c in 0..BOT {
        for y in 0..H {
            dst[(c * H + y) * W..][..W].copy_from_slice(&src[c * PLANE + at(y, 0)..][..W]);
        }
    }
}

impl Work {
    fn new() -> Self {
        Self {
            enc: (0..SUB).map(|_| EncWork::new()).collect(),
            d0: (0..SUB).map(|_| conv::planes(BOT)).collect(),
            gh3: (0..SUB).map(|_| conv::planes(BOT)).collect(),
            vh: [[0.0; HEAD_HIDDEN]; SUB],
            delta: [0.0; SUB],
            gphi: [[0.0; LATENT]; SUB],
            gphi_lanes: vec![[[0.0; W]; LATENT]; SUB],
            d1: conv::planes(4),
            d2: conv::planes(8),
            d3: conv::planes(16),
            rec: conv::planes(3),
            ga: conv::planes(16),
            gb: conv::planes(16),
            h3_flat: vec![0.0; GROUP * BOT * HW],
        }
    }
}

/// Weights rearranged once per update for the forward and backward passes.
struct Prepared {
    /// f's forward kernels, of the network and of the target network (for f′(s′)).
    enc: EncKernels,
    target_enc: EncKernels,
    /// g's forward kernels, d1..d4.
    dec: [Kernel; 4],
    /// Input-gradient kernels of e2, e3 and of d1..d4.
    enc_t: [Kernel; 2],
    dec_t: [Kernel; 4],
    /// The encoder's dense weight transposed, `[16, 8192]`.
    eft: Vec<f32>,
}

impl Prepared {
    fn new(net: &[f32], target: &[f32]) -> Self {
        let w = |i| ten(net, &NET_OFF, i);
        let efw = w(t::EFW);
        let mut eft = vec![0.0; efw.len()];
        for i in 0..BOT * HW {
            for k in 0..LATENT {
                eft[k * BOT * HW + i] = efw[i * LATENT + k];
            }
        }
        Self {
            enc: EncKernels::new(net),
            target_enc: EncKernels::new(target),
            dec: [D1, D2, D3, D4].map(|l| l.kernel(net)),
            enc_t: [E2, E3].map(|l| l.input_grad_kernel(net)),
            dec_t: [D1, D2, D3, D4].map(|l| l.input_grad_kernel(net)),
            eft,
        }
    }
}

/// y = r + γ (1 − done) V′(φ′) of one row, V′ the critic head of `target`.
fn td_target(
    target: &[f32],
    gamma: f32,
    phi_next: &[f32; LATENT],
    r: f32,
    done: bool,
    h: &mut [f32; HEAD_HIDDEN],
) -> f32 {
    let v = critic_head(target, phi_next, h);
    if done {
        r
    } else {
        r + gamma * v
    }
}

/// Loss coefficients of one pixel minibatch of size B.
#[derive(Clone, Copy)]
struct Coef {
    /// ∂(λ_rec·L_rec)/∂rec = rec_coef·(rec − s): 2λ_rec / (B·k), k = 1 (sum) or |s| (mean).
    rec: f32,
    /// ∂(λ_critic·L_critic)/∂V = −critic_coef·w·δ: 2λ_critic / B.
    critic: f32,
}

/// A conv layer of Fig. 1: its weight tensor (the bias is the next one) and channels.
#[derive(Clone, Copy)]
struct ConvLayer {
    w: usize,
    c_in: usize,
    c_out: usize,
}

const fn layer(w: usize, c_in: usize, c_out: usize) -> ConvLayer {
    ConvLayer { w, c_in, c_out }
}

const E1: ConvLayer = layer(t::E1W, 3, 16);
const E2: ConvLayer = layer(t::E2W, 16, 8);
const E3: ConvLayer = layer(t::E3W, 8, BOT);
const D1: ConvLayer = layer(t::D1W, BOT, 4);
const D2: ConvLayer = layer(t::D2W, 4, 8);
const D3: ConvLayer = layer(t::D3W, 8, 16);
const D4: ConvLayer = layer(t::D4W, 16, 3);

impl ConvLayer {
    /// The layer's forward kernel in `net`.
    fn kernel(self, net: &[f32]) -> Kernel {
        Kernel::new(ten(net, &NET_OFF, self.w), self.c_in, self.c_out)
    }

    /// The layer's input-gradient kernel in `net`.
    fn input_grad_kernel(self, net: &[f32]) -> Kernel {
        Kernel::input_grad(ten(net, &NET_OFF, self.w), self.c_in, self.c_out)
    }
}

/// f's conv kernels (e1, e2, e3) of one network, built once per update or encoding pass.
struct EncKernels([Kernel; 3]);

impl EncKernels {
    fn new(net: &[f32]) -> Self {
        Self([E1, E2, E3].map(|l| l.kernel(net)))
    }
}

/// out = store(conv(inp) + b) for layer `l` of `net`, `k` its kernel.
fn conv_forward(
    simd: Simd,
    net: &[f32],
    l: ConvLayer,
    k: &Kernel,
    inp: &[f32],
    out: &mut [f32],
    store: Store,
) {
    k.forward(simd, inp, Some(ten(net, &NET_OFF, l.w + 1)), out, store);
}

/// (∂W, ∂b) of layer `wi` (its bias is `wi + 1`) in a gradient vector.
fn grad_of(g: &mut [f32], wi: usize) -> (&mut [f32], &mut [f32]) {
    let (lo, hi) = g.split_at_mut(NET_OFF[wi + 1]);
    (
        &mut lo[NET_OFF[wi]..],
        &mut hi[..NET_OFF[wi + 2] - NET_OFF[wi + 1]],
    )
}

/// Backward through conv layer `l` from `g_out` (the gradient at its pre-activation output):
/// ∂W and ∂b from its input `inp` into `grads`, and, with `g_in`, ∂inp through the ReLU that
/// made `inp` (masked by inp > 0), by the layer's input-gradient kernel `kt`.
fn conv_backward(
    simd: Simd,
    l: ConvLayer,
    inp: &[f32],
    g_out: &[f32],
    grads: &mut [f32],
    g_in: Option<(&Kernel, &mut [f32])>,
) {
    let (dw, db) = grad_of(grads, l.w);
    conv::weight_grad(simd, inp, l.c_in, g_out, l.c_out, dw, db);
    if let Some((kt, g_in)) = g_in {
        kt.forward(simd, g_out, None, g_in, Store::Mask(inp));
    }
}

/// f(s): u8 frame → φ, leaving h1..h3 in `wk`.
fn encoder(simd: Simd, net: &[f32], k: &EncKernels, frame: &[u8], wk: &mut EncWork) {
    encoder_convs(simd, net, k, frame, wk);
    let w = |i| ten(net, &NET_OFF, i);
    enc_dense(simd, &wk.h3, w(t::EFW), w(t::EFB), &mut wk.phi);
}

/// f(s) up to its dense layer: u8 frame → h1..h3 in `wk`.
fn encoder_convs(simd: Simd, net: &[f32], k: &EncKernels, frame: &[u8], wk: &mut EncWork) {
    for c in 0..3 {
        for y in 0..H {
            let src = &frame[(c * H + y) * W..][..W];
            let dst = &mut wk.x[c * PLANE + at(y, 0)..][..W];
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = s as f32 * (1.0 / 255.0);
            }
        }
    }
    let [k1, k2, k3] = &k.0;
    conv_forward(simd, net, E1, k1, &wk.x, &mut wk.h1, Store::Relu);
    conv_forward(simd, net, E2, k2, &wk.h1, &mut wk.h2, Store::Relu);
    conv_forward(simd, net, E3, k3, &wk.h2, &mut wk.h3, Store::Relu);
}

per_level! {
    /// φ = relu(b + Σ_i h3_i·W[i, :]), h3 flattened as burn reshapes `[4, 32, 64]`.
    fn enc_dense(h3: &[f32], fw: &[f32], fb: &[f32], phi: &mut [f32; LATENT]) => enc_dense_impl
}

#[inline(always)]
fn enc_dense_impl<const FMA: bool>(h3: &[f32], fw: &[f32], fb: &[f32], phi: &mut [f32; LATENT]) {
    let mut acc = [0.0f32; LATENT];
    acc.copy_from_slice(fb);
    for c in 0..BOT {
        for y in 0..H {
            let row = &h3[c * PLANE + at(y, 0)..][..W];
            let wrow = &fw[(c * H + y) * W * LATENT..][..W * LATENT];
            for (x, &h) in row.iter().enumerate() {
                let wr: &[f32; LATENT] = wrow[x * LATENT..(x + 1) * LATENT].try_into().unwrap();
                for k in 0..LATENT {
                    acc[k] = madd::<FMA>(h, wr[k], acc[k]);
                }
            }
        }
    }
    for k in 0..LATENT {
        phi[k] = acc[k].max(0.0);
    }
}

per_level! {
    /// [`enc_dense`] for `phi.len()` samples at once (h3 of each unpadded in `h3s`, one after
    /// another): W is read once for all of them, and each φ_k sums in `enc_dense`'s order.
    fn enc_dense_many(h3s: &[f32], fw: &[f32], fb: &[f32], phi: &mut [[f32; LATENT]]) => enc_dense_many_impl::<LANES>
}

#[inline(always)]
fn enc_dense_many_impl<const FMA: bool, const LANES: usize>(
    h3s: &[f32],
    fw: &[f32],
    fb: &[f32],
    phi: &mut [[f32; LATENT]],
) {
    // The AVX-512 copy runs the AVX2 intrinsics too: 4 samples' plain 16-lane chains took 52
    // µs against their 13 (one thread, Zen 4, 2026-12-21).
    // SAFETY: LANES is 8 or 16 only in the AVX2 and AVX-512 copies, which run where
    // `Simd::supported` found AVX2 and FMA.
    unsafe { enc_dense_many_body::<FMA>(LANES >= 8, h3s, fw, fb, phi) }
}

/// [`enc_dense_many`]'s body: by [`dense_avx2::enc_dense_many`] where `avx2` (on x86_64), else
/// by the plain loop (`copies` times both).
///
/// # Safety
/// With `avx2`, the CPU must have AVX2 and FMA.
#[inline(always)]
unsafe fn enc_dense_many_body<const FMA: bool>(
    avx2: bool,
    h3s: &[f32],
    fw: &[f32],
    fb: &[f32],
    phi: &mut [[f32; LATENT]],
) {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the caller's.
        unsafe { dense_avx2::enc_dense_many(h3s, fw, fb, phi) };
        return;
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx2;
    let m = phi.len();
    assert!(m <= GROUP && h3s.len() >= m * BOT * HW);
    let mut acc = [[0.0f32; LATENT]; GROUP];
    for a in acc.iter_mut().take(m) {
        a.copy_from_slice(fb);
    }
    for i in 0..BOT * HW {
        let wr: &[f32; LATENT] = fw[i * LATENT..(i + 1) * LATENT].try_into().unwrap();
        for (s, a) in acc.iter_mut().enumerate().take(m) {
            let h = h3s[s * BOT * HW + i];
            for k in 0..LATENT {
                a[k] = madd::<FMA>(h, wr[k], a[k]);
            }
        }
    }
    for (p, a) in phi.iter_mut().zip(&acc) {
        for k in 0..LATENT {
            p[k] = a[k].max(0.0);
        }
    }
}

per_level! {
    /// d0 = relu(b + Σ_k φ_k·W[k, :]) into 4 padded planes, for each sample of a group
    /// (`d0[s]` from `phi[s]`): W is read once for the group.
    fn dec_dense_many(phi: &[[f32; LATENT]], dfw: &[f32], dfb: &[f32], d0: &mut [Vec<f32>]) => dec_dense_many_impl::<LANES>
}

#[inline(always)]
fn dec_dense_many_impl<const FMA: bool, const LANES: usize>(
    phi: &[[f32; LATENT]],
    dfw: &[f32],
    dfb: &[f32],
    d0: &mut [Vec<f32>],
) {
    // Only the AVX2 copy: compiled for AVX-512, the plain loop below is the faster (25 µs for 4
    // samples against the intrinsics' 38; one thread, Zen 4, 2026-12-21).
    #[cfg(target_arch = "x86_64")]
    if LANES == 8 {
        // SAFETY: LANES is 8 only in the AVX2 copy, which runs where `Simd::supported` found
        // AVX2 and FMA.
        unsafe { dense_avx2::dec_dense_many(phi, dfw, dfb, d0) };
        return;
    }
    for c in 0..BOT {
        for y in 0..H {
            let j0 = (c * H + y) * W;
            let wr: [&[f32; W]; LATENT] =
                std::array::from_fn(|k| dfw[k * BOT * HW + j0..][..W].try_into().unwrap());
            for (p, d) in phi.iter().zip(d0.iter_mut()) {
                let mut acc = [0.0f32; W];
                acc.copy_from_slice(&dfb[j0..j0 + W]);
                for k in 0..LATENT {
                    for x in 0..W {
                        acc[x] = madd::<FMA>(p[k], wr[k][x], acc[x]);
                    }
                }
                let dst = &mut d[c * PLANE + at(y, 0)..][..W];
                for x in 0..W {
                    dst[x] = acc[x].max(0.0);
                }
            }
        }
    }
}

per_level! {
    /// Backward pass of [`dec_dense_many`] for its first `gphi.len()` samples, from their g
    /// (through the ReLU; [`blocked`] by [`DEC_JB`] in `g_dec`), but for ∂W (deferred to
    /// [`dense_weight_grads`]): ∂b_j += g_j and ∂φ_k += Σ_j W[k, j]·g_j, summed per lane x of
    /// a row over the rows, then over the lanes (in `lanes`). W is read once for the group.
    fn dec_dense_back_many(
        dfw: &[f32],
        g_dec: &[f32],
        s0: usize,
        db: &mut [f32],
        gphi: &mut [[f32; LATENT]],
        lanes: &mut [[[f32; W]; LATENT]],
    ) => dec_dense_back_many_impl::<LANES>
}

#[inline(always)]
fn dec_dense_back_many_impl<const FMA: bool, const LANES: usize>(
    dfw: &[f32],
    g_dec: &[f32],
    s0: usize,
    db: &mut [f32],
    gphi: &mut [[f32; LATENT]],
    lanes: &mut [[[f32; W]; LATENT]],
) {
    // The AVX-512 copy runs the AVX2 intrinsics too (45 µs for 4 samples against the plain
    // loop's 95 compiled for AVX-512; one thread, Zen 4, 2026-12-21).
    // SAFETY: as in `enc_dense_many_impl`.
    unsafe { dec_dense_back_many_body::<FMA>(LANES >= 8, dfw, g_dec, s0, db, gphi, lanes) }
}

/// [`dec_dense_back_many`]'s body: its lanes by [`dense_avx2::dec_dense_back_lanes`] where
/// `avx2` (on x86_64), else by [`dec_dense_back_lanes`] (`copies` times both).
///
/// # Safety
/// With `avx2`, the CPU must have AVX2 and FMA.
#[inline(always)]
unsafe fn dec_dense_back_many_body<const FMA: bool>(
    avx2: bool,
    dfw: &[f32],
    g_dec: &[f32],
    s0: usize,
    db: &mut [f32],
    gphi: &mut [[f32; LATENT]],
    lanes: &mut [[[f32; W]; LATENT]],
) {
    let m = gphi.len();
    assert!(s0 + m <= GROUP && lanes.len() >= m);
    for s in s0..s0 + m {
        for j in (0..BOT * HW).step_by(DEC_JB) {
            let g = &g_dec[blocked::<DEC_JB>(j, s)..][..DEC_JB];
            for (b, g) in db[j..j + DEC_JB].iter_mut().zip(g) {
                *b += g;
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    let done = if avx2 {
        // SAFETY: the caller's.
        unsafe { dense_avx2::dec_dense_back_lanes(dfw, g_dec, s0, m, lanes) };
        true
    } else {
        false
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = {
        let _ = avx2;
        false
    };
    if !done {
        dec_dense_back_lanes::<FMA>(dfw, g_dec, s0, m, lanes);
    }
    for (gp, l) in gphi.iter_mut().zip(lanes.iter()) {
        for k in 0..LATENT {
            gp[k] += l[k].iter().sum::<f32>();
        }
    }
}

/// `lanes[s][k][x] = Σ_rows W[k, row·W + x]·g_{s0+s}[row·W + x]`, the rows in order from 0, for
/// `s < m`.
#[inline(always)]
fn dec_dense_back_lanes<const FMA: bool>(
    dfw: &[f32],
    g_dec: &[f32],
    s0: usize,
    m: usize,
    lanes: &mut [[[f32; W]; LATENT]],
) {
    for l in lanes.iter_mut().take(m) {
        *l = [[0.0; W]; LATENT];
    }
    for j0 in (0..BOT * HW).step_by(W) {
        let gs: [[f32; W]; GROUP] = std::array::from_fn(|s| {
            let mut row = [0.0f32; W];
            if s < m {
                for (x0, seg) in row.chunks_exact_mut(DEC_JB).enumerate() {
                    let i = blocked::<DEC_JB>(j0 + x0 * DEC_JB, s0 + s);
                    seg.copy_from_slice(&g_dec[i..i + DEC_JB]);
                }
            }
            row
        });
        for k in 0..LATENT {
            let wr: &[f32; W] = dfw[k * BOT * HW + j0..][..W].try_into().unwrap();
            for (g, l) in gs.iter().zip(lanes.iter_mut()).take(m) {
                let a = &mut l[k];
                for x in 0..W {
                    a[x] = madd::<FMA>(wr[x], g[x], a[x]);
                }
            }
        }
    }
}

per_level! {
    /// Backward pass of [`enc_dense_many`] from each sample's ∂φ (through φ's ReLU), but for ∂W
    /// (deferred to [`dense_weight_grads`]): ∂b += ∂φ, and ∂h3 = (Wᵀ∂φ) masked by h3 > 0 into
    /// `gh3[s]` (4 planes), for the first `gphi.len()` samples of `enc`. `eft` is W
    /// transposed, read once for the group.
    fn enc_dense_back_many(
        enc: &[EncWork],
        eft: &[f32],
        gphi: &[[f32; LATENT]],
        db: &mut [f32],
        gh3: &mut [Vec<f32>],
    ) => enc_dense_back_many_impl::<LANES>
}

#[inline(always)]
fn enc_dense_back_many_impl<const FMA: bool, const LANES: usize>(
    enc: &[EncWork],
    eft: &[f32],
    gphi: &[[f32; LATENT]],
    db: &mut [f32],
    gh3: &mut [Vec<f32>],
) {
    // The AVX-512 copy runs the AVX2 intrinsics too (38 µs for 4 samples against the plain
    // loop's 58 compiled for AVX-512; one thread, Zen 4, 2026-12-21).
    // SAFETY: as in `enc_dense_many_impl`.
    unsafe { enc_dense_back_many_body::<FMA>(LANES >= 8, enc, eft, gphi, db, gh3) }
}

/// [`enc_dense_back_many`]'s body: ∂h3 by [`dense_avx2::enc_dense_back_many`] where `avx2` (on
/// x86_64), else by the plain loop (`copies` times both).
///
/// # Safety
/// With `avx2`, the CPU must have AVX2 and FMA.
#[inline(always)]
unsafe fn enc_dense_back_many_body<const FMA: bool>(
    avx2: bool,
    enc: &[EncWork],
    eft: &[f32],
    gphi: &[[f32; LATENT]],
    db: &mut [f32],
    gh3: &mut [Vec<f32>],
) {
    for gp in gphi {
        for k in 0..LATENT {
            db[k] += gp[k];
        }
    }
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: the caller's.
        unsafe { dense_avx2::enc_dense_back_many(enc, eft, gphi, gh3) };
        return;
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = avx2;
    for c in 0..BOT {
        for y in 0..H {
            let i0 = (c * H + y) * W;
            let wr: [&[f32; W]; LATENT] =
                std::array::from_fn(|k| eft[k * BOT * HW + i0..][..W].try_into().unwrap());
            for ((gp, e), out) in gphi.iter().zip(enc).zip(gh3.iter_mut()) {
                let hrow: &[f32; W] = e.h3[c * PLANE + at(y, 0)..][..W].try_into().unwrap();
                let mut gh = [0.0f32; W];
                for k in 0..LATENT {
                    for x in 0..W {
                        gh[x] = madd::<FMA>(gp[k], wr[k][x], gh[x]);
                    }
                }
                let dst: &mut [f32; W] =
                    (&mut out[c * PLANE + at(y, 0)..][..W]).try_into().unwrap();
                for x in 0..W {
                    // gh where h3 > 0, else +0.0, as bits (a compare and an AND; an `if` became
                    // a branch per pixel, unpredictable on ReLU activations).
                    let keep = 0u32.wrapping_sub((hrow[x] > 0.0) as u32);
                    dst[x] = f32::from_bits(gh[x].to_bits() & keep);
                }
            }
        }
    }
}

/// Columns of the decoder's dense ∂W per parallel task of [`dense_weight_grads`] (a tile's
/// factors of 64 samples, 64 KiB, stay in L2 while its 16 rows are summed).
const DEC_TILE: usize = 256;
/// Rows of the encoder's dense ∂W per parallel task.
const ENC_TILE: usize = 512;

/// ∂W of both dense layers for the whole minibatch, written into the summed gradient: the
/// decoder's ∂W[k, j] = Σ_s φ_k·g_j (`[16, 8192]`) and the encoder's ∂W[i, k] = Σ_s h3_i·∂φ_k
/// (`[8192, 16]`). Each element is summed from 0 over a group's samples in order, in registers,
/// and the groups' sums are added in group order: the bits of summing per-group tensors, as the
/// other parameters are, without writing 8 tensors of 1 MiB and reading them back. Parallel over
/// tiles of elements, so the result does not depend on the thread count. `kept[g]` holds group
/// g's `counts[g]` samples.
fn dense_weight_grads(
    simd: Simd,
    kept: &[&DenseKept],
    counts: &[usize],
    dec_dw: &mut [f32],
    enc_dw: &mut [f32],
) {
    // The decoder's ∂W tile by tile of DEC_TILE columns, each tile's 16 row segments at once.
    let mut rows: Vec<std::slice::ChunksMut<f32>> = dec_dw
        .chunks_mut(BOT * HW)
        .map(|r| r.chunks_mut(DEC_TILE))
        .collect();
    let tiles: Vec<Vec<&mut [f32]>> = (0..BOT * HW / DEC_TILE)
        .map(|_| rows.iter_mut().filter_map(|r| r.next()).collect())
        .collect();
    tiles
        .into_par_iter()
        .enumerate()
        .for_each(|(ti, mut segs)| {
            dec_dense_weight_tile(simd, kept, counts, ti * DEC_TILE, &mut segs);
        });
    enc_dw
        .par_chunks_mut(ENC_TILE * LATENT)
        .enumerate()
        .for_each(|(ti, out)| enc_dense_weight_tile(simd, kept, counts, ti * ENC_TILE, out));
}

per_level! {
    /// Columns `j0 .. j0 + DEC_TILE` of the decoder's dense ∂W ([`dense_weight_grads`]); `segs[k]`
    /// is row k's segment.
    fn dec_dense_weight_tile(
        kept: &[&DenseKept],
        counts: &[usize],
        j0: usize,
        segs: &mut [&mut [f32]],
    ) => dec_dense_weight_tile_impl
}

#[inline(always)]
fn dec_dense_weight_tile_impl<const FMA: bool>(
    kept: &[&DenseKept],
    counts: &[usize],
    j0: usize,
    segs: &mut [&mut [f32]],
) {
    // Blocks of 4 rows × DEC_JB columns (8 sums in registers), each g segment loaded once for
    // the 4.
    const KB: usize = 4;
    const JB: usize = DEC_JB;
    for jb in (0..DEC_TILE).step_by(JB) {
        let j = j0 + jb;
        for k0 in (0..LATENT).step_by(KB) {
            let total = group_outer_sums::<FMA, KB, JB>(
                kept,
                counts,
                |kg, s| kg.phi[s][k0..k0 + KB].try_into().unwrap(),
                |kg, s| kg.g_dec[blocked::<JB>(j, s)..][..JB].try_into().unwrap(),
            );
            for (kk, t) in total.iter().enumerate() {
                segs[k0 + kk][jb..jb + JB].copy_from_slice(t);
            }
        }
    }
}

/// `total[i][l] = Σ_groups Σ_s a_s[i]·v_s[l]` over the groups in order and each group's
/// `counts[g]` samples in order from 0 (one multiply-add per term): the sum of per-group
/// tensors of [`dense_weight_grads`]. `a(kept, s)` and `v(kept, s)` give sample s's factors.
#[inline(always)]
fn group_outer_sums<const FMA: bool, const A: usize, const L: usize>(
    kept: &[&DenseKept],
    counts: &[usize],
    a: impl Fn(&DenseKept, usize) -> [f32; A],
    v: impl Fn(&DenseKept, usize) -> [f32; L],
) -> [[f32; L]; A] {
    let mut total = [[0.0f32; L]; A];
    for (gi, (kg, &m)) in kept.iter().zip(counts).enumerate() {
        let mut acc = [[0.0f32; L]; A];
        for s in 0..m {
            let (a, v) = (a(kg, s), v(kg, s));
            for i in 0..A {
                for l in 0..L {
                    acc[i][l] = madd::<FMA>(a[i], v[l], acc[i][l]);
                }
            }
        }
        add_group_sums(gi, &mut total, &acc);
    }
    total
}

/// `total = acc` for the first group, `total += acc` after it: the per-group tensors' sum in
/// group order.
#[inline(always)]
fn add_group_sums<const A: usize, const B: usize>(
    gi: usize,
    total: &mut [[f32; B]; A],
    acc: &[[f32; B]; A],
) {
    if gi == 0 {
        *total = *acc;
    } else {
        for (t, a) in total.iter_mut().zip(acc) {
            for x in 0..B {
                t[x] += a[x];
            }
        }
    }
}

per_level! {
    /// Rows `i0 .. i0 + out.len() / 16` of the encoder's dense ∂W ([`dense_weight_grads`]).
    fn enc_dense_weight_tile(
        kept: &[&DenseKept],
        counts: &[usize],
        i0: usize,
        out: &mut [f32],
    ) => enc_dense_weight_tile_impl
}

#[inline(always)]
fn enc_dense_weight_tile_impl<const FMA: bool>(
    kept: &[&DenseKept],
    counts: &[usize],
    i0: usize,
    out: &mut [f32],
) {
    // Blocks of 8 rows × 8 columns, summed as [column][row] (8 sums in registers, each h3
    // segment loaded once for the 8 columns), written transposed. (∂φ·h3 is h3·∂φ to the bit.)
    const IB: usize = ENC_IB;
    const KB: usize = 8;
    for ib in (0..out.len() / LATENT).step_by(IB) {
        let i = i0 + ib;
        for k0 in (0..LATENT).step_by(KB) {
            let total = group_outer_sums::<FMA, KB, IB>(
                kept,
                counts,
                |kg, s| kg.gphi[s][k0..k0 + KB].try_into().unwrap(),
                |kg, s| kg.h3[blocked::<IB>(i, s)..][..IB].try_into().unwrap(),
            );
            for (kk, t) in total.iter().enumerate() {
                for (l, &v) in t.iter().enumerate() {
                    out[(ib + l) * LATENT + k0 + kk] = v;
                }
            }
        }
    }
}

/// V(φ) = W2·relu(W1·φ + b1) + b2, leaving the hidden layer in `vh`.
fn critic_head(net: &[f32], phi: &[f32; LATENT], vh: &mut [f32; HEAD_HIDDEN]) -> f32 {
    let w = |i| ten(net, &NET_OFF, i);
    dense_relu(w(t::V1W), w(t::V1B), phi, vh);
    let (w2, b2) = (w(t::V2W), w(t::V2B));
    b2[0] + vh.iter().zip(w2).map(|(h, w)| h * w).sum::<f32>()
}

/// Where the critic head's tensors (V1W..=V2B) start in a network vector, and their length.
const CRITIC_BASE: usize = NET_OFF[t::V1W];
const CRITIC_LEN: usize = NET_OFF[t::V2B + 1] - CRITIC_BASE;

/// Backward through V at φ for ∂L/∂V = `gv` (`vh`: the hidden layer [`critic_head`] left):
/// adds to the head's gradients `gc` (laid out from [`CRITIC_BASE`]) and, with `gphi`, to ∂φ.
fn critic_head_back(
    net: &[f32],
    phi: &[f32; LATENT],
    vh: &[f32; HEAD_HIDDEN],
    gv: f32,
    gc: &mut [f32],
    gphi: Option<&mut [f32; LATENT]>,
) {
    let at = |i: usize| NET_OFF[i] - CRITIC_BASE;
    let (w1, w2) = (ten(net, &NET_OFF, t::V1W), ten(net, &NET_OFF, t::V2W));
    let mut gh = [0.0f32; HEAD_HIDDEN];
    for j in 0..HEAD_HIDDEN {
        gc[at(t::V2W) + j] += vh[j] * gv;
        gh[j] = if vh[j] > 0.0 { w2[j] * gv } else { 0.0 };
        gc[at(t::V1B) + j] += gh[j];
    }
    gc[at(t::V2B)] += gv;
    for k in 0..LATENT {
        for j in 0..HEAD_HIDDEN {
            gc[at(t::V1W) + k * HEAD_HIDDEN + j] += phi[k] * gh[j];
        }
    }
    if let Some(gphi) = gphi {
        for k in 0..LATENT {
            let mut s = 0.0;
            for j in 0..HEAD_HIDDEN {
                s += w1[k * HEAD_HIDDEN + j] * gh[j];
            }
            gphi[k] += s;
        }
    }
}

/// h = relu(W·φ + b) for a `[LATENT, HEAD_HIDDEN]` weight.
fn dense_relu(w: &[f32], b: &[f32], phi: &[f32; LATENT], h: &mut [f32; HEAD_HIDDEN]) {
    h.copy_from_slice(b);
    for (k, &p) in phi.iter().enumerate() {
        for (j, hj) in h.iter_mut().enumerate() {
            *hj += p * w[k * HEAD_HIDDEN + j];
        }
    }
    for hj in h.iter_mut() {
        *hj = hj.max(0.0);
    }
}

/// Ac(φ) = tanh(W2·relu(W1·φ + b1) + b2).
fn actor_head(actor: &[f32], phi: &[f32; LATENT], h: &mut [f32; HEAD_HIDDEN]) -> [f32; ACTIONS] {
    let w = |i| ten(actor, &ACTOR_OFF, i);
    dense_relu(w(0), w(1), phi, h);
    let (w2, b2) = (w(2), w(3));
    std::array::from_fn(|o| {
        let z = b2[o]
            + h.iter()
                .enumerate()
                .map(|(j, hj)| hj * w2[j * ACTIONS + o])
                .sum::<f32>();
        z.tanh()
    })
}

/// One gradient group's samples `rows` of `b` for Eq. 5: their TD targets from the target
/// networks, the forward and backward passes, gradients added to `g` (but for the dense ∂W,
/// whose factors are kept in `wk.kept` for [`dense_weight_grads`]). Every parameter's gradient
/// sums its samples in order, as a loop over whole samples would. Returns (δ, Σ (rec − s)²)
/// of each sample.
#[allow(clippy::too_many_arguments)]
fn pixel_group(
    simd: Simd,
    net: &[f32],
    target: &[f32],
    gamma: f32,
    prep: &Prepared,
    coef: Coef,
    b: &PixelBatch,
    rows: Range<usize>,
    wk: &mut Work,
    kept: &mut DenseKept,
    g: &mut [f32],
) -> (Vec<f32>, Vec<f32>) {
    let m = rows.len();
    // ---- y = r + γ(1 − done)·V′(f′(s′)): the convs sample by sample in one scratch, the dense
    //      layer for the group at once.
    for (s, i) in rows.clone().enumerate() {
        encoder_convs(
            simd,
            target,
            &prep.target_enc,
            b.s_next.get(i),
            &mut wk.enc[0],
        );
        unpad_planes(&wk.enc[0].h3, &mut wk.h3_flat[s * BOT * HW..][..BOT * HW]);
    }
    let mut phi = [[0.0f32; LATENT]; GROUP];
    let (tw, tb) = (ten(target, &NET_OFF, t::EFW), ten(target, &NET_OFF, t::EFB));
    enc_dense_many(simd, &wk.h3_flat, tw, tb, &mut phi[..m]);
    let y: Vec<f32> = rows
        .clone()
        .enumerate()
        .map(|(s, i)| td_target(target, gamma, &phi[s], b.r[i], b.terminal[i], &mut wk.vh[0]))
        .collect();

    // ---- The rest SUB samples at a time: each one's encoder activations wait in a slot for
    //      its backward pass, and the dense layers run for the SUB samples at once.
    let mut deltas = Vec::with_capacity(m);
    let mut sq = Vec::with_capacity(m);
    for s0 in (0..m).step_by(SUB) {
        let ms = (m - s0).min(SUB);
        let first = rows.start + s0;
        sub_group(
            simd,
            net,
            prep,
            coef,
            b,
            first,
            s0,
            &y[s0..s0 + ms],
            wk,
            kept,
            g,
            &mut sq,
        );
        deltas.extend_from_slice(&wk.delta[..ms]);
    }
    (deltas, sq)
}

/// Samples `first ..` of `b` (y their TD targets), at `s0 ..` of their gradient group, for
/// [`pixel_group`]; pushes each one's Σ (rec − s)² to `sq` and leaves its δ in `wk.delta`.
#[allow(clippy::too_many_arguments)]
fn sub_group(
    simd: Simd,
    net: &[f32],
    prep: &Prepared,
    coef: Coef,
    b: &PixelBatch,
    first: usize,
    s0: usize,
    y: &[f32],
    wk: &mut Work,
    kept: &mut DenseKept,
    g: &mut [f32],
    sq: &mut Vec<f32>,
) {
    let w = |i| ten(net, &NET_OFF, i);
    let ms = y.len();
    // ---- forward through f: the convs per sample, the dense layer and g's for all at once.
    for ls in 0..ms {
        encoder_convs(simd, net, &prep.enc, b.s.get(first + ls), &mut wk.enc[ls]);
        unpad_planes(&wk.enc[ls].h3, &mut wk.h3_flat[ls * BOT * HW..][..BOT * HW]);
    }
    let mut phi = [[0.0f32; LATENT]; SUB];
    enc_dense_many(simd, &wk.h3_flat, w(t::EFW), w(t::EFB), &mut phi[..ms]);
    for (e, p) in wk.enc.iter_mut().zip(&phi[..ms]) {
        e.phi = *p;
    }
    dec_dense_many(simd, &phi[..ms], w(t::DFW), w(t::DFB), &mut wk.d0[..ms]);

    // ---- per sample: g's convs and V forward, the loss gradients, back through g's convs.
    for (ls, &ys) in y.iter().enumerate() {
        sq.push(decoder_sample(
            simd,
            net,
            prep,
            coef,
            ys,
            wk,
            kept,
            ls,
            s0 + ls,
            g,
        ));
    }

    // ---- back through g's dense layer (all at once), then V, then φ's ReLU.
    wk.gphi = [[0.0; LATENT]; SUB];
    let (_, db) = grad_of(g, t::DFW);
    dec_dense_back_many(
        simd,
        w(t::DFW),
        &kept.g_dec,
        s0,
        db,
        &mut wk.gphi[..ms],
        &mut wk.gphi_lanes,
    );
    for ls in 0..ms {
        // ∂V = −coef·w·δ.
        let gv = -coef.critic * b.weight[first + ls] * wk.delta[ls];
        let gc = &mut g[CRITIC_BASE..CRITIC_BASE + CRITIC_LEN];
        let (e, gphi) = (&wk.enc[ls], &mut wk.gphi[ls]);
        critic_head_back(net, &e.phi, &wk.vh[ls], gv, gc, Some(gphi));
        for (gk, &pk) in gphi.iter_mut().zip(&e.phi) {
            if pk <= 0.0 {
                *gk = 0.0;
            }
        }
        kept.gphi[s0 + ls] = *gphi;
        keep_blocked::<ENC_IB>(&e.h3, &mut kept.h3, s0 + ls);
    }

    // ---- back through f: the dense layer for all, then e3 (8→4), e2 (16→8), e1 (3→16) per
    //      sample.
    let (_, db) = grad_of(g, t::EFW);
    let (enc, gh3) = (&wk.enc[..ms], &mut wk.gh3[..ms]);
    enc_dense_back_many(simd, enc, &prep.eft, &wk.gphi[..ms], db, gh3);
    for (e, gh3) in enc.iter().zip(gh3.iter()) {
        let [t2, t3] = &prep.enc_t;
        conv_backward(simd, E3, &e.h2, gh3, g, Some((t3, &mut wk.ga)));
        conv_backward(simd, E2, &e.h1, &wk.ga, g, Some((t2, &mut wk.gb)));
        conv_backward(simd, E1, &e.x, &wk.gb, g, None);
    }
}

per_level! {
    /// g's sigmoid output over its 3 planes and the loss gradient there: `rec ← σ(rec)`,
    /// `ga = coef·(rec − x)·rec·(1 − rec)`, and `sq = Σ (rec − x)²`, summed in 8 lanes along
    /// each row (rows in order) and the lanes then added in order.
    fn sigmoid_loss(rec: &mut [f32], x: &[f32], ga: &mut [f32], coef: f32, sq: &mut f32)
        => sigmoid_loss_impl
}

#[inline(always)]
fn sigmoid_loss_impl<const FMA: bool>(
    rec: &mut [f32],
    x: &[f32],
    ga: &mut [f32],
    coef: f32,
    sq: &mut f32,
) {
    const L: usize = 8;
    let mut acc = [0.0f32; L];
    for c in 0..3 {
        for y in 0..H {
            let i0 = c * PLANE + at(y, 0);
            let (r_row, x_row, g_row) = (&mut rec[i0..i0 + W], &x[i0..i0 + W], &mut ga[i0..i0 + W]);
            for x0 in (0..W).step_by(L) {
                for l in 0..L {
                    let r = 1.0 / (1.0 + exp_poly::<FMA>(-r_row[x0 + l]));
                    r_row[x0 + l] = r;
                    let d = r - x_row[x0 + l];
                    acc[l] = madd::<FMA>(d, d, acc[l]);
                    g_row[x0 + l] = coef * d * r * (1.0 - r);
                }
            }
        }
    }
    *sq = acc.iter().fold(0.0f32, |a, &s| a + s);
}

/// e^x for the sigmoid, in operations that vectorise (libm's `expf` is a call per pixel):
/// Cephes' `expf`, x = n·ln 2 + r with |r| <= ln 2 / 2 and a degree-7 polynomial in r, within
/// 1 ulp of e^x for x in [−87, 88] (0.68 measured, the unit test); x is clamped to [−88, 88],
/// below which it returns 0 (e^−88 ≈ 6e−39 is subnormal) rather than a subnormal.
#[inline(always)]
fn exp_poly<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-88.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    // r = x − n·ln 2, ln 2 in two parts so that n·ln2_hi is exact.
    let r = madd::<FMA>(n, -0.693_359_4, x);
    let r = madd::<FMA>(n, 2.121_944_4e-4, r);
    let mut p = 1.987_569_1e-4;
    for c in [
        1.398_199_9e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        0.166_666_65,
        0.5,
    ] {
        p = madd::<FMA>(p, r, c);
    }
    let y = madd::<FMA>(p, r * r, r) + 1.0;
    // 2^n by its exponent bits (n in [−127, 127]; 2^−127 has none and gives 0).
    y * f32::from_bits(((n as i32 + 127).max(0) as u32) << 23)
}

/// g's convs (d1..d4) and V on the sample in scratch slot `slot` (its d0 and φ ready), the
/// sigmoid output's loss gradient, and the backward pass through g's convs down to ∂(d0's
/// pre-activation), kept at `ks`, the sample's index in its group, for the dense layer; δ and
/// V's hidden layer into the slot. Returns Σ (rec − s)².
#[allow(clippy::too_many_arguments)]
fn decoder_sample(
    simd: Simd,
    net: &[f32],
    prep: &Prepared,
    coef: Coef,
    y_td: f32,
    wk: &mut Work,
    kept: &mut DenseKept,
    slot: usize,
    ks: usize,
    g: &mut [f32],
) -> f32 {
    let (d0, e) = (&wk.d0[slot], &wk.enc[slot]);
    let [k1, k2, k3, k4] = &prep.dec;
    conv_forward(simd, net, D1, k1, d0, &mut wk.d1, Store::Relu);
    conv_forward(simd, net, D2, k2, &wk.d1, &mut wk.d2, Store::Relu);
    conv_forward(simd, net, D3, k3, &wk.d2, &mut wk.d3, Store::Relu);
    conv_forward(simd, net, D4, k4, &wk.d3, &mut wk.rec, Store::Linear);
    let v = critic_head(net, &e.phi, &mut wk.vh[slot]);
    wk.delta[slot] = y_td - v;

    // ---- ∂/∂z of the sigmoid output: coef·(rec − s)·rec·(1 − rec), into ga (3 planes).
    let mut sq = 0.0f32;
    sigmoid_loss(simd, &mut wk.rec, &e.x, &mut wk.ga, coef.rec, &mut sq);

    // ---- backward through g: d4 (16→3), d3 (8→16), d2 (4→8), d1 (4→4).
    let [t1, t2, t3, t4] = &prep.dec_t;
    conv_backward(simd, D4, &wk.d3, &wk.ga, g, Some((t4, &mut wk.gb)));
    conv_backward(simd, D3, &wk.d2, &wk.gb, g, Some((t3, &mut wk.ga)));
    conv_backward(simd, D2, &wk.d1, &wk.ga, g, Some((t2, &mut wk.gb)));
    conv_backward(simd, D1, d0, &wk.gb, g, Some((t1, &mut wk.ga)));
    kept.phi[ks] = e.phi;
    keep_blocked::<DEC_JB>(&wk.ga, &mut kept.g_dec, ks);
    sq
}

/// A [`Work`] lent from a pool for one parallel task, returned when dropped.
struct Scratch<'a> {
    work: Option<Work>,
    pool: &'a std::sync::Mutex<Vec<Work>>,
}

impl<'a> Scratch<'a> {
    fn take(pool: &'a std::sync::Mutex<Vec<Work>>) -> Self {
        let work = pool.lock().ok().and_then(|mut p| p.pop());
        Self {
            work: Some(work.unwrap_or_else(Work::new)),
            pool,
        }
    }
}

impl Drop for Scratch<'_> {
    fn drop(&mut self) {
        if let (Some(w), Ok(mut p)) = (self.work.take(), self.pool.lock()) {
            p.push(w);
        }
    }
}

/// The hand-written learner (see the module doc).
pub struct CpuLearner {
    pub cfg: CaclaConfig,
    pub simd: Simd,
    pub nets: Networks,
    net_adam: Adam,
    actor_adam: Adam,
    /// Scratch activations, one per concurrent gradient group (about one per thread).
    works: Vec<Work>,
    /// Per gradient group: the dense layers' kept factors and the other gradients' sums.
    kept: Vec<DenseKept>,
    group_grads: Vec<Vec<f32>>,
}

impl CpuLearner {
    /// A learner starting from `nets` (e.g. [`super::burn_learner::initial_networks`]).
    pub fn new(cfg: CaclaConfig, nets: Networks) -> Result<Self> {
        nets.check()?;
        Ok(Self {
            cfg,
            simd: Simd::detect(),
            net_adam: Adam::new(NET_OFF[22], 22),
            actor_adam: Adam::new(ACTOR_OFF[4], 4),
            nets,
            works: Vec::new(),
            kept: Vec::new(),
            group_grads: Vec::new(),
        })
    }

    /// The Adam state of (f, g, V) (instrumentation; [`Adam::first_moments`]).
    pub fn net_adam(&self) -> &Adam {
        &self.net_adam
    }

    pub fn state(&self) -> CpuLearnerState {
        CpuLearnerState {
            networks: self.nets.clone(),
            net_adam: self.net_adam.clone(),
            actor_adam: self.actor_adam.clone(),
        }
    }

    pub fn from_state(cfg: CaclaConfig, s: CpuLearnerState) -> Result<Self> {
        let mut l = Self::new(cfg, s.networks)?;
        for (what, a, params, tensors) in [
            ("networks", &s.net_adam, NET_OFF[22], 22),
            ("actor", &s.actor_adam, ACTOR_OFF[4], 4),
        ] {
            if a.m.len() != params || a.v.len() != params || a.steps.len() != tensors {
                bail!(
                    "the checkpoint's Adam state of the {what} holds {} / {} moments and {} step                      counts; the {what} need {params} and {tensors}",
                    a.m.len(),
                    a.v.len(),
                    a.steps.len()
                );
            }
        }
        l.net_adam = s.net_adam;
        l.actor_adam = s.actor_adam;
        Ok(l)
    }

    /// φ = f(s) for u8 frames `[N, 3, 32, 64]`.
    pub fn encode(&self, frames: &[u8]) -> Vec<[f32; LATENT]> {
        let (simd, net) = (self.simd, &self.nets.net);
        let k = EncKernels::new(net);
        let chunks: Vec<Vec<[f32; LATENT]>> = frames
            .par_chunks(FRAME_LEN * ENCODE_CHUNK)
            .map(|c| {
                let mut wk = EncWork::new();
                c.chunks_exact(FRAME_LEN)
                    .map(|f| {
                        encoder(simd, net, &k, f, &mut wk);
                        wk.phi
                    })
                    .collect()
            })
            .collect();
        chunks.concat()
    }

    /// How alive the encoder is on `frames`, in one encoding pass: the share of each conv
    /// layer's channels that are > 0 somewhere in some frame (a channel at 0 for every input
    /// gets no gradient through its ReLU and stays dead), and φ of each frame (for
    /// [`crate::run_state::latent_health`]).
    pub fn encoder_activity(&self, frames: &[u8]) -> EncoderActivity {
        let (simd, net) = (self.simd, &self.nets.net);
        let k = EncKernels::new(net);
        let mut wk = EncWork::new();
        let mut alive = [
            vec![false; E1.c_out],
            vec![false; E2.c_out],
            vec![false; E3.c_out],
        ];
        let mut phi = Vec::with_capacity(frames.len() / FRAME_LEN);
        for f in frames.chunks_exact(FRAME_LEN) {
            encoder(simd, net, &k, f, &mut wk);
            for (layer, h) in [&wk.h1, &wk.h2, &wk.h3].into_iter().enumerate() {
                for (c, a) in alive[layer].iter_mut().enumerate() {
                    *a |= h[c * PLANE..(c + 1) * PLANE].iter().any(|&x| x > 0.0);
                }
            }
            phi.push(wk.phi);
        }
        let share = |v: &[bool]| v.iter().filter(|&&a| a).count() as f32 / v.len() as f32;
        EncoderActivity {
            conv_live: alive.each_ref().map(|v| share(v)),
            phi,
        }
    }

    /// The actor's mean action Ac(φ).
    pub fn act_mean(&self, phi: &[[f32; LATENT]]) -> Vec<[f32; ACTIONS]> {
        let mut h = [0.0; HEAD_HIDDEN];
        phi.iter()
            .map(|p| actor_head(&self.nets.actor, p, &mut h))
            .collect()
    }

    /// V(φ) of the online critic head.
    pub fn value(&self, phi: &[[f32; LATENT]]) -> Vec<f32> {
        let mut h = [0.0; HEAD_HIDDEN];
        phi.iter()
            .map(|p| critic_head(&self.nets.net, p, &mut h))
            .collect()
    }

    /// The critic head's hidden units (of 20) that are > 0 for some φ (see
    /// [`super::learner::Learner::critic_live`]).
    pub fn critic_live(&self, phi: &[[f32; LATENT]]) -> usize {
        let mut h = [0.0; HEAD_HIDDEN];
        let mut live = [false; HEAD_HIDDEN];
        for p in phi {
            critic_head(&self.nets.net, p, &mut h);
            for (l, x) in live.iter_mut().zip(&h) {
                *l |= *x > 0.0;
            }
        }
        live.iter().filter(|&&l| l).count()
    }

    /// y = r + γ (1 − terminal) V′(φ′), from the target critic.
    fn td_targets(&self, phi_next: &[[f32; LATENT]], r: &[f32], terminal: &[bool]) -> Vec<f32> {
        let mut h = [0.0; HEAD_HIDDEN];
        let (target, gamma) = (&self.nets.target, self.cfg.gamma);
        (0..r.len())
            .map(|i| td_target(target, gamma, &phi_next[i], r[i], terminal[i], &mut h))
            .collect()
    }

    /// One Adam step of Eq. 5 on a pixel minibatch (see [`super::learner::Learner::pixel_update`]).
    pub fn pixel_update(&mut self, b: &PixelBatch) -> Result<UpdateStats> {
        let n = b.r.len();
        assert!(b.s.len() == n && b.s_next.len() == n && b.s.whole() && b.s_next.whole());
        let prep = Prepared::new(&self.nets.net, &self.nets.target);
        let coef = Coef {
            rec: 2.0 * self.cfg.lambda_rec / (n as f32 * self.cfg.rec_reduction.per_frame()),
            critic: 2.0 * self.cfg.lambda_critic / n as f32,
        };
        let groups = n.div_ceil(GROUP);
        while self.kept.len() < groups {
            self.kept.push(DenseKept::new());
            self.group_grads.push(vec![0.0; NET_OFF[22]]);
        }
        let (simd, net, target, gamma) =
            (self.simd, &self.nets.net, &self.nets.target, self.cfg.gamma);
        // Scratch per concurrent task, not per group: about 2 MiB each, so fewer of them stay in
        // the cache. Which scratch a group gets changes no result (a group writes all it reads).
        let pool = std::sync::Mutex::new(std::mem::take(&mut self.works));
        let per_group: Vec<(Vec<f32>, f32)> = self.kept[..groups]
            .par_iter_mut()
            .zip(self.group_grads[..groups].par_iter_mut())
            .enumerate()
            .map_init(
                || Scratch::take(&pool),
                |wk, (gi, (kept, g))| {
                    // Zero the group's sums but the two dense ∂W, which `dense_weight_grads` writes
                    // for the whole minibatch from the kept factors.
                    for r in NOT_DENSE_W {
                        g[r].fill(0.0);
                    }
                    let rows = gi * GROUP..((gi + 1) * GROUP).min(n);
                    let wk = wk.work.as_mut().expect("a scratch until dropped");
                    let (deltas, sq) =
                        pixel_group(simd, net, target, gamma, &prep, coef, b, rows, wk, kept, g);
                    // Σ over the group's samples in order.
                    let sq = sq.iter().fold(0.0f32, |a, s| a + s);
                    (deltas, sq)
                },
            )
            .collect();
        self.works = pool.into_inner().unwrap_or_else(|e| e.into_inner());
        let mut td_error = Vec::with_capacity(n);
        let mut sq = 0.0f64;
        for (d, s) in per_group {
            td_error.extend(d);
            sq += s as f64;
        }
        let rec_loss = (sq / (n as f64 * self.cfg.rec_reduction.per_frame() as f64)) as f32;
        let critic_loss = weighted_mse(&td_error, b.weight);
        finite(rec_loss, "reconstruction loss")?;
        finite(critic_loss, "critic loss")?;
        // Σ over groups, in group order: the dense layers' ∂W from the kept factors (the two
        // tensors are apart in the gradient, the decoder's after the encoder's), the rest from
        // the groups' sums.
        let (first, rest) = self.group_grads[..groups].split_at_mut(1);
        let total = &mut first[0];
        {
            let kept: Vec<&DenseKept> = self.kept[..groups].iter().collect();
            let counts: Vec<usize> = (0..groups).map(|g| (n - g * GROUP).min(GROUP)).collect();
            let (lo, hi) = total.split_at_mut(NET_OFF[t::DFW]);
            let enc_dw = &mut lo[NET_OFF[t::EFW]..NET_OFF[t::EFW + 1]];
            let dec_dw = &mut hi[..NET_OFF[t::DFW + 1] - NET_OFF[t::DFW]];
            dense_weight_grads(simd, &kept, &counts, dec_dw, enc_dw);
        }
        for g in rest.iter() {
            for r in NOT_DENSE_W {
                for (a, b) in total[r.clone()].iter_mut().zip(&g[r]) {
                    *a += b;
                }
            }
        }
        // Tensor by tensor, element by element: φ's dense layer at its own rate
        // (`latent_lr_scale`; at 1 the same bits as one call over all 22).
        let lr = self.cfg.lr_critic as f32;
        let lr_phi = lr * self.cfg.latent_lr_scale;
        let eps = self.cfg.adam_eps;
        let (net, adam) = (&mut self.nets.net, &mut self.net_adam);
        let phi = NET_OFF[t::EFW]..NET_OFF[t::EFB + 1];
        // `encoder_delay`: f steps once the decoder has made that many steps (its count is
        // the Eq. 5 updates so far; a latent update never steps it).
        if adam.steps[t::DFW] >= self.cfg.encoder_delay {
            adam.step(net, total, &NET_OFF, 0..t::EFW, lr, eps);
            adam.step(
                net,
                &total[phi.start..phi.end],
                &NET_OFF,
                t::EFW..t::EFB + 1,
                lr_phi,
                eps,
            );
        }
        adam.step(
            net,
            &total[NET_OFF[t::DFW]..],
            &NET_OFF,
            t::DFW..22,
            lr,
            eps,
        );
        Ok(UpdateStats::new(td_error, rec_loss, critic_loss, 0.0))
    }

    /// One latent step: the critic head on (φ, r, φ′) and CACLA's actor step where δ > 0.
    pub fn latent_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        self.latent_step(b, true)
    }

    /// The critic head's step alone on (φ, r, φ′), no actor step: `observation = "state"`'s
    /// Eq. 5 update, on real transitions.
    pub fn critic_update(&mut self, b: &LatentBatch) -> Result<UpdateStats> {
        self.latent_step(b, false)
    }

    fn latent_step(&mut self, b: &LatentBatch, actor: bool) -> Result<UpdateStats> {
        let n = b.r.len();
        let y = self.td_targets(b.phi_next, b.r, b.terminal);
        // Gradients of the critic head only (laid out from CRITIC_BASE).
        let mut g = [0.0f32; CRITIC_LEN];
        let mut h = [0.0; HEAD_HIDDEN];
        // The latent critic loss is mean(w·δ²) alone (no λ: Eq. 5 weighs the pixel update).
        let coef = 2.0 / n as f32;
        let mut td_error = Vec::with_capacity(n);
        let net = &self.nets.net;
        for (i, &yi) in y.iter().enumerate() {
            let v = critic_head(net, &b.phi[i], &mut h);
            let delta = yi - v;
            td_error.push(delta);
            critic_head_back(
                net,
                &b.phi[i],
                &h,
                -coef * b.weight[i] * delta,
                &mut g,
                None,
            );
        }
        let critic_loss = weighted_mse(&td_error, b.weight);
        finite(critic_loss, "latent critic loss")?;
        self.net_adam.step(
            &mut self.nets.net,
            &g,
            &NET_OFF,
            t::CRITIC,
            self.cfg.lr_critic as f32,
            self.cfg.adam_eps,
        );

        // CACLA (Eq. 4): where δ > 0, regress Ac(φ) toward the action taken (mean squared error
        // over the positive rows and both outputs).
        let pos: Vec<usize> = (0..n).filter(|&i| actor && td_error[i] > 0.0).collect();
        let mut actor_loss = 0.0;
        if !pos.is_empty() {
            let mut ga = vec![0.0f32; ACTOR_OFF[4]];
            let actor = &self.nets.actor;
            let w2 = ten(actor, &ACTOR_OFF, 2);
            let scale = 2.0 / (pos.len() * ACTIONS) as f32;
            let mut sum = 0.0f64;
            for &i in &pos {
                let out = actor_head(actor, &b.phi[i], &mut h);
                let mut gh = [0.0f32; HEAD_HIDDEN];
                for o in 0..ACTIONS {
                    let d = out[o] - b.a[i][o];
                    sum += (d * d) as f64;
                    let gz = scale * d * (1.0 - out[o] * out[o]);
                    ga[ACTOR_OFF[3] + o] += gz;
                    for j in 0..HEAD_HIDDEN {
                        ga[ACTOR_OFF[2] + j * ACTIONS + o] += h[j] * gz;
                        if h[j] > 0.0 {
                            gh[j] += w2[j * ACTIONS + o] * gz;
                        }
                    }
                }
                for j in 0..HEAD_HIDDEN {
                    ga[ACTOR_OFF[1] + j] += gh[j];
                    for k in 0..LATENT {
                        ga[ACTOR_OFF[0] + k * HEAD_HIDDEN + j] += b.phi[i][k] * gh[j];
                    }
                }
            }
            actor_loss = (sum / (pos.len() * ACTIONS) as f64) as f32;
            finite(actor_loss, "actor loss")?;
            self.actor_adam.step(
                &mut self.nets.actor,
                &ga,
                &ACTOR_OFF,
                0..4,
                self.cfg.lr_actor as f32,
                self.cfg.adam_eps,
            );
        }
        Ok(UpdateStats::new(td_error, 0.0, critic_loss, actor_loss))
    }

    /// θ′ ← τθ + (1−τ)θ′ for the whole target copy (g′ too, as burn's id-matched update does;
    /// only f′ and V′ are ever read).
    pub fn update_target(&mut self) {
        // One thread: split over two, `bench learner`'s latent step (this and a critic update)
        // took 96-130 µs against 85-90.
        let tau = self.cfg.tau;
        for (t, o) in self.nets.target.iter_mut().zip(&self.nets.net) {
            *t = *t * (1.0 - tau) + *o * tau;
        }
    }
}

fn weighted_mse(delta: &[f32], w: &[f32]) -> f32 {
    let s: f64 = delta.iter().zip(w).map(|(d, w)| (w * d * d) as f64).sum();
    (s / delta.len().max(1) as f64) as f32
}

/// Floating-point operations of one pixel update at batch `b` (2 per multiply-add): the target
/// encoder on s′, the forward pass of f, g and V, the weight gradients of every layer and the
/// input gradients of every layer but the first, each conv counted as the direct sum (9
/// multiply-adds per pixel and channel pair). The conv passes that run by Winograd's F(2x2, 3x3)
/// ([`conv::Kernel`]) do fewer, so a rate from this count is the update's work per second (an
/// *effective* rate), which can pass the FMA peak.
pub fn pixel_update_flop(b: usize) -> f64 {
    let conv = |l: ConvLayer| (HW * 9 * l.c_in * l.c_out) as f64;
    let dense = (BOT * HW * LATENT) as f64;
    let head = (LATENT * HEAD_HIDDEN + HEAD_HIDDEN) as f64;
    let e1 = conv(E1);
    let enc_rest = conv(E2) + conv(E3) + dense;
    let dec = dense + conv(D1) + conv(D2) + conv(D3) + conv(D4);
    let fwd = e1 + enc_rest + dec + head;
    let bwd = 2.0 * fwd - e1;
    let target = e1 + enc_rest + head;
    2.0 * b as f64 * (fwd + bwd + target)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `exp_poly` within 1 ulp (of |e^x|·ε) of e^x (in f64) over the range a sigmoid's input
    /// spans, fused and not; and the sigmoid's saturation.
    #[test]
    fn the_vectorised_exp_is_within_1_ulp() {
        for fma in [false, true] {
            let mut worst = 0.0f64;
            let mut x = -87.0f32;
            while x < 88.0 {
                let got = if fma {
                    exp_poly::<true>(x)
                } else {
                    exp_poly::<false>(x)
                } as f64;
                let want = (x as f64).exp();
                let ulp = (want as f32).abs() as f64 * f32::EPSILON as f64;
                worst = worst.max((got - want).abs() / ulp);
                x += 0.000_37;
            }
            assert!(worst <= 1.0, "fma={fma}: {worst} ulp");
        }
        assert_eq!(exp_poly::<true>(-1000.0), 0.0);
        assert!(exp_poly::<true>(1000.0).is_finite());
        assert_eq!(exp_poly::<true>(0.0), 1.0);
    }

    fn learner() -> CpuLearner {
        CpuLearner::new(
            CaclaConfig::default(),
            super::super::burn_learner::initial_networks(3),
        )
        .unwrap()
    }

    /// n random frame pairs (s, s′) of `seed`, action (0.3, −0.4), reward i + `r0` for sample
    /// i, none terminal, weight `w`: the columns of a [`PixelBatch`] ([`Self::batch`]).
    struct RandomBatch {
        frames: Vec<u8>,
        a: Vec<[f32; ACTIONS]>,
        r: Vec<f32>,
        t: Vec<bool>,
        w: Vec<f32>,
    }

    impl RandomBatch {
        fn new(seed: u64, n: usize, r0: f32, w: f32) -> Self {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
            Self {
                frames: (0..2 * n * FRAME_LEN).map(|_| rng.random()).collect(),
                a: vec![[0.3, -0.4]; n],
                r: (0..n).map(|i| i as f32 + r0).collect(),
                t: vec![false; n],
                w: vec![w; n],
            }
        }

        fn batch(&self) -> PixelBatch<'_> {
            let (s, s_next) = self.frames.split_at(self.r.len() * FRAME_LEN);
            PixelBatch {
                s: s.into(),
                s_next: s_next.into(),
                a: &self.a,
                r: &self.r,
                terminal: &self.t,
                weight: &self.w,
            }
        }
    }

    #[test]
    fn polyak_update_matches_its_formula() {
        let mut l = learner();
        for (k, v) in l.nets.net.iter_mut().enumerate() {
            *v = (k % 7) as f32 * 0.1;
        }
        let (before, online) = (l.nets.target.clone(), l.nets.net.clone());
        l.cfg.tau = 0.1;
        l.update_target();
        for ((t, b), o) in l.nets.target.iter().zip(&before).zip(&online) {
            let want = 0.1 * o + 0.9 * b;
            assert!((t - want).abs() < 1e-6, "{t} vs {want}");
        }
        assert_eq!(l.nets.net, online, "the online network must not move");
    }

    /// `init_latent_bias` sets φ's 16 biases, in the networks and the target, and nothing else.
    #[test]
    fn latent_bias_init_sets_the_dense_layers_biases_only() {
        let n0 = crate::agent::burn_learner::initial_networks(3);
        let mut n = n0.clone();
        n.init_latent_bias(1.0);
        let r = NET_OFF[t::EFB]..NET_OFF[t::EFB + 1];
        assert_eq!(r.len(), LATENT);
        for (v, v0) in [(&n.net, &n0.net), (&n.target, &n0.target)] {
            assert!(v[r.clone()].iter().all(|&b| b == 1.0));
            assert_eq!(v[..r.start], v0[..r.start]);
            assert_eq!(v[r.end..], v0[r.end..]);
        }
        assert_eq!(n.actor, n0.actor);
    }

    /// Adam's first step moves every parameter with a gradient by ~lr against its sign
    /// (m̂/√v̂ = ±1), and a tensor without a step keeps its step count.
    #[test]
    fn adam_follows_burns_formula() {
        let mut a = Adam::new(4, 2);
        let off = [0, 2, 4];
        let mut p = vec![1.0f32; 4];
        let g = [0.5f32, -2.0, 3.0, 0.0];
        a.step(&mut p, &g, &off, 0..1, 0.01, 1e-8);
        assert!(
            (p[0] - 0.99).abs() < 1e-6 && (p[1] - 1.01).abs() < 1e-6,
            "{p:?}"
        );
        assert_eq!(&p[2..], &[1.0, 1.0], "tensor 1 was not stepped");
        assert_eq!(a.steps, vec![1, 0]);
    }

    #[test]
    fn a_wrong_layout_is_an_error() {
        let mut n = super::super::burn_learner::initial_networks(1);
        n.target.pop();
        let e = CpuLearner::new(CaclaConfig::default(), n).err().unwrap();
        assert!(e.to_string().contains("target"), "{e}");
    }

    /// The AVX2 dense kernels (`dense_avx2`) give the bits of their portable twins (the same
    /// fused loops compiled without the AVX2 path), for every group size 1..=8 (their blocks
    /// of 4, 2 and 1 samples), at the AVX2 level and at the AVX-512 level (which runs them for
    /// `enc_dense_many` and both backward passes, its own plain loop for `dec_dense_many`).
    #[test]
    fn the_avx2_dense_kernels_give_the_bits_of_the_plain_loops() {
        use rand::{Rng, SeedableRng};
        if !Simd::Avx2.supported() {
            eprintln!("skipped: this CPU has no AVX2, so there is no AVX2 kernel to compare");
            return;
        }
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let mut rand =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (w, wb, h3s) = (
            rand(BOT * HW * LATENT),
            rand(BOT * HW),
            rand(GROUP * BOT * HW),
        );
        let (g_dec, gp) = (rand(GROUP * BOT * HW), rand(GROUP * LATENT));
        let mut enc: Vec<EncWork> = (0..GROUP).map(|_| EncWork::new()).collect();
        for (s, e) in enc.iter_mut().enumerate() {
            unpad_inverse(&h3s[s * BOT * HW..][..BOT * HW], &mut e.h3);
        }
        let phis: Vec<[f32; LATENT]> = (0..GROUP)
            .map(|s| std::array::from_fn(|k| gp[s * LATENT + k]))
            .collect();
        // The AVX-512 level runs three of these copies, and its own plain loop for the fourth.
        let levels = [Simd::Avx2, Simd::Avx512]
            .into_iter()
            .filter(|s| s.supported());
        for (simd, m) in levels.flat_map(|s| (1..=GROUP).map(move |m| (s, m))) {
            let name = |what: &str| format!("{what}, {m} samples, {}", simd.name());
            // f's dense layer.
            let (mut want, mut got) = (vec![[0.0f32; LATENT]; m], vec![[0.0f32; LATENT]; m]);
            enc_dense_many_impl::<true, 4>(&h3s, &w, &wb[..LATENT], &mut want);
            enc_dense_many(simd, &h3s, &w, &wb[..LATENT], &mut got);
            assert!(
                bits(want.as_flattened()) == bits(got.as_flattened()),
                "{}",
                name("enc_dense_many")
            );
            // g's dense layer.
            let mut want: Vec<Vec<f32>> = (0..m).map(|_| conv::planes(BOT)).collect();
            let mut got = want.clone();
            dec_dense_many_impl::<true, 4>(&phis[..m], &w, &wb, &mut want);
            dec_dense_many(simd, &phis[..m], &w, &wb, &mut got);
            assert!(
                bits(want.concat().as_slice()) == bits(got.concat().as_slice()),
                "{}",
                name("dec_dense_many")
            );
            // Their backward passes.
            let (mut db_w, mut db_g) = (vec![0.5f32; BOT * HW], vec![0.5f32; BOT * HW]);
            let (mut gw, mut gg) = (phis[..m].to_vec(), phis[..m].to_vec());
            let mut lanes = vec![[[0.0f32; W]; LATENT]; GROUP];
            dec_dense_back_many_impl::<true, 4>(
                &w,
                &g_dec,
                GROUP - m,
                &mut db_w,
                &mut gw,
                &mut lanes,
            );
            dec_dense_back_many(simd, &w, &g_dec, GROUP - m, &mut db_g, &mut gg, &mut lanes);
            assert!(
                bits(gw.as_flattened()) == bits(gg.as_flattened()),
                "{}",
                name("dec_dense_back_many ∂φ")
            );
            assert!(
                bits(&db_w) == bits(&db_g),
                "{}",
                name("dec_dense_back_many ∂b")
            );
            let mut want: Vec<Vec<f32>> = (0..m).map(|_| conv::planes(BOT)).collect();
            let mut got = want.clone();
            let (mut db_w, mut db_g) = (vec![0.5f32; LATENT], vec![0.5f32; LATENT]);
            enc_dense_back_many_impl::<true, 4>(&enc[..m], &w, &phis[..m], &mut db_w, &mut want);
            enc_dense_back_many(simd, &enc[..m], &w, &phis[..m], &mut db_g, &mut got);
            assert!(
                bits(want.concat().as_slice()) == bits(got.concat().as_slice()),
                "{}",
                name("enc_dense_back_many ∂h3")
            );
            assert!(
                bits(&db_w) == bits(&db_g),
                "{}",
                name("enc_dense_back_many ∂b")
            );
        }
    }

    /// A minibatch of frames sliced where a replay buffer keeps them updates the networks as
    /// the same frames packed into one buffer.
    #[test]
    fn sliced_frames_update_as_packed_ones() {
        use super::super::cacla::Frames;
        use rand::{Rng, SeedableRng};
        let n = 12;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let packed: Vec<u8> = (0..2 * n * FRAME_LEN).map(|_| rng.random()).collect();
        let (s, s_next) = packed.split_at(n * FRAME_LEN);
        let each = |f: &[u8]| -> Vec<Vec<u8>> { f.chunks(FRAME_LEN).map(<[u8]>::to_vec).collect() };
        let (s_own, s_next_own) = (each(s), each(s_next));
        let s_each: Vec<&[u8]> = s_own.iter().map(|f| &f[..]).collect();
        let s_next_each: Vec<&[u8]> = s_next_own.iter().map(|f| &f[..]).collect();
        let (a, r, t, w) = (
            vec![[0.3f32, -0.4]; n],
            vec![1.5f32; n],
            vec![false; n],
            vec![0.8f32; n],
        );
        let update = |s: Frames, s_next: Frames| {
            let mut l = learner();
            let b = PixelBatch {
                s,
                s_next,
                a: &a,
                r: &r,
                terminal: &t,
                weight: &w,
            };
            let st = l.pixel_update(&b).unwrap();
            (l.nets.net, st.td_error)
        };
        let want = update(Frames::Packed(s), Frames::Packed(s_next));
        let got = update(Frames::Each(&s_each), Frames::Each(&s_next_each));
        assert!(want == got);
    }

    /// `latent_lr_scale` scales φ's dense layer's Adam step alone: the other tensors take the
    /// bits of an unscaled update, and φ's weights and biases a step `scale` times as long (the
    /// step is linear in lr; to float rounding). At 1 the update is the one of a single Adam
    /// call over all tensors.
    #[test]
    fn latent_lr_scale_scales_the_dense_layers_step_only() {
        let b = RandomBatch::new(7, 8, -3.0, 1.0);
        let update = |scale: f32| {
            let mut l = learner();
            l.cfg.latent_lr_scale = scale;
            let before = l.nets.net.clone();
            l.pixel_update(&b.batch()).unwrap();
            (before, l.nets.net)
        };
        let (p0, one) = update(1.0);
        let (_, quarter) = update(0.25);
        let phi = NET_OFF[t::EFW]..NET_OFF[t::EFB + 1];
        assert_eq!(one[..phi.start], quarter[..phi.start]);
        assert_eq!(one[phi.end..], quarter[phi.end..]);
        let (mut moved, mut worst) = (0, 0.0f32);
        for k in phi {
            let (d1, dq) = (one[k] - p0[k], quarter[k] - p0[k]);
            if d1.abs() > 1e-6 {
                moved += 1;
                worst = worst.max((dq / d1 - 0.25).abs());
            }
        }
        assert!(moved > 1000, "{moved} of φ's parameters moved");
        assert!(worst < 0.02, "step ratio off by {worst}");
        // Scale 1 is one Adam call over the 22 tensors, as before the field.
        let mut l = learner();
        let mut g = vec![0.0f32; NET_OFF[22]];
        let mut p = l.nets.net.clone();
        for (i, v) in g.iter_mut().enumerate() {
            *v = ((i % 7) as f32 - 3.0) * 1e-3;
        }
        let mut whole = l.net_adam.clone();
        whole.step(&mut p, &g, &NET_OFF, 0..22, 1e-3, 1e-5);
        let lr = 1e-3f32;
        let (net, adam) = (&mut l.nets.net, &mut l.net_adam);
        adam.step(net, &g, &NET_OFF, 0..t::EFW, lr, 1e-5);
        adam.step(
            net,
            &g[NET_OFF[t::EFW]..NET_OFF[t::EFB + 1]],
            &NET_OFF,
            t::EFW..t::EFB + 1,
            lr * 1.0,
            1e-5,
        );
        adam.step(net, &g[NET_OFF[t::DFW]..], &NET_OFF, t::DFW..22, lr, 1e-5);
        assert!(p == *net && whole == *adam);
    }

    /// `encoder_delay = 2`: the first two Eq. 5 updates leave the encoder f as it was (its Adam
    /// steps at 0) and train the decoder and the critic head; the third steps f as Adam's first.
    #[test]
    fn encoder_delay_holds_the_encoder_for_its_updates() {
        let b = RandomBatch::new(8, 8, -3.0, 1.0);
        let mut l = learner();
        l.cfg.encoder_delay = 2;
        let f = 0..NET_OFF[t::DFW];
        let p0 = l.nets.net.clone();
        for k in 0..3 {
            let before = l.nets.net.clone();
            l.pixel_update(&b.batch()).unwrap();
            let f_moved = l.nets.net[f.clone()] != before[f.clone()];
            let rest_moved = l.nets.net[f.end..] != before[f.end..];
            assert_eq!(f_moved, k == 2, "update {k}");
            assert!(rest_moved, "update {k}");
        }
        assert_eq!(l.net_adam.steps[t::E1W], 1);
        assert_eq!(l.net_adam.steps[t::DFW], 3);
        assert_ne!(l.nets.net[f.clone()], p0[f]);
    }

    /// Every copy of a kernel that fuses gives the bits of its twins (the conv and dense tests
    /// hold each pair), so an Eq. 5 update and a latent update at the AVX-512 level equal the
    /// AVX2 level's bit for bit, whichever copy each kernel runs at either. Skipped (and says
    /// so) on a CPU without AVX-512.
    #[test]
    fn the_avx512_level_updates_as_the_avx2_level_bit_for_bit() {
        if !Simd::Avx512.supported() {
            eprintln!("skipped: this CPU has no AVX-512, so there is no AVX-512 level to compare");
            return;
        }
        let b = RandomBatch::new(6, 12, -5.0, 0.8);
        let update = |simd: Simd| {
            let mut l = learner();
            l.simd = simd;
            let mut out = Vec::new();
            for _ in 0..2 {
                let st = l.pixel_update(&b.batch()).unwrap();
                out.extend(st.td_error.iter().map(|x| x.to_bits()));
                l.update_target();
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            (out, bits(&l.nets.net), bits(&l.nets.target))
        };
        assert!(
            update(Simd::Avx512) == update(Simd::Avx2),
            "the AVX-512 and AVX2 levels differ"
        );
    }

    /// Unpadded planes into padded ones (the inverse of `unpad_planes`).
    fn unpad_inverse(src: &[f32], dst: &mut [f32]) {
        for c in 0..BOT {
            for y in 0..H {
                dst[c * PLANE + at(y, 0)..][..W].copy_from_slice(&src[(c * H + y) * W..][..W]);
            }
        }
    }
}
