//! The world model of Deep ICAC (§IV-A): the Instantaneous Topological Map over the latent space,
//! one local dynamics/reward model per ITM node, and the learning-progress intrinsic reward
//! (Eq. 6-8). LA-imagination (Algorithm 1), which rolls these models out, is `crate::imagination`.
//!
//! The training loop calls [`WorldModel::observe`] once per environment step for all N
//! environments; see its doc comment for the order of the work inside one call.
//!
//! Threads: nothing here owns a thread pool. The batched parts (model evaluation, training of the
//! touched nodes, nearest-node searches) use rayon's current pool, so the caller decides with
//! `pool.install(|| ...)`. Results are bit-identical whatever the thread count: every rayon task
//! computes independent outputs, and every random draw comes from a per-node or per-environment
//! RNG used in a fixed order.

pub mod bench;
pub mod gpu;
pub mod intrinsic;
pub mod itm;
pub mod latent_scale;
pub mod local_models;

use anyhow::{bail, ensure, Result};
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use crate::sim::env_seed;
use intrinsic::intrinsic_reward;
use itm::{Itm, NodeId};
use latent_scale::LatentScale;
use local_models::{LocalModels, Query, Transition, OUT};

/// dim(φ): the latent size (§V, Fig. 1: 16-D).
pub const LATENT_DIM: usize = 16;
/// dim(A): shoulder and hand (§V).
pub const ACTION_DIM: usize = 2;
/// A latent state φ.
pub type Latent = [f32; LATENT_DIM];
/// An action a in [-1, 1]^2.
pub type Action = [f32; ACTION_DIM];

/// How distances are compared with e_max (ITM node adaptation, step 3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DistanceForm {
    /// ||φ − w_n||² > e_max (the paper, §IV-A step 3).
    Squared,
    /// ||φ − w_n|| > e_max (the original ITM of Jockusch & Ritter).
    Plain,
}

/// In what units e_max is given (not in the paper: the paper's latent scale is unknown).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum EMaxUnits {
    /// e_max is a distance in φ's own units (§V: 6.0 as printed).
    Absolute,
    /// e_max is in units of v̄ = max(φ's running mean per-unit variance, `latent_variance_floor`)
    /// ([`latent_scale`]): the squared threshold is e_max·v̄ (`squared`) or e_max²·v̄ (`plain`),
    /// so the map's resolution follows the latent's spread while the encoder learns.
    LatentVariance,
}

/// The norm of each prediction error e_prd in Eq. (6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorNorm {
    /// e = ||M_n(φ, a) − φ'||² + (R_n(φ, a) − r)² (Eq. 6 as printed).
    Squared,
    /// e = ||M_n(φ, a) − φ'|| + |R_n(φ, a) − r| (the author's code, PAPER-NOTES).
    Plain,
}

/// How r_int = LP + e_per (Eq. 8) is brought to [-1, 1] (§V says only "we scale").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicScale {
    /// LP / max(<e_prd> over the window W) (in [0, 1]) + min(e_per / e_max², 1), clipped to
    /// [-1, 1] (PAPER-NOTES' suggestion; e_max² means e_max itself under `squared` distances).
    WindowMax,
    /// tanh(LP + e_per): unscaled terms squashed into [0, 1).
    Tanh,
    /// LP + e_per unscaled (an ablation: not in [-1, 1]).
    None,
}

/// What the reward model R_n learns (PAPER-NOTES: an open point).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum RewardTarget {
    /// r_ext only (the author's code). Imagined rewards are then extrinsic only.
    Ext,
    /// r_ext + r_int (Algorithm 2, lines 14-15). r_int in the target is computed from the node's
    /// LP *before* this transition's error enters it (the error needs the target first).
    Total,
}

/// How Algorithm 1 scales a node's <e_prd> to [0, 1] before the gate c < 1 − <e_prd>.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ImaginationScale {
    /// <e_t> / max(<e> over the node's last W+1 averages) (Algorithm 1, line 2, literally).
    /// Relative: a model whose error has stopped falling scores ~1 and stops imagining, however
    /// small its error.
    WindowMax,
    /// <e_t> / max(<e> over the node's whole life): the error relative to the node's worst,
    /// so a converged model keeps imagining.
    LifeMax,
}

/// What [`WorldModelConfig::train_steps`] counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelSteps {
    /// `train_steps` per real transition that reached the node (§V).
    PerTransition,
    /// `train_steps` per node touched in a lockstep (before 2026-12-15).
    PerNode,
}

/// How a new ITM node's local model starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ModelInit {
    /// Fresh Glorot-uniform weights, zero biases (Keras's Dense defaults; the paper is silent).
    Fresh,
    /// A copy of the weights of the node it is connected to (ITM step 3's n); Adam and the error
    /// statistics start fresh.
    CopyNeighbour,
}

