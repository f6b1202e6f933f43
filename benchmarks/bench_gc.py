"""Benchmark: the time Python's garbage collector takes in a softforce command, by collector setting.

Each run is a fresh process that runs ``softforce.cli.main`` on a command into a new output folder with
no compilation cache (everything traced, lowered and compiled), with a `gc.callbacks` hook that times
every collection. Settings: ``defaults`` (Python's, ``SOFTFORCE_GC_DEFAULTS=1``) and each
``--thresholds A,B,C`` given (`softforce._startup.collect_less` with those values in place of
`softforce._startup.GC_THRESHOLDS`; ``shipped`` is the value as shipped). Rounds alternate the settings,
so the machine's drift meets each alike. Printed per setting: the median wall time, the seconds in
collections and their count per generation, and the peak resident memory.

Usage::

    python benchmarks/bench_gc.py --rounds 2 --thresholds shipped --thresholds 50000,20,100 --out gc.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_cache import COMMANDS as _CACHE_COMMANDS  # noqa: E402 - the same small commands as the cache benchmark

COMMANDS = {name: _CACHE_COMMANDS[name] for name in ("sweep", "tune", "reproduce")}

_RUN = r"""
import gc, json, resource, sys, time
hook = {"s": 0.0, "n": [0, 0, 0], "t0": 0.0}
def cb(phase, info):
    if phase == "start":
        hook["t0"] = time.perf_counter()
    else:
        hook["s"] += time.perf_counter() - hook["t0"]; hook["n"][info["generation"]] += 1
gc.callbacks.append(cb)
t0 = time.perf_counter()
import softforce._startup as st, softforce.cli as cli
thresholds = json.loads(sys.argv[1])
if thresholds:
    st.GC_THRESHOLDS = tuple(thresholds)
rc = cli.main(sys.argv[2:])
print("BENCH_GC " + json.dumps({"rc": rc, "wall_s": time.perf_counter() - t0, "gc_s": hook["s"], "collections": hook["n"],
                                "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _run(command: str, thresholds) -> dict:
    out = tempfile.mkdtemp(prefix=f"bench-gc-{command}-")
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "SOFTFORCE_GC_DEFAULTS")}
    env["SOFTFORCE_NO_CACHE"] = "1"
    if thresholds is None:
        env["SOFTFORCE_GC_DEFAULTS"] = "1"
    p = subprocess.run([sys.executable, "-c", _RUN, json.dumps(thresholds or []), *COMMANDS[command], "--out", out],
                       env=env, capture_output=True, text=True)
    line = next((ln for ln in p.stdout.splitlines() if ln.startswith("BENCH_GC ")), None)
    if p.returncode != 0 or line is None:
        raise SystemExit(f"{command} failed (exit {p.returncode}):\n{p.stdout[-2000:]}{p.stderr[-2000:]}")
    return json.loads(line[len("BENCH_GC "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", default="reproduce", help=f"comma-separated, of {sorted(COMMANDS)}")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--thresholds", action="append", default=[], metavar="A,B,C|shipped",
                    help="a collect_less setting to run beside Python's defaults (repeatable; default: shipped)")
    ap.add_argument("--out", default=None, help="write the runs as JSON")
    args = ap.parse_args()
    commands = [c.strip() for c in args.commands.split(",") if c.strip()]
    bad = [c for c in commands if c not in COMMANDS]
    if bad or args.rounds < 1:
        ap.error(f"--commands takes {sorted(COMMANDS)} (got {bad}); --rounds at least 1")
    settings = {"defaults": None}
    for t in args.thresholds or ["shipped"]:
        if t == "shipped":
            settings["shipped"] = []  # collect_less as shipped
            continue
        try:
            values = [int(v) for v in t.split(",")]
        except ValueError:
            values = []
        if len(values) != 3 or min(values) < 1:
            ap.error(f"--thresholds wants three positive integers A,B,C or 'shipped', got {t!r}")
        settings[t] = values
    runs = {c: {name: [] for name in settings} for c in commands}
    for _ in range(args.rounds):
        for c in commands:
            for name, th in settings.items():
                runs[c][name].append(_run(c, th))
    print(f"{platform.machine()}, {os.cpu_count()} cores, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%dT%H:%MZ}, "
          f"{args.rounds} rounds, no compilation cache")
    for c in commands:
        for name in settings:
            r = runs[c][name]
            med = lambda k: statistics.median(x[k] for x in r)  # noqa: E731
            print(f"{c:<10} {name:<14} wall {med('wall_s'):6.1f} s   in collections {med('gc_s'):5.2f} s "
                  f"({'/'.join(str(int(statistics.median(x['collections'][g] for x in r))) for g in range(3))} by generation)   "
                  f"peak memory {med('peak_rss_mib'):6.0f} MiB")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump({"date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                       "settings": settings, "runs": runs}, f, indent=1)


if __name__ == "__main__":
    main()
