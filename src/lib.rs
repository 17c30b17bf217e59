//! lagrasp: Deep ICAC + LA-Imagination (Hafez et al.), robotic grasping from pixels.
//!
//! See `ARCHITECTURE.md` for the map of modules and the data flow of one training step.

pub mod agent;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod eval;
pub mod gpu;
pub mod imagination;
pub mod inspect;
pub mod memory;
pub mod plot;
pub mod policy;
pub mod render;
pub mod report;
pub mod reproduce;
pub mod run_dir;
pub mod run_state;
pub mod scene;
pub mod sim;
pub mod tensorboard;
pub(crate) mod text_only;
pub mod train;
pub mod vector_env;
pub mod world_model;