/// The world model's settings. `Default` is the paper's values (§V) and PAPER-NOTES' suggested
/// defaults for what the paper leaves open.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelConfig {
    /// e_max: the ITM node creation threshold (§V: 6.0; §IV-A step 3).
    pub e_max: f32,
    /// Whether e_max bounds the squared distance (the paper) or the plain one (open point).
    pub e_max_distance: DistanceForm,
    /// In what units e_max is given: `absolute` (the paper) or `latent-variance` (ours; see
    /// [`EMaxUnits`] and [`latent_scale`]). Also the unit of e_per's scale in r_int (Eq. 8).
    pub e_max_units: EMaxUnits,
    /// Weight of each stimulus in φ's running variance under `latent-variance`: an exponential
    /// window of ~1/rate stimuli (ours: 1e-3, ~125 environment steps of 8 environments).
    pub latent_variance_rate: f32,
    /// The least v̄ under `latent-variance` (ours: 1.0, so the threshold is never below the
    /// `absolute` one: a collapsed or untrained encoder, whose φ barely spreads, gets the paper's
    /// map rather than a node per stimulus).
    pub latent_variance_floor: f32,
    /// σ: the number of recent prediction errors averaged into <e_prd> (Eq. 6; §V: 40).
    pub sigma: usize,
    /// W: the time window of LP_t = |<e_t> − <e_{t−W}>| (Eq. 7; §V: 20), also the window over
    /// which Algorithm 1 takes the maximum of <e_prd>.
    pub lp_window: usize,
    /// Whether Eq. (6) squares the error norms (the paper) or not (the author's code).
    pub error_norm: ErrorNorm,
    /// How r_int (Eq. 8) is scaled to [-1, 1] (§V; the how is open).
    pub intrinsic_scale: IntrinsicScale,
    /// Whether R_n learns r_ext or r_ext + r_int (open point).
    pub reward_target: RewardTarget,
    /// Hidden units of each local model (§V: 20 tanh). Fixed by the parameter layout: must be 20.
    pub hidden: usize,
    /// Adam learning rate of M_n and R_n (§V: 1e-3).
    pub learning_rate: f32,
    /// Adam β1 (Kingma & Ba's default 0.9; the paper names only Adam).
    pub adam_beta1: f32,
    /// Adam β2 (Kingma & Ba's default 0.999).
    pub adam_beta2: f32,
    /// Adam ε in m̂ / (√v̂ + ε) (Keras's default 1e-7, as the author's code used Keras).
    pub adam_epsilon: f32,
    /// Optimisation steps on M_n and R_n per timestep (§V: 10), counted as `model_steps` says.
    pub train_steps: usize,
    /// What `train_steps` is per. `per-transition` (default, §V: "10 steps per timestep" of the one
    /// robot): each real transition that reached node n gives n `train_steps` steps, so 8
    /// environments in one node give it 80 and the steps per transition do not depend on N.
    /// `per-node` (before 2026-12-15): `train_steps` per node touched in a lockstep, however many
    /// transitions reached it, so a node shared by N environments trained N times less.
    pub model_steps: ModelSteps,
    /// Minibatch of each local-model step, drawn uniformly from the node's recent transitions
    /// (not in the paper: 16).
    pub minibatch: usize,
    /// Recent transitions kept per node for its training (not in the paper: 128).
    pub buffer_size: usize,
    /// D_max: the maximum imagination depth (Algorithm 1; §V: 7).
    pub d_max: usize,
    /// σ of the actor's Gaussian around its output, used for imagined actions (§V: 0.35);
    /// the sampled action is clipped to [-1, 1] (PAPER-NOTES).
    pub actor_sigma: f32,
    /// How Algorithm 1 scales <e_prd> to [0, 1] (line 2: "by its maximum over the window W").
    /// Default `life-max`, not the literal `window-max`: read literally, a model whose error has
    /// stopped falling scores ~1 and stops imagining however accurate it is (measured on the
    /// synthetic linear task: mean depth 0.42 while the error falls, 0.09 once it has converged),
    /// which contradicts §IV-B's intent (imagine where the local model is accurate) and Fig. 5.
    /// `life-max` scales by the node's lifetime maximum, so depth rises as the error falls.
    pub imagination_scale: ImaginationScale,
    /// Whether a node with fewer than σ predictions counts as reliable for imagination (scaled
    /// error 0 when it has none yet) or unreliable (scaled error 1: no imagination until it has σ
    /// predictions). PAPER-NOTES suggests unreliable (`false`).
    pub new_node_reliable: bool,
    /// How a new node's local model starts (open point).
    pub new_model_init: ModelInit,
    /// Whether an imagined φ̂ is clamped to φ's range, φ̂ ≥ 0 (φ is a ReLU output, §V
    /// "Parameters"; M_n's output is linear and may leave it). Not in the paper. A non-finite
    /// component stays non-finite, so the rollout still ends there.
    pub clamp_imagined_latent: bool,
    /// An imagined transition whose |r̂| is at least this ends its rollout and is stored as
    /// terminal; 0: never (the paper's M_n and R_n predict no termination). Not in the paper.
    /// Here every non-zero r_ext ends the episode (§V: +10 grasped, −10 toppled, 0 otherwise)
    /// and the real latent transitions carry their terminal flag (PAPER-NOTES), so without it
    /// an imagined grasp bootstraps from γ·V(φ̂') where a real one stops, and the rollout goes
    /// on from a final frame that real transitions never continue from.
    pub imagined_terminal_reward: f32,
    /// An imagined φ̂ whose squared distance to its nearest ITM node exceeds this multiple of
    /// the ITM's insertion threshold (where a real φ would get a node of its own) lies outside
    /// the states the agent has met: unless its transition is terminal (its target does not
    /// read V(φ̂)), the step is not stored and the rollout ends, counted in
    /// `imagined_rejected`. 0: off (the paper, whose Algorithm 1 matches φ̂ to its best node at
    /// any distance). Not in the paper. Measured (protocol v8, docs/RESULTS.md): imagined φ̂
    /// past the real states' range (a tilt past toppling, a closure above 1) in non-terminal
    /// transitions, where V is an extrapolation, and the critics of the LA test runs diverged
    /// to |V| ≈ 10⁴ from returns in [−10, 10].
    pub imagined_support: f32,
}

