//! `PixelVecEnv`: the grasp world as an agent outside lagrasp sees it, N environments whose
//! every step returns the observations: the rendered frames ([`ObsMode::Rgb`], the default and
//! the paper's), or the world's true state ([`ObsMode::State`]: [`crate::sim::state`]'s 16
//! entries, nothing rendered). It is what the Python package (`python/`, a Gymnasium
//! `VectorEnv`), `lagrasp rollout` and `lagrasp bench env` share, so that the three step and
//! render through one piece of code.
//!
//! Auto-reset is *same-step*, as [`VecEnv::step`] does it: an environment whose episode ends
//! reports the ending transition and starts its next episode in the same call; the observation
//! of the state it ended in is in [`PixelVecEnv::final_frames`] / [`PixelVecEnv::final_states`],
//! the next episode's first in [`PixelVecEnv::frames`] / [`PixelVecEnv::states`].

use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::gpu::ComputeDevice;
use crate::render::{Renderer, FRAME_LEN};
use crate::scene::SceneSpec;
use crate::sim::state::{StateObs, StateSpec, STATE_DIM};
use crate::sim::{threads_or_all, PrivilegedState, StepOutcome, VecEnv};

/// What a [`PixelVecEnv`] observes (`lagrasp rollout --obs-mode`, Python's `obs_mode`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ObsMode {
    /// The camera's frame, `[3, 32, 64]` u8 per environment (the paper's observation).
    #[default]
    Rgb,
    /// The world's true state, `[16]` f32 per environment ([`crate::sim::state::observe`]; the
    /// layout and scaling in that module's doc). Nothing is rendered.
    State(StateSpec),
}

impl ObsMode {
    /// The names `--obs-mode` and Python's `obs_mode` take.
    pub const NAMES: [&'static str; 2] = ["rgb", "state"];

    /// `rgb` or `state` (with `state_time`: [`StateSpec::time`], the state's entry 7 is t / T);
    /// an error naming `obs_mode` otherwise.
    pub fn from_name(name: &str, state_time: bool) -> Result<Self> {
        match name {
            "rgb" => Ok(Self::Rgb),
            "state" => Ok(Self::State(StateSpec { time: state_time })),
            _ => bail!("obs_mode must be `rgb` or `state`, got `{name}`"),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Rgb => "rgb",
            Self::State(_) => "state",
        }
    }

    /// Bytes of one environment's observation in [`rollout`]'s files: a frame of u8, or 16
    /// little-endian f32.
    fn row_bytes(self) -> usize {
        match self {
            Self::Rgb => FRAME_LEN,
            Self::State(_) => STATE_DIM * 4,
        }
    }
}

/// What an observation mode keeps of the worlds between steps.
enum Observer {
    Rgb {
        renderer: Renderer,
        /// `[N, 3, 32, 64]` u8: every environment's current frame.
        frames: Vec<u8>,
        /// `[N, 3, 32, 64]` u8: the frame each episode that ended in the latest step ended in
        /// (meaningless where it did not end; rendered only in a step where one ended).
        final_frames: Vec<u8>,
    },
    State {
        spec: StateSpec,
        /// `[N, 16]` f32: every environment's current state (after any reset).
        states: Vec<StateObs>,
        /// `[N, 16]` f32: every environment's state after the latest step, before any reset: the
        /// state an episode that ended in that step ended in, the current state elsewhere.
        final_states: Vec<StateObs>,
    },
}

/// N grasp worlds in lockstep with a camera: [`VecEnv`] plus the [`Renderer`] of a device (in
/// [`ObsMode::State`], no renderer: the worlds' state observations).
pub struct PixelVecEnv {
    env: VecEnv,
    observer: Observer,
    scene: SceneSpec,
    device: ComputeDevice,
    outcomes: Vec<StepOutcome>,
    /// No step since the worlds were built (their first episodes have not started moving).
    fresh: bool,
}

impl PixelVecEnv {
    /// `n` environments of `scene` under master seed `seed` (each world's seed derives from it as
    /// in training: [`crate::sim::env_seed`]), stepped on `threads` threads (0: all cores),
    /// rendered on `device` ([`ObsMode::Rgb`]).
    pub fn new(
        scene: &SceneSpec,
        n: usize,
        seed: u64,
        threads: usize,
        device: ComputeDevice,
    ) -> Result<Self> {
        Self::with_obs_mode(scene, n, seed, threads, device, ObsMode::Rgb)
    }

