//! AVX2 copies of the CPU learner's dense layers for a gradient group (issue 22).
//!
//! Each computes what its portable twin in [`super`] computes, bit for bit: every output sums the
//! same products in the same order (a fused multiply-add per term), only more sums run side by
//! side. The twins' loops keep one chain of 8192 dependent multiply-adds per φ register (the
//! encoder's dense layer) or leave their sums in memory; here several samples' chains share
//! each weight load in registers. `super::tests` holds each to its twin's bits.
//!
//! The AVX-512 level runs these copies too for `enc_dense_many` and both backward passes (its
//! own plain loops took 1.5-4x as long on a Zen 4, 2026-12-21), but its plain loop for
//! `dec_dense_many` (25 µs for 4 samples against 38 here).
#![allow(clippy::needless_range_loop)] // s, k, v and h name samples, rows, registers and halves

use std::arch::x86_64::{
    __m256, _mm256_and_ps, _mm256_broadcast_ss, _mm256_cmp_ps, _mm256_fmadd_ps, _mm256_loadu_ps,
    _mm256_setzero_ps, _mm256_storeu_ps, _CMP_GT_OQ,
};

use super::{blocked, EncWork, BOT, DEC_JB, HW, LATENT};
use crate::agent::conv::{at, H, PLANE, W};

/// [`super::enc_dense_many`]: φ_s = relu(b + Σ_i h3_s[i]·W[i, :]), i in order, for every
/// `s < phi.len()`; 4 samples' 16 sums (8 registers) per pass over W.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn enc_dense_many(
    h3s: &[f32],
    fw: &[f32],
    fb: &[f32],
    phi: &mut [[f32; LATENT]],
) {
    assert!(
        h3s.len() >= phi.len() * BOT * HW && fw.len() >= BOT * HW * LATENT && fb.len() >= LATENT
    );
    // Blocks of 4 samples, then 2, then 1.
    let mut s0 = 0;
    while s0 < phi.len() {
        let left = phi.len() - s0;
        // SAFETY: the assert; each block's samples end at most at phi.len().
        s0 += unsafe {
            if left >= 4 {
                enc_block::<4>(h3s, fw, fb, &mut phi[s0..s0 + 4], s0)
            } else if left >= 2 {
                enc_block::<2>(h3s, fw, fb, &mut phi[s0..s0 + 2], s0)
            } else {
                enc_block::<1>(h3s, fw, fb, &mut phi[s0..s0 + 1], s0)
            }
        };
    }
}

/// Samples `s0 .. s0 + NS` of [`enc_dense_many`] (`phi` holds their rows); returns NS.
///
/// # Safety
/// `h3s` must hold the samples, `fw` and `fb` the layer, and the CPU have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
unsafe fn enc_block<const NS: usize>(
    h3s: &[f32],
    fw: &[f32],
    fb: &[f32],
    phi: &mut [[f32; LATENT]],
    s0: usize,
) -> usize {
    // SAFETY (every load below): i < BOT·HW, so W's row i (16 floats) lies in `fw` and element i
    // of sample s0 + s < its length in `h3s` (the caller's contract); fb has 16 floats.
    unsafe {
        let b = [
            _mm256_loadu_ps(fb.as_ptr()),
            _mm256_loadu_ps(fb.as_ptr().add(8)),
        ];
        let mut acc = [b; NS];
        let hp: [*const f32; NS] = std::array::from_fn(|s| h3s.as_ptr().add((s0 + s) * BOT * HW));
        let wp = fw.as_ptr();
        for i in 0..BOT * HW {
            let w0 = _mm256_loadu_ps(wp.add(i * LATENT));
            let w1 = _mm256_loadu_ps(wp.add(i * LATENT + 8));
            for s in 0..NS {
                let h = _mm256_broadcast_ss(&*hp[s].add(i));
                acc[s][0] = _mm256_fmadd_ps(h, w0, acc[s][0]);
                acc[s][1] = _mm256_fmadd_ps(h, w1, acc[s][1]);
            }
        }
        for (p, a) in phi.iter_mut().zip(acc) {
            let mut sums = [0.0f32; LATENT];
            _mm256_storeu_ps(sums.as_mut_ptr(), a[0]);
            _mm256_storeu_ps(sums.as_mut_ptr().add(8), a[1]);
            for k in 0..LATENT {
                p[k] = sums[k].max(0.0);
            }
        }
    }
    NS
}

