#!/usr/bin/env bash
# One build for the README's two commands (issue 23): prints every package whose features differ
# between the normal build (`cargo run --release`) and the test build (`cargo test --release`,
# which adds the dev-dependencies); exits 1 if there is one. Each such package, and everything
# that depends on it, would compile twice. Fix one by a feature pin in Cargo.toml (see there).
set -euo pipefail
cd "$(dirname "$0")/.."
tree() { cargo tree --offline -e "$1" -f '{p}|{f}' --prefix none 2>/dev/null | sed 's/ (\*)$//' | sort -u; }
normal=$(mktemp)
all=$(mktemp)
trap 'rm -f "$normal" "$all"' EXIT
tree features,no-dev >"$normal"
tree features >"$all"
# Per package (name and version), the set of feature lists it is built with.
awk -F'|' '
  NR == FNR { n[$1] = n[$1] "[" $2 "]"; next }
  { a[$1] = a[$1] "[" $2 "]" }
  END {
    bad = 0
    for (p in n) if (p in a && n[p] != a[p]) { print p ": normal " n[p] ", with dev " a[p]; bad = 1 }
    if (!bad) print "one build: every shared package has the same features in both"
    exit bad
  }' "$normal" "$all"
