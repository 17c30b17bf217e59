//! LA-imagination (Algorithm 1, §IV-B) and its baselines: imagined rollouts in latent space from
//! each environment's φ_t through the local models of the nodes they pass.
//!
//! For each environment: scale <e_prd> of its node n to [0, 1] (see
//! `WorldModelConfig::imagination_scale`), draw c ~ U[0, 1); while c < 1 − scaled error and fewer
//! than D_max steps: a_i ~ π(φ_i) (the actor's output plus Gaussian noise of σ =
//! `actor_sigma`, clipped to [-1, 1]), φ̂_{i+1} = M_n(φ_i, a_i), r̂_i = R_n(φ_i, a_i), emit
//! (φ_i, a_i, r̂_i, φ̂_{i+1}), move to φ̂_{i+1}, find its best-matching node without adding one,
//! rescale, redraw c. "i ≤ D_max" of the printed algorithm is read as at most D_max steps.
//!
//! All environments' rollouts advance together: one actor call and one batched local-model
//! evaluation per depth level over the rollouts still running. Every random draw comes from the
//! environment's own RNG in a fixed order (c, then the action noise, then the next c), so the
//! same seed gives the same rollouts whatever the thread count.
//!
//! The actor is a plain closure over a batch of latents returning the actor's outputs (the means
//! of π): this module knows nothing of burn. The local models may be swapped for a GPU twin
//! through [`Imagination::rollouts_with`].
//!
//! Two rules keep imagined transitions in the form of real ones (neither is in the paper; both
//! are `WorldModelConfig` fields): φ̂ is clamped to φ's range (≥ 0, a ReLU output), and a
//! transition whose |r̂| reaches `imagined_terminal_reward` (a predicted grasp or topple) is
//! terminal and ends its rollout. With the threshold 0 no imagined transition is terminal, as
//! the paper's M_n and R_n predict no termination.
//!
//! Two more rules are optional (neither in the paper). `imagined_support`: a φ̂ further from
//! every ITM node than that multiple of the ITM's insertion threshold is outside the states the
//! agent has met, where V(φ̂) is an extrapolation; its step is not stored (unless terminal) and
//! the rollout ends. `imagined_time_limit`: a rollout keeps the
//! episode's clock ([`Clock`]). The imagined step that reaches the time limit T ends its
//! rollout, and is terminal where the critic takes the limit as terminal (`time_limit =
//! "terminal"`), as the real transition there is. Without it a rollout from step t > T − D_max
//! imagines steps past T that no real episode has, and the critic bootstraps from them.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use crate::sim::env_seed;
use crate::world_model::itm::NodeId;
use crate::world_model::local_models::{Query, OUT};
use crate::world_model::{Action, Latent, WorldModel, WorldModelConfig, LATENT_DIM};

/// Which imagination runs (Table I's three columns).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ImaginationKind {
    /// Learning-adaptive: Algorithm 1.
    #[default]
    La,
    /// Always D_max steps, whatever the error (Table I's baseline).
    Static,
    /// No imagination (plain Deep ICAC).
    None,
}

impl ImaginationKind {
    /// The CLI and config spelling: `la`, `static`, `none`.
    pub fn name(self) -> &'static str {
        match self {
            Self::La => "la",
            Self::Static => "static",
            Self::None => "none",
        }
    }
}

/// One imagined transition T_i^latent = (φ_i, a_i, r̂_i, φ̂_{i+1}) for B_latent.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ImaginedTransition {
    pub phi: Latent,
    pub action: Action,
    /// r̂_i = R_n(φ_i, a_i).
    pub reward: f32,
    /// φ̂_{i+1} = M_n(φ_i, a_i).
    pub next_phi: Latent,
    /// The environment whose rollout this is.
    pub env: u32,
    /// i: its depth in the rollout (0 = first).
    pub depth: u32,
    /// n: the node whose model imagined it.
    pub node: NodeId,
    /// 1 if |r̂_i| reached `imagined_terminal_reward`, or the step reached a terminal time limit
    /// ([`Clock`]); the rollout ends with it. Else 0.
    pub terminal: u32,
}

