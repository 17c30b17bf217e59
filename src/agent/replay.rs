//! Proportional prioritized experience replay (Schaul et al. 2016), as the paper uses for both
//! buffers (§IV, §V): B_pixel (s, a, r, s′, terminal) of 60K and B_latent (φ, a, r, φ′, terminal,
//! imagined) of 200K.
//!
//! - P(i) = p_i^α / Σ_k p_k^α with p_i = |δ_i| + ε (α = 0.6);
//! - importance weights w_i = (N·P(i))^−β / max_j w_j, β annealed from β0 = 0.4 to 1;
//! - a new transition enters at the largest priority seen so far, so it is replayed at least once;
//! - sampling is stratified: the total mass is cut into `batch` equal segments, one draw in each.
//!
//! [`SumTree`] holds p^α in a binary tree of sums (and of minima, for max_j w_j), so a draw and an
//! update are O(log N). Frames are stored as u8 `[3, 32, 64]`, latents as f32, in flat arrays.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::render::FRAME_LEN;

/// Binary sum tree (and min tree) over `capacity` leaves.
#[derive(Clone, Debug)]
pub struct SumTree {
    /// Leaves start at `size` (a power of two); node k has children 2k and 2k+1.
    size: usize,
    sum: Vec<f64>,
    min: Vec<f64>,
}

impl SumTree {
    pub fn new(capacity: usize) -> Self {
        let size = capacity.max(1).next_power_of_two();
        Self {
            size,
            sum: vec![0.0; 2 * size],
            min: vec![f64::INFINITY; 2 * size],
        }
    }

    /// Sets leaf `i` to `v` ≥ 0.
    pub fn set(&mut self, i: usize, v: f64) {
        debug_assert!(v >= 0.0 && v.is_finite());
        let mut k = i + self.size;
        self.sum[k] = v;
        self.min[k] = v;
        while k > 1 {
            k /= 2;
            self.sum[k] = self.sum[2 * k] + self.sum[2 * k + 1];
            self.min[k] = self.min[2 * k].min(self.min[2 * k + 1]);
        }
    }

    pub fn get(&self, i: usize) -> f64 {
        self.sum[i + self.size]
    }

    /// Σ of all leaves.
    pub fn total(&self) -> f64 {
        self.sum[1]
    }

    /// The smallest leaf that has been set.
    pub fn min(&self) -> f64 {
        self.min[1]
    }

    /// The leaf i with prefix(i) ≤ mass < prefix(i) + leaf(i), for mass in [0, total).
    pub fn find(&self, mut mass: f64) -> usize {
        let mut k = 1;
        while k < self.size {
            let left = self.sum[2 * k];
            if mass < left {
                k *= 2;
            } else {
                mass -= left;
                k = 2 * k + 1;
            }
        }
        k - self.size
    }
}

/// PER hyperparameters (§V: "prioritized experience replay"; values of Schaul et al. 2016, the
/// proportional variant, as PAPER-NOTES lists them).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PerConfig {
    /// α: how much prioritisation is used (0 = uniform). Schaul et al. 2016, proportional: 0.6.
    pub alpha: f64,
    /// β0: the importance-sampling exponent at the start, annealed linearly to 1. Schaul et al.: 0.4.
    pub beta0: f64,
    /// ε in p = |δ| + ε, so no transition has zero probability.
    pub eps: f64,
}

impl Default for PerConfig {
    fn default() -> Self {
        Self {
            alpha: 0.6,
            beta0: 0.4,
            eps: 1e-6,
        }
    }
}

impl PerConfig {
    /// β after `progress` ∈ [0, 1] of the run: linear from β0 to 1.
    pub fn beta(&self, progress: f64) -> f64 {
        self.beta0 + (1.0 - self.beta0) * progress.clamp(0.0, 1.0)
    }
}

/// The index logic of a prioritized ring buffer: which slot to write, which slots to sample.
#[derive(Clone, Debug)]
pub struct Prioritizer {
    cfg: PerConfig,
    tree: SumTree,
    capacity: usize,
    len: usize,
    next: usize,
    /// The largest p^α so far (new transitions enter with it).
    max_p: f64,
}

/// A sampled minibatch: slot indices and their normalised importance weights.
#[derive(Clone, Debug, Default)]
pub struct Sample {
    pub index: Vec<usize>,
    pub weight: Vec<f32>,
}

