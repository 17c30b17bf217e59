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
//!    B_latent (on `--device gpu` the local models are evaluated by their shader, one dispatch
//!    per depth level for all environments' rollouts);
//! 7. update: encoder/decoder/critic on minibatches of B_pixel (Eq. 5) and the critic head and
//!    CACLA actor on minibatches of B_latent (Eq. 2-4), at the configured ratios per transition
//!    (none before a buffer holds `learning_starts`); then one Polyak step of the targets f′ and
//!    V′ per real transition (Algorithm 2 line 20; `target_updates`);
//! 8. account finished episodes: one row each in `metrics.csv`.
//!
//! Architecture Invariant: this is the only module that wires sim, render, world model,
//! imagination and the learner together.

use std::borrow::Cow;
use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::agent::cacla::{Frames, LatentBatch, PixelBatch, UpdateStats};
use crate::agent::learner::{Learner, LearnerBackend};
use crate::agent::replay::{LatentReplay, LatentTransition, PixelReplay, Sample};
use crate::config::{TargetUpdates, TimeLimit, TrainConfig};
use crate::gpu::ComputeDevice;
use crate::imagination::{Clock, Imagination, ImaginationKind, ImaginedTransition};
use crate::render::{Renderer, FRAME_LEN};
use crate::run_dir::{
    lock_run_dir, metrics_line, read_beyond, read_greedy, save_policy, write_beyond, EpisodeRow,
    LossesRow, RunFiles, BEYOND_FILE, CHECKPOINT_FILE, POLICY_FILE, SCENE_FILE,
};
use crate::run_state::{Losses, Running, TrainerState};
use crate::scene::SceneSpec;
use crate::sim::{env_seed, StepOutcome, VecEnv};
use crate::world_model::gpu::GpuLocalModels;
use crate::world_model::intrinsic::IntrinsicBaseline;
use crate::world_model::local_models::{Query, OUT};
use crate::world_model::{Action, Latent, StepInputs, WorldModel};

/// Salt of the trainer's own RNG stream (exploration noise and replay sampling).
const TRAINER_SEED_SALT: u64 = 0x7472_6169_6e65_7231;
/// The seed of the greedy evaluation's environments, the same for every run (not the run's
/// seed: the evaluation's episodes are a fixed test set).
pub const EVAL_SEED: u64 = 0x6576_616c_7365_7431;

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
    /// On `--device gpu`, the GPU twin that evaluates the local models in imagination (one
    /// dispatch per depth level); re-synced before each lockstep's rollouts with the models
    /// that changed (not checkpointed: a resumed run uploads them all).
    gpu_models: Option<GpuLocalModels>,
    b_pixel: PixelReplay,
    /// Under `observation = "state"`, B_pixel's place: the real transitions as latent ones,
    /// for the critic head's update that stands in for Eq. 5 (capacity `pixel_buffer`; empty
    /// under `pixels`).
    b_real: LatentReplay,
    b_latent: LatentReplay,
    /// Draws the behaviour's actions (uniform during `random_steps`, then the Gaussian noise),
    /// and nothing else: every variant of a seed acts on the same random numbers (common
    /// random numbers), however differently its buffers fill.
    action_rng: Pcg64,
    /// Draws PER's minibatches.
    replay_rng: Pcg64,
    /// s_t of every environment, `[N, 3, 32, 64]` u8 (empty under `observation = "state"`).
    frames: Vec<u8>,
    /// φ_t of every environment under `observation = "state"` (empty under `pixels`): the
    /// worlds' state observations, recomputed from the restored worlds on resume.
    states: Vec<Latent>,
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
    /// Instrumentation (not checkpointed; `None` in every run): see [`PixelObserver`].
    pub pixel_observer: Option<PixelObserver>,
    /// φ's live units at the latest step (of 16; `None` under `observation = "state"`), for
    /// `latent_live_floor`. Not checkpointed: every step sets it before its row is written.
    pub latent_live_units: Option<usize>,
    /// The critic head's live hidden units (of 20, [`Learner::critic_live`]) on the φ_t of the
    /// latest step, after its updates, where it ended an episode (`None` at other steps), for
    /// `losses.csv`'s `critic_live`. Not checkpointed, like `latent_live_units`.
    pub critic_live_units: Option<usize>,
}

