//! `lagrasp reproduce`: the experiments of §V (Table I, Fig. 4, Fig. 5) as one resumable job.
//!
//! A preset fixes the protocol: episodes per run, seeds, the D_max values of Fig. 5, and any
//! scaling of the update ratios. Each (variant, D_max, seed) is one ordinary training run in
//! `DIR/runs/<name>/` (the files `lagrasp train` writes), plus `done.json` when it finished.
//! Running the command again skips finished runs and resumes interrupted ones from their last
//! checkpoint (a run stopped before its first checkpoint starts again); `--jobs` runs that many
//! at once. The preset names its scene (the reproduction's is `scenes/nico_grasp_calibrated.toml`,
//! embedded), which `--scene FILE` may replace; the scene is saved as `DIR/scene.toml`, and a
//! later call on the same folder with another scene is refused. Afterwards [`crate::report`]
//! writes `table1.md`, `runs.md`, `fig4.png` and `fig5.png` from the finished runs.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::gpu::ComputeDevice;
use crate::imagination::ImaginationKind;
use crate::run_dir::{CHECKPOINT_FILE, DONE_FILE};
use crate::scene::SceneSpec;
use crate::train::RunOptions;
use crate::world_model::EMaxUnits;

/// Which protocol `reproduce` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PresetName {
    /// The paper's protocol (§V): 10K episodes of ≤ 50 steps, 5 seeds, the paper's ratios.
    Paper,
    /// Scaled to a 2-core CPU machine: 800 episodes, 3 seeds, fewer encoder updates (from
    /// pixels; `Preset::cpu` says why each differs).
    Cpu,
    /// Seconds end to end: plumbing, not learning.
    Smoke,
    /// §V's protocol with a perfect encoder (`observation = "state"`, issue 35): 10K episodes,
    /// the five test seeds of protocol v8 (docs/protocol-v8.md), minutes a run.
    State,
    /// Protocol v9 (docs/protocol-v9.md): the `state` preset's runs and config with imagined
    /// steps kept within the real states' support (`world_model.imagined_support`).
    #[serde(rename = "state-v9")]
    #[value(name = "state-v9")]
    StateV9,
    /// Protocol v9 from pixels (docs/protocol-pixels-v9.md, issue 37): Table I's three variants
    /// on v8's test seeds, 2,000 episodes each, with the config of the pixel development runs.
    #[serde(rename = "pixels-v9")]
    #[value(name = "pixels-v9")]
    PixelsV9,
}

impl PresetName {
    /// The name the user types (`--preset NAME`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Cpu => "cpu",
            Self::Smoke => "smoke",
            Self::State => "state",
            Self::StateV9 => "state-v9",
            Self::PixelsV9 => "pixels-v9",
        }
    }
}

/// A protocol: the runs to make and how to smooth their curves.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Preset {
    pub name: PresetName,
    /// Episodes per run.
    pub episodes: usize,
    /// Seeds per (variant, D_max): `first_seed`, `first_seed` + 1, ... (K of them).
    pub seeds: usize,
    /// The first seed (1 unless the protocol names others: protocol v8's test seeds are
    /// 101-105, its development seeds 1-3). Folders written before this field existed ran 1..K.
    #[serde(default = "default_first_seed")]
    pub first_seed: u64,
    /// D_max of Table I's static and LA runs (§V: 7).
    pub d_max: usize,
    /// D_max values of Fig. 5 (LA only; `d_max` is shared with the Table I runs).
    pub fig5_d_max: Vec<usize>,
    /// Seeds of Fig. 5's runs at the other D_max values: 1..=K (`None`: all `seeds`). Fig. 5's
    /// curve at `d_max` is Table I's LA runs, of every seed. Like `seeds`, a later call may
    /// change it (`--fig5-seeds`) on the same folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fig5_seeds: Option<usize>,
    /// Moving-average window of Fig. 4 and 5, in episodes (paper: 250 over 10K episodes).
    pub smoothing: usize,
    /// Episodes at the end over which convergence is measured (Table I: 100).
    pub convergence_window: usize,
    /// The embedded scene the runs use unless `--scene` names a file ([`SceneSpec::embedded`]).
    /// Folders written before this field existed ran the default scene.
    #[serde(default = "default_scene_name")]
    pub scene: String,
    /// The training config every run starts from (variant, D_max, seed and episodes are set
    /// per run).
    pub base: TrainConfig,
}

fn default_first_seed() -> u64 {
    1
}

fn default_scene_name() -> String {
    "nico_grasp".into()
}

/// The reproduction's scene: the author code's 60° shoulder workspace (PAPER-NOTES), calibrated
/// to §V's exploration noise (its header; the runs before `runs/reproduce-v5` used
/// `nico_grasp_author`).
const REPRODUCTION_SCENE: &str = "nico_grasp_calibrated";

impl Preset {
    pub fn get(name: PresetName) -> Self {
        match name {
            PresetName::Paper => Self::paper(),
            PresetName::Cpu => Self::cpu(),
            PresetName::Smoke => Self::smoke(),
            PresetName::State => Self::state(),
            PresetName::StateV9 => Self::state_v9(),
            PresetName::PixelsV9 => Self::pixels_v9(),
        }
    }

    /// §V: 10K episodes, 5 seeds, D_max 7, Fig. 5 with D_max ∈ {1, 2, 7, 10}, the paper's update
    /// ratios (TrainConfig's defaults), a 250-episode moving average.
    pub fn paper() -> Self {
        Self {
            name: PresetName::Paper,
            episodes: 10_000,
            seeds: 5,
            first_seed: 1,
            d_max: 7,
            fig5_d_max: vec![1, 2, 7, 10],
            fig5_seeds: None,
            smoothing: 250,
            convergence_window: 100,
            scene: REPRODUCTION_SCENE.into(),
            base: TrainConfig::default(),
        }
    }

