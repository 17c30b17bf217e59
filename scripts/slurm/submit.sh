#!/bin/bash
# Submits a whole `lagrasp reproduce` sweep to Slurm: an array of K shard tasks (at most M at
# once), then the report once all of them have succeeded.
#
#   PRESET=cpu OUT=runs/reproduce-cpu scripts/slurm/submit.sh [K [M]]
#
# K defaults to the preset's run count (one run per task: the sweep takes about as long as its
# longest run), M to K. Print the plan first with: lagrasp reproduce --preset P --out OUT --plan K
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
export PRESET=${PRESET:-cpu}
export OUT=${OUT:-runs/reproduce-$PRESET}
export LAGRASP=${LAGRASP:-target/release/lagrasp}
runs=$("$LAGRASP" reproduce --preset "$PRESET" --out "$OUT" --plan --json | grep -o '"name"' | wc -l)
k=${1:-$runs}
m=${2:-$k}
array=$(sbatch --parsable --export=ALL --array=0-$((k - 1))%"$m" "$here/reproduce.sbatch")
report=$(sbatch --parsable --export=ALL --dependency=afterok:"$array" "$here/report.sbatch")
echo "submitted: array $array ($k shards, at most $m at once), report $report after it"
