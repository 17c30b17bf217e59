//! The forward pass of [`super::forward`] by Winograd's minimal filtering F(2x2, 3x3) (Lavin &
//! Gray 2016, "Fast Algorithms for Convolutional Neural Networks"): each 2x2 block of output
//! pixels (a *tile*) comes from the 4x4 input patch under it as
//!
//!   Y = Aᵀ [ Σ_ci (G w[co, ci] Gᵀ) ⊙ (Bᵀ d[ci] B) ] A,
//!
//! 16 multiply-adds per tile, input and output channel, where the direct sum takes 36: 2.25x
//! fewer, for the cost of the input transform (Bᵀ d B, once per tile and input channel) and
//! the output transform (Aᵀ M A, once per tile and output channel). The matrices:
//!
//!   Bᵀ = [1 0 −1 0; 0 1 1 0; 0 −1 1 0; 0 1 0 −1],  G = [1 0 0; ½ ½ ½; ½ −½ ½; 0 0 1],
//!   Aᵀ = [1 1 1 0; 0 1 −1 −1].
//!
//! It is the same sum as the direct one, but rounded differently: the transforms add and
//! subtract inputs before the multiplies. Every operation runs in a fixed order per tile, so
//! results are bit-identical for any thread count, and for both levels that fuse: three copies
//! give the same bits, the plain loop ([`forward_impl`]), the AVX2 intrinsics
//! ([`forward_avx2`]) and the AVX-512 intrinsics ([`forward_avx512`]), held together by unit
//! tests. The AVX2 level runs `forward_avx2`; the AVX-512 level runs `forward_avx512`, except
//! for layers of fewer than 8 input channels on a CPU that splits 512-bit instructions in two
//! (Zen 4), which run `forward_avx2` ([`super::winograd_avx512_pays`]: measured, the wide copy's
//! permutes cost more than its products save there; on a Zen 5 it is 1.4x faster on those
//! layers too); the plain loop runs only at the portable level (until 2026-12-21 it
//! was the AVX-512 level's copy, one reason why that level's update took 2.3x as long as the
//! AVX2 level's on a Zen 4, issue 36). They differ from the direct sum (and the portable
//! level, which rounds twice, from both) by float rounding, which the tests bound against an
//! f64 reference. Used where [`super::winograd_pays`] says so.
//!
//! The planes are walked in *chunks* of [`T`] tiles along a tile row (2 output rows, 32 output
//! pixels), so a chunk's transformed inputs (`v`, 16 · c_in · T floats) and products (`m`)
//! stay in L1; the T tiles of a chunk are a vector's lanes in every loop.

use super::{madd, Store, H, MAX_C, PLANE, PW, W};

/// Tiles per chunk: 2 AVX2 registers, one AVX-512 register.
pub const T: usize = 16;
/// Output channels per block of the products: 4 channels × 2 AVX2 registers = 8 sums in flight.
const CB: usize = 4;
const _: () = assert!(W.is_multiple_of(2 * T) && H.is_multiple_of(2));

/// The transformed weights, `u[(p · c_in + ci) · co_pad + co] = (G w[co, ci] Gᵀ)[p]` for the 16
/// positions p of a 4x4 tile, with `co_pad` = c_out rounded up to [`CB`] (padding channels zero).
pub fn transform_weights(w: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    let co_pad = c_out.next_multiple_of(CB);
    let mut u = vec![0.0; 16 * c_in * co_pad];
    for co in 0..c_out {
        for ci in 0..c_in {
            let g: &[f32] = &w[(co * c_in + ci) * 9..][..9];
            // G g: 4 rows of 3.
            let mut gg = [[0.0f32; 3]; 4];
            for c in 0..3 {
                let (g0, g1, g2) = (g[c], g[3 + c], g[6 + c]);
                gg[0][c] = g0;
                gg[1][c] = 0.5 * (g0 + g1 + g2);
                gg[2][c] = 0.5 * (g0 - g1 + g2);
                gg[3][c] = g2;
            }
            // (G g) Gᵀ: 4 x 4.
            for (r, row) in gg.iter().enumerate() {
                let [g0, g1, g2] = *row;
                let t = [g0, 0.5 * (g0 + g1 + g2), 0.5 * (g0 - g1 + g2), g2];
                for (c, &val) in t.iter().enumerate() {
                    u[((r * 4 + c) * c_in + ci) * co_pad + co] = val;
                }
            }
        }
    }
    u
}