/// The episode clock of each rollout (`imagined_time_limit`): how many steps are left before
/// the time limit T from each environment's start φ_t (T − t, at least 1), and whether the step
/// that reaches T is terminal (`time_limit = "terminal"`) or only ends the rollout.
#[derive(Clone, Copy, Debug)]
pub struct Clock<'a> {
    pub steps_left: &'a [u32],
    pub terminal: bool,
}

/// Rollout settings and one RNG per environment.
///
/// Checkpointable ([`crate::checkpoint::Checkpoint`], kind `imagination`): the kind, D_max, σ
/// and every environment's RNG state, so a loaded one draws the same rollouts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Imagination {
    kind: ImaginationKind,
    d_max: usize,
    actor_sigma: f32,
    clamp_latent: bool,
    terminal_reward: f32,
    /// `imagined_support` (0: off; absent from checkpoints written before it).
    #[serde(default)]
    support: f32,
    rngs: Vec<Pcg64>,
    /// Rollouts ended so far at an imagined step that was not stored: φ̂ or r̂ not finite, φ̂
    /// matched no node, or φ̂ lay outside the support (`imagined_support`) ([`Self::rejected`]).
    #[serde(default)]
    rejected: u64,
}

impl crate::checkpoint::Checkpoint for Imagination {
    const KIND: &'static str = "imagination";
}

/// Mixed into the master seed for the imagination RNG streams.
const IMAGINATION_SEED_SALT: u64 = 0x696D_6167_696E_6531;

impl Imagination {
    /// Imagination of `kind` for `envs` environments, D_max and σ from `cfg`, seeded from `seed`.
    pub fn new(kind: ImaginationKind, cfg: &WorldModelConfig, envs: usize, seed: u64) -> Self {
        Self {
            kind,
            d_max: cfg.d_max,
            actor_sigma: cfg.actor_sigma,
            clamp_latent: cfg.clamp_imagined_latent,
            terminal_reward: cfg.imagined_terminal_reward,
            support: cfg.imagined_support,
            rngs: (0..envs)
                .map(|e| Pcg64::seed_from_u64(env_seed(seed ^ IMAGINATION_SEED_SALT, e as u64)))
                .collect(),
            rejected: 0,
        }
    }

