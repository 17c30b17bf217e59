//! The grasp task (§V): one rapier3d world per environment ([`GraspWorld`]) and N of them stepped
//! in parallel ([`VecEnv`]).
//!
//! Architecture Invariant: `sim` knows nothing of wgpu or burn. It hands the renderer plain
//! [`crate::render::Primitive`]s.

pub mod batch;
pub mod state;
pub mod world;

/// Entries of the state observation ([`state`]; φ's size, Fig. 1: 16).
pub const STATE_DIM: usize = 16;

/// A state observation ([`state`]): here, in the parent, because a [`StepOutcome`] carries one.
pub type StateObs = [f32; STATE_DIM];

pub use batch::{env_seed, threads_or_all, Schedule, VecEnv};
pub use world::{GraspWorld, Phase, PrivilegedState, StepOutcome, TraceRow, WorldSnapshot};
