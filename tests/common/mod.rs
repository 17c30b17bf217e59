//! Shared by the learner tests (`tests/learner.rs`, `tests/gpu.rs`).

use lagrasp::agent::cacla::{CaclaConfig, LatentBatch, PixelBatch};
use lagrasp::agent::learner::{Learner, LearnerBackend};
use lagrasp::policy::BaselinePolicy;
use lagrasp::render::cpu::CpuRenderer;
use lagrasp::scene::SceneSpec;
use lagrasp::sim::VecEnv;

/// Largest |a − b| over two parameter vectors.
pub fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// `n` frames of the default scene after a few random steps.
pub fn frames(n: usize) -> Vec<u8> {
    let sc = SceneSpec::default_scene();
    let mut env = VecEnv::new(&sc, n, 11, 2).unwrap();
    let mut pol = BaselinePolicy::parse("random", n, 11).unwrap();
    let (mut act, mut obs) = (Vec::new(), Vec::new());
    for _ in 0..6 {
        pol.act(&env, &mut act);
        env.step(&act, &mut obs);
    }
    let mut frames = Vec::new();
    env.render_cpu(&CpuRenderer::new(&sc), &mut frames);
    frames
}

/// |a − b| relative to max(1, |a|).
fn rel(a: f32, b: f32) -> f32 {
    (a - b).abs() / a.abs().max(1.0)
}

/// What [`learner_parity`] measured: the largest difference of each quantity.
#[derive(Debug, Default)]
pub struct Parity {
    pub phi: f32,
    pub td_error: f32,
    /// Relative to max(1, |loss|): L_rec is a sum over a frame's 6,144 values (~10-50 here).
    pub losses: f32,
    pub net: f32,
    pub actor: f32,
    pub target: f32,
    /// How far the CPU learner's actor and net moved (the comparison must not be vacuous).
    pub actor_moved: f32,
    pub net_moved: f32,
}

impl Parity {
    /// The two learners agree to float rounding, and the comparison was not vacuous (both
    /// networks and the actor trained).
    pub fn assert_agrees(&self) {
        let p = self;
        assert!(
            p.phi < 1e-4 && p.td_error < 1e-4 && p.losses < 1e-5,
            "{p:?}"
        );
        // Three Adam steps move each parameter by up to ~3e-3 (lr 1e-3).
        assert!(p.net < 1e-5 && p.actor < 1e-6 && p.target < 1e-6, "{p:?}");
        assert!(
            p.net_moved > 1e-3 && p.actor_moved > 1e-4,
            "nothing trained: {p:?}"
        );
    }
}

/// The hand-written CPU learner and a burn learner on `burn`, from the same seed, through
/// `rounds` x (pixel update, latent update, target update) on `n` real frames.
pub fn learner_parity(burn: LearnerBackend, n: usize, rounds: usize) -> Parity {
    learner_parity_at(burn, n, rounds, None)
}

/// [`learner_parity`] with the CPU learner's kernels at a given SIMD level.
pub fn learner_parity_at(
    burn: LearnerBackend,
    n: usize,
    rounds: usize,
    simd: Option<lagrasp::agent::conv::Simd>,
) -> Parity {
    let frames = frames(2 * n);
    let (s, s_next) = frames.split_at(frames.len() / 2);
    let a: Vec<[f32; 2]> = (0..n).map(|i| [0.1 * i as f32 - 0.3, 0.5]).collect();
    let r: Vec<f32> = (0..n).map(|i| [0.0, 10.0, -10.0, 0.3][i % 4]).collect();
    let terminal: Vec<bool> = (0..n).map(|i| i % 3 == 1).collect();
    let weight: Vec<f32> = (0..n).map(|i| 0.5 + 0.1 * (i % 5) as f32).collect();
    let cfg = CaclaConfig::default();
    let mut cpu = Learner::new(cfg.clone(), &LearnerBackend::Cpu, 21).unwrap();
    let mut other = Learner::new(cfg, &burn, 21).unwrap();
    if let (Some(level), Learner::Cpu(l)) = (simd, &mut cpu) {
        l.simd = level;
    }
    assert_eq!(
        cpu.networks(),
        other.networks(),
        "the same seed must give both learners the same networks"
    );
    let start = cpu.networks();
    let mut p = Parity::default();
    let pb = PixelBatch {
        s: s.into(),
        s_next: s_next.into(),
        a: &a,
        r: &r,
        terminal: &terminal,
        weight: &weight,
    };
    for _ in 0..rounds {
        let (x, y) = (cpu.encode(s).unwrap(), other.encode(s).unwrap());
        p.phi = p.phi.max(max_diff(x.as_flattened(), y.as_flattened()));
        let (u, v) = (
            cpu.pixel_update(&pb).unwrap(),
            other.pixel_update(&pb).unwrap(),
        );
        p.td_error = p.td_error.max(max_diff(&u.td_error, &v.td_error));
        p.losses = p
            .losses
            .max(rel(u.rec_loss, v.rec_loss))
            .max(rel(u.critic_loss, v.critic_loss));
        let phi_next = cpu.encode(s_next).unwrap();
        let lb = LatentBatch {
            phi: &x,
            phi_next: &phi_next,
            a: &a,
            r: &r,
            terminal: &terminal,
            weight: &weight,
        };
        let (u, v) = (
            cpu.latent_update(&lb).unwrap(),
            other.latent_update(&lb).unwrap(),
        );
        p.td_error = p.td_error.max(max_diff(&u.td_error, &v.td_error));
        p.losses = p
            .losses
            .max(rel(u.critic_loss, v.critic_loss))
            .max(rel(u.actor_loss, v.actor_loss));
        cpu.update_target();
        other.update_target();
        let (na, nb) = (cpu.networks(), other.networks());
        p.net = p.net.max(max_diff(&na.net, &nb.net));
        p.actor = p.actor.max(max_diff(&na.actor, &nb.actor));
        p.target = p.target.max(max_diff(&na.target, &nb.target));
        p.actor_moved = max_diff(&na.actor, &start.actor);
        p.net_moved = max_diff(&na.net, &start.net);
    }
    p
}
