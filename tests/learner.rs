//! The hand-written CPU learner against burn's autodiff on the `flex` backend: the same seed
//! gives the same networks, and the same minibatches give the same TD errors, losses and updated
//! parameters (to float rounding). The GPU learner (burn-wgpu) is compared in `tests/gpu.rs`.

mod common;

use lagrasp::agent::learner::LearnerBackend;

#[test]
fn the_cpu_learner_computes_what_burn_computes() {
    let p = common::learner_parity(LearnerBackend::Burn(burn::tensor::Device::flex()), 12, 3);
    eprintln!("cpu vs burn-flex: {p:?}");
    p.assert_agrees();
}

/// The portable kernels (no FMA, SSE2) compute the same as burn too.
#[test]
fn the_portable_cpu_learner_computes_what_burn_computes() {
    let p = common::learner_parity_at(
        LearnerBackend::Burn(burn::tensor::Device::flex()),
        8,
        2,
        Some(lagrasp::agent::conv::Simd::Portable),
    );
    eprintln!("cpu (portable) vs burn-flex: {p:?}");
    p.assert_agrees();
}

/// Gradient sums run in fixed groups, so the thread count cannot change a bit of the result.
#[test]
fn the_cpu_learner_is_bit_identical_on_1_and_2_threads() {
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut l =
                lagrasp::agent::learner::Learner::new(Default::default(), &LearnerBackend::Cpu, 5)
                    .unwrap();
            let frames = common::frames(20);
            let n = 20;
            let b = lagrasp::agent::cacla::PixelBatch {
                s: (&frames).into(),
                s_next: (&frames).into(),
                a: &vec![[0.2, -0.1]; n],
                r: &(0..n).map(|i| i as f32 - 9.0).collect::<Vec<_>>(),
                terminal: &vec![false; n],
                weight: &vec![1.0; n],
            };
            let st = l.pixel_update(&b).unwrap();
            (st.td_error, l.networks())
        })
    };
    assert!(run(1) == run(2), "1 and 2 threads differ");
}
