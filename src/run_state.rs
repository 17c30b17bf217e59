//! What a checkpoint holds ([`TrainerState`]), and the run's accounting that goes with it: the
//! per-environment episode totals ([`Running`]) and the window of `losses.csv` ([`Losses`],
//! with φ's health, [`latent_health`]).

use std::borrow::Cow;
use std::path::Path;

use anyhow::Result;
use rand_pcg::Pcg64;

use crate::agent::learner::LearnerState;
use crate::agent::replay::{LatentReplay, PixelReplay};
use crate::config::TrainConfig;
use crate::imagination::Imagination;
use crate::render::FRAME_LEN;
use crate::sim::WorldSnapshot;
use crate::world_model::intrinsic::IntrinsicBaseline;
use crate::world_model::{Latent, WorldModel, LATENT_DIM as LATENT};

/// Per-environment running totals of the current episode.
#[derive(Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct Running {
    /// Σ r_int of the episode so far.
    pub int_return: f32,
    /// Imagined transitions, rollouts of ≥ 1 step, and those that reached D_max, started from
    /// the episode's real steps ([`crate::run_dir::EpisodeRow`]).
    pub imagined: usize,
    pub rollouts: usize,
    pub capped_rollouts: usize,
}

/// What `losses.csv` reports: sums over the steps since its last row (each row gives their
/// means and starts a new window), and the update counts so far.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Losses {
    /// Σ L_rec, Σ L_critic of Eq. 5 over the window's pixel updates.
    rec: f64,
    critic: f64,
    /// Σ of the latent critic loss and the CACLA actor loss over the window's latent updates.
    latent_critic: f64,
    actor: f64,
    /// Σ over the window's steps of φ's live share, spread and relative spread (see
    /// [`latent_health`]).
    latent_live: f64,
    latent_spread: f64,
    latent_cv: f64,
    /// Pixel updates, latent updates and steps in the window.
    window_ae: u64,
    window_latent: u64,
    window_steps: u64,
    /// Updates since the run began.
    pub ae_updates: u64,
    pub latent_updates: u64,
    /// Polyak steps of the target networks since the run began (`target_updates`).
    pub target_updates: u64,
    /// Optimisation steps on the local models since the run began (`model_steps`).
    pub model_steps: u64,
}

impl Losses {
    /// One step's φ_t of every environment ([`latent_health`]) into the window; returns the
    /// step's live share.
    pub fn step_latents(&mut self, phi: &[Latent]) -> f32 {
        let (live, spread, cv) = latent_health(phi);
        self.latent_live += live as f64;
        self.latent_spread += spread as f64;
        self.latent_cv += cv as f64;
        self.window_steps += 1;
        live
    }

    /// One pixel update's L_rec and L_critic (Eq. 5) into the window.
    pub fn pixel_update(&mut self, rec: f32, critic: f32) {
        self.rec += rec as f64;
        self.critic += critic as f64;
        self.window_ae += 1;
        self.ae_updates += 1;
    }

    /// One latent update's critic and actor losses into the window.
    pub fn latent_update(&mut self, critic: f32, actor: f32) {
        self.latent_critic += critic as f64;
        self.actor += actor as f64;
        self.window_latent += 1;
        self.latent_updates += 1;
    }

    /// The window's means, in `losses.csv`'s column order (an empty field where the window had
    /// no update of that kind), and a new window.
    pub fn take_row(&mut self) -> [String; 7] {
        let mean = |sum: f64, n: u64| {
            if n > 0 {
                format!("{}", (sum / n as f64) as f32)
            } else {
                String::new()
            }
        };
        let row = [
            mean(self.rec, self.window_ae),
            mean(self.critic, self.window_ae),
            mean(self.latent_critic, self.window_latent),
            mean(self.actor, self.window_latent),
            mean(self.latent_live, self.window_steps),
            mean(self.latent_spread, self.window_steps),
            mean(self.latent_cv, self.window_steps),
        ];
        *self = Self {
            ae_updates: self.ae_updates,
            latent_updates: self.latent_updates,
            target_updates: self.target_updates,
            model_steps: self.model_steps,
            ..Self::default()
        };
        row
    }
}