/// An observer of every Eq. 5 update on pixels, for instrumentation
/// (`examples/latent_probe.rs`): called with the learner and the minibatch just before the
/// update (`None`) and just after it (`Some` of its stats). It sees the learner read-only and
/// draws no RNG of the run, so a run with one trains the same bits as a run without.
pub type PixelObserver = Box<dyn FnMut(&Learner, &PixelBatch, Option<&UpdateStats>) + Send>;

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
        let mut env = VecEnv::new(scene, n, cfg.seed, threads)?;
        env.state_spec = cfg.state_spec();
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
        let (mut frames, mut states) = (Vec::new(), Vec::new());
        match env.state_spec {
            None => env.render(&mut renderer, &mut frames)?,
            Some(spec) => states = env.states(spec),
        }
        Ok(Self {
            b_pixel: PixelReplay::new(cfg.pixel_buffer, cfg.per.clone()),
            b_real: LatentReplay::new(cfg.pixel_buffer, cfg.per.clone()),
            states,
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
            gpu_models: gpu_models(device, &cfg)?,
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
            pixel_observer: None,
            latent_live_units: None,
            critic_live_units: None,
            cfg,
        })
    }

    /// Writes the whole state to `path` atomically (temp file + rename): networks, optimisers,
    /// world model, imagination RNGs, replay buffers, the worlds mid-episode, RNGs and counters.
    pub fn save(&self, path: &Path) -> Result<()> {
        let learner = self.learner.state()?;
        if let Some(dir) = path.parent() {
            save_policy(dir, &self.cfg.cacla, self.learner.networks())?;
        }
        TrainerState {
            cfg: Cow::Borrowed(&self.cfg),
            env: self.env.snapshots(),
            frames: Cow::Borrowed(&self.frames),
            learner,
            world_model: Cow::Borrowed(&self.world_model),
            imagination: Cow::Borrowed(&self.imagination),
            b_pixel: Cow::Borrowed(&self.b_pixel),
            b_real: Cow::Borrowed(&self.b_real),
            b_latent: Cow::Borrowed(&self.b_latent),
            action_rng: Cow::Borrowed(&self.action_rng),
            replay_rng: Cow::Borrowed(&self.replay_rng),
            running: Cow::Borrowed(&self.running),
            r_int_baseline: Cow::Borrowed(&self.r_int_baseline),
            ae_budget: self.ae_budget,
            latent_budget: self.latent_budget,
            env_steps: self.env_steps,
            episodes: self.episodes,
            losses: Cow::Borrowed(&self.losses),
            wall_s: self.wall_s(),
            metrics_rows: self.metrics_rows,
            losses_rows: self.losses_rows,
            eval_rows: self.eval_rows,
            eval_mark: self.eval_mark,
        }
        .save(path)
    }

    /// A trainer continued from the checkpoint at `path` (its config is the one saved with it,
    /// except `episodes`, which `episodes` may raise).
    pub fn resume(
        path: &Path,
        scene: &SceneSpec,
        device: &ComputeDevice,
        episodes: Option<usize>,
    ) -> Result<Self> {
        let st = TrainerState::load(path)?;
        // Resolved before `episodes` changes: β's horizon stays the run's first target.
        let mut cfg = st.cfg.clone().into_owned().resolved();
        if let Some(e) = episodes {
            cfg.episodes = e;
        }
        // What the checkpoint does not hold (its format predates them), from the run's
        // config.toml beside it.
        if let Some(saved) = path.parent().map(|d| d.join("config.toml")) {
            if saved.exists() {
                cfg.take_text_only(&TrainConfig::load(&saved)?);
            }
        }
        cfg.validate()
            .with_context(|| format!("the config saved in {}", path.display()))?;
        st.check(&cfg)
            .with_context(|| format!("{}: the checkpoint disagrees with itself", path.display()))?;
        // The buffers and networks are in memory already (decoded within the file's length);
        // `VecEnv::restore` checks the worlds it is about to build.
        let threads = crate::sim::threads_or_all(cfg.threads);
        let mut env = VecEnv::restore(scene, &st.env, threads)
            .with_context(|| format!("cannot restore the worlds of {}", path.display()))?;
        env.state_spec = cfg.state_spec();
        let states = env.state_spec.map_or(Vec::new(), |spec| env.states(spec));
        let renderer = Renderer::new(device, scene)?;
        let backend = LearnerBackend::for_device(device)?;
        let mut learner = Learner::from_state(cfg.cacla.clone(), &backend, st.learner)
            .with_context(|| format!("cannot restore the networks from {}", path.display()))?;
        // The Eq. 5 updates so far (`cacla.encoder_delay`; the burn learner does not keep it).
        learner.set_pixel_updates(st.losses.ae_updates);
        Ok(Self {
            env,
            renderer,
            learner,
            world_model: st.world_model.into_owned(),
            imagination: st.imagination.into_owned(),
            gpu_models: gpu_models(device, &cfg)?,
            b_pixel: st.b_pixel.into_owned(),
            b_real: st.b_real.into_owned(),
            states,
            b_latent: st.b_latent.into_owned(),
            action_rng: st.action_rng.into_owned(),
            replay_rng: st.replay_rng.into_owned(),
            frames: st.frames.into_owned(),
            running: st.running.into_owned(),
            r_int_baseline: st.r_int_baseline.into_owned(),
            ae_budget: st.ae_budget,
            latent_budget: st.latent_budget,
            env_steps: st.env_steps,
            episodes: st.episodes,
            losses: st.losses.into_owned(),
            started: Instant::now(),
            wall_before: st.wall_s,
            metrics_rows: st.metrics_rows,
            losses_rows: st.losses_rows,
            eval_rows: st.eval_rows,
            eval_mark: st.eval_mark,
            stages: StageTimes::default(),
            pixel_observer: None,
            latent_live_units: None,
            critic_live_units: None,
            cfg,
        })
    }

    /// The greedy evaluation of the current actor (`eval_every`): `eval_episodes` episodes of
    /// the mean action Ac(f(s)) on `scene`, in environments seeded with [`EVAL_SEED`], so every
    /// evaluation of every run plays the same episodes. Nothing learns and no RNG of the run is
    /// drawn, so the training that follows is the same with or without it.
    pub fn greedy_eval(&mut self, scene: &SceneSpec) -> Result<crate::eval::EvalSummary> {
        let (learner, renderer) = (&self.learner, &mut self.renderer);
        let spec = self.cfg.state_spec();
        let mut frames = Vec::new();
        let records = crate::eval::run_episodes_with(
            scene,
            self.cfg.eval_episodes,
            self.cfg.envs,
            EVAL_SEED,
            crate::sim::threads_or_all(self.cfg.threads),
            |env, out| {
                let phi = match spec {
                    Some(spec) => env.states(spec),
                    None => {
                        env.render(renderer, &mut frames)?;
                        learner.encode(&frames)?
                    }
                };
                *out = learner.act_mean(&phi)?;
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
        // 1. φ_t = f(s_t), or the worlds' state under `observation = "state"`.
        let spec = self.env.state_spec;
        let phi = match spec {
            Some(_) => self.states.clone(),
            None => self.learner.encode(&self.frames)?,
        };
        let live = self.losses.step_latents(&phi);
        // `latent_live_floor`: the live units of the encoder's φ (none under `state`).
        self.latent_live_units = (spec.is_none())
            .then(|| (live * crate::world_model::LATENT_DIM as f32).round() as usize);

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
        if spec.is_none() {
            self.env.render(&mut self.renderer, &mut next_frames)?;
        }
        // s_{t+1} is `next_frames` unless an episode ended: then a copy with its final frame.
        let mut s_next = std::borrow::Cow::Borrowed(&next_frames[..]);
        if spec.is_none() && outs.iter().any(|o| o.done) {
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
        // 4. φ_{t+1} (under `state`: the worlds' state after the step, before any reset); the
        //    world model's update and r_int (Eq. 6-8).
        let phi_next = match spec {
            Some(_) => outs.iter().map(|o| o.state).collect(),
            None => self.learner.encode(&s_next)?,
        };
        lap(&mut self.stages.encode);
        let r_ext: Vec<f32> = outs.iter().map(|o| o.reward).collect();
        let terminal: Vec<bool> = outs.iter().map(|o| o.terminal).collect();
        // What the critic's targets take as terminal: the absorbing ends, and the time limit
        // too under `time_limit = "terminal"`.
        let stored_terminal: Vec<bool> = outs
            .iter()
            .map(|o| o.terminal || (o.done && self.cfg.time_limit == TimeLimit::Terminal))
            .collect();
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
            let mut r_int = report.r_int[e];
            if self.cfg.intrinsic_minmax {
                r_int = self.r_int_baseline.min_max(r_int);
            }
            let r_int = self
                .r_int_baseline
                .centre(r_int, self.cfg.intrinsic_centering);
            let r = r_ext[e] + self.cfg.intrinsic_weight * r_int;
            let real = LatentTransition {
                phi: phi[e],
                a: actions[e],
                r,
                phi_next: phi_next[e],
                terminal: stored_terminal[e],
                imagined: false,
            };
            if spec.is_some() {
                self.b_real.push(real);
            } else {
                let fr = e * FRAME_LEN..(e + 1) * FRAME_LEN;
                self.b_pixel.push(
                    &self.frames[fr.clone()],
                    actions[e],
                    r,
                    &s_next[fr],
                    stored_terminal[e],
                );
            }
            self.b_latent.push(real);
            self.running[e].int_return += report.r_int[e];
        }

        lap(&mut self.stages.replay);
        // 6. Imagination from (n_t, φ_t) of every environment (Algorithm 1), once
        //    `imagination_starts` environment steps have passed.
        let mut imagined: Vec<ImaginedTransition> = Vec::new();
        if self.env_steps >= self.cfg.imagination_starts {
            let starts: Vec<(u32, Latent)> = (0..n).map(|e| (report.nodes[e], phi[e])).collect();
            // `imagined_time_limit`: T − t from φ_t (`episode_steps` counts this step, t + 1).
            let max_steps = self.env.worlds()[0].scene().task.max_steps;
            let steps_left: Vec<u32> = outs
                .iter()
                .map(|o| (max_steps + 1).saturating_sub(o.episode_steps).max(1))
                .collect();
            let clock = self.cfg.imagined_time_limit.then_some(Clock {
                steps_left: &steps_left,
                terminal: self.cfg.time_limit == TimeLimit::Terminal,
            });
            let (mut actor_err, mut eval_err) = (None, None);
            let learner = &self.learner;
            let actor = |latents: &[Latent]| match learner.act_mean(latents) {
                Ok(a) => a,
                Err(e) => {
                    actor_err = Some(e);
                    vec![[0.0; 2]; latents.len()]
                }
            };
            let depths = match &mut self.gpu_models {
                None => {
                    let models = self.world_model.models();
                    self.imagination.rollouts_within(
                        &self.world_model,
                        &starts,
                        clock,
                        actor,
                        |q: &[Query], o: &mut Vec<[f32; OUT]>| models.evaluate_into(q, o),
                        &mut imagined,
                    )
                }
                Some(gpu) => {
                    // The GPU copy gets the models that changed since the last lockstep.
                    let dirty = self.world_model.take_dirty();
                    gpu.sync(self.world_model.models(), &dirty)?;
                    self.imagination.rollouts_within(
                        &self.world_model,
                        &starts,
                        clock,
                        actor,
                        |q: &[Query], o: &mut Vec<[f32; OUT]>| {
                            if let Err(e) = gpu.evaluate_into(q, o) {
                                // Non-finite predictions end every rollout unstored; the
                                // error stops the step below.
                                eval_err.get_or_insert(e);
                                o.clear();
                                o.resize(q.len(), [f32::NAN; OUT]);
                            }
                        },
                        &mut imagined,
                    )
                }
            };
            if let Some(e) = actor_err {
                return Err(e.context("the actor failed during imagination"));
            }
            if let Some(e) = eval_err {
                return Err(e.context("the GPU local models failed during imagination"));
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
        let learning = self.b_pixel.len().max(self.b_real.len()) >= self.cfg.learning_starts;
        if learning {
            self.ae_budget += n as f64 * self.cfg.ae_updates_per_transition;
            while self.ae_budget >= 1.0 {
                self.ae_budget -= 1.0;
                match spec {
                    None => self.pixel_update()?,
                    Some(_) => self.real_critic_update()?,
                }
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
        // Where the critic head is dead: `losses.csv`'s `critic_live`, at the steps that write
        // a row (those that end an episode).
        self.critic_live_units = match outs.iter().any(|o| o.done) {
            true => Some(self.learner.critic_live(&phi)?),
            false => None,
        };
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
        match spec {
            None => self.frames = next_frames,
            Some(spec) => self.states = self.env.states(spec),
        }
        Ok(rows)
    }

    /// `observation = "state"`'s Eq. 5 update: the critic head alone on a prioritized
    /// minibatch of the real transitions (no encoder, no decoder; `rec_loss` 0).
    fn real_critic_update(&mut self) -> Result<()> {
        let beta = self.beta();
        let st = prioritized_update(
            &mut self.b_real,
            &mut self.replay_rng,
            self.cfg.batch,
            beta,
            |b| self.learner.critic_update(b),
        )
        .with_context(|| format!("critic update after {} env steps", self.env_steps))?;
        self.update_target_after_update();
        self.losses.pixel_update(st.rec_loss, st.critic_loss);
        Ok(())
    }

    /// One Eq. 5 update on a prioritized minibatch of B_pixel; new priorities |δ|.
    fn pixel_update(&mut self) -> Result<()> {
        let mut s = Sample::default();
        let beta = self.beta();
        self.b_pixel
            .per
            .sample(self.cfg.batch, beta, &mut self.replay_rng, &mut s);
        let b = &self.b_pixel;
        // The frames where the buffer keeps them (no copy into the minibatch).
        let fs: Vec<&[u8]> = s.index.iter().map(|&i| b.frame(i)).collect();
        let fn_: Vec<&[u8]> = s.index.iter().map(|&i| b.next_frame(i)).collect();
        let a: Vec<[f32; 2]> = s.index.iter().map(|&i| b.action(i)).collect();
        let r: Vec<f32> = s.index.iter().map(|&i| b.reward(i)).collect();
        let t: Vec<bool> = s.index.iter().map(|&i| b.terminal(i)).collect();
        let batch = PixelBatch {
            s: Frames::Each(&fs),
            s_next: Frames::Each(&fn_),
            a: &a,
            r: &r,
            terminal: &t,
            weight: &s.weight,
        };
        if let Some(o) = &mut self.pixel_observer {
            o(&self.learner, &batch, None);
        }
        let st = self
            .learner
            .pixel_update(&batch)
            .with_context(|| format!("pixel update after {} env steps", self.env_steps))?;
        if let Some(o) = &mut self.pixel_observer {
            o(&self.learner, &batch, Some(&st));
        }
        for (&i, &d) in s.index.iter().zip(&st.td_error) {
            self.b_pixel.per.update(i, d);
        }
        self.update_target_after_update();
        self.losses.pixel_update(st.rec_loss, st.critic_loss);
        Ok(())
    }

    /// One latent critic + CACLA actor update on a prioritized minibatch of B_latent.
    fn latent_update(&mut self) -> Result<()> {
        let beta = self.beta();
        let st = prioritized_update(
            &mut self.b_latent,
            &mut self.replay_rng,
            self.cfg.batch,
            beta,
            |b| self.learner.latent_update(b),
        )
        .with_context(|| format!("latent update after {} env steps", self.env_steps))?;
        self.update_target_after_update();
        self.losses.latent_update(st.critic_loss, st.actor_loss);
        Ok(())
    }

    /// `target_updates = "per-update"`: a target update after each network update.
    fn update_target_after_update(&mut self) {
        if self.cfg.target_updates == TargetUpdates::PerUpdate {
            self.learner.update_target();
            self.losses.target_updates += 1;
        }
    }

    /// The `losses.csv` row of this step: the counts so far and the window's means (a new
    /// window starts).
    pub fn losses_row(&mut self) -> LossesRow {
        LossesRow {
            env_steps: self.env_steps,
            episodes: self.episodes,
            ae_updates: self.losses.ae_updates,
            latent_updates: self.losses.latent_updates,
            target_updates: self.losses.target_updates,
            model_steps: self.losses.model_steps,
            imagined_rejected: self.imagination.rejected(),
            itm_threshold: self.world_model.threshold_sq(),
            latent_low: self
                .latent_live_units
                .map(|n| n < self.cfg.latent_live_floor),
            critic_live: self
                .critic_live_units
                .map(|n| n as f32 / crate::agent::nets::HEAD_HIDDEN as f32),
            means: self.losses.take_row(),
        }
    }

    /// Real transitions in B_pixel (under `observation = "state"`: in its latent stand-in).
    pub fn pixel_len(&self) -> usize {
        self.b_pixel.len().max(self.b_real.len())
    }

    /// B_latent: the real transitions of each lockstep in environment order, then its
    /// imagined ones (tests read what a run stores).
    pub fn b_latent(&self) -> &LatentReplay {
        &self.b_latent
    }

    /// The N environments.
    pub fn env(&self) -> &VecEnv {
        &self.env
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

/// A latent minibatch's columns, gathered from its transitions.
struct LatentColumns {
    phi: Vec<Latent>,
    phi_next: Vec<Latent>,
    a: Vec<[f32; 2]>,
    r: Vec<f32>,
    terminal: Vec<bool>,
}

impl LatentColumns {
    fn of(ts: &[&LatentTransition]) -> Self {
        Self {
            phi: ts.iter().map(|t| t.phi).collect(),
            phi_next: ts.iter().map(|t| t.phi_next).collect(),
            a: ts.iter().map(|t| t.a).collect(),
            r: ts.iter().map(|t| t.r).collect(),
            terminal: ts.iter().map(|t| t.terminal).collect(),
        }
    }

    fn batch<'a>(&'a self, weight: &'a [f32]) -> LatentBatch<'a> {
        LatentBatch {
            phi: &self.phi,
            phi_next: &self.phi_next,
            a: &self.a,
            r: &self.r,
            terminal: &self.terminal,
            weight,
        }
    }
}

/// The GPU twin of the local models for imagination on `device`: none on the CPU, and none for
/// a run that never imagines (`none`, or D_max 0), so such a run uploads no model rows.
fn gpu_models(device: &ComputeDevice, cfg: &TrainConfig) -> Result<Option<GpuLocalModels>> {
    let imagines = cfg.variant != ImaginationKind::None && cfg.world_model.d_max > 0;
    Ok(match device {
        ComputeDevice::Gpu(ctx) if imagines => Some(GpuLocalModels::new(ctx.clone())?),
        _ => None,
    })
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
    /// The VecEnv's threads (`threads` of the config) for this call, a resumed run's too:
    /// `reproduce --jobs J` divides the cores among its jobs. Results do not depend on it.
    pub threads: Option<usize>,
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
    std::fs::create_dir_all(out)
        .with_context(|| format!("cannot create the run directory {}", out.display()))?;
    let _lock = lock_run_dir(out)?;
    run_locked(cfg, scene, device, out, opts)
}

/// [`run`] in a run directory that exists and whose lock ([`lock_run_dir`]) the caller holds
/// (`reproduce`, which keeps it until the run's `done.json` is written).
pub fn run_locked(
    cfg: TrainConfig,
    scene: &SceneSpec,
    device: &ComputeDevice,
    out: &Path,
    opts: &RunOptions,
) -> Result<TrainSummary> {
    let ckpt = out.join(CHECKPOINT_FILE);
    let saved_scene = out.join(SCENE_FILE);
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
        let mut t = Trainer::resume(&ckpt, scene, device, Some(cfg.episodes))?;
        if let Some(k) = opts.threads {
            t.cfg.threads = k;
            t.env.set_threads(crate::sim::threads_or_all(k))?;
        }
        let files = RunFiles::reopen(out, t.metrics_rows, t.losses_rows, t.eval_rows)?;
        // config.toml says what the run is now: a resume may raise `episodes` or change
        // `threads` (β's horizon, `beta_anneal_episodes`, stays the first call's).
        crate::run_dir::write_config(out, &t.cfg)?;
        (t, files)
    } else {
        // The trainer first (the config's checks and memory), then the files. The old run's
        // checkpoint goes before anything else changes, so a kill in between never pairs it
        // with the new run's files; the scene before the config, so a directory with a
        // config.toml always has the scene it ran on.
        let mut cfg = cfg;
        if let Some(k) = opts.threads {
            cfg.threads = k;
        }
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
    // Whether the latest row was below `latent_live_floor` (the log says each change).
    let mut latent_low = false;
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
        let row = t.losses_row();
        if let Some(low) = row.latent_low {
            if low != latent_low {
                latent_low = low;
                let n = t.latent_live_units.unwrap_or(0);
                let floor = t.cfg.latent_live_floor;
                if low {
                    eprintln!(
                        "{}: φ has {n} live units of 16 at env step {} (below `latent_live_floor` \
                         = {floor}): the encoder is going blind; losses.csv flags the rows \
                         (`latent_low`)",
                        out.display(),
                        t.env_steps
                    );
                } else {
                    eprintln!(
                        "{}: φ has {n} live units of 16 again at env step {} (`latent_live_floor` \
                         = {floor})",
                        out.display(),
                        t.env_steps
                    );
                }
            }
        }
        files.losses(&row)?;
        t.losses_rows += 1;
        let every_eval = t.cfg.eval_every as u64;
        if every_eval > 0 && t.episodes as u64 / every_eval > t.eval_mark / every_eval {
            // Once per multiple of `eval_every` passed (several may pass in one lockstep: one
            // evaluation, at the last of them).
            t.eval_mark = t.episodes as u64 / every_eval * every_eval;
            let e = t.greedy_eval(scene)?;
            let rates = [e.success_rate, e.topple_rate, e.mean_return, e.mean_steps];
            files.eval(t.eval_mark as usize, t.env_steps, rates)?;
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
    write_beyond(out, beyond)?;
    summary(&t, out)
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

/// One update `f` on a prioritized minibatch of `batch` transitions of a latent buffer (B_latent,
/// or the real transitions of `observation = "state"`), drawn at importance exponent `beta`; the
/// sampled transitions get their new priorities |δ|.
fn prioritized_update(
    buf: &mut LatentReplay,
    rng: &mut Pcg64,
    batch: usize,
    beta: f64,
    f: impl FnOnce(&LatentBatch) -> Result<UpdateStats>,
) -> Result<UpdateStats> {
    let mut s = Sample::default();
    buf.per.sample(batch, beta, rng, &mut s);
    let ts: Vec<&LatentTransition> = s.index.iter().map(|&i| buf.get(i)).collect();
    let st = f(&LatentColumns::of(&ts).batch(&s.weight))?;
    for (&i, &d) in s.index.iter().zip(&st.td_error) {
        buf.per.update(i, d);
    }
    Ok(st)
}
