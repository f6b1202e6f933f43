#!/usr/bin/env bash
# Two checkouts of softforce, the default `softforce reproduce` of each, alternated (old, new, old, new, ...):
# each run a fresh process without the persistent cache (SOFTFORCE_NO_CACHE=1, so every program compiles),
# timed whole by /usr/bin/time, with its summary's total and compilation lines. Back to back on one machine,
# so the machine's drift falls on both alike. With AB_WARM=1, each round of a checkout is a cold run on a new,
# empty cache, then a warm run on that cache into a new folder; and each run's results.json (timings_s left out)
# is compared with the old checkout's first run: "results: same" or the leaves that differ.
# Usage: [AB_WARM=1] bash benchmarks/ab_reproduce.sh OLD_TREE NEW_TREE [ROUNDS] > ab.log
set -uo pipefail
OLD=${1:?old checkout}; NEW=${2:?new checkout}; ROUNDS=${3:-2}
REF=$(mktemp -d)
COMPARE=$(cd "$(dirname "$0")/../docs/results/gpu_s10" && pwd)
same() {  # results.json of $1 against the first run's
  [ -f "$REF/results.json" ] || { cp "$1/results.json" "$REF/results.json"; echo "    results: the reference"; return; }
  python3 - "$REF/results.json" "$1/results.json" "$COMPARE" <<'PY'
import json, sys
sys.path.insert(0, sys.argv[3])
from compare import leaf_diff  # docs/results/gpu_s10/compare.py: the leaf comparison of the GPU records
_, diff = leaf_diff(*(json.load(open(f)) for f in sys.argv[1:3]))
print("    results: same" if not diff else f"    results: {len(diff)} leaves differ: {diff[:5]}")
PY
}
for i in $(seq "$ROUNDS"); do
  for v in old new; do
    d=$OLD; [ "$v" = new ] && d=$NEW
    out=$(mktemp -d)
    if [ "${AB_WARM:-0}" = 1 ]; then
      for kind in cold warm; do
        (cd "$d" && /usr/bin/time -f "$v round $i $kind: wall %e s" env SOFTFORCE_CACHE_DIR="$out/cache" PYTHONPATH="$d" \
          python -m softforce reproduce --out "$out/$kind" --no-progress 2>&1 | grep -E "wall|^total|^compilation")
        same "$out/$kind"
      done
    else
      (cd "$d" && /usr/bin/time -f "$v round $i: wall %e s" env SOFTFORCE_NO_CACHE=1 PYTHONPATH="$d" \
        python -m softforce reproduce --out "$out/run" --no-progress 2>&1 | grep -E "wall|^total|^compilation")
      same "$out/run"
    fi
    rm -rf "$out"
  done
done
rm -rf "$REF"
