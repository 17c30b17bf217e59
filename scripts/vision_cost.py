#!/usr/bin/env python3
"""What vision costs each variant, at equal episodes (issue 37, part 3; docs/protocol-pixels-v9.md):
every finished pixel run of a reproduction beside the state run of the same name, both at the
pixel runs' length, from their own files.

    scripts/vision_cost.py PIXEL_DIR STATE_DIR [--out FILE.md]

PIXEL_DIR and STATE_DIR are reproduction folders (`runs/NAME/` in each). The state runs of
protocol v9 are 10,000 episodes long; STATE_DIR holds them cut at the pixel runs' length: the
same config and seed trained again to that many episodes (`lagrasp train --config
RUN/config.toml --episodes N`, which on the CPU path repeats the longer run's first N episodes
bit for bit: the script checks each one's metrics.csv against `--full STATE_DIR_FULL`'s, wall
time aside), so that its final policy, held-out evaluation and ITM are those of episode N.

Per run: learning speed (mean r_ext per episode), the last 100 episodes' success, the last
greedy evaluation, held-out success of the final mean action (`held_out.json`), φ's live units
at the end and at their least (pixels only), the ITM's nodes. Per variant: the mean of each
figure over the seeds both have, and the mean pixel − state difference. Standard library only.
"""

import argparse
import csv
import json
import os
import statistics


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def figures(run):
    m = rows(os.path.join(run, "metrics.csv"))
    ev = rows(os.path.join(run, "eval.csv"))
    with open(os.path.join(run, "held_out.json")) as f:
        held = json.load(f)
    live = [round(16 * float(r["latent_live"])) for r in rows(os.path.join(run, "losses.csv"))
            if r.get("latent_live") not in (None, "")]
    pixels = 'observation = "pixels"' in open(os.path.join(run, "config.toml")).read()
    return {
        "episodes": len(m),
        "speed": statistics.mean(float(r["ext_return"]) for r in m),
        "success100": statistics.mean(float(r["success"]) for r in m[-100:]),
        "greedy": float(ev[-1]["success_rate"]) if ev else float("nan"),
        "held_out": held["success_rate"],
        "parked": held.get("parked_rate", float("nan")),
        "live": f"{live[-1]}, {min(live)}" if pixels and live else "—",
        "itm": int(m[-1]["itm_nodes"]),
    }


def same_start(cut, full):
    """Whether the cut run's metrics.csv equals the full run's first rows, wall time aside."""
    a, b = rows(os.path.join(cut, "metrics.csv")), rows(os.path.join(full, "metrics.csv"))
    strip = lambda r: {k: v for k, v in r.items() if k != "wall_s"}
    return len(a) <= len(b) and all(strip(x) == strip(y) for x, y in zip(a, b))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pixel_dir")
    ap.add_argument("state_dir")
    ap.add_argument("--full", help="the state runs at full length, to check the cut runs against")
    ap.add_argument("--out")
    a = ap.parse_args()
    pairs = {}
    for name in sorted(os.listdir(os.path.join(a.pixel_dir, "runs"))):
        p = os.path.join(a.pixel_dir, "runs", name)
        s = os.path.join(a.state_dir, "runs", name)
        if not (os.path.exists(os.path.join(p, "done.json")) and os.path.exists(os.path.join(s, "held_out.json"))):
            continue
        fp, fs = figures(p), figures(s)
        if fp["episodes"] != fs["episodes"]:
            raise SystemExit(f"{name}: {fp['episodes']} pixel episodes against {fs['episodes']} state ones")
        check = same_start(s, os.path.join(a.full, "runs", name)) if a.full else None
        pairs[name] = (fp, fs, check)
    out = ["| run | learning speed, pixels / state | last 100: success | last greedy | held-out success | held-out parked | live φ units (end, least) | ITM nodes | state run = the full run's start |",
           "|---|---|---|---|---|---|---|---|---|"]
    pct = lambda x: f"{100 * x:.1f}%"
    for name, (p, s, check) in pairs.items():
        out.append(f"| {name} | {p['speed']:.3f} / {s['speed']:.3f} | {pct(p['success100'])} / {pct(s['success100'])} "
                   f"| {pct(p['greedy'])} / {pct(s['greedy'])} | {pct(p['held_out'])} / {pct(s['held_out'])} "
                   f"| {pct(p['parked'])} / {pct(s['parked'])} | {p['live']} | {p['itm']} / {s['itm']} "
                   f"| {'—' if check is None else ('yes' if check else 'NO')} |")
    out += ["", "| variant | seeds | learning speed, pixels / state (difference) | held-out success, pixels / state (difference) | last greedy, pixels / state |",
            "|---|---|---|---|---|"]
    for variant in ("none", "static", "la"):
        got = [(n, p, s) for n, (p, s, _) in pairs.items() if n.startswith(variant + "-")]
        if not got:
            continue
        mean = lambda k, i: statistics.mean(x[i][k] for x in got)
        seeds = ", ".join(n.rsplit("-s", 1)[1] for n, _, _ in got)
        out.append(f"| {variant} | {seeds} | {mean('speed', 1):.3f} / {mean('speed', 2):.3f} ({mean('speed', 1) - mean('speed', 2):+.3f}) "
                   f"| {pct(mean('held_out', 1))} / {pct(mean('held_out', 2))} ({100 * (mean('held_out', 1) - mean('held_out', 2)):+.1f} points) "
                   f"| {pct(mean('greedy', 1))} / {pct(mean('greedy', 2))} |")
    text = "\n".join(out) + "\n"
    print(text, end="")
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
