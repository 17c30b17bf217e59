#!/usr/bin/env python3
"""The paper's claims checked on a reproduce folder's finished runs (protocol v8, "Figures and
tests": LA > static > Deep ICAC in learning speed; LA near-optimal before 6K episodes; static
below Deep ICAC over half the learning; Fig. 5's order by D_max: 1 > none, 2 > 1, 7 > 2,
10 ≈ 7, and why large D_max changes nothing: rollouts stop before it).

    scripts/claims.py docs/reproduce-state-v9 [--optimal 5.95] [--window 250]

Reads each run's metrics.csv (runs/<variant>-d<D>-s<seed>/, finished ones: done.json), prints
Markdown tables. Standard library only. "Near-optimal" is the protocol's: a mean extrinsic return
of at least 80% of the σ = 0.35 oracle's (5.95 on nico_grasp_calibrated: `lagrasp eval --scene
scenes/nico_grasp_calibrated.toml --policy scripted --noise 0.35 --episodes 600 --json`).
"""

import argparse
import csv
import math
import os
import re
import statistics


def load(folder):
    runs = {}
    base = os.path.join(folder, "runs")
    for name in sorted(os.listdir(base)):
        m = re.fullmatch(r"(none|static|la)-d(\d+)-s(\d+)", name)
        d = os.path.join(base, name)
        if not m or not os.path.exists(os.path.join(d, "done.json")):
            continue
        with open(os.path.join(d, "metrics.csv")) as f:
            rows = list(csv.DictReader(f))
        rows.sort(key=lambda r: int(r["episode"]))
        runs[(m[1], int(m[2]), int(m[3]))] = rows
    return runs


def moving(xs, k):
    out, s = [], 0.0
    for i, x in enumerate(xs):
        s += x
        if i >= k:
            s -= xs[i - k]
        out.append(s / min(i + 1, k))
    return out


def paired_t(a, b):
    d = [x - y for x, y in zip(a, b)]
    if len(d) < 2:
        return None
    sd = statistics.stdev(d)
    return None if sd == 0 else statistics.mean(d) / (sd / math.sqrt(len(d)))


