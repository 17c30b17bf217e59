#!/usr/bin/env bash
# The README's test command: every Rust suite (`cargo test --release`: one release profile for
# tests, benches and the binary), then the Python package's (python/test.sh: maturin into a venv,
# pytest), which reuses the same target/. Arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release "$@"
cargo build --release
python/test.sh
