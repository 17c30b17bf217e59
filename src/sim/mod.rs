//! The grasp task (§V): one rapier3d world per environment ([`GraspWorld`]) and N of them stepped
//! in parallel ([`VecEnv`]).
//!
//! Architecture Invariant: `sim` knows nothing of wgpu or burn. It hands the renderer plain
//! [`crate::render::Primitive`]s.

pub mod batch;
pub mod state;
pub mod world;

pub use batch::{env_seed, threads_or_all, Schedule, VecEnv};
pub use world::{GraspWorld, Phase, PrivilegedState, StepOutcome, TraceRow, WorldSnapshot};
