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
//!
//! `-- --copies [SECONDS]` times instead every copy of each kernel that this CPU can run at the
//! AVX-512 level, alternated round by round in this one process (so the host's load hits them
//! alike): the AVX-512 level's route, the AVX2 level's copy, and for the Winograd passes of
//! fewer than 8 input channels (which the route gives to the AVX2 copy) the AVX-512 copy as
//! well. It prints µs per call, the fastest round of each, and marks a route that is more than
//! 3% slower than the fastest copy (`conv.rs`'s "which copy runs where"). Then the dense
//! layers' and the sigmoid's kernels the same way (`cpu_learner::copies`: the route, the AVX2
//! level's copy, and the AVX-512 plain loop where the route takes the AVX2 intrinsics).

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

/// Fig. 1's seven 3x3 convs: (name, c_in, c_out). The encoder's (`e*`) forward passes run twice
/// per sample (the target encoder repeats them on s′); `e1`, on the frame, needs no input
/// gradient.
const LAYERS: [(&str, usize, usize); 7] = [
    ("e1", 3, 16),
    ("e2", 16, 8),
    ("e3", 8, 4),
    ("d1", 4, 4),
    ("d2", 4, 8),
    ("d3", 8, 16),
    ("d4", 16, 3),
];

/// A layer's random operands: input planes, output gradient planes, weights, bias and the
/// flipped, transposed weights of its input gradient.
struct Operands {
    inp: Vec<f32>,
    g_out: Vec<f32>,
    w: Vec<f32>,
    b: Vec<f32>,
    wt: Vec<f32>,
}

fn operands(c_in: usize, c_out: usize, rng: &mut rand_pcg::Pcg64) -> Operands {
    let inp = random_planes(c_in, rng);
    let g_out = random_planes(c_out, rng);
    let w: Vec<f32> = (0..c_out * c_in * 9)
        .map(|_| rng.random_range(-0.3..0.3))
        .collect();
    let wt = conv::flip_transpose(&w, c_in, c_out);
    Operands {
        inp,
        g_out,
        w,
        b: vec![0.1f32; c_out],
        wt,
    }
}