    /// [`Self::new`] observing `mode`. In [`ObsMode::State`] nothing is rendered and `device` is
    /// not used (pass [`ComputeDevice::Cpu`]: a GPU context is not needed).
    pub fn with_obs_mode(
        scene: &SceneSpec,
        n: usize,
        seed: u64,
        threads: usize,
        device: ComputeDevice,
        mode: ObsMode,
    ) -> Result<Self> {
        if n == 0 {
            bail!("num_envs must be at least 1 (got 0)");
        }
        let observer = match mode {
            ObsMode::Rgb => Observer::Rgb {
                renderer: Renderer::new(&device, scene)?,
                frames: Vec::new(),
                final_frames: Vec::new(),
            },
            ObsMode::State(spec) => Observer::State {
                spec,
                states: Vec::new(),
                final_states: vec![[0.0; STATE_DIM]; n],
            },
        };
        let mut me = Self {
            env: VecEnv::new(scene, n, seed, threads_or_all(threads))?,
            observer,
            scene: scene.clone(),
            device,
            outcomes: Vec::new(),
            fresh: true,
        };
        me.env.state_spec = me.state_spec();
        me.observe()?;
        Ok(me)
    }

    /// What this env observes.
    pub fn obs_mode(&self) -> ObsMode {
        match self.observer {
            Observer::Rgb { .. } => ObsMode::Rgb,
            Observer::State { spec, .. } => ObsMode::State(spec),
        }
    }

    fn state_spec(&self) -> Option<StateSpec> {
        match self.obs_mode() {
            ObsMode::Rgb => None,
            ObsMode::State(spec) => Some(spec),
        }
    }

    pub fn len(&self) -> usize {
        self.env.len()
    }

    pub fn is_empty(&self) -> bool {
        self.env.is_empty()
    }

    /// Threads of the VecEnv's pool (physics and CPU rendering).
    pub fn threads(&self) -> usize {
        self.env.threads()
    }

    pub fn device(&self) -> &ComputeDevice {
        &self.device
    }

    pub fn scene(&self) -> &SceneSpec {
        &self.scene
    }

    /// Starts new episodes in every environment. With `Some(seed)` the worlds are rebuilt under
    /// that master seed, so the episodes that follow are those of `PixelVecEnv::new(.., seed, ..)`;
    /// with `None`, every world draws its next episode from its own seed stream (worlds that
    /// have not stepped since they were built or seeded keep the episode they are at, which
    /// has not begun).
    pub fn reset(&mut self, seed: Option<u64>) -> Result<()> {
        match seed {
            Some(s) => {
                self.env = VecEnv::new(&self.scene, self.env.len(), s, self.env.threads())?;
                self.env.state_spec = self.state_spec();
                self.fresh = true;
            }
            None if self.fresh => {}
            None => {
                self.env.reset_all();
                self.fresh = true;
            }
        }
        self.outcomes.clear();
        self.observe()
    }

    /// Steps every environment with its action a = (a_shoulder, a_hand) ∈ [-1, 1]²; then the
    /// observations are those of the new states (of the next episode where one ended). An action that
    /// is not finite is refused (naming the environment) and nothing steps; values outside
    /// [-1, 1] are clipped, as in training.
    pub fn step(&mut self, actions: &[[f32; 2]]) -> Result<&[StepOutcome]> {
        if actions.len() != self.env.len() {
            bail!(
                "expected one action per environment ({} of them), got {}",
                self.env.len(),
                actions.len()
            );
        }
        if let Some((i, a)) = actions
            .iter()
            .enumerate()
            .find(|(_, a)| !a.iter().all(|v| v.is_finite()))
        {
            bail!("the action of environment {i} is not finite: {a:?}");
        }
        self.env.step(actions, &mut self.outcomes);
        self.fresh = false;
        match &mut self.observer {
            Observer::Rgb {
                renderer,
                final_frames,
                ..
            } => {
                if self.outcomes.iter().any(|o| o.done) {
                    self.env.render_final(renderer, final_frames)?;
                }
            }
            Observer::State { final_states, .. } => {
                for (f, o) in final_states.iter_mut().zip(&self.outcomes) {
                    *f = o.state;
                }
            }
        }
        self.observe()?;
        Ok(&self.outcomes)
    }