    /// Sized for this 2-core machine with `--jobs 2`: 3 seeds, 800 episodes per run (8% of the
    /// paper's 10K), Fig. 5's D_max 1, 2 and 10 for seed 1 only (12 runs, since a3ad1a8 of
    /// 2026-12-13; a run takes 760-2,250 s here, as it grasps or holds back, and the 12 runs of
    /// `runs/reproduce-v6` took 2 h 31 min with `--jobs 2`, where all three seeds' 18 runs would
    /// take ≈ 3.6 h at the same mean; Fig. 5's curve at D_max 7 is Table I's three LA runs),
    /// the paper's update ratios (one encoder/decoder/critic update and 15 latent actor/critic
    /// updates per real transition, 10 local-model steps), and five deviations from the paper's
    /// settings:
    /// - the first 3,000 environment steps act with uniform random actions (`random_steps`).
    ///   The encoder carries no state before ~2-3K autoencoder updates, and an actor trained
    ///   on a blind critic first commits to parking the hand (Deep ICAC) or to a blind reflex
    ///   (LA) that short episodes then keep it from unlearning (docs/RESULTS.md);
    /// - no imagination in those 3,000 steps (`imagination_starts`; since 1cd4d46). In
    ///   `runs/reproduce-v5`, seed 1, LA and static imagined from the first steps, from barely
    ///   trained local models on a latent that did not yet carry state; the shared critic's
    ///   pixel loss was 3.4 against Deep ICAC's 0.75 at env step 120, and φ's spread fell to
    ///   2e-8 by step 144 in both (LA's conv3 never recovered: it parked for the rest of the
    ///   run). A probe of LA, seed 1, with the delay kept the encoder alive past step 4,000;
    /// - both replay buffers scaled with the episodes (×0.08: B_pixel 4.8K, B_latent 16K), so a
    ///   buffer holds the same share of a run as in the paper. At full size neither would ever
    ///   evict here, and the critic and actor would keep training on the latents of the first,
    ///   untrained encoder (the latents in B_latent are never re-encoded: PAPER-NOTES);
    /// - r = r_ext + 0.1·r_int instead of r_ext + r_int (Algorithm 2, line 14). Eq. 7 and 8 make
    ///   r_int ≥ 0, and scaled to [0, 1] it stays at 0.16-0.67 per step for the whole run
    ///   (measured: docs/RESULTS.md), so it acts as a living bonus: with γ = 0.99 and the 50-step
    ///   limit bootstrapped, staying clear of the glass is worth ≈ r_int / (1 − γ) ≈ 16-67,
    ///   more than a grasp (+10, terminal), and both a grasp and a topple end that stream. At
    ///   weight 0.1 it is worth ≈ 2-7;
    /// - e_max = 6 in units of φ's running per-unit variance (`e_max_units = latent-variance`,
    ///   since ca5ebec) instead of 6 in φ's own units. Our φ spreads 2-6 per unit once the
    ///   encoder carries state, so two frames lie ≈ 300-1,000 apart (squared), and with the
    ///   absolute 6 the ITM of `runs/reproduce-v5`'s la-d7-s2 had 1,722 nodes after 300
    ///   episodes (≈ 2.5 transitions per node) and 3,136 after 800; a node imagines only after
    ///   σ = 40 predictions, and LA imagined 0.00 per real step. A 300-episode probe of the same
    ///   seed with the relative e_max had 84 nodes, three quarters of the transitions fell in
    ///   nodes past σ, and it imagined 0.26 per real step; in `runs/reproduce-v6`, LA's runs
    ///   ended with 91-174 nodes and imagined 0.40-2.27 per real step in their last 100
    ///   episodes (docs/history/2026-12-13-reproducing-v.md).
    ///
    /// Smoothing scales with the episodes (250 × 800 / 10K = 20).
    pub fn cpu() -> Self {
        let mut base = TrainConfig {
            pixel_buffer: 4_800,
            latent_buffer: 16_000,
            random_steps: 3_000,
            imagination_starts: 3_000,
            intrinsic_weight: 0.1,
            ..TrainConfig::default()
        };
        base.world_model.e_max_units = EMaxUnits::LatentVariance;
        Self {
            name: PresetName::Cpu,
            episodes: 800,
            seeds: 3,
            first_seed: 1,
            d_max: 7,
            fig5_d_max: vec![1, 2, 7, 10],
            fig5_seeds: Some(1),
            smoothing: 20,
            convergence_window: 100,
            scene: REPRODUCTION_SCENE.into(),
            base,
        }
    }

    /// Plumbing in about a minute: 4 episodes, 2 seeds, small buffers and batches, few updates.
    pub fn smoke() -> Self {
        let mut base = TrainConfig {
            envs: 4,
            batch: 16,
            pixel_buffer: 2_000,
            latent_buffer: 8_000,
            ae_updates_per_transition: 0.1,
            latent_updates_per_transition: 1.0,
            learning_starts: 32,
            checkpoint_every: 2,
            eval_every: 2,
            eval_episodes: 4,
            ..TrainConfig::default()
        };
        base.world_model.train_steps = 2;
        Self {
            name: PresetName::Smoke,
            episodes: 4,
            seeds: 2,
            first_seed: 1,
            d_max: 7,
            fig5_d_max: vec![1, 7],
            fig5_seeds: None,
            smoothing: 2,
            convergence_window: 2,
            scene: REPRODUCTION_SCENE.into(),
            base,
        }
    }

    /// §V's protocol from the state (issue 35; protocol v8, docs/protocol-v8.md): 10K episodes,
    /// test seeds 101-105, the three variants at D_max 7 and Fig. 5's D_max 1, 2 and 10 for
    /// every seed, a 250-episode moving average, as [`Preset::paper`]; the config is
    /// [`state_config`]'s, fixed on the development seeds before any test run.
    pub fn state() -> Self {
        Self {
            name: PresetName::State,
            first_seed: 101,
            base: state_config(),
            ..Self::paper()
        }
    }

    /// Protocol v9 (docs/protocol-v9.md, fixed after protocol v8's first test-seed runs): v8's
    /// runs and config ([`Preset::state`]) with [`STATE_V9_SUPPORT`]. Its `none` runs are v8's
    /// bit for bit (no imagination, nothing for the rule to act on).
    pub fn state_v9() -> Self {
        let mut p = Self::state();
        p.name = PresetName::StateV9;
        p.base.world_model.imagined_support = STATE_V9_SUPPORT;
        p
    }

