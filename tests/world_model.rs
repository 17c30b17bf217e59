//! The world model and LA-imagination on synthetic latent data with a known linear dynamics
//! φ' = Aφ + Ba and reward r = c·φ + d·a: the local model learns it, <e_prd> falls, and
//! LA-imagination's rollouts deepen as it does; static imagination always runs D_max steps;
//! everything is deterministic given a seed, whatever the thread count.

use lagrasp::imagination::{Imagination, ImaginationKind, ImaginedTransition};
use lagrasp::world_model::{
    Action, ImaginationScale, Latent, StepInputs, StepReport, WorldModel, WorldModelConfig,
    LATENT_DIM,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// A known linear latent dynamics and reward.
struct Linear {
    a: [[f32; LATENT_DIM]; LATENT_DIM],
    b: [[f32; 2]; LATENT_DIM],
    c: Latent,
    d: Action,
}

impl Linear {
    fn new(seed: u64) -> Self {
        let mut rng = Pcg64::seed_from_u64(seed);
        Self {
            a: std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    if i == j {
                        0.5
                    } else {
                        rng.random_range(-0.1..0.1)
                    }
                })
            }),
            b: std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(-0.3..0.3))),
            c: std::array::from_fn(|_| rng.random_range(-0.2..0.2)),
            d: [0.3, -0.2],
        }
    }

    fn step(&self, phi: &Latent, a: &Action) -> (Latent, f32) {
        let next = std::array::from_fn(|i| {
            (0..LATENT_DIM).map(|j| self.a[i][j] * phi[j]).sum::<f32>()
                + self.b[i][0] * a[0]
                + self.b[i][1] * a[1]
        });
        let r = (0..LATENT_DIM).map(|j| self.c[j] * phi[j]).sum::<f32>()
            + self.d[0] * a[0]
            + self.d[1] * a[1];
        (next, r)
    }
}

/// Per step: e_prd, <e_prd>, and each imagination's depth.
struct Curves {
    e_prd: Vec<f32>,
    mean: Vec<f32>,
    depth: Vec<u32>,
    reports: Vec<StepReport>,
    imagined: Vec<ImaginedTransition>,
}

/// `steps` single-environment steps of uniformly drawn (φ, a) through the linear system, with
/// one node (e_max far beyond the data) and one imagination rollout from φ_t after each step.
fn run(steps: usize, kind: ImaginationKind, cfg: WorldModelConfig, seed: u64) -> Curves {
    let sys = Linear::new(1);
    let mut wm = WorldModel::new(cfg.clone(), seed).unwrap();
    let mut imag = Imagination::new(kind, &cfg, 1, seed);
    let mut rng = Pcg64::seed_from_u64(seed ^ 77);
    let mut c = Curves {
        e_prd: vec![],
        mean: vec![],
        depth: vec![],
        reports: vec![],
        imagined: vec![],
    };
    for _ in 0..steps {
        let phi: Latent = std::array::from_fn(|_| rng.random_range(0.0..1.0));
        let a: Action = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let (next, r) = sys.step(&phi, &a);
        let rep = wm
            .observe(&StepInputs {
                phi: &[phi],
                action: &[a],
                r_ext: &[r],
                next_phi: &[next],
                terminal: &[false],
            })
            .unwrap();
        let d = imag.rollouts(
            &wm,
            &[(rep.nodes[0], phi)],
            |b: &[Latent]| b.iter().map(|p| [p[0] - 0.5, p[1] - 0.5]).collect(),
            &mut c.imagined,
        );
        c.e_prd.push(rep.e_prd[0]);
        c.mean.push(rep.mean_e_prd[0]);
        c.depth.push(d[0]);
        c.reports.push(rep);
    }
    assert_eq!(wm.nodes(), 1, "one node: e_max lies beyond the data");
    c
}

fn one_node(scale: ImaginationScale) -> WorldModelConfig {
    WorldModelConfig {
        e_max: 1e5,
        imagination_scale: scale,
        ..Default::default()
    }
}

fn mean_f(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
}

