//! The Instantaneous Topological Map (Jockusch & Ritter 1999) over the latent space, with exactly
//! the paper's three adaptation steps (§IV-A):
//!
//! 1. Matching: the nearest node n and the second nearest n' to the stimulus φ.
//! 2. Edge adaptation: connect n and n'; for every neighbour m of n, if n' lies inside the Thales
//!    sphere through m and n, i.e. (w_n − w_n')·(w_m − w_n') < 0, remove the edge n–m, and remove
//!    m if it has no edges left.
//! 3. Node adaptation: if φ lies outside the Thales sphere through n and n', i.e.
//!    (w_n − φ)·(w_n' − φ) > 0, and ||φ − w_n||² > e_max, add a node v at w_v = φ with an edge to n.
//!
//! The original ITM's other rules (moving the winner towards φ, deleting near-duplicates) are
//! not part of the paper and not here.
//!
//! Seeding ("starts with two connected nodes"): the first stimulus becomes node 0; the first
//! later stimulus farther than e_max from it becomes node 1, connected to node 0 (until then every
//! stimulus matches node 0). From then on the three steps run; they never remove n or n', so the
//! map keeps at least two nodes.
//!
//! Node ids are slots: stable while the node lives, reused (last freed, first reused) after it is
//! removed. [`Itm::update`] reports removed ids so the caller drops what it keeps per node.
//!
//! Weights live in one contiguous `[slots, 16]` array, mirrored for the nearest-node search in
//! blocks of 8 slots stored dimension-major (`[slots/8][16][8]`), so the search computes 8
//! distances per vector lane set with no horizontal sums. A free slot holds +∞ in both, so the
//! search runs over every slot without a branch on liveness. Every squared distance is summed
//! over the 16 dimensions in order, so [`dist2`] and the search agree to the bit.
//!
//! Checkpoints (`crate::checkpoint`): the map serialises its threshold, weights, liveness, edges
//! and free list (in reuse order); the search mirror and the live count are rebuilt, and the
//! invariants checked, when it is deserialised.

use anyhow::{ensure, Context, Result};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Latent, LATENT_DIM};

/// The error of a finite φ whose squared distance to every node overflows f32.
const TOO_FAR: &str = "the latent φ is so large that its squared distance to every ITM node \
     overflows: the encoder diverged";

/// An ITM node: its slot.
pub type NodeId = u32;

/// What one [`Itm::update`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ItmStep {
    /// The best-matching node n, or the node v created at φ.
    pub node: NodeId,
    /// n, the best-matching node (equal to `node` unless a node was created; then v's neighbour).
    pub winner: NodeId,
    /// Whether `node` was created by this update.
    pub created: bool,
    /// Nodes removed by the edge adaptation (orphans), in removal order.
    pub removed: Vec<NodeId>,
}

/// The map: node weights w_i, edges N(i), and the free slots.
///
/// Serialised as [`ItmData`] (the search mirror and the live count are derived and rebuilt).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(try_from = "ItmData")]
pub struct Itm {
    /// e_max as a bound on the squared distance.
    e_max_sq: f32,
    /// w of every slot, `[slots, 16]`; +∞ in free slots.
    weights: Vec<f32>,
    /// The same weights as `[slots/8][16][8]` (dimension-major blocks of 8 slots), +∞ padded.
    #[serde(skip_serializing)]
    blocks: Vec<f32>,
    alive: Vec<bool>,
    /// N(i) of every slot (empty in free slots).
    edges: Vec<Vec<NodeId>>,
    /// Free slots; the last one is reused first.
    free: Vec<NodeId>,
    #[serde(skip_serializing)]
    live: usize,
}

/// What a serialised [`Itm`] holds: its fields less the derived ones, in the same order.
#[derive(Deserialize)]
pub struct ItmData {
    e_max_sq: f32,
    weights: Vec<f32>,
    alive: Vec<bool>,
    edges: Vec<Vec<NodeId>>,
    free: Vec<NodeId>,
}

impl TryFrom<ItmData> for Itm {
    type Error = String;

