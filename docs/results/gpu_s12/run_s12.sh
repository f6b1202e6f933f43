#!/usr/bin/env bash
# Session 12's one device call: `softforce reproduce --scale paper` of one commit (archive .whl/ab/s12.tar.gz):
# cold on an empty cache (base), warm on that cache into a new folder (warm), then cold twice with XLA's GPU
# determinism flags, each on its own empty cache (det1, det2), via benchmarks/gpu_ab_reproduce.sh; then
# compare.py over the four output folders. Everything worth keeping goes into $OUT/all.tgz.
# Usage (repo root, on the device): bash docs/results/gpu_s12/run_s12.sh "$OUT" "<XLA flags>"
set -uo pipefail
OUT=${1:?}; FLAGS=${2:?}
export AB_UNTIL=$(( $(date +%s) + 550 ))
W=/tmp/s12; mkdir -p $W
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; date -u +%FT%TZ; } | tee $W/info.txt
cp .whl/ab/s12.tar.gz .whl/ab/s12det1.tar.gz; cp .whl/ab/s12.tar.gz .whl/ab/s12det2.tar.gz
bash benchmarks/gpu_ab_reproduce.sh $W/b 140 base=.whl/ab/s12.tar.gz warm=.whl/ab/s12.tar.gz:110
python3 -m pip list 2>/dev/null | grep -i -E "^(jax|jaxlib|flax|optax|mujoco)" >> $W/info.txt
# the flags must parse and compile a scatter on the GPU, else stop before the det runs
PYTHONPATH=/tmp/site XLA_FLAGS="$FLAGS" python -c "
import jax, jax.numpy as jnp
x = jax.jit(lambda v, i: jnp.zeros(8).at[i].add(v))(jnp.ones(3), jnp.array([1, 1, 2]))
print('flags ok:', jax.devices(), x)" 2>&1 | tail -3 | tee -a $W/info.txt
if [ "${PIPESTATUS[0]}" = 0 ]; then
  XLA_FLAGS="$FLAGS" bash benchmarks/gpu_ab_reproduce.sh $W/d 150 det1=.whl/ab/s12det1.tar.gz det2=.whl/ab/s12det2.tar.gz
  echo "XLA_FLAGS for det1/det2: $FLAGS" >> $W/info.txt
else
  echo "flag check failed: det1/det2 not run" | tee -a $W/info.txt
fi
python docs/results/gpu_s10/compare.py base=/tmp/paper_base warm=/tmp/paper_warm det1=/tmp/paper_det1 det2=/tmp/paper_det2 2>&1 | tee $W/compare.txt
for n in base warm det1 det2; do
  mkdir -p $W/r_$n; for f in results.json tables.md stages/timings.json; do [ -f /tmp/paper_$n/$f ] && cp /tmp/paper_$n/$f $W/r_$n/; done
done
(cd /tmp && tar czf $OUT/all.tgz s12)
ls -la $OUT; du -sh $OUT/all.tgz
