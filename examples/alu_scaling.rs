//! Does this machine's second core add throughput? A latency-bound chain vs a throughput-bound loop.
use rayon::prelude::*;
use std::time::Instant;
fn latency(seed: u64) -> f64 {
    let mut x = seed as f64 * 1e-9 + 1.0;
    for i in 0..20_000_000u64 {
        x = x * 1.0000001 + (i & 7) as f64 * 1e-12;
    }
    x
}
fn throughput(seed: u64) -> f64 {
    let mut a = [seed as f32 * 1e-9 + 1.0; 64];
    for _ in 0..2_000_000 {
        for v in a.iter_mut() {
            *v = *v * 0.9999999 + 1e-7;
        }
    }
    a.iter().map(|&v| v as f64).sum()
}
fn main() {
    for (name, f) in [
        ("latency-bound", latency as fn(u64) -> f64),
        ("throughput-bound", throughput),
    ] {
        let mut times = Vec::new();
        for t in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap();
            let t0 = Instant::now();
            let s: f64 = pool.install(|| (0..8u64).into_par_iter().map(f).sum());
            times.push(t0.elapsed().as_secs_f64());
            std::hint::black_box(s);
        }
        println!(
            "{name}: 1 thread {:.3} s, 2 threads {:.3} s, speedup {:.2}x",
            times[0],
            times[1],
            times[0] / times[1]
        );
    }
}
