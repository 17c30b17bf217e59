//! Every copy of the dense layers' and the sigmoid's kernels that this CPU runs at the AVX-512
//! level, as calls on random operands of the Eq. 5 update's shapes, for
//! `examples/conv_layers -- --copies` to time side by side (issue 36: no kernel may run slower
//! than another copy this CPU could run; `conv::per_level` says how a copy is compiled).
//!
//! Per kernel, in this order: the AVX-512 level's route (what `Simd::Avx512` runs), the AVX2
//! level's copy, and, where the route sends the AVX-512 level to the AVX2 intrinsics, the plain
//! loop compiled for AVX-512 (the body it does not take). Not part of the learner: nothing here
//! runs in training.

use rand::{Rng, SeedableRng};

use super::{
    dec_dense_back_many, dec_dense_back_many_body, dec_dense_many, dec_dense_weight_tile,
    enc_dense, enc_dense_back_many, enc_dense_back_many_body, enc_dense_many, enc_dense_many_body,
    enc_dense_weight_tile, sigmoid_loss, DenseKept, EncWork, BOT, DEC_TILE, ENC_TILE, GROUP, HW,
    LATENT, SUB,
};
use crate::agent::conv::{self, Simd, W};

/// One call of one copy of a kernel, on operands of its own.
pub type Call = Box<dyn FnMut()>;

/// One kernel's copies: `(name, call)`, the route first (module doc).
pub struct KernelCopies {
    pub kernel: &'static str,
    /// What one call computes, in words.
    pub call: &'static str,
    pub copies: Vec<(&'static str, Call)>,
}

fn random(n: usize, rng: &mut rand_pcg::Pcg64) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// Random padded planes (zero borders, as the learner's).
fn planes(c: usize, rng: &mut rand_pcg::Pcg64) -> Vec<f32> {
    let mut p = conv::planes(c);
    for ch in 0..c {
        for y in 0..conv::H {
            for x in 0..W {
                p[ch * conv::PLANE + conv::at(y, x)] = rng.random_range(-1.0..1.0);
            }
        }
    }
    p
}

fn latents(n: usize, rng: &mut rand_pcg::Pcg64) -> Vec<[f32; LATENT]> {
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0)))
        .collect()
}

/// A minibatch of 64 samples' kept factors (8 groups of 8), for the dense ∂W tiles.
fn kept(rng: &mut rand_pcg::Pcg64) -> Vec<DenseKept> {
    (0..64 / GROUP)
        .map(|_| {
            let mut k = DenseKept::new();
            k.phi = std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0)));
            k.gphi = std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
            k.g_dec = random(k.g_dec.len(), rng);
            k.h3 = random(k.h3.len(), rng);
            k
        })
        .collect()
}

/// The AVX-512 level's plain loops that its route does not take (module doc).
#[cfg(target_arch = "x86_64")]
mod unrouted {
    use super::*;

    #[target_feature(enable = "avx512f,avx512vl,fma")]
    pub fn enc_dense_many(h3s: &[f32], fw: &[f32], fb: &[f32], phi: &mut [[f32; LATENT]]) {
        // SAFETY: `avx2` is false: the plain loop, which needs no feature.
        unsafe { enc_dense_many_body::<true>(false, h3s, fw, fb, phi) }
    }

    #[target_feature(enable = "avx512f,avx512vl,fma")]
    pub fn dec_dense_back_many(
        dfw: &[f32],
        g_dec: &[f32],
        db: &mut [f32],
        gphi: &mut [[f32; LATENT]],
        lanes: &mut [[[f32; W]; LATENT]],
    ) {
        // SAFETY: as above.
        unsafe { dec_dense_back_many_body::<true>(false, dfw, g_dec, 0, db, gphi, lanes) }
    }

    #[target_feature(enable = "avx512f,avx512vl,fma")]
    pub fn enc_dense_back_many(
        enc: &[EncWork],
        eft: &[f32],
        gphi: &[[f32; LATENT]],
        db: &mut [f32],
        gh3: &mut [Vec<f32>],
    ) {
        // SAFETY: as above.
        unsafe { enc_dense_back_many_body::<true>(false, enc, eft, gphi, db, gh3) }
    }
}

