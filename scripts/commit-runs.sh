#!/usr/bin/env bash
# Copies the finished runs (done.json) of a reproduce folder into a docs folder, without their
# checkpoint.bin and tb/ (rebuilt from the CSVs: `lagrasp report --tensorboard`), for committing
# as they land (docs/protocol-v8.md).
#
#   scripts/commit-runs.sh runs/reproduce-state-v8 docs/reproduce-state-v8
set -euo pipefail
src=$1 dst=$2
mkdir -p "$dst/runs"
for f in preset.toml scene.toml; do
    [ -f "$src/$f" ] && cp "$src/$f" "$dst/$f"
done
for d in "$src"/runs/*/; do
    name=$(basename "$d")
    [ -f "$d/done.json" ] || continue
    mkdir -p "$dst/runs/$name"
    for f in "$d"*; do
        case $(basename "$f") in
            checkpoint.bin | tb | lock | *.tmp) ;;
            *) cp -r "$f" "$dst/runs/$name/" ;;
        esac
    done
    echo "$name"
done