impl Default for WorldModelConfig {
    fn default() -> Self {
        Self {
            e_max: 6.0,
            e_max_distance: DistanceForm::Squared,
            e_max_units: EMaxUnits::Absolute,
            latent_variance_rate: 1e-3,
            latent_variance_floor: 1.0,
            sigma: 40,
            lp_window: 20,
            error_norm: ErrorNorm::Squared,
            intrinsic_scale: IntrinsicScale::WindowMax,
            reward_target: RewardTarget::Ext,
            hidden: local_models::HIDDEN,
            learning_rate: 1e-3,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_epsilon: 1e-7,
            train_steps: 10,
            model_steps: ModelSteps::PerTransition,
            minibatch: 16,
            buffer_size: 128,
            d_max: 7,
            actor_sigma: 0.35,
            imagination_scale: ImaginationScale::LifeMax,
            new_node_reliable: false,
            new_model_init: ModelInit::Fresh,
            clamp_imagined_latent: true,
            // Half the terminal rewards' magnitude (§V: ±10): R_n's prediction is nearer a
            // grasp's or a topple's reward than the 0 of every other step.
            imagined_terminal_reward: 5.0,
            imagined_support: 0.0,
        }
    }
}

impl WorldModelConfig {
    /// Checks every value against its allowed range; the error names the field and the range.
    pub fn validate(&self) -> Result<()> {
        range("world_model.e_max", self.e_max as f64, 1e-6, 1e6)?;
        range(
            "world_model.latent_variance_rate",
            self.latent_variance_rate as f64,
            1e-9,
            1.0,
        )?;
        range(
            "world_model.latent_variance_floor",
            self.latent_variance_floor as f64,
            1e-9,
            1e6,
        )?;
        range("world_model.sigma", self.sigma as f64, 1.0, 100_000.0)?;
        range(
            "world_model.lp_window",
            self.lp_window as f64,
            1.0,
            100_000.0,
        )?;
        if self.hidden != local_models::HIDDEN {
            bail!(
                "field `world_model.hidden` = {} is not allowed: must be {} (§V; the parameter layout is fixed)",
                self.hidden,
                local_models::HIDDEN
            );
        }
        range(
            "world_model.learning_rate",
            self.learning_rate as f64,
            1e-9,
            1.0,
        )?;
        range_open_hi("world_model.adam_beta1", self.adam_beta1 as f64, 0.0, 1.0)?;
        range_open_hi("world_model.adam_beta2", self.adam_beta2 as f64, 0.0, 1.0)?;
        range(
            "world_model.adam_epsilon",
            self.adam_epsilon as f64,
            1e-12,
            1.0,
        )?;
        range(
            "world_model.train_steps",
            self.train_steps as f64,
            0.0,
            1000.0,
        )?;
        range("world_model.minibatch", self.minibatch as f64, 1.0, 4096.0)?;
        range(
            "world_model.buffer_size",
            self.buffer_size as f64,
            1.0,
            1_000_000.0,
        )?;
        range("world_model.d_max", self.d_max as f64, 0.0, 1000.0)?;
        range(
            "world_model.actor_sigma",
            self.actor_sigma as f64,
            0.0,
            10.0,
        )?;
        range(
            "world_model.imagined_terminal_reward",
            self.imagined_terminal_reward as f64,
            0.0,
            1e6,
        )?;
        range(
            "world_model.imagined_support",
            self.imagined_support as f64,
            0.0,
            1e6,
        )?;
        Ok(())
    }

    /// e_max as a bound on the *squared* distance, in e_max's units: e_max under `squared`,
    /// e_max² under `plain`.
    pub fn e_max_sq(&self) -> f32 {
        match self.e_max_distance {
            DistanceForm::Squared => self.e_max,
            DistanceForm::Plain => self.e_max * self.e_max,
        }
    }

    /// The node creation threshold on the squared distance, given φ's running scale: `e_max_sq`
    /// under `absolute`, `e_max_sq`·max(v̄, floor) under `latent-variance`. Also the scale of e_per
    /// (a squared distance, Eq. 8).
    pub fn threshold_sq(&self, scale: &LatentScale) -> f32 {
        match self.e_max_units {
            EMaxUnits::Absolute => self.e_max_sq(),
            EMaxUnits::LatentVariance => {
                self.e_max_sq() * scale.mean_variance().max(self.latent_variance_floor)
            }
        }
    }
}

fn range(field: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !v.is_finite() || v < lo || v > hi {
        bail!("field `{field}` = {v} is out of range: allowed [{lo}, {hi}]");
    }
    Ok(())
}

fn range_open_hi(field: &str, v: f64, lo: f64, hi: f64) -> Result<()> {
    if !v.is_finite() || v < lo || v >= hi {
        bail!("field `{field}` = {v} is out of range: allowed [{lo}, {hi})");
    }
    Ok(())
}

/// One environment step of N environments, as [`WorldModel::observe`] takes it.
pub struct StepInputs<'a> {
    /// φ_t of each environment.
    pub phi: &'a [Latent],
    /// a_t taken in each environment.
    pub action: &'a [Action],
    /// r_ext of each transition.
    pub r_ext: &'a [f32],
    /// φ_{t+1} (for a terminal transition: the encoding of its final frame).
    pub next_phi: &'a [Latent],
    /// Whether the transition ended the episode (success or topple). The paper's M_n and R_n
    /// have no termination output, so terminal transitions are learned like any other (R_n must
    /// learn their ±10); the flag is checked for length only, and imagined transitions are never
    /// terminal.
    pub terminal: &'a [bool],
}

/// What [`WorldModel::observe`] reports, one entry per environment unless said otherwise.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepReport {
    /// n: the best-matching (or newly created) node of φ_t; the start node of imagination.
    pub nodes: Vec<NodeId>,
    /// r_int of Eq. (8), scaled per [`WorldModelConfig::intrinsic_scale`].
    pub r_int: Vec<f32>,
    /// e_prd of M_n and R_n on this transition, before training on it (Eq. 6).
    pub e_prd: Vec<f32>,
    /// <e_prd> of n after this transition (Eq. 6).
    pub mean_e_prd: Vec<f32>,
    /// LP_t of n after this transition (Eq. 7), unscaled.
    pub lp: Vec<f32>,
    /// e_per = ||φ_{t+1} − w_m||², m the nearest node to φ_{t+1} (Eq. 8), unscaled.
    pub e_per: Vec<f32>,
    /// Nodes created in this step.
    pub created: usize,
    /// Nodes removed in this step (their local models and buffers went with them).
    pub removed: Vec<NodeId>,
    /// Optimisation steps on the local models in this step (over all nodes).
    pub model_steps: u64,
}

