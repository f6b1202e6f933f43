#!/usr/bin/env bash
# The GPU measurements of docs/performance.md and docs/reproduction.md, one cell a call of the device tool:
# reproduce --scale paper cold, then warm (the persistent compilation cache, a new output folder: study cell
# only), then the actor-critic variants with the paper budget (1024 candidates, 8 tuning seeds, 32 held-out
# seeds), and for the study cell the 1000-agent population.
# Usage on the device: bash benchmarks/gpu_study.sh OUT_DIR CELL [cache]
# With "cache": only the cold and warm reproduce runs, then benchmarks/bench_reproduce.py (compilation per stage);
# with "warm": only the cold and warm reproduce runs.
# The lent devices have no network: `pip install .` fails there (its build needs setuptools>=77), so run from
# the checkout (PYTHONPATH=$PWD), and install the carried wheels of mujoco, mujoco-mjx and trimesh (which
# mujoco.mjx imports) first: pip install --no-deps .whl/{mujoco,mujoco_mjx,trimesh}-*.whl
set -uo pipefail
OUT=${1:?output folder}; CELL=${2:-study}; MODE=${3:-all}
export PYTHONUNBUFFERED=1 SOFTFORCE_CACHE_DIR=${SOFTFORCE_CACHE_DIR:-/tmp/sfcache}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/timings.txt" 2>&1
date -u +%Y-%m-%dT%H:%MZ >> "$OUT/timings.txt"
run() {  # name, then the command: its wall time to timings.txt, its last lines to log.txt
  local name=$1; shift
  local t0 t1; t0=$(date +%s%N)
  "$@" > "/tmp/$name.log" 2>&1; local rc=$?
  t1=$(date +%s%N)
  echo "$name rc=$rc wall_ms=$(( (t1 - t0) / 1000000 ))" >> "$OUT/timings.txt"
  { echo "== $name"; tail -30 "/tmp/$name.log"; } >> "$OUT/log.txt"
}
SF="python -m softforce"
run "paper_${CELL}_cold" $SF reproduce --out "/tmp/paper_$CELL" --scale paper --cell "$CELL"
cp "/tmp/paper_$CELL/results.json" "$OUT/paper_${CELL}_results.json"; cp "/tmp/paper_$CELL/tables.md" "$OUT/paper_${CELL}_tables.md"
if [ "$CELL" = study ]; then
  run "paper_${CELL}_warm" $SF reproduce --out "/tmp/paper_${CELL}_warm" --scale paper --cell "$CELL"
  python - "$OUT" <<'PY' >> "$OUT/timings.txt" 2>&1
import json, sys
a = json.load(open("/tmp/paper_study/results.json")); b = json.load(open("/tmp/paper_study_warm/results.json"))
for d in (a, b):
    d.pop("timings_s", None)
print("warm_equals_cold", a == b)
PY
fi
if [ "$MODE" = cache ] || [ "$MODE" = warm ]; then
  grep -h "compilation:" /tmp/paper_${CELL}_cold.log /tmp/paper_${CELL}_warm.log >> "$OUT/timings.txt" 2>/dev/null
  [ "$MODE" = warm ] && exit 0
  run "stages_$CELL" python benchmarks/bench_reproduce.py --scale paper --out "/tmp/stages_$CELL" --json "$OUT/stages_$CELL.json"
  exit 0
fi
run "variants_$CELL" $SF ac-variants --from "/tmp/paper_$CELL" --out "/tmp/var_$CELL" --n-candidates 1024 --tune-seeds 8 --eval-seeds 32
cp "/tmp/var_$CELL/results.json" "$OUT/var_${CELL}_results.json"; cp "/tmp/var_$CELL/variants.md" "$OUT/var_${CELL}.md"
if [ "$CELL" = study ]; then
  run population python experiments/population_ac.py --agents 1000 --cell study --out /tmp/population
  cp /tmp/population/*.md "$OUT/" 2>/dev/null
fi
