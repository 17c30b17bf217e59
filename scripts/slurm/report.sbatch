#!/bin/bash
# The last step of a sharded sweep: Table I, runs.md and the figures from every shard's runs.
# submit.sh queues it with --dependency=afterok on the array, so it starts when every task
# has finished. Same PRESET / OUT / LAGRASP as reproduce.sbatch.
#SBATCH --job-name=lagrasp-report
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=01:00:00
#SBATCH --output=slurm-%x-%j.out
set -euo pipefail
PRESET=${PRESET:-cpu}
OUT=${OUT:-runs/reproduce-$PRESET}
LAGRASP=${LAGRASP:-target/release/lagrasp}
exec "$LAGRASP" report "$OUT"
