#!/usr/bin/env bash
# Session 14's one device call: `softforce reproduce --scale paper` of the twelfth session's code (base, archive
# .whl/ab/s12.tar.gz) and of this session's (s14: .whl/ab/s14.tar.gz), each cold on an empty cache, then s14 warm on
# its cache into a new folder, via benchmarks/gpu_ab_reproduce.sh; then compare.py over the three output folders.
# Everything worth keeping goes into $OUT/all.tgz.
# Usage (repo root, on the device): bash docs/results/gpu_s14/run_s14.sh "$OUT"
set -uo pipefail
OUT=${1:?}
export AB_UNTIL=$(( $(date +%s) + 540 ))
W=/tmp/s14; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $W/info.txt
bash benchmarks/gpu_ab_reproduce.sh $W/b 140 base=.whl/ab/s12.tar.gz s14=.whl/ab/s14.tar.gz:130 warm=.whl/ab/s14.tar.gz:110
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $W/info.txt
python docs/results/gpu_s10/compare.py base=/tmp/paper_base s14=/tmp/paper_s14 warm=/tmp/paper_warm 2>&1 | tee $W/compare.txt
for n in base s14 warm; do
  mkdir -p $W/r_$n; for f in results.json tables.md stages/timings.json; do [ -f /tmp/paper_$n/$f ] && cp /tmp/paper_$n/$f $W/r_$n/; done
done
(cd /tmp && tar czf $OUT/all.tgz s14)
ls -la $OUT; du -sh $OUT/all.tgz
