#!/usr/bin/env bash
# Carries unfinished baseline runs from one machine to the next through git, for runs longer
# than a machine lasts (SAC from pixels: about 4.8 h a run on 2 cores; README.md, "The long
# runs"). `runs/` is not committed; this puts the unfinished run folders (those with a
# checkpoint and no summary.json) into one commit without parents on a branch of their own
# (`baselines-wip`, or $CARRY_BRANCH), replaced at every save, never merged into main.
#
#   python/baselines/carry.sh save [DIR]      # after the runs stopped (SIGTERM: they checkpoint)
#   python/baselines/carry.sh restore [DIR]   # on the next machine, then rerun the same commands
#   python/baselines/carry.sh list
#
# Run it inside the repository; DIR (relative to its top) defaults to runs/baselines. restore
# takes a carried folder only where the local one is absent or holds an older checkpoint, and
# never touches a finished folder. When every run has finished:
#   git branch -D baselines-wip && git gc --prune=now
set -euo pipefail
root="$(git rev-parse --show-toplevel)" # the repository of the working directory
cd "$root"
branch="${CARRY_BRANCH:-baselines-wip}"
cmd="${1:-}"
dir="${2:-runs/baselines}"
dir="${dir%/}"

steps_of() { # the env steps of a folder's last complete checkpoint, or -1
  local d="$1" c
  for c in checkpoint checkpoint.old; do
    if [ -f "$d/$c/state.json" ]; then
      python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["env_steps"])' "$d/$c/state.json"
      return
    fi
  done
  echo -1
}

case "$cmd" in
save)
  [ -d "$dir" ] || { echo "carry.sh: no folder $dir" >&2; exit 1; }
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  export GIT_INDEX_FILE="$tmp/index"
  runs=()
  for d in "$dir"/*/; do
    d="${d%/}"
    [ -f "$d/summary.json" ] && continue
    steps="$(steps_of "$d")"
    [ "$steps" -ge 0 ] || continue
    if [ -e "$d/lock" ] && ! flock -n "$d/lock" true; then
      echo "carry.sh: a train.py is still running on $d; stop it first (kill -TERM PID: it" \
        "writes a checkpoint and exits 3)" >&2
      exit 1
    fi
    git add -f -- "$d" ":!$d/checkpoint.new" ":!$d/lock"
    runs+=("$(basename "$d")@$steps")
  done
  if [ ${#runs[@]} -eq 0 ]; then
    echo "carry.sh: no unfinished run with a checkpoint in $dir"
    exit 0
  fi
  tree="$(git write-tree)"
  commit="$(git commit-tree "$tree" -m "Unfinished baseline runs, carried to the next machine: ${runs[*]} (python/baselines/carry.sh)")"
  git update-ref "refs/heads/$branch" "$commit"
  size="$(git cat-file --batch-check='%(objectsize)' < <(git ls-tree -r "$tree" | awk '{print $3}') | awk '{s+=$1} END {printf "%.1f", s/1e6}')"
  echo "carry.sh: $branch = $commit: ${runs[*]} ($size MB)"
  ;;
restore)
  git rev-parse -q --verify "refs/heads/$branch" >/dev/null || {
    echo "carry.sh: no branch $branch" >&2; exit 1; }
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  git archive "$branch" -- "$dir" | tar -x -C "$tmp"
  mkdir -p "$dir"
  for d in "$tmp/$dir"/*/; do
    d="${d%/}"
    name="$(basename "$d")"
    here="$dir/$name"
    carried="$(steps_of "$d")"
    if [ -f "$here/summary.json" ]; then
      echo "carry.sh: $here has finished here; kept"
    elif [ -d "$here" ] && local_steps="$(steps_of "$here")" && [ "$local_steps" -ge "$carried" ]; then
      echo "carry.sh: $here has a checkpoint at $local_steps env steps here (carried: $carried); kept"
    else
      rm -rf "$here"
      mv "$d" "$here"
      echo "carry.sh: $here restored at $carried env steps"
    fi
  done
  ;;
list)
  git rev-parse -q --verify "refs/heads/$branch" >/dev/null || { echo "carry.sh: no branch $branch"; exit 0; }
  git log -1 --format='%h %ci %s' "$branch"
  ;;
*)
  sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
  ;;
esac
