//! `PixelVecEnv`: the grasp world as an agent outside lagrasp sees it, N environments whose
//! every step returns the rendered frames. It is what the Python package (`python/`, a Gymnasium
//! `VectorEnv`), `lagrasp rollout` and `lagrasp bench env` share, so that the three step and
//! render through one piece of code.
//!
//! Auto-reset is *same-step*, as [`VecEnv::step`] does it: an environment whose episode ends
//! reports the ending transition and starts its next episode in the same call; the frame of the
//! state it ended in is in [`PixelVecEnv::final_frames`], the next episode's first frame in
//! [`PixelVecEnv::frames`].

use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::gpu::ComputeDevice;
use crate::render::{Renderer, FRAME_LEN};
use crate::scene::SceneSpec;
use crate::sim::{threads_or_all, PrivilegedState, StepOutcome, VecEnv};

/// N grasp worlds in lockstep with a camera: [`VecEnv`] plus the [`Renderer`] of a device.
pub struct PixelVecEnv {
    env: VecEnv,
    renderer: Renderer,
    scene: SceneSpec,
    device: ComputeDevice,
    /// `[N, 3, 32, 64]` u8: every environment's current frame.
    frames: Vec<u8>,
    /// `[N, 3, 32, 64]` u8: the frame each episode that ended in the latest step ended in
    /// (meaningless where it did not end; rendered only in a step where one ended).
    final_frames: Vec<u8>,
    outcomes: Vec<StepOutcome>,
    /// No step since the worlds were built (their first episodes have not started moving).
    fresh: bool,
}

impl PixelVecEnv {
    /// `n` environments of `scene` under master seed `seed` (each world's seed derives from it as
    /// in training: [`crate::sim::env_seed`]), stepped on `threads` threads (0: all cores),
    /// rendered on `device`.
    pub fn new(
        scene: &SceneSpec,
        n: usize,
        seed: u64,
        threads: usize,
        device: ComputeDevice,
    ) -> Result<Self> {
        if n == 0 {
            bail!("num_envs must be at least 1 (got 0)");
        }
        let env = VecEnv::new(scene, n, seed, threads_or_all(threads))?;
        let renderer = Renderer::new(&device, scene)?;
        let mut me = Self {
            env,
            renderer,
            scene: scene.clone(),
            device,
            frames: Vec::new(),
            final_frames: Vec::new(),
            outcomes: Vec::new(),
            fresh: true,
        };
        me.render()?;
        Ok(me)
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
                self.fresh = true;
            }
            None if self.fresh => {}
            None => {
                self.env.reset_all();
                self.fresh = true;
            }
        }
        self.outcomes.clear();
        self.render()
    }

    /// Steps every environment with its action a = (a_shoulder, a_hand) ∈ [-1, 1]²; then the
    /// frames are those of the new states (of the next episode where one ended). An action that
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
        if self.outcomes.iter().any(|o| o.done) {
            self.env
                .render_final(&mut self.renderer, &mut self.final_frames)?;
        }
        self.render()?;
        Ok(&self.outcomes)
    }

    fn render(&mut self) -> Result<()> {
        self.env.render(&mut self.renderer, &mut self.frames)
    }

    /// `[N, 3, 32, 64]` u8: the current frame of every environment.
    pub fn frames(&self) -> &[u8] {
        &self.frames
    }

    /// `[N, 3, 32, 64]` u8: the frames the episodes that ended in the latest step ended in,
    /// meaningful only at those environments' rows (the others hold older frames).
    pub fn final_frames(&self) -> &[u8] {
        &self.final_frames
    }

    /// Environment `i`'s final frame of the episode that ended in the latest step (`[3, 32, 64]`
    /// u8), or `None` where none ended.
    pub fn final_frame(&self, i: usize) -> Option<&[u8]> {
        let o = self.outcomes.get(i)?;
        o.done
            .then(|| &self.final_frames[i * FRAME_LEN..(i + 1) * FRAME_LEN])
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
    pub steps: usize,
    pub envs: usize,
    pub episodes: usize,
    pub successes: usize,
    pub topples: usize,
    pub truncations: usize,
}

/// `lagrasp rollout`: steps `env` through `actions` (`[steps, N]`, one action per environment
/// per step) and writes what it returned into `dir`, as raw arrays (u8, or little-endian f32):
/// - `obs.u8` `[steps + 1, N, 3, 32, 64]`: the frames before the first step, then after each;
/// - `final_obs.u8` `[steps, N, 3, 32, 64]`: the frame an episode ended in (zeros elsewhere);
/// - `reward.f32` `[steps, N]`: r_ext;
/// - `flags.u8` `[steps, N, 4]`: terminated, truncated, success, toppled (0 or 1).
///
/// The Python package's tests compare its `GraspVectorEnv` with these files bit for bit.
pub fn rollout(env: &mut PixelVecEnv, actions: &[[f32; 2]], dir: &Path) -> Result<RolloutSummary> {
    let n = env.len();
    let steps = actions.len() / n;
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut obs = Vec::with_capacity((steps + 1) * n * FRAME_LEN);
    let mut final_obs = vec![0u8; steps * n * FRAME_LEN];
    let (mut reward, mut flags) = (
        Vec::with_capacity(steps * n * 4),
        Vec::with_capacity(steps * n * 4),
    );
    let mut sum = RolloutSummary {
        steps,
        envs: n,
        ..Default::default()
    };
    obs.extend_from_slice(env.frames());
    for (t, acts) in actions.chunks_exact(n).enumerate() {
        env.step(acts)?;
        for (i, o) in env.outcomes().iter().enumerate() {
            reward.extend_from_slice(&o.reward.to_le_bytes());
            let truncated = o.done && !o.terminal;
            flags.extend([o.terminal, truncated, o.success, o.toppled].map(u8::from));
            if let Some(f) = env.final_frame(i) {
                final_obs[(t * n + i) * FRAME_LEN..][..FRAME_LEN].copy_from_slice(f);
            }
            sum.episodes += o.done as usize;
            sum.successes += o.success as usize;
            sum.topples += o.toppled as usize;
            sum.truncations += truncated as usize;
        }
        obs.extend_from_slice(env.frames());
    }
    for (name, bytes) in [
        ("obs.u8", &obs),
        ("final_obs.u8", &final_obs),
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
