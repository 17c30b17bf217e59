//! Algorithm 2 (Deep ICAC + imagination) over N environments in lockstep, top to bottom.
//!
//! One iteration of [`Trainer::step`]:
//! 1. encode the N current frames: φ_t = f(s_t);
//! 2. act: a_t = clip(Ac(φ_t) + N(0, σ²)) (§V: σ = 0.35);
//! 3. step the VecEnv (rapier), render s_{t+1} (the final frame where an episode ended);
//! 4. encode φ_{t+1}; the world model observes (φ_t, a_t, r_ext, φ_{t+1}): ITM update, local-model
//!    errors, LP, e_per → r_int (Eq. 6-8), and 10 local-model steps per transition (§V);
//! 5. store the pixel transition in B_pixel and the latent one in B_latent, with r = r_ext + r_int;
//! 6. imagine from (n_t, φ_t) for every environment (`la` / `static` / `none`, Algorithm 1) into
//!    B_latent;
//! 7. update: encoder/decoder/critic on minibatches of B_pixel (Eq. 5) and the critic head and
//!    CACLA actor on minibatches of B_latent (Eq. 2-4), at the configured ratios per transition
//!    (none before a buffer holds `learning_starts`); then one Polyak step of the targets f′ and
//!    V′ per real transition (Algorithm 2 line 20; `target_updates`);
//! 8. account finished episodes: one row each in `metrics.csv`.
//!
//! Architecture Invariant: this is the only module that wires sim, render, world model,
//! imagination and the learner together.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::agent::cacla::{LatentBatch, Learner, LearnerBackend, PixelBatch};
use crate::agent::replay::{LatentReplay, LatentTransition, PixelReplay, Sample};
use crate::config::{TargetUpdates, TrainConfig};
use crate::gpu::ComputeDevice;
use crate::imagination::{Imagination, ImaginedTransition};
use crate::render::{Renderer, FRAME_LEN};
use crate::scene::SceneSpec;
use crate::sim::{env_seed, StepOutcome, VecEnv};
use crate::world_model::{Action, Latent, StepInputs, WorldModel, LATENT_DIM as LATENT};

/// Salt of the trainer's own RNG stream (exploration noise and replay sampling).
const TRAINER_SEED_SALT: u64 = 0x7472_6169_6e65_7231;
/// The seed of the greedy evaluation's environments, the same for every run (not the run's
/// seed: the evaluation's episodes are a fixed test set).
pub const EVAL_SEED: u64 = 0x6576_616c_7365_7431;

/// One finished episode, as written to `metrics.csv`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeRow {
    pub episode: usize,
    pub env: usize,
    pub ext_return: f32,
    pub int_return: f32,
    pub success: bool,
    pub toppled: bool,
    pub steps: u32,
    /// Imagined transitions made during this episode.
    pub imagined: usize,
    pub itm_nodes: usize,
    pub wall_s: f64,
    /// Imagined rollouts of at least one step that started from this episode's real steps
    /// (Algorithm 1, one per real step whose gate opened): `imagined / rollouts` is their mean
    /// depth.
    pub rollouts: usize,
    /// Of those, the rollouts that reached D_max (the rest ended at the gate, at a predicted
    /// terminal reward or at a non-finite prediction): how often the depth limit binds.
    pub capped_rollouts: usize,
}

/// The running mean b of r_int over the last K real transitions
/// ([`TrainConfig::intrinsic_centering`]).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct IntrinsicBaseline {
    mean: f64,
    seen: u64,
}

