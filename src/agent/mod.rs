//! The agent of Deep ICAC (§III-B, §IV): the networks (Fig. 1), the CACLA learner (Eq. 2-5) in two
//! implementations (hand-written for the CPU, burn for the GPU) and the prioritized replay buffers.

pub mod burn_learner;
pub mod cacla;
pub mod conv;
pub mod cpu_learner;
pub mod learner;
pub mod nets;
pub mod replay;
