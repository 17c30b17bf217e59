//! Issue 37, part 1: does φ stay alive through the first Eq. 5 updates?
//!
//! `trace`: one run from its start, every Eq. 5 update instrumented (through
//! `Trainer::pixel_observer`, which changes no bit of the run): on the update's minibatch before
//! it, φ's live units (of 16; a unit is live where it is > 0 for some frame) and which, the conv
//! layers' live channel shares, φ's dense-layer bias (mean, min); the gradient norm of each layer
//! (recovered from Adam's first moments, g = (m_t − β1·m_{t−1}) / (1 − β1)) and the norm of the
//! step Adam took; the critic's values V(f(s)), its targets y = V + δ and the rewards.
//!
//! `probe`: many seeds, each for its first U Eq. 5 updates (the run's own, random phase
//! included), and φ's live units at the end: on the last update's minibatch (64 frames of
//! B_pixel) and on the step's 8 environments (what `losses.csv`'s `latent_live` counts), and
//! how many of them vary over the minibatch (a live unit over dead convs is a constant).
//!
//! ```text
//! cargo run --release --example latent_probe -- trace RUN_DIR [--updates 56] [--set K=V]...
//! cargo run --release --example latent_probe -- probe RUN_DIR [--seeds 1-20] [--updates 500] [--set K=V]...
//! ```
//! RUN_DIR holds the `config.toml` and `scene.toml` to start from (e.g.
//! `docs/reproduce-cpu-v7/runs/none-d7-s3`); `--set` overrides a config field by its TOML path
//! (`--set latent_bias_init=3.0`, `--set cacla.lr_critic=1e-4`); nothing is written.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context, Result};
use lagrasp::agent::cacla::{PixelBatch, UpdateStats};
use lagrasp::agent::cpu_learner::{t, NET_OFF};
use lagrasp::agent::learner::Learner;
use lagrasp::config::TrainConfig;
use lagrasp::gpu::ComputeDevice;
use lagrasp::scene::SceneSpec;
use lagrasp::train::Trainer;

use lagrasp::agent::nets::LATENT;

/// The layers whose gradients are reported: (name, tensor range).
const LAYERS: [(&str, std::ops::Range<usize>); 7] = [
    ("conv1", t::E1W..t::E1B + 1),
    ("conv2", t::E2W..t::E2B + 1),
    ("conv3", t::E3W..t::E3B + 1),
    ("phiW", t::EFW..t::EFW + 1),
    ("phib", t::EFB..t::EFB + 1),
    ("dec", t::DFW..t::D4B + 1),
    ("V", t::V1W..t::V2B + 1),
];

fn config(dir: &Path, sets: &[String]) -> Result<TrainConfig> {
    let p = dir.join("config.toml");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let mut v: toml::Table = toml::from_str(&text).with_context(|| format!("{}", p.display()))?;
    for s in sets {
        let (key, val) = s
            .split_once('=')
            .with_context(|| format!("--set {s}: want KEY=VALUE"))?;
        let val: toml::Value = toml::from_str::<toml::Table>(&format!("x = {val}"))
            .with_context(|| format!("--set {s}: the value is not TOML"))?
            .remove("x")
            .context("no value")?;
        let mut table = &mut v;
        let parts: Vec<&str> = key.split('.').collect();
        for part in &parts[..parts.len() - 1] {
            table = table
                .entry(part.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()))
                .as_table_mut()
                .with_context(|| format!("--set {s}: `{part}` is not a table"))?;
        }
        table.insert(parts[parts.len() - 1].to_string(), val);
    }
    let cfg: TrainConfig = v.try_into().context("the config with --set")?;
    cfg.validate()?;
    Ok(cfg)
}

/// Units of φ whose range over the frames exceeds 1e-3 (a live unit can still be a constant:
/// its bias alone, where the conv layers below are dead), and φ's mean per-unit std (`losses.csv`'s
/// `latent_spread`, [`lagrasp::run_state::latent_health`]).
fn varying(phi: &[[f32; LATENT]]) -> (usize, f32) {
    let count = (0..LATENT)
        .filter(|&k| {
            let lo = phi.iter().map(|p| p[k]).fold(f32::INFINITY, f32::min);
            let hi = phi.iter().map(|p| p[k]).fold(f32::NEG_INFINITY, f32::max);
            hi - lo > 1e-3
        })
        .count();
    (count, lagrasp::run_state::latent_health(phi).1)
}

