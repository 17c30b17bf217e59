#!/usr/bin/env bash
# One build for the README's commands (issues 23 and 25): prints every package whose features
# differ between the normal build (`cargo run --release`) and either the test build (`cargo test
# --release`, which adds the dev-dependencies) or the Python package's build (`maturin build` of
# python/, which adds pyo3 and numpy); exits 1 if there is one. Each such package, and everything
# that depends on it, would compile twice. Fix one by a feature pin in Cargo.toml (see there).
set -euo pipefail
cd "$(dirname "$0")/.."
tree() { cargo tree --offline "$@" -f '{p}|{f}' --prefix none 2>/dev/null | sed 's/ (\*)$//' | sort -u; }
normal=$(mktemp)
dev=$(mktemp)
py=$(mktemp)
trap 'rm -f "$normal" "$dev" "$py"' EXIT
tree -p lagrasp -e features,no-dev >"$normal"
tree -p lagrasp -e features >"$dev"
tree -p lagrasp-python --features pyo3/extension-module -e features,no-dev >"$py"
# Per package (name and version), the set of feature lists it is built with.
compare() {
  awk -F'|' -v other="$2" '
    NR == FNR { n[$1] = n[$1] "[" $2 "]"; next }
    { a[$1] = a[$1] "[" $2 "]" }
    END {
      bad = 0
      for (p in n) if (p in a && n[p] != a[p]) { print p ": normal " n[p] ", " other " " a[p]; bad = 1 }
      if (!bad) print "one build: every package shared with the " other " build has the same features"
      exit bad
    }' "$normal" "$1"
}
status=0
compare "$dev" "test" || status=1
compare "$py" "python" || status=1
exit $status
