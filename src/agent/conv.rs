//! The 3x3 convolutions of Fig. 1 (zero-padded "same", stride 1) over 32x64 planes, written by
//! hand for the CPU learner ([`super::cpu_learner`]): the forward pass, the gradient with respect
//! to the input and the gradient with respect to the weights.
//!
//! Why by hand: the layers have 3-16 channels, so the im2col + GEMM route of general CPU backends
//! multiplies matrices of 8-144 columns and reaches ~10 GFLOP/s on these cores. Here every loop
//! runs along a row of pixels instead: a block of output channels keeps 32 pixels of each in
//! registers (`XW`), and the input rows stream past them, so any channel count vectorises.
//!
//! Planes are padded: each channel is a `(H + 2) x (W + 2)` array whose one-pixel border is zero
//! and stays zero (kernels write interiors only), so no loop tests a boundary. Weights use burn's
//! layout `[c_out, c_in, 3, 3]`, so the two learners exchange them unchanged.
//!
//! Each kernel is compiled once per [`Simd`] level by [`per_level!`] and picked at run time: the
//! AVX-512 and AVX2 copies fuse multiply-adds, the portable one rounds twice. Each copy is its own
//! (never inlined) function: inlined into a large caller, LLVM stops vectorising these loops.
//!
//! ## Which copy runs where
//!
//! Every copy that fuses sums the same products in the same order, so the AVX-512 and AVX2
//! levels give the same bits (unit tests hold each copy to its twin, and
//! `cpu_learner::tests` a whole update at one level to the other). A level may therefore run
//! another level's copy of a kernel where that one is faster; which copy runs is fixed by the
//! level and the layer's shape, never by timing at run time, so a run's bits never depend on
//! the machine's load. At the AVX-512 level (measured on a Zen 4, 2026-12-21, and on a Zen 5,
//! 2026-12-24, the copies alternated in one process, `examples/conv_layers --copies`;
//! `docs/RESULTS.md`, "the learner on AVX-512"):
//!
//! | kernel | AVX-512 level runs | AVX2 level runs |
//! |---|---|---|
//! | Winograd forward / input gradient | AVX-512 intrinsics (`winograd::forward_avx512`) | AVX2 intrinsics |
//! | the same, c_in < 8, on a CPU that splits 512-bit instructions (Zen 4; [`winograd_avx512_pays`]) | AVX2 intrinsics (`winograd::forward_avx2`) | AVX2 intrinsics |
//! | direct forward / input gradient (d1) | plain loop compiled for AVX-512 (64-pixel rows) | plain loop for AVX2 |
//! | weight gradient | AVX-512 intrinsics (`wgrad_avx512`: 27 sums in registers) | AVX2 intrinsics |
//! | `enc_dense_many`, both dense backward passes | AVX2 intrinsics (`cpu_learner::dense_avx2`) | AVX2 intrinsics |
//! | `dec_dense_many` | plain loop compiled for AVX-512 | AVX2 intrinsics |
//! | `enc_dense`, dense ∂W tiles, sigmoid | plain loop compiled for AVX-512 | plain loop for AVX2 |
//!
//! The dense and sigmoid rows were measured on the Zen 4 and again on the Zen 5 with
//! `cpu_learner::copies` (`conv_layers --copies` times them after the convs).
//!
//! The portable level runs its plain loops everywhere (no FMA, its own bits).

use crate::render::{FRAME_H, FRAME_W};

#[cfg(target_arch = "x86_64")]
mod wgrad_avx512;
mod winograd;
use winograd::forward_impl as winograd_impl;
pub use winograd::transform_weights as winograd_weights;

/// Plane height (the frame's).
pub const H: usize = FRAME_H;
/// Plane width (the frame's).
pub const W: usize = FRAME_W;
/// Padded row length.
pub const PW: usize = W + 2;
/// Padded plane size.
pub const PLANE: usize = (H + 2) * PW;
/// Pixels of one row an accumulator block holds: 4 registers with AVX-512 (so a block of 4
/// output channels keeps 16 sums in flight, enough to hide the multiply-add latency: 1.7-2x the
/// GFLOP/s of 2 registers, `examples/conv_layers.rs`), 2 with the narrower levels (which have 16
/// registers in all).
const XW_WIDE: usize = 64;
const XW: usize = 32;
/// The 4-channel block's row with AVX2 (8 lanes, 16 registers).
const XW_AVX2: usize = 16;
/// Channels of the widest layer (Fig. 1: 16).
const MAX_C: usize = 16;
/// Pixels per weight-gradient accumulator (one 16-lane register).
const GW: usize = 16;
// The kernels step along rows in blocks of XW and GW pixels, with no remainder loop.
const _: () = assert!(W.is_multiple_of(XW_WIDE) && W.is_multiple_of(XW) && W.is_multiple_of(GW));

/// The vector instructions the CPU learner was compiled for at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Simd {
    /// AVX-512F + FMA: 16 lanes.
    Avx512,
    /// AVX2 + FMA: 8 lanes.
    Avx2,
    /// Whatever the target's baseline is (SSE2 on x86-64), no fused multiply-add.
    Portable,
}

impl Simd {
    /// The best level this CPU has. `LAGRASP_SIMD=avx512|avx2|portable` lowers it (tests, benches).
    ///
    /// Results are bit-identical for any thread count at one level, not across levels: the
    /// portable copy rounds twice where the others fuse, so a run resumed at another level
    /// continues correctly but not bit for bit.
    pub fn detect() -> Self {
        let best = Self::best();
        match std::env::var("LAGRASP_SIMD").as_deref() {
            Err(_) | Ok("") | Ok("avx512") => best,
            Ok("portable") => Self::Portable,
            Ok("avx2") if best != Self::Portable => Self::Avx2,
            Ok("avx2") => best,
            Ok(other) => {
                eprintln!(
                    "lagrasp: LAGRASP_SIMD={other} is not one of avx512, avx2, portable; using {}",
                    best.name()
                );
                best
            }
        }
    }

    /// Whether this CPU runs the code compiled for `self` (the dispatch checks it on every call,
    /// so a `Simd` built by hand cannot run instructions the CPU lacks).
    #[inline]
    pub fn supported(self) -> bool {
        match self {
            Self::Portable => true,
            Self::Avx2 => Self::best() != Self::Portable,
            Self::Avx512 => Self::best() == Self::Avx512,
        }
    }