    /// The current observations: the frames rendered, or the states read.
    fn observe(&mut self) -> Result<()> {
        match &mut self.observer {
            Observer::Rgb {
                renderer, frames, ..
            } => self.env.render(renderer, frames),
            Observer::State { spec, states, .. } => {
                *states = self.env.states(*spec);
                Ok(())
            }
        }
    }

    /// `[N, 3, 32, 64]` u8: the current frame of every environment (empty in [`ObsMode::State`]).
    pub fn frames(&self) -> &[u8] {
        match &self.observer {
            Observer::Rgb { frames, .. } => frames,
            Observer::State { .. } => &[],
        }
    }

    /// `[N, 3, 32, 64]` u8: the frames the episodes that ended in the latest step ended in,
    /// meaningful only at those environments' rows (the others hold older frames; empty in
    /// [`ObsMode::State`]).
    pub fn final_frames(&self) -> &[u8] {
        match &self.observer {
            Observer::Rgb { final_frames, .. } => final_frames,
            Observer::State { .. } => &[],
        }
    }

    /// Environment `i`'s final frame of the episode that ended in the latest step (`[3, 32, 64]`
    /// u8), or `None` where none ended (always in [`ObsMode::State`]).
    pub fn final_frame(&self, i: usize) -> Option<&[u8]> {
        let o = self.outcomes.get(i)?;
        let frames = self.final_frames();
        (o.done && !frames.is_empty()).then(|| &frames[i * FRAME_LEN..(i + 1) * FRAME_LEN])
    }

    /// `[N, 16]` f32: the current state observation of every environment (the next episode's
    /// first where one ended in the latest step; [`crate::sim::state`]'s layout). Empty in
    /// [`ObsMode::Rgb`].
    pub fn states(&self) -> &[StateObs] {
        match &self.observer {
            Observer::State { states, .. } => states,
            Observer::Rgb { .. } => &[],
        }
    }

    /// `[N, 16]` f32: every environment's state after the latest step and before any reset,
    /// meaningful as a final observation only at the rows of episodes that ended in it (elsewhere
    /// it is the current state; after a reset, or before any step, zeros or older states).
    /// Empty in [`ObsMode::Rgb`].
    pub fn final_states(&self) -> &[StateObs] {
        match &self.observer {
            Observer::State { final_states, .. } => final_states,
            Observer::Rgb { .. } => &[],
        }
    }

    /// Environment `i`'s final state of the episode that ended in the latest step, or `None`
    /// where none ended (always in [`ObsMode::Rgb`]).
    pub fn final_state(&self, i: usize) -> Option<&StateObs> {
        let o = self.outcomes.get(i)?;
        o.done.then(|| self.final_states().get(i)).flatten()
    }

    /// Appends the current observations to `out` as [`rollout`]'s files hold them: the frames'
    /// bytes, or each state's 16 entries as little-endian f32.
    fn obs_bytes(&self, out: &mut Vec<u8>) {
        match &self.observer {
            Observer::Rgb { frames, .. } => out.extend_from_slice(frames),
            Observer::State { states, .. } => {
                out.extend(states.iter().flatten().flat_map(|v| v.to_le_bytes()))
            }
        }
    }

    /// Writes environment `i`'s final observation into `out` (one row of [`rollout`]'s
    /// `final_obs` file) if its episode ended in the latest step; leaves `out` alone otherwise.
    fn final_obs_bytes(&self, i: usize, out: &mut [u8]) {
        if let Some(f) = self.final_frame(i) {
            out.copy_from_slice(f);
        } else if let Some(s) = self.final_state(i) {
            for (o, v) in out.chunks_exact_mut(4).zip(s) {
                o.copy_from_slice(&v.to_le_bytes());
            }
        }
    }

    /// The worlds themselves.
    pub fn vec_env(&self) -> &VecEnv {
        &self.env
    }

