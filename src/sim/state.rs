//! The state observation (`observation = "state"`, issue 35): the world's true state as a fixed
//! vector, in place of the encoder's φ = f(s). ManiSkill's `obs_mode = "state"` is the model:
//! everything downstream of φ (ITM, local models, r_int, imagination, the critic and actor
//! heads, PER) runs unchanged on it, so a run in this mode measures the method with a perfect
//! encoder.
//!
//! Layout of the 16 entries (each scaled to about [0, 1], and never below 0, so φ's range is
//! that of the ReLU latent it stands in for and imagination's clamp φ̂ ≥ 0 changes nothing real):
//!
//! | i | what | scaling |
//! |---|---|---|
//! | 0 | measured shoulder angle θ | (θ − lo) / (hi − lo), the scene's `arm.limits_deg` |
//! | 1 | the shoulder motor's target | as 0 |
//! | 2 | the glass's place on its arc: the shoulder angle that puts the hand at it | as 0 |
//! | 3 | the glass relative to the hand, (2) − (0) | 0.5 + 0.5 (glass − θ) / (hi − lo) |
//! | 4 | the glass's tilt from vertical | tilt / `task.topple_tilt_deg` (1 = toppled) |
//! | 5 | the hand's closure | 0 open, 1 closed (the command: the hand is open between steps unless it holds the glass) |
//! | 6 | the glass's distance from the shoulder axis | distance / `hand.reach` (≈ 1 where the hand can reach it) |
//! | 7 | time t / T | the episode's agent steps over `task.max_steps`; 0 when [`StateSpec::time`] is off |
//! | 8-15 | 0 | unused: φ is 16-D (Fig. 1) |
//!
//! Distances in this space: one 20° shoulder step moves entries 0, 1 and 3 by 0.33, 0.33 and
//! 0.17 on the reproduction's 60° window (a squared distance of ≈ 0.25), the glass's spawn arc
//! spans 0.42 of entry 2, and an episode spans entry 7's [0, 1]. e_max for this space is the
//! `state` preset's `world_model.e_max` (`crate::reproduce::Preset::state`).

use super::world::GraspWorld;

pub use super::{StateObs, STATE_DIM};

/// What the state observation holds (config fields of `observation = "state"`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StateSpec {
    /// Entry 7 is t / T (the episode's time). Not in the paper, whose camera does not see the
    /// time; with it the 50-step limit is part of the state, and a critic that treats the limit
    /// as terminal (`time_limit = "terminal"`) learns a value the state determines.
    pub time: bool,
}

/// The state observation of `w` now (the layout in the module doc).
pub fn observe(w: &GraspWorld, spec: StateSpec) -> StateObs {
    let sc = w.scene();
    let p = w.privileged();
    let [lo, hi] = sc.arm.limits_deg;
    let span = (hi - lo).max(1e-6);
    let unit = |deg: f32| ((deg - lo) / span).max(0.0);
    let s = sc.arm.shoulder;
    let radius = ((p.glass.x - s[0]).powi(2) + (p.glass.z - s[2]).powi(2)).sqrt();
    let mut o = [0.0; STATE_DIM];
    o[0] = unit(p.shoulder_deg);
    o[1] = unit(p.shoulder_target_deg);
    o[2] = unit(p.glass_deg);
    o[3] = (0.5 + 0.5 * (p.glass_deg - p.shoulder_deg) / span).max(0.0);
    o[4] = (p.glass_tilt_deg / sc.task.topple_tilt_deg.max(1e-6)).max(0.0);
    o[5] = if w.hand_closed() { 1.0 } else { 0.0 };
    o[6] = (radius / sc.hand.reach.max(1e-6)).max(0.0);
    if spec.time {
        o[7] = w.episode_steps() as f32 / sc.task.max_steps.max(1) as f32;
    }
    // A world whose physics has blown up would give NaN; φ must stay finite for the ITM.
    for v in &mut o {
        if !v.is_finite() {
            *v = 0.0;
        }
    }
    o
}
