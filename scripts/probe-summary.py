#!/usr/bin/env python3
"""One line per run folder: episodes, mean return (all), last-100 return, success and topple,
r_int per step, ITM nodes, and the greedy evaluations (eval.csv) of a probe or reproduce run.

    scripts/probe-summary.py runs/probes/*/
"""
import csv
import sys
from pathlib import Path


def rows(p):
    with open(p) as f:
        return list(csv.DictReader(f))


for d in map(Path, sys.argv[1:]):
    if not (d / "metrics.csv").exists():
        continue
    m = rows(d / "metrics.csv")
    if not m:
        continue
    last = m[-100:]
    ret = lambda rs: sum(float(r["ext_return"]) for r in rs) / max(len(rs), 1)
    share = lambda rs, k: 100 * sum(r[k] == "1" for r in rs) / max(len(rs), 1)
    steps = sum(int(r["steps"]) for r in last)
    rint = sum(float(r["int_return"]) for r in last) / max(steps, 1)
    ev = rows(d / "eval.csv") if (d / "eval.csv").exists() else []
    greedy = " ".join(f"{100 * float(e['success_rate']):.0f}" for e in ev[-10:])
    print(
        f"{d.name:28s} ep {len(m):5d}  all {ret(m):+6.2f}  last100 {ret(last):+6.2f} "
        f"succ {share(last, 'success'):3.0f}% topple {share(last, 'toppled'):3.0f}% "
        f"steps {steps / max(len(last), 1):4.1f} r_int/step {rint:.3f} nodes {m[-1]['itm_nodes']:>4s} "
        f"| greedy% {greedy}"
    )
