#!/usr/bin/env python3
"""Issue 39's comparison: Deep ICAC's runs beside the standard-library baselines (SB3's SAC and
PPO, `python/baselines/train.py`), per environment step, from the run folders' own files.

    scripts/baselines.py [--out docs/baselines] [--root .]

Every run folder, Rust or Python, has `eval.csv` (a greedy evaluation every 100 training
episodes: episodes, env_steps, success_rate, ...), `held_out.json` (the final policy's mean
action on 200 held-out placements) and its length and wall time (`done.json` for a finished
Rust run, else the last row of `metrics.csv`; `summary.json` for a baseline). Writes:

- `OUT/success.png`: greedy success rate against env steps, mean over each method's seeds (the
  seeds' curves faint), state mode and rgb mode side by side (needs matplotlib: it is in the
  baselines' venv, `python/baselines/README.md`); skipped with a line on stderr without it;
- `OUT/table.md`: per method, the env steps at which each seed's greedy evaluation first reached
  50% and 80% success ("—": not reached), its held-out success at the end, its env steps, and
  its wall-clock hours on the machine that ran it.

A method whose folders are missing is listed as "not run". The figures are read from the files;
nothing is typed in.
"""

import argparse
import csv
import json
import os
import statistics
import sys

# (mode, method, folder pattern with {s}, seeds). Seeds are those of the runs compared: protocol
# v9's test seeds 101-103 in state mode (the baselines ran three of its five), the development
# seeds 1-3 from pixels (the only seeds with pixel runs of protocol v9's config when the baselines
# were fixed), and the pixel protocol's five test seeds (all 15 runs landed on 2026-12-25).
METHODS = [
    ("state", "Deep ICAC (v9)", "docs/reproduce-state-v9/runs/none-d7-s{s}", [101, 102, 103]),
    ("state", "static, D_max 7 (v9)", "docs/reproduce-state-v9/runs/static-d7-s{s}", [101, 102, 103]),
    ("state", "LA, D_max 7 (v9)", "docs/reproduce-state-v9/runs/la-d7-s{s}", [101, 102, 103]),
    ("state", "LA, D_max 1 (v9)", "docs/reproduce-state-v9/runs/la-d1-s{s}", [101, 102, 103]),
    ("state", "SAC (SB3)", "docs/baselines/runs/sac-state-s{s}", [101, 102, 103]),
    ("state", "PPO (SB3)", "docs/baselines/runs/ppo-state-s{s}", [101, 102, 103]),
    ("rgb", "LA, D_max 7 (pixels, x0-v9)", "docs/probes-pixels-v9/runs/x0-v9-la-s{s}", [1, 2, 3]),
    ("rgb", "Deep ICAC (pixels v9)", "docs/reproduce-pixels-v9/runs/none-d7-s{s}", [101, 102, 103, 104, 105]),
    ("rgb", "LA, D_max 7 (pixels v9)", "docs/reproduce-pixels-v9/runs/la-d7-s{s}", [101, 102, 103, 104, 105]),
    ("rgb", "SAC (SB3)", "docs/baselines/runs/sac-rgb-50k-s{s}", [1, 2, 3]),
    ("rgb", "PPO (SB3)", "docs/baselines/runs/ppo-rgb-50k-s{s}", [1, 2, 3]),
    ("rgb", "PPO (SB3), first budget", "docs/baselines/runs/ppo-rgb-s{s}", [1, 2, 3]),
]


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def read_run(folder):
    """The run's greedy curve [(env_steps, success)], held-out success, env steps and wall s;
    None if the folder has no eval.csv yet."""
    ev = os.path.join(folder, "eval.csv")
    if not os.path.exists(ev):
        return None
    curve = [(int(r["env_steps"]), float(r["success_rate"])) for r in rows(ev)]
    held = None
    if os.path.exists(os.path.join(folder, "held_out.json")):
        with open(os.path.join(folder, "held_out.json")) as f:
            held = json.load(f)["success_rate"]
    for name in ("summary.json", "done.json"):
        p = os.path.join(folder, name)
        if os.path.exists(p):
            with open(p) as f:
                d = json.load(f)
            return curve, held, d["env_steps"], d["wall_s"], True
    # A run without done.json (a probe of `scripts/probe.sh`, or one still running): finished if
    # its metrics reach its config's episodes. Its env steps count the other worlds' unfinished
    # episodes too, as the last evaluation's do.
    m = rows(os.path.join(folder, "metrics.csv"))
    steps = max([sum(int(r["steps"]) for r in m)] + [s for s, _ in curve])
    target = None
    with open(os.path.join(folder, "config.toml")) as f:
        for line in f:
            if line.startswith("episodes = "):
                target = int(line.split("=")[1])
                break
    finished = target is not None and len(m) >= target
    return curve, held, steps, float(m[-1]["wall_s"]), finished


