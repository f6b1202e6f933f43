"""Benchmark: a command's wall time with a cold and a warm persistent compilation cache.

For each command (a small ``softforce sweep``, a small ``softforce tune``, ``softforce reproduce
--scale tiny``) and each round: the command into a new output folder with a new, empty cache folder
(cold), then again into another new output folder with the same cache folder (warm). Each run is a
fresh process, timed whole (interpreter start, imports, compilation, work, writing); the
``compilation:`` line of its summary gives its compile seconds and programs. The warm run's
results must be the cold run's, byte for byte (``results.csv``, ``tuned.json`` less its timings,
``results.json`` less its timings): checked and printed.

Usage::

    python benchmarks/bench_cache.py                     # every command, 2 rounds
    python benchmarks/bench_cache.py --commands sweep --rounds 1 --out cache.json

Prints one row per run and, for each round, three ratios to the cold run: the warm run's wall time, its
compile seconds against the cold run's, and its wall time less its compile seconds (start, imports and the
work, which no cache removes: the floor of the first ratio); ``--out`` writes it all as JSON.

Each run also accounts for its time by phase: the seconds to import ``softforce.cli`` (the interpreter's
start excluded), and JAX's own tracing, lowering and XLA seconds (``jax.monitoring`` durations, summed over
threads: with programs compiled in parallel they can add up to more than the wall time), and for a warm run
the part of XLA's seconds spent loading executables from the cache. ``sweep-default`` and ``tune-default``
are the commands with their defaults, as a user first runs them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = {
    "sweep": ["sweep", "--kp", "1e-3,3e-3", "--ki", "1e-2,3e-2", "--references", "sinusoid/old,step/old", "--seeds", "2",
              "--steps", "1100", "--chunk-size", "16", "--no-progress", "--no-plots"],
    "tune": ["tune", "--steps", "300", "--iterations", "5", "--batch", "1", "--gradient-seeds", "2", "--no-progress"],
    "reproduce": ["reproduce", "--scale", "tiny"],
    "reproduce-cpu": ["reproduce"],
    "sweep-default": ["sweep", "--no-progress"],
    "tune-default": ["tune", "--no-progress"],
}
"""The commands measured (``--out DIR`` is added), small enough for a 2-core CPU (``reproduce-cpu``: the default run)."""

_PROBE = """
import json, sys, threading, time
t0 = time.perf_counter()
from jax import monitoring
phases, lock = {}, threading.Lock()
def _on(event, duration_s, **_):
    with lock:
        phases[event] = phases.get(event, 0.0) + duration_s
monitoring.register_event_duration_secs_listener(_on)
from softforce import cli
t1 = time.perf_counter()
try:
    status = cli.main(sys.argv[1:])
finally:
    names = {"/jax/core/compile/jaxpr_trace_duration": "trace_s", "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
             "/jax/core/compile/backend_compile_duration": "xla_s", "/jax/compilation_cache/cache_retrieval_time_sec": "load_s"}
    doc = {v: round(phases.get(k, 0.0), 3) for k, v in names.items()} | {"import_s": round(t1 - t0, 3)}
    print("BENCH_PHASES " + json.dumps(doc), file=sys.stderr, flush=True)
sys.exit(status)
"""
"""What each run executes (``python -c _PROBE <command>``): ``softforce.cli.main``, with JAX's compile durations summed."""

_LINE = re.compile(r"compilation: ([0-9.]+) s \((\d+) programs, (\d+) from the cache\)")
_TIMINGS = ("timings_s", "wall_s", "compile_s")


def _results(name: str, out: Path):
    """What a run computed, less its timings: to compare a warm run with its cold one."""
    name = name.split("-")[0]
    if name == "sweep":
        return (out / "results.csv").read_bytes()
    doc = json.loads((out / ("tuned.json" if name == "tune" else "results.json")).read_text())

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in _TIMINGS}
        return [strip(v) for v in x] if isinstance(x, list) else x

    return strip(doc)