    #[cfg(target_arch = "x86_64")]
    fn best() -> Self {
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            Self::Avx512
        } else if std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
        {
            Self::Avx2
        } else {
            Self::Portable
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn best() -> Self {
        Self::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512",
            Self::Avx2 => "avx2",
            Self::Portable => "portable",
        }
    }
}

/// Defines `pub fn $name(simd: Simd, args..)` that runs `$imp::<FMA>(args..)` compiled for the
/// given SIMD level (`$imp` must be `#[inline(always)]` so the target features reach its loops).
/// Written `=> $imp::<LANES>`, it runs `$imp::<FMA, LANES>` instead, LANES being the level's f32
/// lanes per register (16, 8, 4), for kernels whose register blocking depends on the width.
macro_rules! per_level {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident : $t:ty),* $(,)?) => $imp:ident::<LANES>) => {
        $crate::agent::conv::per_level!(@emit [$(#[$m])*] $vis $name [$($a: $t),*]
            $imp [true, 16] [true, 8] [false, 4]);
    };
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident : $t:ty),* $(,)?) => $imp:ident) => {
        $crate::agent::conv::per_level!(@emit [$(#[$m])*] $vis $name [$($a: $t),*]
            $imp [true] [true] [false]);
    };
    (@emit [$(#[$m:meta])*] $vis:vis $name:ident [$($a:ident : $t:ty),*]
        $imp:ident [$($g512:tt)*] [$($g2:tt)*] [$($gp:tt)*]) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(simd: $crate::agent::conv::Simd, $($a: $t),*) {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,fma")]
            #[inline(never)]
            #[allow(clippy::too_many_arguments)]
            fn avx512($($a: $t),*) {
                $imp::<$($g512)*>($($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[inline(never)]
            #[allow(clippy::too_many_arguments)]
            fn avx2($($a: $t),*) {
                $imp::<$($g2)*>($($a),*)
            }
            match simd {
                // SAFETY: `supported` checked (cached feature detection) that this CPU has
                // the features the copy was compiled with.
                #[cfg(target_arch = "x86_64")]
                $crate::agent::conv::Simd::Avx512 if simd.supported() => unsafe { avx512($($a),*) },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                $crate::agent::conv::Simd::Avx2 if simd.supported() => unsafe { avx2($($a),*) },
                _ => $imp::<$($gp)*>($($a),*),
            }
        }
    };
}
pub(crate) use per_level;

/// a·b + c, fused when `FMA`.
#[inline(always)]
pub fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Index of interior pixel (y, x) in a padded plane.
#[inline(always)]
pub fn at(y: usize, x: usize) -> usize {
    (y + 1) * PW + x + 1
}

/// What a kernel does to a sum before storing it.
#[derive(Clone, Copy)]
pub enum Store<'a> {
    /// Store it.
    Linear,
    /// max(0, sum): a ReLU layer.
    Relu,
    /// sum where `mask[same index] > 0`, else 0: ReLU's backward pass through the given
    /// activations (planes laid out like the output).
    Mask(&'a [f32]),
}

/// `c` padded planes of zeros.
pub fn planes(c: usize) -> Vec<f32> {
    vec![0.0; c * PLANE]
}

/// Forward pass: `out[co] = bias[co] + Σ_{ci,ky,kx} w[co, ci, ky, kx] · in[ci](y+ky−1, x+kx−1)`,
/// then `store`. `inp` holds `c_in` planes, `out` `c_out`.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    simd: Simd,
    inp: &[f32],
    c_in: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store<'_>,
) {
    debug_assert_eq!(w.len(), c_out * c_in * 9);
    debug_assert!(inp.len() >= c_in * PLANE && out.len() >= c_out * PLANE);
    let mut co = 0;
    while co < c_out {
        // Blocks of at most 4 output channels (16 sums in registers with AVX-512): LLVM turns
        // an 8-channel block into one serial chain per lane (1 GFLOP/s). Each output channel's
        // sum runs in the same order whatever the block, so the blocking changes no bit of the
        // result. Each block size is its own function per level: inlined together into one,
        // LLVM spilled the sums of the 4-channel block at 4 registers per row (16 GFLOP/s).
        let n = (c_out - co).min(4);
        match n {
            4 => fwd4(simd, inp, c_in, w, bias, co, out, store),
            // With AVX2, 3 channels run as the 4-channel block with a fourth of zeros, neither
            // stored nor read: 4/3 of the work at 1.6-2x the speed of a 3-channel block (d4,
            // `examples/conv_layers`). The three channels' sums are those of any block.
            3 if simd == Simd::Avx2 => fwd3_as_4(simd, inp, c_in, w, bias, co, out, store),
            3 => fwd3(simd, inp, c_in, w, bias, co, out, store),
            2 => fwd2(simd, inp, c_in, w, bias, co, out, store),
            _ => fwd1(simd, inp, c_in, w, bias, co, out, store),
        }
        co += n;
    }
}

/// A layer's 3x3 kernel prepared for its forward pass: Winograd-transformed
/// ([`winograd_weights`]) where F(2x2, 3x3) is the faster route for the layer's shape
/// ([`winograd_pays`]), the weights as they are otherwise. Built once per update (the transform costs about as
/// much as one tile row of one plane).
pub struct Kernel {
    c_in: usize,
    c_out: usize,
    /// [`winograd_weights`] where [`winograd_pays`] for (c_in, c_out), the weights otherwise.
    w: Vec<f32>,
}

/// Whether F(2x2, 3x3) beats the direct sum for a layer of this shape. Its input and output
/// transforms cost per channel, its products save per pair of channels, so it pays from 32
/// pairs on (`examples/conv_layers`, AVX2, one thread: 1.3-1.6x at 128 pairs, 1.1-1.2x at 48,
/// about even at 32, slower at 16). Fixed by the shape alone, so a run's bits do not depend on
/// the machine's speed.
pub fn winograd_pays(c_in: usize, c_out: usize) -> bool {
    c_in * c_out >= 32
}

/// Whether the AVX-512 level runs [`winograd`]'s AVX-512 copy for a layer of `c_in` input
/// channels, the AVX2 copy otherwise (both give the same bits, so the choice is one of speed
/// alone). Per chunk, the input transform costs per input channel and its lane-crossing permutes
/// (`vpermt2ps`) cost more than AVX2's in-lane shuffles, while the products gain from 16 lanes
/// per instruction. Where the CPU executes a 512-bit instruction as two 256-bit halves
/// ([`avx512_double_pumped`]: AMD Zen 4), the wide copy pays from 8 input channels on: one
/// thread, both copies alternated in one process (2026-12-21; µs per call, AVX-512 against
/// AVX2): 33.9/35.8 (16 → 8), 11.0/12.0 (8 → 4), 31.8/34.7 (8 → 16), 11.1/12.4 (8 → 4, Mask),
/// 20.9/21.1 (16 → 3); but 18.3/17.9 (3 → 16), 13.1/12.7 (4 → 8, Mask), 12.7/12.1 (4 → 8).
/// Where it has full-width 512-bit units (AMD Zen 5, Intel's AVX-512 cores), it pays on every
/// shape: Zen 5, 2026-12-24, `examples/conv_layers --copies` (fastest of 3 alternated rounds):
/// 10.8/15.4 (3 → 16), 7.9/11.0 (4 → 8, Mask), 6.6/9.9 (4 → 8), 11.2/16.2 (3 → 16, Mask).
/// Fixed by the shape and the CPU's model, never by timing, so a run's bits do not depend on the
/// machine's load (nor on this choice).
pub fn winograd_avx512_pays(c_in: usize) -> bool {
    c_in >= 8 || !avx512_double_pumped()
}

/// Whether this CPU runs a 512-bit instruction as two 256-bit halves: AMD's family 0x19 (Zen 3
/// and Zen 4; only Zen 4 has AVX-512). Read once from CPUID; false off x86-64.
pub fn avx512_double_pumped() -> bool {
    static PUMPED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *PUMPED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::__cpuid;
            #[allow(unused_unsafe)]
            // SAFETY: CPUID exists on every x86-64 CPU; leaves 0 and 1 always exist.
            let (v, f) = unsafe { (__cpuid(0), __cpuid(1)) };
            let amd = (v.ebx, v.edx, v.ecx) == (0x6874_7541, 0x6974_6e65, 0x444d_4163); // "AuthenticAMD"
            let family = ((f.eax >> 8) & 0xf) + ((f.eax >> 20) & 0xff);
            amd && family == 0x19
        }
        #[cfg(not(target_arch = "x86_64"))]
        false
    })
}

impl Kernel {
    /// The forward kernel of weights `w` (`[c_out, c_in, 3, 3]`).
    pub fn new(w: &[f32], c_in: usize, c_out: usize) -> Self {
        debug_assert_eq!(w.len(), c_out * c_in * 9);
        let w = if winograd_pays(c_in, c_out) {
            winograd_weights(w, c_in, c_out)
        } else {
            w.to_vec()
        };
        Self { c_in, c_out, w }
    }

    /// The input-gradient kernel of weights `w` (`[c_out, c_in, 3, 3]`): `∂L/∂in =
    /// forward(∂L/∂out)` with the flipped, transposed kernel ([`flip_transpose`]).
    pub fn input_grad(w: &[f32], c_in: usize, c_out: usize) -> Self {
        Self::new(&flip_transpose(w, c_in, c_out), c_out, c_in)
    }

    /// `out = store(conv(inp) + bias)`, as [`forward`].
    pub fn forward(
        &self,
        simd: Simd,
        inp: &[f32],
        bias: Option<&[f32]>,
        out: &mut [f32],
        store: Store<'_>,
    ) {
        let (c_in, c_out, w) = (self.c_in, self.c_out, &self.w[..]);
        if winograd_pays(c_in, c_out) {
            forward_winograd(simd, inp, c_in, w, bias, out, c_out, store);
        } else {
            forward(simd, inp, c_in, w, bias, out, c_out, store);
        }
    }
}

/// [`forward`] by Winograd's F(2x2, 3x3) ([`winograd`]), with `u` =
/// [`winograd_weights`]`(w, c_in, c_out)`: the same sums, rounded differently.
#[allow(clippy::too_many_arguments)]
pub fn forward_winograd(
    simd: Simd,
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    if simd == Simd::Avx512 && simd.supported() && winograd_avx512_pays(c_in) {
        // SAFETY: `supported` found AVX-512F.
        return unsafe { winograd::forward_avx512(inp, c_in, u, bias, out, c_out, store) };
    }
    #[cfg(target_arch = "x86_64")]
    if (simd == Simd::Avx2 || simd == Simd::Avx512) && simd.supported() {
        // SAFETY: `supported` found AVX2 and FMA.
        return unsafe { winograd::forward_avx2(inp, c_in, u, bias, out, c_out, store) };
    }
    forward_winograd_generic(simd, inp, c_in, u, bias, out, c_out, store)
}

/// [`forward_winograd`]'s AVX-512 copy whatever the layer's shape (the route takes it only where
/// [`winograd_avx512_pays`]), for `examples/conv_layers` to time it against the AVX2 copy on
/// the shapes the route gives to the latter. Falls back to [`forward_winograd`] where the CPU
/// lacks AVX-512.
#[doc(hidden)]
#[allow(clippy::too_many_arguments)]
pub fn forward_winograd_avx512_unrouted(
    inp: &[f32],
    c_in: usize,
    u: &[f32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    c_out: usize,
    store: Store<'_>,
) {
    #[cfg(target_arch = "x86_64")]
    if Simd::Avx512.supported() {
        // SAFETY: `supported` found AVX-512F.
        return unsafe { winograd::forward_avx512(inp, c_in, u, bias, out, c_out, store) };
    }
    forward_winograd(Simd::detect(), inp, c_in, u, bias, out, c_out, store)
}

per_level! {
    fn forward_winograd_generic(
        inp: &[f32],
        c_in: usize,
        u: &[f32],
        bias: Option<&[f32]>,
        out: &mut [f32],
        c_out: usize,
        store: Store<'_>,
    ) => winograd_impl
}

/// Defines `$name`, [`fwd_block`] for `$co` output channels, per SIMD level: rows of
/// [`XW_WIDE`] pixels with AVX-512 (16 lanes), of [`XW`] otherwise (and for 3 channels, where 12
/// sums at XW_WIDE ran at a third of the speed).
macro_rules! fwd_blocks {
    ($($name:ident, $imp:ident, $co:literal, $live:literal, $wide:expr;)*) => {$(
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        fn $imp<const FMA: bool, const LANES: usize>(
            inp: &[f32],
            c_in: usize,
            w: &[f32],
            bias: Option<&[f32]>,
            co0: usize,
            out: &mut [f32],
            store: Store,
        ) {
            if LANES == 16 && $wide {
                fwd_block::<$co, $live, XW_WIDE, { XW_WIDE + 2 }, FMA>(inp, c_in, w, bias, co0, out, store)
            } else if LANES == 8 && $co == 4 {
                fwd_block::<$co, $live, XW_AVX2, { XW_AVX2 + 2 }, FMA>(inp, c_in, w, bias, co0, out, store)
            } else {
                fwd_block::<$co, $live, XW, { XW + 2 }, FMA>(inp, c_in, w, bias, co0, out, store)
            }
        }
        per_level! {
            fn $name(
                inp: &[f32],
                c_in: usize,
                w: &[f32],
                bias: Option<&[f32]>,
                co0: usize,
                out: &mut [f32],
                store: Store<'_>,
            ) => $imp::<LANES>
        }
    )*};
}

fwd_blocks! {
    fwd4, fwd4_impl, 4, 4, true;
    fwd3_as_4, fwd3_as_4_impl, 4, 3, true;
    fwd3, fwd3_impl, 3, 3, false;
    fwd2, fwd2_impl, 2, 2, true;
    fwd1, fwd1_impl, 1, 1, true;
}

/// Output channels `co0..co0 + LIVE` of [`forward`], `XW` pixels of a row at a time, in a block
/// of `CO >= LIVE` channels (those past LIVE have zero weights and are not stored). `XW2` is
/// `XW + 2` (a row segment and its two neighbours), a parameter so that the row is an array.
#[inline(always)]
fn fwd_block<
    const CO: usize,
    const LIVE: usize,
    const XW: usize,
    const XW2: usize,
    const FMA: bool,
>(
    inp: &[f32],
    c_in: usize,
    w: &[f32],
    bias: Option<&[f32]>,
    co0: usize,
    out: &mut [f32],
    store: Store,
) {
    // The block's 9 taps of every input channel, gathered once: with every index below a
    // constant, no bounds check sits between the multiply-adds, and LLVM keeps `acc` in
    // registers (with a checked load per weight it stored all of `acc` back to the stack after
    // every tap: 5x slower on Ice Lake).
    assert!(
        c_in <= MAX_C,
        "conv layers have at most {MAX_C} input channels"
    );
    const { assert!(XW2 == XW + 2 && LIVE <= CO) };
    let taps: [[[f32; 9]; CO]; MAX_C] = std::array::from_fn(|ci| {
        std::array::from_fn(|j| {
            if ci < c_in && j < LIVE {
                w[((co0 + j) * c_in + ci) * 9..][..9].try_into().unwrap()
            } else {
                [0.0; 9]
            }
        })
    });
    for y in 0..H {
        for x0 in (0..W).step_by(XW) {
            let mut acc = [[0.0f32; XW]; CO];
            if let Some(b) = bias {
                for (j, a) in acc.iter_mut().enumerate().take(LIVE) {
                    *a = [b[co0 + j]; XW];
                }
            }
            for (ci, taps) in taps.iter().enumerate().take(c_in) {
                let plane = &inp[ci * PLANE..(ci + 1) * PLANE];
                for ky in 0..3 {
                    let row: &[f32; XW2] = plane[(y + ky) * PW + x0..][..XW2].try_into().unwrap();
                    for kx in 0..3 {
                        let seg: &[f32; XW] = row[kx..kx + XW].try_into().unwrap();
                        for (a, t) in acc.iter_mut().zip(taps) {
                            let wv = t[ky * 3 + kx];
                            for l in 0..XW {
                                a[l] = madd::<FMA>(seg[l], wv, a[l]);
                            }
                        }
                    }
                }
            }
            for (j, a) in acc.iter().enumerate().take(LIVE) {
                let base = (co0 + j) * PLANE + at(y, x0);
                let o: &mut [f32; XW] = (&mut out[base..base + XW]).try_into().unwrap();
                match store {
                    Store::Linear => *o = *a,
                    Store::Relu => {
                        for l in 0..XW {
                            o[l] = a[l].max(0.0);
                        }
                    }
                    Store::Mask(m) => {
                        let m: &[f32; XW] = m[base..base + XW].try_into().unwrap();
                        for l in 0..XW {
                            // a where m > 0, else +0.0, as bits: a compare and an AND, where
                            // `if` became a branch per lane (unpredictable on activations).
                            let keep = 0u32.wrapping_sub((m[l] > 0.0) as u32);
                            o[l] = f32::from_bits(a[l].to_bits() & keep);
                        }
                    }
                }
            }
        }
    }
}

/// The weights of the input-gradient pass: `wt[ci, co, ky, kx] = w[co, ci, 2−ky, 2−kx]`, so that
/// `∂L/∂in = forward(∂L/∂out, wt)` (a correlation with the flipped, transposed kernel).
pub fn flip_transpose(w: &[f32], c_in: usize, c_out: usize) -> Vec<f32> {
    let mut wt = vec![0.0; w.len()];
    for co in 0..c_out {
        for ci in 0..c_in {
            for k in 0..9 {
                wt[(ci * c_out + co) * 9 + (8 - k)] = w[(co * c_in + ci) * 9 + k];
            }
        }
    }
    wt
}

/// Weight gradients: `dw[co, ci, ky, kx] += Σ_{y,x} g[co](y, x) · in[ci](y+ky−1, x+kx−1)` and
/// `db[co] += Σ_{y,x} g[co](y, x)`, with `g` the gradient at the (pre-activation) output.
pub fn weight_grad(
    simd: Simd,
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    c_out: usize,
    dw: &mut [f32],
    db: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if simd == Simd::Avx512 && simd.supported() {
        // SAFETY: `supported` found AVX-512F.
        return unsafe { wgrad_avx512::weight_grad(inp, c_in, g, c_out, dw, db) };
    }
    weight_grad_level(simd, inp, c_in, g, c_out, dw, db)
}

per_level! {
    /// [`weight_grad`] compiled for `simd`.
    fn weight_grad_level(
        inp: &[f32],
        c_in: usize,
        g: &[f32],
        c_out: usize,
        dw: &mut [f32],
        db: &mut [f32],
    ) => weight_grad_impl::<LANES>
}

#[inline(always)]
fn weight_grad_impl<const FMA: bool, const LANES: usize>(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    c_out: usize,
    dw: &mut [f32],
    db: &mut [f32],
) {
    debug_assert_eq!(dw.len(), c_out * c_in * 9);
    let mut co = 0;
    while co < c_out {
        // Blocks of 2 output channels (18 sums in registers); blocks of 3 (27 sums) spilled:
        // 24 GFLOP/s against 65-72.
        // With AVX2 (16 registers) even one channel's 9 taps at GW lanes (18 registers)
        // spill: `wgrad_rows_avx2` runs one tap row per pass instead, the same chains.
        co += if LANES == 8 {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: LANES is 8 only in `weight_grad`'s AVX2 copy, which runs where
            // `Simd::supported` found AVX2 and FMA.
            unsafe {
                // Pairs (`wgrad_pair_avx2`: 12 sums per pass; the pass's planes of g stay in
                // L1: blocks of 3 and 4 channels ran at 35-64 GFLOP/s against 63-69 for pairs
                // of one-row passes), but 3 channels at once, one row and half per pass, for d4.
                match c_out - co {
                    3 => wgrad_rows_avx2::<3, 1>(inp, c_in, g, co, dw),
                    1 => wgrad_rows_avx2::<1, 2>(inp, c_in, g, co, dw),
                    _ => wgrad_pair_avx2(inp, c_in, g, co, dw),
                }
            }
            #[cfg(not(target_arch = "x86_64"))]
            wgrad_block::<1, FMA>(inp, c_in, g, co, dw)
        } else if c_out - co >= 2 {
            wgrad_block::<2, FMA>(inp, c_in, g, co, dw)
        } else {
            wgrad_block::<1, FMA>(inp, c_in, g, co, dw)
        };
    }
    bias_grad(g, c_out, db);
}

/// `db[co] += Σ_{y,x} g[co](y, x)`, per lane of GW pixels, the lanes then summed in order.
#[inline(always)]
fn bias_grad(g: &[f32], c_out: usize, db: &mut [f32]) {
    for (co, d) in db.iter_mut().enumerate().take(c_out) {
        let mut acc = [0.0f32; GW];
        for y in 0..H {
            for x0 in (0..W).step_by(GW) {
                let s = &g[co * PLANE + at(y, x0)..][..GW];
                for l in 0..GW {
                    acc[l] += s[l];
                }
            }
        }
        *d += acc.iter().sum::<f32>();
    }
}

/// Output channels `co0..co0 + CO` of [`weight_grad`] (weights only) with AVX2: the sums of
/// [`wgrad_block`] in the same order (lane `l` of a tap adds pixel `x0 + l` of every GW-pixel
/// block in (y, x0) order; the GW lanes are summed in order), one tap row per pass
/// ([`wgrad_row_avx2`]); returns `CO`. Written with intrinsics because LLVM built
/// `wgrad_block`'s shifted row segments out of shuffles and scalar loads here (5 shuffles per
/// tap row) instead of loading them: 21-30 GFLOP/s against a peak near 95.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn wgrad_rows_avx2<const CO: usize, const NH: usize>(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    co0: usize,
    dw: &mut [f32],
) -> usize {
    assert!(inp.len() >= c_in * PLANE && g.len() >= (co0 + CO) * PLANE);
    assert!(dw.len() >= (co0 + CO) * c_in * 9);
    let gp = g[co0 * PLANE..].as_ptr();
    for ci in 0..c_in {
        let plane = inp[ci * PLANE..].as_ptr();
        let mut sums = [[[0.0f32; GW]; 9]; CO];
        for ky in 0..3 {
            // SAFETY: `plane` starts a whole padded plane and `gp` CO of them (the asserts).
            unsafe { wgrad_row_avx2::<CO, NH>(plane, gp, ky, &mut sums) };
        }
        add_tap_sums(&sums, c_in, ci, co0, dw);
    }
    CO
}

/// Tap row `ky` of [`wgrad_rows_avx2`] over one input plane, 8·NH of the GW lanes per pass
/// (3·CO·NH sums; each row segment loaded once for its 3 taps and CO channels), into the lanes
/// of `sums[j][3·ky + kx]`.
///
/// # Safety
/// `plane` must start a padded plane and `gp` CO consecutive ones, and the CPU have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn wgrad_row_avx2<const CO: usize, const NH: usize>(
    plane: *const f32,
    gp: *const f32,
    ky: usize,
    sums: &mut [[[f32; GW]; 9]; CO],
) {
    use std::arch::x86_64::{
        _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };
    const { assert!(GW.is_multiple_of(8 * NH)) };
    for h0 in (0..GW).step_by(8 * NH) {
        let mut acc = [[[_mm256_setzero_ps(); NH]; 3]; CO];
        for y in 0..H {
            for x0 in (h0..W).step_by(GW) {
                for hh in 0..NH {
                    let x = x0 + 8 * hh;
                    // SAFETY: (y + ky, x .. x + 10) with x + 8 <= W lies inside the padded
                    // plane (H + 2 rows of PW = W + 2), and pixel (y, x .. + 8) of channel
                    // j < CO inside g: the caller's contract.
                    unsafe {
                        let r = plane.add((y + ky) * PW + x);
                        let seg = [
                            _mm256_loadu_ps(r),
                            _mm256_loadu_ps(r.add(1)),
                            _mm256_loadu_ps(r.add(2)),
                        ];
                        for (j, a) in acc.iter_mut().enumerate() {
                            let gv = _mm256_loadu_ps(gp.add(j * PLANE + at(y, x)));
                            for kx in 0..3 {
                                a[kx][hh] = _mm256_fmadd_ps(gv, seg[kx], a[kx][hh]);
                            }
                        }
                    }
                }
            }
        }
        for (sj, aj) in sums.iter_mut().zip(acc) {
            for (kx, ak) in aj.into_iter().enumerate() {
                for (hh, a) in ak.into_iter().enumerate() {
                    let h = h0 + 8 * hh;
                    // SAFETY: h + 8 <= GW.
                    unsafe { _mm256_storeu_ps(sj[ky * 3 + kx][h..h + 8].as_mut_ptr(), a) };
                }
            }
        }
    }
}

