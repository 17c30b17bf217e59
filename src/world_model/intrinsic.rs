//! The learning-progress intrinsic reward: per-node prediction-error windows, <e_prd> (Eq. 6),
//! LP (Eq. 7), r_int = LP + e_per scaled to [-1, 1] (Eq. 8, §V), and Algorithm 1's scaled error.
//!
//! "Time" here is a node's own: the windows advance each time the node predicts a transition.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{ImaginationScale, IntrinsicScale};

/// One node's error statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    /// The last σ prediction errors e_prd, oldest first (Eq. 6).
    errors: VecDeque<f32>,
    sigma: usize,
    /// The last W+1 values of <e_prd>, oldest first: <e_{t−W}>, ..., <e_t> (Eq. 7).
    means: VecDeque<f32>,
    w: usize,
    /// Predictions seen over the node's life.
    count: u64,
    /// The largest <e_prd> over the node's life.
    life_max: f32,
}

impl ErrorStats {
    /// Empty statistics with windows σ (Eq. 6) and W (Eq. 7).
    pub fn new(sigma: usize, w: usize) -> Self {
        Self {
            errors: VecDeque::with_capacity(sigma),
            sigma: sigma.max(1),
            means: VecDeque::with_capacity(w + 1),
            w: w.max(1),
            count: 0,
            life_max: 0.0,
        }
    }

    /// Whether the windows are within their lengths and the settings as given (a check for
    /// deserialised statistics).
    pub fn is_consistent(&self, sigma: usize, w: usize) -> bool {
        self.sigma == sigma.max(1)
            && self.w == w.max(1)
            && self.errors.len() <= self.sigma
            && self.means.len() <= self.w + 1
            && self.means.len() as u64 <= self.count
            && self.errors.len() as u64 <= self.count
    }

    /// Forgets everything (the node was removed or re-initialised).
    pub fn clear(&mut self) {
        self.errors.clear();
        self.means.clear();
        self.count = 0;
        self.life_max = 0.0;
    }

    /// Adds the prediction error e_t and updates <e_t> and its history.
    pub fn push(&mut self, e: f32) {
        if self.errors.len() == self.sigma {
            self.errors.pop_front();
        }
        self.errors.push_back(e);
        // Summed afresh from the window (σ adds): no drift of a running sum.
        let mean = self.errors.iter().sum::<f32>() / self.errors.len() as f32;
        if self.means.len() == self.w + 1 {
            self.means.pop_front();
        }
        self.means.push_back(mean);
        self.count += 1;
        self.life_max = self.life_max.max(mean);
    }

    /// Predictions seen over the node's life.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// <e_t^prd> of Eq. (6): the mean of the last σ errors (of all of them while fewer than σ);
    /// 0 before the first.
    pub fn mean(&self) -> f32 {
        self.means.back().copied().unwrap_or(0.0)
    }

    /// LP_t = |<e_t> − <e_{t−W}>| of Eq. (7). While the node has fewer than W+1 averages, the
    /// oldest one stands in for <e_{t−W}>; 0 before the first.
    pub fn lp(&self) -> f32 {
        match (self.means.front(), self.means.back()) {
            (Some(old), Some(new)) => (new - old).abs(),
            _ => 0.0,
        }
    }

    /// max(<e_{t−W}>, ..., <e_t>): the window maximum that scales LP and Algorithm 1's error.
    pub fn window_max(&self) -> f32 {
        self.means.iter().copied().fold(0.0, f32::max)
    }

    /// The largest <e_prd> the node ever had.
    pub fn life_max(&self) -> f32 {
        self.life_max
    }

    /// <e_t> scaled to [0, 1] for Algorithm 1's gate `c < 1 − scaled`. A node with fewer than
    /// `sigma` predictions is unreliable (1) unless `new_reliable`, in which case a node without
    /// any prediction scores 0 and one with some is scaled like any other. A max of 0 (a perfect
    /// model) scores 0.
    pub fn scaled_error(&self, scale: ImaginationScale, new_reliable: bool, sigma: usize) -> f32 {
        if self.count < sigma as u64 && !new_reliable {
            return 1.0;
        }
        if self.count == 0 {
            return 0.0;
        }
        let max = match scale {
            ImaginationScale::WindowMax => self.window_max(),
            ImaginationScale::LifeMax => self.life_max,
        };
        if max > 0.0 {
            (self.mean() / max).clamp(0.0, 1.0)
        } else {
            0.0
        }
    }
}

