"""How softforce compiles MJX-sized programs: `fast_jit` and the CPU compiler options it passes.

XLA's newer CPU fusion emitters compile MJX's many small fused loops into slow code: with them off,
an MJX rollout on a CPU runs 100-500x faster and compiles 1.5-2x faster (docs/plants.md). LLVM's
expensive passes are off too: a 200-period MJX rollout then compiles in 3.7 s instead of 4.7 s and
runs as fast, with the same bits (tests/test_cache.py checks a rollout and its gradient). `fast_jit`
passes that option per compilation, so a job gets it without changing the process's ``XLA_FLAGS``
(`softforce._startup` sets the same flag for a whole process when JAX has not started yet).
This module imports JAX only, not MJX: the jobs compile with it whichever plant they run.
"""

from __future__ import annotations

import jax

__all__ = ["cpu_compiler_options", "fast_jit"]

_CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False, "xla_llvm_disable_expensive_passes": True}


def cpu_compiler_options() -> dict:
    """XLA compiler options for MJX work: the CPU ones when the default backend is the CPU, else {}.

    Use as ``jax.jit(fn, compiler_options=cpu_compiler_options())`` (or `fast_jit`).

    Examples:
      >>> opts = cpu_compiler_options()
      >>> sorted(opts) if jax.default_backend() == "cpu" else ["not the CPU"]
      ['xla_cpu_use_fusion_emitters', 'xla_llvm_disable_expensive_passes']
    """
    return dict(_CPU_OPTIONS) if jax.default_backend() == "cpu" else {}


def fast_jit(fn, **kwargs):
    """`jax.jit` with `cpu_compiler_options` (a no-op difference off the CPU).

    Args:
      fn: the function to compile.
      **kwargs: further `jax.jit` arguments (``static_argnums``, ``donate_argnums``, ...).

    Examples:
      >>> double = fast_jit(lambda x: 2.0 * x)
      >>> float(double(3.0))
      6.0
    """
    return jax.jit(fn, compiler_options=cpu_compiler_options(), **kwargs)