    /// Protocol v9 from pixels (docs/protocol-pixels-v9.md; issue 37, part 3): Table I's three
    /// variants at D_max 7 on v8's test seeds 101-105, 2,000 episodes each (the length;
    /// §V: 10K), no Fig. 5 runs, a 50-episode moving average (§V's 250 over 10K, scaled as the
    /// `cpu` preset's), and [`pixels_v9_config`], fixed on the development seeds before any test
    /// run.
    pub fn pixels_v9() -> Self {
        Self {
            name: PresetName::PixelsV9,
            episodes: 2_000,
            fig5_d_max: vec![7],
            smoothing: 50,
            base: pixels_v9_config(),
            ..Self::state()
        }
    }

    /// Every run of the protocol: Table I's three variants at `d_max` for every seed, seed by
    /// seed, then Fig. 5's other D_max values for LA, for seeds 1..=`fig5_seeds`. A
    /// reproduction stopped part way has whole seeds of Table I first.
    pub fn runs(&self) -> Vec<RunSpec> {
        let first = self.first_seed;
        let seeds = first..first + self.seeds as u64;
        let table1 = seeds.clone().flat_map(|seed| {
            [
                ImaginationKind::None,
                ImaginationKind::Static,
                ImaginationKind::La,
            ]
            .map(|variant| RunSpec {
                variant,
                d_max: self.d_max,
                seed,
            })
        });
        let fig5_seeds =
            first..first + self.fig5_seeds.unwrap_or(self.seeds).min(self.seeds) as u64;
        let fig5 = fig5_seeds.flat_map(|seed| {
            self.fig5_d_max
                .iter()
                .filter(|&&d| d != self.d_max)
                .map(move |&d_max| RunSpec {
                    variant: ImaginationKind::La,
                    d_max,
                    seed,
                })
        });
        table1.chain(fig5).collect()
    }

    /// The preset with `--seeds` and `--fig5-seeds` applied (each at least 1; Fig. 5's at most the
    /// seed count).
    pub fn with_seeds(mut self, seeds: Option<usize>, fig5_seeds: Option<usize>) -> Result<Self> {
        if let Some(k) = seeds {
            anyhow::ensure!(k >= 1, "--seeds must be at least 1");
            self.seeds = k;
        }
        if let Some(k) = fig5_seeds {
            anyhow::ensure!(
                (1..=self.seeds).contains(&k),
                "--fig5-seeds {k} must be between 1 and the seed count {}",
                self.seeds
            );
            self.fig5_seeds = Some(k);
        }
        Ok(self)
    }

    /// Whether `other` is this protocol, its seed counts aside: more seeds extend a
    /// reproduction, fewer leave the finished runs of the others in place.
    pub fn same_protocol(&self, other: &Preset) -> bool {
        Preset {
            seeds: other.seeds,
            fig5_seeds: other.fig5_seeds,
            ..self.clone()
        } == *other
    }

    /// What a report of this protocol's runs takes from it.
    pub fn protocol(&self) -> crate::report::Protocol {
        crate::report::Protocol {
            d_max: self.d_max,
            smoothing: self.smoothing,
            convergence_window: self.convergence_window,
        }
    }

    /// The protocol of a report into `out` of the runs under `dirs`: the first `preset.toml`
    /// found in `out`, then in `dirs` (what `reproduce` saved), else the paper preset's (said
    /// on stderr).
    pub fn of_report(dirs: &[std::path::PathBuf], out: &Path) -> Result<Self> {
        let found = std::iter::once(out)
            .chain(dirs.iter().map(std::path::PathBuf::as_path))
            .map(|d| d.join("preset.toml"))
            .find(|p| p.exists());
        Ok(match found {
            Some(p) => {
                let text = std::fs::read_to_string(&p)
                    .with_context(|| format!("cannot read {}", p.display()))?;
                toml::from_str(&text).with_context(|| format!("invalid {}", p.display()))?
            }
            None => {
                eprintln!(
                    "report: no preset.toml in the folders; smoothing and D_max of the paper preset"
                );
                Self::paper()
            }
        })
    }

    /// Episodes of each run's held-out evaluation in the report (issue 18): 200 placements, a
    /// few for the plumbing preset.
    pub fn held_out_episodes(&self) -> usize {
        match self.name {
            PresetName::Smoke => 4,
            _ => crate::report::HELD_OUT_EPISODES,
        }
    }

    /// The config of one run.
    pub fn config(&self, r: &RunSpec) -> TrainConfig {
        let mut c = self.base.clone();
        c.variant = r.variant;
        c.seed = r.seed;
        c.episodes = self.episodes;
        c.world_model.d_max = r.d_max;
        c
    }
}

/// The config of protocol v8's state runs ([`Preset::state`]; docs/protocol-v8.md gives each
/// value that differs from the paper and the development-seed probes behind it):
/// - `observation = "state"` with the time t / T in φ, and the 50-step limit terminal for the
///   critic (`time_limit`): the state determines the return, so no value is bootstrapped
///   past the end of the task;
/// - e_max = 0.05 on the squared distance in the state's unit-range space (the paper's 6.0 is
///   in its latent's units; in this space a 20° shoulder step is ≈ 0.25);
/// - 5,000 environment steps of uniform random actions first (`random_steps`; CleanRL's SAC):
///   without them no development probe met a grasp before its actor learnt to avoid the glass;
/// - r_int centred on its running mean over 1,000 real transitions (`intrinsic_centering`):
///   Eq. 7-8's r_int ≥ 0 is otherwise a bonus for every step alive;
/// - both replay buffers at 2,000 transitions (§V: 60K and 200K). CACLA is on-policy (van
///   Hasselt & Wiering 2007): with the paper's buffers the critic learns the value of the
///   random phase's behaviour, which topples near the glass, and every development probe
///   parked at the start; at 2,000 every seed found the grasp (greedy success up to 92%),
///   though none held it (docs/protocol-v8.md);
/// - the rest as the paper (§V), TrainConfig's defaults.
pub fn state_config() -> TrainConfig {
    let mut c = TrainConfig {
        observation: crate::config::Observation::State,
        state_time: true,
        time_limit: crate::config::TimeLimit::Terminal,
        random_steps: 5_000,
        intrinsic_centering: 1_000,
        pixel_buffer: 2_000,
        latent_buffer: 2_000,
        ..TrainConfig::default()
    };
    c.world_model.e_max = STATE_E_MAX;
    c
}

