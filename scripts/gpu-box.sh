#!/usr/bin/env bash
# The figures that matter on a GPU machine (issue 20), in at most ~8 minutes, one JSON line per
# figure on stdout (progress on stderr). Needs only the release binary and a Vulkan driver:
#
#   scripts/gpu-box.sh [BIN]          # BIN: target/release/lagrasp by default
#
# Environment: JOBS (concurrent `bench train` processes for the summed figure; default: the
# cores / 2, at most 8), SECONDS_PER (seconds per measurement, default 20), ENVS_TRAIN (default
# 256), ALLOW_SOFTWARE=1 (also run on a software adapter such as lavapipe: correctness of the
# script, not speed).
#
# Lines: `devices` (the adapters and the one `--device gpu` takes), `render-gpu` and
# `render-gpu-readback` (frames/s at N = 4096), `local-models-eval-gpu` (evaluations/s at
# 1000 nodes x B = 4096), `learner-ae` / `learner-latent` on burn-wgpu (ms per update), `train`
# (env steps/s of one run, by stage) and `train-jobs` (JOBS runs at once, each its own process,
# summed). Goals on one H100-class GPU (issue 20): render >= 1,000,000 frames/s without readback,
# learner-ae <= 2 ms, >= 300 env steps/s for one run and >= 1,500 summed over jobs.
set -euo pipefail
bin=${1:-target/release/lagrasp}
secs=${SECONDS_PER:-20}
envs=${ENVS_TRAIN:-256}
cores=$(nproc)
jobs=${JOBS:-$((cores / 2 > 8 ? 8 : (cores / 2 < 1 ? 1 : cores / 2)))}
soft=()
[ "${ALLOW_SOFTWARE:-0}" = 1 ] && soft=(--allow-software-adapter)
dev=(--device gpu "${soft[@]}")
say() { echo "gpu-box: $*" >&2; }

say "adapters"
"$bin" devices --json | sed 's/^/{"figure":"devices","adapter":/; s/$/}/'
say "renderer, N = 4096"
"$bin" bench render-gpu --envs 4096 --seconds "$secs" --json "${soft[@]}"
say "local models, 1000 nodes x 4096"
"$bin" bench local-models --nodes 1000 --batch 4096 --seconds "$secs" --json "${dev[@]}" |
  grep gpu || true
say "learner on burn-wgpu"
"$bin" bench learner --seconds "$secs" --json "${dev[@]}"
say "train, one run of $envs environments"
"$bin" bench train --envs "$envs" --seconds "$secs" --json "${dev[@]}"
say "train, $jobs runs at once ($((cores / jobs)) VecEnv threads each)"
out=$(mktemp -d)
for j in $(seq 1 "$jobs"); do
  "$bin" bench train --envs "$envs" --seed "$j" --threads $((cores / jobs > 0 ? cores / jobs : 1)) \
    --seconds "$secs" --json "${dev[@]}" >"$out/$j.json" 2>"$out/$j.err" &
done
wait
# Sum the runs' env steps/s (each a JSON object with `per_s`).
sum=$(cat "$out"/*.json | grep -o '"per_s":[0-9.eE+-]*' | cut -d: -f2 |
  awk '{s += $1} END {printf "%.3f", s}')
echo "{\"figure\":\"train-jobs\",\"jobs\":$jobs,\"envs\":$envs,\"env_steps_per_s_summed\":$sum}"
rm -rf "$out"
