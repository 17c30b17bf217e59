#!/usr/bin/env bash
# Protocol v9's state runs of Table I cut at the pixel protocol's 2,000 episodes, for
# scripts/vision_cost.py (docs/protocol-pixels-v9.md): each run's own config trained again to
# 2,000 episodes (on the CPU path the first 2,000 episodes of the 10,000-episode run, bit for
# bit: vision_cost.py --full checks it), then its held-out evaluation; into
# runs/state-v9-at-2000/runs/NAME, and copied without checkpoint.bin, policy.bin (2.2 MB; the
# command rebuilds it) and tb/ into
# docs/reproduce-state-v9-at-2000/runs/NAME. Resumable: finished runs are skipped.
#
#   scripts/cut-state-runs.sh [NAME...]     (default: the 15 runs of Table I)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${LAGRASP:-target/release/lagrasp}
held_out=${HELD_OUT:-target/release/examples/held_out}
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
    for s in 101 102 103 104 105; do for v in none static la; do names+=("$v-d7-s$s"); done; done
fi
for n in "${names[@]}"; do
    o=runs/state-v9-at-2000/runs/$n d=docs/reproduce-state-v9-at-2000/runs/$n
    [ -f "$d/held_out.json" ] && continue
    mkdir -p "$(dirname "$o")"
    if [ ! -f "$o/policy.bin" ] || [ "$(($(wc -l <"$o/metrics.csv") - 1))" -lt 2000 ]; then
        nice -n 15 "$bin" train --config "docs/reproduce-state-v9/runs/$n/config.toml" \
            --scene docs/reproduce-state-v9/scene.toml --episodes 2000 --device cpu \
            --out "$o" --overwrite --json
    fi
    nice -n 15 "$held_out" "$o"
    mkdir -p "$d"
    for f in "$o"/*; do
        case $(basename "$f") in checkpoint.bin | policy.bin | tb | done.json) ;; *) cp -r "$f" "$d/" ;; esac
    done
done