/// µs per call of each of `fs`, the fastest of `rounds` rounds of `seconds` each, the copies
/// alternated within every round.
fn alternated(seconds: f64, rounds: usize, fs: &mut [Box<dyn FnMut() + '_>]) -> Vec<f64> {
    let mut best = vec![f64::INFINITY; fs.len()];
    for _ in 0..rounds {
        for (b, f) in best.iter_mut().zip(fs.iter_mut()) {
            *b = b.min(1e6 / rate(seconds, f));
        }
    }
    best
}

/// The third copy's µs (or a dash), and a mark where the route (`us[0]`) is more than 3% slower
/// than the fastest copy.
fn third_and_mark(us: &[f64]) -> (String, &'static str) {
    let fastest = us.iter().cloned().fold(f64::INFINITY, f64::min);
    let third = us.get(2).map_or("—".to_string(), |u| format!("{u:.1}"));
    let slow = if us[0] > 1.03 * fastest {
        "  <- route slower"
    } else {
        ""
    };
    (third, slow)
}

/// `--copies`: each conv kernel by every copy the AVX-512 level could run (module doc).
fn copies(seconds: f64) {
    if !Simd::Avx512.supported() {
        println!("this CPU has no AVX-512: the AVX-512 level's copies cannot run here");
        return;
    }
    let (wide, narrow) = (Simd::Avx512, Simd::Avx2);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let rounds = 3;
    println!(
        "one thread, {rounds} rounds of {seconds} s per copy, alternated; µs per call (fastest round)"
    );
    println!("layer  kernel       route (avx512 level)   avx2 level   avx512 copy, unrouted");
    for (name, c_in, c_out) in LAYERS {
        let Operands {
            inp,
            g_out,
            w,
            b,
            wt,
        } = operands(c_in, c_out, &mut rng);
        let report = |kernel: &str, us: &[f64]| {
            let (third, slow) = third_and_mark(us);
            println!(
                "{name:<6} {kernel:<12} {:>20.1}   {:>10.1}   {third:>21}{slow}",
                us[0], us[1]
            );
        };
        // The forward pass, by the route `conv::Kernel` takes for this shape.
        let kernel_f = conv::Kernel::new(&w, c_in, c_out);
        let kernel_t = conv::Kernel::new(&wt, c_out, c_in);
        let u = conv::winograd_weights(&w, c_in, c_out);
        let ut = conv::winograd_weights(&wt, c_out, c_in);
        let (mut o1, mut o2, mut o3) = (
            conv::planes(c_out),
            conv::planes(c_out),
            conv::planes(c_out),
        );
        let mut fs: Vec<Box<dyn FnMut()>> = vec![
            Box::new(|| kernel_f.forward(wide, &inp, Some(&b), &mut o1, Store::Relu)),
            Box::new(|| kernel_f.forward(narrow, &inp, Some(&b), &mut o2, Store::Relu)),
        ];
        if conv::winograd_pays(c_in, c_out) && !conv::winograd_avx512_pays(c_in) {
            fs.push(Box::new(|| {
                conv::forward_winograd_avx512_unrouted(
                    &inp,
                    c_in,
                    &u,
                    Some(&b),
                    &mut o3,
                    c_out,
                    Store::Relu,
                )
            }));
        }
        report("forward", &alternated(seconds, rounds, &mut fs));
        drop(fs);
        if name != "e1" {
            let (mut g1, mut g2, mut g3) =
                (conv::planes(c_in), conv::planes(c_in), conv::planes(c_in));
            let mut fs: Vec<Box<dyn FnMut()>> = vec![
                Box::new(|| kernel_t.forward(wide, &g_out, None, &mut g1, Store::Mask(&inp))),
                Box::new(|| kernel_t.forward(narrow, &g_out, None, &mut g2, Store::Mask(&inp))),
            ];
            if conv::winograd_pays(c_out, c_in) && !conv::winograd_avx512_pays(c_out) {
                fs.push(Box::new(|| {
                    conv::forward_winograd_avx512_unrouted(
                        &g_out,
                        c_out,
                        &ut,
                        None,
                        &mut g3,
                        c_in,
                        Store::Mask(&inp),
                    )
                }));
            }
            report("input-grad", &alternated(seconds, rounds, &mut fs));
        }
        let (mut dw1, mut db1) = (vec![0.0f32; w.len()], vec![0.0f32; c_out]);
        let (mut dw2, mut db2) = (vec![0.0f32; w.len()], vec![0.0f32; c_out]);
        let mut fs: Vec<Box<dyn FnMut()>> = vec![
            Box::new(|| conv::weight_grad(wide, &inp, c_in, &g_out, c_out, &mut dw1, &mut db1)),
            Box::new(|| conv::weight_grad(narrow, &inp, c_in, &g_out, c_out, &mut dw2, &mut db2)),
        ];
        report("weight-grad", &alternated(seconds, rounds, &mut fs));
    }
    // The dense layers and the sigmoid (`cpu_learner::copies`), the same way.
    println!();
    println!(
        "kernel             route (avx512 level)   avx2 level   avx512 plain, unrouted   one call"
    );
    let kernels = lagrasp::agent::cpu_learner::copies::dense_copies(1).unwrap_or_default();
    for mut k in kernels {
        let mut fs: Vec<Box<dyn FnMut()>> = k.copies.drain(..).map(|(_, f)| f).collect();
        let us = alternated(seconds, rounds, &mut fs);
        let (third, slow) = third_and_mark(&us);
        println!(
            "{:<18} {:>20.1}   {:>10.1}   {third:>22}   {}{slow}",
            k.kernel, us[0], us[1], k.call
        );
    }
}

fn main() {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let copies_mode = args.first().is_some_and(|a| a == "--copies");
    if copies_mode {
        args.remove(0);
    }
    let seconds: f64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(1.0);
    if copies_mode {
        return copies(seconds);
    }
    let simd = Simd::detect();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    println!("simd {}, one thread, {seconds} s per kernel", simd.name());
    println!("layer  kernel       GFLOP/s  ms/update (batch 64)");
    let mut total_ms = 0.0;
    for (name, c_in, c_out) in LAYERS {
        let (fwd_per_sample, igrad) = (if name.starts_with('e') { 2 } else { 1 }, name != "e1");
        let Operands {
            inp,
            g_out,
            w,
            b,
            wt,
        } = operands(c_in, c_out, &mut rng);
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
