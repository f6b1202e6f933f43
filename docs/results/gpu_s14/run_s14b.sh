#!/usr/bin/env bash
# Session 14's second device call: `softforce reproduce --scale paper` of the twelfth session's code (base,
# .whl/ab/s12.tar.gz) and of this session's final code twice (s14b, s14c: the same archive, each cold on its own
# empty cache), then s14b warm on its cache into a new folder (benchmarks/gpu_ab_reproduce.sh); compare.py over the
# four output folders. Everything worth keeping goes into $OUT/all.tgz.
# Usage (repo root, on the device): bash docs/results/gpu_s14/run_s14b.sh "$OUT"
set -uo pipefail
OUT=${1:?}
export AB_UNTIL=$(( $(date +%s) + 560 ))
W=/tmp/s14b; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $W/info.txt
bash benchmarks/gpu_ab_reproduce.sh $W/b 130 base=.whl/ab/s12.tar.gz s14b=.whl/ab/s14b.tar.gz:110 s14c=.whl/ab/s14c.tar.gz:110 warm=.whl/ab/s14b.tar.gz:100
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $W/info.txt
python docs/results/gpu_s10/compare.py base=/tmp/paper_base s14b=/tmp/paper_s14b s14c=/tmp/paper_s14c warm=/tmp/paper_warm 2>&1 | tee $W/compare.txt
for n in base s14b s14c warm; do
  mkdir -p $W/r_$n; for f in results.json tables.md stages/timings.json; do [ -f /tmp/paper_$n/$f ] && cp /tmp/paper_$n/$f $W/r_$n/; done
done
(cd /tmp && tar czf $OUT/all.tgz s14b)
ls -la $OUT; du -sh $OUT/all.tgz