/// Checks the sizes both copies of the forward pass index by (the AVX2 copy's raw loads rely on
/// them) and returns `co_pad`, c_out rounded up to [`CB`].
fn checked_co_pad(
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &[f32],
    c_out: usize,
    store: Store,
) -> usize {
    assert!(c_in <= MAX_C && c_out <= MAX_C, "at most {MAX_C} channels");
    let co_pad = c_out.next_multiple_of(CB);
    assert!(u.len() == 16 * c_in * co_pad);
    assert!(inp.len() >= c_in * PLANE && out.len() >= c_out * PLANE);
    if let Store::Mask(mask) = store {
        assert!(mask.len() >= c_out * PLANE);
    }
    assert!(bias.is_none_or(|b| b.len() >= c_out));
    co_pad
}

/// [`super::forward`] by F(2x2, 3x3), with `u` from [`transform_weights`].
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn forward_impl<const FMA: bool>(
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store,
) {
    let co_pad = checked_co_pad(inp, c_in, u, bias, out, c_out, store);
    let mut v = [[[0.0f32; T]; MAX_C]; 16];
    let mut m = [[[0.0f32; T]; MAX_C]; 16];
    for ty in 0..H / 2 {
        for tx0 in (0..W / 2).step_by(T) {
            for ci in 0..c_in {
                input_transform(&inp[ci * PLANE..(ci + 1) * PLANE], ty, tx0, &mut v, ci);
            }
            for p in 0..16 {
                let up = &u[p * c_in * co_pad..(p + 1) * c_in * co_pad];
                for co0 in (0..co_pad).step_by(CB) {
                    products::<FMA>(&v[p], c_in, up, co_pad, co0, &mut m[p]);
                }
            }
            for co in 0..c_out {
                let b = bias.map_or(0.0, |b| b[co]);
                output_transform(
                    &m,
                    co,
                    b,
                    ty,
                    tx0,
                    &mut out[co * PLANE..],
                    store,
                    co * PLANE,
                );
            }
        }
    }
}

/// Bᵀ d B for the T tiles (ty, tx0 ..) of one input plane, into `v[p][ci]`.
#[inline(always)]
fn input_transform(
    plane: &[f32],
    ty: usize,
    tx0: usize,
    v: &mut [[[f32; T]; MAX_C]; 16],
    ci: usize,
) {
    // The 4 padded rows under the tile row, 2T + 2 columns from the chunk's first.
    let row = |r: usize| -> &[f32; 2 * T + 2] {
        plane[(2 * ty + r) * PW + 2 * tx0..][..2 * T + 2]
            .try_into()
            .unwrap()
    };
    let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
    // Bᵀ d: the rows' combinations, column by column.
    let mut t = [[0.0f32; 2 * T + 2]; 4];
    for c in 0..2 * T + 2 {
        t[0][c] = r0[c] - r2[c];
        t[1][c] = r1[c] + r2[c];
        t[2][c] = r2[c] - r1[c];
        t[3][c] = r1[c] - r3[c];
    }
    // (Bᵀ d) B: tile k's columns are 2k .. 2k + 3.
    for (i, ti) in t.iter().enumerate() {
        for k in 0..T {
            let (c0, c1, c2, c3) = (ti[2 * k], ti[2 * k + 1], ti[2 * k + 2], ti[2 * k + 3]);
            v[4 * i][ci][k] = c0 - c2;
            v[4 * i + 1][ci][k] = c1 + c2;
            v[4 * i + 2][ci][k] = c2 - c1;
            v[4 * i + 3][ci][k] = c1 - c3;
        }
    }
}

/// `m[co0 + j] = Σ_ci u[ci][co0 + j] · v[ci]` for one tile position, j < [`CB`], ci in order.
#[inline(always)]
fn products<const FMA: bool>(
    v: &[[f32; T]; MAX_C],
    c_in: usize,
    up: &[f32],
    co_pad: usize,
    co0: usize,
    m: &mut [[f32; T]; MAX_C],
) {
    let mut acc = [[0.0f32; T]; CB];
    for (ci, vc) in v.iter().enumerate().take(c_in) {
        let w: &[f32; CB] = up[ci * co_pad + co0..][..CB].try_into().unwrap();
        for (a, &wj) in acc.iter_mut().zip(w) {
            for l in 0..T {
                a[l] = madd::<FMA>(vc[l], wj, a[l]);
            }
        }
    }
    m[co0..co0 + CB].copy_from_slice(&acc);
}

