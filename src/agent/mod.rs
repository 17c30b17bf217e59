//! The agent of Deep ICAC (§III-B, §IV): the burn networks (Fig. 1), the CACLA learner (Eq. 2-5)
//! and the prioritized replay buffers.

pub mod cacla;
pub mod nets;
pub mod replay;
