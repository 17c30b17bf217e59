#!/usr/bin/env python3
"""The Eq. 5 update of lagrasp's CPU learner, written in JAX and compiled by XLA for the CPU.

A peer for `lagrasp bench learner` (its `learner-ae` line): the same networks, losses, Adam step
and Polyak step as `src/agent/cpu_learner.rs` (`CpuLearner::pixel_update` followed by
`update_target`, which is what the bench times), at batch 64 on 64x32 RGB u8 frames, one jitted
function per update. See python/peers/README.md for how to install and run it beside the bench.

    JAX_PLATFORMS=cpu python python/peers/eq5_jax.py [--seconds 5] [--threads N] [--json]
    JAX_PLATFORMS=cpu python python/peers/eq5_jax.py --check

Standalone: it needs only jax (and the numpy jax installs), not the lagrasp package.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

# ---- The update's constants, each from the Rust source it mirrors.

# src/render/mod.rs: FRAME_W = 64, FRAME_H = 32, FRAME_LEN = 3·64·32; frames are u8 [3, 32, 64].
H, W, C = 32, 64, 3
FRAME_LEN = C * H * W
# src/agent/nets.rs: LATENT = 16, HEAD_HIDDEN = 20; BOTTLENECK_CH = 4 (cpu_learner.rs: BOT).
LATENT, HEAD_HIDDEN, BOT = 16, 20, 4
# src/main.rs: `bench learner` calls bench::learner(.., 64, ..); src/config.rs: batch 64.
BATCH = 64
# src/agent/cacla.rs, CaclaConfig::default() (what bench::learner uses).
GAMMA = 0.99
TAU = 1e-3
LR_CRITIC = 1e-3
LAMBDA_REC = 0.1
LAMBDA_CRITIC = 1.0
ADAM_EPS = 1e-5
REC_PER_FRAME = 1.0  # rec_reduction = Sum: ‖g(φ) − s‖² summed over a frame's 6144 values
# src/agent/cpu_learner.rs: BETA1, BETA2 (burn 0.22's Adam, no weight decay).
BETA1, BETA2 = 0.9, 0.999
# src/bench.rs, bench::learner: every row r = 0.5, not terminal, weight 1; s′ is s.
BENCH_R, BENCH_WEIGHT = 0.5, 1.0
# src/bench.rs: LEARNER_WINDOWS.
WINDOWS = 5

# The 22 tensors of (f, g, V) in burn's visit order and layout (cpu_learner.rs, NET_SIZES and
# `mod t`): conv weights [c_out, c_in, 3, 3], dense weights [d_in, d_out].
NET_SHAPES = [
    ("e1.w", (16, C, 3, 3)),
    ("e1.b", (16,)),
    ("e2.w", (8, 16, 3, 3)),
    ("e2.b", (8,)),
    ("e3.w", (BOT, 8, 3, 3)),
    ("e3.b", (BOT,)),
    ("ef.w", (BOT * H * W, LATENT)),
    ("ef.b", (LATENT,)),
    ("df.w", (LATENT, BOT * H * W)),
    ("df.b", (BOT * H * W,)),
    ("d1.w", (4, BOT, 3, 3)),
    ("d1.b", (4,)),
    ("d2.w", (8, 4, 3, 3)),
    ("d2.b", (8,)),
    ("d3.w", (16, 8, 3, 3)),
    ("d3.b", (16,)),
    ("d4.w", (C, 16, 3, 3)),
    ("d4.b", (C,)),
    ("v1.w", (LATENT, HEAD_HIDDEN)),
    ("v1.b", (HEAD_HIDDEN,)),
    ("v2.w", (HEAD_HIDDEN, 1)),
    ("v2.b", (1,)),
]
# NET_OFF[22] of cpu_learner.rs, from its NET_SIZES formulas.
RUST_NET_PARAMS = (
    16 * 3 * 9 + 16 + 8 * 16 * 9 + 8 + BOT * 8 * 9 + BOT
    + BOT * H * W * LATENT + LATENT + LATENT * BOT * H * W + BOT * H * W
    + 4 * BOT * 9 + 4 + 8 * 4 * 9 + 8 + 16 * 8 * 9 + 16 + 3 * 16 * 9 + 3
    + LATENT * HEAD_HIDDEN + HEAD_HIDDEN + HEAD_HIDDEN + 1
)


def parse_args(argv=None):
    p = argparse.ArgumentParser(
        description="Time (or check) the Eq. 5 update of lagrasp's CPU learner in JAX/XLA on the CPU."
    )
    p.add_argument("--seconds", type=float, default=5.0,
                   help="steady-state timing, split into 5 equal windows (default 5, as the bench)")
    p.add_argument("--threads", type=int, default=0,
                   help="pin the process to the first N CPUs it may run on before JAX starts "
                        "(what `taskset` does; XLA sizes its thread pools from them); N = 1 also "
                        "sets --xla_cpu_multi_thread_eigen=false. 0 (default): all it may run on")
    p.add_argument("--batch", type=int, default=BATCH, help="minibatch size (default 64, the bench's)")
    p.add_argument("--layout", choices=["nchw", "nhwc"], default="nchw",
                   help="activation layout handed to XLA: nchw (burn's and the Rust learner's, the "
                        "default) or nhwc; the same function either way")
    p.add_argument("--warmup", type=int, default=3, help="updates after compiling, before timing")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and the frames")
    p.add_argument("--frames", metavar="FILE.npy",
                   help="u8 frames [N >= batch, 3, 32, 64] to use as s and s′ (the bench uses "
                        "rendered frames; XLA's time does not depend on the values). Default: "
                        "seeded synthetic frames")
    p.add_argument("--json", action="store_true",
                   help="print one JSON line on stdout (the window lines go to stderr)")
    p.add_argument("--check", action="store_true",
                   help="no timing: run --check-steps updates on a fixed synthetic batch and print "
                        "the loss terms (finite, falling); exits 1 if they are not")
    p.add_argument("--check-steps", type=int, default=20)
    return p.parse_args(argv)


def pin_threads(n: int) -> int:
    """Restricts the process to the first `n` CPUs of its affinity (0: leave it); returns the
    number it may run on. Must run before jax is imported: XLA:CPU sizes its thread pools from
    the CPUs the process may be scheduled on."""
    allowed = sorted(os.sched_getaffinity(0))
    if n > 0:
        if n > len(allowed):
            sys.exit(f"--threads {n}: this process may run on {len(allowed)} CPUs only ({allowed})")
        os.sched_setaffinity(0, allowed[:n])
        if n == 1:
            flags = os.environ.get("XLA_FLAGS", "")
            if "xla_cpu_multi_thread_eigen" not in flags:
                os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
    return len(os.sched_getaffinity(0))


ARGS = parse_args()
THREADS = pin_threads(ARGS.threads)
if os.environ.get("JAX_PLATFORMS", "cpu") != "cpu":
    print(f"eq5_jax: JAX_PLATFORMS={os.environ['JAX_PLATFORMS']} overridden to cpu", file=sys.stderr)
os.environ["JAX_PLATFORMS"] = "cpu"

import numpy as np  # noqa: E402
import jax  # noqa: E402
import jaxlib  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

F32 = jnp.float32


# ---- Initial weights: burn 0.22's defaults (burn-nn initializer.rs, Conv2dConfig/LinearConfig:
# KaimingUniform, gain 1/√3, fan in), i.e. U(−1/√fan_in, 1/√fan_in) for weights and biases,
# fan_in = c_in·9 for a conv, d_in for a dense layer. Drawn here by numpy, so the same law as
# `burn_learner::initial_networks` but not the same values.

def initial_networks(seed: int):
    rng = np.random.default_rng(seed)
    net = []
    for i in range(0, len(NET_SHAPES), 2):
        (_, ws), (_, bs) = NET_SHAPES[i], NET_SHAPES[i + 1]
        fan_in = ws[1] * 9 if len(ws) == 4 else ws[0]
        a = 1.0 / math.sqrt(fan_in)
        net.append(rng.uniform(-a, a, ws).astype(np.float32))
        net.append(rng.uniform(-a, a, bs).astype(np.float32))
    return net


# ---- The networks (src/agent/nets.rs, Fig. 1; cpu_learner.rs computes the same functions).

def make_nets(layout: str):
    if layout == "nchw":
        dn, cax = ("NCHW", "OIHW", "NCHW"), 1
    else:
        dn, cax = ("NHWC", "OIHW", "NHWC"), 3

    def conv(x, w, b):
        # 3x3, stride 1, zero-padded "same" (PaddingConfig2d::Explicit(1, 1, 1, 1)); a
        # cross-correlation, as burn's Conv2d and conv.rs's `forward` compute it.
        y = lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn)
        shape = [1, 1, 1, 1]
        shape[cax] = b.shape[0]
        return y + b.reshape(shape)

    def to_layout(x_nchw):
        return x_nchw if layout == "nchw" else jnp.transpose(x_nchw, (0, 2, 3, 1))

    def to_nchw(x):
        return x if layout == "nchw" else jnp.transpose(x, (0, 3, 1, 2))

    def encoder(p, x):
        """f: x [N, 3, 32, 64] (in `layout`) → φ [N, 16]."""
        h = jax.nn.relu(conv(x, p[0], p[1]))      # e1: 3 → 16
        h = jax.nn.relu(conv(h, p[2], p[3]))      # e2: 16 → 8
        h = jax.nn.relu(conv(h, p[4], p[5]))      # e3: 8 → 4
        h = to_nchw(h).reshape(h.shape[0], BOT * H * W)  # flattened as burn reshapes [4, 32, 64]
        return jax.nn.relu(h @ p[6] + p[7])       # ef: 8192 → 16, ReLU

    def decoder(p, phi):
        """g: φ [N, 16] → reconstruction [N, 3, 32, 64] (in `layout`), sigmoid."""
        d = jax.nn.relu(phi @ p[8] + p[9])        # df: 16 → 8192, ReLU
        d = to_layout(d.reshape(phi.shape[0], BOT, H, W))
        d = jax.nn.relu(conv(d, p[10], p[11]))    # d1: 4 → 4
        d = jax.nn.relu(conv(d, p[12], p[13]))    # d2: 4 → 8
        d = jax.nn.relu(conv(d, p[14], p[15]))    # d3: 8 → 16
        return jax.nn.sigmoid(conv(d, p[16], p[17]))  # d4: 16 → 3, sigmoid

    def critic(p, phi):
        """V: φ → dense 20 (ReLU) → 1 (linear)."""
        h = jax.nn.relu(phi @ p[18] + p[19])
        return (h @ p[20] + p[21])[:, 0]

    return encoder, decoder, critic, to_layout


def make_update(layout: str):
    encoder, decoder, critic, to_layout = make_nets(layout)

    def frames(u8):
        # u8 → [0, 1] as cpu_learner.rs's `encoder_convs` (s as f32 · (1/255)).
        return to_layout(u8.astype(F32) * F32(1.0 / 255.0))

    def loss_fn(net, target, s, s_next, r, terminal, weight):
        # y = r + γ(1 − terminal)·V′(f′(s′)), from the target copy (cpu_learner.rs `td_target`).
        v_next = critic(target, encoder(target, frames(s_next)))
        y = lax.stop_gradient(r + GAMMA * (1.0 - terminal) * v_next)
        x = frames(s)
        phi = encoder(net, x)
        rec = decoder(net, phi)
        delta = y - critic(net, phi)
        n = s.shape[0]
        # L_critic = mean(w·δ²); L_rec = Σ (g(φ) − s)² / (B·k), k = 1 for rec_reduction = sum
        # (burn_learner.rs `pixel_update`; cpu_learner.rs `Coef`).
        l_critic = jnp.mean(weight * delta * delta)
        l_rec = jnp.sum((rec - x) ** 2) / (n * REC_PER_FRAME)
        loss = LAMBDA_REC * l_rec + LAMBDA_CRITIC * l_critic
        return loss, (l_rec, l_critic, delta)

    def update(state, s, s_next, r, terminal, weight):
        net, target, m, v, step = state
        (loss, (l_rec, l_critic, delta)), g = jax.value_and_grad(loss_fn, has_aux=True)(
            net, target, s, s_next, r, terminal, weight
        )
        # Adam as cpu_learner.rs `Adam::step` (burn 0.22): one step count for the 22 tensors
        # (Eq. 5 steps them all), θ ← θ − lr·m·√(1−β2^t)/(1−β1^t) / (√v + ε·√(1−β2^t)).
        t = (step + 1).astype(F32)
        bc2 = jnp.sqrt(1.0 - F32(BETA2) ** t)
        factor = bc2 / (1.0 - F32(BETA1) ** t)
        e = F32(ADAM_EPS) * bc2
        m = [mi * BETA1 + gi * (1.0 - BETA1) for mi, gi in zip(m, g)]
        v = [vi * BETA2 + gi * gi * (1.0 - BETA2) for vi, gi in zip(v, g)]
        net = [p - LR_CRITIC * (mi * factor / (jnp.sqrt(vi) + e)) for p, mi, vi in zip(net, m, v)]
        # Then `update_target` (bench::learner times it with each update): θ′ ← θ′(1−τ) + θτ,
        # the whole copy (f′, g′, V′), from the stepped θ.
        target = [tp * (1.0 - TAU) + p * TAU for tp, p in zip(target, net)]
        return (net, target, m, v, step + 1), (loss, l_rec, l_critic, delta)

    # The state's buffers are donated: XLA may update them in place, as the Rust learner does.
    return jax.jit(update, donate_argnums=(0,))


def initial_state(seed: int):
    net = [jnp.asarray(a) for a in initial_networks(seed)]
    target = [jnp.array(a, copy=True) for a in net]  # burn: target = net.valid(), a copy
    zeros = [jnp.zeros_like(a) for a in net]
    return (net, target, zeros, [jnp.zeros_like(a) for a in net], jnp.int32(0))


def synthetic_frames(n: int, seed: int) -> np.ndarray:
    """Seeded u8 frames [n, 3, 32, 64] with some structure (a colour gradient, a floor band and
    a bright block at a random place), so that --check has something to reconstruct."""
    rng = np.random.default_rng(seed + 1)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = np.empty((n, C, H, W), np.float32)
    for i in range(n):
        base = rng.uniform(0.1, 0.6, C)
        slope = rng.uniform(-0.3, 0.3, (C, 2))
        img = base[:, None, None] + slope[:, 0, None, None] * yy / H + slope[:, 1, None, None] * xx / W
        img[:, H * 2 // 3:, :] = rng.uniform(0.2, 0.4, C)[:, None, None]
        y0, x0 = rng.integers(0, H - 8), rng.integers(0, W - 6)
        img[:, y0:y0 + 8, x0:x0 + 6] = rng.uniform(0.6, 1.0, C)[:, None, None]
        out[i] = img
    return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def load_frames(path: str, batch: int) -> np.ndarray:
    f = np.load(path)
    if f.dtype != np.uint8 or f.ndim != 4 or f.shape[1:] != (C, H, W) or f.shape[0] < batch:
        sys.exit(f"{path}: need u8 frames [N >= {batch}, 3, 32, 64], got {f.dtype} {f.shape}")
    return np.ascontiguousarray(f[:batch])


def batch_arrays(frames: np.ndarray, batch: int):
    s = jnp.asarray(frames)
    r = jnp.full((batch,), BENCH_R, F32)
    terminal = jnp.zeros((batch,), F32)
    weight = jnp.full((batch,), BENCH_WEIGHT, F32)
    return s, r, terminal, weight


def host_stats(out):
    """What `pixel_update` hands back each time (the losses and δ of every row, read on the
    host): fetching them is the per-update synchronisation the Rust update also has."""
    loss, l_rec, l_critic, delta = jax.device_get(out)
    return float(loss), float(l_rec), float(l_critic), np.asarray(delta)


def check(args) -> int:
    n_params = sum(int(np.prod(s)) for _, s in NET_SHAPES)
    print(f"parameters of (f, g, V): {n_params} (cpu_learner.rs NET_OFF[22]: {RUST_NET_PARAMS})")
    if n_params != RUST_NET_PARAMS:
        print("FAIL: the parameter count differs from the Rust layout")
        return 1
    update = make_update(args.layout)
    state = initial_state(args.seed)
    net0 = [np.asarray(a) for a in state[0]]
    frames = load_frames(args.frames, args.batch) if args.frames else synthetic_frames(args.batch, args.seed)
    # A fixed batch with distinct s and s′ and a spread of rewards, terminals and weights.
    rng = np.random.default_rng(args.seed + 2)
    s = jnp.asarray(frames)
    s_next = jnp.asarray(np.roll(frames, 1, axis=0))
    r = jnp.asarray(rng.uniform(-1.0, 1.0, args.batch).astype(np.float32))
    terminal = jnp.asarray((rng.uniform(size=args.batch) < 0.1).astype(np.float32))
    weight = jnp.asarray(rng.uniform(0.5, 1.0, args.batch).astype(np.float32))
    print(f"{'step':>4} {'loss':>12} {'L_rec':>12} {'L_critic':>12} {'mean|δ|':>10}")
    first = last = None
    ok = True
    for k in range(args.check_steps):
        state, out = update(state, s, s_next, r, terminal, weight)
        loss, l_rec, l_critic, delta = host_stats(out)
        if k == 0:
            # Adam's first step moves each parameter with a gradient by ~lr against its sign
            # (cpu_learner.rs test `adam_follows_burns_formula`).
            moved = np.concatenate([np.abs(np.asarray(a) - b).ravel() for a, b in zip(state[0], net0)])
            moved = moved[moved > 0]
            print(f"after step 1: {moved.size} of {n_params} parameters moved, by "
                  f"{moved.min():.3g}..{moved.max():.3g} (lr {LR_CRITIC:g}), median {np.median(moved):.3g}")
            if moved.size == 0 or moved.max() > LR_CRITIC * 1.01:
                print("FAIL: Adam's first step is not ~lr per parameter")
                ok = False
        finite = all(math.isfinite(x) for x in (loss, l_rec, l_critic)) and np.all(np.isfinite(delta))
        ok &= bool(finite)
        print(f"{k:>4} {loss:>12.4f} {l_rec:>12.4f} {l_critic:>12.6f} {np.mean(np.abs(delta)):>10.5f}")
        first = first if first is not None else (loss, l_rec, l_critic)
        last = (loss, l_rec, l_critic)
    # The losses printed are those before each step (as UpdateStats reports them).
    print(f"loss {first[0]:.4f} -> {last[0]:.4f}, L_rec {first[1]:.4f} -> {last[1]:.4f}, "
          f"L_critic {first[2]:.6f} -> {last[2]:.6f}")
    if not ok:
        print("FAIL: a loss or δ is not finite")
        return 1
    if not last[0] < first[0]:
        print("FAIL: the loss did not fall")
        return 1
    print("ok: finite, and the loss falls")
    return 0


def bench(args) -> int:
    update = make_update(args.layout)
    state = initial_state(args.seed)
    frames = load_frames(args.frames, args.batch) if args.frames else synthetic_frames(args.batch, args.seed)
    s, r, terminal, weight = batch_arrays(frames, args.batch)
    log = sys.stderr if args.json else sys.stdout

    t0 = time.perf_counter()
    state, out = update(state, s, s, r, terminal, weight)  # compile and the first update
    host_stats(out)
    compile_s = time.perf_counter() - t0
    for _ in range(args.warmup):
        state, out = update(state, s, s, r, terminal, weight)
        host_stats(out)

    # As bench::learner: WINDOWS equal windows of wall time, each at least one update; the mean
    # over all of them and the fastest window's ms per update.
    windows = []
    n = 0
    c0, t0 = time.process_time(), time.perf_counter()
    for w in range(1, WINDOWS + 1):
        n0, tw = n, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds * w / WINDOWS or n == n0:
            state, out = update(state, s, s, r, terminal, weight)
            loss = host_stats(out)[0]
            n += 1
        windows.append((time.perf_counter() - tw) / (n - n0) * 1e3)
        print(f"window {w}: {windows[-1]:.1f} ms per update ({n - n0} updates)", file=log)
    secs = time.perf_counter() - t0
    cpu_util = (time.process_time() - c0) / secs
    if not math.isfinite(loss):
        print(f"eq5_jax: the loss is {loss}: diverged", file=sys.stderr)
        return 1
    line = {
        "name": "jax-eq5",
        "batch": args.batch,
        "ms_per_update": secs / n * 1e3,
        "fastest_window_ms": min(windows),
        "ms_per_update_windows": windows,
        "updates": n,
        "threads": THREADS,
        "cpu_util": cpu_util,
        "layout": args.layout,
        "compile_s": compile_s,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    if args.json:
        print(json.dumps(line))
    else:
        print(f"jax-eq5: {line['ms_per_update']:.1f} ms per update (fastest window "
              f"{line['fastest_window_ms']:.1f}), batch {args.batch}, {THREADS} CPUs, "
              f"{cpu_util:.2f} cores busy, jax {jax.__version__}, compile {compile_s:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(check(ARGS) if ARGS.check else bench(ARGS))
