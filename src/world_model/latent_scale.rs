//! φ's running per-unit variance: the unit of e_max under `e_max_units = latent-variance`.
//!
//! Not in the paper. §V gives e_max = 6 as an absolute squared distance, but the paper does not
//! give its latent's scale, and ours depends on the encoder (φ is a ReLU output whose spread grows
//! from ~4e-4 at initialisation to 1-2 per unit once the encoder carries state). At a per-unit
//! spread s, two frames lie ≈ 2·16·s² apart (squared), so a fixed e_max = 6 makes the ITM add a
//! node for about every second transition once s ≈ 1.5 (measured:
//! docs/history/2026-12-13-reproducing-v.md), and no node lives long enough to reach σ predictions
//! and imagine.
//!
//! The estimate is an exponentially weighted mean and variance per unit over every observed φ_t,
//! with weight `max(rate, 1/count)`: a plain running mean and variance for the first 1/rate
//! stimuli, an exponential window of ~1/rate stimuli after that.

use serde::{Deserialize, Serialize};

use super::{Latent, LATENT_DIM};

/// Per-unit running mean and variance of φ.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatentScale {
    mean: Latent,
    var: Latent,
    count: u64,
}

impl LatentScale {
    /// Folds one stimulus φ in, with weight `max(rate, 1/count)`.
    pub fn push(&mut self, phi: &Latent, rate: f32) {
        self.count += 1;
        let a = rate.max(1.0 / self.count as f32);
        for ((x, m), v) in phi.iter().zip(&mut self.mean).zip(&mut self.var) {
            let d = x - *m;
            *m += a * d;
            *v = (1.0 - a) * (*v + a * d * d);
        }
    }

    /// v̄: the mean over the 16 units of their running variance (0 before two stimuli).
    pub fn mean_variance(&self) -> f32 {
        self.var.iter().sum::<f32>() / LATENT_DIM as f32
    }

    /// Whether every statistic is finite and every variance ≥ 0 (a loaded file's check).
    pub fn is_valid(&self) -> bool {
        self.mean.iter().all(|x| x.is_finite())
            && self.var.iter().all(|&v| v.is_finite() && v >= 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(x: f32) -> Latent {
        let mut p = [0.0; LATENT_DIM];
        p[0] = x;
        p
    }

    #[test]
    fn is_the_plain_mean_and_variance_while_count_is_below_one_over_rate() {
        let mut s = LatentScale::default();
        for x in [1.0, 3.0, 5.0, 7.0] {
            s.push(&unit(x), 1e-3);
        }
        // Values 1, 3, 5, 7: mean 4, population variance 5; the other 15 units are constant.
        assert!((s.mean[0] - 4.0).abs() < 1e-6);
        assert!((s.var[0] - 5.0).abs() < 1e-5, "{}", s.var[0]);
        assert!((s.mean_variance() - 5.0 / 16.0).abs() < 1e-6);
        assert_eq!(s.count, 4);
    }

    #[test]
    fn forgets_with_its_rate_once_count_passes_one_over_rate() {
        let mut s = LatentScale::default();
        // A long phase of spread 1 (alternating ±1 around 0), then a constant: the variance decays
        // as (1 − rate)^n.
        for i in 0..2000 {
            s.push(&unit(if i % 2 == 0 { 1.0 } else { -1.0 }), 0.01);
        }
        assert!((s.var[0] - 1.0).abs() < 0.02, "{}", s.var[0]);
        let before = s.var[0];
        for _ in 0..100 {
            s.push(&unit(s.mean[0]), 0.01);
        }
        let want = before * 0.99f32.powi(100);
        assert!((s.var[0] - want).abs() < 1e-3, "{} vs {want}", s.var[0]);
    }
}