/// How much state the latents of one step carry, as (live, spread, cv):
/// - live: the share of φ's units that are > 0 in some environment (a ReLU unit at 0 for every
///   input gets no gradient and stays dead);
/// - spread: the mean over the units of their standard deviation across environments (0: the
///   encoder maps every frame to the same φ, and nothing downstream can tell states apart);
/// - cv: Σ_k std_k / Σ_k |mean_k|, the spread relative to φ's scale (a φ that is a large
///   constant plus tiny variations has a cv near 0, however large its spread).
pub fn latent_health(phi: &[Latent]) -> (f32, f32, f32) {
    let n = phi.len().max(1) as f32;
    let (mut live, mut spread, mut scale) = (0, 0.0, 0.0);
    for k in 0..LATENT {
        live += phi.iter().any(|p| p[k] > 0.0) as usize;
        let m = phi.iter().map(|p| p[k]).sum::<f32>() / n;
        spread += (phi.iter().map(|p| (p[k] - m).powi(2)).sum::<f32>() / n).sqrt();
        scale += m.abs();
    }
    let cv = if scale > 0.0 { spread / scale } else { 0.0 };
    (live as f32 / LATENT as f32, spread / LATENT as f32, cv)
}

/// Everything a run needs to continue exactly where it stopped: the checkpoint
/// ([`crate::run_dir::CHECKPOINT_FILE`]). One definition for both directions: `Trainer::save`
/// fills it with parts borrowed from the trainer (`Cow::Borrowed`), and [`TrainerState::load`]
/// reads it back owned (serde decodes a `Cow` as owned). The field order is the file's; the
/// worlds and the learner are saved as the snapshots and state they give.
#[derive(serde::Serialize, serde::Deserialize)]
pub struct TrainerState<'a> {
    pub cfg: Cow<'a, TrainConfig>,
    pub env: Vec<WorldSnapshot>,
    /// s_t of every environment, `[N, 3, 32, 64]` u8.
    pub frames: Cow<'a, [u8]>,
    pub learner: LearnerState,
    pub world_model: Cow<'a, WorldModel>,
    pub imagination: Cow<'a, Imagination>,
    pub b_pixel: Cow<'a, PixelReplay>,
    /// The real transitions as latent ones under `observation = "state"` (empty otherwise).
    pub b_real: Cow<'a, LatentReplay>,
    pub b_latent: Cow<'a, LatentReplay>,
    pub action_rng: Cow<'a, Pcg64>,
    pub replay_rng: Cow<'a, Pcg64>,
    pub running: Cow<'a, [Running]>,
    pub r_int_baseline: Cow<'a, IntrinsicBaseline>,
    pub ae_budget: f64,
    pub latent_budget: f64,
    pub env_steps: u64,
    pub episodes: usize,
    pub losses: Cow<'a, Losses>,
    /// Seconds of training over every process so far.
    pub wall_s: f64,
    pub metrics_rows: u64,
    pub losses_rows: u64,
    pub eval_rows: u64,
    pub eval_mark: u64,
}

/// Its kind in the checkpoint container (`crate::checkpoint`).
const CHECKPOINT_KIND: &str = "trainer";