/// [`super::dec_dense_many`]: d0_s = relu(b + Σ_k φ_s[k]·W[k, :]), k in order, into 4 padded
/// planes per sample; half a row of 2 samples (8 registers) per pass over 16 rows of W.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dec_dense_many(
    phi: &[[f32; LATENT]],
    dfw: &[f32],
    dfb: &[f32],
    d0: &mut [Vec<f32>],
) {
    assert!(dfw.len() >= LATENT * BOT * HW && dfb.len() >= BOT * HW);
    assert!(d0.len() >= phi.len() && d0.iter().all(|d| d.len() >= BOT * PLANE));
    for j0 in (0..BOT * HW).step_by(32) {
        pairs(phi.len(), |s0, two| {
            let mut out = [[0.0f32; 32]; 2];
            // SAFETY: j0 + 32 <= BOT·HW, the asserts.
            unsafe {
                let coef = |s: usize, k: usize| phi[s0 + s.min(two as usize)][k];
                let bias = load4(dfb.as_ptr().add(j0));
                let sums = rows_times(dfw, j0, bias, coef);
                store4(&mut out, sums, two);
            }
            for (s, o) in out.iter().enumerate().take(1 + two as usize) {
                let (c, y, x0) = (j0 / HW, (j0 % HW) / W, j0 % W);
                let dst = &mut d0[s0 + s][c * PLANE + at(y, x0)..][..32];
                for x in 0..32 {
                    dst[x] = o[x].max(0.0);
                }
            }
        });
    }
}

/// [`super::enc_dense_back_many`]'s ∂h3: ∂h3_s = (Wᵀ∂φ_s), k in order from 0, masked by
/// h3_s > 0, into `gh3[s]` (4 padded planes); as [`dec_dense_many`], with `eft` (W transposed).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn enc_dense_back_many(
    enc: &[EncWork],
    eft: &[f32],
    gphi: &[[f32; LATENT]],
    gh3: &mut [Vec<f32>],
) {
    assert!(eft.len() >= LATENT * BOT * HW);
    assert!(enc.len() >= gphi.len() && gh3.len() >= gphi.len());
    assert!(gh3
        .iter()
        .chain(enc.iter().map(|e| &e.h3))
        .all(|p| p.len() >= BOT * PLANE));
    for i0 in (0..BOT * HW).step_by(32) {
        let (c, y, x0) = (i0 / HW, (i0 % HW) / W, i0 % W);
        let at0 = c * PLANE + at(y, x0);
        pairs(gphi.len(), |s0, two| {
            // SAFETY: i0 + 32 <= BOT·HW; the planes hold at0 + 32 (the asserts).
            unsafe {
                let coef = |s: usize, k: usize| gphi[s0 + s.min(two as usize)][k];
                let zero = [_mm256_setzero_ps(); 4];
                let sums = rows_times(eft, i0, zero, coef);
                for s in 0..1 + two as usize {
                    let h = enc[s0 + s].h3.as_ptr().add(at0);
                    let dst = gh3[s0 + s].as_mut_ptr().add(at0);
                    for v in 0..4 {
                        // ∂h3 where h3 > 0, else +0.0: the twin's compare and AND.
                        let keep = _mm256_cmp_ps::<_CMP_GT_OQ>(
                            _mm256_loadu_ps(h.add(8 * v)),
                            _mm256_setzero_ps(),
                        );
                        _mm256_storeu_ps(dst.add(8 * v), _mm256_and_ps(sums[s][v], keep));
                    }
                }
            }
        });
    }
}

/// Calls `f(s0, two)` for samples `0..m` in pairs (`two`), the last one alone if m is odd.
#[inline(always)]
fn pairs(m: usize, mut f: impl FnMut(usize, bool)) {
    let mut s0 = 0;
    while s0 < m {
        let two = m - s0 >= 2;
        f(s0, two);
        s0 += 1 + two as usize;
    }
}