/// Aᵀ M A + bias for output channel `co`'s T tiles, stored by `store` (its mask indexed from
/// `mask_base`) into rows 2ty, 2ty + 1 of the channel's plane `out`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn output_transform(
    m: &[[[f32; T]; MAX_C]; 16],
    co: usize,
    bias: f32,
    ty: usize,
    tx0: usize,
    out: &mut [f32],
    store: Store,
    mask_base: usize,
) {
    let mut y = [[0.0f32; 2 * T]; 2];
    for k in 0..T {
        let q = |i: usize, j: usize| m[4 * i + j][co][k];
        // Aᵀ M: 2 rows of 4.
        let s0: [f32; 4] = std::array::from_fn(|j| q(0, j) + q(1, j) + q(2, j));
        let s1: [f32; 4] = std::array::from_fn(|j| q(1, j) - q(2, j) - q(3, j));
        // (Aᵀ M) A, plus the bias.
        y[0][2 * k] = s0[0] + s0[1] + s0[2] + bias;
        y[0][2 * k + 1] = s0[1] - s0[2] - s0[3] + bias;
        y[1][2 * k] = s1[0] + s1[1] + s1[2] + bias;
        y[1][2 * k + 1] = s1[1] - s1[2] - s1[3] + bias;
    }
    for (r, yr) in y.iter().enumerate() {
        let base = (2 * ty + r + 1) * PW + 2 * tx0 + 1;
        let o: &mut [f32; 2 * T] = (&mut out[base..base + 2 * T]).try_into().unwrap();
        match store {
            Store::Linear => *o = *yr,
            Store::Relu => {
                for l in 0..2 * T {
                    o[l] = yr[l].max(0.0);
                }
            }
            Store::Mask(mask) => {
                let mk: &[f32; 2 * T] = mask[mask_base + base..][..2 * T].try_into().unwrap();
                for l in 0..2 * T {
                    // As the direct kernel: yr where mk > 0, else +0.0, as bits.
                    let keep = 0u32.wrapping_sub((mk[l] > 0.0) as u32);
                    o[l] = f32::from_bits(yr[l].to_bits() & keep);
                }
            }
        }
    }
}

/// [`forward_avx2`]'s per-chunk buffers.
#[cfg(target_arch = "x86_64")]
struct Avx2Scratch {
    v: [[[std::arch::x86_64::__m256; 2]; MAX_C]; 16],
    m: [[[std::arch::x86_64::__m256; 2]; MAX_C]; 16],
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    static SCRATCH: std::cell::UnsafeCell<Box<Avx2Scratch>> = std::cell::UnsafeCell::new(
        // SAFETY: all-zero bits are valid `__m256`s.
        unsafe { Box::<Avx2Scratch>::new_zeroed().assume_init() },
    );
}