impl TrainerState<'_> {
    /// Writes the state to `path` (temp file + rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::checkpoint::save(path, CHECKPOINT_KIND, self)
    }

    /// The state in the checkpoint at `path`, checked against itself and `cfg` (the run's config
    /// as it resumes) by [`TrainerState::check`].
    pub fn load(path: &Path) -> Result<TrainerState<'static>> {
        crate::checkpoint::load(path, CHECKPOINT_KIND)
    }

    /// The checks a checkpoint's parts need beyond their own (each type checks itself when it is
    /// decoded): their sizes agree with the config and the counters are in range, so nothing
    /// later indexes past an array, loops without end or allocates wildly.
    pub fn check(&self, cfg: &TrainConfig) -> Result<()> {
        let n = cfg.envs;
        let frames = match cfg.observation {
            crate::config::Observation::Pixels => n * FRAME_LEN,
            crate::config::Observation::State => 0,
        };
        anyhow::ensure!(
            self.env.len() == n && self.frames.len() == frames && self.running.len() == n,
            "it holds {} worlds, {} frames and {} episode totals for {n} environments",
            self.env.len(),
            self.frames.len() / FRAME_LEN,
            self.running.len()
        );
        anyhow::ensure!(
            self.imagination.matches(cfg.variant, &cfg.world_model, n),
            "its imagination is not the config's (variant, D_max, σ or {n} environments)"
        );
        anyhow::ensure!(
            self.world_model.config() == &cfg.world_model,
            "its world model's config is not the run's"
        );
        anyhow::ensure!(
            self.b_pixel.per.capacity() == cfg.pixel_buffer
                && self.b_real.per.capacity() == cfg.pixel_buffer
                && self.b_real.per.config() == &cfg.per
                && self.b_latent.per.capacity() == cfg.latent_buffer
                && self.b_pixel.per.config() == &cfg.per
                && self.b_latent.per.config() == &cfg.per,
            "its replay buffers are not the config's (`pixel_buffer`, `latent_buffer`, `per`)"
        );
        // A budget is spent down below one update at the end of every step.
        anyhow::ensure!(
            (0.0..1.0).contains(&self.ae_budget) && (0.0..1.0).contains(&self.latent_budget),
            "its update budgets ({}, {}) are out of range",
            self.ae_budget,
            self.latent_budget
        );
        anyhow::ensure!(
            self.wall_s.is_finite()
                && self.wall_s >= 0.0
                && self.metrics_rows <= self.episodes as u64
                && self.eval_rows <= self.episodes as u64
                && self.eval_mark <= self.episodes as u64
                && self.losses_rows <= self.env_steps,
            "its counters disagree (episodes {}, env steps {}, rows {}/{}/{})",
            self.episodes,
            self.env_steps,
            self.metrics_rows,
            self.losses_rows,
            self.eval_rows
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latent_health_counts_live_units_and_spread() {
        let mut a = [0.0; LATENT];
        let mut b = [0.0; LATENT];
        // Unit 0 is 1 in both (alive, no spread); unit 1 is 0 and 2 (alive, std 1).
        a[0] = 1.0;
        b[0] = 1.0;
        b[1] = 2.0;
        let (live, spread, cv) = latent_health(&[a, b]);
        assert_eq!(live, 2.0 / LATENT as f32);
        assert!((spread - 1.0 / LATENT as f32).abs() < 1e-7, "{spread}");
        // Σ std = 1 over Σ |mean| = 1 + 1.
        assert!((cv - 0.5).abs() < 1e-7, "{cv}");
        // The same φ for every frame: no state at all.
        assert_eq!(latent_health(&[a, a, a]).1, 0.0);
        assert_eq!(latent_health(&[a, a, a]).2, 0.0);
    }

    #[test]
    fn a_losses_row_is_the_window_mean_and_starts_a_new_window() {
        let mut l = Losses::default();
        for x in [1.0, 3.0] {
            l.rec += x;
            l.critic += 2.0 * x;
            l.window_ae += 1;
            l.ae_updates += 1;
        }
        l.latent_live += 0.5;
        l.window_steps += 1;
        let row = l.take_row();
        assert_eq!(row[..2], ["2".to_string(), "4".to_string()]);
        assert_eq!(row[2], "", "no latent update in the window");
        assert_eq!(row[4], "0.5");
        assert_eq!(l.ae_updates, 2, "the totals carry on");
        assert_eq!(l.take_row()[0], "", "the next window is empty");
    }
}