/// r_int = LP + e_per (Eq. 8), scaled per `scale`: `lp` is LP_t, `window_max` the max of <e_prd>
/// over the window (LP's scale), `e_per` the squared perception error and `e_max_sq` its scale
/// (the node creation threshold as a squared distance).
pub fn intrinsic_reward(
    lp: f32,
    window_max: f32,
    e_per: f32,
    e_max_sq: f32,
    scale: IntrinsicScale,
) -> f32 {
    match scale {
        IntrinsicScale::WindowMax => {
            let lp_n = if window_max > 0.0 {
                (lp / window_max).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let per_n = if e_max_sq > 0.0 {
                (e_per / e_max_sq).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (lp_n + per_n).clamp(-1.0, 1.0)
        }
        IntrinsicScale::Tanh => (lp + e_per).tanh(),
        IntrinsicScale::None => lp + e_per,
    }
}

/// The running mean b of r_int over the last K real transitions
/// (`TrainConfig::intrinsic_centering`): the r_int a
/// real transition stores is r_int − b (not in the paper; 0 = off, the default)..
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct IntrinsicBaseline {
    mean: f64,
    seen: u64,
    /// The least and the greatest r_int seen (`TrainConfig::intrinsic_minmax`).
    lo: f32,
    hi: f32,
    range_seen: bool,
}

impl IntrinsicBaseline {
    /// r_int mapped onto [−1, 1] by the running minimum and maximum, this value included:
    /// 2(r − lo)/(hi − lo) − 1, and 0 while hi = lo (`intrinsic_minmax`).
    pub fn min_max(&mut self, r_int: f32) -> f32 {
        if !r_int.is_finite() {
            return r_int;
        }
        if self.range_seen {
            self.lo = self.lo.min(r_int);
            self.hi = self.hi.max(r_int);
        } else {
            (self.lo, self.hi, self.range_seen) = (r_int, r_int, true);
        }
        if self.hi > self.lo {
            2.0 * (r_int - self.lo) / (self.hi - self.lo) - 1.0
        } else {
            0.0
        }
    }

    /// r_int − b, with b the mean before this transition; then b takes r_int in. `k = 0`: r_int.
    pub fn centre(&mut self, r_int: f32, k: u64) -> f32 {
        if k == 0 {
            return r_int;
        }
        let centred = if self.seen == 0 {
            0.0
        } else {
            r_int - self.mean as f32
        };
        self.seen += 1;
        self.mean += (r_int as f64 - self.mean) / self.seen.min(k) as f64;
        centred
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Hand computation: σ = 3, W = 2, errors 6, 3, 0, 3, 9.
    /// <e>: 6, 4.5, 3, 2, 4 (means of [6], [6,3], [6,3,0], [3,0,3], [0,3,9]).
    /// LP with W = 2: |4.5−6| (oldest stands in), |3−6|, |2−4.5|, |4−3|.
    #[test]
    fn windows_match_hand_computation() {
        let mut s = ErrorStats::new(3, 2);
        assert_eq!((s.mean(), s.lp(), s.window_max()), (0.0, 0.0, 0.0));
        let expect = [
            (6.0, 0.0, 6.0),
            (4.5, 1.5, 6.0),
            (3.0, 3.0, 6.0),
            (2.0, 2.5, 4.5),
            (4.0, 1.0, 4.0),
        ];
        for (e, (mean, lp, wmax)) in [6.0, 3.0, 0.0, 3.0, 9.0].into_iter().zip(expect) {
            s.push(e);
            assert_eq!(
                (s.mean(), s.lp(), s.window_max()),
                (mean, lp, wmax),
                "after {e}"
            );
        }
        assert_eq!(s.count(), 5);
        assert_eq!(s.life_max(), 6.0);
    }

    #[test]
    fn scaled_error_gates_new_nodes_and_scales() {
        let mut s = ErrorStats::new(3, 2);
        let (w, l) = (ImaginationScale::WindowMax, ImaginationScale::LifeMax);
        assert_eq!(s.scaled_error(w, false, 3), 1.0);
        assert_eq!(s.scaled_error(w, true, 3), 0.0);
        for e in [6.0, 3.0] {
            s.push(e);
        }
        assert_eq!(
            s.scaled_error(w, false, 3),
            1.0,
            "2 < σ predictions: unreliable"
        );
        assert_eq!(s.scaled_error(w, true, 3), 4.5 / 6.0);
        for e in [0.0, 3.0] {
            s.push(e);
        }
        // <e> history 4.5, 3, 2: window max 4.5, life max 6.
        assert_eq!(s.scaled_error(w, false, 3), 2.0 / 4.5);
        assert_eq!(s.scaled_error(l, false, 3), 2.0 / 6.0);
        s.clear();
        assert_eq!((s.count(), s.mean()), (0, 0.0));
        for _ in 0..3 {
            s.push(0.0);
        }
        assert_eq!(
            s.scaled_error(w, false, 3),
            0.0,
            "a perfect model is reliable"
        );
    }

    #[test]
    fn r_int_is_in_bounds() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        for _ in 0..10_000 {
            let wmax: f32 = rng.random_range(0.0..100.0);
            let lp: f32 = rng.random_range(0.0..=wmax);
            let e_per: f32 = rng.random_range(0.0..1000.0);
            for scale in [IntrinsicScale::WindowMax, IntrinsicScale::Tanh] {
                let r = intrinsic_reward(lp, wmax, e_per, 6.0, scale);
                assert!((-1.0..=1.0).contains(&r), "{scale:?}: {r}");
            }
        }
        // The parts: LP / window max and e_per / e_max, each at most 1, the sum clipped.
        let r = |lp, wmax, per| intrinsic_reward(lp, wmax, per, 6.0, IntrinsicScale::WindowMax);
        assert_eq!(r(1.0, 4.0, 3.0), 0.25 + 0.5);
        assert_eq!(r(0.0, 0.0, 3.0), 0.5);
        assert_eq!(r(4.0, 4.0, 60.0), 1.0);
        assert_eq!(
            intrinsic_reward(1.0, 4.0, 3.0, 6.0, IntrinsicScale::None),
            4.0
        );
    }

    #[test]
    fn the_intrinsic_baseline_is_the_running_mean_then_exponential() {
        let mut b = IntrinsicBaseline::default();
        assert_eq!(b.centre(0.7, 0), 0.7, "k = 0 keeps r_int");
        // k = 2: the first value has no baseline yet; then the exact mean of the first 2, then
        // b += (r − b) / 2.
        assert_eq!(b.centre(0.4, 2), 0.0);
        assert!((b.centre(0.2, 2) - (0.2 - 0.4)).abs() < 1e-7);
        assert!((b.mean - 0.3).abs() < 1e-6);
        assert!((b.centre(0.9, 2) - (0.9 - 0.3)).abs() < 1e-7);
        assert!((b.mean - 0.6).abs() < 1e-6);
    }

    #[test]
    fn the_min_max_reading_maps_the_range_seen_onto_plus_minus_one() {
        let mut b = IntrinsicBaseline::default();
        assert_eq!(b.min_max(0.3), 0.0, "one value: no range yet");
        assert_eq!(b.min_max(0.7), 1.0);
        assert_eq!(b.min_max(0.3), -1.0);
        assert!((b.min_max(0.5) - 0.0).abs() < 1e-6);
        assert_eq!(b.min_max(1.1), 1.0, "a new maximum");
        assert!(
            (b.min_max(0.7) - 0.0).abs() < 1e-6,
            "0.7 is now the middle of [0.3, 1.1]"
        );
    }
}