    /// Checks the map's invariants and rebuilds the search mirror and the live count.
    fn try_from(d: ItmData) -> Result<Self, String> {
        let slots = d.alive.len();
        if d.weights.len() != slots * LATENT_DIM || d.edges.len() != slots {
            return Err(format!(
                "ITM: {slots} slots but {} weights and {} edge lists",
                d.weights.len(),
                d.edges.len()
            ));
        }
        if !(d.e_max_sq > 0.0 && d.e_max_sq.is_finite()) {
            return Err(format!("ITM: e_max² = {} is not positive", d.e_max_sq));
        }
        let mut in_free = vec![false; slots];
        for &f in &d.free {
            let i = f as usize;
            if i >= slots || d.alive[i] || in_free[i] {
                return Err(format!(
                    "ITM: free slot {f} is live, repeated or out of range"
                ));
            }
            in_free[i] = true;
        }
        for (i, w) in d.weights.chunks_exact(LATENT_DIM).enumerate() {
            let ok = if d.alive[i] {
                w.iter().all(|x| x.is_finite())
            } else {
                in_free[i] && w.iter().all(|&x| x == f32::INFINITY) && d.edges[i].is_empty()
            };
            if !ok {
                return Err(format!(
                    "ITM: slot {i} has inconsistent weights, edges or liveness"
                ));
            }
            for &j in &d.edges[i] {
                let sym = d
                    .edges
                    .get(j as usize)
                    .is_some_and(|e| e.contains(&(i as NodeId)));
                if j as usize == i || !d.alive[i] || !sym {
                    return Err(format!(
                        "ITM: edge {i}-{j} is not a symmetric edge of live nodes"
                    ));
                }
            }
        }
        let mut m = Self {
            e_max_sq: d.e_max_sq,
            weights: d.weights,
            blocks: vec![f32::INFINITY; slots.div_ceil(LANES) * BLOCK],
            live: d.alive.iter().filter(|&&a| a).count(),
            alive: d.alive,
            edges: d.edges,
            free: d.free,
        };
        for i in 0..slots {
            let w: Latent = *m.w(i as NodeId);
            m.set_weight(i as NodeId, &w);
        }
        Ok(m)
    }
}

impl Itm {
    /// An empty map; `e_max_sq` bounds the squared distance (see `WorldModelConfig::e_max_sq`).
    pub fn new(e_max_sq: f32) -> Self {
        Self {
            e_max_sq,
            weights: Vec::new(),
            blocks: Vec::new(),
            alive: Vec::new(),
            edges: Vec::new(),
            free: Vec::new(),
            live: 0,
        }
    }

    /// A map holding `nodes` (slots 0..) and no edges, for benches and tests. The adaptation
    /// steps apply from the next [`Itm::update`] on.
    pub fn with_nodes(e_max_sq: f32, nodes: &[Latent]) -> Self {
        let mut m = Self::new(e_max_sq);
        for w in nodes {
            m.add_node(w);
        }
        m
    }

    /// e_max as a bound on the squared distance.
    pub fn e_max_sq(&self) -> f32 {
        self.e_max_sq
    }

    /// Sets the threshold of later updates (`WorldModelConfig::threshold_sq`). Must be positive
    /// and finite.
    pub fn set_e_max_sq(&mut self, e_max_sq: f32) {
        debug_assert!(e_max_sq > 0.0 && e_max_sq.is_finite());
        self.e_max_sq = e_max_sq;
    }

    /// Live nodes.
    pub fn len(&self) -> usize {
        self.live
    }

    pub fn is_empty(&self) -> bool {
        self.live == 0
    }

    /// Slots, live and free: every id is below this.
    pub fn slots(&self) -> usize {
        self.alive.len()
    }

    pub fn is_alive(&self, id: NodeId) -> bool {
        self.alive.get(id as usize).copied().unwrap_or(false)
    }

    /// w of a live node.
    pub fn weight(&self, id: NodeId) -> Option<&Latent> {
        if !self.is_alive(id) {
            return None;
        }
        let i = id as usize * LATENT_DIM;
        self.weights[i..i + LATENT_DIM].try_into().ok()
    }

    /// The weights of every slot, `[slots, 16]`, +∞ in free slots (what a GPU twin uploads).
    pub fn weights_flat(&self) -> &[f32] {
        &self.weights
    }

    /// N(id): the neighbours of a node (empty for a free slot).
    pub fn neighbours(&self, id: NodeId) -> &[NodeId] {
        self.edges.get(id as usize).map_or(&[], |e| e.as_slice())
    }