def run(name: str, out: Path, cache: Path) -> dict:
    """One run of `name` into `out` with the cache folder `cache`, in a fresh process."""
    env = {k: v for k, v in os.environ.items() if k not in ("SOFTFORCE_NO_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    env["SOFTFORCE_CACHE_DIR"] = str(cache)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _PROBE, *COMMANDS[name], "--out", str(out)], env=env,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"softforce {name} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    m = _LINE.findall(p.stdout)
    compile_s, programs, hits = (float(m[-1][0]), int(m[-1][1]), int(m[-1][2])) if m else (float("nan"), -1, -1)
    phases = [json.loads(line.split(" ", 1)[1]) for line in p.stderr.splitlines() if line.startswith("BENCH_PHASES ")]
    return {"wall_s": wall, "compile_s": compile_s, "programs": programs, "cache_hits": hits, "load_before": load,
            "phases": phases[-1] if phases else {}}


def bench(names, rounds: int) -> list[dict]:
    rows = []
    for r in range(rounds):
        for name in names:
            with tempfile.TemporaryDirectory(prefix="softforce-bench-cache-") as tmp:
                tmp = Path(tmp)
                cold = run(name, tmp / "cold", tmp / "cache")
                warm = run(name, tmp / "warm", tmp / "cache")
                same = _results(name, tmp / "cold") == _results(name, tmp / "warm")
                size = sum(f.stat().st_size for f in (tmp / "cache").rglob("*") if f.is_file())
            row = {"command": name, "round": r + 1, "cold": cold, "warm": warm, "ratio": warm["wall_s"] / cold["wall_s"],
                   # compiling, warm against cold: what the cache takes away (it still traces and lowers each program)
                   "compile_ratio": warm["compile_s"] / cold["compile_s"],
                   # the warm run's wall ratio if loading its programs cost nothing: start, imports and the work itself
                   "floor_ratio": (warm["wall_s"] - warm["compile_s"]) / cold["wall_s"],
                   "same_results": same, "cache_bytes": size}
            rows.append(row)
            for kind in ("cold", "warm"):
                x = row[kind]
                print(f"{name:13s} round {r + 1} {kind}: {x['wall_s']:6.1f} s wall, compilation {x['compile_s']:5.1f} s "
                      f"({x['programs']} programs, {x['cache_hits']} from the cache), load {x['load_before']:.1f}", flush=True)
                ph = x["phases"]
                print(f"{'':13s} phases: import {ph.get('import_s', float('nan')):.2f} s, trace {ph.get('trace_s', float('nan')):.2f} s, "
                      f"lower {ph.get('lower_s', float('nan')):.2f} s, XLA {ph.get('xla_s', float('nan')):.2f} s "
                      f"(loading from the cache {ph.get('load_s', float('nan')):.2f} s)", flush=True)
            print(f"{name:13s} round {r + 1} warm/cold {row['ratio']:.2f} (compiling {row['compile_ratio']:.2f}; the rest of "
                  f"the warm run alone {row['floor_ratio']:.2f}); same results: {same}; cache {size / 2**20:.1f} MiB", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--commands", default=",".join(COMMANDS), help=f"comma-separated, of {', '.join(COMMANDS)}")
    ap.add_argument("--rounds", type=int, default=2, help="cold-then-warm pairs per command")
    ap.add_argument("--out", metavar="JSON", default=None, help="also write the runs as JSON")
    a = ap.parse_args(argv)
    names = [n.strip() for n in a.commands.split(",") if n.strip()]
    unknown = [n for n in names if n not in COMMANDS]
    if unknown:
        ap.error(f"unknown command {unknown[0]!r}; allowed: {', '.join(COMMANDS)}")
    rows = bench(names, a.rounds)
    if a.out:
        doc = {"date": datetime.date.today().isoformat(), "machine": f"{platform.processor() or platform.machine()}, "
               f"{os.cpu_count()} cores", "commands": {n: COMMANDS[n] for n in names}, "runs": rows}
        Path(a.out).write_text(json.dumps(doc, indent=1))
    return 0 if all(r["same_results"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