impl Prioritizer {
    pub fn new(capacity: usize, cfg: PerConfig) -> Self {
        assert!(capacity > 0);
        Self {
            cfg,
            tree: SumTree::new(capacity),
            capacity,
            len: 0,
            next: 0,
            max_p: 1.0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The slot for a new transition (the oldest is overwritten when full), at the max priority.
    pub fn push(&mut self) -> usize {
        let i = self.next;
        self.tree.set(i, self.max_p);
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        i
    }

    /// Draws `batch` slots ∝ p^α (stratified) with weights (N·P)^−β / max w.
    pub fn sample(&self, batch: usize, beta: f64, rng: &mut impl Rng, out: &mut Sample) {
        out.index.clear();
        out.weight.clear();
        if self.len == 0 || batch == 0 {
            return;
        }
        let total = self.tree.total();
        let n = self.len as f64;
        let seg = total / batch as f64;
        // max_j w_j belongs to the smallest priority.
        let p_min = self.tree.min() / total;
        let w_max = (n * p_min).powf(-beta);
        for b in 0..batch {
            let mass = (b as f64 + rng.random::<f64>()) * seg;
            let i = self
                .tree
                .find(mass.min(total * (1.0 - 1e-12)))
                .min(self.len - 1);
            let p = self.tree.get(i) / total;
            out.index.push(i);
            out.weight.push(((n * p).powf(-beta) / w_max) as f32);
        }
    }

    /// Sets the priority of slot `i` from its TD error: p = (|δ| + ε)^α.
    pub fn update(&mut self, i: usize, td_error: f32) {
        let p = ((td_error.abs() as f64) + self.cfg.eps).powf(self.cfg.alpha);
        if p.is_finite() {
            self.max_p = self.max_p.max(p);
            self.tree.set(i, p);
        }
    }

    pub fn config(&self) -> &PerConfig {
        &self.cfg
    }
}

/// B_pixel: (s, a, r, s′, terminal), frames as u8.
pub struct PixelReplay {
    pub per: Prioritizer,
    s: Vec<u8>,
    s_next: Vec<u8>,
    a: Vec<[f32; 2]>,
    r: Vec<f32>,
    terminal: Vec<bool>,
}

impl PixelReplay {
    pub fn new(capacity: usize, cfg: PerConfig) -> Self {
        Self {
            per: Prioritizer::new(capacity, cfg),
            s: Vec::new(),
            s_next: Vec::new(),
            a: Vec::new(),
            r: Vec::new(),
            terminal: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.per.len()
    }

    pub fn is_empty(&self) -> bool {
        self.per.is_empty()
    }

    /// Stores one transition; `s` and `s_next` are `[3, 32, 64]` u8 frames.
    pub fn push(&mut self, s: &[u8], a: [f32; 2], r: f32, s_next: &[u8], terminal: bool) {
        assert_eq!(s.len(), FRAME_LEN);
        assert_eq!(s_next.len(), FRAME_LEN);
        let i = self.per.push();
        if i == self.a.len() {
            self.s.extend_from_slice(s);
            self.s_next.extend_from_slice(s_next);
            self.a.push(a);
            self.r.push(r);
            self.terminal.push(terminal);
        } else {
            self.s[i * FRAME_LEN..(i + 1) * FRAME_LEN].copy_from_slice(s);
            self.s_next[i * FRAME_LEN..(i + 1) * FRAME_LEN].copy_from_slice(s_next);
            self.a[i] = a;
            self.r[i] = r;
            self.terminal[i] = terminal;
        }
    }

    pub fn frame(&self, i: usize) -> &[u8] {
        &self.s[i * FRAME_LEN..(i + 1) * FRAME_LEN]
    }

    pub fn next_frame(&self, i: usize) -> &[u8] {
        &self.s_next[i * FRAME_LEN..(i + 1) * FRAME_LEN]
    }

    pub fn action(&self, i: usize) -> [f32; 2] {
        self.a[i]
    }

    pub fn reward(&self, i: usize) -> f32 {
        self.r[i]
    }

    pub fn terminal(&self, i: usize) -> bool {
        self.terminal[i]
    }

    /// Bytes this buffer holds when full.
    pub fn bytes_when_full(capacity: usize) -> usize {
        capacity * (2 * FRAME_LEN + 8 + 4 + 1) + 2 * SumTree::new(capacity).size * 16
    }
}

/// One latent transition (φ, a, r, φ′, terminal), real or imagined.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LatentTransition {
    pub phi: [f32; 16],
    pub a: [f32; 2],
    pub r: f32,
    pub phi_next: [f32; 16],
    pub terminal: bool,
    /// Made by imagination (Algorithm 1), not by the environment.
    pub imagined: bool,
}

/// B_latent: latent transitions, real and imagined.
pub struct LatentReplay {
    pub per: Prioritizer,
    items: Vec<LatentTransition>,
}

impl LatentReplay {
    pub fn new(capacity: usize, cfg: PerConfig) -> Self {
        Self {
            per: Prioritizer::new(capacity, cfg),
            items: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.per.len()
    }

    pub fn is_empty(&self) -> bool {
        self.per.is_empty()
    }

    pub fn push(&mut self, t: LatentTransition) {
        let i = self.per.push();
        if i == self.items.len() {
            self.items.push(t);
        } else {
            self.items[i] = t;
        }
    }

    pub fn get(&self, i: usize) -> &LatentTransition {
        &self.items[i]
    }

    /// Bytes this buffer holds when full.
    pub fn bytes_when_full(capacity: usize) -> usize {
        capacity * std::mem::size_of::<LatentTransition>() + 2 * SumTree::new(capacity).size * 16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    #[test]
    fn sum_tree_sums_and_finds() {
        let mut t = SumTree::new(5);
        for (i, v) in [1.0, 2.0, 3.0, 4.0, 0.5].into_iter().enumerate() {
            t.set(i, v);
        }
        assert_eq!(t.total(), 10.5);
        assert_eq!(t.min(), 0.5);
        assert_eq!(t.find(0.0), 0);
        assert_eq!(t.find(0.999), 0);
        assert_eq!(t.find(1.0), 1);
        assert_eq!(t.find(5.99), 2);
        assert_eq!(t.find(6.0), 3);
        assert_eq!(t.find(10.2), 4);
        t.set(3, 0.0);
        assert_eq!(t.total(), 6.5);
        assert_eq!(t.find(6.1), 4);
    }

    /// Draws follow P(i) = p_i^α / Σ p^α: a chi-square test over 10^5 draws.
    #[test]
    fn sampling_is_proportional_to_priority_chi_square() {
        let cfg = PerConfig::default();
        let mut per = Prioritizer::new(8, cfg.clone());
        let td = [0.1f32, 0.5, 1.0, 2.0, 3.0, 0.0, 5.0, 0.7];
        for &d in &td {
            let i = per.push();
            per.update(i, d);
        }
        let p: Vec<f64> = td
            .iter()
            .map(|&d| (d as f64 + cfg.eps).powf(cfg.alpha))
            .collect();
        let total: f64 = p.iter().sum();
        let mut rng = Pcg64::seed_from_u64(7);
        let mut counts = [0usize; 8];
        let mut s = Sample::default();
        let draws = 100_000;
        for _ in 0..draws / 100 {
            per.sample(100, 0.4, &mut rng, &mut s);
            for &i in &s.index {
                counts[i] += 1;
            }
        }
        let chi2: f64 = (0..8)
            .map(|i| {
                let e = draws as f64 * p[i] / total;
                (counts[i] as f64 - e).powi(2) / e
            })
            .sum();
        // 7 degrees of freedom: P(chi2 > 24.3) = 0.001.
        assert!(chi2 < 24.3, "chi2 = {chi2}, counts {counts:?}");
        // The ε keeps a zero-error transition alive, but rare.
        assert!(counts[5] < 100, "{counts:?}");
    }

    #[test]
    fn weights_are_normalised_by_their_max_and_new_items_get_max_priority() {
        let mut per = Prioritizer::new(4, PerConfig::default());
        for d in [1.0f32, 4.0] {
            let i = per.push();
            per.update(i, d);
        }
        // A new item enters at the largest priority so far: (4 + ε)^0.6.
        let j = per.push();
        assert!((per.tree.get(j) - per.tree.get(1)).abs() < 1e-12);
        let mut rng = Pcg64::seed_from_u64(1);
        let mut s = Sample::default();
        per.sample(64, 1.0, &mut rng, &mut s);
        let wmax = s.weight.iter().cloned().fold(0.0f32, f32::max);
        assert!(
            (wmax - 1.0).abs() < 1e-6,
            "the smallest priority has weight 1"
        );
        for (&i, &w) in s.index.iter().zip(&s.weight) {
            // With β = 1, w_i = p_min / p_i.
            let want = per.tree.min() / per.tree.get(i);
            assert!((w as f64 - want).abs() < 1e-5);
        }
    }

    #[test]
    fn the_ring_overwrites_the_oldest() {
        let mut b = LatentReplay::new(3, PerConfig::default());
        for k in 0..5 {
            b.push(LatentTransition {
                r: k as f32,
                ..Default::default()
            });
        }
        assert_eq!(b.len(), 3);
        let rs: Vec<f32> = (0..3).map(|i| b.get(i).r).collect();
        assert_eq!(rs, vec![3.0, 4.0, 2.0]);
    }

    #[test]
    fn beta_anneals_from_beta0_to_one() {
        let c = PerConfig::default();
        assert_eq!(c.beta(0.0), 0.4);
        assert!((c.beta(0.5) - 0.7).abs() < 1e-12);
        assert_eq!(c.beta(2.0), 1.0);
    }
}
