"""Benchmark: `softforce reproduce` stage by stage, with the XLA compilation time inside each stage.

Runs `softforce.jobs.reproduce.reproduce` into ``--out`` (a rerun into the same folder times only the
stages that are not finished, so deleting ``stages/NAME.json`` re-times one stage) and listens to
JAX's compile events (`jax.monitoring`) to split each stage's wall time into compilation (tracing,
lowering and the XLA backend) and the rest (running, host work, writing).

Usage::

    python benchmarks/bench_reproduce.py --scale paper --out /tmp/paper [--json timings.json]
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import jax
from jax import monitoring

from softforce.jobs.reproduce import SCALES, reproduce

COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="cpu")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", default=None, help="write the timings here")
    args = ap.parse_args()

    lock = threading.Lock()
    stage = ["setup"]
    per_stage: dict[str, dict[str, float]] = {}
    marks: list[tuple[str, float]] = []

    def on_duration(event, duration_secs, **_):
        if event in COMPILE_EVENTS:
            # softforce.jit.CompileAhead's threads compile later stages' programs while earlier stages run (and
            # between them); the same threads compile a stage's own programs inside tune and evaluate
            ahead = (threading.current_thread().name.startswith("softforce-compile")
                     and stage[0] not in ("tune", "tune_ac", "evaluate"))
            with lock:
                d = per_stage.setdefault("ahead (beside the earlier stages)" if ahead else stage[0], {})
                key = event.rsplit("/", 1)[-1].replace("_duration", "_s")
                d[key] = d.get(key, 0.0) + duration_secs
                d["compiles"] = d.get("compiles", 0) + (event == COMPILE_EVENTS[-1])

    monitoring.register_event_duration_secs_listener(on_duration)

    def log(msg):
        if msg.startswith("[") and msg.endswith("] ..."):
            stage[0] = msg[1:-5]
            marks.append((stage[0], time.perf_counter()))
        elif "finished in" in msg and msg.startswith("["):
            stage[0] = "report"
            marks.append(("report", time.perf_counter()))
        print(msg, flush=True)

    t0 = time.perf_counter()
    res = reproduce(args.out, SCALES[args.scale], progress=False, log=log)
    total = time.perf_counter() - t0
    walls = {k: v for k, v in res["timings_s"].items() if k != "background"}  # the run's own thread
    background = res["timings_s"].get("background", {})  # parts of stages run in reproduce's background thread
    walls["setup"] = round(marks[0][1] - t0, 3) if marks else None
    walls["report"] = round(t0 + total - marks[-1][1], 3) if marks and marks[-1][0] == "report" else None
    rows = {}
    for name in [n for n in walls if n not in per_stage]:
        per_stage[name] = {}  # a stage that compiled nothing (its programs were compiled earlier)
    for name, d in per_stage.items():
        comp = sum(v for k, v in d.items() if k.endswith("_s"))
        rows[name] = {"wall_s": walls.get(name), "compile_s": round(comp, 2)} | {k: round(v, 2) for k, v in d.items()}
    report = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "scale": args.scale,
              "total_s": round(total, 1), "date": time.strftime("%Y-%m-%d"), "stages": rows, "background_s": background}
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