fn mean_u(v: &[u32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64
}

#[test]
fn local_model_learns_linear_dynamics_and_la_depth_rises() {
    let c = run(
        3000,
        ImaginationKind::La,
        one_node(ImaginationScale::LifeMax),
        1,
    );
    // The error falls below 1e-3 within a few thousand steps.
    let late = mean_f(&c.e_prd[2500..]);
    assert!(late < 1e-3, "mean e_prd over steps 2500..3000: {late:e}");
    assert!(mean_f(&c.e_prd[..100]) > 100.0 * late);
    // <e_prd> falls.
    assert!(
        c.mean[2999] < 0.01 * c.mean[50],
        "{} -> {}",
        c.mean[50],
        c.mean[2999]
    );
    // LA depth: none while the node is new (fewer than σ = 40 predictions), then rising as the
    // error falls, to nearly D_max = 7.
    assert!(
        c.depth[..39].iter().all(|&d| d == 0),
        "{:?}",
        &c.depth[..39]
    );
    let (d1, d2, d3) = (
        mean_u(&c.depth[40..140]),
        mean_u(&c.depth[140..1000]),
        mean_u(&c.depth[2000..]),
    );
    assert!(
        d1 < d2 && d2 <= d3 && d3 > 6.5,
        "depth {d1:.2} {d2:.2} {d3:.2}"
    );
    assert!(c.depth.iter().all(|&d| d <= 7));
}

#[test]
fn la_depth_with_the_literal_window_max_scale() {
    // Algorithm 1 read literally: <e_t> over its max over the last W averages. Depth is 0 while
    // the node is new, positive while the error falls fast, and it tapers off once the error
    // stops falling (the scaled error then hovers near 1, however small the error).
    let c = run(
        3000,
        ImaginationKind::La,
        one_node(ImaginationScale::WindowMax),
        1,
    );
    assert!(c.depth[..39].iter().all(|&d| d == 0));
    let (fast, late) = (mean_u(&c.depth[40..500]), mean_u(&c.depth[2000..]));
    assert!(fast > 0.15, "depth while the error falls: {fast:.3}");
    assert!(
        late < fast,
        "depth after convergence {late:.3} vs {fast:.3}"
    );
    assert!(mean_f(&c.e_prd[2500..]) < 1e-3);
}

#[test]
fn static_imagination_always_runs_d_max() {
    let c = run(
        300,
        ImaginationKind::Static,
        one_node(ImaginationScale::WindowMax),
        2,
    );
    assert!(c.depth.iter().all(|&d| d == 7), "{:?}", c.depth);
    assert_eq!(c.imagined.len(), 300 * 7);
    let n = run(
        50,
        ImaginationKind::None,
        one_node(ImaginationScale::WindowMax),
        2,
    );
    assert!(n.imagined.is_empty());
}

#[test]
fn deterministic_given_a_seed_whatever_the_threads() {
    let go = |threads: usize, seed: u64| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let c = run(
                400,
                ImaginationKind::La,
                one_node(ImaginationScale::LifeMax),
                seed,
            );
            (c.reports, c.imagined)
        })
    };
    let a = go(1, 5);
    assert!(!a.1.is_empty());
    assert!(a == go(2, 5), "1 vs 2 threads");
    assert!(a == go(1, 5), "rerun");
    assert!(a.1 != go(1, 6).1, "another seed imagines otherwise");
}

/// Many environments on trajectories through a 3-D slab of the latent space with the paper's
/// e_max: the map grows, nodes come and go consistently, and every reported quantity is sane.
#[test]
fn many_environments_grow_a_consistent_map() {
    let envs = 16;
    let cfg = WorldModelConfig::default();
    let mut wm = WorldModel::new(cfg.clone(), 3).unwrap();
    let mut imag = Imagination::new(ImaginationKind::Static, &cfg, envs, 3);
    let mut rng = Pcg64::seed_from_u64(4);
    let start = |rng: &mut Pcg64| -> Latent {
        std::array::from_fn(|k| {
            if k < 3 {
                rng.random_range(0.0..12.0)
            } else {
                1.0
            }
        })
    };
    let mut phi: Vec<Latent> = (0..envs).map(|_| start(&mut rng)).collect();
    let (mut created, mut removed) = (0, 0);
    for t in 0..600 {
        let act: Vec<Action> = (0..envs)
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        let next: Vec<Latent> = phi
            .iter()
            .zip(&act)
            .map(|(p, a)| {
                std::array::from_fn(|k| match k {
                    0 => (p[0] + 0.8 * a[0]).clamp(0.0, 12.0),
                    1 => (p[1] + 0.8 * a[1]).clamp(0.0, 12.0),
                    2 => (p[2] + 0.4 * (a[0] - a[1])).clamp(0.0, 12.0),
                    _ => p[k],
                })
            })
            .collect();
        let terminal: Vec<bool> = (0..envs).map(|e| (t + e) % 50 == 49).collect();
        let r_ext: Vec<f32> = terminal
            .iter()
            .map(|&d| if d { 10.0 } else { 0.0 })
            .collect();
        let rep = wm
            .observe(&StepInputs {
                phi: &phi,
                action: &act,
                r_ext: &r_ext,
                next_phi: &next,
                terminal: &terminal,
            })
            .unwrap();
        created += rep.created;
        removed += rep.removed.len();
        for &n in &rep.nodes {
            assert!(wm.itm().is_alive(n) && wm.models().is_alive(n));
        }
        for &r in &rep.removed {
            if !wm.itm().is_alive(r) {
                assert!(
                    !wm.models().is_alive(r),
                    "a removed node's model goes with it"
                );
            }
        }
        assert!(rep.r_int.iter().all(|r| (-1.0..=1.0).contains(r)));
        assert!(rep.e_per.iter().all(|e| e.is_finite() && *e >= 0.0));
        let starts: Vec<_> = rep.nodes.iter().copied().zip(phi.iter().copied()).collect();
        let mut out = Vec::new();
        let d = imag.rollouts(
            &wm,
            &starts,
            |b: &[Latent]| vec![[0.0, 0.0]; b.len()],
            &mut out,
        );
        assert!(d.iter().all(|&x| x == 7));
        assert!(out.iter().all(|t| wm.itm().is_alive(t.node)));
        phi = next
            .iter()
            .zip(&terminal)
            .map(|(n, &done)| if done { start(&mut rng) } else { *n })
            .collect();
    }
    assert!(wm.nodes() > 20, "nodes {}", wm.nodes());
    assert_eq!(created, wm.nodes() + removed);
    for n in wm.itm().node_ids() {
        assert!(wm.models().is_alive(n));
    }
    assert!(wm.models().slots() >= wm.itm().slots());
}