/// The dense and sigmoid kernels' copies (module doc); `None` where this CPU has no AVX-512.
pub fn dense_copies(seed: u64) -> Option<Vec<KernelCopies>> {
    if !Simd::Avx512.supported() {
        return None;
    }
    let (wide, narrow) = (Simd::Avx512, Simd::Avx2);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let n = BOT * HW;
    let mut out = Vec::new();

    // Both copies of a kernel get operands of their own, equal, so neither reads the other's
    // output.
    let (fw, fb) = (random(n * LATENT, &mut rng), random(LATENT, &mut rng));
    let h3 = planes(BOT, &mut rng);
    let copy = |simd: Simd| -> Call {
        let (h3, fw, fb) = (h3.clone(), fw.clone(), fb.clone());
        let mut phi = [0.0f32; LATENT];
        Box::new(move || enc_dense(simd, &h3, &fw, &fb, &mut phi))
    };
    out.push(KernelCopies {
        kernel: "enc-dense",
        call: "φ of 1 sample (greedy and forward-only encoding)",
        copies: vec![("route", copy(wide)), ("avx2", copy(narrow))],
    });

    let h3s = random(SUB * n, &mut rng);
    let many = |simd: Option<Simd>| -> Call {
        let (h3s, fw, fb) = (h3s.clone(), fw.clone(), fb.clone());
        let mut phi = [[0.0f32; LATENT]; SUB];
        Box::new(move || match simd {
            Some(s) => enc_dense_many(s, &h3s, &fw, &fb, &mut phi),
            // SAFETY: `dense_copies` returned early where the CPU has no AVX-512.
            #[cfg(target_arch = "x86_64")]
            None => unsafe { unrouted::enc_dense_many(&h3s, &fw, &fb, &mut phi) },
            #[cfg(not(target_arch = "x86_64"))]
            None => unreachable!(),
        })
    };
    out.push(KernelCopies {
        kernel: "enc-dense-4",
        call: "φ of 4 samples (the update's s)",
        copies: vec![
            ("route", many(Some(wide))),
            ("avx2", many(Some(narrow))),
            ("avx512 plain", many(None)),
        ],
    });

    let (dfw, dfb) = (random(LATENT * n, &mut rng), random(n, &mut rng));
    let phi4 = latents(SUB, &mut rng);
    let dec = |simd: Simd| -> Call {
        let (phi, dfw, dfb) = (phi4.clone(), dfw.clone(), dfb.clone());
        let mut d0 = vec![conv::planes(BOT); SUB];
        Box::new(move || dec_dense_many(simd, &phi, &dfw, &dfb, &mut d0))
    };
    out.push(KernelCopies {
        kernel: "dec-dense-4",
        call: "g's dense layer for 4 samples",
        copies: vec![("route", dec(wide)), ("avx2", dec(narrow))],
    });

    let g_dec = random(GROUP * n, &mut rng);
    let dec_back = |simd: Option<Simd>| -> Call {
        let (dfw, g_dec) = (dfw.clone(), g_dec.clone());
        let mut db = vec![0.0f32; n];
        let mut gphi = [[0.0f32; LATENT]; SUB];
        let mut lanes = vec![[[0.0f32; W]; LATENT]; SUB];
        Box::new(move || match simd {
            Some(s) => dec_dense_back_many(s, &dfw, &g_dec, 0, &mut db, &mut gphi, &mut lanes),
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            None => unsafe {
                unrouted::dec_dense_back_many(&dfw, &g_dec, &mut db, &mut gphi, &mut lanes)
            },
            #[cfg(not(target_arch = "x86_64"))]
            None => unreachable!(),
        })
    };
    out.push(KernelCopies {
        kernel: "dec-dense-back-4",
        call: "∂b and ∂φ through g's dense layer, 4 samples",
        copies: vec![
            ("route", dec_back(Some(wide))),
            ("avx2", dec_back(Some(narrow))),
            ("avx512 plain", dec_back(None)),
        ],
    });

    let enc: Vec<EncWork> = (0..SUB)
        .map(|_| {
            let mut e = EncWork::new();
            e.h3 = planes(BOT, &mut rng);
            e
        })
        .collect();
    let eft = random(LATENT * n, &mut rng);
    let gphi4 = latents(SUB, &mut rng);
    let enc_back = |simd: Option<Simd>| -> Call {
        let eft = eft.clone();
        let gphi = gphi4.clone();
        let enc = enc.clone();
        let mut db = vec![0.0f32; LATENT];
        let mut gh3 = vec![conv::planes(BOT); SUB];
        Box::new(move || match simd {
            Some(s) => enc_dense_back_many(s, &enc, &eft, &gphi, &mut db, &mut gh3),
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            None => unsafe { unrouted::enc_dense_back_many(&enc, &eft, &gphi, &mut db, &mut gh3) },
            #[cfg(not(target_arch = "x86_64"))]
            None => unreachable!(),
        })
    };
    out.push(KernelCopies {
        kernel: "enc-dense-back-4",
        call: "∂b and ∂h3 through f's dense layer, 4 samples",
        copies: vec![
            ("route", enc_back(Some(wide))),
            ("avx2", enc_back(Some(narrow))),
            ("avx512 plain", enc_back(None)),
        ],
    });

    let kept64 = kept(&mut rng);
    let counts = [GROUP; 64 / GROUP];
    let dec_tile = |simd: Simd| -> Call {
        let kept: Vec<DenseKept> = kept64.clone();
        let mut segs = vec![vec![0.0f32; DEC_TILE]; LATENT];
        Box::new(move || {
            let refs: Vec<&DenseKept> = kept.iter().collect();
            let mut s: Vec<&mut [f32]> = segs.iter_mut().map(|v| v.as_mut_slice()).collect();
            dec_dense_weight_tile(simd, &refs, &counts, 0, &mut s);
        })
    };
    out.push(KernelCopies {
        kernel: "dec-dense-dw-tile",
        call: "256 columns of g's dense ∂W over 64 samples (32 tiles per update)",
        copies: vec![("route", dec_tile(wide)), ("avx2", dec_tile(narrow))],
    });
    let enc_tile = |simd: Simd| -> Call {
        let kept: Vec<DenseKept> = kept64.clone();
        let mut o = vec![0.0f32; ENC_TILE * LATENT];
        Box::new(move || {
            let refs: Vec<&DenseKept> = kept.iter().collect();
            enc_dense_weight_tile(simd, &refs, &counts, 0, &mut o);
        })
    };
    out.push(KernelCopies {
        kernel: "enc-dense-dw-tile",
        call: "512 rows of f's dense ∂W over 64 samples (16 tiles per update)",
        copies: vec![("route", enc_tile(wide)), ("avx2", enc_tile(narrow))],
    });

    let (rec, x) = (planes(3, &mut rng), planes(3, &mut rng));
    let sig = |simd: Simd| -> Call {
        let x = x.clone();
        let rec0 = rec.clone();
        let mut rec = rec.clone();
        let mut ga = conv::planes(3);
        let mut sq = 0.0f32;
        Box::new(move || {
            // σ is applied in place: start each call from the same logits.
            rec.copy_from_slice(&rec0);
            sigmoid_loss(simd, &mut rec, &x, &mut ga, 0.5, &mut sq);
        })
    };
    out.push(KernelCopies {
        kernel: "sigmoid-loss",
        call: "σ and the reconstruction loss's gradient over 1 frame (with a 24 KiB copy)",
        copies: vec![("route", sig(wide)), ("avx2", sig(narrow))],
    });
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_copy_runs_on_the_update_s_shapes() {
        let Some(kernels) = dense_copies(1) else {
            eprintln!("skipped: this CPU has no AVX-512");
            return;
        };
        assert_eq!(kernels.len(), 8);
        for k in kernels {
            assert!(k.copies.len() >= 2, "{}", k.kernel);
            for (_, mut call) in k.copies {
                call();
            }
        }
    }
}
