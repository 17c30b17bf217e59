#!/usr/bin/env bash
# The Python package's tests: builds lagrasp._native with maturin into a virtual environment
# (python/.venv, or $LAGRASP_VENV) and runs pytest. Run from anywhere; `scripts/test.sh` calls it
# after `cargo test --release`, whose target/ the build reuses (the workspace's Cargo.lock, the
# release profile: only pyo3, numpy and this crate compile).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
venv="${LAGRASP_VENV:-$here/.venv}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --upgrade pip >/dev/null
"$venv/bin/python" -m pip install -q "maturin>=1.7,<2" "numpy>=1.21" "gymnasium>=1.1" "pytest>=7"
# The binary the bit-for-bit test compares with (the one `cargo build --release` makes).
export LAGRASP_BIN="${LAGRASP_BIN:-$root/target/release/lagrasp}"
[ -x "$LAGRASP_BIN" ] || (cd "$root" && cargo build --release)
start=$SECONDS
# Cargo's own lines say what compiled: on a target/ that `cargo test --release` built, only pyo3,
# numpy and this crate should (printed, with the time, so CI's log shows a rebuild if one happens).
log="$(mktemp)"
trap 'rm -f "$log"' EXIT
if ! ( cd "$here" && VIRTUAL_ENV="$venv" PATH="$venv/bin:$PATH" maturin develop --release ) >"$log" 2>&1; then
  cat "$log"
  echo "python/test.sh: maturin develop failed" >&2
  exit 1
fi
compiled=$(sed -n 's/^ *Compiling \([^ ]*\) .*/\1/p' "$log" | sort -u | tr '\n' ' ')
echo "python/test.sh: lagrasp._native built and installed in $((SECONDS - start)) s; compiled: ${compiled:-nothing}"
( cd "$here" && "$venv/bin/python" -m pytest -q tests "$@" )