impl IntrinsicBaseline {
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

/// Per-environment running totals of the current episode.
#[derive(Clone, Default, serde::Serialize, serde::Deserialize)]
struct Running {
    int_return: f32,
    imagined: usize,
    rollouts: usize,
    capped_rollouts: usize,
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
    /// The window's means, in `losses.csv`'s column order (an empty field where the window had
    /// no update of that kind), and a new window.
    fn take_row(&mut self) -> [String; 7] {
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

/// Wall time of [`Trainer::step`]'s stages since the trainer was built or resumed (seconds;
/// not checkpointed): where a step goes (`lagrasp bench train`).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct StageTimes {
    /// VecEnv.step: rapier, over the VecEnv's threads.
    pub physics: f64,
    /// The frames s_{t+1} (and the final frames of episodes that ended).
    pub render: f64,
    /// φ_t, φ_{t+1} and the actor's mean action on the real step.
    pub encode: f64,
    /// WorldModel::observe: ITM, local-model errors, LP, r_int, local-model training.
    pub world_model: f64,
    /// Storing the real transitions in B_pixel and B_latent.
    pub replay: f64,
    /// Imagined rollouts, actor calls included, and storing them in B_latent.
    pub imagination: f64,
    /// Pixel and latent updates and target updates.
    pub learner: f64,
}

/// All the state of a training run.
pub struct Trainer {
    pub cfg: TrainConfig,
    env: VecEnv,
    renderer: Renderer,
    pub learner: Learner,
    pub world_model: WorldModel,
    imagination: Imagination,
    b_pixel: PixelReplay,
    b_latent: LatentReplay,
    /// Draws the behaviour's actions (uniform during `random_steps`, then the Gaussian noise),
    /// and nothing else: every variant of a seed acts on the same random numbers (common
    /// random numbers), however differently its buffers fill.
    action_rng: Pcg64,
    /// Draws PER's minibatches.
    replay_rng: Pcg64,
    /// s_t of every environment, `[N, 3, 32, 64]` u8.
    frames: Vec<u8>,
    running: Vec<Running>,
    r_int_baseline: IntrinsicBaseline,
    /// Update budgets carried over between steps (fractional ratios).
    ae_budget: f64,
    latent_budget: f64,
    pub env_steps: u64,
    pub episodes: usize,
    pub losses: Losses,
    started: Instant,
    /// Wall time of the run before this process (a resumed run adds it).
    wall_before: f64,
    /// Rows of `metrics.csv` and `losses.csv` written so far (a resume keeps this many).
    pub metrics_rows: u64,
    pub losses_rows: u64,
    /// Greedy evaluations done so far: the rows of `eval.csv` (`eval_every`).
    pub eval_rows: u64,
    /// The multiple of `eval_every` at which the latest greedy evaluation ran (0: none yet).
    pub eval_mark: u64,
    /// Where the steps' time went (not checkpointed).
    pub stages: StageTimes,
}

/// The checkpoint file of a run directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";
/// The scene a run directory's run was trained on (written when the run starts; a resume on
/// another scene is refused).
pub const SCENE_FILE: &str = "scene.toml";
/// Its kind in the checkpoint container (`crate::checkpoint`).
const CHECKPOINT_KIND: &str = "trainer";

/// The policy file of a run directory: the networks alone, small, for `eval` and `render`.
pub const POLICY_FILE: &str = "policy.bin";

/// The oldest checkpoint format version whose `policy.bin` layout is [`PolicyFile`]'s (versions
/// 3 and 4 changed only the trainer's state), so `eval` reads the policies of older runs.
const POLICY_SINCE_VERSION: u32 = 2;

#[derive(serde::Serialize, serde::Deserialize)]
struct PolicyFile {
    cacla: crate::agent::cacla::CaclaConfig,
    /// Flat networks: either learner loads them.
    networks: crate::agent::cpu_learner::Networks,
}

/// The trained networks of the run in `dir` (its `policy.bin`), on `device`.
pub fn load_policy(dir: &Path, device: &ComputeDevice) -> Result<Learner> {
    let p = dir.join(POLICY_FILE);
    let f: PolicyFile = crate::checkpoint::load_since(&p, "policy", POLICY_SINCE_VERSION)?;
    let backend = LearnerBackend::for_device(device)?;
    Learner::with_networks(f.cacla, &backend, &f.networks)
        .with_context(|| format!("cannot restore the networks from {}", p.display()))
}

/// Everything a run needs to continue exactly where it stopped, borrowed for saving. The field
/// order is the file's; [`TrainerState`] reads the same fields back.
#[derive(serde::Serialize)]
struct TrainerStateRef<'a> {
    cfg: &'a TrainConfig,
    env: Vec<crate::sim::WorldSnapshot>,
    frames: &'a [u8],
    learner: crate::agent::cacla::LearnerState,
    world_model: &'a WorldModel,
    imagination: &'a Imagination,
    b_pixel: &'a PixelReplay,
    b_latent: &'a LatentReplay,
    action_rng: &'a Pcg64,
    replay_rng: &'a Pcg64,
    running: &'a [Running],
    r_int_baseline: &'a IntrinsicBaseline,
    ae_budget: f64,
    latent_budget: f64,
    env_steps: u64,
    episodes: usize,
    losses: &'a Losses,
    wall_s: f64,
    metrics_rows: u64,
    losses_rows: u64,
    eval_rows: u64,
    eval_mark: u64,
}

#[derive(serde::Deserialize)]
struct TrainerState {
    cfg: TrainConfig,
    env: Vec<crate::sim::WorldSnapshot>,
    frames: Vec<u8>,
    learner: crate::agent::cacla::LearnerState,
    world_model: WorldModel,
    imagination: Imagination,
    b_pixel: PixelReplay,
    b_latent: LatentReplay,
    action_rng: Pcg64,
    replay_rng: Pcg64,
    running: Vec<Running>,
    r_int_baseline: IntrinsicBaseline,
    ae_budget: f64,
    latent_budget: f64,
    env_steps: u64,
    episodes: usize,
    losses: Losses,
    wall_s: f64,
    metrics_rows: u64,
    losses_rows: u64,
    eval_rows: u64,
    eval_mark: u64,
}

impl TrainerState {
    /// The checks a checkpoint's parts need beyond their own (each type checks itself when it is
    /// decoded): their sizes agree with the config and the counters are in range, so nothing
    /// later indexes past an array, loops without end or allocates wildly.
    fn check(&self, cfg: &TrainConfig) -> Result<()> {
        let n = cfg.envs;
        anyhow::ensure!(
            self.env.len() == n && self.frames.len() == n * FRAME_LEN && self.running.len() == n,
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

impl Trainer {
    /// A fresh run: environments, renderer, networks, world model and buffers, all seeded.
    pub fn new(cfg: TrainConfig, scene: &SceneSpec, device: &ComputeDevice) -> Result<Self> {
        let cfg = cfg.resolved();
        cfg.validate()?;
        cfg.memory()
            .check()
            .context("the config asks for more memory than there is")?;
        let n = cfg.envs;
        let threads = crate::sim::threads_or_all(cfg.threads);
        let env = VecEnv::new(scene, n, cfg.seed, threads)?;
        let mut renderer = Renderer::new(device, scene)?;
        let mut nets = Learner::initial_networks(&cfg.cacla, cfg.seed);
        nets.init_latent_bias(cfg.latent_bias_init);
        let learner = Learner::with_networks(
            cfg.cacla.clone(),
            &LearnerBackend::for_device(device)?,
            &nets,
        )?;
        let world_model = WorldModel::new(cfg.world_model.clone(), cfg.seed)?;
        let imagination = Imagination::new(cfg.variant, &cfg.world_model, n, cfg.seed);
        let mut frames = Vec::new();
        env.render(&mut renderer, &mut frames)?;
        Ok(Self {
            b_pixel: PixelReplay::new(cfg.pixel_buffer, cfg.per.clone()),
            b_latent: LatentReplay::new(cfg.latent_buffer, cfg.per.clone()),
            action_rng: Pcg64::seed_from_u64(env_seed(cfg.seed ^ TRAINER_SEED_SALT, 0)),
            replay_rng: Pcg64::seed_from_u64(env_seed(cfg.seed ^ TRAINER_SEED_SALT, 1)),
            running: vec![Running::default(); n],
            r_int_baseline: IntrinsicBaseline::default(),
            env,
            renderer,
            learner,
            world_model,
            imagination,
            frames,
            ae_budget: 0.0,
            latent_budget: 0.0,
            env_steps: 0,
            episodes: 0,
            losses: Losses::default(),
            started: Instant::now(),
            wall_before: 0.0,
            metrics_rows: 0,
            losses_rows: 0,
            eval_rows: 0,
            eval_mark: 0,
            stages: StageTimes::default(),
            cfg,
        })
    }

    /// Writes the whole state to `path` atomically (temp file + rename): networks, optimisers,
    /// world model, imagination RNGs, replay buffers, the worlds mid-episode, RNGs and counters.
    pub fn save(&self, path: &Path) -> Result<()> {
        let learner = self.learner.state()?;
        if let Some(dir) = path.parent() {
            crate::checkpoint::save(
                &dir.join(POLICY_FILE),
                "policy",
                &PolicyFile {
                    cacla: self.cfg.cacla.clone(),
                    networks: self.learner.networks(),
                },
            )?;
        }
        let state = TrainerStateRef {
            cfg: &self.cfg,
            env: self.env.snapshots(),
            frames: &self.frames,
            learner,
            world_model: &self.world_model,
            imagination: &self.imagination,
            b_pixel: &self.b_pixel,
            b_latent: &self.b_latent,
            action_rng: &self.action_rng,
            replay_rng: &self.replay_rng,
            running: &self.running,
            r_int_baseline: &self.r_int_baseline,
            ae_budget: self.ae_budget,
            latent_budget: self.latent_budget,
            env_steps: self.env_steps,
            episodes: self.episodes,
            losses: &self.losses,
            wall_s: self.wall_s(),
            metrics_rows: self.metrics_rows,
            losses_rows: self.losses_rows,
            eval_rows: self.eval_rows,
            eval_mark: self.eval_mark,
        };
        crate::checkpoint::save(path, CHECKPOINT_KIND, &state)
    }

    /// A trainer continued from the checkpoint at `path` (its config is the one saved with it,
    /// except `episodes`, which `episodes` may raise).
    pub fn resume(
        path: &Path,
        scene: &SceneSpec,
        device: &ComputeDevice,
        episodes: Option<usize>,
    ) -> Result<Self> {
        let st: TrainerState = crate::checkpoint::load(path, CHECKPOINT_KIND)?;
        // Resolved before `episodes` changes: β's horizon stays the run's first target.
        let mut cfg = st.cfg.clone().resolved();
        if let Some(e) = episodes {
            cfg.episodes = e;
        }
        cfg.validate()
            .with_context(|| format!("the config saved in {}", path.display()))?;
        st.check(&cfg)
            .with_context(|| format!("{}: the checkpoint disagrees with itself", path.display()))?;
        // The buffers and networks are in memory already (decoded within the file's length);
        // `VecEnv::restore` checks the worlds it is about to build.
        let threads = crate::sim::threads_or_all(cfg.threads);
        let env = VecEnv::restore(scene, &st.env, threads)
            .with_context(|| format!("cannot restore the worlds of {}", path.display()))?;
        let renderer = Renderer::new(device, scene)?;
        let backend = LearnerBackend::for_device(device)?;
        let learner = Learner::from_state(cfg.cacla.clone(), &backend, st.learner)
            .with_context(|| format!("cannot restore the networks from {}", path.display()))?;
        Ok(Self {
            env,
            renderer,
            learner,
            world_model: st.world_model,
            imagination: st.imagination,
            b_pixel: st.b_pixel,
            b_latent: st.b_latent,
            action_rng: st.action_rng,
            replay_rng: st.replay_rng,
            frames: st.frames,
            running: st.running,
            r_int_baseline: st.r_int_baseline,
            ae_budget: st.ae_budget,
            latent_budget: st.latent_budget,
            env_steps: st.env_steps,
            episodes: st.episodes,
            losses: st.losses,
            started: Instant::now(),
            wall_before: st.wall_s,
            metrics_rows: st.metrics_rows,
            losses_rows: st.losses_rows,
            eval_rows: st.eval_rows,
            eval_mark: st.eval_mark,
            stages: StageTimes::default(),
            cfg,
        })
    }

    /// The greedy evaluation of the current actor (`eval_every`): `eval_episodes` episodes of
    /// the mean action Ac(f(s)) on `scene`, in environments seeded with [`EVAL_SEED`], so every
    /// evaluation of every run plays the same episodes. Nothing learns and no RNG of the run is
    /// drawn, so the training that follows is the same with or without it.
    pub fn greedy_eval(&mut self, scene: &SceneSpec) -> Result<crate::eval::EvalSummary> {
        let (learner, renderer) = (&self.learner, &mut self.renderer);
        let mut frames = Vec::new();
        let records = crate::eval::run_episodes_with(
            scene,
            self.cfg.eval_episodes,
            self.cfg.envs,
            EVAL_SEED,
            crate::sim::threads_or_all(self.cfg.threads),
            |env, out| {
                env.render(renderer, &mut frames)?;
                *out = learner.act_mean(&learner.encode(&frames)?)?;
                Ok(())
            },
        )?;
        Ok(crate::eval::EvalSummary::from_records(&records))
    }

    /// β of PER, annealed over `beta_anneal_episodes` (the run's first target): a resume that
    /// raises the target does not rewind it.
    fn beta(&self) -> f64 {
        let horizon = self.cfg.beta_anneal_episodes.max(1) as f64;
        self.cfg.per.beta(self.episodes as f64 / horizon)
    }

    /// One lockstep of all N environments (steps 1-8 of the module doc); returns the episodes
    /// that ended in it.
    pub fn step(&mut self) -> Result<Vec<EpisodeRow>> {
        let n = self.cfg.envs;
        let mut clock = Instant::now();
        let mut lap = |stage: &mut f64| {
            let now = Instant::now();
            *stage += (now - clock).as_secs_f64();
            clock = now;
        };
        // 1. φ_t = f(s_t).
        let phi = self.learner.encode(&self.frames)?;
        let (live, spread, cv) = latent_health(&phi);
        self.losses.latent_live += live as f64;
        self.losses.latent_spread += spread as f64;
        self.losses.latent_cv += cv as f64;
        self.losses.window_steps += 1;

        // 2. a_t = clip(Ac(φ_t) + N(0, σ²)), or uniform during the first `random_steps`.
        let actions: Vec<Action> = if self.env_steps < self.cfg.random_steps {
            (0..n)
                .map(|_| std::array::from_fn(|_| self.action_rng.random_range(-1.0..1.0)))
                .collect()
        } else {
            let mean = self.learner.act_mean(&phi)?;
            let sigma = self.cfg.exploration_sigma;
            mean.iter()
                .map(|m| crate::policy::explore(m, sigma, &mut self.action_rng))
                .collect()
        };

        lap(&mut self.stages.encode);
        // 3. Physics; s_{t+1} is the new frame, or the final frame of an episode that ended.
        let mut outs: Vec<StepOutcome> = Vec::with_capacity(n);
        self.env.step(&actions, &mut outs);
        lap(&mut self.stages.physics);
        let mut next_frames = Vec::new();
        self.env.render(&mut self.renderer, &mut next_frames)?;
        // s_{t+1} is `next_frames` unless an episode ended: then a copy with its final frame.
        let mut s_next = std::borrow::Cow::Borrowed(&next_frames[..]);
        if outs.iter().any(|o| o.done) {
            let mut finals = Vec::new();
            self.env.render_final(&mut self.renderer, &mut finals)?;
            let s = s_next.to_mut();
            for (e, o) in outs.iter().enumerate() {
                if o.done {
                    let r = e * FRAME_LEN..(e + 1) * FRAME_LEN;
                    s[r.clone()].copy_from_slice(&finals[r]);
                }
            }
        }

        lap(&mut self.stages.render);
        // 4. φ_{t+1}; the world model's update and r_int (Eq. 6-8).
        let phi_next = self.learner.encode(&s_next)?;
        lap(&mut self.stages.encode);
        let r_ext: Vec<f32> = outs.iter().map(|o| o.reward).collect();
        let terminal: Vec<bool> = outs.iter().map(|o| o.terminal).collect();
        let report = self.world_model.observe(&StepInputs {
            phi: &phi,
            action: &actions,
            r_ext: &r_ext,
            next_phi: &phi_next,
            terminal: &terminal,
        })?;
        self.losses.model_steps += report.model_steps;
        lap(&mut self.stages.world_model);

        // 5. Store the real transitions, r = r_ext + w·r_int.
        for e in 0..n {
            let r_int = self
                .r_int_baseline
                .centre(report.r_int[e], self.cfg.intrinsic_centering);
            let r = r_ext[e] + self.cfg.intrinsic_weight * r_int;
            let fr = e * FRAME_LEN..(e + 1) * FRAME_LEN;
            self.b_pixel.push(
                &self.frames[fr.clone()],
                actions[e],
                r,
                &s_next[fr],
                terminal[e],
            );
            self.b_latent.push(LatentTransition {
                phi: phi[e],
                a: actions[e],
                r,
                phi_next: phi_next[e],
                terminal: terminal[e],
                imagined: false,
            });
            self.running[e].int_return += report.r_int[e];
        }

        lap(&mut self.stages.replay);
        // 6. Imagination from (n_t, φ_t) of every environment (Algorithm 1), once
        //    `imagination_starts` environment steps have passed.
        let mut imagined: Vec<ImaginedTransition> = Vec::new();
        if self.env_steps >= self.cfg.imagination_starts {
            let starts: Vec<(u32, Latent)> = (0..n).map(|e| (report.nodes[e], phi[e])).collect();
            let mut actor_err = None;
            let learner = &self.learner;
            let depths = self.imagination.rollouts(
                &self.world_model,
                &starts,
                |latents: &[Latent]| match learner.act_mean(latents) {
                    Ok(a) => a,
                    Err(e) => {
                        actor_err = Some(e);
                        vec![[0.0; 2]; latents.len()]
                    }
                },
                &mut imagined,
            );
            if let Some(e) = actor_err {
                return Err(e.context("the actor failed during imagination"));
            }
            let d_max = self.imagination.d_max();
            for (run, &d) in self.running.iter_mut().zip(&depths) {
                run.rollouts += (d > 0) as usize;
                run.capped_rollouts += (d > 0 && d as usize == d_max) as usize;
            }
        }
        for t in &imagined {
            self.running[t.env as usize].imagined += 1;
            self.b_latent.push(LatentTransition {
                phi: t.phi,
                a: t.action,
                r: t.reward,
                phi_next: t.next_phi,
                terminal: t.terminal != 0,
                imagined: true,
            });
        }

        lap(&mut self.stages.imagination);
        // 7. Network updates at the configured ratios per real transition (Algorithm 2 lines
        //    18-19), once a buffer holds `learning_starts` transitions; nothing accrues before.
        //    Then line 20: one target update per real transition.
        let learning = self.b_pixel.len() >= self.cfg.learning_starts;
        if learning {
            self.ae_budget += n as f64 * self.cfg.ae_updates_per_transition;
            while self.ae_budget >= 1.0 {
                self.ae_budget -= 1.0;
                self.pixel_update()?;
            }
        }
        if self.b_latent.len() >= self.cfg.learning_starts {
            self.latent_budget += n as f64 * self.cfg.latent_updates_per_transition;
            while self.latent_budget >= 1.0 {
                self.latent_budget -= 1.0;
                self.latent_update()?;
            }
        }
        if learning && self.cfg.target_updates == TargetUpdates::PerTransition {
            for _ in 0..n {
                self.learner.update_target();
            }
            self.losses.target_updates += n as u64;
        }
        lap(&mut self.stages.learner);
        self.env_steps += n as u64;

        // 8. Finished episodes.
        let mut rows = Vec::new();
        for (e, o) in outs.iter().enumerate() {
            if o.done {
                let run = std::mem::take(&mut self.running[e]);
                rows.push(EpisodeRow {
                    episode: self.episodes,
                    env: e,
                    ext_return: o.episode_return,
                    int_return: run.int_return,
                    success: o.success,
                    toppled: o.toppled,
                    steps: o.episode_steps,
                    imagined: run.imagined,
                    itm_nodes: self.world_model.nodes(),
                    wall_s: self.wall_s(),
                    rollouts: run.rollouts,
                    capped_rollouts: run.capped_rollouts,
                });
                self.episodes += 1;
            }
        }
        self.frames = next_frames;
        Ok(rows)
    }

    /// One Eq. 5 update on a prioritized minibatch of B_pixel; new priorities |δ|.
    fn pixel_update(&mut self) -> Result<()> {
        let mut s = Sample::default();
        let beta = self.beta();
        self.b_pixel
            .per
            .sample(self.cfg.batch, beta, &mut self.replay_rng, &mut s);
        let b = &self.b_pixel;
        let mut fs = Vec::with_capacity(s.index.len() * FRAME_LEN);
        let mut fn_ = Vec::with_capacity(s.index.len() * FRAME_LEN);
        for &i in &s.index {
            fs.extend_from_slice(b.frame(i));
            fn_.extend_from_slice(b.next_frame(i));
        }
        let a: Vec<[f32; 2]> = s.index.iter().map(|&i| b.action(i)).collect();
        let r: Vec<f32> = s.index.iter().map(|&i| b.reward(i)).collect();
        let t: Vec<bool> = s.index.iter().map(|&i| b.terminal(i)).collect();
        let st = self
            .learner
            .pixel_update(&PixelBatch {
                s: &fs,
                s_next: &fn_,
                a: &a,
                r: &r,
                terminal: &t,
                weight: &s.weight,
            })
            .with_context(|| format!("pixel update after {} env steps", self.env_steps))?;
        for (&i, &d) in s.index.iter().zip(&st.td_error) {
            self.b_pixel.per.update(i, d);
        }
        self.update_target_after_update();
        self.losses.rec += st.rec_loss as f64;
        self.losses.critic += st.critic_loss as f64;
        self.losses.window_ae += 1;
        self.losses.ae_updates += 1;
        Ok(())
    }

    /// One latent critic + CACLA actor update on a prioritized minibatch of B_latent.
    fn latent_update(&mut self) -> Result<()> {
        let mut s = Sample::default();
        let beta = self.beta();
        self.b_latent
            .per
            .sample(self.cfg.batch, beta, &mut self.replay_rng, &mut s);
        let ts: Vec<&LatentTransition> = s.index.iter().map(|&i| self.b_latent.get(i)).collect();
        let phi: Vec<Latent> = ts.iter().map(|t| t.phi).collect();
        let phi_next: Vec<Latent> = ts.iter().map(|t| t.phi_next).collect();
        let a: Vec<[f32; 2]> = ts.iter().map(|t| t.a).collect();
        let r: Vec<f32> = ts.iter().map(|t| t.r).collect();
        let term: Vec<bool> = ts.iter().map(|t| t.terminal).collect();
        let st = self
            .learner
            .latent_update(&LatentBatch {
                phi: &phi,
                phi_next: &phi_next,
                a: &a,
                r: &r,
                terminal: &term,
                weight: &s.weight,
            })
            .with_context(|| format!("latent update after {} env steps", self.env_steps))?;
        for (&i, &d) in s.index.iter().zip(&st.td_error) {
            self.b_latent.per.update(i, d);
        }
        self.update_target_after_update();
        self.losses.latent_critic += st.critic_loss as f64;
        self.losses.actor += st.actor_loss as f64;
        self.losses.window_latent += 1;
        self.losses.latent_updates += 1;
        Ok(())
    }

    /// `target_updates = "per-update"`: a target update after each network update.
    fn update_target_after_update(&mut self) {
        if self.cfg.target_updates == TargetUpdates::PerUpdate {
            self.learner.update_target();
            self.losses.target_updates += 1;
        }
    }

    /// Transitions in B_pixel.
    pub fn pixel_len(&self) -> usize {
        self.b_pixel.len()
    }

    /// Transitions in B_latent (real and imagined).
    pub fn latent_len(&self) -> usize {
        self.b_latent.len()
    }

    /// Seconds of training so far (over every process of a resumed run).
    pub fn wall_s(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }
}

/// The header of `metrics.csv`: one row per finished episode ([`EpisodeRow`]). `rollouts` and
/// `capped_rollouts` were added in session 9, after the other columns; readers take columns by
/// name, and older runs lack those two.
pub const METRICS_HEADER: &str = "episode,env,ext_return,int_return,success,toppled,steps,imagined,itm_nodes,wall_s,rollouts,capped_rollouts";

/// One `metrics.csv` row.
fn metrics_line(r: &EpisodeRow) -> String {
    format!(
        "{},{},{},{},{},{},{},{},{},{:.3},{},{}",
        r.episode,
        r.env,
        r.ext_return,
        r.int_return,
        r.success as u8,
        r.toppled as u8,
        r.steps,
        r.imagined,
        r.itm_nodes,
        r.wall_s,
        r.rollouts,
        r.capped_rollouts
    )
}

/// The `metrics.csv` rows (no header) of episodes that ended in a run's last lockstep past its
/// target. They are not in `metrics.csv`, whose rows are the target's episodes; a resume that
/// raises the target logs those below the new one first.
pub const BEYOND_FILE: &str = "beyond.csv";

/// The rows of `dir`'s [`BEYOND_FILE`] (none when absent), each with its episode index.
fn read_beyond(dir: &Path) -> Result<Vec<(usize, String)>> {
    let p = dir.join(BEYOND_FILE);
    if !p.exists() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    text.lines()
        .filter(|l| !l.is_empty())
        .enumerate()
        .map(|(i, l)| {
            let e = l
                .split(',')
                .next()
                .and_then(|f| f.parse().ok())
                .with_context(|| format!("{} line {}: no episode index", p.display(), i + 1))?;
            Ok((e, l.to_string()))
        })
        .collect()
}

/// One `eval.csv` row: the mean action's episodes after `episodes` training episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Greedy {
    pub episodes: f64,
    pub success_rate: f64,
    pub mean_return: f64,
}

/// The rows of an `eval.csv` (none when the file is absent: runs of older versions).
pub fn read_greedy(path: &Path) -> Result<Vec<Greedy>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let rows = read_csv_columns(path, &text, &["episodes", "success_rate", "mean_return"])?;
    Ok(rows
        .into_iter()
        .map(|v| Greedy {
            episodes: v[0],
            success_rate: v[1],
            mean_return: v[2],
        })
        .collect())
}

/// The numeric columns `names` (found by the header's names) of every non-empty data row of
/// the CSV `text` read from `path`, in file order. Errors name the file and the missing column,
/// or the line and field that does not parse.
pub fn read_csv_columns(path: &Path, text: &str, names: &[&str]) -> Result<Vec<Vec<f64>>> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let c = names
        .iter()
        .map(|name| {
            header
                .iter()
                .position(|h| h == name)
                .with_context(|| format!("{} has no `{name}` column", path.display()))
        })
        .collect::<Result<Vec<usize>>>()?;
    lines
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, line)| {
            let f: Vec<&str> = line.split(',').collect();
            c.iter()
                .map(|&k| {
                    f.get(k).and_then(|v| v.parse().ok()).with_context(|| {
                        format!("{} line {}: bad field {}", path.display(), i + 2, k + 1)
                    })
                })
                .collect()
        })
        .collect()
}

