//! Where the Eq. 5 update's conv time goes, layer by layer (issue 22): each of Fig. 1's seven
//! 3x3 convs timed alone, hot in cache, as the CPU learner calls it per sample: the forward
//! pass and the input gradient (a forward pass with the flipped, transposed kernel and the ReLU
//! mask), each by the direct row kernel and by Winograd's F(2x2, 3x3) (`-wino`), and the weight
//! gradient. Prints ms per update (× 64 samples, × 2 for the encoder's forward, which the target
//! encoder repeats on s′) and GFLOP/s per kernel counted as direct sums (for `-wino`, an
//! effective rate), on one thread at the learner's SIMD level; the total adds the route
//! `conv::Kernel` takes for each shape.
//!
//!     cargo run --release --example conv_layers [-- SECONDS_PER_KERNEL]
//!
//! Compare its GFLOP/s with `lagrasp bench fma-peak --threads 1`. Not a test; run it on a quiet
//! machine.

use std::time::Instant;

use lagrasp::agent::conv::{self, Simd, Store, H, PLANE, W};
use rand::{Rng, SeedableRng};

fn random_planes(c: usize, rng: &mut rand_pcg::Pcg64) -> Vec<f32> {
    let mut p = conv::planes(c);
    for ch in 0..c {
        for y in 0..H {
            for x in 0..W {
                p[ch * PLANE + conv::at(y, x)] = rng.random_range(-1.0..1.0);
            }
        }
    }
    p
}

/// Calls of `f` per second over `seconds`.
fn rate(seconds: f64, mut f: impl FnMut()) -> f64 {
    f();
    let (mut n, t0) = (0u64, Instant::now());
    while t0.elapsed().as_secs_f64() < seconds || n == 0 {
        f();
        n += 1;
    }
    n as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(1.0);
    let simd = Simd::detect();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    // (name, c_in, c_out, forward passes per sample, input gradient needed)
    let layers = [
        ("e1", 3, 16, 2, false),
        ("e2", 16, 8, 2, true),
        ("e3", 8, 4, 2, true),
        ("d1", 4, 4, 1, true),
        ("d2", 4, 8, 1, true),
        ("d3", 8, 16, 1, true),
        ("d4", 16, 3, 1, true),
    ];
    println!("simd {}, one thread, {seconds} s per kernel", simd.name());
    println!("layer  kernel       GFLOP/s  ms/update (batch 64)");
    let mut total_ms = 0.0;
    for (name, c_in, c_out, fwd_per_sample, igrad) in layers {
        let inp = random_planes(c_in, &mut rng);
        let g_out = random_planes(c_out, &mut rng);
        let w: Vec<f32> = (0..c_out * c_in * 9)
            .map(|_| rng.random_range(-0.3..0.3))
            .collect();
        let b = vec![0.1f32; c_out];
        let wt = conv::flip_transpose(&w, c_in, c_out);
        let mut out = conv::planes(c_out);
        let mut g_in = conv::planes(c_in);
        let (mut dw, mut db) = (vec![0.0f32; w.len()], vec![0.0f32; c_out]);
        let flop = (2 * H * W * 9 * c_in * c_out) as f64;
        // (kernel, calls per second, calls per sample, counted in the total: the route
        // `conv::Kernel` takes for this shape)
        let wino = conv::winograd_pays(c_in, c_out);
        let wino_t = conv::winograd_pays(c_out, c_in);
        let mut kernels: Vec<(&str, f64, usize, bool)> = Vec::new();
        kernels.push((
            "forward",
            rate(seconds, || {
                conv::forward(simd, &inp, c_in, &w, Some(&b), &mut out, c_out, Store::Relu)
            }),
            fwd_per_sample,
            !wino,
        ));
        let u = conv::winograd_weights(&w, c_in, c_out);
        kernels.push((
            "fwd-wino",
            rate(seconds, || {
                conv::forward_winograd(simd, &inp, c_in, &u, Some(&b), &mut out, c_out, Store::Relu)
            }),
            fwd_per_sample,
            wino,
        ));
        if igrad {
            kernels.push((
                "input-grad",
                rate(seconds, || {
                    conv::forward(
                        simd,
                        &g_out,
                        c_out,
                        &wt,
                        None,
                        &mut g_in,
                        c_in,
                        Store::Mask(&inp),
                    )
                }),
                1,
                !wino_t,
            ));
            let ut = conv::winograd_weights(&wt, c_out, c_in);
            kernels.push((
                "igrad-wino",
                rate(seconds, || {
                    conv::forward_winograd(
                        simd,
                        &g_out,
                        c_out,
                        &ut,
                        None,
                        &mut g_in,
                        c_in,
                        Store::Mask(&inp),
                    )
                }),
                1,
                wino_t,
            ));
        }
        kernels.push((
            "weight-grad",
            rate(seconds, || {
                conv::weight_grad(simd, &inp, c_in, &g_out, c_out, &mut dw, &mut db)
            }),
            1,
            true,
        ));
        for (k, per_s, calls, counted) in kernels {
            let ms = 64.0 * calls as f64 / per_s * 1e3;
            if counted {
                total_ms += ms;
            }
            println!("{name:<6} {k:<12} {:>7.1}  {ms:>6.2}", flop * per_s * 1e-9);
        }
        std::hint::black_box((&out, &g_in, &dw));
    }
    println!(
        "all convs, by the routes the learner takes: {total_ms:.1} ms per update on one thread"
    );
}
