"""Closed-loop physics throughput of softforce's plants and of MuJoCo's C engine on the same UR10 model.

One *physics step* is one 2 ms MuJoCo step (one `mjx.step`-equivalent substep; a 125 Hz control
period is 4 of them). Rows:

* ``mjx_plant``: `MJXPlant.step` vmapped over the batch: contact layer, velocity interface,
  sensors, health flags; physics steps/s = batch x control steps x 4 / wall time.
* ``mjx_bare``: the bare arm, `mjx.step` vmapped with a constant joint-velocity command.
* ``axis_plant``: `AxisPlant.step` vmapped (same contact layer and sensors, 1-DOF arm).
* ``c_loop``: Python loop of `mujoco.mj_step`, single-threaded, bare arm (batch 1).
* ``c_contact``: the MJX plant's loop on the C engine with the numpy contact layer and velocity
  interface (`softforce.plants.mjx.c_reference_rollout`, batch 1).
* ``c_rollout``: `mujoco.rollout` multi-threaded (nthread = cores), open loop, bare arm.

JAX rows are jitted with `softforce.plants.mjx.fast_jit` (on CPU: XLA's fusion emitters off);
``--xla-default`` adds the same rows compiled with XLA's default options for comparison.

Usage::

  python benchmarks/bench_physics.py                       # CPU: batches 1,16,128
  python benchmarks/bench_physics.py --batches 1024,8192,32768 --steps 250 --out bench.json   # GPU
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from softforce.plants import AxisPlant
from softforce.plants.mjx import MJXPlant, c_reference_rollout, cpu_compiler_options

CONFIGS = ("mjx_plant", "mjx_bare", "axis_plant", "c_loop", "c_contact", "c_rollout")


def _command(steps: int, batch: int) -> np.ndarray:
    """Tool speed (m/s), (steps, batch): a 1 Hz press/release of +-6 mm/s, phase-shifted per env."""
    t = np.arange(steps)[:, None] * 0.008
    return 0.006 * np.sin(2 * np.pi * (t + np.linspace(0.0, 1.0, batch, endpoint=False)[None, :]))


def _time_jax(fn, args, repeats):
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best, compile_s


def _jit(fn, default_xla: bool):
    return jax.jit(fn) if default_xla else jax.jit(fn, compiler_options=cpu_compiler_options())


def bench_plant(plant, batch, steps, repeats, default_xla=False):
    params = plant.default_params()
    keys = jax.random.split(jax.random.key(0), batch)
    states = _jit(jax.vmap(plant.reset, in_axes=(None, 0)), default_xla)(params, keys)
    v = jnp.asarray(_command(steps, batch))
    step = jax.vmap(plant.step, in_axes=(None, 0, 0))

    def run(s, v):
        s, obs = jax.lax.scan(lambda s, v: step(params, s, v), s, v)
        return obs.force_n[-1], obs.status[-1]

    wall, comp = _time_jax(_jit(run, default_xla), (states, v), repeats)
    return batch * steps * plant.n_substeps / wall, comp


def bench_mjx_bare(plant, batch, steps, repeats, default_xla=False):
    m = plant.model
    d0 = plant._home
    data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), d0)
    ctrl = jnp.asarray(0.01 * np.sin(np.linspace(0, 2 * np.pi, batch, endpoint=False)))[:, None] * jnp.ones(6)
    data = data.replace(ctrl=ctrl.astype(d0.qpos.dtype))
    step = jax.vmap(lambda d: mjx.step(m, d))

    def run(d):
        d, _ = jax.lax.scan(lambda d, _: (step(d), None), d, None, length=steps * plant.n_substeps)
        return d.qpos

    wall, comp = _time_jax(_jit(run, default_xla), (data,), repeats)
    return batch * steps * plant.n_substeps / wall, comp


def bench_c_loop(plant, steps, repeats):
    m = plant.mj_model
    best = np.inf
    for _ in range(repeats):
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
        d.ctrl[:] = 0.01
        n = steps * plant.n_substeps
        t0 = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
        best = min(best, time.perf_counter() - t0)
    return n / best


def bench_c_contact(plant, steps, repeats):
    params = plant.default_params().replace(latency_steps=0)
    v = _command(steps, 1)[:, 0]
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        c_reference_rollout(plant, params, v)
        best = min(best, time.perf_counter() - t0)
    return steps * plant.n_substeps / best


def bench_c_rollout(plant, batch, steps, repeats, nthread):
    from mujoco import rollout

    m = plant.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.keyframe("home").id)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    n = steps * plant.n_substeps
    init = np.tile(state0, (batch, 1))
    ctrl = np.tile(0.01 * np.sin(np.linspace(0, 2 * np.pi, batch, endpoint=False))[:, None, None], (1, n, m.nu))
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    best = np.inf
    with rollout.Rollout(nthread=nthread) as r:
        r.rollout(m, datas, init, ctrl)  # warm-up (thread pool start)
        for _ in range(repeats):
            t0 = time.perf_counter()
            r.rollout(m, datas, init, ctrl)
            best = min(best, time.perf_counter() - t0)
    return batch * n / best


def environment() -> dict:
    import importlib.metadata as md

    versions = {}
    for name in ["softforce", "jax", "jaxlib", "mujoco", "mujoco-mjx", "numpy"]:
        try:
            versions[name] = md.version(name)
        except md.PackageNotFoundError:
            versions[name] = None
    return {
        "date": datetime.date.today().isoformat(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "versions": versions,
        "compiler_options": cpu_compiler_options(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1,16,128", help="comma-separated batch sizes (default 1,16,128)")
    ap.add_argument("--steps", type=int, default=125, help="control steps (8 ms) per timed run (default 125 = 1 s)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per row; the best is kept (default 3)")
    ap.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated subset of {','.join(CONFIGS)}")
    ap.add_argument("--nthread", type=int, default=os.cpu_count(), help="mujoco.rollout threads (default: cores)")
    ap.add_argument("--xla-default", action="store_true", help="also time the JAX rows with XLA's default options")
    ap.add_argument("--x64", action="store_true", help="float64 (default float32)")
    ap.add_argument("--out", help="write the rows and the environment as JSON here")
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",") if b]
    configs = [c for c in args.configs.split(",") if c]
    unknown = sorted(set(configs) - set(CONFIGS))
    if unknown or not batches or min(batches) < 1 or args.steps < 1:
        ap.error(f"bad --configs {unknown} (allowed: {', '.join(CONFIGS)}) or --batches/--steps")
    if args.x64:
        jax.config.update("jax_enable_x64", True)

    env = environment()
    print(f"# softforce bench_physics {env['date']}  jax {env['versions']['jax']} ({env['jax_backend']}: "
          f"{', '.join(env['jax_devices'])})  mujoco {env['versions']['mujoco']}  mjx {env['versions']['mujoco-mjx']}  "
          f"cpus {env['cpu_count']}  x64 {env['x64']}", flush=True)
    plant, axis = MJXPlant(), AxisPlant()
    rows = []

    def add(config, batch, sps, compile_s=None, xla="fast"):
        row = {"config": config, "batch": batch, "steps": args.steps, "xla": xla,
               "physics_steps_per_s": float(sps), "compile_s": None if compile_s is None else float(compile_s)}
        rows.append(row)
        comp = "" if compile_s is None else f"{compile_s:9.1f}"
        print(f"{config:<12} {xla:<8} {batch:>7}  {sps:>14,.0f}  {comp}", flush=True)

    print(f"{'config':<12} {'xla':<8} {'batch':>7}  {'phys steps/s':>14}  {'compile s':>9}")
    for b in batches:
        variants = [False, True] if args.xla_default else [False]
        for default_xla in variants:
            tag = "default" if default_xla else "fast"
            if "mjx_plant" in configs:
                add("mjx_plant", b, *bench_plant(plant, b, args.steps, args.repeats, default_xla), xla=tag)
            if "mjx_bare" in configs:
                add("mjx_bare", b, *bench_mjx_bare(plant, b, args.steps, args.repeats, default_xla), xla=tag)
            if "axis_plant" in configs:
                add("axis_plant", b, *bench_plant(axis, b, args.steps, args.repeats, default_xla), xla=tag)
        if "c_rollout" in configs:
            add("c_rollout", b, bench_c_rollout(plant, b, args.steps, args.repeats, args.nthread), xla="-")
    if "c_loop" in configs:
        add("c_loop", 1, bench_c_loop(plant, args.steps, args.repeats), xla="-")
    if "c_contact" in configs:
        add("c_contact", 1, bench_c_contact(plant, args.steps, args.repeats), xla="-")

    if args.out:
        with open(args.out, "w") as f:
            json.dump({"environment": env, "args": vars(args), "rows": rows}, f, indent=2)
        print(f"# wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
