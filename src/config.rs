//! Every hyperparameter of a training run, with the paper's defaults and their sources.
//!
//! A run's config is one TOML file (`lagrasp train --config F`); every section and field may be
//! left out (the default applies) but an unknown field is an error that names it. The resolved
//! config is written to `DIR/config.toml` at the start of a run.

use std::path::Path;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};

use crate::agent::cacla::CaclaConfig;
use crate::agent::replay::PerConfig;
use crate::imagination::ImaginationKind;
use crate::world_model::WorldModelConfig;

/// See [`TrainConfig::target_updates`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TargetUpdates {
    /// One Polyak step per real transition (Algorithm 2 line 20).
    PerTransition,
    /// One after every pixel and every latent update (before 2026-12-15).
    PerUpdate,
}

/// What the networks see (`observation`; ManiSkill's `obs_mode` is the model).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Observation {
    /// The 64x32 RGB frame through the encoder: φ = f(s) (§V, the paper).
    #[default]
    Pixels,
    /// The world's true state as φ ([`crate::sim::state`]): no encoder, no decoder; the Eq. 5
    /// update becomes the critic head's update on real transitions (issue 35).
    State,
}

impl Observation {
    pub fn name(self) -> &'static str {
        match self {
            Self::Pixels => "pixels",
            Self::State => "state",
        }
    }
}

/// What the critic's target does at the 50-step limit (`time_limit`; the paper is silent).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TimeLimit {
    /// y = r + γV′(s_T): the limit is not a state of the task, so the value past it is
    /// bootstrapped (Pardo et al. 2018, "Time limits in RL", for a state that does not see the
    /// time; the only reading for pixels, whose frames do not show t).
    #[default]
    Bootstrap,
    /// y = r at the limit, as at a grasp or a topple: right when the state holds t / T
    /// (`state_time`), where the return past the limit is 0 by the task's definition.
    Terminal,
}

