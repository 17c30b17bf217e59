//! One local model per ITM node (§IV-A, §V): M_n and R_n jointly as one small MLP
//! (φ 16 + a 2) → 20 tanh → [φ̂_{t+1} 16 (linear), r̂_t 1 (linear)], forward and backward by hand,
//! trained with Adam on the node's own recent transitions.
//!
//! # Parameter layout (shared with the GPU twin)
//!
//! All models live in one flat `Vec<f32>` of shape `[slots, STRIDE]`; slot = ITM node id. Within
//! one slot's row of `STRIDE` = 744 floats (offsets in floats; x = [φ_0..φ_15, a_0, a_1]):
//!
//! | offset | name | shape | element |
//! |---|---|---|---|
//! | `W1` = 0 | W1ᵀ | [18][20] | `W1 + j*20 + k`: input x_j → hidden unit k |
//! | `B1` = 360 | b1 | [20] | `B1 + k` |
//! | `W2` = 380 | W2ᵀ | [20][16] | `W2 + k*16 + o`: hidden unit k → latent output o |
//! | `B2` = 700 | b2 | [16] | `B2 + o` |
//! | `WR` = 716 | w_R | [20] | `WR + k`: hidden unit k → reward |
//! | `BR` = 736 | b_R | [1] | |
//! | 737..744 | padding | [7] | always 0 |
//!
//! h = tanh(b1 + Σ_j x_j W1ᵀ[j]), φ̂ = b2 + Σ_k h_k W2ᵀ[k], r̂ = b_R + Σ_k h_k w_R[k]. The
//! transposed ("input-major") weights make each layer a sum of scaled contiguous rows, which the
//! compiler vectorises. The CPU tanh is a rational approximation (Eigen's/XLA's, |error| < 1e-6);
//! the GPU may use its builtin tanh. An evaluation's output row is `[φ̂ (16), r̂]` ([`OUT`] floats).
//!
//! Adam's first and second moments use the same `[slots, STRIDE]` layout.
//!
//! Checkpoints (`crate::checkpoint`): everything is serialised (parameters, Adam moments and
//! step counts, ring buffers and heads, error statistics, RNGs, the dirty list) except the dirty
//! flags, rebuilt from the list; the invariants are checked when it is deserialised.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::intrinsic::ErrorStats;
use super::itm::NodeId;
use super::{Action, Latent, WorldModelConfig, ACTION_DIM, LATENT_DIM};

/// Inputs: φ and a.
pub const IN: usize = LATENT_DIM + ACTION_DIM;
/// Hidden tanh units (§V).
pub const HIDDEN: usize = 20;
/// Outputs: φ̂_{t+1} and r̂_t.
pub const OUT: usize = LATENT_DIM + 1;
/// Offset of W1ᵀ, `[IN][HIDDEN]`.
pub const W1: usize = 0;
/// Offset of b1, `[HIDDEN]`.
pub const B1: usize = W1 + IN * HIDDEN;
/// Offset of W2ᵀ, `[HIDDEN][LATENT_DIM]`.
pub const W2: usize = B1 + HIDDEN;
/// Offset of b2, `[LATENT_DIM]`.
pub const B2: usize = W2 + HIDDEN * LATENT_DIM;
/// Offset of w_R, `[HIDDEN]`.
pub const WR: usize = B2 + LATENT_DIM;
/// Offset of b_R.
pub const BR: usize = WR + HIDDEN;
/// Parameters of one model.
pub const PARAMS: usize = BR + 1;
/// Floats per slot: `PARAMS` padded to a multiple of 8 (32 bytes).
pub const STRIDE: usize = PARAMS.div_ceil(8) * 8;

const _: () = assert!(PARAMS == 737 && STRIDE == 744);

/// Queries per rayon task in [`LocalModels::evaluate_into`].
const EVAL_CHUNK: usize = 64;

/// One model evaluation: node n, φ, a. `#[repr(C)]`, 80 bytes, for upload as is.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Query {
    pub phi: Latent,
    pub action: Action,
    pub node: NodeId,
    pub _pad: u32,
}

impl Query {
    pub fn new(node: NodeId, phi: Latent, action: Action) -> Self {
        Self {
            phi,
            action,
            node,
            _pad: 0,
        }
    }
}