/// `dw[co0 + j, ci, tap] += Σ_lanes sums[j][tap]`, the GW lanes in order.
fn add_tap_sums<const CO: usize>(
    sums: &[[[f32; GW]; 9]; CO],
    c_in: usize,
    ci: usize,
    co0: usize,
    dw: &mut [f32],
) {
    for (j, taps) in sums.iter().enumerate() {
        for (k, sk) in taps.iter().enumerate() {
            dw[((co0 + j) * c_in + ci) * 9 + k] += sk.iter().sum::<f32>();
        }
    }
}

/// Output channels `co0`, `co0 + 1` of [`weight_grad`] with AVX2, the sums of
/// [`wgrad_rows_avx2`] in the same order: tap rows 0 and 1 in one pass at 8 lanes (12 sums,
/// each g vector loaded once for both rows and each row segment once for both channels: 8 loads
/// per 12 FMAs), then row 2 by [`wgrad_row_avx2`] at 16 lanes (12 sums, 10 loads per 12 FMAs);
/// returns 2. 7-8% faster than three one-row passes (`examples/conv_layers`, interleaved runs).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)] // j, r and kx name channels, tap rows and taps
unsafe fn wgrad_pair_avx2(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    co0: usize,
    dw: &mut [f32],
) -> usize {
    use std::arch::x86_64::{
        _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };
    assert!(inp.len() >= c_in * PLANE && g.len() >= (co0 + 2) * PLANE);
    assert!(dw.len() >= (co0 + 2) * c_in * 9);
    let g0 = g[co0 * PLANE..].as_ptr();
    let g1 = g[(co0 + 1) * PLANE..].as_ptr();
    for ci in 0..c_in {
        let plane = inp[ci * PLANE..].as_ptr();
        let mut sums = [[[0.0f32; GW]; 9]; 2];
        for h in (0..GW).step_by(8) {
            let mut acc = [[[_mm256_setzero_ps(); 3]; 2]; 2];
            for y in 0..H {
                for x in (h..W).step_by(GW) {
                    // SAFETY: rows y + r <= H and columns x .. x + 10 with x + 8 <= W lie
                    // inside the padded plane (H + 2 rows of PW = W + 2), and pixels
                    // (y, x .. x + 8) inside channels co0 and co0 + 1 of g: the asserts.
                    unsafe {
                        let gv = [
                            _mm256_loadu_ps(g0.add(at(y, x))),
                            _mm256_loadu_ps(g1.add(at(y, x))),
                        ];
                        for r in 0..2 {
                            let row = plane.add((y + r) * PW + x);
                            for kx in 0..3 {
                                let sv = _mm256_loadu_ps(row.add(kx));
                                for j in 0..2 {
                                    acc[j][r][kx] = _mm256_fmadd_ps(gv[j], sv, acc[j][r][kx]);
                                }
                            }
                        }
                    }
                }
            }
            for j in 0..2 {
                for r in 0..2 {
                    for kx in 0..3 {
                        // SAFETY: h + 8 <= GW.
                        unsafe {
                            _mm256_storeu_ps(
                                sums[j][r * 3 + kx][h..h + 8].as_mut_ptr(),
                                acc[j][r][kx],
                            )
                        };
                    }
                }
            }
        }
        // SAFETY: as above (g1 is g0 + PLANE).
        unsafe { wgrad_row_avx2::<2, 2>(plane, g0, 2, &mut sums) };
        add_tap_sums(&sums, c_in, ci, co0, dw);
    }
    2
}

