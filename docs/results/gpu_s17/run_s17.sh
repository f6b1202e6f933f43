#!/usr/bin/env bash
# Session 17's device call: `softforce reproduce --scale paper` of the sixteenth session's final code (d0a7e03,
# .whl/ab/s16f.tar.gz) and of this session's code (d2ed8ae), whose work that needs neither the logs nor the model runs beside
# collect and train (.whl/ab/s17.tar.gz): each cold on its own empty cache, then each warm on its cache into a new
# folder, alternated (benchmarks/gpu_ab_reproduce.sh); compare.py over the output folders (every leaf of
# results.json, traces.npz). Usage (repo root, on the device): bash docs/results/gpu_s17/run_s17.sh "$OUT"
set -uo pipefail
OUT=${1:?}
export AB_UNTIL=$(( $(date +%s) + 540 ))
W=$OUT/b; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $OUT/info.txt
bash benchmarks/gpu_ab_reproduce.sh $W 140 s16f=.whl/ab/s16f.tar.gz s17=.whl/ab/s17.tar.gz \
  s16fwarm=.whl/ab/s16f.tar.gz:110 s17warm=.whl/ab/s17.tar.gz:110
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $OUT/info.txt
python docs/results/gpu_s10/compare.py s16f=/tmp/paper_s16f s17=/tmp/paper_s17 s16fwarm=/tmp/paper_s16fwarm s17warm=/tmp/paper_s17warm 2>&1 | tee $OUT/compare.txt
tar -czf $OUT/b.tar.gz -C $OUT b && rm -rf $W  # at most 8 files come back
ls -la $OUT
