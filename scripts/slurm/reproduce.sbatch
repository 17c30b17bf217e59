#!/bin/bash
# One shard of a `lagrasp reproduce` sweep per Slurm array task (issue 21). Submit it with
# submit.sh, which sizes the array and queues the report after it; by hand:
#
#   sbatch --array=0-11%12 scripts/slurm/reproduce.sbatch        # the cpu preset: 12 runs
#
# Each task reads its shard from SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT (or _MIN/_MAX):
# task I of K runs the runs at positions i of the preset's run list with i mod K = I
# (`lagrasp reproduce --plan K` lists them), all into one --out folder on a shared filesystem.
# A task that is preempted or requeued resumes its runs from their checkpoints; finished runs
# are never redone. With K = the preset's run count (12 for `cpu`, 30 for `paper`) every task
# holds one run and the sweep takes about the time of its longest run.
#
# Set PRESET (paper, cpu, smoke), OUT, LAGRASP (the release binary) and DEVICE in the
# environment (sbatch passes it on), or edit the defaults below.
#SBATCH --job-name=lagrasp-reproduce
#SBATCH --cpus-per-task=2
# A `paper` run holds B_pixel (60K frame pairs, 0.7 GiB) and B_latent (200K, 0.03 GiB) beside
# the networks; a `cpu` run about 0.3 GiB in all. 4 GiB leaves room for both.
#SBATCH --mem=4G
# A `paper` run of 10K episodes at ~6 env steps/s and ~36 steps per episode takes ~17 h on two
# cores (`lagrasp reproduce --preset paper --plan` estimates from your finished runs). A task
# that is preempted is requeued (--requeue) and resumes its runs; one that reaches the time
# limit is not requeued by Slurm: submit the same array again, and every run continues from
# its last checkpoint (finished ones are skipped).
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=slurm-%x-%A_%a.out
set -euo pipefail

PRESET=${PRESET:-cpu}
OUT=${OUT:-runs/reproduce-$PRESET}
LAGRASP=${LAGRASP:-target/release/lagrasp}
DEVICE=${DEVICE:-cpu}

# One run at a time per task, on the task's cores (the learner's pool takes what it is given).
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-2}
exec "$LAGRASP" reproduce --preset "$PRESET" --out "$OUT" --device "$DEVICE" --jobs 1
