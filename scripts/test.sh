#!/usr/bin/env bash
# The README's test command: every Rust suite (`cargo test --release`: one release profile for
# tests, benches and the binary), then the Python package's (python/test.sh: maturin into a venv,
# pytest), which reuses the same target/. Arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$SECONDS
# Built first, then run, so the log says which of the two took the time.
cargo test --release --no-run "$@"
echo "scripts/test.sh: the tests built in $((SECONDS - t0)) s"
t1=$SECONDS
# burn's autotune choices for lavapipe. With an empty cubecl store, a clean target/ tunes every
# kernel shape of tests/gpu.rs's burn-wgpu learner on lavapipe: 30+ minutes of LLVM compiling and
# timing candidates (docs/history/2026-12-18-ci-out-of-time.md). The tests therefore use their own
# store, `target/environment/lagrasp-tests.db`, seeded once from tests/fixtures/lavapipe-autotune.db
# (the store tests/gpu.rs left on this project's machine). cubecl keys its choices by device slot,
# not by adapter, so the seed stays out of the default store that `train`, `bench` and `reproduce`
# use on a real GPU. `.ci/run` exports the same name for its GPU commands.
export CUBECL_ENVIRONMENT="${CUBECL_ENVIRONMENT:-lagrasp-tests}"
store="target/environment/$CUBECL_ENVIRONMENT.db"
if [ "$CUBECL_ENVIRONMENT" = lagrasp-tests ] && [ ! -e "$store" ]; then
  mkdir -p "$(dirname "$store")"
  cp tests/fixtures/lavapipe-autotune.db "$store"
  echo "scripts/test.sh: seeded $store (burn's autotune choices for lavapipe)"
fi
if [ $# -gt 0 ]; then
  cargo test --release "$@"
else
  # The same suites as `cargo test --release`, with tests/gpu.rs beside the others rather than after
  # them: on lavapipe its burn-wgpu tests spend most of their time in LLVM compiling kernels on one
  # thread, one test at a time (docs/history/2026-12-18-ci-out-of-time.md), and the other suites
  # fill the other core.
  gpu_log=$(mktemp)
  cargo test --release --test gpu >"$gpu_log" 2>&1 &
  gpu_pid=$!
  trap 'kill $gpu_pid 2>/dev/null || true' EXIT
  others=()
  for t in tests/*.rs; do
    name=$(basename "$t" .rs)
    [ "$name" = gpu ] || others+=(--test "$name")
  done
  cargo test --release --lib --bins "${others[@]}"
  cargo test --release --doc
  echo "scripts/test.sh: every suite but tests/gpu.rs ran in $((SECONDS - t1)) s; waiting for tests/gpu.rs"
  gpu_rc=0
  wait $gpu_pid || gpu_rc=$?
  trap - EXIT
  cat "$gpu_log"
  rm -f "$gpu_log"
  if [ $gpu_rc -ne 0 ]; then
    echo "scripts/test.sh: tests/gpu.rs failed (exit $gpu_rc)" >&2
    exit $gpu_rc
  fi
fi
echo "scripts/test.sh: the Rust tests ran in $((SECONDS - t1)) s"
cargo build --release
python/test.sh