    /// The ids of the live nodes, ascending.
    pub fn node_ids(&self) -> impl Iterator<Item = NodeId> + '_ {
        (0..self.alive.len() as NodeId).filter(|&i| self.alive[i as usize])
    }

    /// The number of edges.
    pub fn edge_count(&self) -> usize {
        self.edges.iter().map(Vec::len).sum::<usize>() / 2
    }

    /// The nearest node to φ and its squared distance, without adapting the map (imagination's
    /// and e_per's lookup). `None` if the map is empty or φ is not finite. Ties go to the lower id.
    pub fn nearest(&self, phi: &Latent) -> Option<(NodeId, f32)> {
        let mut best = [f32::INFINITY; LANES];
        let mut block = [0u32; LANES];
        for (b, blk) in self.blocks.chunks_exact(BLOCK).enumerate() {
            let d = block_dist2(phi, blk);
            for l in 0..LANES {
                let lt = d[l] < best[l];
                best[l] = if lt { d[l] } else { best[l] };
                block[l] = if lt { b as u32 } else { block[l] };
            }
        }
        let mut out: Option<(NodeId, f32)> = None;
        for l in 0..LANES {
            let c = (block[l] * LANES as u32 + l as u32, best[l]);
            if best[l] < f32::INFINITY && out.is_none_or(|o| before(c, o)) {
                out = Some(c);
            }
        }
        out
    }

    /// [`Itm::nearest`] of many latents (rayon over chunks); `None` where it has no answer.
    pub fn nearest_batch(&self, phis: &[Latent]) -> Vec<Option<(NodeId, f32)>> {
        phis.par_iter()
            .with_min_len(16)
            .map(|p| self.nearest(p))
            .collect()
    }

    /// The nearest and second nearest slots (n, n'); ties go to the lower id. `None` without two
    /// live nodes or with a non-finite φ.
    fn nearest2(&self, phi: &Latent) -> Option<(NodeId, NodeId)> {
        // Per lane, the best two (distance, block) in (distance, id) order.
        let (mut d1, mut d2) = ([f32::INFINITY; LANES], [f32::INFINITY; LANES]);
        let (mut b1, mut b2) = ([0u32; LANES], [0u32; LANES]);
        for (b, blk) in self.blocks.chunks_exact(BLOCK).enumerate() {
            let d = block_dist2(phi, blk);
            let b = b as u32;
            for l in 0..LANES {
                let (lt1, lt2) = (d[l] < d1[l], d[l] < d2[l]);
                d2[l] = if lt1 {
                    d1[l]
                } else if lt2 {
                    d[l]
                } else {
                    d2[l]
                };
                b2[l] = if lt1 {
                    b1[l]
                } else if lt2 {
                    b
                } else {
                    b2[l]
                };
                d1[l] = if lt1 { d[l] } else { d1[l] };
                b1[l] = if lt1 { b } else { b1[l] };
            }
        }
        let mut first: Option<(NodeId, f32)> = None;
        let mut second = first;
        for l in 0..LANES {
            for (d, b) in [(d1[l], b1[l]), (d2[l], b2[l])] {
                if d == f32::INFINITY || d.is_nan() {
                    continue;
                }
                let c = (b * LANES as u32 + l as u32, d);
                if first.is_none_or(|f| before(c, f)) {
                    second = first;
                    first = Some(c);
                } else if second.is_none_or(|s| before(c, s)) {
                    second = Some(c);
                }
            }
        }
        Some((first?.0, second?.0))
    }

    /// Adapts the map to the stimulus φ (the three steps; seeding while it has under two nodes)
    /// and returns the best-matching or new node. Errors if φ is not finite.
    pub fn update(&mut self, phi: &Latent) -> Result<ItmStep> {
        ensure!(
            phi.iter().all(|x| x.is_finite()),
            "ITM stimulus is not finite: {phi:?}"
        );
        let step = |node, winner, created| ItmStep {
            node,
            winner,
            created,
            removed: Vec::new(),
        };
        // Seeding.
        if self.live == 0 {
            let v = self.add_node(phi);
            return Ok(step(v, v, true));
        }
        if self.live == 1 {
            let (n, d) = self.nearest(phi).context(TOO_FAR)?;
            if d > self.e_max_sq {
                let v = self.add_node(phi);
                self.connect(v, n);
                return Ok(step(v, n, true));
            }
            return Ok(step(n, n, false));
        }

        // 1. Matching.
        let (n, n2) = self.nearest2(phi).context(TOO_FAR)?;
        let mut out = step(n, n, false);

        // 2. Edge adaptation.
        self.connect(n, n2);
        let (wn, wn2) = (*self.w(n), *self.w(n2));
        let a = sub(&wn, &wn2);
        let mut k = 0;
        while k < self.edges[n as usize].len() {
            let m = self.edges[n as usize][k];
            // m = n' gives exactly 0 (w_n' − w_n' = 0), so n' always stays.
            if dot(&a, &sub(self.w(m), &wn2)) < 0.0 {
                self.disconnect(n, m);
                if self.edges[m as usize].is_empty() {
                    self.remove_node(m);
                    out.removed.push(m);
                }
            } else {
                k += 1;
            }
        }

        // 3. Node adaptation.
        if dot(&sub(&wn, phi), &sub(&wn2, phi)) > 0.0 && dist2(phi, &wn) > self.e_max_sq {
            let v = self.add_node(phi);
            self.connect(v, n);
            out.node = v;
            out.created = true;
        }
        Ok(out)
    }

    fn w(&self, id: NodeId) -> &Latent {
        let i = id as usize * LATENT_DIM;
        self.weights[i..i + LATENT_DIM]
            .try_into()
            .expect("slice of LATENT_DIM")
    }

    fn add_node(&mut self, w: &Latent) -> NodeId {
        self.live += 1;
        let id = if let Some(id) = self.free.pop() {
            self.alive[id as usize] = true;
            id
        } else {
            self.weights.extend_from_slice(w);
            self.alive.push(true);
            self.edges.push(Vec::new());
            if self.blocks.len() < self.alive.len().div_ceil(LANES) * BLOCK {
                self.blocks.extend_from_slice(&[f32::INFINITY; BLOCK]);
            }
            (self.alive.len() - 1) as NodeId
        };
        self.set_weight(id, w);
        id
    }

    fn remove_node(&mut self, id: NodeId) {
        let i = id as usize;
        debug_assert!(self.alive[i] && self.edges[i].is_empty());
        self.set_weight(id, &[f32::INFINITY; LATENT_DIM]);
        self.alive[i] = false;
        self.free.push(id);
        self.live -= 1;
    }

    fn set_weight(&mut self, id: NodeId, w: &Latent) {
        let i = id as usize;
        self.weights[i * LATENT_DIM..(i + 1) * LATENT_DIM].copy_from_slice(w);
        let (b, l) = (i / LANES, i % LANES);
        for (k, &x) in w.iter().enumerate() {
            self.blocks[b * BLOCK + k * LANES + l] = x;
        }
    }

    fn connect(&mut self, a: NodeId, b: NodeId) {
        if a != b && !self.edges[a as usize].contains(&b) {
            self.edges[a as usize].push(b);
            self.edges[b as usize].push(a);
        }
    }

    fn disconnect(&mut self, a: NodeId, b: NodeId) {
        self.edges[a as usize].retain(|&x| x != b);
        self.edges[b as usize].retain(|&x| x != a);
    }
}

