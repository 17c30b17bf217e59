//! `VecEnv`: N grasp worlds stepped in lockstep, in parallel with rayon.
//!
//! Each rayon task gets one contiguous chunk of worlds (cache-friendly; STACK.md measured 3x
//! slowdowns when one thread sweeps hundreds of worlds interleaved). Every world draws its
//! episodes from its own seed, derived from one master seed, so results are bit-identical
//! whatever the thread count.

use std::sync::Arc;

use rayon::prelude::*;

use super::state::{StateObs, StateSpec};
use super::world::{GraspWorld, StepOutcome, WorldSnapshot};
use crate::render::{cpu::CpuRenderer, Primitive, Renderer, FRAME_LEN};
use crate::scene::SceneSpec;

/// `t` worker threads, or all cores for 0.
pub fn threads_or_all(t: usize) -> usize {
    if t == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        t
    }
}

/// The seed of environment `index` under master seed `master` (SplitMix64 of both).
pub fn env_seed(master: u64, index: u64) -> u64 {
    splitmix64(splitmix64(master) ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// SplitMix64's output function: a cheap, well-mixed bijection of u64.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// N environments in lockstep with auto-reset.
pub struct VecEnv {
    worlds: Vec<GraspWorld>,
    pool: rayon::ThreadPool,
    /// Primitives of every world, `[N, per_env]`, refreshed after every step.
    prims: Vec<Primitive>,
    /// Primitives of each world's last state before an auto-reset (valid where `done`).
    final_prims: Vec<Primitive>,
    per_env: usize,
    /// How worlds are shared among threads (see [`Schedule`]).
    pub schedule: Schedule,
    /// When set, every step fills [`StepOutcome::state`] with the world's state observation
    /// after the step, before the reset (`observation = "state"`).
    pub state_spec: Option<StateSpec>,
}

/// How [`VecEnv::step`] shares the worlds among its threads. Results are bit-identical either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Schedule {
    /// Eight contiguous chunks per thread, balanced by rayon's work stealing (the default).
    #[default]
    Stealing,
    /// One contiguous block per thread, always the same thread for the same worlds (no
    /// stealing; each world's allocations stay on one thread's heap).
    Pinned,
}

impl VecEnv {
    /// `n` environments of `scene`, seeded from `seed`, stepped on `threads` threads.
    pub fn new(scene: &SceneSpec, n: usize, seed: u64, threads: usize) -> anyhow::Result<Self> {
        anyhow::ensure!(n > 0, "the number of environments must be at least 1");
        crate::memory::envs(&format!("{n} environments"), n).check()?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()?;
        let scene = Arc::new(scene.clone());
        let worlds: Vec<GraspWorld> = pool.install(|| {
            (0..n)
                .into_par_iter()
                .map(|i| GraspWorld::new(scene.clone(), env_seed(seed, i as u64)))
                .collect()
        });
        let per_env = worlds[0].primitive_count();
        let mut env = Self {
            prims: vec![Primitive::default(); n * per_env],
            final_prims: vec![Primitive::default(); n * per_env],
            worlds,
            pool,
            per_env,
            schedule: Schedule::default(),
            state_spec: None,
        };
        env.refresh_primitives();
        Ok(env)
    }

    pub fn len(&self) -> usize {
        self.worlds.len()
    }

    pub fn is_empty(&self) -> bool {
        self.worlds.is_empty()
    }

    pub fn threads(&self) -> usize {
        self.pool.current_num_threads()
    }

    /// Steps the worlds on `threads` threads from now on (results are the same whatever the
    /// count).
    pub fn set_threads(&mut self, threads: usize) -> anyhow::Result<()> {
        if threads.max(1) != self.threads() {
            self.pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .build()?;
        }
        Ok(())
    }

    pub fn worlds(&self) -> &[GraspWorld] {
        &self.worlds
    }

    pub fn worlds_mut(&mut self) -> &mut [GraspWorld] {
        &mut self.worlds
    }

    /// Primitives per environment.
    pub fn primitives_per_env(&self) -> usize {
        self.per_env
    }

    /// Current primitives of all environments, `[N, per_env]`.
    pub fn primitives(&self) -> &[Primitive] {
        &self.prims
    }

    /// Primitives of the last state of the episodes that ended in the latest step (the final
    /// observation s_{t+1} of a done environment; meaningless where the step was not done).
    pub fn final_primitives(&self) -> &[Primitive] {
        &self.final_prims
    }

    /// Worlds per rayon task: contiguous runs, eight per thread, so work stealing evens out
    /// episodes of unequal cost (a grasp attempt runs ~3x the physics of a plain move).
    fn chunk(&self) -> usize {
        self.worlds.len().div_ceil(8 * self.threads()).max(1)
    }

    /// Steps every environment with its action; an environment whose episode ends reports the
    /// ending transition (reward, `done`, `terminal`, success/topple) and starts a new episode
    /// in the same call, so [`Self::primitives`] shows the new episode's first state.
    pub fn step(&mut self, actions: &[[f32; 2]], out: &mut Vec<StepOutcome>) {
        assert_eq!(
            actions.len(),
            self.worlds.len(),
            "one action per environment"
        );
        out.clear();
        out.resize(self.worlds.len(), StepOutcome::default());
        let per = self.per_env;
        let spec = self.state_spec;
        let step_chunk = |ws: &mut [GraspWorld],
                          acts: &[[f32; 2]],
                          outs: &mut [StepOutcome],
                          fin: &mut [Primitive]| {
            for (k, (w, a)) in ws.iter_mut().zip(acts).enumerate() {
                let mut o = w.step(*a);
                if let Some(spec) = spec {
                    o.state = super::state::observe(w, spec);
                }
                if o.done {
                    w.primitives(&mut fin[k * per..(k + 1) * per]);
                    w.reset();
                }
                outs[k] = o;
            }
        };
        let worlds = &mut self.worlds;
        let final_prims = &mut self.final_prims;
        match self.schedule {
            Schedule::Stealing => {
                let chunk = worlds
                    .len()
                    .div_ceil(8 * self.pool.current_num_threads())
                    .max(1);
                self.pool.install(|| {
                    worlds
                        .par_chunks_mut(chunk)
                        .zip(actions.par_chunks(chunk))
                        .zip(out.par_chunks_mut(chunk))
                        .zip(final_prims.par_chunks_mut(chunk * per))
                        .for_each(|(((ws, acts), outs), fin)| step_chunk(ws, acts, outs, fin));
                });
            }
            Schedule::Pinned => {
                let block = worlds
                    .len()
                    .div_ceil(self.pool.current_num_threads())
                    .max(1);
                let blocks: Vec<_> = worlds
                    .chunks_mut(block)
                    .zip(actions.chunks(block))
                    .zip(out.chunks_mut(block))
                    .zip(final_prims.chunks_mut(block * per))
                    .map(|(((ws, acts), outs), fin)| std::sync::Mutex::new((ws, acts, outs, fin)))
                    .collect();
                self.pool.broadcast(|ctx| {
                    if let Some(b) = blocks.get(ctx.index()) {
                        let mut g = b.lock().expect("one thread per block");
                        let (ws, acts, outs, fin) = &mut *g;
                        step_chunk(ws, acts, outs, fin);
                    }
                });
            }
        }
        self.refresh_primitives();
    }

    /// Every world's state observation now (after any reset: each episode's current state).
    pub fn states(&self, spec: StateSpec) -> Vec<StateObs> {
        self.worlds
            .iter()
            .map(|w| super::state::observe(w, spec))
            .collect()
    }

    /// Every world's [`WorldSnapshot`] (for checkpoints).
    pub fn snapshots(&self) -> Vec<WorldSnapshot> {
        self.worlds.iter().map(GraspWorld::snapshot).collect()
    }

    /// A VecEnv rebuilt from [`Self::snapshots`]: bit-identical to the one they were taken from.
    pub fn restore(
        scene: &SceneSpec,
        snaps: &[WorldSnapshot],
        threads: usize,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(!snaps.is_empty(), "a VecEnv snapshot holds no worlds");
        crate::memory::envs("the snapshot's worlds", snaps.len()).check()?;
        for (i, s) in snaps.iter().enumerate() {
            s.check(scene)
                .map_err(|e| anyhow::anyhow!("environment {i} of the snapshot: {e}"))?;
        }
        let mut env = Self::new(scene, 1, 0, threads)?;
        let scene = Arc::new(scene.clone());
        env.worlds = env.pool.install(|| {
            snaps
                .par_iter()
                .map(|s| GraspWorld::restore(scene.clone(), s))
                .collect()
        });
        let n = env.worlds.len();
        env.prims = vec![Primitive::default(); n * env.per_env];
        env.final_prims = vec![Primitive::default(); n * env.per_env];
        env.refresh_primitives();
        Ok(env)
    }

    /// Resets every environment to a new episode.
    pub fn reset_all(&mut self) {
        let chunk = self.chunk();
        let worlds = &mut self.worlds;
        self.pool.install(|| {
            worlds
                .par_chunks_mut(chunk)
                .for_each(|ws| ws.iter_mut().for_each(GraspWorld::reset))
        });
        self.refresh_primitives();
    }

    fn refresh_primitives(&mut self) {
        let chunk = self.chunk();
        let per = self.per_env;
        let worlds = &self.worlds;
        let prims = &mut self.prims;
        self.pool.install(|| {
            prims
                .par_chunks_mut(chunk * per)
                .zip(worlds.par_chunks(chunk))
                .for_each(|(p, ws)| {
                    for (k, w) in ws.iter().enumerate() {
                        w.primitives(&mut p[k * per..(k + 1) * per]);
                    }
                })
        });
    }

    /// Renders the current frames of all environments into `out` (`[N, 3, 32, 64]` u8), on this
    /// VecEnv's thread pool.
    pub fn render_cpu(&self, renderer: &CpuRenderer, out: &mut Vec<u8>) {
        out.resize(self.worlds.len() * FRAME_LEN, 0);
        self.pool
            .install(|| renderer.render_batch(&self.prims, self.per_env, out));
    }

    /// Renders the final frames of the episodes that ended in the latest step.
    pub fn render_final_cpu(&self, renderer: &CpuRenderer, out: &mut Vec<u8>) {
        out.resize(self.worlds.len() * FRAME_LEN, 0);
        self.pool
            .install(|| renderer.render_batch(&self.final_prims, self.per_env, out));
    }

    /// Renders the current frames of all environments through `renderer` (CPU: on this VecEnv's
    /// pool; GPU: one dispatch) into `out` (`[N, 3, 32, 64]` u8).
    pub fn render(&self, renderer: &mut Renderer, out: &mut Vec<u8>) -> anyhow::Result<()> {
        self.pool
            .install(|| renderer.render_batch(&self.prims, self.per_env, out))
    }

    /// Renders the final frames of the episodes that ended in the latest step through `renderer`.
    pub fn render_final(&self, renderer: &mut Renderer, out: &mut Vec<u8>) -> anyhow::Result<()> {
        self.pool
            .install(|| renderer.render_batch(&self.final_prims, self.per_env, out))
    }

    /// Runs `f` on this VecEnv's thread pool.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
}