/// Output channels `co0..co0 + CO` of [`weight_grad`] (weights only); returns `CO`.
#[inline(always)]
fn wgrad_block<const CO: usize, const FMA: bool>(
    inp: &[f32],
    c_in: usize,
    g: &[f32],
    co0: usize,
    dw: &mut [f32],
) -> usize {
    for ci in 0..c_in {
        let plane = &inp[ci * PLANE..(ci + 1) * PLANE];
        let mut acc = [[[0.0f32; GW]; 9]; CO];
        for y in 0..H {
            for x0 in (0..W).step_by(GW) {
                let gs: [&[f32; GW]; CO] = std::array::from_fn(|j| {
                    let b = (co0 + j) * PLANE + at(y, x0);
                    g[b..b + GW].try_into().unwrap()
                });
                for ky in 0..3 {
                    let row = &plane[(y + ky) * PW + x0..][..GW + 2];
                    for kx in 0..3 {
                        let s: &[f32; GW] = row[kx..kx + GW].try_into().unwrap();
                        for j in 0..CO {
                            let a = &mut acc[j][ky * 3 + kx];
                            for l in 0..GW {
                                a[l] = madd::<FMA>(gs[j][l], s[l], a[l]);
                            }
                        }
                    }
                }
            }
        }
        for (j, taps) in acc.iter().enumerate() {
            for (k, a) in taps.iter().enumerate() {
                dw[((co0 + j) * c_in + ci) * 9 + k] += a.iter().sum::<f32>();
            }
        }
    }
    CO
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_planes(c: usize, rng: &mut rand_pcg::Pcg64) -> Vec<f32> {
        let mut p = planes(c);
        for ch in 0..c {
            for y in 0..H {
                for x in 0..W {
                    p[ch * PLANE + at(y, x)] = rng.random_range(-1.0..1.0);
                }
            }
        }
        p
    }

    /// The definition, one pixel at a time, with explicit bounds.
    fn naive(inp: &[f32], c_in: usize, w: &[f32], b: &[f32], c_out: usize) -> Vec<f32> {
        let mut out = planes(c_out);
        for co in 0..c_out {
            for y in 0..H as i64 {
                for x in 0..W as i64 {
                    let mut s = b[co] as f64;
                    for ci in 0..c_in {
                        for ky in 0..3i64 {
                            for kx in 0..3i64 {
                                let (yy, xx) = (y + ky - 1, x + kx - 1);
                                if yy < 0 || xx < 0 || yy >= H as i64 || xx >= W as i64 {
                                    continue;
                                }
                                let v = inp[ci * PLANE + at(yy as usize, xx as usize)];
                                s += w[(co * c_in + ci) * 9 + (ky * 3 + kx) as usize] as f64
                                    * v as f64;
                            }
                        }
                    }
                    out[co * PLANE + at(y as usize, x as usize)] = s as f32;
                }
            }
        }
        out
    }

    #[test]
    fn forward_matches_the_definition_and_keeps_borders_zero() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        for (c_in, c_out) in [(3, 16), (16, 8), (8, 4), (16, 3), (4, 4)] {
            let inp = random_planes(c_in, &mut rng);
            let w: Vec<f32> = (0..c_out * c_in * 9)
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            let b: Vec<f32> = (0..c_out).map(|_| rng.random_range(-0.5..0.5)).collect();
            let want = naive(&inp, c_in, &w, &b, c_out);
            for simd in [Simd::Portable, Simd::detect()] {
                let mut got = planes(c_out);
                forward(
                    simd,
                    &inp,
                    c_in,
                    &w,
                    Some(&b),
                    &mut got,
                    c_out,
                    Store::Linear,
                );
                let fma = simd.name();
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < 1e-5, "{c_in}->{c_out} fma={fma}: max error {err}");
            }
        }
    }

    /// F(2x2, 3x3) against the f64 definition, for every store, every level, Fig. 1's layers
    /// and the input-gradient passes' shapes; and bit-identical across the fusing levels.
    #[test]
    fn winograd_matches_the_definition_and_keeps_borders_zero() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let shapes = [
            (3, 16),
            (16, 8),
            (8, 4),
            (4, 4),
            (4, 8),
            (8, 16),
            (16, 3),
            (3, 16),
        ];
        for (c_in, c_out) in shapes {
            let inp = random_planes(c_in, &mut rng);
            let w: Vec<f32> = (0..c_out * c_in * 9)
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            let b: Vec<f32> = (0..c_out).map(|_| rng.random_range(-0.5..0.5)).collect();
            let mask = random_planes(c_out, &mut rng);
            let want = naive(&inp, c_in, &w, &b, c_out);
            let u = winograd_weights(&w, c_in, c_out);
            let mut fused: Option<Vec<u32>> = None;
            for simd in [Simd::Portable, Simd::Avx2, Simd::Avx512] {
                if !simd.supported() {
                    continue;
                }
                let name = simd.name();
                let mut got = planes(c_out);
                forward_winograd(
                    simd,
                    &inp,
                    c_in,
                    &u,
                    Some(&b),
                    &mut got,
                    c_out,
                    Store::Linear,
                );
                let err = got
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < 1e-5, "{c_in}->{c_out} {name}: max error {err}");
                let mut relu = planes(c_out);
                forward_winograd(
                    simd,
                    &inp,
                    c_in,
                    &u,
                    Some(&b),
                    &mut relu,
                    c_out,
                    Store::Relu,
                );
                let mut masked = planes(c_out);
                let st = Store::Mask(&mask);
                forward_winograd(simd, &inp, c_in, &u, Some(&b), &mut masked, c_out, st);
                for i in 0..got.len() {
                    assert_eq!(relu[i], got[i].max(0.0), "{name} relu at {i}");
                    let m = if mask[i] > 0.0 { got[i] } else { 0.0 };
                    assert_eq!(masked[i], m, "{name} mask at {i}");
                }
                if simd != Simd::Portable {
                    let bits: Vec<u32> = got.iter().map(|x| x.to_bits()).collect();
                    match &fused {
                        None => fused = Some(bits),
                        Some(f) => assert!(*f == bits, "{name} differs from AVX-512"),
                    }
                }
            }
        }
    }

    /// Every FMA level's blocking (AVX-512's 64-pixel rows, AVX2's 16-pixel rows and its
    /// intrinsic weight gradient) gives the bits of the plain one-channel, fused loop: the same
    /// sums in the same order, so a run's results do not depend on the CPU it ran on.
    #[test]
    fn every_simd_level_gives_the_bits_of_the_plain_fused_loop() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let levels: Vec<Simd> = [Simd::Avx512, Simd::Avx2]
            .into_iter()
            .filter(|s| s.supported())
            .collect();
        // Fig. 1's seven layers.
        for (c_in, c_out) in [(3, 16), (16, 8), (8, 4), (4, 4), (4, 8), (8, 16), (16, 3)] {
            let inp = random_planes(c_in, &mut rng);
            let g = random_planes(c_out, &mut rng);
            let w: Vec<f32> = (0..c_out * c_in * 9)
                .map(|_| rng.random_range(-0.5..0.5))
                .collect();
            let b: Vec<f32> = (0..c_out).map(|_| rng.random_range(-0.5..0.5)).collect();
            // The forward pass as each caller stores it: a ReLU layer, the linear output layer,
            // and the input gradient's ReLU mask (no bias).
            let mask = random_planes(c_out, &mut rng);
            let stores = [
                (Store::Relu, Some(&b[..])),
                (Store::Linear, Some(&b[..])),
                (Store::Mask(&mask), None),
            ];
            let want: Vec<Vec<f32>> = stores
                .iter()
                .map(|&(store, bias)| {
                    let mut want = planes(c_out);
                    for co in 0..c_out {
                        fwd_block::<1, 1, XW, { XW + 2 }, true>(
                            &inp, c_in, &w, bias, co, &mut want, store,
                        );
                    }
                    want
                })
                .collect();
            let (mut want_dw, mut want_db) = (vec![0.25f32; w.len()], vec![0.5f32; c_out]);
            for co in 0..c_out {
                wgrad_block::<1, true>(&inp, c_in, &g, co, &mut want_dw);
            }
            weight_grad_impl::<true, 16>(
                &inp,
                c_in,
                &g,
                c_out,
                &mut vec![0.0; w.len()],
                &mut want_db,
            );
            for &simd in &levels {
                let (mut dw, mut db) = (vec![0.25f32; w.len()], vec![0.5f32; c_out]);
                weight_grad(simd, &inp, c_in, &g, c_out, &mut dw, &mut db);
                let name = simd.name();
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                for (k, &(store, bias)) in stores.iter().enumerate() {
                    let mut got = planes(c_out);
                    forward(simd, &inp, c_in, &w, bias, &mut got, c_out, store);
                    assert!(
                        bits(&got) == bits(&want[k]),
                        "{name} forward {c_in}->{c_out}, store {k}"
                    );
                }
                assert!(
                    bits(&dw) == bits(&want_dw),
                    "{name} weight grad {c_in}->{c_out}"
                );
                assert!(
                    bits(&db) == bits(&want_db),
                    "{name} bias grad {c_in}->{c_out}"
                );
            }
        }
    }

    /// The AVX-512 intrinsics copies give the bits of their twins: the Winograd forward pass
    /// ([`winograd::forward_avx512`]) those of the plain loop and of the AVX2 copy for every
    /// store, and the weight gradient ([`wgrad_avx512`]) those of the plain one-channel loop,
    /// for Fig. 1's layers and their input-gradient shapes. Skipped (and says so) on a CPU
    /// without AVX-512.
    #[test]
    fn the_avx512_copies_give_the_bits_of_their_twins() {
        if !Simd::Avx512.supported() {
            eprintln!("skipped: this CPU has no AVX-512, so there is no AVX-512 copy to compare");
            return;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let shapes = [
                (3, 16),
                (16, 8),
                (8, 4),
                (4, 4),
                (4, 8),
                (8, 16),
                (16, 3),
                (8, 3),
                (4, 16),
                (3, 8),
                (16, 16),
                (1, 5),
            ];
            for (c_in, c_out) in shapes {
                let inp = random_planes(c_in, &mut rng);
                let g = random_planes(c_out, &mut rng);
                let w: Vec<f32> = (0..c_out * c_in * 9)
                    .map(|_| rng.random_range(-0.5..0.5))
                    .collect();
                let b: Vec<f32> = (0..c_out).map(|_| rng.random_range(-0.5..0.5)).collect();
                let mut mask = random_planes(c_out, &mut rng);
                // A few exact zeros and negative zeros in the mask, where `> 0` must say no.
                mask[c_out * PLANE / 2] = 0.0;
                mask[c_out * PLANE / 3] = -0.0;
                let u = winograd_weights(&w, c_in, c_out);
                for (k, store) in [Store::Linear, Store::Relu, Store::Mask(&mask)]
                    .into_iter()
                    .enumerate()
                {
                    let bias = (k < 2).then_some(&b[..]);
                    let mut want = planes(c_out);
                    winograd::forward_impl::<true>(&inp, c_in, &u, bias, &mut want, c_out, store);
                    let (mut got, mut avx2) = (planes(c_out), planes(c_out));
                    // SAFETY: `supported` found AVX-512F, AVX2 and FMA.
                    unsafe {
                        winograd::forward_avx512(&inp, c_in, &u, bias, &mut got, c_out, store);
                        winograd::forward_avx2(&inp, c_in, &u, bias, &mut avx2, c_out, store);
                    }
                    assert!(
                        bits(&got) == bits(&want),
                        "Winograd AVX-512 vs plain, {c_in}->{c_out}, store {k}"
                    );
                    assert!(
                        bits(&got) == bits(&avx2),
                        "Winograd AVX-512 vs AVX2, {c_in}->{c_out}, store {k}"
                    );
                }
                let (mut want_dw, mut want_db) = (vec![0.25f32; w.len()], vec![0.5f32; c_out]);
                for co in 0..c_out {
                    wgrad_block::<1, true>(&inp, c_in, &g, co, &mut want_dw);
                }
                bias_grad(&g, c_out, &mut want_db);
                let (mut dw, mut db) = (vec![0.25f32; w.len()], vec![0.5f32; c_out]);
                // SAFETY: as above.
                unsafe { wgrad_avx512::weight_grad(&inp, c_in, &g, c_out, &mut dw, &mut db) };
                assert!(bits(&dw) == bits(&want_dw), "weight grad {c_in}->{c_out}");
                assert!(bits(&db) == bits(&want_db), "bias grad {c_in}->{c_out}");
            }
        }
    }

    /// <∂L/∂in, v> and Σ ∂L/∂w·u against the directional derivatives of L = <g, conv(in, w)>.
    #[test]
    fn gradients_are_the_adjoints_of_the_forward_pass() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let (c_in, c_out) = (5, 3);
        let inp = random_planes(c_in, &mut rng);
        let g = random_planes(c_out, &mut rng);
        let w: Vec<f32> = (0..c_out * c_in * 9)
            .map(|_| rng.random_range(-0.5..0.5))
            .collect();
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
        // L is linear in `in` and in `w`, so the adjoint identities are exact up to rounding.
        let mut gin = planes(c_in);
        let wt = flip_transpose(&w, c_in, c_out);
        forward(
            Simd::Portable,
            &g,
            c_out,
            &wt,
            None,
            &mut gin,
            c_in,
            Store::Linear,
        );
        let v = random_planes(c_in, &mut rng);
        let zero = vec![0.0; c_out];
        let lhs: f64 = dot(&gin, &v);
        let rhs: f64 = dot(&g, &naive(&v, c_in, &w, &zero, c_out));
        assert!(
            (lhs - rhs).abs() < 1e-3 * rhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );

        let mut dw = vec![0.0; w.len()];
        let mut db = vec![0.0; c_out];
        weight_grad(Simd::detect(), &inp, c_in, &g, c_out, &mut dw, &mut db);
        let u: Vec<f32> = (0..w.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let lhs: f64 = dot(&dw, &u);
        let rhs: f64 = dot(&g, &naive(&inp, c_in, &u, &zero, c_out));
        assert!(
            (lhs - rhs).abs() < 1e-3 * rhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
        let ones = vec![0.0; w.len()];
        let bias_dir = vec![1.0; c_out];
        let rhs_b: f64 = dot(&g, &naive(&inp, c_in, &ones, &bias_dir, c_out));
        let lhs_b: f64 = db.iter().map(|&d| d as f64).sum();
        assert!((lhs_b - rhs_b).abs() < 1e-3 * rhs_b.abs().max(1.0));
    }

    #[test]
    fn the_mask_store_is_relus_backward_pass() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let inp = random_planes(2, &mut rng);
        let mask = random_planes(3, &mut rng);
        let w: Vec<f32> = (0..3 * 2 * 9)
            .map(|_| rng.random_range(-0.5..0.5))
            .collect();
        let mut lin = planes(3);
        let mut masked = planes(3);
        forward(
            Simd::detect(),
            &inp,
            2,
            &w,
            None,
            &mut lin,
            3,
            Store::Linear,
        );
        forward(
            Simd::detect(),
            &inp,
            2,
            &w,
            None,
            &mut masked,
            3,
            Store::Mask(&mask),
        );
        for i in 0..lin.len() {
            let want = if mask[i] > 0.0 { lin[i] } else { 0.0 };
            assert_eq!(masked[i], want);
        }
    }
}
