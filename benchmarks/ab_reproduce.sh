#!/usr/bin/env bash
# Two checkouts of softforce, the default `softforce reproduce` of each, alternated (old, new, old, new, ...):
# each run a fresh process without the persistent cache (SOFTFORCE_NO_CACHE=1, so every program compiles),
# timed whole by /usr/bin/time, with its summary's total and compilation lines. Back to back on one machine,
# so the machine's drift falls on both alike.
# Usage: bash benchmarks/ab_reproduce.sh OLD_TREE NEW_TREE [ROUNDS] > ab.log
set -uo pipefail
OLD=${1:?old checkout}; NEW=${2:?new checkout}; ROUNDS=${3:-2}
for i in $(seq "$ROUNDS"); do
  for v in old new; do
    d=$OLD; [ "$v" = new ] && d=$NEW
    out=$(mktemp -d)
    (cd "$d" && /usr/bin/time -f "$v round $i: wall %e s" env SOFTFORCE_NO_CACHE=1 PYTHONPATH="$d" \
      python -m softforce reproduce --out "$out/run" --no-progress 2>&1 | grep -E "wall|^total|^compilation")
    rm -rf "$out"
  done
done