/// The ITM and its local models, updated once per environment step for all environments.
///
/// Checkpointable ([`crate::checkpoint::Checkpoint`], kind `world-model`): `save` / `load` /
/// `to_bytes` / `from_bytes` keep the whole state (config, map, models with their Adam state,
/// buffers, statistics and RNGs, the seed and init counter), so a loaded model continues
/// bit-identically. Deserialising checks that the map and the models agree with each other and
/// with the config.
#[derive(Clone, Serialize, Deserialize)]
#[serde(try_from = "WorldModelData")]
pub struct WorldModel {
    cfg: WorldModelConfig,
    itm: Itm,
    models: LocalModels,
    /// φ's running scale: the unit of e_max under `latent-variance` (kept under `absolute` too).
    scale: LatentScale,
    seed: u64,
    /// Models initialised so far: the index of each new model's RNG stream.
    inits: u64,
}

/// What a serialised [`WorldModel`] holds: its fields, in the same order.
#[derive(Deserialize)]
pub struct WorldModelData {
    cfg: WorldModelConfig,
    itm: Itm,
    models: LocalModels,
    scale: LatentScale,
    seed: u64,
    inits: u64,
}

impl TryFrom<WorldModelData> for WorldModel {
    type Error = String;

    fn try_from(d: WorldModelData) -> Result<Self, String> {
        d.cfg
            .validate()
            .map_err(|e| format!("world model config: {e}"))?;
        if !d.scale.is_valid()
            || d.itm.e_max_sq() != d.cfg.threshold_sq(&d.scale)
            || !d.models.matches_config(&d.cfg)
        {
            return Err("world model: the map or the local models disagree with the config".into());
        }
        let slots = d.itm.slots();
        if d.models.slots() != slots
            || (0..slots as NodeId).any(|i| d.itm.is_alive(i) != d.models.is_alive(i))
        {
            return Err(format!(
                "world model: the ITM's {slots} slots and the {} local models disagree",
                d.models.slots()
            ));
        }
        Ok(Self {
            cfg: d.cfg,
            itm: d.itm,
            models: d.models,
            scale: d.scale,
            seed: d.seed,
            inits: d.inits,
        })
    }
}

impl crate::checkpoint::Checkpoint for WorldModel {
    const KIND: &'static str = "world-model";
}

impl WorldModel {
    /// An empty world model (no ITM nodes yet: the first two distinct stimuli seed the map).
    pub fn new(cfg: WorldModelConfig, seed: u64) -> Result<Self> {
        cfg.validate()?;
        let scale = LatentScale::default();
        Ok(Self {
            itm: Itm::new(cfg.threshold_sq(&scale)),
            models: LocalModels::new(&cfg),
            scale,
            cfg,
            seed,
            inits: 0,
        })
    }

    pub fn config(&self) -> &WorldModelConfig {
        &self.cfg
    }

    pub fn itm(&self) -> &Itm {
        &self.itm
    }

    pub fn models(&self) -> &LocalModels {
        &self.models
    }

    /// Slots whose local-model parameters changed since the last call (see
    /// [`LocalModels::take_dirty`]): what a GPU twin re-uploads.
    pub fn take_dirty(&mut self) -> Vec<NodeId> {
        self.models.take_dirty()
    }

    /// The squared-distance threshold the ITM uses now ([`WorldModelConfig::threshold_sq`]).
    pub fn threshold_sq(&self) -> f32 {
        self.itm.e_max_sq()
    }

    /// The number of ITM nodes (log it: the latent drifts while the encoder trains).
    pub fn nodes(&self) -> usize {
        self.itm.len()
    }

    /// <e_prd> of `node` scaled to [0, 1] for Algorithm 1's gate.
    pub fn scaled_error(&self, node: NodeId) -> f32 {
        self.models.stats(node).scaled_error(
            self.cfg.imagination_scale,
            self.cfg.new_node_reliable,
            self.cfg.sigma,
        )
    }

