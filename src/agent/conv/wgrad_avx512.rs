//! The weight gradient of [`super::weight_grad`] with AVX-512 intrinsics: [`super::wgrad_block`]'s
//! sums in the same order, one 16-lane register per tap and output channel (lane `l` of a tap
//! adds pixel `x0 + l` of every 16-pixel block in (y, x0) order; the 16 lanes are then summed
//! in order), so the same bits as the plain loop and the AVX2 copy (a unit test holds the
//! three together).
//!
//! AVX-512 has 32 registers, so a block of 3 output channels keeps its 27 sums in registers
//! (each row segment loaded once for 3 channels' taps: 12 loads per 27 multiply-adds); the plain
//! loop compiled for AVX-512 ran 2 channels (18 sums) and let LLVM build the shifted row
//! segments from shuffles.

use std::arch::x86_64::{_mm512_fmadd_ps, _mm512_loadu_ps, _mm512_setzero_ps, _mm512_storeu_ps};

use super::{add_tap_sums, at, bias_grad, GW, H, PLANE, PW, W};

/// [`super::weight_grad`]: blocks of 3 output channels, 2 where 4 or 2 are left, then 1.
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn weight_grad(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    c_out: usize,
    dw: &mut [f32],
    db: &mut [f32],
) {
    assert!(inp.len() >= c_in * PLANE && g.len() >= c_out * PLANE);
    assert!(dw.len() >= c_out * c_in * 9);
    let mut co = 0;
    while co < c_out {
        // SAFETY: the asserts; each block's channels end at most at c_out.
        co += unsafe {
            match c_out - co {
                4 | 2 => block::<2>(inp, c_in, g, co, dw),
                1 => block::<1>(inp, c_in, g, co, dw),
                _ => block::<3>(inp, c_in, g, co, dw),
            }
        };
    }
    bias_grad(g, c_out, db);
}

/// Output channels `co0 .. co0 + CO` of [`weight_grad`] (weights only); returns CO.
///
/// # Safety
/// `inp` must hold `c_in` planes, `g` `co0 + CO`, `dw` their weights, and the CPU have AVX-512F.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn block<const CO: usize>(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    co0: usize,
    dw: &mut [f32],
) -> usize {
    let gp = g[co0 * PLANE..].as_ptr();
    for ci in 0..c_in {
        let plane = inp[ci * PLANE..].as_ptr();
        let mut acc = [[_mm512_setzero_ps(); 9]; CO];
        for y in 0..H {
            for x0 in (0..W).step_by(GW) {
                let mut gv = [_mm512_setzero_ps(); CO];
                for (j, v) in gv.iter_mut().enumerate() {
                    // SAFETY: pixels (y, x0 .. x0 + 16) of channel co0 + j < co0 + CO lie in g.
                    *v = unsafe { _mm512_loadu_ps(gp.add(j * PLANE + at(y, x0))) };
                }
                for ky in 0..3 {
                    for kx in 0..3 {
                        // SAFETY: row y + ky <= H + 1, columns x0 + kx .. + 16 <= W + 2 of the
                        // padded plane (H + 2 rows of PW = W + 2).
                        let s = unsafe { _mm512_loadu_ps(plane.add((y + ky) * PW + x0 + kx)) };
                        for (a, &v) in acc.iter_mut().zip(&gv) {
                            a[ky * 3 + kx] = _mm512_fmadd_ps(v, s, a[ky * 3 + kx]);
                        }
                    }
                }
            }
        }
        let mut sums = [[[0.0f32; GW]; 9]; CO];
        for (sj, aj) in sums.iter_mut().zip(&acc) {
            for (st, &a) in sj.iter_mut().zip(aj) {
                // SAFETY: `st` holds GW = 16 floats.
                unsafe { _mm512_storeu_ps(st.as_mut_ptr(), a) };
            }
        }
        add_tap_sums(&sums, c_in, ci, co0, dw);
    }
    CO
}

const _: () = assert!(GW == 16);