/// CSV writers of a run directory, and its TensorBoard event file ([`crate::tensorboard`]): a
/// view of the CSV lines written, from [`RunFiles::start_tensorboard`] on.
pub struct RunFiles {
    pub dir: PathBuf,
    metrics: BufWriter<File>,
    losses: BufWriter<File>,
    eval: BufWriter<File>,
    tb: Option<(crate::tensorboard::EventWriter, crate::tensorboard::View)>,
    /// The `metrics.csv` lines of the lockstep being logged (its events go out with its
    /// `losses.csv` line).
    lockstep: Vec<String>,
}

/// The header of `losses.csv`: one row per step that ended an episode. The means since the
/// previous row of the losses and of φ's health, the counts since the run began of pixel and
/// latent updates, target updates (`target_updates`), local-model steps (`model_steps`) and
/// imagined rollouts ended at a step that was not stored (`imagined_rejected`: φ̂ or r̂ not
/// finite, or φ̂ matched no node), and the ITM threshold. The last three were added in
/// session 10; readers take columns by name.
pub const LOSSES_HEADER: &str = "env_steps,episodes,rec_loss,critic_loss,latent_critic_loss,actor_loss,ae_updates,latent_updates,latent_live,latent_spread,latent_cv,itm_threshold,target_updates,model_steps,imagined_rejected";