    /// The outcomes of the latest step (empty after a reset).
    pub fn outcomes(&self) -> &[StepOutcome] {
        &self.outcomes
    }

    /// Privileged state of every environment (where the glass is): for scripted baselines and
    /// debugging; the paper's agent never sees it.
    pub fn privileged(&self) -> Vec<PrivilegedState> {
        self.env.worlds().iter().map(|w| w.privileged()).collect()
    }

    /// The scripted oracle's action for every environment ([`crate::policy::scripted_action`]).
    pub fn scripted_actions(&self) -> Vec<[f32; 2]> {
        self.env
            .worlds()
            .iter()
            .map(|w| crate::policy::scripted_action(&w.privileged(), w.scene().arm.max_step_deg))
            .collect()
    }
}

/// Reads an actions file of `lagrasp rollout`: little-endian f32 pairs (a_shoulder, a_hand),
/// `[steps, n, 2]`.
pub fn read_actions(path: &Path, n: usize) -> Result<Vec<[f32; 2]>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("cannot read actions file {}", path.display()))?;
    let per_step = n * 8;
    if bytes.is_empty() || bytes.len() % per_step != 0 {
        bail!(
            "actions file {}: {} bytes is not a whole number of steps of {n} environments \
             ({per_step} bytes each: [steps, {n}, 2] little-endian f32)",
            path.display(),
            bytes.len()
        );
    }
    Ok(bytes
        .chunks_exact(8)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
            [f(0), f(4)]
        })
        .collect())
}

/// What [`rollout`] saw.
#[derive(Debug, Default, serde::Serialize)]
pub struct RolloutSummary {
    /// `rgb` or `state` ([`ObsMode::name`]).
    pub obs_mode: &'static str,
    pub steps: usize,
    pub envs: usize,
    pub episodes: usize,
    pub successes: usize,
    pub topples: usize,
    pub truncations: usize,
}