/// Units of φ that are > 0 for some frame, and the live mask as 16 characters.
fn live(phi: &[[f32; LATENT]]) -> (usize, String) {
    let mask: Vec<bool> = (0..LATENT)
        .map(|k| phi.iter().any(|p| p[k] > 0.0))
        .collect();
    let s = mask.iter().map(|&a| if a { '1' } else { '.' }).collect();
    (mask.iter().filter(|&&a| a).count(), s)
}

fn norm(v: impl Iterator<Item = f32>) -> f64 {
    v.map(|x| (x as f64).powi(2)).sum::<f64>().sqrt()
}

fn stats(v: &[f32]) -> (f32, f32, f32) {
    let n = v.len().max(1) as f32;
    let mean = v.iter().sum::<f32>() / n;
    let lo = v.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    (mean, lo, hi)
}

/// What the trace keeps between the two calls of one update.
struct Before {
    m: Vec<f32>,
    net: Vec<f32>,
    values: Vec<f32>,
}

/// The observer of `trace`: one line per Eq. 5 update.
fn tracer() -> lagrasp::train::PixelObserver {
    let mut before: Option<Before> = None;
    let mut update = 0usize;
    println!(
        "update live mask conv_live(1,2,3) phi_b(mean,min) phi_mean | grad norms {} | step norms phiW,phib | V(mean,min,max) y(mean,min,max) r(mean,max) | L_critic L_rec",
        LAYERS.map(|l| l.0).join(",")
    );
    Box::new(
        move |l: &Learner, b: &PixelBatch, st: Option<&UpdateStats>| {
            let Learner::Cpu(c) = l else { return };
            match st {
                None => {
                    let frames = b.s.packed();
                    let act = c.encoder_activity(&frames);
                    let (n, mask) = live(&act.phi);
                    let bias = &c.nets.net[NET_OFF[t::EFB]..NET_OFF[t::EFB + 1]];
                    let (bm, blo, _) = stats(bias);
                    let phim =
                        act.phi.iter().flatten().sum::<f32>() / (act.phi.len() * LATENT) as f32;
                    print!(
                        "{update:4} {n:2} {mask} {:.2},{:.2},{:.2} {bm:+.3},{blo:+.3} {phim:.4}",
                        act.conv_live[0], act.conv_live[1], act.conv_live[2]
                    );
                    before = Some(Before {
                        m: c.net_adam().first_moments().to_vec(),
                        net: c.nets.net.clone(),
                        values: c.value(&act.phi),
                    });
                }
                Some(st) => {
                    let Some(bf) = before.take() else { return };
                    let m = c.net_adam().first_moments();
                    let grad = |r: &std::ops::Range<usize>| {
                        let span = NET_OFF[r.start]..NET_OFF[r.end];
                        norm(span.map(|i| (m[i] - 0.9 * bf.m[i]) / 0.1))
                    };
                    let step = |i: usize| {
                        norm((NET_OFF[i]..NET_OFF[i + 1]).map(|k| c.nets.net[k] - bf.net[k]))
                    };
                    let g: Vec<String> = LAYERS
                        .iter()
                        .map(|(_, r)| format!("{:.3e}", grad(r)))
                        .collect();
                    let y: Vec<f32> = bf
                        .values
                        .iter()
                        .zip(&st.td_error)
                        .map(|(v, d)| v + d)
                        .collect();
                    let (vm, vlo, vhi) = stats(&bf.values);
                    let (ym, ylo, yhi) = stats(&y);
                    let (rm, _, rhi) = stats(b.r);
                    println!(
                        " | {} | {:.3e},{:.3e} | {vm:+.3},{vlo:+.3},{vhi:+.3} {ym:+.3},{ylo:+.3},{yhi:+.3} {rm:+.3},{rhi:+.3} | {:.4} {:.2}",
                        g.join(","),
                        step(t::EFW),
                        step(t::EFB),
                        st.critic_loss,
                        st.rec_loss
                    );
                    update += 1;
                }
            }
        },
    )
}