/// The whole training configuration.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Master seed: environments, networks, exploration, replay, world model, imagination.
    pub seed: u64,
    /// Environments stepped in lockstep (the paper has one robot; N > 1 is ours).
    pub envs: usize,
    /// Episodes to run, over all environments (§V Results: 10K).
    pub episodes: usize,
    /// Which imagination: `la` (Algorithm 1), `static` (always D_max), `none` (Table I).
    pub variant: ImaginationKind,
    /// σ of the Gaussian exploration around the actor's output, clipped to [-1, 1] (§V: 0.35).
    pub exploration_sigma: f32,
    /// Minibatch size of every network update (§V: 64).
    pub batch: usize,
    /// Capacity of B_pixel (§V: 60K).
    pub pixel_buffer: usize,
    /// Capacity of B_latent (§V: 200K).
    pub latent_buffer: usize,
    /// Encoder/decoder/critic updates (Eq. 5) per real transition (Algorithm 2: one per step).
    /// With N environments a lockstep makes N transitions, so N × this updates keep the paper's
    /// ratio per transition.
    pub ae_updates_per_transition: f64,
    /// Latent actor/critic updates per real transition (§V: 15 per timestep).
    pub latent_updates_per_transition: f64,
    /// Updates start once a buffer holds this many transitions (not in the paper: one minibatch).
    /// No update budget accrues before (nothing is banked for later).
    pub learning_starts: usize,
    /// When the target networks f′ and V′ take a Polyak step at rate τ (Algorithm 2 line 20:
    /// once per timestep of the one robot). `per-transition` (default, the paper): one step per
    /// real transition once B_pixel holds `learning_starts`, after that lockstep's updates, so
    /// N environments give N steps per lockstep. `per-update` (until 2026-12-13): one after every
    /// pixel and every latent update, 1 + 15 per transition at §V's ratios, an effective τ
    /// about 16 times the paper's.
    pub target_updates: TargetUpdates,
    /// Episodes over which PER's β anneals from β0 to 1 (Schaul et al. 2016 anneal over the
    /// run). 0 (default) means the run's `episodes` when it starts; the value is then written
    /// into the run's config (`DIR/config.toml` and the checkpoint), so a resume that raises
    /// `episodes` keeps the horizon and β never moves backwards (past it, β stays 1).
    pub beta_anneal_episodes: usize,
    /// Environment steps (over all N environments) that act with uniform random actions in
    /// [-1, 1]² before the actor takes over; the networks and the world model train on them as
    /// on any other transitions. 0 (the paper) acts with the actor from the first step. Not in
    /// the paper; CleanRL's TD3/SAC do the same (`learning_starts` random steps). Measured: the
    /// encoder carries no state before ~2-3K autoencoder updates, and an actor that trains on a
    /// blind critic commits to parking the hand or to a blind reflex first (docs/RESULTS.md).
    pub random_steps: u64,
    /// Environment steps (over all N environments) before which no imagination runs (neither `la`
    /// nor `static`); the local models and the ITM learn from the first step as always. 0 (the
    /// paper) imagines from the first step. Not in the paper. Measured (2026-12-13,
    /// docs/history/2026-12-13-reproducing-v.md): imagining from the first steps, from local models
    /// that have barely trained on a latent that does not yet carry state, fills B_latent with
    /// transitions that pull the shared critic away from the real returns (pixel critic loss 3.4
    /// against `none`'s 0.75 at env step 120), and its gradient into the encoder killed the encoder
    /// of `la`, seed 1 (φ's spread 2e-8 from env step 144 on, conv3 0% live at the end).
    pub imagination_starts: u64,
    /// Weight of r_int in the reward the critic learns, r = r_ext + w·(r_int − b) (ICAC: 1).
    pub intrinsic_weight: f32,
    /// Centre r_int by its running mean b over the last K real transitions (an exact mean for
    /// the first K, then an exponential one with rate 1/K); 0 keeps b = 0, the paper's r_int.
    /// Not in the paper. Eq. 7-8 make r_int ≥ 0, so uncentred it is a bonus for every step
    /// alive, worth more than a grasp that ends the episode (docs/RESULTS.md); centred, it is
    /// in [−1, 1] (the range §V names), rewards the steps more interesting than usual and
    /// leaves the value of simply staying alive at ≈ 0.
    pub intrinsic_centering: u64,
    /// The initial bias of every unit of φ's dense layer (the encoder's last, ReLU). Not in the
    /// paper, which gives no initialisation; burn draws these biases from U(±1/√8192) ≈
    /// ±0.011. Measured (docs/RESULTS.md): with burn's draw φ starts at ≈ 0.02 with an across-
    /// frame spread of ≈ 4e-4, and the first ~25 autoencoder updates push 6-10 of the 16 units
    /// below 0 for every frame, where a ReLU unit gets no gradient and stays dead; a learning-
    /// rate warm-up and He initialisation did not prevent it, a bias of 1.0 did (14-16 units
    /// alive after 500 updates, seed 1). Goodfellow et al. (2016, §6.3.1) advise a positive bias
    /// so that ReLU units start active. Measured again over 20 seeds (issue 37,
    /// docs/RESULTS.md "why φ dies in the first Eq. 5 updates", `examples/latent_probe.rs probe`, the v7 pixel config): after
    /// 500 Eq. 5 updates, 1.0 leaves 12 of the 20 seeds below 12 live units (1-11), 3.0 two
    /// (3 and 8), 10.0 none, but at 5.0 and 10.0 seed 1's conv3 dies instead and its 16 live
    /// units are constants. Why: Adam's early steps move every unit's pre-activation by
    /// ≈ 0.3-0.7 per update for every frame alike (see `cacla.latent_lr_scale`), and a bias
    /// only moves the death to the layer below; `cacla.encoder_delay` is the fix. The default
    /// stays 1.0, the runs made so far.
    pub latent_bias_init: f32,
    /// `train` says so in its log, and flags the `losses.csv` row (`latent_low` = 1), when φ
    /// has fewer than this many live units of 16 at the row's step (live: > 0 for one of the N
    /// environments' frames; [`crate::run_state::latent_health`]); 0 never flags. Under
    /// `observation = "state"` φ is not an encoder's and nothing is flagged. Not in the paper.
    /// Measured (issue 37, docs/RESULTS.md "why φ dies in the first Eq. 5 updates", `examples/latent_probe.rs`): a unit that
    /// dies stays dead (a ReLU at 0 for every frame gets no gradient); over 20 seeds of the v7
    /// pixel config with `cacla.encoder_delay = 100` no step of the first 500 Eq. 5 updates had
    /// fewer than 14 live units, without it twelve seeds ended with 1-11. 12 is issue 37's goal:
    /// below it the run measures a half-blind agent.
    /// It changes no training, so the checkpoint does not hold it (its format is unchanged): a
    /// resumed run takes it from its `config.toml`.
    #[serde(
        serialize_with = "crate::text_only::serialize",
        deserialize_with = "live_floor_or_default"
    )]
    pub latent_live_floor: usize,
    /// Checkpoint every K finished episodes (and at the end).
    pub checkpoint_every: usize,
    /// Greedy evaluation every K finished episodes (0 = none). Not in the paper: the actor's
    /// mean action Ac(φ), without the exploration noise and without learning, for
    /// `eval_episodes` episodes of a fixed set (the same for every run and every evaluation),
    /// one row in `DIR/eval.csv`. Training returns carry N(0, σ²) noise (§V: σ = 0.35), which
    /// hides much of what the actor has learned (docs/RESULTS.md).
    pub eval_every: usize,
    /// Episodes per greedy evaluation.
    pub eval_episodes: usize,
    /// Worker threads for physics and CPU rendering (0 = all cores).
    pub threads: usize,
    /// What φ is: `pixels` (the paper: φ = f(s) from the frame) or `state` (the world's true
    /// state, [`crate::sim::state`]: the method with a perfect encoder, issue 35).
    pub observation: Observation,
    /// Under `observation = "state"`: whether φ holds the episode's time t / T (entry 7). Not
    /// in the paper (its camera does not see the time).
    pub state_time: bool,
    /// The critic's target at a 50-step truncation: `bootstrap` (default) or `terminal`.
    pub time_limit: TimeLimit,
    /// Whether an imagined rollout keeps its episode's clock (`crate::imagination::Clock`): a
    /// rollout from step t takes at most T − t steps, and the step that reaches T is stored as
    /// the real one there is (terminal under `time_limit = "terminal"`). Not in the paper, whose
    /// rollouts know no time (false). Measured (protocol v8, docs/RESULTS.md): from a state
    /// that holds t / T (`state_time`) and with the limit terminal, rollouts that run past T
    /// bootstrap the critic from times no real transition reaches, and both LA test runs'
    /// critics diverged.
    pub imagined_time_limit: bool,
    /// Map r_int by its running minimum and maximum over the run's real transitions onto
    /// [−1, 1], 2(r − lo)/(hi − lo) − 1 (0 until hi > lo), before any `intrinsic_centering`.
    /// One reading of §V's "we scale the intrinsic reward to [−1, 1]"; off (false) keeps
    /// Eq. 8's r_int ≥ 0.
    pub intrinsic_minmax: bool,
    pub cacla: CaclaConfig,
    pub per: PerConfig,
    pub world_model: WorldModelConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            envs: 8,
            episodes: 10_000,
            variant: ImaginationKind::La,
            exploration_sigma: 0.35,
            batch: 64,
            pixel_buffer: 60_000,
            latent_buffer: 200_000,
            ae_updates_per_transition: 1.0,
            latent_updates_per_transition: 15.0,
            learning_starts: 64,
            target_updates: TargetUpdates::PerTransition,
            beta_anneal_episodes: 0,
            random_steps: 0,
            imagination_starts: 0,
            intrinsic_weight: 1.0,
            intrinsic_centering: 0,
            latent_bias_init: 1.0,
            latent_live_floor: DEFAULT_LATENT_LIVE_FLOOR,
            checkpoint_every: 100,
            eval_every: 100,
            eval_episodes: 50,
            threads: 0,
            observation: Observation::Pixels,
            state_time: true,
            time_limit: TimeLimit::Bootstrap,
            imagined_time_limit: false,
            intrinsic_minmax: false,
            cacla: CaclaConfig::default(),
            per: PerConfig::default(),
            world_model: WorldModelConfig::default(),
        }
    }
}