/// The header of `eval.csv`: one row per greedy evaluation (`eval_every`), after `episodes`
/// training episodes and `env_steps` environment steps.
pub const EVAL_HEADER: &str = "episodes,env_steps,success_rate,topple_rate,mean_return,mean_steps";

impl RunFiles {
    /// Creates `dir` and writes `config.toml`, and the headers of `metrics.csv`, `losses.csv`
    /// and `eval.csv`.
    pub fn create(dir: &Path, cfg: &TrainConfig) -> Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the run directory {}", dir.display()))?;
        crate::checkpoint::write_atomic(dir.join("config.toml"), cfg.to_toml()?.as_bytes())?;
        let open = |name: &str, header: &str| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            let mut f = BufWriter::new(
                File::create(&p).with_context(|| format!("cannot create {}", p.display()))?,
            );
            writeln!(f, "{header}")?;
            Ok(f)
        };
        let mut files = Self {
            metrics: open("metrics.csv", METRICS_HEADER)?,
            losses: open("losses.csv", LOSSES_HEADER)?,
            eval: open("eval.csv", EVAL_HEADER)?,
            dir: dir.to_path_buf(),
            tb: None,
            lockstep: Vec::new(),
        };
        // The headers are in the files from the start (a run read before its first episode).
        files.flush()?;
        Ok(files)
    }

    /// Reopens the files of a run being resumed, keeping the header and the first
    /// `metrics_rows` / `losses_rows` / `eval_rows` rows (rows written after the checkpoint are
    /// redone).
    pub fn reopen(dir: &Path, metrics_rows: u64, losses_rows: u64, eval_rows: u64) -> Result<Self> {
        let keep = |name: &str, rows: u64| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            let text = std::fs::read_to_string(&p)
                .with_context(|| format!("cannot read {} to resume", p.display()))?;
            let kept: Vec<&str> = text.lines().take(rows as usize + 1).collect();
            anyhow::ensure!(
                kept.len() == rows as usize + 1,
                "{} has {} rows, but the checkpoint counted {rows}",
                p.display(),
                kept.len().saturating_sub(1)
            );
            let mut body = kept.join("\n");
            body.push('\n');
            crate::checkpoint::write_atomic(&p, body.as_bytes())?;
            let f = std::fs::OpenOptions::new()
                .append(true)
                .open(&p)
                .with_context(|| format!("cannot reopen {}", p.display()))?;
            Ok(BufWriter::new(f))
        };
        Ok(Self {
            metrics: keep("metrics.csv", metrics_rows)?,
            losses: keep("losses.csv", losses_rows)?,
            eval: keep("eval.csv", eval_rows)?,
            dir: dir.to_path_buf(),
            tb: None,
            lockstep: Vec::new(),
        })
    }

    /// Writes the run's TensorBoard event file afresh from the CSVs as they are now (see
    /// [`crate::tensorboard::rebuild`]; a resume's rows past its checkpoint are already trimmed),
    /// and from here on appends the events of every line written. `envs` is N; `origin` the Unix
    /// time at which the run's training time was 0.
    pub fn start_tensorboard(&mut self, envs: usize, origin: f64) -> Result<()> {
        self.flush()?;
        self.tb = Some(crate::tensorboard::rebuild(&self.dir, envs, origin)?);
        self.lockstep.clear();
        Ok(())
    }

    pub fn episode(&mut self, r: &EpisodeRow) -> Result<()> {
        let line = metrics_line(r);
        writeln!(self.metrics, "{line}")?;
        if self.tb.is_some() {
            self.lockstep.push(line);
        }
        Ok(())
    }

    /// A `metrics.csv` row kept from an earlier call (see [`BEYOND_FILE`]).
    fn episode_line(&mut self, line: &str) -> Result<()> {
        writeln!(self.metrics, "{line}")?;
        Ok(())
    }

    /// One `losses.csv` row: the means over the steps since the previous row (and a new window).
    pub fn losses(&mut self, t: &mut Trainer) -> Result<()> {
        let (env_steps, episodes) = (t.env_steps, t.episodes);
        let (ae, latent) = (t.losses.ae_updates, t.losses.latent_updates);
        let (targets, model_steps) = (t.losses.target_updates, t.losses.model_steps);
        let rejected = t.imagination.rejected();
        let [rec, critic, latent_critic, actor, live, spread, cv] = t.losses.take_row();
        let threshold = t.world_model.threshold_sq();
        let line = format!(
            "{env_steps},{episodes},{rec},{critic},{latent_critic},{actor},{ae},{latent},{live},{spread},{cv},{threshold},{targets},{model_steps},{rejected}"
        );
        writeln!(self.losses, "{line}")?;
        if let Some((tb, view)) = &mut self.tb {
            let ended: Vec<&str> = self.lockstep.iter().map(String::as_str).collect();
            tb.write(&view.lockstep(&ended, &line)?)?;
            self.lockstep.clear();
        }
        Ok(())
    }

    /// One `eval.csv` row.
    pub fn eval(
        &mut self,
        episodes: usize,
        env_steps: u64,
        e: &crate::eval::EvalSummary,
    ) -> Result<()> {
        let line = format!(
            "{episodes},{env_steps},{},{},{},{}",
            e.success_rate, e.topple_rate, e.mean_return, e.mean_steps
        );
        writeln!(self.eval, "{line}")?;
        if let Some((tb, view)) = &mut self.tb {
            tb.write(&view.eval(&line)?)?;
        }
        Ok(())
    }

    /// Flushes the CSVs and the event file (once per lockstep that ended an episode, so
    /// TensorBoard shows a live run at least once per episode).
    pub fn flush(&mut self) -> Result<()> {
        self.metrics.flush()?;
        self.losses.flush()?;
        self.eval.flush()?;
        if let Some((tb, _)) = &mut self.tb {
            tb.flush()?;
        }
        Ok(())
    }

    /// [`RunFiles::flush`], then fsync of the three files: what a checkpoint about to be written
    /// counts is on disk before it (a crash of the machine, not only of the process, loses no
    /// counted row).
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        for (name, f) in [
            ("metrics.csv", &self.metrics),
            ("losses.csv", &self.losses),
            ("eval.csv", &self.eval),
        ] {
            f.get_ref()
                .sync_data()
                .with_context(|| format!("cannot sync {}", self.dir.join(name).display()))?;
        }
        if let Some((tb, _)) = &mut self.tb {
            tb.sync()?;
        }
        Ok(())
    }
}