/// A stored transition (φ, a, r, φ') of a node, r being R_n's target.
#[repr(C)]
#[derive(
    Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable, Serialize, Deserialize,
)]
pub struct Transition {
    pub phi: Latent,
    pub action: Action,
    pub reward: f32,
    pub next_phi: Latent,
}

/// What a slot keeps besides its parameters and Adam moments.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct NodeState {
    alive: bool,
    /// Recent transitions, a ring of at most `buffer_size`.
    buffer: Vec<Transition>,
    /// Where the next transition goes once the ring is full.
    head: usize,
    stats: ErrorStats,
    /// Adam steps taken.
    adam_t: u32,
    /// Draws this node's minibatches.
    rng: Pcg64,
}

/// The ensemble of local models, one per slot.
///
/// Serialised as [`LocalModelsData`] (the dirty flags are rebuilt from the dirty list).
#[derive(Clone, Serialize, Deserialize)]
#[serde(try_from = "LocalModelsData")]
pub struct LocalModels {
    /// `[slots, STRIDE]`, see the module doc.
    params: Vec<f32>,
    /// Adam's first moment, `[slots, STRIDE]`.
    adam_m: Vec<f32>,
    /// Adam's second moment, `[slots, STRIDE]`.
    adam_v: Vec<f32>,
    nodes: Vec<NodeState>,
    adam: Adam,
    buffer_size: usize,
    minibatch: usize,
    sigma: usize,
    w: usize,
    /// Slots whose parameters changed (initialised, freed or trained) since the last
    /// [`LocalModels::take_dirty`], ascending once taken; `is_dirty` marks membership.
    dirty: Vec<NodeId>,
    #[serde(skip_serializing)]
    is_dirty: Vec<bool>,
}

/// What a serialised [`LocalModels`] holds: its fields less the dirty flags, in the same order.
#[derive(Deserialize)]
pub struct LocalModelsData {
    params: Vec<f32>,
    adam_m: Vec<f32>,
    adam_v: Vec<f32>,
    nodes: Vec<NodeState>,
    adam: Adam,
    buffer_size: usize,
    minibatch: usize,
    sigma: usize,
    w: usize,
    dirty: Vec<NodeId>,
}

impl TryFrom<LocalModelsData> for LocalModels {
    type Error = String;

