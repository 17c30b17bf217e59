#!/usr/bin/env bash
# Two lagrasp binaries running the same bench at the same time, one core each, so that a shared
# machine's load hits both alike (how the learner changes of 2026-12-18 were compared:
# docs/history/2026-12-18-eq5-update-bench-and-train.md).
#
#   scripts/paired-bench.sh BIN_A BIN_B bench train --envs 8 --seconds 20 --threads 1 --json --device cpu
#   scripts/paired-bench.sh BIN_A BIN_B bench learner --seconds 5 --json --device cpu
#
# Each binary gets RAYON_NUM_THREADS=1 (pass `--threads 1` for the VecEnv's pool yourself).
# `--from DIR` is given a private copy of DIR per binary (a run directory is locked while used).
# Prints each binary's last JSON line of the `train` or `learner-ae` result.
set -euo pipefail
if [ $# -lt 3 ]; then
    sed -n '2,10p' "$0" >&2
    exit 2
fi
a=$1
b=$2
shift 2
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
args_for() { # $1: a private directory for --from, then the bench arguments
    local dir=$1 out=()
    shift
    while [ $# -gt 0 ]; do
        if [ "$1" = --from ] && [ $# -gt 1 ]; then
            mkdir -p "$dir/from"
            cp -r "$2" "$dir/from/run"
            out+=(--from "$dir/from/run")
            shift 2
        else
            out+=("$1")
            shift
        fi
    done
    printf '%s\0' "${out[@]}"
}
run() { # $1: binary, $2: private directory, then the bench arguments
    local bin=$1 dir=$2
    shift 2
    mapfile -d '' args < <(args_for "$dir" "$@")
    RAYON_NUM_THREADS=1 "$bin" "${args[@]}" 2>/dev/null | grep -E '"name":"(train|learner-ae)"' | tail -1
}
mkdir -p "$tmp/a" "$tmp/b"
run "$a" "$tmp/a" "$@" >"$tmp/a/out" &
run "$b" "$tmp/b" "$@" >"$tmp/b/out" &
wait
echo "A $a: $(cat "$tmp/a/out")"
echo "B $b: $(cat "$tmp/b/out")"