    /// Rollouts ended so far, over the run, at an imagined step that was not stored because
    /// φ̂ or r̂ was not finite, φ̂ matched no ITM node, or φ̂ lay outside the real states'
    /// support (`imagined_support`) (`losses.csv`'s `imagined_rejected`).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    pub fn kind(&self) -> ImaginationKind {
        self.kind
    }

    /// D_max: the most imagined steps of one rollout.
    pub fn d_max(&self) -> usize {
        self.d_max
    }

    /// Whether this is the imagination [`Imagination::new`] makes of `kind`, `cfg` and `envs`,
    /// but for its RNGs' states and its count (a loaded checkpoint's check).
    pub fn matches(&self, kind: ImaginationKind, cfg: &WorldModelConfig, envs: usize) -> bool {
        self.kind == kind
            && self.d_max == cfg.d_max
            && self.actor_sigma == cfg.actor_sigma
            && self.clamp_latent == cfg.clamp_imagined_latent
            && self.terminal_reward == cfg.imagined_terminal_reward
            && self.support == cfg.imagined_support
            && self.rngs.len() == envs
    }

    /// The number of environments (one RNG each).
    pub fn envs(&self) -> usize {
        self.rngs.len()
    }

    /// Rolls out from `starts[e]` = (n, φ_t) of every environment e (`starts.len()` must equal
    /// the environment count), appending the imagined transitions to `out` (ordered by depth,
    /// then environment). `actor` maps a batch of latents to the actor's outputs. Returns each
    /// environment's rollout depth.
    pub fn rollouts(
        &mut self,
        wm: &WorldModel,
        starts: &[(NodeId, Latent)],
        actor: impl FnMut(&[Latent]) -> Vec<Action>,
        out: &mut Vec<ImaginedTransition>,
    ) -> Vec<u32> {
        let models = wm.models();
        self.rollouts_with(
            wm,
            starts,
            actor,
            |q: &[Query], o: &mut Vec<[f32; OUT]>| models.evaluate_into(q, o),
            out,
        )
    }

    /// [`Imagination::rollouts`] with the local models evaluated by `eval` (e.g. a GPU twin of
    /// `LocalModels::evaluate_into`): called once per depth level with the running rollouts'
    /// queries, it fills one `[φ̂, r̂]` row per query.
    pub fn rollouts_with(
        &mut self,
        wm: &WorldModel,
        starts: &[(NodeId, Latent)],
        actor: impl FnMut(&[Latent]) -> Vec<Action>,
        eval: impl FnMut(&[Query], &mut Vec<[f32; OUT]>),
        out: &mut Vec<ImaginedTransition>,
    ) -> Vec<u32> {
        self.rollouts_within(wm, starts, None, actor, eval, out)
    }

    /// [`Imagination::rollouts_with`] within the episodes' time limits, where `clock` is given
    /// (`imagined_time_limit`): environment e's rollout takes at most `clock.steps_left[e]`
    /// steps, and its step that reaches T is terminal when `clock.terminal`.
    pub fn rollouts_within(
        &mut self,
        wm: &WorldModel,
        starts: &[(NodeId, Latent)],
        clock: Option<Clock>,
        mut actor: impl FnMut(&[Latent]) -> Vec<Action>,
        mut eval: impl FnMut(&[Query], &mut Vec<[f32; OUT]>),
        out: &mut Vec<ImaginedTransition>,
    ) -> Vec<u32> {
        assert_eq!(starts.len(), self.rngs.len(), "one start per environment");
        if let Some(c) = clock {
            assert_eq!(
                c.steps_left.len(),
                starts.len(),
                "one clock per environment"
            );
        }
        let n = starts.len();
        let mut depth = vec![0u32; n];
        if self.kind == ImaginationKind::None || self.d_max == 0 {
            return depth;
        }
        let mut node: Vec<NodeId> = starts.iter().map(|s| s.0).collect();
        let mut phi: Vec<Latent> = starts.iter().map(|s| s.1).collect();
        let mut active: Vec<usize> = (0..n).filter(|&e| self.gate(e, wm, node[e])).collect();
        let (mut batch, mut queries, mut outs) = (Vec::new(), Vec::new(), Vec::new());
        for level in 0..self.d_max {
            if active.is_empty() {
                break;
            }
            batch.clear();
            batch.extend(active.iter().map(|&e| phi[e]));
            let means = actor(&batch);
            assert_eq!(means.len(), batch.len(), "one action per latent");
            queries.clear();
            for (&e, mean) in active.iter().zip(&means) {
                let a = self.sample_action(e, mean);
                queries.push(Query::new(node[e], phi[e], a));
            }
            eval(&queries, &mut outs);
            assert_eq!(outs.len(), queries.len(), "one output per query");
            let nexts: Vec<Latent> = outs
                .iter()
                .map(|o| {
                    let mut l: Latent = o[..LATENT_DIM].try_into().expect("latent part");
                    if self.clamp_latent {
                        // `x < 0` is false for NaN: a non-finite φ̂ stays so.
                        l.iter_mut().filter(|x| **x < 0.0).for_each(|x| *x = 0.0);
                    }
                    l
                })
                .collect();
            let matched = wm.itm().nearest_batch(&nexts);
            // `imagined_support`: the squared distance past which φ̂ lies outside the real states.
            let support_sq = self.support * wm.threshold_sq();
            let mut still = Vec::with_capacity(active.len());
            for (k, &e) in active.iter().enumerate() {
                let reward = outs[k][LATENT_DIM];
                // A φ̂ or r̂ that is not finite (a non-finite φ̂ matches no node) ends the
                // rollout before it is stored: B_latent holds only transitions a latent update
                // can learn from.
                let Some((m, d2)) = matched[k].filter(|_| reward.is_finite()) else {
                    self.rejected += 1;
                    continue;
                };
                // The step that reaches T (`clock`) ends the rollout; it is terminal where
                // the critic takes the time limit as terminal.
                let at_limit = clock.is_some_and(|c| level as u32 + 1 >= c.steps_left[e]);
                let terminal = (self.terminal_reward > 0.0 && reward.abs() >= self.terminal_reward)
                    || (at_limit && clock.is_some_and(|c| c.terminal));
                // A non-terminal step to a φ̂ outside the real states' support would bootstrap
                // the critic from an extrapolated V(φ̂): not stored, and the rollout ends.
                if self.support > 0.0 && !terminal && d2 > support_sq {
                    self.rejected += 1;
                    continue;
                }
                out.push(ImaginedTransition {
                    phi: phi[e],
                    action: queries[k].action,
                    reward,
                    next_phi: nexts[k],
                    env: e as u32,
                    depth: level as u32,
                    node: node[e],
                    terminal: terminal as u32,
                });
                depth[e] += 1;
                phi[e] = nexts[k];
                if terminal || at_limit {
                    continue;
                }
                node[e] = m;
                if level + 1 < self.d_max && self.gate(e, wm, m) {
                    still.push(e);
                }
            }
            active = still;
        }
        depth
    }

    /// Whether environment `e` takes an imagined step from node `n` (draws c for `la`).
    fn gate(&mut self, e: usize, wm: &WorldModel, n: NodeId) -> bool {
        match self.kind {
            ImaginationKind::None => false,
            ImaginationKind::Static => true,
            ImaginationKind::La => {
                let c: f32 = self.rngs[e].random();
                c < 1.0 - wm.scaled_error(n)
            }
        }
    }

    /// a ~ π(φ): the actor's output plus N(0, σ²) noise per component, clipped to [-1, 1].
    fn sample_action(&mut self, e: usize, mean: &Action) -> Action {
        crate::policy::explore(mean, self.actor_sigma, &mut self.rngs[e])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world_model::StepInputs;

    /// A world model with one node whose model has seen `steps` transitions of a fixed map.
    fn trained(steps: usize, cfg: WorldModelConfig) -> WorldModel {
        let mut wm = WorldModel::new(cfg, 1).unwrap();
        let mut rng = Pcg64::seed_from_u64(2);
        for _ in 0..steps {
            let phi: Latent = std::array::from_fn(|_| rng.random_range(0.0..0.5));
            let a: Action = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let next: Latent = std::array::from_fn(|k| 0.5 * phi[k] + 0.1 * a[k % 2]);
            wm.observe(&StepInputs {
                phi: &[phi],
                action: &[a],
                r_ext: &[0.0],
                next_phi: &[next],
                terminal: &[false],
            })
            .unwrap();
        }
        wm
    }

    fn first_of(out: &[ImaginedTransition], e: u32) -> &ImaginedTransition {
        out.iter().find(|t| t.env == e && t.depth == 0).unwrap()
    }

    fn zero_actor(b: &[Latent]) -> Vec<Action> {
        vec![[0.0, 0.0]; b.len()]
    }

    #[test]
    fn none_and_static_depths() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(5, cfg.clone());
        let starts = vec![(0, [0.2; LATENT_DIM]); 3];
        let mut out = Vec::new();
        let mut none = Imagination::new(ImaginationKind::None, &cfg, 3, 1);
        assert_eq!(
            none.rollouts(&wm, &starts, zero_actor, &mut out),
            vec![0; 3]
        );
        assert!(out.is_empty());
        let mut st = Imagination::new(ImaginationKind::Static, &cfg, 3, 1);
        assert_eq!(st.rollouts(&wm, &starts, zero_actor, &mut out), vec![7; 3]);
        assert_eq!(out.len(), 21);
        // Chained: each step starts where the previous one ended.
        for e in 0..3u32 {
            let mine: Vec<_> = out.iter().filter(|t| t.env == e).collect();
            for w in mine.windows(2) {
                assert_eq!(w[0].next_phi, w[1].phi);
                assert_eq!(w[0].depth + 1, w[1].depth);
            }
            assert!(mine.iter().all(|t| t.action.iter().all(|a| a.abs() <= 1.0)));
        }
        // The transitions are the model's predictions.
        let t = &out[0];
        let o = wm.models().evaluate(&[Query::new(t.node, t.phi, t.action)])[0];
        let clamped: Vec<f32> = o[..LATENT_DIM].iter().map(|x| x.max(0.0)).collect();
        assert_eq!(clamped, t.next_phi);
        assert_eq!(o[LATENT_DIM], t.reward);
    }

    /// φ̂ is clamped to φ's range (a NaN stays NaN and ends the rollout before it is stored,
    /// counted as rejected), and a predicted terminal reward ends the rollout as a terminal
    /// transition; with both rules off the prediction is stored as it is and the rollout runs
    /// to D_max.
    #[test]
    fn clamped_latents_and_predicted_terminals() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(5, cfg.clone());
        let starts = vec![(0, [0.2; LATENT_DIM]); 3];
        // Every φ̂ has a negative first component; at the first level, environment 0's model
        // predicts a grasp (r̂ = 9) and environment 1's a NaN.
        let run = |cfg: &WorldModelConfig| {
            let (mut out, mut level) = (Vec::new(), 0);
            let mut im = Imagination::new(ImaginationKind::Static, cfg, 3, 1);
            let d = im.rollouts_with(
                &wm,
                &starts,
                zero_actor,
                |q: &[Query], o: &mut Vec<[f32; OUT]>| {
                    let mut row = [0.3f32; OUT];
                    (row[0], row[LATENT_DIM]) = (-0.4, 0.0);
                    o.clear();
                    o.resize(q.len(), row);
                    if level == 0 {
                        o[0][LATENT_DIM] = 9.0;
                        o[1][1] = f32::NAN;
                    }
                    level += 1;
                },
                &mut out,
            );
            (d, out, im.rejected())
        };
        let (d, out, rejected) = run(&cfg);
        assert_eq!(d, vec![1, 0, 7], "a terminal, a NaN, a full rollout");
        assert_eq!(rejected, 1, "the NaN step was rejected");
        assert_eq!(
            (first_of(&out, 0).terminal, first_of(&out, 0).reward),
            (1, 9.0)
        );
        assert_eq!(first_of(&out, 0).next_phi[0], 0.0, "clamped");
        assert!(out.iter().all(|t| t.env != 1), "the NaN step is not stored");
        assert!(out.iter().all(|t| t.next_phi.iter().all(|x| x.is_finite())));
        assert!(out.iter().filter(|t| t.env == 2).all(|t| t.terminal == 0));
        assert!(out.iter().all(|t| t.next_phi[0] >= 0.0));
        let off = WorldModelConfig {
            clamp_imagined_latent: false,
            imagined_terminal_reward: 0.0,
            ..cfg
        };
        let (d, out, rejected) = run(&off);
        assert_eq!((d, rejected), (vec![7, 0, 7], 1));
        assert!(out.iter().all(|t| t.terminal == 0));
        assert_eq!(first_of(&out, 0).next_phi[0], -0.4);
    }

    /// `imagined_support`: a non-terminal step to a φ̂ far from every node is not stored and
    /// ends its rollout (counted as rejected); a terminal one there is stored; off, both run.
    #[test]
    fn a_step_outside_the_support_ends_its_rollout_unless_terminal() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(5, cfg.clone());
        assert_eq!(wm.nodes(), 1);
        let starts = vec![(0, [0.2; LATENT_DIM]); 3];
        // At the first level: environment 0 steps far away (φ̂ = 5, d² ≈ 370), environment 1
        // far away with a predicted topple (r̂ = −9), environment 2 near its start; later
        // levels stay near.
        let run = |support: f32| {
            let (mut out, mut level) = (Vec::new(), 0);
            let cfg = WorldModelConfig {
                imagined_support: support,
                ..cfg.clone()
            };
            let mut im = Imagination::new(ImaginationKind::Static, &cfg, 3, 1);
            let d = im.rollouts_with(
                &wm,
                &starts,
                zero_actor,
                |q: &[Query], o: &mut Vec<[f32; OUT]>| {
                    let mut row = [0.3f32; OUT];
                    row[LATENT_DIM] = 0.0;
                    o.clear();
                    o.resize(q.len(), row);
                    if level == 0 {
                        o[0][..LATENT_DIM].fill(5.0);
                        o[1][..LATENT_DIM].fill(5.0);
                        o[1][LATENT_DIM] = -9.0;
                    }
                    level += 1;
                },
                &mut out,
            );
            (d, out, im.rejected())
        };
        // e_max² = 1e5: a support of 1e-3 puts the bound at d² = 100.
        let (d, out, rejected) = run(1e-3);
        assert_eq!((d, rejected), (vec![0, 1, 7], 1));
        assert!(out.iter().all(|t| t.env != 0), "the far step is not stored");
        assert_eq!(
            (first_of(&out, 1).terminal, first_of(&out, 1).reward),
            (1, -9.0)
        );
        let (d, _, rejected) = run(0.0);
        assert_eq!((d, rejected), (vec![7, 1, 7], 0));
    }

    /// With a clock, a rollout ends at the step that reaches the time limit, which is terminal
    /// only when the clock says so; the same draws give the same transitions up to there, and
    /// no clock (`rollouts_with`) runs to D_max.
    #[test]
    fn a_rollout_stops_at_the_episodes_time_limit() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(5, cfg.clone());
        let starts = vec![(0, [0.2; LATENT_DIM]); 3];
        let models = wm.models();
        let run = |clock: Option<Clock>| {
            let mut out = Vec::new();
            let mut im = Imagination::new(ImaginationKind::Static, &cfg, 3, 1);
            let d = im.rollouts_within(
                &wm,
                &starts,
                clock,
                zero_actor,
                |q: &[Query], o: &mut Vec<[f32; OUT]>| models.evaluate_into(q, o),
                &mut out,
            );
            (d, out)
        };
        let (free, all) = run(None);
        assert_eq!(free, vec![7; 3]);
        for terminal in [true, false] {
            let left = [1, 3, 50];
            let (d, out) = run(Some(Clock {
                steps_left: &left,
                terminal,
            }));
            assert_eq!(d, vec![1, 3, 7], "T − t caps the depth");
            let last = |e: u32, depth: u32| {
                out.iter()
                    .find(|t| t.env == e && t.depth == depth)
                    .unwrap()
                    .terminal
            };
            assert_eq!((last(0, 0), last(1, 2)), (terminal as u32, terminal as u32));
            assert!(out.iter().filter(|t| t.env == 2).all(|t| t.terminal == 0));
            assert!(out
                .iter()
                .filter(|t| t.env == 1 && t.depth < 2)
                .all(|t| t.terminal == 0));
            // Up to the limit the rollouts are the unclocked ones (the same draws).
            for t in &out {
                let f = all
                    .iter()
                    .find(|u| u.env == t.env && u.depth == t.depth)
                    .unwrap();
                assert_eq!((f.phi, f.action, f.reward), (t.phi, t.action, t.reward));
            }
        }
    }

    #[test]
    fn one_batched_evaluation_per_depth_level() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(5, cfg.clone());
        let starts = vec![(0, [0.2; LATENT_DIM]); 5];
        let (mut calls, mut actor_calls) = (Vec::new(), 0);
        let mut out = Vec::new();
        let d = Imagination::new(ImaginationKind::Static, &cfg, 5, 1).rollouts_with(
            &wm,
            &starts,
            |b: &[Latent]| {
                actor_calls += 1;
                vec![[0.0, 0.0]; b.len()]
            },
            |q: &[Query], o: &mut Vec<[f32; OUT]>| {
                calls.push(q.len());
                wm.models().evaluate_into(q, o)
            },
            &mut out,
        );
        assert_eq!(d, vec![7; 5]);
        assert_eq!(calls, vec![5; 7], "one call of all 5 rollouts per level");
        assert_eq!(actor_calls, 7);
    }

    #[test]
    fn la_respects_reliability() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        // Fewer than σ predictions: unreliable, no imagination.
        let wm = trained(10, cfg.clone());
        let starts = vec![(0, [0.2; LATENT_DIM]); 8];
        let mut out = Vec::new();
        let mut la = Imagination::new(ImaginationKind::La, &cfg, 8, 1);
        assert_eq!(la.rollouts(&wm, &starts, zero_actor, &mut out), vec![0; 8]);
        // Reliable when new: the same node is scaled by its window max (its error fell over the
        // first steps, so the scaled error is below 1) and imagines.
        let cfg2 = WorldModelConfig {
            new_node_reliable: true,
            ..cfg.clone()
        };
        let wm2 = trained(10, cfg2.clone());
        let s = wm2.scaled_error(0);
        assert!(s > 0.0 && s < 1.0, "{s}");
        let d = Imagination::new(ImaginationKind::La, &cfg2, 8, 1)
            .rollouts(&wm2, &starts, zero_actor, &mut out);
        assert!(d.iter().sum::<u32>() > 0, "{d:?}");
        assert!(d.iter().all(|&x| x <= 7));
    }

    /// After save → load of the world model and the imagination, rollouts continue exactly as
    /// the never-saved pair's.
    #[test]
    fn a_loaded_imagination_rolls_out_identically() {
        use crate::checkpoint::Checkpoint;
        let cfg = WorldModelConfig {
            e_max: 1e5,
            ..Default::default()
        };
        let wm = trained(400, cfg.clone());
        let starts: Vec<_> = (0..6)
            .map(|e| (0, [0.07 * e as f32 % 0.5; LATENT_DIM]))
            .collect();
        let actor =
            |b: &[Latent]| -> Vec<Action> { b.iter().map(|p| [p[0] - 0.25, p[1]]).collect() };
        let mut im = Imagination::new(ImaginationKind::La, &cfg, 6, 3);
        let mut out = Vec::new();
        im.rollouts(&wm, &starts, actor, &mut out);
        let dir = std::env::temp_dir().join(format!("lagrasp-im-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        im.save(dir.join("im.ckpt")).unwrap();
        let mut im2 = Imagination::load(dir.join("im.ckpt")).unwrap();
        assert_eq!(im2, im);
        let wm2 = WorldModel::from_bytes(&wm.to_bytes().unwrap()).unwrap();
        let mut total = 0;
        for _ in 0..5 {
            let (mut o1, mut o2) = (Vec::new(), Vec::new());
            let d1 = im.rollouts(&wm, &starts, actor, &mut o1);
            let d2 = im2.rollouts(&wm2, &starts, actor, &mut o2);
            assert_eq!(d1, d2);
            let bits = |o: &[ImaginedTransition]| bytemuck::cast_slice::<_, u32>(o).to_vec();
            assert_eq!(bits(&o1), bits(&o2));
            total += o1.len();
        }
        assert!(total > 0, "the rollouts imagine something");
        assert_eq!(im, im2, "RNG states still equal");
    }

    #[test]
    fn same_seed_same_rollouts() {
        let cfg = WorldModelConfig {
            e_max: 1e5,
            imagination_scale: crate::world_model::ImaginationScale::LifeMax,
            ..Default::default()
        };
        let wm = trained(400, cfg.clone());
        let starts: Vec<_> = (0..16)
            .map(|e| (0, [0.05 * e as f32 % 0.5; LATENT_DIM]))
            .collect();
        let run = |seed| {
            let mut out = Vec::new();
            let d = Imagination::new(ImaginationKind::La, &cfg, 16, seed).rollouts(
                &wm,
                &starts,
                |b: &[Latent]| b.iter().map(|p| [p[0] - 0.25, p[1] - 0.25]).collect(),
                &mut out,
            );
            (d, out)
        };
        let (d1, o1) = run(7);
        assert_eq!((d1.clone(), o1.clone()), run(7));
        assert!(d1.iter().sum::<u32>() > 0, "{d1:?}");
        assert_ne!(o1, run(8).1);
    }
}