/// What a finished run reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub episodes: usize,
    pub env_steps: u64,
    pub wall_s: f64,
    pub env_steps_per_s: f64,
    pub mean_ext_return: f64,
    pub success_rate: f64,
    pub itm_nodes: usize,
    /// The mean action's success rate and mean return in the run's last greedy evaluation
    /// (`eval.csv`), when it made one.
    pub greedy_success_rate: Option<f64>,
    pub greedy_mean_return: Option<f64>,
}

/// How [`run`] runs.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Show a progress bar.
    pub progress: bool,
    /// Continue the run in `out` from its checkpoint instead of starting afresh.
    pub resume: bool,
    /// Start afresh in a directory that holds a run (its checkpoint), replacing it; without it
    /// that is an error, so no run is lost to a repeated command.
    pub overwrite: bool,
    /// Stop right after the first checkpoint at or past this many episodes, as a kill would
    /// (for tests of `--resume`).
    pub halt_after_checkpoint: Option<usize>,
}

/// Runs a whole training job into `out` (or continues it with `opts.resume`), checkpointing
/// every `checkpoint_every` episodes and at the end. A new run saves `scene` as
/// `out/scene.toml`; a resume checks `scene` against it (runs of older versions have none).
pub fn run(
    cfg: TrainConfig,
    scene: &SceneSpec,
    device: &ComputeDevice,
    out: &Path,
    opts: &RunOptions,
) -> Result<TrainSummary> {
    let ckpt = out.join(CHECKPOINT_FILE);
    let saved_scene = out.join(SCENE_FILE);
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the run directory {}", out.display()))?;
    let _lock = lock_run_dir(out)?;
    // A run killed before its first checkpoint has nothing to continue from: it starts again.
    let resume = opts.resume && ckpt.exists();
    if opts.resume && !resume {
        eprintln!(
            "{}: no checkpoint yet, so the run starts again from its beginning",
            out.display()
        );
    }
    if !opts.resume && ckpt.exists() && !opts.overwrite {
        bail!(
            "{} already holds a run (its {CHECKPOINT_FILE}): continue it with `lagrasp train \
             --resume {}`, write the new one elsewhere with --out, or replace it with --overwrite",
            out.display(),
            out.display()
        );
    }
    if opts.resume {
        scene.ensure_saved_matches(
            &saved_scene,
            out,
            "resume it without --scene, or with that file",
        )?;
    }
    let (mut t, mut files) = if resume {
        let t = Trainer::resume(&ckpt, scene, device, Some(cfg.episodes))?;
        let files = RunFiles::reopen(out, t.metrics_rows, t.losses_rows, t.eval_rows)?;
        (t, files)
    } else {
        // The trainer first (the config's checks and memory), then the files. The old run's
        // checkpoint goes before anything else changes, so a kill in between never pairs it
        // with the new run's files; the scene before the config, so a directory with a
        // config.toml always has the scene it ran on.
        let t = Trainer::new(cfg, scene, device)?;
        for stale in [CHECKPOINT_FILE, POLICY_FILE, BEYOND_FILE] {
            crate::checkpoint::remove_if_exists(out.join(stale))?;
        }
        scene.save(&saved_scene)?;
        let files = RunFiles::create(out, &t.cfg)?;
        (t, files)
    };
    let bar = if opts.progress {
        indicatif::ProgressBar::new(t.cfg.episodes as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} episodes {elapsed_precise} {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    // Episodes past an earlier target that a finished call ended: on resume, log those below
    // the target now (they follow the logged rows; those already logged after the file was
    // written are skipped), keep the rest for a later raise. The file changes only when a call
    // finishes, so a kill in between loses nothing.
    let prior = if resume {
        read_beyond(out)?
    } else {
        Vec::new()
    };
    let mut beyond: Vec<(usize, String)> = Vec::new();
    for (e, line) in prior {
        if (e as u64) < t.metrics_rows {
            continue;
        }
        if e < t.cfg.episodes {
            anyhow::ensure!(
                e as u64 == t.metrics_rows,
                "{}: episode {e} follows {} logged rows",
                out.join(BEYOND_FILE).display(),
                t.metrics_rows
            );
            files.episode_line(&line)?;
            t.metrics_rows += 1;
        } else {
            beyond.push((e, line));
        }
    }
    // TensorBoard: the event file from the CSVs as they now stand, then live.
    files.start_tensorboard(t.cfg.envs, crate::tensorboard::unix_now() - t.wall_s())?;
    let every = t.cfg.checkpoint_every;
    let mut next_ckpt = (t.episodes / every + 1) * every;
    let mut recent: Vec<bool> = Vec::new();
    let mut greedy: Option<f64> = None;
    while t.episodes < t.cfg.episodes {
        let rows = t.step()?;
        for r in &rows {
            if r.episode >= t.cfg.episodes {
                beyond.push((r.episode, metrics_line(r)));
                continue;
            }
            files.episode(r)?;
            t.metrics_rows += 1;
            recent.push(r.success);
        }
        if rows.is_empty() {
            continue;
        }
        files.losses(&mut t)?;
        t.losses_rows += 1;
        let every_eval = t.cfg.eval_every as u64;
        if every_eval > 0 && t.episodes as u64 / every_eval > t.eval_mark / every_eval {
            // Once per multiple of `eval_every` passed (several may pass in one lockstep: one
            // evaluation, at the last of them).
            t.eval_mark = t.episodes as u64 / every_eval * every_eval;
            let e = t.greedy_eval(scene)?;
            files.eval(t.eval_mark as usize, t.env_steps, &e)?;
            t.eval_rows += 1;
            greedy = Some(e.success_rate);
        }
        files.flush()?;
        let last: Vec<&bool> = recent.iter().rev().take(100).collect();
        let rate = last.iter().filter(|&&&s| s).count() as f64 / last.len().max(1) as f64;
        bar.set_position(t.episodes.min(t.cfg.episodes) as u64);
        let greedy_msg = greedy.map_or(String::new(), |g| format!("  greedy {:.0}%", 100.0 * g));
        bar.set_message(format!(
            "success(100) {:.0}%{greedy_msg}  {:.1} steps/s  nodes {}",
            100.0 * rate,
            t.env_steps as f64 / t.wall_s(),
            t.world_model.nodes()
        ));
        if t.episodes >= next_ckpt && t.episodes < t.cfg.episodes {
            files.sync()?;
            t.save(&ckpt)?;
            next_ckpt = (t.episodes / every + 1) * every;
            if opts.halt_after_checkpoint.is_some_and(|h| t.episodes >= h) {
                bar.abandon();
                return summary(&t, out);
            }
        }
    }
    bar.finish();
    files.sync()?;
    t.save(&ckpt)?;
    let beyond_path = out.join(BEYOND_FILE);
    if beyond.is_empty() {
        crate::checkpoint::remove_if_exists(&beyond_path)?;
    } else {
        beyond.sort_by_key(|b| b.0);
        let text: String = beyond.iter().map(|b| format!("{}\n", b.1)).collect();
        crate::checkpoint::write_atomic(&beyond_path, text.as_bytes())?;
    }
    summary(&t, out)
}

/// The lock file of a run directory (see [`lock_run_dir`]).
pub const LOCK_FILE: &str = ".lock";

/// Takes the run directory `dir` for this process: an exclusive lock on `dir/.lock`, held while
/// the returned file lives and released by the OS when the process ends, however it ends. A
/// second process on the same directory (a resume while the killed run's wrapper still runs it,
/// a repeated command) is refused instead of interleaving its rows with the first's.
pub fn lock_run_dir(dir: &Path) -> Result<File> {
    let p = dir.join(LOCK_FILE);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .with_context(|| format!("cannot open the lock file {}", p.display()))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => bail!(
            "{} is in use by another lagrasp process (it holds {}); wait for it or stop it",
            dir.display(),
            p.display()
        ),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", p.display()))
        }
    }
}

/// The summary of a run, from its `metrics.csv` (so a resumed run counts every episode).
fn summary(t: &Trainer, out: &Path) -> Result<TrainSummary> {
    let p = out.join("metrics.csv");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let (mut n, mut sum_ret, mut successes) = (0usize, 0f64, 0usize);
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 5 {
            continue;
        }
        n += 1;
        sum_ret += f[2].parse::<f64>().unwrap_or(f64::NAN);
        successes += (f[4] == "1") as usize;
    }
    // The last greedy evaluation (a missing or unreadable eval.csv: none).
    let last_eval = read_greedy(&out.join("eval.csv"))
        .ok()
        .and_then(|g| g.last().copied());
    Ok(TrainSummary {
        greedy_success_rate: last_eval.map(|g| g.success_rate),
        greedy_mean_return: last_eval.map(|g| g.mean_return),
        episodes: n,
        env_steps: t.env_steps,
        wall_s: t.wall_s(),
        env_steps_per_s: t.env_steps as f64 / t.wall_s(),
        mean_ext_return: sum_ret / n.max(1) as f64,
        success_rate: successes as f64 / n.max(1) as f64,
        itm_nodes: t.world_model.nodes(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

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
