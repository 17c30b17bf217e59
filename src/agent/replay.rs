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
//!
//! Checkpoints (`crate::checkpoint`, kinds `pixel-replay` and `latent-replay`): storage, ring
//! position, fill, max priority and the sum tree's leaves are saved (frames as raw bytes); the
//! tree's inner sums and minima are rebuilt from the leaves, bit-identically (each inner node is
//! always the f64 sum / min of its two children, whatever order the leaves were set in).

use rand::Rng;
use serde::{Deserialize, Serialize, Serializer};

use crate::render::FRAME_LEN;

/// Binary sum tree (and min tree) over `capacity` leaves.
///
/// Serialised as its leaf count and leaves ([`SumTreeData`]); the inner nodes are rebuilt.
#[derive(Clone, Debug, Deserialize)]
#[serde(try_from = "SumTreeData")]
pub struct SumTree {
    /// Leaves start at `size` (a power of two); node k has children 2k and 2k+1.
    size: usize,
    sum: Vec<f64>,
    min: Vec<f64>,
}

impl SumTree {
    /// Bytes its arrays hold now (their capacity).
    pub fn heap_bytes(&self) -> usize {
        (self.sum.capacity() + self.min.capacity()) * std::mem::size_of::<f64>()
    }
}

/// What a serialised [`SumTree`] holds: the leaf count and the sum and min leaves.
#[derive(Serialize, Deserialize)]
pub struct SumTreeData {
    size: usize,
    sum_leaves: Vec<f64>,
    min_leaves: Vec<f64>,
}

impl Serialize for SumTree {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        #[derive(Serialize)]
        struct Leaves<'a> {
            size: usize,
            sum_leaves: &'a [f64],
            min_leaves: &'a [f64],
        }
        Leaves {
            size: self.size,
            sum_leaves: &self.sum[self.size..],
            min_leaves: &self.min[self.size..],
        }
        .serialize(s)
    }
}

impl TryFrom<SumTreeData> for SumTree {
    type Error = String;

    /// Checks the leaves and rebuilds the inner sums and minima bottom-up.
    fn try_from(d: SumTreeData) -> Result<Self, String> {
        let size = d.size;
        if !size.is_power_of_two() || d.sum_leaves.len() != size || d.min_leaves.len() != size {
            return Err(format!(
                "sum tree: {} and {} leaves for a tree of {size}",
                d.sum_leaves.len(),
                d.min_leaves.len()
            ));
        }
        let ok = d.sum_leaves.iter().zip(&d.min_leaves).all(|(&s, &m)| {
            s.is_finite() && s >= 0.0 && (m == s || (m == f64::INFINITY && s == 0.0))
        });
        if !ok {
            return Err("sum tree: a leaf is negative, not finite or its min disagrees".into());
        }
        let mut t = Self::new(size);
        t.sum[size..].copy_from_slice(&d.sum_leaves);
        t.min[size..].copy_from_slice(&d.min_leaves);
        for k in (1..size).rev() {
            t.sum[k] = t.sum[2 * k] + t.sum[2 * k + 1];
            t.min[k] = t.min[2 * k].min(t.min[2 * k + 1]);
        }
        Ok(t)
    }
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
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(try_from = "PrioritizerData")]
pub struct Prioritizer {
    cfg: PerConfig,
    tree: SumTree,
    capacity: usize,
    len: usize,
    next: usize,
    /// The largest p^α so far (new transitions enter with it).
    max_p: f64,
}

/// What a serialised [`Prioritizer`] holds: its fields, in the same order.
#[derive(Deserialize)]
pub struct PrioritizerData {
    cfg: PerConfig,
    tree: SumTree,
    capacity: usize,
    len: usize,
    next: usize,
    max_p: f64,
}

impl TryFrom<PrioritizerData> for Prioritizer {
    type Error = String;

