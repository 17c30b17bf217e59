//! What B_latent holds at a run's checkpoint, real and imagined transitions apart: their rewards,
//! terminal shares, the time entry of φ and φ' (a state run with `state_time`: entry 7 = t / T,
//! where a real episode never passes 1), and the critic's V on both. A critic that bootstraps
//! from imagined states no real transition reaches shows up here as V(φ') far outside the
//! returns' range [−10, 10]. docs/RESULTS.md has the figures. Usage:
//! `cargo run --release --example latent_buffer -- RUN_DIR [K]` (K: print the K transitions
//! of each kind with the largest |V(φ')|).
use std::path::Path;

use anyhow::Context;
use lagrasp::gpu::ComputeDevice;
use lagrasp::scene::SceneSpec;
use lagrasp::train::Trainer;

/// Count, mean, min, 1st/50th/99th percentile and max of `v`.
fn stats(v: &mut [f32]) -> String {
    if v.is_empty() {
        return "n 0".into();
    }
    v.sort_by(f32::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    format!(
        "n {} mean {mean:.3} min {:.3} p1 {:.3} p50 {:.3} p99 {:.3} max {:.3}",
        v.len(),
        v[0],
        q(0.01),
        q(0.5),
        q(0.99),
        v[v.len() - 1]
    )
}

fn main() -> anyhow::Result<()> {
    let dir = std::env::args()
        .nth(1)
        .context("usage: latent_buffer RUN_DIR")?;
    let dir = Path::new(&dir);
    // How many of the transitions with the largest |V(φ')| to print (second argument).
    let worst: usize = match std::env::args().nth(2) {
        Some(k) => k.parse().context("the second argument is a count")?,
        None => 0,
    };
    let scene = SceneSpec::load(&dir.join("scene.toml"))?;
    let t = Trainer::resume(
        &dir.join("checkpoint.bin"),
        &scene,
        &ComputeDevice::Cpu,
        None,
    )?;
    let b = t.b_latent();
    for imagined in [false, true] {
        let ts: Vec<_> = (0..b.len())
            .map(|i| b.get(i))
            .filter(|x| x.imagined == imagined)
            .collect();
        let phi: Vec<_> = ts.iter().map(|x| x.phi).collect();
        let next: Vec<_> = ts.iter().map(|x| x.phi_next).collect();
        let mut v = t.learner.value(&phi)?;
        let v_next = t.learner.value(&next)?;
        let mut r: Vec<f32> = ts.iter().map(|x| x.r).collect();
        let mut time: Vec<f32> = ts.iter().map(|x| x.phi[7]).collect();
        let mut time_next: Vec<f32> = ts.iter().map(|x| x.phi_next[7]).collect();
        // V(φ') where φ' lies past the time limit (t / T > 1) and where it does not.
        let (mut past, mut within): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
        for (x, &vn) in ts.iter().zip(&v_next) {
            if x.phi_next[7] > 1.0 {
                past.push(vn);
            } else {
                within.push(vn);
            }
        }
        let terminal = ts.iter().filter(|x| x.terminal).count();
        println!(
            "{}: {} transitions, {} terminal",
            if imagined { "imagined" } else { "real" },
            ts.len(),
            terminal
        );
        println!("  r          {}", stats(&mut r));
        println!("  t/T of φ   {}", stats(&mut time));
        println!("  t/T of φ'  {}", stats(&mut time_next));
        println!("  V(φ)       {}", stats(&mut v));
        println!("  V(φ')      {}", stats(&mut v_next.clone()));
        println!("  V(φ'), t/T of φ' > 1   {}", stats(&mut past));
        println!("  V(φ'), t/T of φ' <= 1  {}", stats(&mut within));
        // The transitions whose V(φ') lies furthest from the returns' range, first 8 entries
        // of φ and φ' (the state's layout: src/sim/state.rs).
        let mut order: Vec<usize> = (0..ts.len()).collect();
        order.sort_by(|&i, &j| v_next[j].abs().total_cmp(&v_next[i].abs()));
        let row = |x: &[f32]| {
            x[..8]
                .iter()
                .map(|v| format!("{v:5.2}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        for &i in order.iter().take(worst) {
            let x = ts[i];
            println!(
                "  |V(φ')| {:8.2}  r {:6.2} terminal {}  φ [{}]  φ' [{}]",
                v_next[i],
                x.r,
                x.terminal as u8,
                row(&x.phi),
                row(&x.phi_next)
            );
        }
    }
    Ok(())
}