def first_reaching(curve, level):
    return next((s for s, v in curve if v >= level), None)


def fmt_steps(s):
    return "—" if s is None else f"{s:,}"


def step_mean(curves, grid):
    """Mean over runs of each run's last evaluation at or before each grid point (0 before its
    first). The grid ends where the shortest run ends: past it the mean would be over the runs
    still going, which are the ones that have not yet grasped (a run's episodes are its unit, so
    a run that grasps early ends early)."""
    return [
        statistics.mean(([v for s, v in c if s <= g] or [0.0])[-1] for c in curves)
        for g in grid
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="docs/baselines")
    ap.add_argument("--root", default=".")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    found = {}
    lines = [
        "| mode | method | seeds | env steps to 50% (greedy) | to 80% | held-out success at the end | env steps | wall-clock h |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for mode, method, pattern, seeds in METHODS:
        runs = {}
        for s in seeds:
            r = read_run(os.path.join(a.root, pattern.format(s=s)))
            if r is not None:
                runs[s] = r
        found[(mode, method)] = runs
        if not runs:
            lines.append(f"| {mode} | {method} | {', '.join(map(str, seeds))} | not run | | | | |")
            continue
        ss = sorted(runs)
        col = lambda f: ", ".join(f(runs[s]) for s in ss)
        pct = lambda h: "—" if h is None else f"{100 * h:.1f}%"
        part = lambda r: "" if r[4] else " (running)"
        lines.append(
            f"| {mode} | {method} | {', '.join(map(str, ss))} "
            f"| {col(lambda r: fmt_steps(first_reaching(r[0], 0.5)))} "
            f"| {col(lambda r: fmt_steps(first_reaching(r[0], 0.8)))} "
            f"| {col(lambda r: pct(r[1]))} "
            f"| {col(lambda r: f'{r[2]:,}' + part(r))} "
            f"| {col(lambda r: f'{r[3] / 3600:.2f}')} |"
        )
    with open(os.path.join(a.out, "table.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("baselines: no matplotlib here; success.png not drawn", file=sys.stderr)
        return
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    for ax, mode in zip(axes, ("state", "rgb")):
        for i, (m_mode, method, _, _) in enumerate(METHODS):
            runs = found[(m_mode, method)]
            if m_mode != mode or not runs:
                continue
            color = f"C{i % 10}"
            curves = [r[0] for r in runs.values()]
            for c in curves:
                ax.plot([s for s, _ in c], [v for _, v in c], color=color, alpha=0.3, lw=0.8)
            top = min(c[-1][0] for c in curves if c)
            grid = list(range(0, top + 1, max(1, top // 200)))
            ax.plot(grid, step_mean(curves, grid), color=color, lw=2,
                    label=f"{method} ({len(runs)} seeds)")
        if mode == "state":
            ax.set_xscale("symlog", linthresh=10_000)
        ax.set_title(f"{mode}: greedy success every 100 episodes (thick: mean to the shortest run's end)",
                     fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(a.out, "success.png"), dpi=110)
    print(f"baselines: wrote {a.out}/table.md and {a.out}/success.png")


if __name__ == "__main__":
    main()