/// e_max of the state observation's space ([`state_config`]).
pub const STATE_E_MAX: f32 = 0.05;

/// Protocol v9's `world_model.imagined_support`: an imagined φ̂ that the ITM would give a node
/// of its own (further than e_max from every node) is outside the real states' support.
pub const STATE_V9_SUPPORT: f32 = 1.0;

/// The config of protocol v9 from pixels ([`Preset::pixels_v9`]; docs/protocol-pixels-v9.md):
/// protocol v9's ([`state_config`] with [`STATE_V9_SUPPORT`]) where a frame allows it, which is
/// the development runs' `docs/probes-pixels-v9/configs/x0-v9.toml` (a test says so):
/// - `observation = "pixels"` (the default), and the 50-step limit bootstrapped
///   (`time_limit`): a frame does not show t, so the state's `terminal` reading has nothing to
///   stand on;
/// - φ's encoder waits [`PIXELS_ENCODER_DELAY`] Eq. 5 updates for its decoder
///   (`cacla.encoder_delay`, issue 37 part 1);
/// - e_max = 6 in units of φ's running per-unit variance (the `cpu` preset's reading of §V's
///   6.0): the state's absolute 0.05 is in the state's unit range;
/// - v8's `random_steps`, `intrinsic_centering` and 2,000-transition buffers, and v9's
///   `imagined_support`, as [`Preset::state_v9`]'s config, from which this one is made.
pub fn pixels_v9_config() -> TrainConfig {
    let paper = TrainConfig::default();
    let mut c = TrainConfig {
        observation: paper.observation,
        state_time: paper.state_time,
        time_limit: crate::config::TimeLimit::Bootstrap,
        ..Preset::state_v9().base
    };
    c.cacla.encoder_delay = PIXELS_ENCODER_DELAY;
    c.world_model.e_max = paper.world_model.e_max;
    c.world_model.e_max_units = EMaxUnits::LatentVariance;
    c
}

/// `cacla.encoder_delay` of the pixel protocol: with it no seed of 20 fell below 12 live units
/// of φ in the first 500 Eq. 5 updates (`examples/latent_probe`; docs/RESULTS.md, issue 37).
pub const PIXELS_ENCODER_DELAY: u32 = 100;

/// One training run of a protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RunSpec {
    pub variant: ImaginationKind,
    pub d_max: usize,
    pub seed: u64,
}

impl RunSpec {
    /// Its directory name, e.g. `la-d7-s2`.
    pub fn name(&self) -> String {
        format!("{}-d{}-s{}", self.variant.name(), self.d_max, self.seed)
    }
}

/// One shard of a sweep: shard `index` of `count` (0-based) runs the runs whose position `i`
/// in [`Preset::runs`]' order has `i % count == index` (round robin, so every shard gets a mix
/// of Table I's and Fig. 5's runs, and K shards cover every run exactly once).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// `I/K`, e.g. `0/3`.
    pub fn parse(text: &str) -> Result<Self> {
        let bad = || anyhow::anyhow!("--shard {text:?} is not I/K with 0 <= I < K (e.g. 0/3)");
        let (i, k) = text.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            k.trim().parse().map_err(|_| bad())?,
        );
        Self::new(index, count).map_err(|_| bad())
    }

    fn new(index: usize, count: usize) -> Result<Self> {
        anyhow::ensure!(
            count >= 1 && index < count,
            "shard {index} of {count} does not exist (0 <= I < K)"
        );
        Ok(Self { index, count })
    }

    /// The shard a Slurm array task is: `SLURM_ARRAY_TASK_ID` of `SLURM_ARRAY_TASK_COUNT`
    /// tasks, or of `SLURM_ARRAY_TASK_MAX − SLURM_ARRAY_TASK_MIN + 1` counted from the minimum
    /// (arrays such as `--array=1-12`). `None` outside an array job.
    pub fn from_slurm(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>> {
        let get = |name: &str| -> Result<Option<usize>> {
            var(name)
                .map(|v| {
                    v.trim()
                        .parse()
                        .with_context(|| format!("{name} = {v:?} is not a number"))
                })
                .transpose()
        };
        let Some(id) = get("SLURM_ARRAY_TASK_ID")? else {
            return Ok(None);
        };
        let (min, max, count) = (
            get("SLURM_ARRAY_TASK_MIN")?,
            get("SLURM_ARRAY_TASK_MAX")?,
            get("SLURM_ARRAY_TASK_COUNT")?,
        );
        let shard = match (min, max, count) {
            (Some(min), Some(max), _) if max >= min && id >= min => {
                Self::new(id - min, max - min + 1)
            }
            (_, _, Some(count)) => Self::new(id, count),
            _ => anyhow::bail!(
                "SLURM_ARRAY_TASK_ID = {id}, but neither SLURM_ARRAY_TASK_COUNT nor \
                 SLURM_ARRAY_TASK_MIN/MAX say how many tasks the array has"
            ),
        }
        .context("the Slurm array's task")?;
        Ok(Some(shard))
    }

    /// Whether the run at position `i` of [`Preset::runs`] is this shard's.
    pub fn owns(&self, i: usize) -> bool {
        i % self.count == self.index
    }
}

/// How `reproduce` runs.
#[derive(Clone, Debug)]
pub struct ReproduceOptions {
    /// Runs at once.
    pub jobs: usize,
    /// Print a line as each run starts and ends.
    pub verbose: bool,
    /// Only this shard's runs, and no report (`lagrasp report` merges the shards afterwards).
    pub shard: Option<Shard>,
}

/// What a `reproduce` call did.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReproduceSummary {
    pub runs: usize,
    /// Finished before this call (not redone).
    pub skipped: usize,
    /// Continued from a checkpoint.
    pub resumed: usize,
    pub started: usize,
    /// Left to another process that held them (a second `reproduce` on the same folder).
    pub busy: usize,
    pub wall_s: f64,
    /// What the report wrote into `out` (none for a shard, or while another process still runs
    /// some of the runs).
    pub report_files: Vec<&'static str>,
}