/// [`forward_impl`] with AVX2 intrinsics: the same operations per tile in the same order, so the
/// same bits (LLVM left the input transform's stride-2 column reads scalar).
///
/// A chunk's 16 tiles sit in two registers in the order `shufps` leaves them when it splits a
/// row's even and odd columns without crossing 128-bit lanes (tiles 0 1 4 5 2 3 6 7 of each
/// 8), and `unpcklps`/`unpckhps` put the output columns back in order: no lane-crossing shuffle.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // ci, h, p index v and m alike
pub unsafe fn forward_avx2(
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store,
) {
    use std::arch::x86_64::*;
    let co_pad = checked_co_pad(inp, c_in, u, bias, out, c_out, store);
    // v[p][ci][half] and m[p][co][half]: 8 tiles per register, in this thread's scratch (32
    // KiB that a local array would zero on every call). Every element read below is written
    // first in the same call.
    let scratch = SCRATCH.with(|s| s.get());
    // SAFETY: the scratch is this thread's, and no other borrow of it is alive (this function
    // does not recurse or call out while holding it).
    let Avx2Scratch { v, m } = &mut **scratch;
    let ip = inp.as_ptr();
    let op = out.as_mut_ptr();
    for ty in 0..H / 2 {
        for tx0 in (0..W / 2).step_by(T) {
            for ci in 0..c_in {
                for h in 0..2 {
                    // Columns 2·tx0 + 16h .. + 16 of the 4 padded rows, and the same from 2
                    // columns on: 2k, 2k + 1 and 2k + 2, 2k + 3 of tile k.
                    // SAFETY: rows 2ty + r <= H + 1 and columns up to 2·tx0 + 16h + 2 + 15
                    // <= W + 1 lie inside plane ci (H + 2 rows of PW = W + 2).
                    let base = ip.add(ci * PLANE + 2 * ty * PW + 2 * tx0 + 16 * h);
                    let ld = |r: usize, c: usize| _mm256_loadu_ps(base.add(r * PW + c));
                    let cols = |off: usize| {
                        let (r0a, r0b) = (ld(0, off), ld(0, off + 8));
                        let (r1a, r1b) = (ld(1, off), ld(1, off + 8));
                        let (r2a, r2b) = (ld(2, off), ld(2, off + 8));
                        let (r3a, r3b) = (ld(3, off), ld(3, off + 8));
                        // Bᵀ d, then split each row's even and odd columns.
                        let t = [
                            (_mm256_sub_ps(r0a, r2a), _mm256_sub_ps(r0b, r2b)),
                            (_mm256_add_ps(r1a, r2a), _mm256_add_ps(r1b, r2b)),
                            (_mm256_sub_ps(r2a, r1a), _mm256_sub_ps(r2b, r1b)),
                            (_mm256_sub_ps(r1a, r3a), _mm256_sub_ps(r1b, r3b)),
                        ];
                        t.map(|(a, b)| {
                            (
                                _mm256_shuffle_ps::<0b10_00_10_00>(a, b),
                                _mm256_shuffle_ps::<0b11_01_11_01>(a, b),
                            )
                        })
                    };
                    let near = cols(0);
                    let far = cols(2);
                    for i in 0..4 {
                        let (c0, c1) = near[i];
                        let (c2, c3) = far[i];
                        v[4 * i][ci][h] = _mm256_sub_ps(c0, c2);
                        v[4 * i + 1][ci][h] = _mm256_add_ps(c1, c2);
                        v[4 * i + 2][ci][h] = _mm256_sub_ps(c2, c1);
                        v[4 * i + 3][ci][h] = _mm256_sub_ps(c1, c3);
                    }
                }
            }
            for p in 0..16 {
                let up = u.as_ptr().add(p * c_in * co_pad);
                for co0 in (0..co_pad).step_by(CB) {
                    let mut acc = [[_mm256_setzero_ps(); 2]; CB];
                    for ci in 0..c_in {
                        let (v0, v1) = (v[p][ci][0], v[p][ci][1]);
                        for (j, a) in acc.iter_mut().enumerate() {
                            // SAFETY: ci · co_pad + co0 + j < c_in · co_pad (the assert).
                            let w = _mm256_broadcast_ss(&*up.add(ci * co_pad + co0 + j));
                            a[0] = _mm256_fmadd_ps(v0, w, a[0]);
                            a[1] = _mm256_fmadd_ps(v1, w, a[1]);
                        }
                    }
                    m[p][co0..co0 + CB].copy_from_slice(&acc);
                }
            }
            for co in 0..c_out {
                let b = _mm256_set1_ps(bias.map_or(0.0, |b| b[co]));
                for h in 0..2 {
                    let q = |i: usize, j: usize| m[4 * i + j][co][h];
                    let s0: [__m256; 4] = std::array::from_fn(|j| {
                        _mm256_add_ps(_mm256_add_ps(q(0, j), q(1, j)), q(2, j))
                    });
                    let s1: [__m256; 4] = std::array::from_fn(|j| {
                        _mm256_sub_ps(_mm256_sub_ps(q(1, j), q(2, j)), q(3, j))
                    });
                    let y = |s: &[__m256; 4]| {
                        (
                            _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(s[0], s[1]), s[2]), b),
                            _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(s[1], s[2]), s[3]), b),
                        )
                    };
                    for (r, s) in [s0, s1].iter().enumerate() {
                        let (even, odd) = y(s);
                        let row = [_mm256_unpacklo_ps(even, odd), _mm256_unpackhi_ps(even, odd)];
                        let off = co * PLANE + (2 * ty + r + 1) * PW + 2 * tx0 + 16 * h + 1;
                        for (k, val) in row.into_iter().enumerate() {
                            let at = off + 8 * k;
                            let val = match store {
                                Store::Linear => val,
                                Store::Relu => _mm256_max_ps(val, _mm256_setzero_ps()),
                                Store::Mask(mask) => {
                                    // SAFETY: `at` + 8 <= c_out · PLANE <= mask.len().
                                    let mk = _mm256_loadu_ps(mask.as_ptr().add(at));
                                    let keep = _mm256_cmp_ps::<_CMP_GT_OQ>(mk, _mm256_setzero_ps());
                                    _mm256_and_ps(val, keep)
                                }
                            };
                            // SAFETY: interior row 2ty + r, columns 2·tx0 + 16h + 8k .. + 8 of
                            // channel co < c_out: inside `out` (the assert).
                            _mm256_storeu_ps(op.add(at), val);
                        }
                    }
                }
            }
        }
    }
}

