#!/usr/bin/env bash
# Session 14's fourth device call: XLA's GPU command buffers (CUDA graphs) around while loops and conditionals.
# `softforce reproduce --scale paper` of this session's final code (f381df0), cold with XLA's default flags (def),
# then cold and warm with $FLAGS (cb, cbwarm), each cold run on its own empty cache (benchmarks/gpu_ab_reproduce.sh);
# compare.py over the three folders. Everything worth keeping goes into $OUT/all.tgz.
# Usage (repo root, on the device): bash docs/results/gpu_s14/run_s14d.sh "$OUT" "<XLA flags>"
set -uo pipefail
OUT=${1:?}; FLAGS=${2:?}
export AB_UNTIL=$(( $(date +%s) + 500 ))
W=/tmp/s14d; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $W/info.txt
bash benchmarks/gpu_ab_reproduce.sh $W/b 110 def=.whl/ab/s14b.tar.gz
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $W/info.txt
PYTHONPATH=/tmp/site XLA_FLAGS="$FLAGS" python -c "
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jax.lax.fori_loop(0, 100, lambda i, v: jnp.where(v.sum() > 0, v * 0.99 + 1.0, v - 1.0), x))
print('flags ok:', jax.devices(), float(f(jnp.ones(8)).sum()))" 2>&1 | tail -3 | tee -a $W/info.txt
if [ "${PIPESTATUS[0]}" = 0 ]; then
  XLA_FLAGS="$FLAGS" bash benchmarks/gpu_ab_reproduce.sh $W/f 110 cb=.whl/ab/s14cb.tar.gz cbwarm=.whl/ab/s14cb.tar.gz:100
  echo "XLA_FLAGS for cb/cbwarm: $FLAGS" >> $W/info.txt
else
  echo "flag check failed: cb/cbwarm not run" | tee -a $W/info.txt
fi
python docs/results/gpu_s10/compare.py def=/tmp/paper_def cb=/tmp/paper_cb cbwarm=/tmp/paper_cbwarm 2>&1 | tee $W/compare.txt | grep -E "^--|timings_s"
for n in def cb cbwarm; do
  mkdir -p $W/r_$n; for f in results.json tables.md stages/timings.json; do [ -f /tmp/paper_$n/$f ] && cp /tmp/paper_$n/$f $W/r_$n/; done
done
(cd /tmp && tar czf $OUT/all.tgz s14d)
cat $W/b/card.txt $W/f/card.txt 2>/dev/null | grep rc=
