#!/usr/bin/env bash
# Long-run memory health (issue 19): runs `lagrasp train ARGS...`, samples its resident set size
# every INTERVAL seconds (default 2) into OUT (CSV: seconds, rss_kib), and when the run ends
# prints the RSS when both replay buffers had filled (the first episode whose env steps reach
# `pixel_buffer` and whose real + imagined transitions reach `latent_buffer`, from the run's
# metrics.csv and config.toml), the RSS at the end, and the growth between them.
#
#   scripts/rss.sh OUT.csv --config F --out DIR --device cpu
# LAGRASP names the binary (default target/release/lagrasp). Linux only (/proc).
set -euo pipefail
csv=$1
shift
bin=${LAGRASP:-target/release/lagrasp}
interval=${INTERVAL:-2}
dir=""
prev=""
for a in "$@"; do
  [ "$prev" = "--out" ] && dir=$a
  prev=$a
done
[ -n "$dir" ] || { echo "scripts/rss.sh: pass --out DIR" >&2; exit 2; }

"$bin" train --json "$@" >"$csv.summary.json" &
pid=$!
echo "seconds,rss_kib" >"$csv"
start=$(date +%s%N)
while kill -0 "$pid" 2>/dev/null; do
  rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null || true)
  now=$(date +%s%N)
  [ -n "$rss" ] && echo "$(((now - start) / 1000000000)),$rss" >>"$csv"
  sleep "$interval"
done
wait "$pid"

pixel=$(awk -F' = ' '$1 == "pixel_buffer" {print $2}' "$dir/config.toml")
latent=$(awk -F' = ' '$1 == "latent_buffer" {print $2}' "$dir/config.toml")
# metrics.csv: episode,env,ext_return,int_return,success,toppled,steps,imagined,itm_nodes,wall_s,...
full_at=$(awk -F, -v p="$pixel" -v l="$latent" \
  'NR > 1 { s += $7; i += $8; if (s >= p && s + i >= l) { print $10; exit } }' "$dir/metrics.csv")
[ -n "$full_at" ] || { echo "the buffers never filled (pixel_buffer $pixel, latent_buffer $latent)"; exit 1; }
# wall_s counts from the trainer's start, the samples from the process's: the process started
# first, so the sample at wall_s is at or after the fill.
awk -F, -v t="$full_at" 'NR > 1 { if (!w && $1 >= t) w = $2; last = $2; max = ($2 > max ? $2 : max) }
  END { printf "both buffers full at %.0f s: RSS %.1f MiB; at the end %.1f MiB (max %.1f MiB): growth %+.2f%%\n",
        t, w / 1024, last / 1024, max / 1024, 100 * (last - w) / w }' "$csv"