def fmt(x, p=3):
    return "—" if x is None else f"{x:.{p}f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--optimal", type=float, default=5.95)
    ap.add_argument("--window", type=int, default=250)
    ap.add_argument("--by", type=int, default=6000)
    a = ap.parse_args()
    goal = 0.8 * a.optimal
    runs = load(a.folder)
    d_table = max((d for (v, d, s) in runs if v == "static"), default=7)

    print(f"## Per run: near-optimal (mean r_ext ≥ {goal:.2f}) by episode {a.by}\n")
    print(f"| run | learning speed | convergence | first episode the {a.window}-episode mean "
          f"reaches {goal:.2f} | mean over episodes {a.by - 100}-{a.by} | rollout depth: mean, "
          "share reaching D_max |")
    print("|---|---|---|---|---|---|")
    for (v, d, s), rows in sorted(runs.items()):
        r = [float(x["ext_return"]) for x in rows]
        ma = moving(r, a.window)
        first = next((i + 1 for i, x in enumerate(ma) if i + 1 >= a.window and x >= goal), None)
        upto = r[a.by - 100:a.by] if len(r) >= a.by else []
        roll = sum(float(x["rollouts"]) for x in rows)
        depth = sum(float(x["imagined"]) for x in rows) / roll if roll else None
        capped = sum(float(x["capped_rollouts"]) for x in rows) / roll if roll else None
        print(f"| {v}-d{d}-s{s} | {fmt(statistics.mean(r))} | {fmt(statistics.mean(r[-100:]))} "
              f"| {first if first else 'never'} | {fmt(statistics.mean(upto)) if upto else '—'} "
              f"| {fmt(depth, 2)}, {fmt(capped * 100 if capped is not None else None, 0)}% |")

    def by_seed(v, d):
        return {s: rows for (vv, dd, s), rows in runs.items() if vv == v and dd == d}

    def speed(rows):
        return statistics.mean(float(x["ext_return"]) for x in rows)

    def conv(rows):
        return statistics.mean(float(x["ext_return"]) for x in rows[-100:])

    groups = [("none", d_table, "Deep ICAC")] + [
        ("la", d, f"LA, D_max {d}")
        for d in sorted({d for (v, d, s) in runs if v == "la"})
    ]
    print("\n## Fig. 5's order: each step against the one before, paired over the seeds both ran\n")
    print("| claim | seeds | learning speed: means, paired t | convergence: means, paired t |")
    print("|---|---|---|---|")
    for (v1, d1, n1), (v0, d0, n0) in zip(groups[1:], groups[:-1]):
        hi, lo = by_seed(v1, d1), by_seed(v0, d0)
        seeds = sorted(set(hi) & set(lo))
        if not seeds:
            continue
        sa, sb = [speed(hi[s]) for s in seeds], [speed(lo[s]) for s in seeds]
        ca, cb = [conv(hi[s]) for s in seeds], [conv(lo[s]) for s in seeds]
        print(f"| {n1} > {n0} | {len(seeds)} | {fmt(statistics.mean(sa))} vs "
              f"{fmt(statistics.mean(sb))}, t {fmt(paired_t(sa, sb), 2)} | "
              f"{fmt(statistics.mean(ca))} vs {fmt(statistics.mean(cb))}, "
              f"t {fmt(paired_t(ca, cb), 2)} |")

    # The paper's curves are means over seeds: where each group's mean curve first reaches the
    # goal, and its highest point.
    print(f"\n## Mean over seeds of the {a.window}-episode moving average\n")
    print(f"| group | seeds | first episode at ≥ {goal:.2f} | highest (episode) | at episode {a.by} "
          "| at the end |")
    print("|---|---|---|---|---|---|")
    for v, d, name in [("static", d_table, f"static, D_max {d_table}")] + groups:
        g = by_seed(v, d)
        if not g:
            continue
        n = min(len(rows) for rows in g.values())
        curves = [moving([float(x["ext_return"]) for x in rows[:n]], a.window) for rows in g.values()]
        mean = [statistics.mean(c[i] for c in curves) for i in range(n)]
        first = next((i + 1 for i, x in enumerate(mean) if i + 1 >= a.window and x >= goal), None)
        top = max(range(a.window - 1, n), key=lambda i: mean[i])
        at = fmt(mean[a.by - 1], 2) if n >= a.by else "—"
        print(f"| {name} | {len(g)} | {first if first else 'never'} | {mean[top]:.2f} ({top + 1}) "
              f"| {at} | {mean[-1]:.2f} |")

    # Static below Deep ICAC over half the learning: the seeds' mean moving averages, episode by
    # episode, over the episodes both cover.
    st, no = by_seed("static", d_table), by_seed("none", d_table)
    seeds = sorted(set(st) & set(no))
    if seeds:
        n = min(min(len(st[s]) for s in seeds), min(len(no[s]) for s in seeds))

        def mean_curve(g):
            curves = [moving([float(x["ext_return"]) for x in g[s][:n]], a.window) for s in seeds]
            return [statistics.mean(c[i] for c in curves) for i in range(n)]

        cs, cn = mean_curve(st), mean_curve(no)
        below = sum(1 for x, y in zip(cs, cn) if x < y) / n
        first_half = sum(1 for x, y in zip(cs[: n // 2], cn[: n // 2]) if x < y) / (n // 2)
        print(f"\nStatic's mean {a.window}-episode curve below Deep ICAC's ({len(seeds)} seeds, "
              f"{n} episodes): {below * 100:.0f}% of all episodes, {first_half * 100:.0f}% of the "
              "first half.")


if __name__ == "__main__":
    main()