#[test]
fn bad_inputs_are_errors() {
    let mut wm = WorldModel::new(WorldModelConfig::default(), 1).unwrap();
    let phi = [[0.0f32; LATENT_DIM]; 2];
    let e = wm
        .observe(&StepInputs {
            phi: &phi,
            action: &[[0.0, 0.0]],
            r_ext: &[0.0, 0.0],
            next_phi: &phi,
            terminal: &[false, false],
        })
        .unwrap_err();
    assert!(e.to_string().contains("differ in length"), "{e}");
    let mut nan = phi;
    nan[1][4] = f32::NAN;
    let e = wm
        .observe(&StepInputs {
            phi: &nan,
            action: &[[0.0, 0.0]; 2],
            r_ext: &[0.0, 0.0],
            next_phi: &phi,
            terminal: &[false, false],
        })
        .unwrap_err();
    assert!(e.to_string().contains("environment 1"), "{e}");
    let bad = WorldModelConfig {
        d_max: 5000,
        ..Default::default()
    };
    let e = WorldModel::new(bad, 1).err().unwrap().to_string();
    assert!(e.contains("`world_model.d_max`"), "{e}");
}

#[test]
fn one_and_eight_environments_give_a_node_the_same_model_steps_per_transition() {
    // §V: 10 steps on M and R per timestep of the one robot. Eight transitions that reach one
    // node in one lockstep give it 80 steps, as eight lone timesteps do; `per-node` (before
    // 2026-12-15) gave them 10.
    let lin = Linear::new(4);
    let mut rng = Pcg64::seed_from_u64(5);
    let batch: Vec<(Latent, Action)> = (0..8)
        .map(|_| {
            (
                std::array::from_fn(|_| rng.random_range(0.0..0.3)),
                std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            )
        })
        .collect();
    let observe = |wm: &mut WorldModel, items: &[(Latent, Action)]| {
        let phi: Vec<Latent> = items.iter().map(|x| x.0).collect();
        let action: Vec<Action> = items.iter().map(|x| x.1).collect();
        let (next_phi, r_ext): (Vec<Latent>, Vec<f32>) =
            items.iter().map(|(p, a)| lin.step(p, a)).unzip();
        let rep = wm
            .observe(&StepInputs {
                phi: &phi,
                action: &action,
                r_ext: &r_ext,
                next_phi: &next_phi,
                terminal: &vec![false; items.len()],
            })
            .unwrap();
        assert!(rep.nodes.iter().all(|&n| n == rep.nodes[0]), "one node");
        rep.model_steps
    };
    let cfg = one_node(ImaginationScale::LifeMax);
    assert_eq!(cfg.train_steps, 10);
    let mut lockstep = WorldModel::new(cfg.clone(), 1).unwrap();
    assert_eq!(observe(&mut lockstep, &batch), 80);
    let mut alone = WorldModel::new(cfg.clone(), 1).unwrap();
    let one_by_one: u64 = batch.iter().map(|x| observe(&mut alone, &[*x])).sum();
    assert_eq!(one_by_one, 80);
    let per_node = WorldModelConfig {
        model_steps: lagrasp::world_model::ModelSteps::PerNode,
        ..cfg
    };
    let mut old = WorldModel::new(per_node, 1).unwrap();
    assert_eq!(observe(&mut old, &batch), 10);
}