    /// One environment step of all N environments (Algorithm 2, lines 9-10, 13 and 15):
    ///
    /// 0. φ's running scale takes every φ_t, and the ITM's threshold is set from it (a no-op
    ///    under `e_max_units = absolute`);
    /// 1. the ITM adapts to each φ_t in environment order (φ_t, not φ_{t+1}: Algorithm 2 line 9
    ///    updates the map with the state the action was taken in, and n is the node whose model
    ///    learns the transition); a created node gets a fresh model, a removed node loses its
    ///    model, buffer and statistics; an environment whose node a later environment's update
    ///    removed is re-matched to its nearest node;
    /// 2. each transition's e_prd under its node's model, before training on it (one batched
    ///    evaluation);
    /// 3. e_per from the nearest node to each φ_{t+1};
    /// 4. in environment order: <e_prd> and LP of the node, r_int, and the transition into the
    ///    node's buffer;
    /// 5. `train_steps` Adam steps for every touched node (rayon over nodes).
    pub fn observe(&mut self, s: &StepInputs) -> Result<StepReport> {
        let n = s.phi.len();
        ensure!(
            s.action.len() == n
                && s.r_ext.len() == n
                && s.next_phi.len() == n
                && s.terminal.len() == n,
            "world model inputs differ in length: phi {}, action {}, r_ext {}, next_phi {}, terminal {}",
            n,
            s.action.len(),
            s.r_ext.len(),
            s.next_phi.len(),
            s.terminal.len()
        );
        for i in 0..n {
            ensure!(
                s.phi[i].iter().chain(&s.next_phi[i]).all(|x| x.is_finite())
                    && s.action[i].iter().all(|x| x.is_finite())
                    && s.r_ext[i].is_finite(),
                "world model input of environment {i} is not finite"
            );
        }
        let mut rep = StepReport::default();

        // 0. φ's scale and the threshold it sets.
        for phi in s.phi {
            self.scale.push(phi, self.cfg.latent_variance_rate);
        }
        let e_max_sq = self.cfg.threshold_sq(&self.scale);
        ensure!(
            e_max_sq > 0.0 && e_max_sq.is_finite(),
            "the ITM threshold {e_max_sq} is not positive and finite (e_max {}, φ's mean \
             running variance {})",
            self.cfg.e_max,
            self.scale.mean_variance()
        );
        self.itm.set_e_max_sq(e_max_sq);

        // 1. ITM adaptation, in environment order.
        let mut nodes: Vec<NodeId> = Vec::with_capacity(n);
        let mut stale = vec![false; n];
        for i in 0..n {
            let step = self.itm.update(&s.phi[i])?;
            for &r in &step.removed {
                self.models.free_slot(r);
                for (j, &nj) in nodes.iter().enumerate() {
                    if nj == r {
                        stale[j] = true;
                    }
                }
            }
            rep.removed.extend_from_slice(&step.removed);
            if step.created {
                let parent = (step.node != step.winner).then_some(step.winner);
                self.init_model(step.node, parent);
                rep.created += 1;
            }
            nodes.push(step.node);
        }
        for (j, node) in nodes.iter_mut().enumerate() {
            if stale[j] {
                *node = self.nearest_or_err(&s.phi[j])?;
            }
        }

        // 2. e_prd of each node's model before training on the transition.
        let queries: Vec<Query> = (0..n)
            .map(|i| Query::new(nodes[i], s.phi[i], s.action[i]))
            .collect();
        let mut outs = Vec::new();
        self.models.evaluate_into(&queries, &mut outs);

        // 3. e_per: the squared distance of φ_{t+1} to its nearest node.
        for next in s.next_phi {
            let (_, d2) = self
                .itm
                .nearest(next)
                .ok_or_else(|| anyhow::anyhow!("the ITM has no node"))?;
            rep.e_per.push(d2);
        }

        // 4. Statistics, r_int and buffers, in environment order.
        let mut touched = Vec::with_capacity(n);
        for i in 0..n {
            let node = nodes[i];
            let e_per = rep.e_per[i];
            let target_r = match self.cfg.reward_target {
                RewardTarget::Ext => s.r_ext[i],
                RewardTarget::Total => {
                    let st = self.models.stats(node);
                    s.r_ext[i]
                        + intrinsic_reward(
                            st.lp(),
                            st.window_max(),
                            e_per,
                            e_max_sq,
                            self.cfg.intrinsic_scale,
                        )
                }
            };
            let e = prediction_error(&outs[i], &s.next_phi[i], target_r, self.cfg.error_norm);
            let st = self.models.stats_mut(node);
            st.push(e);
            let (mean, lp, wmax) = (st.mean(), st.lp(), st.window_max());
            rep.r_int.push(intrinsic_reward(
                lp,
                wmax,
                e_per,
                e_max_sq,
                self.cfg.intrinsic_scale,
            ));
            rep.e_prd.push(e);
            rep.mean_e_prd.push(mean);
            rep.lp.push(lp);
            self.models.push_transition(
                node,
                Transition {
                    phi: s.phi[i],
                    action: s.action[i],
                    reward: target_r,
                    next_phi: s.next_phi[i],
                },
            );
            touched.push(node);
        }

        // 5. Train every touched node: `train_steps` per transition that reached it (§V), or
        //    per node however many reached it (`model_steps = "per-node"`).
        let steps = self.cfg.train_steps;
        let work: Vec<(NodeId, usize)> = match self.cfg.model_steps {
            ModelSteps::PerTransition => touched.iter().map(|&n| (n, steps)).collect(),
            ModelSteps::PerNode => {
                touched.sort_unstable();
                touched.dedup();
                touched.iter().map(|&n| (n, steps)).collect()
            }
        };
        rep.model_steps = self.models.train_each(&work);
        rep.nodes = nodes;
        Ok(rep)
    }

    fn nearest_or_err(&self, phi: &Latent) -> Result<NodeId> {
        self.itm
            .nearest(phi)
            .map(|(n, _)| n)
            .ok_or_else(|| anyhow::anyhow!("the ITM has no node"))
    }

    fn init_model(&mut self, slot: NodeId, parent: Option<NodeId>) {
        let rng = Pcg64::seed_from_u64(env_seed(self.seed ^ MODEL_SEED_SALT, self.inits));
        self.inits += 1;
        match (self.cfg.new_model_init, parent) {
            (ModelInit::CopyNeighbour, Some(p)) if self.models.is_alive(p) => {
                self.models.init_copy(slot, p, rng)
            }
            _ => self.models.init_fresh(slot, rng),
        }
    }
}

/// Mixed into the master seed for the local models' RNG streams.
const MODEL_SEED_SALT: u64 = 0x6C6F_6361_6C5F_6D64;

