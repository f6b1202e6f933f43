#!/usr/bin/env bash
# `softforce reproduce --scale paper` of several commits on one card, in one device call, each with its own empty
# compilation cache (benchmarks/bench_reproduce.py: every stage's wall and compile seconds, as JSON).
# Prepare here, once (ignored by git; .whl is what the device call carries):
#   mkdir -p .whl/ab && for c in OLD NEW; do git archive --format=tar.gz -o .whl/ab/$c.tar.gz $c; done
# On the device (no network: the trees run from PYTHONPATH; mujoco, mujoco-mjx and trimesh from carried wheels):
#   bash benchmarks/gpu_ab_reproduce.sh "$OUT" 165 .whl/ab/OLD.tar.gz .whl/ab/NEW.tar.gz
# Arguments: the output folder, the seconds each run may take at most (keep their sum under the call's limit),
# then the archives, run in the order given. Writes card.txt (card, date, versions, each run's exit status) and
# NAME.json / NAME.log per archive.
set -uo pipefail
OUT=${1:?output folder}; CAP=${2:?seconds per run}; shift 2
mkdir -p "$OUT"
pip install -q --no-deps .whl/mujoco-*.whl .whl/mujoco_mjx-*.whl .whl/trimesh-*.whl 2>&1 | tail -1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/card.txt"
date -u +%FT%TZ >> "$OUT/card.txt"
python -c "import jax, flax; print(jax.__version__, flax.__version__, jax.devices())" >> "$OUT/card.txt" 2>&1
for archive in "$@"; do
  name=$(basename "$archive" .tar.gz); tree=/tmp/ab_$name
  mkdir -p "$tree" && tar -xzf "$archive" -C "$tree"
  (cd "$tree" && PYTHONUNBUFFERED=1 PYTHONPATH=$tree SOFTFORCE_CACHE_DIR=/tmp/cache_$name JAX_COMPILATION_CACHE_DIR=/tmp/cache_$name \
    timeout "$CAP" python benchmarks/bench_reproduce.py --scale paper --out "/tmp/paper_$name" --json "$OUT/$name.json" > "$OUT/$name.log" 2>&1
   echo "$name rc=$? $(date -u +%T)" >> "$OUT/card.txt")
done
cat "$OUT/card.txt"