/// For 2 samples, columns `j0 .. j0 + 32` of `init + Σ_k coef(s, k)·w[k, :]` (w `[16, 8192]`),
/// k in order, one multiply-add per term (`init` the bias or zero).
///
/// # Safety
/// `w` must hold 16 rows of BOT·HW with j0 + 32 <= BOT·HW, and the CPU have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn rows_times(
    w: &[f32],
    j0: usize,
    init: [__m256; 4],
    coef: impl Fn(usize, usize) -> f32,
) -> [[__m256; 4]; 2] {
    let mut acc = [init; 2];
    // SAFETY: the contract.
    unsafe {
        for k in 0..LATENT {
            let row = w.as_ptr().add(k * BOT * HW + j0);
            let wv = load4(row);
            for (s, a) in acc.iter_mut().enumerate() {
                let p = _mm256_broadcast_ss(&coef(s, k));
                for v in 0..4 {
                    a[v] = _mm256_fmadd_ps(p, wv[v], a[v]);
                }
            }
        }
    }
    acc
}

/// Four registers from `p .. p + 32`.
///
/// # Safety
/// `p .. p + 32` must be readable, and the CPU have AVX2.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn load4(p: *const f32) -> [__m256; 4] {
    // SAFETY: the contract.
    unsafe { std::array::from_fn(|v| _mm256_loadu_ps(p.add(8 * v))) }
}

/// The first (and with `two` the second) sample's sums into `out`.
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn store4(out: &mut [[f32; 32]; 2], sums: [[__m256; 4]; 2], two: bool) {
    for (o, s) in out.iter_mut().zip(sums).take(1 + two as usize) {
        for (v, r) in s.into_iter().enumerate() {
            // SAFETY: 8·v + 8 <= 32.
            unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(8 * v), r) };
        }
    }
}

/// [`super::dec_dense_back_many`]'s lane sums:
/// `lanes[s][k][x] = Σ_rows W[k, row·W + x]·g_{first+s}[row·W + x]`, rows in order from 0 (g
/// [`blocked`] by [`DEC_JB`]); 2 rows of W × 2 samples × 16
/// lanes (8 registers) per pass over the rows.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dec_dense_back_lanes(
    dfw: &[f32],
    g_dec: &[f32],
    first: usize,
    m: usize,
    lanes: &mut [[[f32; W]; LATENT]],
) {
    assert!(dfw.len() >= LATENT * BOT * HW && lanes.len() >= m);
    assert!(g_dec.len() >= blocked::<DEC_JB>(BOT * HW - DEC_JB, (first + m).max(1) - 1) + DEC_JB);
    const { assert!(DEC_JB == 16 && W.is_multiple_of(DEC_JB)) };
    for k0 in (0..LATENT).step_by(2) {
        pairs(m, |s0, two| {
            let ns = 1 + two as usize;
            for xb in (0..W).step_by(DEC_JB) {
                let mut acc = [[[_mm256_setzero_ps(); 2]; 2]; 2];
                // SAFETY: j + 16 <= BOT·HW for every row, rows k0, k0 + 1 < 16 of W, and
                // samples s0 + s < m of the blocked g (the asserts).
                unsafe {
                    for row in 0..BOT * H {
                        let j = row * W + xb;
                        let wr: [[__m256; 2]; 2] = std::array::from_fn(|kk| {
                            let p = dfw.as_ptr().add((k0 + kk) * BOT * HW + j);
                            [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))]
                        });
                        for s in 0..2 {
                            let p = g_dec
                                .as_ptr()
                                .add(blocked::<DEC_JB>(j, first + s0 + s.min(ns - 1)));
                            let g = [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))];
                            for kk in 0..2 {
                                for h in 0..2 {
                                    acc[kk][s][h] = _mm256_fmadd_ps(wr[kk][h], g[h], acc[kk][s][h]);
                                }
                            }
                        }
                    }
                    for kk in 0..2 {
                        for s in 0..ns {
                            let dst = lanes[s0 + s][k0 + kk][xb..].as_mut_ptr();
                            _mm256_storeu_ps(dst, acc[kk][s][0]);
                            _mm256_storeu_ps(dst.add(8), acc[kk][s][1]);
                        }
                    }
                }
            }
        });
    }
}
