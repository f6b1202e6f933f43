#!/usr/bin/env bash
# Session 16's device call: `softforce reproduce --scale paper` of the fourteenth session's final GPU code (f381df0,
# .whl/ab/s14b.tar.gz, 43.0 s cold on an H100 then) and of this session's code (.whl/ab/s16.tar.gz), each cold on its
# own empty cache, then this session's code warm on its cache into a new folder (benchmarks/gpu_ab_reproduce.sh);
# compare.py over the three output folders (every leaf of results.json, traces.npz). Everything worth keeping goes
# into $OUT (small files only).
# Usage (repo root, on the device): bash docs/results/gpu_s16/run_s16.sh "$OUT"
set -uo pipefail
OUT=${1:?}
export AB_UNTIL=$(( $(date +%s) + 540 ))
W=$OUT/b; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $OUT/info.txt
bash benchmarks/gpu_ab_reproduce.sh $W 150 s14b=.whl/ab/s14b.tar.gz s16=.whl/ab/s16.tar.gz warm=.whl/ab/s16.tar.gz:120
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $OUT/info.txt
python docs/results/gpu_s10/compare.py s14b=/tmp/paper_s14b s16=/tmp/paper_s16 warm=/tmp/paper_warm 2>&1 | tee $OUT/compare.txt
for n in s14b s16 warm; do
  mkdir -p $OUT/r_$n; for f in results.json tables.md stages/timings.json; do [ -f /tmp/paper_$n/$f ] && cp /tmp/paper_$n/$f $OUT/r_$n/; done
done
ls -la $OUT