/// `lagrasp rollout`: steps `env` through `actions` (`[steps, N]`, one action per environment
/// per step) and writes what it returned into `dir`, as raw arrays (u8, or little-endian f32).
/// In [`ObsMode::Rgb`]:
/// - `obs.u8` `[steps + 1, N, 3, 32, 64]`: the frames before the first step, then after each;
/// - `final_obs.u8` `[steps, N, 3, 32, 64]`: the frame an episode ended in (zeros elsewhere);
///
/// in [`ObsMode::State`], in their place:
/// - `obs.f32` `[steps + 1, N, 16]`: the states before the first step, then after each (the next
///   episode's first where one ended);
/// - `final_obs.f32` `[steps, N, 16]`: the state an episode ended in (zeros elsewhere);
///
/// and in both:
/// - `reward.f32` `[steps, N]`: r_ext;
/// - `flags.u8` `[steps, N, 4]`: terminated, truncated, success, toppled (0 or 1).
///
/// The Python package's tests compare its `GraspVectorEnv` with these files bit for bit.
pub fn rollout(env: &mut PixelVecEnv, actions: &[[f32; 2]], dir: &Path) -> Result<RolloutSummary> {
    let n = env.len();
    let steps = actions.len() / n;
    let mode = env.obs_mode();
    let row = mode.row_bytes();
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut obs = Vec::with_capacity((steps + 1) * n * row);
    let mut final_obs = vec![0u8; steps * n * row];
    let (mut reward, mut flags) = (
        Vec::with_capacity(steps * n * 4),
        Vec::with_capacity(steps * n * 4),
    );
    let mut sum = RolloutSummary {
        obs_mode: mode.name(),
        steps,
        envs: n,
        ..Default::default()
    };
    env.obs_bytes(&mut obs);
    for (t, acts) in actions.chunks_exact(n).enumerate() {
        env.step(acts)?;
        for (i, o) in env.outcomes().iter().enumerate() {
            reward.extend_from_slice(&o.reward.to_le_bytes());
            let truncated = o.done && !o.terminal;
            flags.extend([o.terminal, truncated, o.success, o.toppled].map(u8::from));
            if o.done {
                env.final_obs_bytes(i, &mut final_obs[(t * n + i) * row..][..row]);
            }
            sum.episodes += o.done as usize;
            sum.successes += o.success as usize;
            sum.topples += o.toppled as usize;
            sum.truncations += truncated as usize;
        }
        env.obs_bytes(&mut obs);
    }
    let (obs_name, final_name) = match mode {
        ObsMode::Rgb => ("obs.u8", "final_obs.u8"),
        ObsMode::State(_) => ("obs.f32", "final_obs.f32"),
    };
    for (name, bytes) in [
        (obs_name, &obs),
        (final_name, &final_obs),
        ("reward.f32", &reward),
        ("flags.u8", &flags),
    ] {
        crate::checkpoint::write_atomic(dir.join(name), bytes)?;
    }
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(n: usize, seed: u64) -> PixelVecEnv {
        PixelVecEnv::new(&SceneSpec::default_scene(), n, seed, 1, ComputeDevice::Cpu).unwrap()
    }

    fn state_env(n: usize, seed: u64, time: bool) -> PixelVecEnv {
        let mode = ObsMode::State(StateSpec { time });
        let scene = SceneSpec::default_scene();
        PixelVecEnv::with_obs_mode(&scene, n, seed, 1, ComputeDevice::Cpu, mode).unwrap()
    }

    /// Env 0: the scripted oracle (grasps); env 1: holds still with the hand open (T-step
    /// truncations); the rest: a fixed cycle of actions that close the hand now and then.
    fn mixed(e: &PixelVecEnv, t: usize) -> Vec<[f32; 2]> {
        let mut a = e.scripted_actions();
        for (i, x) in a.iter_mut().enumerate().skip(1) {
            *x = if i == 1 {
                [0.0, -1.0]
            } else {
                let k = (t * 7 + i * 3) % 11;
                [k as f32 / 5.0 - 1.0, if k == 4 { 1.0 } else { -1.0 }]
            };
        }
        a
    }

    #[test]
    fn obs_mode_names_parse_and_others_are_refused_by_name() {
        assert_eq!(ObsMode::from_name("rgb", false).unwrap(), ObsMode::Rgb);
        assert_eq!(
            ObsMode::from_name("state", false).unwrap(),
            ObsMode::State(StateSpec { time: false })
        );
        for n in ObsMode::NAMES {
            assert_eq!(ObsMode::from_name(n, true).unwrap().name(), n);
        }
        let err = ObsMode::from_name("pixels", true).unwrap_err().to_string();
        assert!(
            err.contains("obs_mode") && err.contains("`pixels`"),
            "{err}"
        );
    }

    #[test]
    fn state_mode_steps_the_worlds_of_rgb_mode_and_renders_nothing() {
        let (mut rgb, mut st) = (env(4, 5), state_env(4, 5, true));
        assert!(st.frames().is_empty() && st.final_frames().is_empty());
        assert!(rgb.states().is_empty() && rgb.final_states().is_empty());
        assert_eq!(st.states().len(), 4);
        let max_steps = st.scene().task.max_steps as f32;
        let (mut ended, mut successes) = (0, 0);
        for t in 0..120 {
            let a = mixed(&st, t);
            assert_eq!(a, mixed(&rgb, t), "the same worlds, the same oracle");
            let want = rgb.step(&a).unwrap().to_vec();
            let got = st.step(&a).unwrap().to_vec();
            assert!(st.frames().is_empty());
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                // rgb mode fills no state; everything else of the step is the same.
                assert_eq!(w.state, [0.0; STATE_DIM]);
                assert_eq!(
                    StepOutcome {
                        state: w.state,
                        ..*g
                    },
                    *w,
                    "step {t} env {i}"
                );
                assert_eq!(st.final_state(i).is_some(), g.done);
                assert_eq!(rgb.final_state(i), None);
                let now = &st.states()[i];
                if let Some(f) = st.final_state(i) {
                    assert_eq!(*f, g.state);
                    assert_eq!(f[7], g.episode_steps as f32 / max_steps);
                    assert_eq!(now[7], 0.0, "the next episode's first state");
                    ended += 1;
                    successes += g.success as usize;
                } else {
                    assert_eq!(*now, g.state, "no reset: the state after the step");
                    assert_eq!(now[7], g.episode_steps as f32 / max_steps);
                }
            }
        }
        assert!(
            ended >= 4 && successes >= 1,
            "{ended} episodes, {successes} grasps"
        );
        // Without the time, entry 7 stays 0 and the rest is the same.
        let mut untimed = state_env(4, 5, false);
        let mut timed = state_env(4, 5, true);
        for t in 0..30 {
            let a = mixed(&timed, t);
            timed.step(&a).unwrap();
            untimed.step(&a).unwrap();
            for (u, w) in untimed.states().iter().zip(timed.states()) {
                assert_eq!(u[7], 0.0);
                assert_eq!(u[..7], w[..7]);
            }
        }
    }

    #[test]
    fn a_seeded_reset_in_state_mode_keeps_observing_states() {
        let hold = vec![[0.0, -1.0]; 2];
        let run = |e: &mut PixelVecEnv| {
            let first = e.states().to_vec();
            let steps = e.scene().task.max_steps;
            for _ in 0..steps {
                e.step(&hold).unwrap();
            }
            (first, e.final_states().to_vec())
        };
        let mut a = state_env(2, 4, true);
        let fresh = run(&mut state_env(2, 4, true));
        a.step(&hold).unwrap();
        a.reset(Some(4)).unwrap();
        assert_eq!(run(&mut a), fresh);
        assert!(fresh.1.iter().all(|s| s[7] == 1.0), "final states at t = T");
    }

    #[test]
    fn refuses_no_envs_wrong_counts_and_non_finite_actions() {
        let e = PixelVecEnv::new(&SceneSpec::default_scene(), 0, 1, 1, ComputeDevice::Cpu);
        assert!(e.err().unwrap().to_string().contains("num_envs"));
        let mut e = env(2, 1);
        let before = e.frames().to_vec();
        assert!(e.step(&[[0.0, 0.0]]).is_err());
        let err = e.step(&[[0.0, 0.0], [f32::NAN, 0.0]]).unwrap_err();
        assert!(err.to_string().contains("environment 1"), "{err}");
        assert!(e.step(&[[f32::INFINITY, 0.0], [0.0, 0.0]]).is_err());
        // Nothing stepped.
        assert_eq!(e.frames(), &before[..]);
        assert!(e.outcomes().is_empty());
    }

    #[test]
    fn seeded_reset_replays_the_episodes_of_a_new_env() {
        let acts = vec![[0.7, -1.0], [-0.4, -1.0], [0.2, -1.0]];
        let mut a = env(3, 9);
        let first = a.frames().to_vec();
        for _ in 0..4 {
            a.step(&acts).unwrap();
        }
        assert_ne!(a.frames(), &first[..]);
        a.reset(Some(9)).unwrap();
        assert_eq!(a.frames(), &first[..]);
        // An unseeded reset of a fresh env keeps its (unstarted) episodes.
        a.reset(None).unwrap();
        assert_eq!(a.frames(), &first[..]);
        // After steps, an unseeded reset draws new placements.
        a.step(&acts).unwrap();
        a.reset(None).unwrap();
        assert_ne!(a.frames(), &first[..]);
    }

    #[test]
    fn final_frames_are_the_ended_states_and_frames_the_next_episodes() {
        let mut e = env(2, 3);
        let steps = e.scene().task.max_steps;
        let hold = vec![[0.0, -1.0]; 2];
        for _ in 0..steps - 1 {
            e.step(&hold).unwrap();
            assert!(e.final_frame(0).is_none());
        }
        let before = e.frames().to_vec();
        let outs = e.step(&hold).unwrap().to_vec();
        assert!(
            outs.iter().all(|o| o.done && !o.terminal),
            "a T-step truncation"
        );
        // Holding still, the state it ended in looks like the one before it (to a few pixels of
        // settling), and not like the next episode's first.
        let diff = |a: &[u8], b: &[u8]| a.iter().zip(b).filter(|(x, y)| x != y).count();
        let fin = e.final_frame(0).unwrap();
        assert!(diff(fin, &before[..FRAME_LEN]) < 30);
        assert!(diff(fin, &e.frames()[..FRAME_LEN]) > diff(fin, &before[..FRAME_LEN]));
    }
}
