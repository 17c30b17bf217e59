"""Env steps/s from Python (GraspVectorEnv) beside the Rust figures, measured in one run.

    python python/bench.py [--envs 64] [--threads 1,2] [--seconds 5] [--rounds 3]

For each thread count it alternates, `--rounds` times: `lagrasp bench physics` (VecEnv::step
only: physics and auto-reset, no frames), `lagrasp bench env` (PixelVecEnv::step: the same plus
every frame rendered on the CPU, which is what GraspVectorEnv.step computes) and GraspVectorEnv
itself under uniform random actions (the bench's policy too). It prints one JSON line per
measurement, then the medians and the ratios python/physics and python/env. Not a test: this
machine is shared and noisy; compare figures from one run only.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

from lagrasp import GraspVectorEnv

ROOT = Path(__file__).resolve().parents[1]


def rust(binary: str, what: str, envs: int, threads: int, seconds: float) -> float:
    out = subprocess.run(
        [binary, "bench", what, "--envs", str(envs), "--threads", str(threads), "--seconds",
         str(seconds), "--json"],
        check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])["per_s"]


def python(envs: int, threads: int, seconds: float) -> float:
    env = GraspVectorEnv(envs, seed=1, device="cpu", threads=threads)
    env.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        env.step(rng.uniform(-1, 1, (envs, 2)).astype(np.float32))
    steps, stepping, t0 = 0, 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or steps == 0:
        a = rng.uniform(-1, 1, (envs, 2)).astype(np.float32)
        ts = time.perf_counter()
        env.step(a)
        stepping += time.perf_counter() - ts
        steps += envs
    return steps / stepping


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--bin", default=os.environ.get("LAGRASP_BIN", str(ROOT / "target/release/lagrasp")))
    args = ap.parse_args()
    for threads in [int(t) for t in args.threads.split(",")]:
        runs: dict[str, list[float]] = {"physics": [], "env": [], "python": []}
        for r in range(args.rounds):
            runs["physics"].append(rust(args.bin, "physics", args.envs, threads, args.seconds))
            runs["env"].append(rust(args.bin, "env", args.envs, threads, args.seconds))
            runs["python"].append(python(args.envs, threads, args.seconds))
            for k, v in runs.items():
                print(json.dumps({"round": r, "name": k, "envs": args.envs, "threads": threads,
                                  "per_s": round(v[-1], 1)}))
        med = {k: statistics.median(v) for k, v in runs.items()}
        print(json.dumps({
            "envs": args.envs, "threads": threads,
            "median_per_s": {k: round(v, 1) for k, v in med.items()},
            "python_over_physics": round(med["python"] / med["physics"], 3),
            "python_over_env": round(med["python"] / med["env"], 3),
        }))


if __name__ == "__main__":
    main()
