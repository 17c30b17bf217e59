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
cargo test --release "$@"
echo "scripts/test.sh: the Rust tests ran in $((SECONDS - t1)) s"
cargo build --release
python/test.sh