    fn try_from(d: PrioritizerData) -> Result<Self, String> {
        let ring_ok = d.capacity > 0
            && d.len <= d.capacity
            && d.next < d.capacity
            && (d.len == d.capacity || d.next == d.len);
        if !ring_ok || d.tree.size != d.capacity.next_power_of_two() {
            return Err(format!(
                "replay: capacity {}, fill {}, next slot {} and a tree of {} disagree",
                d.capacity, d.len, d.next, d.tree.size
            ));
        }
        if !(d.max_p.is_finite() && d.max_p > 0.0) {
            return Err(format!("replay: max priority {} is not positive", d.max_p));
        }
        Ok(Self {
            cfg: d.cfg,
            tree: d.tree,
            capacity: d.capacity,
            len: d.len,
            next: d.next,
            max_p: d.max_p,
        })
    }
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

/// The bytes a slot of capacity costs in a [`Prioritizer`]'s sum tree at most: sum and min,
/// f64, inner nodes included, with the leaves rounded up to a power of two (2 × 2 × 2 × 8).
pub const PER_SLOT_BYTES: u64 = 64;

/// The bytes one transition of [`PixelReplay`] holds: s and s′ (u8 frames), a, r, the terminal
/// flag and its sum-tree slot.
pub const PIXEL_TRANSITION_BYTES: u64 = 2 * FRAME_LEN as u64 + 8 + 4 + 1 + PER_SLOT_BYTES;

/// B_pixel: (s, a, r, s′, terminal), frames as u8.
///
/// Checkpointable ([`crate::checkpoint::Checkpoint`], kind `pixel-replay`), frames as raw bytes.
#[derive(Clone, Serialize, Deserialize)]
#[serde(try_from = "PixelReplayData")]
pub struct PixelReplay {
    pub per: Prioritizer,
    #[serde(with = "serde_bytes")]
    s: Vec<u8>,
    #[serde(with = "serde_bytes")]
    s_next: Vec<u8>,
    a: Vec<[f32; 2]>,
    r: Vec<f32>,
    terminal: Vec<bool>,
}

/// What a serialised [`PixelReplay`] holds: its fields, in the same order.
#[derive(Deserialize)]
pub struct PixelReplayData {
    per: Prioritizer,
    #[serde(with = "serde_bytes")]
    s: Vec<u8>,
    #[serde(with = "serde_bytes")]
    s_next: Vec<u8>,
    a: Vec<[f32; 2]>,
    r: Vec<f32>,
    terminal: Vec<bool>,
}

impl TryFrom<PixelReplayData> for PixelReplay {
    type Error = String;