/// Steps `tr` until it has made `updates` Eq. 5 updates; returns the last step's live share
/// of its environments (`losses.csv`'s `latent_live`) and the fewest live units on the way.
fn run_until(tr: &mut Trainer, updates: u64) -> Result<(f32, usize)> {
    let mut fewest = LATENT;
    let mut last = 0.0;
    while tr.losses.ae_updates < updates {
        tr.step()?;
        let row = tr.losses_row();
        last = row.means[4].parse::<f32>().unwrap_or(f32::NAN);
        if tr.losses.ae_updates > 0 {
            fewest = fewest.min((last * LATENT as f32).round() as usize);
        }
    }
    Ok((last, fewest))
}

fn seeds(s: &str) -> Result<Vec<u64>> {
    let mut out = Vec::new();
    for part in s.split(',') {
        match part.split_once('-') {
            Some((a, b)) => out.extend(a.parse::<u64>()?..=b.parse::<u64>()?),
            None => out.push(part.parse()?),
        }
    }
    Ok(out)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (Some(mode), Some(dir)) = (args.first(), args.get(1)) else {
        bail!("usage: latent_probe trace|probe RUN_DIR [--updates U] [--seeds A-B] [--set K=V]...");
    };
    let dir = PathBuf::from(dir);
    let (mut updates, mut seed_list, mut sets) = (None, "1-20".to_string(), Vec::new());
    let mut i = 2;
    while i < args.len() {
        let v = args
            .get(i + 1)
            .with_context(|| format!("{} needs a value", args[i]))?;
        match args[i].as_str() {
            "--updates" => updates = Some(v.parse::<u64>().context("--updates")?),
            "--seeds" => seed_list = v.clone(),
            "--set" => sets.push(v.clone()),
            o => bail!("unknown argument {o}"),
        }
        i += 2;
    }
    let cfg = config(&dir, &sets)?;
    let scene = SceneSpec::load(&dir.join("scene.toml"))?;
    let device = ComputeDevice::Cpu;
    match mode.as_str() {
        "trace" => {
            let mut tr = Trainer::new(cfg, &scene, &device)?;
            tr.pixel_observer = Some(tracer());
            run_until(&mut tr, updates.unwrap_or(56))?;
        }
        "probe" => {
            let u = updates.unwrap_or(500);
            println!(
                "seed live_batch(of 16) mask live_envs(of 16) fewest_envs conv_live(1,2,3) varying(of 16) spread env_steps"
            );
            let (mut lows, mut flat) = (Vec::new(), Vec::new());
            for seed in seeds(&seed_list)? {
                let mut tr = Trainer::new(
                    TrainConfig {
                        seed,
                        ..cfg.clone()
                    },
                    &scene,
                    &device,
                )?;
                // The last update's minibatch frames, to measure φ on after the run.
                let last: Arc<Mutex<Vec<u8>>> = Arc::default();
                let keep = last.clone();
                tr.pixel_observer = Some(Box::new(move |_, b, st| {
                    if st.is_some() {
                        if let Ok(mut k) = keep.lock() {
                            *k = b.s.packed().into_owned();
                        }
                    }
                }));
                let (envs, fewest) = run_until(&mut tr, u)?;
                let frames = last.lock().map(|f| f.clone()).unwrap_or_default();
                let Learner::Cpu(c) = &tr.learner else {
                    bail!("the CPU learner only")
                };
                let act = c.encoder_activity(&frames);
                let (n, mask) = live(&act.phi);
                let (var, spread) = varying(&act.phi);
                println!(
                    "{seed:4} {n:2} {mask} {:2} {fewest:2} {:.2},{:.2},{:.2} {var:2} {spread:.3e} {}",
                    (envs * LATENT as f32).round(),
                    act.conv_live[0],
                    act.conv_live[1],
                    act.conv_live[2],
                    tr.env_steps
                );
                lows.push(n);
                flat.push(var);
            }
            let below = lows.iter().filter(|&&n| n < 12).count();
            let min = lows.iter().min().copied().unwrap_or(0);
            let mean = lows.iter().sum::<usize>() as f64 / lows.len().max(1) as f64;
            let var_min = flat.iter().min().copied().unwrap_or(0);
            println!(
                "summary: {} seeds, live units (batch) mean {mean:.1}, min {min}, below 12: {below}; varying units min {var_min}",
                lows.len()
            );
        }
        o => bail!("unknown mode {o}: trace or probe"),
    }
    Ok(())
}