/// [`TrainConfig::latent_live_floor`]'s default.
pub const DEFAULT_LATENT_LIVE_FLOOR: usize = 12;

impl TrainConfig {
    /// Takes the fields held in text formats only ([`crate::text_only`]) from `text` (a run's
    /// `config.toml`): a config decoded from a checkpoint has their defaults. The one list of
    /// those fields.
    pub fn take_text_only(&mut self, text: &TrainConfig) {
        self.latent_live_floor = text.latent_live_floor;
        self.cacla.latent_lr_scale = text.cacla.latent_lr_scale;
        self.cacla.encoder_delay = text.cacla.encoder_delay;
    }
}

fn live_floor_or_default<'de, D: serde::Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    crate::text_only::deserialize_or(d, DEFAULT_LATENT_LIVE_FLOOR)
}

/// The most environments one run may step (a bound on what the config may ask for; the memory
/// it would take is checked apart, by [`TrainConfig::memory`]).
pub const MAX_ENVS: usize = 1 << 20;

/// `v` in `[lo, hi]`, else an error naming `field`.
fn int(field: &str, v: usize, lo: usize, hi: usize) -> Result<()> {
    ensure!(
        (lo..=hi).contains(&v),
        "field `{field}` = {v} is out of range: allowed [{lo}, {hi}]"
    );
    Ok(())
}