    fn try_from(d: PixelReplayData) -> Result<Self, String> {
        let n = d.per.len();
        if d.s.len() != n * FRAME_LEN
            || d.s_next.len() != n * FRAME_LEN
            || d.a.len() != n
            || d.r.len() != n
            || d.terminal.len() != n
        {
            return Err(format!(
                "pixel replay: the arrays do not hold {n} transitions"
            ));
        }
        Ok(Self {
            per: d.per,
            s: d.s,
            s_next: d.s_next,
            a: d.a,
            r: d.r,
            terminal: d.terminal,
        })
    }
}

impl crate::checkpoint::Checkpoint for PixelReplay {
    const KIND: &'static str = "pixel-replay";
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
    /// The arrays grow geometrically up to exactly the capacity, never past it.
    pub fn push(&mut self, s: &[u8], a: [f32; 2], r: f32, s_next: &[u8], terminal: bool) {
        assert_eq!(s.len(), FRAME_LEN);
        assert_eq!(s_next.len(), FRAME_LEN);
        let i = self.per.push();
        if i == self.a.len() {
            let cap = self.per.capacity();
            grow_within(&mut self.s, FRAME_LEN, cap * FRAME_LEN);
            grow_within(&mut self.s_next, FRAME_LEN, cap * FRAME_LEN);
            grow_within(&mut self.a, 1, cap);
            grow_within(&mut self.r, 1, cap);
            grow_within(&mut self.terminal, 1, cap);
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

    /// Bytes its arrays hold now, from their allocations.
    pub fn heap_bytes(&self) -> usize {
        self.s.capacity()
            + self.s_next.capacity()
            + self.a.capacity() * 8
            + self.r.capacity() * 4
            + self.terminal.capacity()
            + self.per.tree.heap_bytes()
    }
}

/// Makes room for `add` more elements in `v`, doubling as a Vec would but never allocating
/// beyond `full` elements (a full buffer holds exactly its capacity).
fn grow_within<T>(v: &mut Vec<T>, add: usize, full: usize) {
    if v.len() + add > v.capacity() {
        let want = (2 * v.capacity()).max(v.len() + add).max(1024).min(full);
        v.reserve_exact(want.max(v.len() + add) - v.len());
    }
}

/// One latent transition (φ, a, r, φ′, terminal), real or imagined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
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
///
/// Checkpointable ([`crate::checkpoint::Checkpoint`], kind `latent-replay`).
#[derive(Clone, Serialize, Deserialize)]
#[serde(try_from = "LatentReplayData")]
pub struct LatentReplay {
    pub per: Prioritizer,
    items: Vec<LatentTransition>,
}

/// What a serialised [`LatentReplay`] holds: its fields, in the same order.
#[derive(Deserialize)]
pub struct LatentReplayData {
    per: Prioritizer,
    items: Vec<LatentTransition>,
}

impl TryFrom<LatentReplayData> for LatentReplay {
    type Error = String;

    fn try_from(d: LatentReplayData) -> Result<Self, String> {
        if d.items.len() != d.per.len() {
            return Err(format!(
                "latent replay: {} transitions for a fill of {}",
                d.items.len(),
                d.per.len()
            ));
        }
        Ok(Self {
            per: d.per,
            items: d.items,
        })
    }
}

impl crate::checkpoint::Checkpoint for LatentReplay {
    const KIND: &'static str = "latent-replay";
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
        if self.items.len() < self.per.capacity() {
            grow_within(&mut self.items, 1, self.per.capacity());
        }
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
    /// Bytes its arrays hold now, from their allocations.
    pub fn heap_bytes(&self) -> usize {
        self.items.capacity() * std::mem::size_of::<LatentTransition>() + self.per.tree.heap_bytes()
    }

    pub fn bytes_when_full(capacity: usize) -> usize {
        capacity * std::mem::size_of::<LatentTransition>() + 2 * SumTree::new(capacity).size * 16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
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

    fn bits(w: &[f32]) -> Vec<u32> {
        w.iter().map(|x| x.to_bits()).collect()
    }

    /// Sampling with equal RNGs from the original and from the loaded copy, then the same
    /// pushes and priority updates on both: the same indices and weights, bit for bit.
    fn assert_same_sampling(a: &mut Prioritizer, b: &mut Prioritizer, seed: u64) {
        let (mut ra, mut rb) = (Pcg64::seed_from_u64(seed), Pcg64::seed_from_u64(seed));
        let (mut sa, mut sb) = (Sample::default(), Sample::default());
        for round in 0..20 {
            a.sample(64, 0.5, &mut ra, &mut sa);
            b.sample(64, 0.5, &mut rb, &mut sb);
            assert_eq!(sa.index, sb.index, "round {round}");
            assert_eq!(bits(&sa.weight), bits(&sb.weight), "round {round}");
            for (k, &i) in sa.index.iter().enumerate().take(16) {
                let td = (k as f32 - 7.0) * 0.37 * round as f32;
                a.update(i, td);
                b.update(i, td);
            }
            assert_eq!(a.push(), b.push());
        }
        assert_eq!(a.tree.sum, b.tree.sum);
        assert_eq!(a.tree.min, b.tree.min);
        assert_eq!((a.len, a.next, a.max_p), (b.len, b.next, b.max_p));
    }

    fn frame(rng: &mut Pcg64) -> Vec<u8> {
        (0..FRAME_LEN).map(|_| rng.random::<u8>()).collect()
    }

    #[test]
    fn a_loaded_pixel_replay_samples_identically_and_is_compact() {
        use crate::checkpoint::Checkpoint;
        let mut rng = Pcg64::seed_from_u64(3);
        let mut b = PixelReplay::new(50, PerConfig::default());
        let mut s = Sample::default();
        for k in 0..73 {
            let (f, g) = (frame(&mut rng), frame(&mut rng));
            b.push(&f, [k as f32, -1.0], 0.5 * k as f32, &g, k % 5 == 0);
            if k % 3 == 0 {
                b.per.sample(8, 0.4, &mut rng, &mut s);
                for &i in &s.index {
                    b.per.update(i, rng.random_range(0.0..3.0));
                }
            }
        }
        let bytes = b.to_bytes().unwrap();
        // Frames as raw bytes: 2 frames per transition, plus < 64 bytes of everything else each,
        // plus the tree's 2 × 64 leaves.
        assert!(
            bytes.len() < 50 * (2 * FRAME_LEN + 64) + 2 * 64 * 8 + 1024,
            "{}",
            bytes.len()
        );
        assert!(bytes.len() > 50 * 2 * FRAME_LEN);
        let dir = std::env::temp_dir().join(format!("lagrasp-px-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        b.save(dir.join("pixel.ckpt")).unwrap();
        let mut c = PixelReplay::load(dir.join("pixel.ckpt")).unwrap();
        assert!(
            c.to_bytes().unwrap() == bytes,
            "the loaded buffer re-encodes identically"
        );
        assert_eq!(
            c.per.tree.sum, b.per.tree.sum,
            "inner sums rebuilt to the bit"
        );
        assert_eq!(c.per.tree.min, b.per.tree.min);
        for i in 0..b.len() {
            assert_eq!(
                (b.frame(i), b.next_frame(i), b.terminal(i)),
                (c.frame(i), c.next_frame(i), c.terminal(i))
            );
            assert_eq!(bits(&b.action(i)), bits(&c.action(i)));
            assert_eq!(b.reward(i).to_bits(), c.reward(i).to_bits());
        }
        assert_same_sampling(&mut b.per, &mut c.per, 11);
        let f = frame(&mut rng);
        b.push(&f, [0.0; 2], 1.0, &f, true);
        c.push(&f, [0.0; 2], 1.0, &f, true);
        assert!(b.to_bytes().unwrap() == c.to_bytes().unwrap());
    }

    #[test]
    fn a_loaded_latent_replay_samples_identically() {
        use crate::checkpoint::Checkpoint;
        let mut rng = Pcg64::seed_from_u64(5);
        // Not yet full (the ring has not wrapped), then full and wrapped.
        for pushes in [37usize, 300] {
            let mut b = LatentReplay::new(100, PerConfig::default());
            let mut s = Sample::default();
            for k in 0..pushes {
                b.push(LatentTransition {
                    phi: std::array::from_fn(|_| rng.random()),
                    a: [rng.random(), -0.5],
                    r: k as f32,
                    phi_next: std::array::from_fn(|_| rng.random()),
                    terminal: k % 7 == 0,
                    imagined: k % 2 == 0,
                });
                b.per.sample(4, 0.4, &mut rng, &mut s);
                for &i in &s.index {
                    b.per.update(i, rng.random_range(0.0..2.0));
                }
            }
            let mut c = LatentReplay::from_bytes(&b.to_bytes().unwrap()).unwrap();
            assert_eq!(c.len(), b.len());
            for i in 0..b.len() {
                assert_eq!(b.get(i), c.get(i));
            }
            assert_same_sampling(&mut b.per, &mut c.per, 13);
        }
    }

    #[test]
    fn an_inconsistent_replay_file_is_rejected() {
        use crate::checkpoint::{to_bytes, Checkpoint};
        let mut b = LatentReplay::new(8, PerConfig::default());
        for _ in 0..3 {
            b.push(LatentTransition::default());
        }
        // Three transitions stored, a prioritizer that says four.
        let mut per = b.per.clone();
        per.push();
        let bytes = to_bytes("latent-replay", &(&per, &b.items)).unwrap();
        let e = format!("{:#}", LatentReplay::from_bytes(&bytes).err().unwrap());
        assert!(e.contains("3 transitions for a fill of 4"), "{e}");
        // A negative leaf.
        let mut bad = b.per.clone();
        bad.tree.sum[bad.tree.size] = -1.0;
        let bytes = to_bytes("latent-replay", &(&bad, &b.items)).unwrap();
        let e = format!("{:#}", LatentReplay::from_bytes(&bytes).err().unwrap());
        assert!(e.contains("sum tree"), "{e}");
    }

    /// The time and size of a full B_pixel (60K) checkpoint:
    /// `cargo test --release --lib full_pixel_replay_checkpoint -- --ignored --nocapture`.
    #[test]
    #[ignore = "writes ~740 MB; run by hand for the figure"]
    fn full_pixel_replay_checkpoint() {
        use crate::checkpoint::Checkpoint;
        let cap = 60_000;
        let mut b = PixelReplay::new(cap, PerConfig::default());
        let mut f = vec![0u8; FRAME_LEN];
        for k in 0..cap {
            f[k % FRAME_LEN] = k as u8;
            b.push(&f, [0.0; 2], 0.0, &f, false);
        }
        let path = std::env::temp_dir().join(format!("lagrasp-full-{}.ckpt", std::process::id()));
        let t = std::time::Instant::now();
        b.save(&path).unwrap();
        let save_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let c = PixelReplay::load(&path).unwrap();
        let load_s = t.elapsed().as_secs_f64();
        let bytes = std::fs::metadata(&path).unwrap().len();
        std::fs::remove_file(&path).unwrap();
        eprintln!("B_pixel 60K: {bytes} bytes, save {save_s:.2} s, load {load_s:.2} s");
        assert_eq!(c.len(), cap);
        assert!(bytes < (cap * (2 * FRAME_LEN + 16)) as u64 + (1 << 23));
    }

    /// §V's capacities, filled: B_pixel 60K + B_latent 200K must stay under 2 GiB (issue 5).
    #[test]
    fn both_buffers_full_take_under_2_gib() {
        let mut p = PixelReplay::new(60_000, PerConfig::default());
        let f = vec![7u8; FRAME_LEN];
        for _ in 0..60_000 + 10 {
            p.push(&f, [0.0; 2], 0.0, &f, false);
        }
        let mut l = LatentReplay::new(200_000, PerConfig::default());
        for _ in 0..200_000 + 10 {
            l.push(LatentTransition::default());
        }
        assert_eq!((p.len(), l.len()), (60_000, 200_000));
        let (pb, lb) = (p.heap_bytes(), l.heap_bytes());
        eprintln!(
            "full: B_pixel {pb} bytes, B_latent {lb} bytes, together {} MiB",
            (pb + lb) >> 20
        );
        assert!(pb + lb < 2 << 30, "{pb} + {lb} bytes");
        assert_eq!(pb, PixelReplay::bytes_when_full(60_000));
        assert_eq!(lb, LatentReplay::bytes_when_full(200_000));
    }

    #[test]
    fn beta_anneals_from_beta0_to_one() {
        let c = PerConfig::default();
        assert_eq!(c.beta(0.0), 0.4);
        assert!((c.beta(0.5) - 0.7).abs() < 1e-12);
        assert_eq!(c.beta(2.0), 1.0);
    }
}
