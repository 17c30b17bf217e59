#!/usr/bin/env python3
"""What a pixel run loses against the state run of the same seed and config (issue 37, part 2):
side by side at the episodes both have run, from their own files, and the critic of each on the
scripted oracle's path.

    scripts/pixels_vs_state.py PIXEL_RUN STATE_RUN [--episodes 200] [--bin target/release/lagrasp]

Per run: episodes, learning speed (mean r_ext per episode) and the last 100 episodes' success
and topple shares over the first N episodes both have (N = the shorter run), the last greedy
evaluation at or before N (eval.csv), φ's live units (losses.csv: at the end and the least
after the encoder's first updates; the state run's φ has no units to die), the ITM's nodes at
N, and the critic on the oracle's path: `lagrasp eval --policy scripted --critic RUN --trace`
on `--episodes` placements of the evaluation seed, V(φ_t) against the discounted return the
oracle's episode then earns (G_t = γ^(L − 1 − t)·R for its outcome R at its last step L − 1,
γ = 0.99; the critic's own reward adds the centred r_int, which averages about 0): the mean of V − G, the mean |V − G|
and their correlation. The critic read is the run's last checkpoint. Standard library only.
"""

import argparse
import csv
import os
import statistics
import subprocess
import tempfile

GAMMA = 0.99


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def oracle_path(binary, run, episodes, scene):
    with tempfile.TemporaryDirectory() as tmp:
        trace = os.path.join(tmp, "trace.csv")
        subprocess.run(
            [binary, "eval", "--scene", scene, "--policy", "scripted", "--episodes", str(episodes),
             "--seed", "7", "--device", "cpu", "--trace", trace, "--critic", run, "--json"],
            check=True, capture_output=True)
        t = rows(trace)
    by_episode = {}
    for r in t:
        by_episode.setdefault((r["env"], r["episode"]), []).append(r)
    vs, gs = [], []
    for steps in by_episode.values():
        steps.sort(key=lambda r: int(r["step"]))
        # The trace's ext_return is the episode's outcome on every row (+10, −10 or 0), earned at
        # its last step: G_t = γ^(L − 1 − t)·R.
        r_end, length = float(steps[-1]["ext_return"]), len(steps)
        returns = [r_end * GAMMA ** (length - 1 - t) for t in range(length)]
        vs += [float(r["value"]) for r in steps]
        gs += returns
    err = [v - g for v, g in zip(vs, gs)]
    corr = statistics.correlation(vs, gs) if len(set(vs)) > 1 and len(set(gs)) > 1 else None
    return statistics.mean(err), statistics.mean(abs(e) for e in err), corr, len(vs)


def summary(run, n, binary, episodes, scene):
    m = rows(os.path.join(run, "metrics.csv"))
    m.sort(key=lambda r: int(r["episode"]))
    m = m[:n]
    ext = [float(r["ext_return"]) for r in m]
    last = m[-100:]
    ev = [r for r in rows(os.path.join(run, "eval.csv")) if int(r["episodes"]) <= n]
    losses = rows(os.path.join(run, "losses.csv"))
    # latent_live is the share of φ's 16 units alive.
    live = [round(16 * float(r["latent_live"])) for r in losses if r.get("latent_live") not in (None, "")]
    pixels = "observation = \"pixels\"" in open(os.path.join(run, "config.toml")).read()
    out = {
        "episodes": len(m),
        "learning speed": f"{statistics.mean(ext):.3f}",
        "last 100: success, topple": f"{statistics.mean(float(r['success']) for r in last):.0%}, "
                                     f"{statistics.mean(float(r['toppled']) for r in last):.0%}",
        "last greedy evaluation": f"{float(ev[-1]['success_rate']):.0%} at {ev[-1]['episodes']}"
        if ev else "—",
        "live φ units: end, least": f"{live[-1]}, {min(live)}" if pixels and live else "— (the state)",
        "ITM nodes": m[-1]["itm_nodes"],
    }
    bias, mae, corr, k = oracle_path(binary, run, episodes, scene)
    out[f"V on the oracle's path ({k} steps): mean V − G, mean |V − G|, corr"] = (
        f"{bias:+.2f}, {mae:.2f}, {corr:.2f}" if corr is not None else f"{bias:+.2f}, {mae:.2f}, —")
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pixel_run")
    ap.add_argument("state_run")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--bin", default="target/release/lagrasp")
    ap.add_argument("--scene", default="scenes/nico_grasp_calibrated.toml")
    a = ap.parse_args()
    count = lambda r: len(rows(os.path.join(r, "metrics.csv")))
    n = min(count(a.pixel_run), count(a.state_run))
    p = summary(a.pixel_run, n, a.bin, a.episodes, a.scene)
    s = summary(a.state_run, n, a.bin, a.episodes, a.scene)
    print(f"| | {a.pixel_run} | {a.state_run} |")
    print("|---|---|---|")
    for k in p:
        print(f"| {k} | {p[k]} | {s[k]} |")


if __name__ == "__main__":
    main()