    /// Checks the array lengths and every slot's ring and statistics; rebuilds the dirty flags.
    fn try_from(d: LocalModelsData) -> Result<Self, String> {
        let slots = d.nodes.len();
        for (name, v) in [
            ("params", &d.params),
            ("adam_m", &d.adam_m),
            ("adam_v", &d.adam_v),
        ] {
            if v.len() != slots * STRIDE {
                return Err(format!(
                    "local models: {name} has {} floats, {slots} slots need {}",
                    v.len(),
                    slots * STRIDE
                ));
            }
        }
        if d.buffer_size == 0 || d.minibatch == 0 {
            return Err("local models: buffer_size and minibatch must be positive".into());
        }
        for (i, n) in d.nodes.iter().enumerate() {
            let ring_ok = n.buffer.len() <= d.buffer_size
                && (n.head == 0 || (n.buffer.len() == d.buffer_size && n.head < d.buffer_size));
            if !ring_ok
                || !n.stats.is_consistent(d.sigma, d.w)
                || (!n.alive && !n.buffer.is_empty())
            {
                return Err(format!(
                    "local models: slot {i} has an inconsistent buffer or statistics"
                ));
            }
        }
        let mut is_dirty = vec![false; slots];
        for &s in &d.dirty {
            let Some(f) = is_dirty.get_mut(s as usize).filter(|f| !**f) else {
                return Err(format!(
                    "local models: dirty slot {s} repeated or out of range"
                ));
            };
            *f = true;
        }
        Ok(Self {
            params: d.params,
            adam_m: d.adam_m,
            adam_v: d.adam_v,
            nodes: d.nodes,
            adam: d.adam,
            buffer_size: d.buffer_size,
            minibatch: d.minibatch,
            sigma: d.sigma,
            w: d.w,
            dirty: d.dirty,
            is_dirty,
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
struct Adam {
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
}

impl LocalModels {
    /// No slots yet; sizes and Adam settings from `cfg`.
    pub fn new(cfg: &WorldModelConfig) -> Self {
        Self {
            params: Vec::new(),
            adam_m: Vec::new(),
            adam_v: Vec::new(),
            nodes: Vec::new(),
            adam: Adam {
                lr: cfg.learning_rate,
                beta1: cfg.adam_beta1,
                beta2: cfg.adam_beta2,
                eps: cfg.adam_epsilon,
            },
            buffer_size: cfg.buffer_size.max(1),
            minibatch: cfg.minibatch.max(1),
            sigma: cfg.sigma,
            w: cfg.lp_window,
            dirty: Vec::new(),
            is_dirty: Vec::new(),
        }
    }

    /// Slots, live and free.
    pub fn slots(&self) -> usize {
        self.nodes.len()
    }

    /// Whether these models were built with `cfg`'s Adam settings, sizes and windows (a check
    /// of a deserialised world model against its config).
    pub fn matches_config(&self, cfg: &WorldModelConfig) -> bool {
        let fresh = Self::new(cfg);
        self.adam == fresh.adam
            && (self.buffer_size, self.minibatch, self.sigma, self.w)
                == (fresh.buffer_size, fresh.minibatch, fresh.sigma, fresh.w)
    }

    pub fn is_alive(&self, slot: NodeId) -> bool {
        self.nodes.get(slot as usize).is_some_and(|n| n.alive)
    }

    /// Every slot's parameters, `[slots, STRIDE]` (the layout of the module doc).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// Adam's first and second moments of every slot, `[slots, STRIDE]` each.
    pub fn adam_moments(&self) -> (&[f32], &[f32]) {
        (&self.adam_m, &self.adam_v)
    }

    /// One slot's parameters.
    pub fn slot_params(&self, slot: NodeId) -> &[f32] {
        let i = slot as usize * STRIDE;
        &self.params[i..i + STRIDE]
    }

    /// The slots whose rows of [`LocalModels::params`] changed (initialised, freed or trained)
    /// since the last call, ascending: what a GPU twin re-uploads before evaluating.
    pub fn take_dirty(&mut self) -> Vec<NodeId> {
        for &s in &self.dirty {
            self.is_dirty[s as usize] = false;
        }
        let mut d = std::mem::take(&mut self.dirty);
        d.sort_unstable();
        d
    }

    fn mark_dirty(&mut self, slot: NodeId) {
        if !self.is_dirty[slot as usize] {
            self.is_dirty[slot as usize] = true;
            self.dirty.push(slot);
        }
    }

    /// The error statistics (<e_prd>, LP) of a slot.
    pub fn stats(&self, slot: NodeId) -> &ErrorStats {
        &self.nodes[slot as usize].stats
    }

    pub fn stats_mut(&mut self, slot: NodeId) -> &mut ErrorStats {
        &mut self.nodes[slot as usize].stats
    }

    /// The transitions a slot holds for its training (ring order, not time order).
    pub fn buffer(&self, slot: NodeId) -> &[Transition] {
        &self.nodes[slot as usize].buffer
    }

    fn ensure_slot(&mut self, slot: NodeId) {
        let need = slot as usize + 1;
        if self.nodes.len() < need {
            self.params.resize(need * STRIDE, 0.0);
            self.adam_m.resize(need * STRIDE, 0.0);
            self.adam_v.resize(need * STRIDE, 0.0);
            self.is_dirty.resize(need, false);
            let (sigma, w) = (self.sigma, self.w);
            self.nodes.resize_with(need, || NodeState {
                alive: false,
                buffer: Vec::new(),
                head: 0,
                stats: ErrorStats::new(sigma, w),
                adam_t: 0,
                rng: Pcg64::seed_from_u64(0),
            });
        }
    }

    /// Starts a fresh model in `slot`: Glorot-uniform weights (limit √(6 / (fan_in + fan_out)),
    /// per layer: 18→20, 20→16, 20→1), zero biases, zero Adam state, empty buffer and statistics.
    /// `rng` draws the weights and then the node's minibatches.
    pub fn init_fresh(&mut self, slot: NodeId, mut rng: Pcg64) {
        self.reset_slot(slot);
        let i = slot as usize * STRIDE;
        let p = &mut self.params[i..i + STRIDE];
        let l1 = (6.0f32 / (IN + HIDDEN) as f32).sqrt();
        let l2 = (6.0f32 / (HIDDEN + LATENT_DIM) as f32).sqrt();
        let lr = (6.0f32 / (HIDDEN + 1) as f32).sqrt();
        for v in &mut p[W1..B1] {
            *v = rng.random_range(-l1..l1);
        }
        for v in &mut p[W2..B2] {
            *v = rng.random_range(-l2..l2);
        }
        for v in &mut p[WR..BR] {
            *v = rng.random_range(-lr..lr);
        }
        self.nodes[slot as usize].rng = rng;
    }

    /// Starts `slot` as a copy of live slot `from`'s weights, with fresh Adam state, buffer and
    /// statistics.
    pub fn init_copy(&mut self, slot: NodeId, from: NodeId, rng: Pcg64) {
        self.reset_slot(slot);
        let (s, f) = (slot as usize * STRIDE, from as usize * STRIDE);
        self.params.copy_within(f..f + STRIDE, s);
        self.nodes[slot as usize].rng = rng;
    }

    fn reset_slot(&mut self, slot: NodeId) {
        self.ensure_slot(slot);
        self.mark_dirty(slot);
        let i = slot as usize * STRIDE;
        self.params[i..i + STRIDE].fill(0.0);
        self.adam_m[i..i + STRIDE].fill(0.0);
        self.adam_v[i..i + STRIDE].fill(0.0);
        let n = &mut self.nodes[slot as usize];
        n.alive = true;
        n.buffer.clear();
        n.head = 0;
        n.stats.clear();
        n.adam_t = 0;
    }

    /// Drops the model of a removed node: zero parameters, no buffer, no statistics.
    pub fn free_slot(&mut self, slot: NodeId) {
        if (slot as usize) < self.nodes.len() {
            self.reset_slot(slot);
            let n = &mut self.nodes[slot as usize];
            n.alive = false;
            n.buffer = Vec::new();
        }
    }

    /// Stores a transition in a live slot's ring buffer (the oldest goes once it is full).
    pub fn push_transition(&mut self, slot: NodeId, t: Transition) {
        let cap = self.buffer_size;
        let n = &mut self.nodes[slot as usize];
        debug_assert!(n.alive);
        if n.buffer.len() < cap {
            n.buffer.push(t);
        } else {
            n.buffer[n.head] = t;
            n.head = (n.head + 1) % cap;
        }
    }

    /// Evaluates every query (rayon over chunks of 64): `out[i]` = [φ̂ (16), r̂] of query i under
    /// its node's model. Panics if a query names a slot beyond [`LocalModels::slots`] (a free
    /// slot evaluates its zero parameters to 0).
    pub fn evaluate_into(&self, queries: &[Query], out: &mut Vec<[f32; OUT]>) {
        let slots = self.slots();
        assert!(
            queries.iter().all(|q| (q.node as usize) < slots),
            "a query names a slot beyond the {slots} slots"
        );
        out.clear();
        out.resize(queries.len(), [0.0; OUT]);
        queries
            .par_chunks(EVAL_CHUNK)
            .zip(out.par_chunks_mut(EVAL_CHUNK))
            .for_each(|(qs, os)| {
                for (q, o) in qs.iter().zip(os.iter_mut()) {
                    let p = self.row(q.node);
                    let mut h = [0.0f32; HIDDEN];
                    forward(p, &input(&q.phi, &q.action), &mut h, o);
                }
            });
    }

    /// [`LocalModels::evaluate_into`] into a new vector.
    pub fn evaluate(&self, queries: &[Query]) -> Vec<[f32; OUT]> {
        let mut out = Vec::new();
        self.evaluate_into(queries, &mut out);
        out
    }

    fn row(&self, slot: NodeId) -> &[f32; STRIDE] {
        let i = slot as usize * STRIDE;
        self.params[i..i + STRIDE]
            .try_into()
            .expect("a row of STRIDE")
    }

    /// `steps` Adam steps on every listed live slot (rayon over slots), each on a minibatch of
    /// `minibatch` transitions drawn uniformly, with replacement, from the slot's buffer by the
    /// slot's own RNG. The loss is the paper's, averaged over the minibatch:
    /// L = (1/B) Σ_b (||M_n(φ_b, a_b) − φ'_b||² + (R_n(φ_b, a_b) − r_b)²).
    pub fn train(&mut self, slots: &[NodeId], steps: usize) {
        let work: Vec<(NodeId, usize)> = slots.iter().map(|&s| (s, steps)).collect();
        self.train_each(&work);
    }

    /// [`Self::train`] with a step count per slot: `work` = (slot, steps) pairs (a slot listed
    /// twice trains for the sum). Returns the steps taken (dead or empty slots take none).
    pub fn train_each(&mut self, work: &[(NodeId, usize)]) -> u64 {
        let mut want = vec![0usize; self.slots()];
        for &(s, steps) in work {
            if self.is_alive(s) && !self.nodes[s as usize].buffer.is_empty() {
                want[s as usize] += steps;
            }
        }
        for s in 0..want.len() as NodeId {
            if want[s as usize] > 0 {
                self.mark_dirty(s);
            }
        }
        let total: u64 = want.iter().map(|&w| w as u64).sum();
        let (adam, mb) = (self.adam, self.minibatch);
        // Disjoint rows of the touched slots, then one rayon task per slot.
        let mut tasks: Vec<_> = self
            .params
            .chunks_exact_mut(STRIDE)
            .zip(self.adam_m.chunks_exact_mut(STRIDE))
            .zip(self.adam_v.chunks_exact_mut(STRIDE))
            .zip(self.nodes.iter_mut())
            .zip(&want)
            .filter(|(_, &w)| w > 0)
            .map(|(rows, &w)| (rows, w))
            .collect();
        tasks
            .par_iter_mut()
            .with_max_len(1)
            .for_each(|((((p, m), v), node), steps)| {
                let steps = *steps;
                let p: &mut [f32; STRIDE] = (&mut **p).try_into().expect("a row of STRIDE");
                let mut grad = [0.0f32; STRIDE];
                let mut batch = Vec::with_capacity(mb);
                for _ in 0..steps {
                    batch.clear();
                    let len = node.buffer.len();
                    for _ in 0..mb {
                        batch.push(node.buffer[node.rng.random_range(0..len)]);
                    }
                    loss_and_grad(p, &batch, &mut grad);
                    node.adam_t += 1;
                    adam_step(&adam, node.adam_t, p, m, v, &grad);
                }
            });
        total
    }
}

/// x = [φ, a].
#[inline(always)]
fn input(phi: &Latent, a: &Action) -> [f32; IN] {
    let mut x = [0.0f32; IN];
    x[..LATENT_DIM].copy_from_slice(phi);
    x[LATENT_DIM..].copy_from_slice(a);
    x
}

/// tanh by the odd rational minimax approximation of degree 13/6 used by Eigen and XLA, clamped
/// where tanh rounds to ±1 in f32; |error| < 1e-6, and it vectorises (no libm call).
#[inline(always)]
pub fn tanh_fast(x: f32) -> f32 {
    const C: f32 = 7.905_311_107_635_498_f64 as f32;
    const P13: f32 = -2.760_768_477_423_55e-16_f64 as f32;
    const P11: f32 = 2.000_187_904_824_77e-13_f64 as f32;
    const P9: f32 = -8.604_671_522_137_35e-11_f64 as f32;
    const P7: f32 = 5.122_297_090_371_14e-8_f64 as f32;
    const P5: f32 = 1.485_722_357_179_79e-5_f64 as f32;
    const P3: f32 = 6.372_619_288_754_36e-4_f64 as f32;
    const P1: f32 = 4.893_524_558_917_86e-3_f64 as f32;
    const Q6: f32 = 1.198_258_394_667_02e-6_f64 as f32;
    const Q4: f32 = 1.185_347_056_866_54e-4_f64 as f32;
    const Q2: f32 = 2.268_434_632_439e-3_f64 as f32;
    const Q0: f32 = 4.893_525_185_543_85e-3_f64 as f32;
    let x = x.clamp(-C, C);
    let x2 = x * x;
    let p = ((((((P13 * x2 + P11) * x2 + P9) * x2 + P7) * x2 + P5) * x2 + P3) * x2 + P1) * x;
    let q = ((Q6 * x2 + Q4) * x2 + Q2) * x2 + Q0;
    p / q
}

/// The forward pass of one model: h = tanh(W1 x + b1) into `h`, [φ̂, r̂] into `out`.
#[inline(always)]
fn forward(p: &[f32; STRIDE], x: &[f32; IN], h: &mut [f32; HIDDEN], out: &mut [f32; OUT]) {
    let mut z: [f32; HIDDEN] = p[B1..B1 + HIDDEN].try_into().expect("b1");
    for (j, &xj) in x.iter().enumerate() {
        let row: &[f32; HIDDEN] = p[W1 + j * HIDDEN..W1 + (j + 1) * HIDDEN]
            .try_into()
            .expect("W1 row");
        for k in 0..HIDDEN {
            z[k] += xj * row[k];
        }
    }
    for k in 0..HIDDEN {
        h[k] = tanh_fast(z[k]);
    }
    let mut y: [f32; LATENT_DIM] = p[B2..B2 + LATENT_DIM].try_into().expect("b2");
    for (k, &hk) in h.iter().enumerate() {
        let row: &[f32; LATENT_DIM] = p[W2 + k * LATENT_DIM..W2 + (k + 1) * LATENT_DIM]
            .try_into()
            .expect("W2 row");
        for o in 0..LATENT_DIM {
            y[o] += hk * row[o];
        }
    }
    // r̂ = b_R + Σ_k h_k w_R[k], in four fixed lanes.
    let wr: &[f32; HIDDEN] = p[WR..WR + HIDDEN].try_into().expect("w_R");
    let mut r = [0.0f32; 4];
    for c in 0..HIDDEN / 4 {
        for l in 0..4 {
            r[l] += h[4 * c + l] * wr[4 * c + l];
        }
    }
    out[..LATENT_DIM].copy_from_slice(&y);
    out[LATENT_DIM] = p[BR] + ((r[0] + r[1]) + (r[2] + r[3]));
}

/// The minibatch loss L (see [`LocalModels::train`]) and its gradient with respect to every
/// parameter of `p` into `grad` (padding gets 0). Hand-written backward pass:
/// dφ̂ = 2(φ̂ − φ')/B, dr̂ = 2(r̂ − r)/B; dW2ᵀ[k] += h_k dφ̂, dw_R[k] += h_k dr̂;
/// dh_k = W2ᵀ[k]·dφ̂ + w_R[k] dr̂; dz = dh (1 − h²); dW1ᵀ[j] += x_j dz, db1 += dz.
pub fn loss_and_grad(p: &[f32; STRIDE], batch: &[Transition], grad: &mut [f32; STRIDE]) -> f32 {
    grad.fill(0.0);
    let scale = 2.0 / batch.len().max(1) as f32;
    let mut loss = 0.0f32;
    for t in batch {
        let x = input(&t.phi, &t.action);
        let mut h = [0.0f32; HIDDEN];
        let mut out = [0.0f32; OUT];
        forward(p, &x, &mut h, &mut out);
        let mut dy = [0.0f32; LATENT_DIM];
        for o in 0..LATENT_DIM {
            let d = out[o] - t.next_phi[o];
            loss += d * d;
            dy[o] = scale * d;
        }
        let d = out[LATENT_DIM] - t.reward;
        loss += d * d;
        let dr = scale * d;

        for o in 0..LATENT_DIM {
            grad[B2 + o] += dy[o];
        }
        grad[BR] += dr;
        let mut dz = [0.0f32; HIDDEN];
        for k in 0..HIDDEN {
            let row = W2 + k * LATENT_DIM;
            let mut s = [0.0f32; LATENT_DIM];
            for o in 0..LATENT_DIM {
                grad[row + o] += h[k] * dy[o];
                s[o] = p[row + o] * dy[o];
            }
            grad[WR + k] += h[k] * dr;
            let dh = sum16(&s) + p[WR + k] * dr;
            dz[k] = dh * (1.0 - h[k] * h[k]);
        }
        for k in 0..HIDDEN {
            grad[B1 + k] += dz[k];
        }
        for (j, &xj) in x.iter().enumerate() {
            let row = W1 + j * HIDDEN;
            for k in 0..HIDDEN {
                grad[row + k] += xj * dz[k];
            }
        }
    }
    loss / batch.len().max(1) as f32
}

#[inline(always)]
fn sum16(s: &[f32; LATENT_DIM]) -> f32 {
    let mut t = [0.0f32; 8];
    for k in 0..8 {
        t[k] = s[k] + s[k + 8];
    }
    let mut u = [0.0f32; 4];
    for k in 0..4 {
        u[k] = t[k] + t[k + 4];
    }
    (u[0] + u[2]) + (u[1] + u[3])
}

/// One Adam step (Kingma & Ba, Algorithm 1): m ← β1 m + (1−β1) g, v ← β2 v + (1−β2) g²,
/// p ← p − lr m̂ / (√v̂ + ε) with m̂ = m / (1−β1^t), v̂ = v / (1−β2^t). Padding stays 0.
fn adam_step(a: &Adam, t: u32, p: &mut [f32; STRIDE], m: &mut [f32], v: &mut [f32], g: &[f32]) {
    let c1 = 1.0 / (1.0 - (a.beta1 as f64).powi(t as i32)) as f32;
    let c2 = 1.0 / (1.0 - (a.beta2 as f64).powi(t as i32)) as f32;
    let (m, v, g) = (&mut m[..PARAMS], &mut v[..PARAMS], &g[..PARAMS]);
    for i in 0..PARAMS {
        m[i] = a.beta1 * m[i] + (1.0 - a.beta1) * g[i];
        v[i] = a.beta2 * v[i] + (1.0 - a.beta2) * g[i] * g[i];
        p[i] -= a.lr * (m[i] * c1) / ((v[i] * c2).sqrt() + a.eps);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn models_with(slots: u32, seed: u64) -> LocalModels {
        let mut lm = LocalModels::new(&WorldModelConfig::default());
        for s in 0..slots {
            lm.init_fresh(s, Pcg64::seed_from_u64(seed + s as u64));
        }
        lm
    }

    fn random_transition(rng: &mut Pcg64) -> Transition {
        Transition {
            phi: std::array::from_fn(|_| rng.random_range(0.0..2.0)),
            action: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            reward: rng.random_range(-1.0..1.0),
            next_phi: std::array::from_fn(|_| rng.random_range(0.0..2.0)),
        }
    }

    /// The model in f64 with exact tanh, read from the layout table of the module doc with
    /// naive indexing: the reference for the fast forward pass (and for a GPU twin).
    fn reference_forward(p: &[f32], x: &[f32; IN]) -> [f64; OUT] {
        let mut h = [0.0f64; HIDDEN];
        for (k, hk) in h.iter_mut().enumerate() {
            let mut z = p[360 + k] as f64;
            for (j, &xj) in x.iter().enumerate() {
                z += xj as f64 * p[j * 20 + k] as f64;
            }
            *hk = z.tanh();
        }
        let mut out = [0.0f64; OUT];
        for (o, out_o) in out.iter_mut().enumerate().take(LATENT_DIM) {
            *out_o = p[700 + o] as f64
                + (0..HIDDEN)
                    .map(|k| h[k] * p[380 + k * 16 + o] as f64)
                    .sum::<f64>();
        }
        out[16] = p[736] as f64 + (0..HIDDEN).map(|k| h[k] * p[716 + k] as f64).sum::<f64>();
        out
    }

    fn reference_loss(p: &[f32], batch: &[Transition]) -> f64 {
        batch
            .iter()
            .map(|t| {
                let o = reference_forward(p, &input(&t.phi, &t.action));
                (0..LATENT_DIM)
                    .map(|k| (o[k] - t.next_phi[k] as f64).powi(2))
                    .sum::<f64>()
                    + (o[16] - t.reward as f64).powi(2)
            })
            .sum::<f64>()
            / batch.len() as f64
    }

    #[test]
    fn tanh_fast_is_accurate() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((tanh_fast(x) as f64 - (x as f64).tanh()).abs());
        }
        for x in [-1e4f32, -30.0, 30.0, 1e4] {
            worst = worst.max((tanh_fast(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < 1e-6, "max |tanh_fast − tanh| = {worst}");
        assert_eq!(tanh_fast(0.0), 0.0);
    }

    #[test]
    fn forward_matches_f64_reference_of_the_layout() {
        let lm = models_with(3, 11);
        let mut rng = Pcg64::seed_from_u64(1);
        let queries: Vec<Query> = (0..50)
            .map(|i| {
                let t = random_transition(&mut rng);
                Query::new(i % 3, t.phi, t.action)
            })
            .collect();
        let out = lm.evaluate(&queries);
        for (q, o) in queries.iter().zip(&out) {
            let r = reference_forward(lm.slot_params(q.node), &input(&q.phi, &q.action));
            for k in 0..OUT {
                assert!(
                    (o[k] as f64 - r[k]).abs() < 1e-5,
                    "{k}: {} vs {}",
                    o[k],
                    r[k]
                );
            }
        }
        assert!(lm.slot_params(0)[PARAMS..].iter().all(|&x| x == 0.0));
        assert_ne!(lm.slot_params(0), lm.slot_params(1));
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut lm = models_with(1, 4);
        // Non-zero biases, so their gradients are exercised away from the init.
        let mut rng = Pcg64::seed_from_u64(2);
        for i in (B1..W2).chain(B2..WR).chain(BR..PARAMS) {
            lm.params[i] = rng.random_range(-0.5..0.5);
        }
        let p: [f32; STRIDE] = lm.slot_params(0).try_into().unwrap();
        let batch: Vec<Transition> = (0..5).map(|_| random_transition(&mut rng)).collect();
        let mut grad = [0.0f32; STRIDE];
        let loss = loss_and_grad(&p, &batch, &mut grad);
        let ref_loss = reference_loss(&p, &batch);
        assert!(
            (loss as f64 - ref_loss).abs() < 1e-4 * ref_loss,
            "{loss} vs {ref_loss}"
        );
        // Central differences of the f64 reference loss, at every parameter.
        let h = 1e-3f32;
        let mut worst = 0.0f64;
        for i in 0..PARAMS {
            let (mut hi, mut lo) = (p, p);
            hi[i] += h;
            lo[i] -= h;
            let step = (hi[i] as f64) - (lo[i] as f64);
            let fd = (reference_loss(&hi, &batch) - reference_loss(&lo, &batch)) / step;
            let err = (grad[i] as f64 - fd).abs() / (fd.abs() + 1e-2);
            worst = worst.max(err);
            assert!(
                err < 1e-3,
                "param {i}: analytic {} vs numeric {fd}",
                grad[i]
            );
        }
        assert!(grad[PARAMS..].iter().all(|&g| g == 0.0));
        eprintln!("worst relative gradient error {worst:.2e}");
    }

    #[test]
    fn training_reduces_the_loss_on_its_buffer() {
        let mut lm = models_with(2, 8);
        let mut rng = Pcg64::seed_from_u64(3);
        let data: Vec<Transition> = (0..32).map(|_| random_transition(&mut rng)).collect();
        for t in &data {
            lm.push_transition(1, *t);
        }
        let loss0 = reference_loss(lm.slot_params(1), &data);
        let before0 = lm.slot_params(0).to_vec();
        assert_eq!(lm.take_dirty(), vec![0, 1], "initialised");
        assert!(lm.take_dirty().is_empty());
        for _ in 0..200 {
            lm.train(&[1], 10);
        }
        let loss1 = reference_loss(lm.slot_params(1), &data);
        assert!(loss1 < 0.2 * loss0, "{loss0} -> {loss1}");
        assert_eq!(
            lm.slot_params(0),
            before0.as_slice(),
            "untouched slot unchanged"
        );
        assert_eq!(lm.take_dirty(), vec![1], "trained");
        assert!(lm.slot_params(1)[PARAMS..].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn ring_buffer_keeps_the_most_recent() {
        let cfg = WorldModelConfig {
            buffer_size: 4,
            ..Default::default()
        };
        let mut lm = LocalModels::new(&cfg);
        lm.init_fresh(0, Pcg64::seed_from_u64(0));
        let mut rng = Pcg64::seed_from_u64(1);
        let ts: Vec<Transition> = (0..7).map(|_| random_transition(&mut rng)).collect();
        for t in &ts {
            lm.push_transition(0, *t);
        }
        let mut kept = lm.buffer(0).to_vec();
        kept.sort_by(|a, b| a.reward.partial_cmp(&b.reward).unwrap());
        let mut want = ts[3..].to_vec();
        want.sort_by(|a, b| a.reward.partial_cmp(&b.reward).unwrap());
        assert_eq!(kept, want);
        lm.free_slot(0);
        assert!(!lm.is_alive(0) && lm.buffer(0).is_empty());
        assert!(lm.slot_params(0).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn results_do_not_depend_on_thread_count() {
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut lm = models_with(40, 5);
                let mut rng = Pcg64::seed_from_u64(6);
                for s in 0..40 {
                    for _ in 0..20 {
                        lm.push_transition(s, random_transition(&mut rng));
                    }
                }
                let all: Vec<NodeId> = (0..40).collect();
                lm.train(&all, 10);
                let queries: Vec<Query> = (0..1000)
                    .map(|i| {
                        let t = random_transition(&mut rng);
                        Query::new(i % 40, t.phi, t.action)
                    })
                    .collect();
                (lm.params().to_vec(), lm.evaluate(&queries))
            })
        };
        assert_eq!(run(1), run(2));
    }
}