/// `v` finite and in `[lo, hi]`, else an error naming `field`.
fn float(field: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    ensure!(
        v.is_finite() && (lo..=hi).contains(&v),
        "field `{field}` = {v} is out of range: allowed [{lo}, {hi}]"
    );
    Ok(())
}

/// `v` finite and in `(lo, hi]`, else an error naming `field`.
fn float_open_lo(field: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    ensure!(
        v.is_finite() && v > lo && v <= hi,
        "field `{field}` = {v} is out of range: allowed ({lo}, {hi}]"
    );
    Ok(())
}

impl TrainConfig {
    /// The config as a run starting now fixes it: `beta_anneal_episodes = 0` becomes the run's
    /// `episodes`.
    pub fn resolved(mut self) -> Self {
        if self.beta_anneal_episodes == 0 {
            self.beta_anneal_episodes = self.episodes;
        }
        self
    }

    /// Reads a config file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read the config file {}", path.display()))?;
        let cfg: Self = toml::from_str(&text)
            .with_context(|| format!("invalid config file {}", path.display()))?;
        cfg.validate()
            .with_context(|| format!("invalid config file {}", path.display()))?;
        Ok(cfg)
    }

    /// Range checks of every numeric field, naming the field (a NaN or an infinity is out of
    /// every range). The bounds are what the code can run, generous for real use; the memory a
    /// config would allocate is checked apart ([`TrainConfig::memory`]).
    pub fn validate(&self) -> Result<()> {
        int("envs", self.envs, 1, MAX_ENVS).with_context(|| {
            format!(
                "{} environments would need about {} for their worlds alone",
                self.envs,
                crate::memory::human(crate::memory::envs("", self.envs).total())
            )
        })?;
        int("episodes", self.episodes, 1, 1_000_000_000)?;
        float(
            "exploration_sigma",
            self.exploration_sigma as f64,
            0.0,
            10.0,
        )?;
        int("batch", self.batch, 1, 4096)?;
        int("pixel_buffer", self.pixel_buffer, self.batch, usize::MAX)
            .context("`pixel_buffer` must hold at least one `batch`")?;
        int("latent_buffer", self.latent_buffer, self.batch, usize::MAX)
            .context("`latent_buffer` must hold at least one `batch`")?;
        float(
            "ae_updates_per_transition",
            self.ae_updates_per_transition,
            0.0,
            1000.0,
        )?;
        float(
            "latent_updates_per_transition",
            self.latent_updates_per_transition,
            0.0,
            1000.0,
        )?;
        int(
            "learning_starts",
            self.learning_starts,
            0,
            self.pixel_buffer.min(self.latent_buffer),
        )
        .context(
            "updates would never start: `learning_starts` must be at most both buffers' capacity",
        )?;
        float(
            "intrinsic_weight",
            self.intrinsic_weight as f64,
            0.0,
            1000.0,
        )?;
        float(
            "latent_bias_init",
            self.latent_bias_init as f64,
            -100.0,
            100.0,
        )?;
        int(
            "latent_live_floor",
            self.latent_live_floor,
            0,
            crate::world_model::LATENT_DIM,
        )?;
        int("checkpoint_every", self.checkpoint_every, 1, usize::MAX)?;
        if self.eval_every > 0 {
            int("eval_episodes", self.eval_episodes, 1, 1_000_000)?;
        }
        int("threads", self.threads, 0, 4096)?;
        let c = &self.cacla;
        float("cacla.gamma", c.gamma as f64, 0.0, 1.0)?;
        float_open_lo("cacla.tau", c.tau as f64, 0.0, 1.0)?;
        float_open_lo("cacla.lr_critic", c.lr_critic, 0.0, 1.0)?;
        float_open_lo("cacla.lr_actor", c.lr_actor, 0.0, 1.0)?;
        float("cacla.lambda_rec", c.lambda_rec as f64, 0.0, 1e6)?;
        float("cacla.lambda_critic", c.lambda_critic as f64, 0.0, 1e6)?;
        float_open_lo("cacla.adam_eps", c.adam_eps as f64, 0.0, 1.0)?;
        float_open_lo(
            "cacla.latent_lr_scale",
            c.latent_lr_scale as f64,
            0.0,
            100.0,
        )?;
        float("cacla.actor_out_init", c.actor_out_init as f64, 0.0, 10.0)?;
        float("per.alpha", self.per.alpha, 0.0, 1.0)?;
        float("per.beta0", self.per.beta0, 0.0, 1.0)?;
        // ε > 0 keeps every priority, and so every importance weight, above 0 (Schaul et al.).
        float_open_lo("per.eps", self.per.eps, 0.0, 1e6)?;
        self.world_model.validate()?;
        Ok(())
    }

    /// The large allocations a run of this config makes (environments, both replay buffers,
    /// the learner's minibatch), for [`crate::memory::Need::check`] before any is made. The
    /// local models' buffers grow with the ITM and are not counted.
    pub fn memory(&self) -> crate::memory::Need {
        use crate::agent::replay::{LatentTransition, PER_SLOT_BYTES, PIXEL_TRANSITION_BYTES};
        let mut need = crate::memory::envs(&format!("`envs` = {}", self.envs), self.envs);
        // Under `observation = "state"` the real transitions are latent ones (no frames).
        let real_bytes = match self.observation {
            Observation::Pixels => PIXEL_TRANSITION_BYTES,
            Observation::State => std::mem::size_of::<LatentTransition>() as u64 + PER_SLOT_BYTES,
        };
        need.add(
            format!("`pixel_buffer` = {}", self.pixel_buffer),
            self.pixel_buffer as u64,
            real_bytes,
        )
        .add(
            format!("`latent_buffer` = {}", self.latent_buffer),
            self.latent_buffer as u64,
            std::mem::size_of::<LatentTransition>() as u64 + PER_SLOT_BYTES,
        )
        .add(
            format!("`batch` = {}", self.batch),
            self.batch as u64,
            crate::memory::LEARNER_BYTES_PER_SAMPLE,
        );
        need
    }

    /// The state observation this config asks for (`observation = "state"`), or none (pixels).
    pub fn state_spec(&self) -> Option<crate::sim::state::StateSpec> {
        (self.observation == Observation::State).then_some(crate::sim::state::StateSpec {
            time: self.state_time,
        })
    }

    /// The observation of the run in `dir`, from its `config.toml` (a run without one, or one
    /// written before `observation` existed, saw pixels).
    pub fn state_spec_of_run(dir: &Path) -> Result<Option<crate::sim::state::StateSpec>> {
        let p = dir.join("config.toml");
        if !p.exists() {
            return Ok(None);
        }
        Ok(Self::load(&p)?.state_spec())
    }

    /// The resolved config as TOML (written to `DIR/config.toml`).
    pub fn to_toml(&self) -> Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_unknown_fields_are_named() {
        let c = TrainConfig::default();
        c.validate().unwrap();
        let back: TrainConfig = toml::from_str(&c.to_toml().unwrap()).unwrap();
        assert_eq!(back, c);
        let e = toml::from_str::<TrainConfig>("bach = 3")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bach"), "{e}");
        let e = toml::from_str::<TrainConfig>("[cacla]\ngama = 0.9")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gama"), "{e}");
        let bad = TrainConfig {
            batch: 0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("batch"));
    }

    /// `latent_live_floor` and `cacla.latent_lr_scale` are in the TOML but not in the
    /// checkpoint's bincode, whose bytes are
    /// those of a config without it: a checkpoint of the running v8/v9 runs still loads.
    #[test]
    fn latent_live_floor_is_text_only() {
        use bincode::Options;
        let opts = || {
            bincode::DefaultOptions::new()
                .with_fixint_encoding()
                .with_little_endian()
        };
        let c = TrainConfig {
            latent_live_floor: 5,
            cacla: CaclaConfig {
                latent_lr_scale: 0.1,
                encoder_delay: 50,
                ..Default::default()
            },
            ..Default::default()
        };
        let toml_back: TrainConfig = toml::from_str(&c.to_toml().unwrap()).unwrap();
        assert_eq!(toml_back.latent_live_floor, 5);
        assert_eq!(toml_back.cacla.latent_lr_scale, 0.1);
        assert_eq!(toml_back.cacla.encoder_delay, 50);
        let d = TrainConfig::default();
        let (a, b) = (opts().serialize(&c).unwrap(), opts().serialize(&d).unwrap());
        assert_eq!(a, b, "the floor changed the binary layout");
        let back: TrainConfig = opts().deserialize(&a).unwrap();
        assert_eq!(back, d);
        // A config.toml from before the field reads the default.
        let old: TrainConfig = toml::from_str("seed = 3").unwrap();
        assert_eq!(old.latent_live_floor, DEFAULT_LATENT_LIVE_FLOOR);
        assert_eq!(old.cacla.latent_lr_scale, 1.0);
    }

    /// Issue 19's cases: each value is refused with the field's name, from a file.
    #[test]
    fn non_finite_and_out_of_range_values_are_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("lagrasp-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.toml");
        for (text, field) in [
            ("[cacla]\nactor_out_init = nan", "cacla.actor_out_init"),
            ("[cacla]\nlambda_rec = -1.0", "cacla.lambda_rec"),
            ("[cacla]\nlambda_critic = inf", "cacla.lambda_critic"),
            ("[cacla]\nadam_eps = 0.0", "cacla.adam_eps"),
            ("[cacla]\nlr_critic = inf", "cacla.lr_critic"),
            ("[cacla]\nlr_actor = nan", "cacla.lr_actor"),
            ("[per]\neps = 0.0", "per.eps"),
            ("[per]\neps = nan", "per.eps"),
            ("intrinsic_weight = nan", "intrinsic_weight"),
            ("intrinsic_weight = -1.0", "intrinsic_weight"),
            ("exploration_sigma = inf", "exploration_sigma"),
            ("envs = 0", "envs"),
            ("learning_starts = 1000000", "learning_starts"),
            ("latent_live_floor = 17", "latent_live_floor"),
            ("[cacla]\nlatent_lr_scale = 0.0", "cacla.latent_lr_scale"),
            ("[cacla]\nlatent_lr_scale = nan", "cacla.latent_lr_scale"),
            (
                "[world_model]\nactor_sigma = nan",
                "world_model.actor_sigma",
            ),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = format!("{:#}", TrainConfig::load(&p).unwrap_err());
            assert!(
                e.contains(&format!("`{field}`")) && e.contains(&p.display().to_string()),
                "{text}: {e}"
            );
        }
        // The framework's initialisation (0) and the paper's values pass.
        std::fs::write(&p, "[cacla]\nactor_out_init = 0.0").unwrap();
        TrainConfig::load(&p).unwrap();
    }
}