/// e_prd of Eq. (6) for one transition: `out` = [φ̂_{t+1} (16), r̂_t], the targets φ_{t+1}, r.
pub fn prediction_error(out: &[f32; OUT], next_phi: &Latent, r: f32, norm: ErrorNorm) -> f32 {
    let mut s = 0.0f32;
    for k in 0..LATENT_DIM {
        let d = out[k] - next_phi[k];
        s += d * d;
    }
    let dr = out[LATENT_DIM] - r;
    match norm {
        ErrorNorm::Squared => s + dr * dr,
        ErrorNorm::Plain => s.sqrt() + dr.abs(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = WorldModelConfig::default();
        assert_eq!(c.e_max, 6.0);
        assert_eq!(
            (c.sigma, c.lp_window, c.hidden, c.train_steps, c.d_max),
            (40, 20, 20, 10, 7)
        );
        assert_eq!((c.learning_rate, c.actor_sigma), (1e-3, 0.35));
        assert_eq!(c.e_max_distance, DistanceForm::Squared);
        assert_eq!(c.e_max_units, EMaxUnits::Absolute);
        assert!(!c.new_node_reliable);
        c.validate().unwrap();
    }

    #[test]
    fn validate_names_field_and_range() {
        let c = WorldModelConfig {
            sigma: 0,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("`world_model.sigma`") && e.contains("[1, 100000]"),
            "{e}"
        );
        let c = WorldModelConfig {
            adam_beta2: 1.0,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("`world_model.adam_beta2`") && e.contains("[0, 1)"),
            "{e}"
        );
        let c = WorldModelConfig {
            hidden: 32,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(
            e.contains("`world_model.hidden`") && e.contains("must be 20"),
            "{e}"
        );
    }

    #[test]
    fn toml_fills_defaults_and_rejects_unknown_fields() {
        let c: WorldModelConfig =
            toml::from_str("e_max = 3.0\nimagination_scale = \"window-max\"").unwrap();
        assert_eq!(c.e_max, 3.0);
        assert_eq!(c.imagination_scale, ImaginationScale::WindowMax);
        assert_eq!(c.sigma, 40);
        assert!(toml::from_str::<WorldModelConfig>("e_maxx = 3.0").is_err());
        let plain = WorldModelConfig {
            e_max_distance: DistanceForm::Plain,
            ..Default::default()
        };
        assert_eq!(plain.e_max_sq(), 36.0);
    }

    fn p(x: f32, y: f32) -> Latent {
        let mut v = [0.0; LATENT_DIM];
        v[0] = x;
        v[1] = y;
        v
    }

    fn step(wm: &mut WorldModel, phis: &[Latent]) -> StepReport {
        let n = phis.len();
        wm.observe(&StepInputs {
            phi: phis,
            action: &vec![[0.5, -0.5]; n],
            r_ext: &vec![1.0; n],
            next_phi: phis,
            terminal: &vec![false; n],
        })
        .unwrap()
    }

    /// Node 1 is a leaf of node 0; node 3 lies inside the Thales sphere through 0 and 1. In one
    /// step, environment 0 matches node 1 and environment 1's update then removes it: environment
    /// 0 is re-matched, and node 1's model, buffer and statistics go.
    #[test]
    fn a_node_removed_within_a_step_is_rematched_and_its_model_dropped() {
        let cfg = WorldModelConfig {
            e_max: 2.0,
            ..Default::default()
        };
        let mut wm = WorldModel::new(cfg, 1).unwrap();
        for (i, q) in [p(0.0, 0.0), p(4.0, 0.0), p(0.0, 3.0), p(1.5, 1.8)]
            .iter()
            .enumerate()
        {
            let r = step(&mut wm, &[*q]);
            assert_eq!((r.nodes[0], r.created), (i as NodeId, 1));
        }
        assert_eq!(wm.itm().neighbours(1), &[0]);
        assert_eq!(wm.models().stats(1).count(), 1);
        let r = step(&mut wm, &[p(3.0, -1.5), p(0.6, 0.6)]);
        assert_eq!(r.removed, vec![1]);
        assert_eq!(r.nodes, vec![0, 0]);
        assert!(!wm.itm().is_alive(1) && !wm.models().is_alive(1));
        assert!(wm.models().buffer(1).is_empty());
        assert_eq!(wm.models().stats(1).count(), 0);
        assert_eq!(wm.models().stats(0).count(), 3);
        assert_eq!(wm.models().buffer(0).len(), 3);
        // The next node takes slot 1 with a fresh model.
        let r = step(&mut wm, &[p(7.0, 0.0)]);
        assert_eq!((r.nodes[0], r.created), (1, 1));
        assert!(wm.models().is_alive(1));
        assert_eq!(wm.models().buffer(1).len(), 1);
    }

    /// The state of every step report, bit for bit.
    fn report_bits(r: &StepReport) -> Vec<u64> {
        let f = |v: &[f32]| v.iter().map(|x| x.to_bits() as u64).collect::<Vec<_>>();
        let mut out: Vec<u64> = r.nodes.iter().map(|&n| n as u64).collect();
        for v in [&r.r_int, &r.e_prd, &r.mean_e_prd, &r.lp, &r.e_per] {
            out.push(u64::MAX);
            out.extend(f(v));
        }
        out.push(r.created as u64);
        out.extend(r.removed.iter().map(|&n| n as u64));
        out
    }

    /// Random-walk inputs for `envs` environments in a 2-D box (nodes are created as it goes).
    fn walk_inputs(rng: &mut Pcg64, pos: &mut [Latent]) -> (Vec<Latent>, Vec<Action>, Vec<f32>) {
        use rand::Rng;
        let phi = pos.to_vec();
        let action: Vec<Action> = pos
            .iter()
            .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
            .collect();
        for (p, a) in pos.iter_mut().zip(&action) {
            p[0] = (p[0] + 0.8 * a[0]).clamp(0.0, 8.0);
            p[1] = (p[1] + 0.8 * a[1]).clamp(0.0, 8.0);
            p[2] = 0.5 * p[0] - 0.25 * p[1];
        }
        let r = pos.iter().map(|p| p[0] - p[1]).collect();
        (phi, action, r)
    }

    fn walk_step(wm: &mut WorldModel, rng: &mut Pcg64, pos: &mut [Latent]) -> StepReport {
        let (phi, action, r_ext) = walk_inputs(rng, pos);
        let n = phi.len();
        wm.observe(&StepInputs {
            phi: &phi,
            action: &action,
            r_ext: &r_ext,
            next_phi: pos,
            terminal: &vec![false; n],
        })
        .unwrap()
    }

    /// Saves `wm` (to a file and to bytes), loads both, then runs `steps` more random-walk steps
    /// on all three with the same inputs: bit-identical reports, dirty slots, parameters, Adam
    /// state, buffers, statistics and edges, and the whole serialised state equal at the end.
    fn continue_and_compare(
        wm: &mut WorldModel,
        rng: &mut Pcg64,
        pos: &mut [Latent],
        steps: usize,
    ) {
        use crate::checkpoint::Checkpoint;
        let dir = std::env::temp_dir().join(format!("lagrasp-wm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("wm.ckpt");
        wm.save(&path).unwrap();
        let mut back = WorldModel::load(&path).unwrap();
        let mut back2 = WorldModel::from_bytes(&wm.to_bytes().unwrap()).unwrap();
        assert!(back.to_bytes().unwrap() == wm.to_bytes().unwrap());
        let (mut rng_b, mut pos_b) = (rng.clone(), pos.to_vec());
        let (mut rng_c, mut pos_c) = (rng.clone(), pos.to_vec());
        for k in 0..steps {
            let a = walk_step(wm, rng, pos);
            let b = walk_step(&mut back, &mut rng_b, &mut pos_b);
            let c = walk_step(&mut back2, &mut rng_c, &mut pos_c);
            assert_eq!(report_bits(&a), report_bits(&b), "step {k}");
            assert_eq!(report_bits(&a), report_bits(&c), "step {k}");
            if k % 7 == 0 {
                let d = wm.take_dirty();
                assert_eq!(d, back.take_dirty());
                assert_eq!(d, back2.take_dirty());
            }
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let (m, v) = wm.models().adam_moments();
        let (mb, vb) = back.models().adam_moments();
        assert_eq!(bits(wm.models().params()), bits(back.models().params()));
        assert_eq!((bits(m), bits(v)), (bits(mb), bits(vb)));
        assert_eq!(
            bits(wm.itm().weights_flat()),
            bits(back.itm().weights_flat())
        );
        for s in 0..wm.itm().slots() as NodeId {
            assert_eq!(wm.models().stats(s), back.models().stats(s));
            assert_eq!(wm.models().buffer(s), back.models().buffer(s));
            assert_eq!(wm.itm().neighbours(s), back.itm().neighbours(s));
        }
        // The whole state, RNGs, counters, dirty list and free list included.
        let all = wm.to_bytes().unwrap();
        assert!(all == back.to_bytes().unwrap(), "the loaded state differs");
        assert!(
            all == back2.to_bytes().unwrap(),
            "the state from bytes differs"
        );
    }

    /// Checkpoints right after a node removal (a free slot, reused after the load) and later in
    /// a random walk, under both reward targets and both model inits.
    #[test]
    fn a_loaded_world_model_continues_bit_identically() {
        for (target, init, units) in [
            (RewardTarget::Ext, ModelInit::Fresh, EMaxUnits::Absolute),
            (
                RewardTarget::Total,
                ModelInit::CopyNeighbour,
                EMaxUnits::Absolute,
            ),
            (
                RewardTarget::Ext,
                ModelInit::Fresh,
                EMaxUnits::LatentVariance,
            ),
        ] {
            let cfg = WorldModelConfig {
                e_max: 2.0,
                reward_target: target,
                new_model_init: init,
                e_max_units: units,
                latent_variance_floor: 0.1,
                latent_variance_rate: 0.05,
                ..Default::default()
            };
            let mut wm = WorldModel::new(cfg, 3).unwrap();
            for q in [p(0.0, 0.0), p(4.0, 0.0), p(0.0, 3.0), p(1.5, 1.8)] {
                step(&mut wm, &[q]);
            }
            let r = step(&mut wm, &[p(3.0, -1.5), p(0.6, 0.6)]);
            assert_eq!(r.removed, vec![1]);
            assert!(wm.itm().slots() > wm.itm().len(), "a free slot is saved");
            let mut rng = Pcg64::seed_from_u64(5);
            let mut pos = vec![p(1.0, 1.0), p(5.0, 5.0), p(7.0, 1.0)];
            let nodes = wm.nodes();
            continue_and_compare(&mut wm, &mut rng, &mut pos, 30);
            assert!(wm.nodes() > nodes, "the continued run creates nodes");
            assert!(!wm.itm().is_alive(1) || wm.models().stats(1).count() > 0);
            continue_and_compare(&mut wm, &mut rng, &mut pos, 40);
        }
    }

    /// Under `latent-variance` the map is the same whatever φ's scale: the random walk and the
    /// same walk × 8 (a power of two: every distance, variance and threshold scales exactly)
    /// give the same node sequence, while under `absolute` the wider walk makes more nodes.
    #[test]
    fn latent_variance_units_make_the_map_independent_of_the_latent_scale() {
        let run = |units, scale: f32| {
            let cfg = WorldModelConfig {
                e_max: 0.5,
                e_max_units: units,
                latent_variance_floor: 1e-6,
                latent_variance_rate: 0.01,
                train_steps: 0,
                ..Default::default()
            };
            let mut wm = WorldModel::new(cfg, 1).unwrap();
            let mut rng = Pcg64::seed_from_u64(9);
            let mut pos = vec![p(1.0, 1.0), p(5.0, 5.0), p(7.0, 1.0), p(3.0, 6.0)];
            let mut trace = Vec::new();
            let mut thresholds = Vec::new();
            for _ in 0..200 {
                let (phi, action, r_ext) = walk_inputs(&mut rng, &mut pos);
                let scaled = |v: &[Latent]| -> Vec<Latent> {
                    v.iter().map(|x| x.map(|c| c * scale)).collect()
                };
                let (phi, next) = (scaled(&phi), scaled(&pos));
                let r = wm
                    .observe(&StepInputs {
                        phi: &phi,
                        action: &action,
                        r_ext: &r_ext,
                        next_phi: &next,
                        terminal: &[false; 4],
                    })
                    .unwrap();
                trace.push((r.nodes, r.created, r.removed));
                thresholds.push(wm.threshold_sq());
            }
            (trace, wm.nodes(), thresholds)
        };
        let (rel1, n1, t1) = run(EMaxUnits::LatentVariance, 1.0);
        let (rel8, n8, t8) = run(EMaxUnits::LatentVariance, 8.0);
        assert_eq!(rel1, rel8);
        assert_eq!(n1, n8);
        for (a, b) in t1.iter().zip(&t8) {
            assert_eq!(a * 64.0, *b, "the threshold scales with φ's variance");
        }
        assert!(
            t1[199] > t1[0],
            "the threshold follows φ's spread as the walk spreads"
        );
        let (_, abs1, _) = run(EMaxUnits::Absolute, 1.0);
        let (_, abs8, _) = run(EMaxUnits::Absolute, 8.0);
        assert!(abs8 > abs1 + 10, "absolute: {abs1} nodes, × 8: {abs8}");
    }

    /// φ so large that its variance overflows gives an error naming the threshold, not a map
    /// that silently stops growing.
    #[test]
    fn an_overflowing_latent_variance_is_an_error() {
        let cfg = WorldModelConfig {
            e_max_units: EMaxUnits::LatentVariance,
            ..Default::default()
        };
        let mut wm = WorldModel::new(cfg, 1).unwrap();
        let huge = [p(0.0, 0.0), p(3e30, 0.0)];
        let e = wm
            .observe(&StepInputs {
                phi: &huge,
                action: &[[0.0; 2]; 2],
                r_ext: &[0.0; 2],
                next_phi: &huge,
                terminal: &[false; 2],
            })
            .err()
            .unwrap();
        assert!(e.to_string().contains("ITM threshold"), "{e}");
    }

    /// A file whose parts are each valid but disagree (one model's map, another's models) is
    /// rejected when it is decoded.
    #[test]
    fn an_inconsistent_world_model_file_is_rejected() {
        use crate::checkpoint::{self, Checkpoint};
        let cfg = WorldModelConfig {
            e_max: 2.0,
            ..Default::default()
        };
        let mut a = WorldModel::new(cfg.clone(), 1).unwrap();
        let b = WorldModel::new(cfg.clone(), 1).unwrap();
        step(&mut a, &[p(0.0, 0.0)]);
        step(&mut a, &[p(4.0, 0.0)]);
        // A world model file of these parts (inits = `inits`), decoded.
        let decode = |cfg: &WorldModelConfig, models: &LocalModels, inits: u64| {
            let bytes = checkpoint::to_bytes(
                "world-model",
                &(cfg, a.itm(), models, &a.scale, 1u64, inits),
            )
            .unwrap();
            WorldModel::from_bytes(&bytes)
        };
        let rejection = |cfg, models| format!("{:#}", decode(cfg, models, 0).err().unwrap());
        let e = rejection(&cfg, b.models());
        assert!(e.contains("disagree"), "{e}");
        let other = WorldModelConfig {
            e_max: 3.0,
            ..cfg.clone()
        };
        let e = rejection(&other, a.models());
        assert!(e.contains("disagree with the config"), "{e}");
        // Under `latent-variance`, a map whose threshold is not the one φ's saved scale sets.
        let relative = WorldModelConfig {
            e_max_units: EMaxUnits::LatentVariance,
            latent_variance_floor: 1e-3,
            ..cfg.clone()
        };
        let e = rejection(&relative, a.models());
        assert!(e.contains("disagree with the config"), "{e}");
        // The same tuple with matching parts is a valid world model.
        let same = decode(&cfg, a.models(), 2).unwrap().to_bytes().unwrap();
        assert!(same == a.to_bytes().unwrap());
    }

    #[test]
    fn reward_target_total_includes_r_int() {
        for target in [RewardTarget::Ext, RewardTarget::Total] {
            let cfg = WorldModelConfig {
                reward_target: target,
                ..Default::default()
            };
            let mut wm = WorldModel::new(cfg, 1).unwrap();
            step(&mut wm, &[p(0.0, 0.0)]);
            // φ_{t+1} off the node: e_per = 1.5² = 2.25, scaled by e_max = 6.
            wm.observe(&StepInputs {
                phi: &[p(0.0, 0.0)],
                action: &[[0.0, 0.0]],
                r_ext: &[1.0],
                next_phi: &[p(1.5, 0.0)],
                terminal: &[false],
            })
            .unwrap();
            let stored = wm.models().buffer(0)[1].reward;
            match target {
                RewardTarget::Ext => assert_eq!(stored, 1.0),
                // LP before this step is 0 (one average so far): r_int = 2.25 / 6.
                RewardTarget::Total => assert!((stored - (1.0 + 2.25 / 6.0)).abs() < 1e-6),
            }
        }
    }

    #[test]
    fn prediction_error_norms() {
        let mut out = [0.0f32; OUT];
        out[0] = 3.0;
        out[LATENT_DIM] = 1.0;
        let mut next = [0.0f32; LATENT_DIM];
        next[1] = 4.0;
        // ||(3, -4)||² = 25, (1 - 3)² = 4.
        assert_eq!(prediction_error(&out, &next, 3.0, ErrorNorm::Squared), 29.0);
        assert_eq!(prediction_error(&out, &next, 3.0, ErrorNorm::Plain), 7.0);
    }
}