/// [`forward_avx512`]'s per-chunk buffers: `v[p][ci]` and `m[p][co]`, one register of 16 tiles.
#[cfg(target_arch = "x86_64")]
struct Avx512Scratch {
    v: [[std::arch::x86_64::__m512; MAX_C]; 16],
    m: [[std::arch::x86_64::__m512; MAX_C]; 16],
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    static SCRATCH512: std::cell::UnsafeCell<Box<Avx512Scratch>> = std::cell::UnsafeCell::new(
        // SAFETY: all-zero bits are valid `__m512`s.
        unsafe { Box::<Avx512Scratch>::new_zeroed().assume_init() },
    );
}

/// [`forward_impl`] with AVX-512 intrinsics: the same operations per tile in the same order, so
/// the same bits (a unit test holds it to [`forward_avx2`] and the plain loop).
///
/// A chunk's 16 tiles are one register's lanes, in order: `vpermt2ps` splits two registers of
/// a row (32 columns) into its even and odd columns, and puts the output's columns back in
/// order. The products run 8 output channels at a time (8 sums in flight, 32 registers leave
/// room), a block of 4 where `co_pad` leaves one.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)] // ci, p index v and m alike
pub unsafe fn forward_avx512(
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store,
) {
    use std::arch::x86_64::*;
    let co_pad = checked_co_pad(inp, c_in, u, bias, out, c_out, store);
    let scratch = SCRATCH512.with(|s| s.get());
    // SAFETY: the scratch is this thread's, and no other borrow of it is alive (this function
    // does not recurse or call out while holding it). Every element read below is written
    // first in the same call.
    let Avx512Scratch { v, m } = unsafe { &mut **scratch };
    let ip = inp.as_ptr();
    let op = out.as_mut_ptr();
    // Lane indices into (a, b), b's lanes counted from 16.
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    for ty in 0..H / 2 {
        for tx0 in (0..W / 2).step_by(T) {
            for ci in 0..c_in {
                // SAFETY: rows 2ty + r <= H + 1 and columns up to 2·tx0 + 18 + 15 <= W + 1
                // lie inside plane ci (H + 2 rows of PW = W + 2).
                let base = unsafe { ip.add(ci * PLANE + 2 * ty * PW + 2 * tx0) };
                // SAFETY: as above.
                let ld = |r: usize, c: usize| unsafe { _mm512_loadu_ps(base.add(r * PW + c)) };
                // Bᵀ d on 32 columns from `off`, then each row's even and odd columns.
                let cols = |off: usize| {
                    let (r0a, r0b) = (ld(0, off), ld(0, off + 16));
                    let (r1a, r1b) = (ld(1, off), ld(1, off + 16));
                    let (r2a, r2b) = (ld(2, off), ld(2, off + 16));
                    let (r3a, r3b) = (ld(3, off), ld(3, off + 16));
                    let t = [
                        (_mm512_sub_ps(r0a, r2a), _mm512_sub_ps(r0b, r2b)),
                        (_mm512_add_ps(r1a, r2a), _mm512_add_ps(r1b, r2b)),
                        (_mm512_sub_ps(r2a, r1a), _mm512_sub_ps(r2b, r1b)),
                        (_mm512_sub_ps(r1a, r3a), _mm512_sub_ps(r1b, r3b)),
                    ];
                    t.map(|(a, b)| {
                        (
                            _mm512_permutex2var_ps(a, even, b),
                            _mm512_permutex2var_ps(a, odd, b),
                        )
                    })
                };
                let near = cols(0);
                let far = cols(2);
                for i in 0..4 {
                    let (c0, c1) = near[i];
                    let (c2, c3) = far[i];
                    v[4 * i][ci] = _mm512_sub_ps(c0, c2);
                    v[4 * i + 1][ci] = _mm512_add_ps(c1, c2);
                    v[4 * i + 2][ci] = _mm512_sub_ps(c2, c1);
                    v[4 * i + 3][ci] = _mm512_sub_ps(c1, c3);
                }
            }
            for p in 0..16 {
                // SAFETY: p · c_in · co_pad + c_in · co_pad <= u.len() (the assert).
                let up = unsafe { u.as_ptr().add(p * c_in * co_pad) };
                let mut co0 = 0;
                while co0 < co_pad {
                    // SAFETY: the block's weights ci · co_pad + co0 + j < c_in · co_pad.
                    co0 += unsafe {
                        if co_pad - co0 >= 8 {
                            products512::<8>(&v[p], c_in, up, co_pad, co0, &mut m[p])
                        } else {
                            products512::<4>(&v[p], c_in, up, co_pad, co0, &mut m[p])
                        }
                    };
                }
            }
            for co in 0..c_out {
                let b = _mm512_set1_ps(bias.map_or(0.0, |b| b[co]));
                let q = |i: usize, j: usize| m[4 * i + j][co];
                let s0: [__m512; 4] = std::array::from_fn(|j| {
                    _mm512_add_ps(_mm512_add_ps(q(0, j), q(1, j)), q(2, j))
                });
                let s1: [__m512; 4] = std::array::from_fn(|j| {
                    _mm512_sub_ps(_mm512_sub_ps(q(1, j), q(2, j)), q(3, j))
                });
                let y = |s: &[__m512; 4]| {
                    (
                        _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(s[0], s[1]), s[2]), b),
                        _mm512_add_ps(_mm512_sub_ps(_mm512_sub_ps(s[1], s[2]), s[3]), b),
                    )
                };
                for (r, s) in [s0, s1].iter().enumerate() {
                    let (ev, od) = y(s);
                    let row = [
                        _mm512_permutex2var_ps(ev, lo, od),
                        _mm512_permutex2var_ps(ev, hi, od),
                    ];
                    let off = co * PLANE + (2 * ty + r + 1) * PW + 2 * tx0 + 1;
                    for (k, val) in row.into_iter().enumerate() {
                        let at = off + 16 * k;
                        let val = match store {
                            Store::Linear => val,
                            Store::Relu => _mm512_max_ps(val, _mm512_setzero_ps()),
                            Store::Mask(mask) => {
                                // SAFETY: `at` + 16 <= c_out · PLANE <= mask.len().
                                let mk = unsafe { _mm512_loadu_ps(mask.as_ptr().add(at)) };
                                let keep =
                                    _mm512_cmp_ps_mask::<_CMP_GT_OQ>(mk, _mm512_setzero_ps());
                                // val where mk > 0, else +0.0: the bits of the AND above.
                                _mm512_maskz_mov_ps(keep, val)
                            }
                        };
                        // SAFETY: interior row 2ty + r, columns 2·tx0 + 16k .. + 16 of channel
                        // co < c_out: inside `out` (the assert).
                        unsafe { _mm512_storeu_ps(op.add(at), val) };
                    }
                }
            }
        }
    }
}

/// `m[co0 + j] = Σ_ci u[ci][co0 + j] · v[ci]` for one tile position and `CB` output channels
/// (ci in order, from 0, fused): [`products`] on 16 lanes. Returns `CB`.
///
/// # Safety
/// `up` must hold `c_in · co_pad` weights, `co0 + CB <= co_pad <= MAX_C`, and the CPU have
/// AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn products512<const CB: usize>(
    v: &[std::arch::x86_64::__m512; MAX_C],
    c_in: usize,
    up: *const f32,
    co_pad: usize,
    co0: usize,
    m: &mut [std::arch::x86_64::__m512; MAX_C],
) -> usize {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); CB];
    for (ci, &vc) in v.iter().enumerate().take(c_in) {
        for (j, a) in acc.iter_mut().enumerate() {
            // SAFETY: ci · co_pad + co0 + j < c_in · co_pad (the contract).
            let w = _mm512_set1_ps(unsafe { *up.add(ci * co_pad + co0 + j) });
            *a = _mm512_fmadd_ps(vc, w, *a);
        }
    }
    m[co0..co0 + CB].copy_from_slice(&acc);
    CB
}
