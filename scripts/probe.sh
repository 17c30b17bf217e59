#!/usr/bin/env bash
# One development probe of protocol v8 (docs/protocol-v8.md): `lagrasp train` of a config in
# docs/probes-state-v8/configs/ at one seed and variant, at nice, into runs/probes/NAME-VARIANT-sSEED,
# resumed if it was stopped; prints the run's summary JSON when it finishes.
#
#   scripts/probe.sh p0-base la 1 [threads]
#
# SCENE=FILE picks another scene; EPISODES=K overrides the config's episodes (and raises a
# stopped run's target on resume); PROBES=DIR reads DIR/configs/NAME.toml (default
# docs/probes-state-v8; the pixel probes of issue 37 are in docs/probes-pixels-v9).
set -euo pipefail
cd "$(dirname "$0")/.."
name=$1 variant=$2 seed=$3 threads=${4:-1}
scene=${SCENE:-scenes/nico_grasp_calibrated.toml}
out=runs/probes/$name-$variant-s$seed
bin=${LAGRASP:-target/release/lagrasp}
mkdir -p runs/probes
cfg=$(mktemp)
trap 'rm -f "$cfg"' EXIT
{ cat "${PROBES:-docs/probes-state-v8}/configs/$name.toml"; } >"$cfg"
# `threads` (the VecEnv's pool) and the seed and variant, prepended so the file's tables stay last.
body=$(cat "$cfg")
printf 'seed = %s\nvariant = "%s"\nthreads = %s\n%s\n' "$seed" "$variant" "$threads" "$body" >"$cfg"
if [ -f "$out/checkpoint.bin" ]; then
    nice -n 10 "$bin" train --resume "$out" ${EPISODES:+--episodes "$EPISODES"} --json
else
    nice -n 10 "$bin" train --config "$cfg" --scene "$scene" --out "$out" --overwrite \
        ${EPISODES:+--episodes "$EPISODES"} --json
fi