/// Whether a saved `preset.toml` holds `preset`. Compared as parsed, so a config field added
/// since the file was written (and read as its default) does not stop a sweep's later shards.
fn saved_preset_is(text: &str, preset: &Preset) -> Result<bool> {
    let old: Preset = toml::from_str(text)?;
    Ok(toml::to_string(&old)? == toml::to_string(preset)?)
}

/// Runs (or finishes) every run of `preset` under `out`, `opts.jobs` at a time, then writes the
/// report. The preset and the scene are saved as `out/preset.toml` and `out/scene.toml`; a later
/// call on the same `out` must name the same preset (its seed counts excepted: see
/// [`Preset::with_seeds`]) and scene.
pub fn reproduce(
    preset: Preset,
    scene: &SceneSpec,
    device: &ComputeDevice,
    out: &Path,
    opts: &ReproduceOptions,
) -> Result<ReproduceSummary> {
    std::fs::create_dir_all(out.join("runs"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let saved = out.join("preset.toml");
    if saved.exists() {
        let text = std::fs::read_to_string(&saved)
            .with_context(|| format!("cannot read {}", saved.display()))?;
        let old: Preset =
            toml::from_str(&text).with_context(|| format!("invalid {}", saved.display()))?;
        anyhow::ensure!(
            old.same_protocol(&preset),
            "{} holds runs of another protocol (the {} preset, {} episodes, as saved in \
             preset.toml); this call asks for {} ({} episodes) or changed its settings: use \
             another --out",
            out.display(),
            old.name.name(),
            old.episodes,
            preset.name.name(),
            preset.episodes
        );
    }
    let saved_scene = out.join(crate::run_dir::SCENE_FILE);
    scene.ensure_saved_matches(
        &saved_scene,
        out,
        "pass that file as --scene, or use another --out",
    )?;
    let preset_text = toml::to_string(&preset)?;
    match opts.shard {
        // One writer: the first shard to get here creates each file (never replaced), and every
        // other checks it against its own (the checks above compared the protocol and scene).
        Some(_) => {
            if !crate::checkpoint::write_new(&saved, preset_text.as_bytes())? {
                let text = std::fs::read_to_string(&saved)
                    .with_context(|| format!("cannot read {}", saved.display()))?;
                anyhow::ensure!(
                    saved_preset_is(&text, &preset)
                        .with_context(|| format!("invalid {}", saved.display()))?,
                    "{} was written for other seed counts (--seeds, --fig5-seeds) than this \
                     shard's: every shard of a sweep must be given the same ones",
                    saved.display()
                );
            }
            crate::checkpoint::write_new(&saved_scene, toml::to_string(scene)?.as_bytes())?;
            scene.ensure_saved_matches(&saved_scene, out, "give every shard the same --scene")?;
        }
        None => {
            crate::checkpoint::write_atomic(&saved, preset_text.as_bytes())?;
            scene.save(&saved_scene)?;
        }
    }

    let t0 = std::time::Instant::now();
    let specs: Vec<RunSpec> = preset
        .runs()
        .into_iter()
        .enumerate()
        .filter(|(i, _)| opts.shard.is_none_or(|sh| sh.owns(*i)))
        .map(|(_, r)| r)
        .collect();
    // The cores divided among the jobs: each run's VecEnv gets `cores / J` threads (at least
    // 1; J = the jobs that run at once), unless the preset's config sets `threads`. The learner
    // and the local models of every job share the process's one rayon pool of all cores (and,
    // on `--device gpu`, the one GPU device). E.g. 16 cores and 8 jobs: 2 VecEnv threads each.
    let jobs = opts.jobs.max(1).min(specs.len().max(1));
    let threads = job_threads(preset.base.threads, jobs);
    let next = AtomicUsize::new(0);
    let summary = Mutex::new(ReproduceSummary {
        runs: specs.len(),
        ..Default::default()
    });
    let first_error: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..jobs.min(specs.len()) {
            s.spawn(|| loop {
                if first_error.lock().map(|e| e.is_some()).unwrap_or(true) {
                    return;
                }
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(spec) = specs.get(i) else { return };
                let dir = out.join("runs").join(spec.name());
                let r = run_one(&preset, spec, scene, device, &dir, opts.verbose, threads);
                match r {
                    Ok(what) => {
                        if let Ok(mut s) = summary.lock() {
                            match what {
                                Outcome::Skipped => s.skipped += 1,
                                Outcome::Resumed => s.resumed += 1,
                                Outcome::Started => s.started += 1,
                                Outcome::Busy => s.busy += 1,
                            }
                        }
                    }
                    Err(e) => {
                        if let Ok(mut f) = first_error.lock() {
                            f.get_or_insert(e.context(format!("run {}", dir.display())));
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().unwrap_or(None) {
        return Err(e);
    }
    // A shard leaves the report to one `lagrasp report` after every shard (two shards must not
    // write the same table).
    let mut s = summary.into_inner().unwrap_or_default();
    // Nor does a call that left runs to another process while they still run: the last call to
    // finish, which finds every run done, writes it.
    let all_done = preset
        .runs()
        .iter()
        .all(|r| out.join("runs").join(r.name()).join(DONE_FILE).exists());
    if opts.shard.is_none() && all_done {
        let r = crate::report::report(
            &[out.to_path_buf()],
            out,
            &preset.protocol(),
            preset.held_out_episodes(),
        )?;
        s.report_files = r.files;
    }
    s.wall_s = t0.elapsed().as_secs_f64();
    Ok(s)
}

/// The rate a plan assumes where `out` has no finished run to measure one from: environment
/// steps/s per run from pixels, measured on this project's 2-core machine with two runs at a
/// time: the mean of the first 9 finished runs of `docs/reproduce-pixels-v9` (19.6-28.7, the
/// Zen 5 with AVX-512, 2026-12-25). It was 5.9 from `docs/reproduce-cpu-v7` (a Zen 3 without
/// AVX-512, before the learner's AVX-512 kernels): the figure is the machine's.
pub const PLAN_STEPS_PER_S: f64 = 22.5;
/// Environment steps per episode a plan assumes without a finished run (the same 9 runs:
/// 11.5-39.7; the 50-step limit bounds it).
pub const PLAN_STEPS_PER_EPISODE: f64 = 26.6;
/// [`PLAN_STEPS_PER_S`] for a preset of `observation = "state"`: the mean of the 11 finished
/// runs of `docs/reproduce-state-v8` (96-280 env steps/s, two to four runs at a time on 2 cores).
pub const PLAN_STATE_STEPS_PER_S: f64 = 163.0;
/// [`PLAN_STEPS_PER_EPISODE`] for a state preset (the same runs: 5.5-21.9).
pub const PLAN_STATE_STEPS_PER_EPISODE: f64 = 13.6;

/// One run of a plan (`reproduce --plan`).
#[derive(Clone, Debug, Serialize)]
pub struct PlannedRun {
    pub name: String,
    pub shard: usize,
    /// `done`, `partial` (a checkpoint) or `new`.
    pub state: &'static str,
    /// Episodes already logged (`metrics.csv`).
    pub episodes_done: usize,
    /// The estimated seconds left.
    pub est_s: f64,
}

/// What `reproduce` would do with `preset` in `out` as `shards` shards, without doing it: each
/// run with its shard, its state and the seconds it still needs at the rate measured from
/// `out`'s finished runs (their mean env steps/s and steps per episode), or at
/// [`PLAN_STEPS_PER_S`] and [`PLAN_STEPS_PER_EPISODE`] without any. Returns the runs and the
/// rate used, with where it came from.
pub fn plan(
    preset: &Preset,
    out: &Path,
    shards: usize,
) -> Result<(Vec<PlannedRun>, f64, f64, String)> {
    anyhow::ensure!(shards >= 1, "--plan needs at least 1 shard");
    let runs = preset.runs();
    let (mut rates, mut lengths) = (Vec::new(), Vec::new());
    for r in &runs {
        let done = out.join("runs").join(r.name()).join(DONE_FILE);
        if let Ok(text) = std::fs::read_to_string(&done) {
            let s: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("invalid {}", done.display()))?;
            if let (Some(rate), Some(steps), Some(eps)) = (
                s["env_steps_per_s"].as_f64(),
                s["env_steps"].as_f64(),
                s["episodes"].as_f64(),
            ) {
                if rate > 0.0 && eps > 0.0 {
                    rates.push(rate);
                    lengths.push(steps / eps);
                }
            }
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let state = preset.base.observation == crate::config::Observation::State;
    let (rate, length, source) = if rates.is_empty() && state {
        (
            PLAN_STATE_STEPS_PER_S,
            PLAN_STATE_STEPS_PER_EPISODE,
            "no finished run in the folder: the rate of protocol v8's state runs on this \
             project's 2-core machine"
                .to_string(),
        )
    } else if rates.is_empty() {
        (
            PLAN_STEPS_PER_S,
            PLAN_STEPS_PER_EPISODE,
            "no finished run in the folder: the rate measured on this project's 2-core machine, \
             two runs at a time"
                .to_string(),
        )
    } else {
        (
            mean(&rates),
            mean(&lengths),
            format!("the mean of the folder's {} finished runs", rates.len()),
        )
    };
    let planned = runs
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let dir = out.join("runs").join(r.name());
            let logged = std::fs::read_to_string(dir.join("metrics.csv"))
                .map(|t| t.lines().skip(1).filter(|l| !l.is_empty()).count())
                .unwrap_or(0);
            let (state, episodes_done) = if dir.join(DONE_FILE).exists() {
                ("done", preset.episodes)
            } else if dir.join(CHECKPOINT_FILE).exists() {
                ("partial", logged.min(preset.episodes))
            } else {
                ("new", 0)
            };
            let left = (preset.episodes - episodes_done) as f64;
            PlannedRun {
                name: r.name(),
                shard: i % shards,
                state,
                episodes_done,
                est_s: left * length / rate,
            }
        })
        .collect();
    Ok((planned, rate, length, source))
}

enum Outcome {
    Skipped,
    Resumed,
    Started,
    /// Another process held the run's directory.
    Busy,
}

/// The animated GIF of a finished run's final mean action: one episode on the first glass
/// placement of the held-out master seed ([`crate::report::HELD_OUT_SEED`]), from frames only,
/// bordered green on a grasp and red on a topple.
pub const EPISODE_GIF: &str = "episode.gif";

fn write_episode_gif(scene: &SceneSpec, dir: &Path) -> Result<()> {
    let cpu = ComputeDevice::Cpu;
    let spec = format!("checkpoint:{}", dir.display());
    let seed = crate::report::HELD_OUT_SEED;
    let mut policy = crate::eval::EvalPolicy::parse(&spec, 1, seed, scene, &cpu)?;
    let mut renderer = crate::render::Renderer::new(&cpu, scene)?;
    let (frames, rewards, _) =
        crate::eval::record_episode(scene, &mut policy, seed, &mut renderer)?;
    crate::render::save_episode_gif(&frames, &rewards, 4, &dir.join(EPISODE_GIF))
}

/// The VecEnv threads of each of `jobs` runs at once: `configured` if the preset's config sets
/// it (non-zero), else this machine's cores divided among the jobs, at least 1.
pub fn job_threads(configured: usize, jobs: usize) -> Option<usize> {
    (configured == 0).then(|| (crate::sim::threads_or_all(0) / jobs.max(1)).max(1))
}

fn run_one(
    preset: &Preset,
    spec: &RunSpec,
    scene: &SceneSpec,
    device: &ComputeDevice,
    dir: &Path,
    verbose: bool,
    threads: Option<usize>,
) -> Result<Outcome> {
    let finished = |dir: &Path| -> Result<Option<Outcome>> {
        if !dir.join(DONE_FILE).exists() {
            return Ok(None);
        }
        if !dir.join(EPISODE_GIF).exists() {
            write_episode_gif(scene, dir)?;
        }
        Ok(Some(Outcome::Skipped))
    };
    // A finished run is skipped without its lock (a folder of finished runs, as committed, gets
    // no lock files).
    if let Some(o) = finished(dir)? {
        return Ok(o);
    }
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create the run directory {}", dir.display()))?;
    // Held until done.json is written, so a second `reproduce` on the folder never takes a run
    // this one is finishing.
    let _lock = match crate::run_dir::lock_run_dir(dir) {
        Ok(l) => l,
        // Another process (a second `reproduce` on the same folder) runs it: left to it.
        Err(e) if e.downcast_ref::<crate::run_dir::RunDirBusy>().is_some() => {
            eprintln!(
                "reproduce: {} is being run by another process; left to it",
                spec.name()
            );
            return Ok(Outcome::Busy);
        }
        Err(e) => return Err(e),
    };
    // Another process may have finished it since the check above.
    if let Some(o) = finished(dir)? {
        return Ok(o);
    }
    let resume = dir.join(CHECKPOINT_FILE).exists();
    if verbose {
        eprintln!(
            "reproduce: {} {}",
            if resume { "resuming" } else { "starting" },
            spec.name()
        );
    }
    let cfg = preset.config(spec);
    let opts = RunOptions {
        progress: false,
        resume,
        overwrite: false,
        halt_after_checkpoint: None,
        threads,
    };
    let summary = crate::train::run_locked(cfg, scene, device, dir, &opts)?;
    write_episode_gif(scene, dir)?;
    crate::checkpoint::write_atomic(
        dir.join(DONE_FILE),
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    // Its lock file goes while it is still held, so a finished run keeps none: a process that
    // opened it before finds it held and leaves the run, one after finds done.json first.
    crate::checkpoint::remove_if_exists(dir.join(crate::run_dir::LOCK_FILE))?;
    if verbose {
        let greedy = summary.greedy_success_rate.map_or(String::new(), |g| {
            format!(", mean action {:.0}% success", 100.0 * g)
        });
        eprintln!(
            "reproduce: finished {} ({} episodes, mean return {:.3}{greedy}, {:.0} s)",
            spec.name(),
            summary.episodes,
            summary.mean_ext_return,
            summary.wall_s
        );
    }
    Ok(if resume {
        Outcome::Resumed
    } else {
        Outcome::Started
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_saved_preset_without_a_newer_field_is_the_same_preset() {
        let preset = Preset::smoke();
        let text = toml::to_string(&preset).unwrap();
        assert!(saved_preset_is(&text, &preset).unwrap());
        // As a preset.toml written before `latent_live_floor` existed reads.
        let older: String = text
            .lines()
            .filter(|l| !l.starts_with("latent_live_floor"))
            .map(|l| format!("{l}\n"))
            .collect();
        assert_ne!(older, text, "the field is in the text");
        assert!(saved_preset_is(&older, &preset).unwrap());
        let other = preset
            .clone()
            .with_seeds(Some(preset.seeds + 1), None)
            .unwrap();
        assert!(!saved_preset_is(&text, &other).unwrap());
        assert!(saved_preset_is("episodes = \"many\"", &preset).is_err());
    }

    #[test]
    fn k_shards_cover_every_run_exactly_once() {
        let runs = Preset::paper().runs().len();
        for k in 1..=7 {
            let mut owners = vec![0; runs];
            for index in 0..k {
                let sh = Shard::new(index, k).unwrap();
                (0..runs)
                    .filter(|&i| sh.owns(i))
                    .for_each(|i| owners[i] += 1);
            }
            assert!(owners.iter().all(|&n| n == 1), "{k} shards: {owners:?}");
        }
        assert_eq!(Shard::parse(" 2/3").unwrap(), Shard { index: 2, count: 3 });
        for bad in ["3/3", "1", "a/2", "0/0", "-1/2"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_slurm_array_task_is_its_shard() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| pairs.iter().find(|p| p.0 == k).map(|p| p.1.to_string())
        };
        assert_eq!(Shard::from_slurm(env(&[])).unwrap(), None);
        let count = env(&[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_COUNT", "5"),
        ]);
        assert_eq!(
            Shard::from_slurm(count).unwrap(),
            Some(Shard { index: 4, count: 5 })
        );
        // --array=1-12: task 1 is shard 0 of 12.
        let range = env(&[
            ("SLURM_ARRAY_TASK_ID", "1"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_MAX", "12"),
            ("SLURM_ARRAY_TASK_COUNT", "12"),
        ]);
        assert_eq!(
            Shard::from_slurm(range).unwrap(),
            Some(Shard {
                index: 0,
                count: 12
            })
        );
        assert!(Shard::from_slurm(env(&[("SLURM_ARRAY_TASK_ID", "1")])).is_err());
        assert!(Shard::from_slurm(env(&[
            ("SLURM_ARRAY_TASK_ID", "x"),
            ("SLURM_ARRAY_TASK_COUNT", "2")
        ]))
        .is_err());
    }

    #[test]
    fn presets_list_table1_then_fig5_runs() {
        let p = Preset::paper();
        let runs = p.runs();
        // 3 variants × 5 seeds + LA at D_max 1, 2, 10 × 5 seeds.
        assert_eq!(runs.len(), 15 + 15);
        assert_eq!(runs[0].name(), "none-d7-s1");
        assert!(runs.iter().any(|r| r.name() == "la-d10-s5"));
        let c = p.config(&runs[29]);
        assert_eq!((c.episodes, c.world_model.d_max, c.seed), (10_000, 10, 5));
        assert_eq!(runs[1].name(), "static-d7-s1");
        // Whole seeds of Table I first, then Fig. 5's runs.
        assert_eq!(runs[3].name(), "none-d7-s2");
        assert_eq!(runs[14].name(), "la-d7-s5");
        assert_eq!(runs[15].name(), "la-d1-s1");
        for p in [
            Preset::paper(),
            Preset::cpu(),
            Preset::smoke(),
            Preset::state(),
        ] {
            for r in p.runs() {
                p.config(&r).validate().unwrap();
            }
        }
    }

    /// The state preset runs protocol v8's test seeds 101-105 only (docs/protocol-v8.md): 15
    /// Table I runs, then Fig. 5's D_max 1, 2 and 10 for every seed; its config is the state
    /// mode's, and a preset saved before `first_seed` existed reads as seeds from 1.
    #[test]
    fn the_state_preset_runs_the_test_seeds_of_protocol_v8() {
        let p = Preset::state();
        let runs = p.runs();
        assert_eq!(runs.len(), 15 + 15);
        let seeds: std::collections::BTreeSet<u64> = runs.iter().map(|r| r.seed).collect();
        assert_eq!(seeds, (101..=105).collect());
        assert_eq!(runs[0].name(), "none-d7-s101");
        assert_eq!(runs[14].name(), "la-d7-s105");
        let c = p.config(&runs[0]);
        assert_eq!(c.observation, crate::config::Observation::State);
        assert_eq!((c.episodes, c.seed), (10_000, 101));
        let mut old = toml::to_string(&Preset::cpu()).unwrap();
        old = old.replace("first_seed = 1\n", "");
        assert!(!old.contains("first_seed"));
        let back: Preset = toml::from_str(&old).unwrap();
        assert_eq!(back, Preset::cpu());
    }

    /// Without a finished run, a plan assumes the rate of the preset's observation mode.
    #[test]
    fn a_plan_without_finished_runs_assumes_its_modes_rate() {
        let out = std::env::temp_dir().join(format!("lagrasp-plan-{}", std::process::id()));
        let (_, rate, length, _) = plan(&Preset::state(), &out, 1).unwrap();
        assert_eq!(
            (rate, length),
            (PLAN_STATE_STEPS_PER_S, PLAN_STATE_STEPS_PER_EPISODE)
        );
        let (_, rate, _, _) = plan(&Preset::cpu(), &out, 1).unwrap();
        assert_eq!(rate, PLAN_STEPS_PER_S);
    }

    /// Protocol v9 differs from v8 in `imagined_support` alone, and is saved and read back
    /// under its own name.
    #[test]
    fn the_state_v9_preset_is_v8_with_imagination_kept_in_the_support() {
        let (v8, v9) = (Preset::state(), Preset::state_v9());
        assert_eq!(v9.runs(), v8.runs());
        let mut base = v9.base.clone();
        assert_eq!(base.world_model.imagined_support, 1.0);
        base.world_model.imagined_support = v8.base.world_model.imagined_support;
        assert_eq!(base, v8.base);
        assert_eq!(v9.name.name(), "state-v9");
        let back: Preset = toml::from_str(&toml::to_string(&v9).unwrap()).unwrap();
        assert_eq!(back, v9);
        assert!(!v9.same_protocol(&v8));
    }

    /// The pixel protocol's runs are Table I's 15 on the test seeds, and its config is the
    /// development runs' file, 2,000 episodes and all.
    #[test]
    fn the_pixels_v9_preset_runs_the_development_config_on_the_test_seeds() {
        let p = Preset::pixels_v9();
        let names: Vec<_> = p.runs().iter().map(|r| r.name()).collect();
        assert_eq!(names.len(), 15);
        assert_eq!(names[..3], ["none-d7-s101", "static-d7-s101", "la-d7-s101"]);
        assert_eq!(names[14], "la-d7-s105");
        let dev: TrainConfig =
            toml::from_str(include_str!("../docs/probes-pixels-v9/configs/x0-v9.toml")).unwrap();
        let run = p.config(&p.runs()[2]);
        assert_eq!(
            TrainConfig {
                seed: dev.seed,
                variant: dev.variant,
                ..run
            },
            dev
        );
        assert_eq!(p.name.name(), "pixels-v9");
        let back: Preset = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }

    /// `--fig5-seeds K` keeps Table I's seeds and runs Fig. 5's other D_max values for seeds
    /// 1..=K only; a preset saved without the field reads as "all seeds".
    #[test]
    fn fig5_seeds_limits_only_fig5s_extra_runs() {
        let names = |p: &Preset| p.runs().iter().map(|r| r.name()).collect::<Vec<_>>();
        let all = Preset {
            fig5_seeds: None,
            ..Preset::cpu()
        };
        assert_eq!(all.runs().len(), 9 + 9);
        assert_eq!(Preset::cpu().runs().len(), 9 + 3);
        let one = Preset::cpu().with_seeds(None, Some(1)).unwrap();
        assert_eq!(one, Preset::cpu());
        assert_eq!(names(&one)[..9], names(&all)[..9]);
        assert_eq!(names(&one)[9..], ["la-d1-s1", "la-d2-s1", "la-d10-s1"]);
        let more = Preset::cpu().with_seeds(Some(5), Some(2)).unwrap();
        assert_eq!(more.runs().len(), 15 + 6);
        assert!(Preset::cpu().with_seeds(None, Some(4)).is_err());
        assert!(Preset::cpu().with_seeds(None, Some(0)).is_err());
        assert!(Preset::cpu().with_seeds(Some(0), None).is_err());
        // Saved and read back: the field is absent when `None`, and an absent field is `None`.
        let text = toml::to_string(&all).unwrap();
        assert!(!text.contains("fig5_seeds"), "{text}");
        assert_eq!(toml::from_str::<Preset>(&text).unwrap(), all);
        let text = toml::to_string(&one).unwrap();
        assert_eq!(toml::from_str::<Preset>(&text).unwrap(), one);
        // A folder started with all seeds continues with fewer, and the other way round.
        assert!(all.same_protocol(&one) && one.same_protocol(&more));
        let mut other = Preset::cpu();
        other.episodes = 700;
        assert!(!all.same_protocol(&other));
    }

    /// The paper preset keeps e_max as printed (§V: 6 in φ's units); `cpu` measures it in units of
    /// φ's variance (its doc comment says why), for every run.
    #[test]
    fn only_the_cpu_preset_measures_e_max_in_latent_variance_units() {
        let units = |p: &Preset| {
            p.runs()
                .iter()
                .map(|r| p.config(r).world_model.e_max_units)
                .collect::<Vec<_>>()
        };
        assert!(units(&Preset::paper())
            .iter()
            .all(|&u| u == EMaxUnits::Absolute));
        let cpu = Preset::cpu();
        assert!(units(&cpu).iter().all(|&u| u == EMaxUnits::LatentVariance));
        assert_eq!(cpu.base.world_model.e_max, 6.0);
    }
}