/// Slots per search block.
const LANES: usize = 8;
/// Floats per search block: 16 dimensions × 8 slots.
const BLOCK: usize = LATENT_DIM * LANES;

/// ||a − w||², summed over the dimensions in order (as the search does).
#[inline(always)]
pub fn dist2(a: &Latent, w: &[f32]) -> f32 {
    let mut s = 0.0f32;
    for (x, y) in a.iter().zip(w) {
        let d = x - y;
        s += d * d;
    }
    s
}

/// The squared distances from φ to the 8 slots of one dimension-major block.
#[inline(always)]
fn block_dist2(phi: &Latent, blk: &[f32]) -> [f32; LANES] {
    let mut acc = [0.0f32; LANES];
    for (k, &x) in phi.iter().enumerate() {
        let row: &[f32; LANES] = blk[k * LANES..(k + 1) * LANES]
            .try_into()
            .expect("a block row");
        for l in 0..LANES {
            let d = x - row[l];
            acc[l] += d * d;
        }
    }
    acc
}

/// (id, d) ordered by distance, then id.
#[inline(always)]
fn before(a: (NodeId, f32), b: (NodeId, f32)) -> bool {
    a.1 < b.1 || (a.1 == b.1 && a.0 < b.0)
}

#[inline(always)]
fn reduce16(s: &[f32; 16]) -> f32 {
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

#[inline(always)]
fn sub(a: &Latent, b: &Latent) -> Latent {
    std::array::from_fn(|k| a[k] - b[k])
}

#[inline(always)]
fn dot(a: &Latent, b: &Latent) -> f32 {
    reduce16(&std::array::from_fn(|k| a[k] * b[k]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A latent with the first two coordinates given, the rest 0.
    fn p(x: f32, y: f32) -> Latent {
        let mut v = [0.0; LATENT_DIM];
        v[0] = x;
        v[1] = y;
        v
    }

    fn has_edge(m: &Itm, a: NodeId, b: NodeId) -> bool {
        m.neighbours(a).contains(&b) && m.neighbours(b).contains(&a)
    }

    #[test]
    fn seeds_two_connected_nodes_from_distinct_stimuli() {
        let mut m = Itm::new(6.0);
        let s = m.update(&p(0.0, 0.0)).unwrap();
        assert_eq!((s.node, s.created), (0, true));
        // Within e_max of node 0: matched, no second node yet.
        let s = m.update(&p(2.0, 0.0)).unwrap();
        assert_eq!((s.node, s.created, m.len()), (0, false, 1));
        let s = m.update(&p(3.0, 0.0)).unwrap();
        assert_eq!((s.node, s.winner, s.created, m.len()), (1, 0, true, 2));
        assert!(has_edge(&m, 0, 1));
    }

    /// A huge but finite φ (its squared distances overflow to inf) is an error, not a panic,
    /// with one node and with two; the map is unchanged.
    #[test]
    fn a_latent_too_large_to_measure_is_an_error() {
        let huge = p(3e38, -3e38);
        let mut m = Itm::new(6.0);
        m.update(&p(0.0, 0.0)).unwrap();
        let e = m.update(&huge).unwrap_err().to_string();
        assert!(e.contains("encoder diverged"), "{e}");
        m.update(&p(9.0, 0.0)).unwrap();
        assert_eq!(m.len(), 2);
        let e = m.update(&huge).unwrap_err().to_string();
        assert!(e.contains("encoder diverged"), "{e}");
        assert_eq!(m.len(), 2);
    }

    #[test]
    fn edge_created_between_nearest_two() {
        // a, b, c unconnected; φ nearest a, then b.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(1.0, 0.0), p(5.0, 0.0)]);
        let s = m.update(&p(0.2, 0.0)).unwrap();
        assert_eq!((s.node, s.created), (0, false));
        assert!(has_edge(&m, 0, 1));
        assert_eq!(m.edge_count(), 1);
        // Already connected: not duplicated.
        m.update(&p(0.3, 0.0)).unwrap();
        assert_eq!(m.edge_count(), 1);
        assert_eq!(m.neighbours(0), &[1]);
    }

    #[test]
    fn thales_test_removes_edge_keeps_connected_node() {
        // n = (0,0), m = (2,0), n' = (1,0.1): (w_n − w_n')·(w_m − w_n') = −1 + 0.01 < 0.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(2.0, 0.0), p(1.0, 0.1)]);
        m.connect(0, 1);
        m.connect(1, 2);
        let s = m.update(&p(0.3, 0.1)).unwrap();
        assert_eq!((s.node, s.created), (0, false));
        assert!(!has_edge(&m, 0, 1), "edge n–m removed");
        assert!(has_edge(&m, 0, 2), "edge n–n' created");
        assert!(m.is_alive(1), "m keeps its edge to n'");
        assert!(s.removed.is_empty());
    }

    #[test]
    fn thales_test_keeps_edge_outside_sphere() {
        // m = (0,2): (w_n − w_n')·(w_m − w_n') = (−1,−0.1)·(−1,1.9) = 1 − 0.19 > 0: kept.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(0.0, 2.0), p(1.0, 0.1)]);
        m.connect(0, 1);
        m.update(&p(0.3, 0.1)).unwrap();
        assert!(has_edge(&m, 0, 1) && has_edge(&m, 0, 2));
    }

    #[test]
    fn orphan_removed() {
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(2.0, 0.0), p(1.0, 0.1)]);
        m.connect(0, 1);
        let s = m.update(&p(0.3, 0.1)).unwrap();
        assert_eq!(s.removed, vec![1]);
        assert!(!m.is_alive(1));
        assert_eq!(m.len(), 2);
        assert!(m.weight(1).is_none());
        assert_eq!(m.neighbours(1), &[] as &[NodeId]);
        // The removed node no longer matches anything, even a stimulus on top of it.
        assert_eq!(m.nearest(&p(2.0, 0.0)).unwrap().0, 2);
    }

    #[test]
    fn node_created_only_outside_sphere_and_beyond_e_max() {
        // n = (0,0), n' = (1,0). φ = (−3,0): outside (3·4 > 0), ||φ − w_n||² = 9 > 6.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(1.0, 0.0)]);
        let s = m.update(&p(-3.0, 0.0)).unwrap();
        assert_eq!((s.node, s.winner, s.created), (2, 0, true));
        assert_eq!(m.weight(2), Some(&p(-3.0, 0.0)));
        assert!(has_edge(&m, 2, 0) && !has_edge(&m, 2, 1));

        // Outside the sphere but within e_max: ||(−2,0)||² = 4 ≤ 6.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(1.0, 0.0)]);
        let s = m.update(&p(-2.0, 0.0)).unwrap();
        assert_eq!((s.node, s.created, m.len()), (0, false, 2));

        // Beyond e_max but inside the sphere through n = (0,0) and n' = (10,0):
        // φ = (4, 4.5): ||φ − w_n||² = 36.25 > 6, (−4,−4.5)·(6,−4.5) = −3.75 < 0.
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(10.0, 0.0)]);
        let s = m.update(&p(4.0, 4.5)).unwrap();
        assert_eq!((s.node, s.created, m.len()), (0, false, 2));

        // The same point under a plain-distance threshold of 7 (49 squared): no node.
        let mut m = Itm::with_nodes(49.0, &[p(0.0, 0.0), p(1.0, 0.0)]);
        let s = m.update(&p(-6.0, 0.0)).unwrap();
        assert!(!s.created);
        let s = m.update(&p(-7.5, 0.0)).unwrap();
        assert!(s.created);
    }

    #[test]
    fn ids_stable_after_removal_and_slots_reused() {
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(2.0, 0.0), p(1.0, 0.1), p(0.0, 9.0)]);
        m.connect(0, 1);
        m.connect(0, 3);
        let s = m.update(&p(0.3, 0.1)).unwrap();
        assert_eq!(s.removed, vec![1]);
        assert_eq!(m.node_ids().collect::<Vec<_>>(), vec![0, 2, 3]);
        assert_eq!(m.weight(3), Some(&p(0.0, 9.0)));
        assert_eq!(m.weight(2), Some(&p(1.0, 0.1)));
        // The next node takes the freed slot; the others keep theirs.
        let s = m.update(&p(-4.0, 0.0)).unwrap();
        assert_eq!((s.node, s.created), (1, true));
        assert_eq!(m.weight(1), Some(&p(-4.0, 0.0)));
        assert_eq!(m.weight(3), Some(&p(0.0, 9.0)));
        assert_eq!(m.slots(), 4);
    }

    #[test]
    fn nearest_matches_brute_force_and_rejects_nan() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let nodes: Vec<Latent> = (0..300)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..4.0)))
            .collect();
        let m = Itm::with_nodes(6.0, &nodes);
        for _ in 0..200 {
            let q: Latent = std::array::from_fn(|_| rng.random_range(0.0..4.0));
            let mut all: Vec<(f64, usize)> = (0..nodes.len())
                .map(|i| {
                    let d: f64 = (0..LATENT_DIM)
                        .map(|k| (q[k] as f64 - nodes[i][k] as f64).powi(2))
                        .sum();
                    (d, i)
                })
                .collect();
            all.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let brute = all[0];
            let (id, d) = m.nearest(&q).unwrap();
            assert_eq!(id as usize, brute.1);
            assert_eq!(d, dist2(&q, &nodes[brute.1]));
            assert!((d as f64 - brute.0).abs() < 1e-4 * brute.0.max(1.0));
            let (n, n2) = m.nearest2(&q).unwrap();
            assert_eq!((n as usize, n2 as usize), (all[0].1, all[1].1));
        }
        let mut bad = nodes[0];
        bad[3] = f32::NAN;
        assert_eq!(m.nearest(&bad), None);
        assert!(Itm::new(6.0).nearest(&nodes[0]).is_none());
        let mut m = m;
        assert!(m.update(&bad).is_err());
    }

    #[test]
    fn ties_go_to_the_lower_id_across_blocks() {
        // Slots 3 and 11 (different lanes and blocks) coincide.
        let mut nodes: Vec<Latent> = (0..12).map(|i| p(10.0 * i as f32, 50.0)).collect();
        nodes[11] = nodes[3];
        let mut m = Itm::with_nodes(6.0, &nodes);
        assert_eq!(m.nearest(&nodes[3]), Some((3, 0.0)));
        assert_eq!(m.nearest2(&nodes[3]), Some((3, 11)));
        m.remove_node(3);
        assert_eq!(m.nearest(&nodes[3]), Some((11, 0.0)));
        assert_eq!(m.nearest2(&p(91.0, 50.0)), Some((9, 10)));
    }

    /// A serialised map comes back with its search mirror rebuilt to the bit and adapts like
    /// the original; a map whose invariants fail is rejected.
    #[test]
    fn round_trip_rebuilds_the_search_mirror_and_adapts_identically() {
        use crate::checkpoint::{from_bytes, to_bytes};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let mut m = Itm::with_nodes(6.0, &[p(0.0, 0.0), p(2.0, 0.0), p(1.0, 0.1), p(0.0, 9.0)]);
        m.connect(0, 1);
        m.connect(0, 3);
        assert_eq!(m.update(&p(0.3, 0.1)).unwrap().removed, vec![1]);
        for _ in 0..300 {
            m.update(&p(rng.random_range(0.0..20.0), rng.random_range(0.0..20.0)))
                .unwrap();
        }
        let mut b: Itm = from_bytes("itm", &to_bytes("itm", &m).unwrap()).unwrap();
        assert_eq!(b.blocks, m.blocks);
        assert_eq!((b.live, &b.free, &b.alive), (m.live, &m.free, &m.alive));
        assert_eq!((&b.edges, &b.weights), (&m.edges, &m.weights));
        for _ in 0..300 {
            let q = p(rng.random_range(0.0..20.0), rng.random_range(0.0..20.0));
            assert_eq!(m.update(&q).unwrap(), b.update(&q).unwrap());
        }
        assert_eq!(b.blocks, m.blocks);

        let mut bad = m.clone();
        let j = bad.edges[0][0];
        bad.edges[j as usize].retain(|&x| x != 0);
        let e = from_bytes::<Itm>("itm", &to_bytes("itm", &bad).unwrap()).unwrap_err();
        assert!(format!("{e:#}").contains("symmetric"), "{e:#}");
    }

    #[test]
    fn a_trajectory_keeps_the_map_consistent() {
        // A random walk in a 2-D box (revisits make the Thales test prune edges): every edge
        // symmetric and between live nodes, at least two nodes. (Orphans are rare without the
        // original ITM's winner movement; the hand-made tests cover their removal.)
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        let mut m = Itm::new(1.0);
        let mut x = [0.0f32; LATENT_DIM];
        let mut pruned = 0;
        for _ in 0..5000 {
            for v in x.iter_mut().take(2) {
                *v = (*v + rng.random_range(-0.6..0.6)).clamp(0.0, 8.0);
            }
            let before: Vec<(NodeId, Vec<NodeId>)> = m
                .node_ids()
                .map(|i| (i, m.neighbours(i).to_vec()))
                .collect();
            let s = m.update(&x).unwrap();
            assert!(m.is_alive(s.node));
            for (i, nb) in before {
                pruned += nb.iter().filter(|j| !m.neighbours(i).contains(j)).count();
            }
        }
        assert!(m.len() >= 2, "{}", m.len());
        assert!(pruned > 0, "the walk should exercise edge removal");
        for i in m.node_ids() {
            for &j in m.neighbours(i) {
                assert!(m.is_alive(j) && m.neighbours(j).contains(&i));
            }
        }
        assert_eq!(m.node_ids().count(), m.len());
    }
}
