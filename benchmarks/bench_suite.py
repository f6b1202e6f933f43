"""Benchmark: the test suite's wall time, its slowest tests, and how much of it is XLA compilation.

Runs pytest with tests/conftest.py's compile report (``--compile-report-json``) and prints the
wall time, the outcome, the compile count (programs built, and how many came from the run's
persistent cache) and compile seconds, the slowest tests and files, each with its wall and CPU
seconds (the CPU seconds of a test's own process hold up on a shared machine; wall seconds do not).

Usage::

    python benchmarks/bench_suite.py                      # the README's command: -n 2 -m "not slow"
    python benchmarks/bench_suite.py tests/test_tune.py   # a subset
    python benchmarks/bench_suite.py --workers 0 --top 10 --out suite.json

A run starts cold (a new, empty persistent cache, as on CI); ``--warm DIR`` keeps the cache in DIR
(``SOFTFORCE_TEST_CACHE_DIR``), so a second run with the same DIR shows the warm suite.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_suite(paths, *, workers: int = 2, marker: str = "not slow", warm_dir: str | None = None, top: int = 20) -> dict:
    """Run pytest on `paths` (all of testpaths when empty) with the compile report; the report plus the run's facts."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--compile-report-json", str(report),
               "--compile-report-top", str(top)]
        if workers:
            cmd += ["-n", str(workers)]
        if marker:
            cmd += ["-m", marker]
        cmd += list(paths)
        env = {k: v for k, v in os.environ.items() if k not in ("SOFTFORCE_TEST_SESSION_CACHE", "SOFTFORCE_TEST_CACHE_DIR")}
        if warm_dir:
            env["SOFTFORCE_TEST_CACHE_DIR"] = str(Path(warm_dir).resolve())
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        load1 = os.getloadavg()
        tail = [line for line in p.stdout.splitlines() if line.strip()][-1:] or [""]
        if not report.exists():
            raise SystemExit(f"pytest wrote no compile report (exit {p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
        out = json.loads(report.read_text())
    out.update({
        "command": " ".join(cmd[1:]),
        "exit_code": p.returncode,
        "outcome": tail[0].strip("= "),
        "wall_s": wall,
        "load_before": load0,
        "load_after": load1,
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "cache": f"warm: {warm_dir}" if warm_dir else "cold (a new cache for the run)",
    })
    return out


DURATIONS = ROOT / "tests" / "scope_durations.json"
"""Seconds per ``--dist loadscope`` scope (a module, or a class) of a recorded run: tests/conftest.py
hands the longest scopes to the workers first, so that neither worker is left with a long one at the end."""


def scope_of(nodeid: str) -> str:
    """The xdist ``loadscope`` scope of a test: its module, or its class (``path::Class``)."""
    return nodeid.split("[", 1)[0].rsplit("::", 1)[0]


def write_durations(r: dict) -> None:
    """Update `DURATIONS` from a report: seconds (setup + call + teardown) per scope, largest first.

    Scopes the report did not run keep their recorded seconds, so a run of one tier (``-m e2e``, say)
    leaves the other's order as it was.
    """
    per: dict[str, float] = {}
    for nodeid, t in r["tests"].items():
        per[scope_of(nodeid)] = per.get(scope_of(nodeid), 0.0) + t["duration_s"]
    try:
        kept = json.loads(DURATIONS.read_text())["seconds"]
    except (OSError, ValueError, KeyError):
        kept = {}
    rows = dict(sorted(((k, round(v, 1)) for k, v in (kept | per).items()), key=lambda kv: -kv[1]))
    DURATIONS.write_text(json.dumps({"recorded": r["date"], "machine": r["machine"], "seconds": rows}, indent=1) + "\n")
    print(f"wrote {DURATIONS.relative_to(ROOT)} ({len(rows)} scopes)")


def print_report(r: dict, top: int = 20) -> None:
    print(f"{r['command']}")
    print(f"  {r['outcome']}  (exit {r['exit_code']})")
    print(f"  wall {r['wall_s']:.1f} s; tests {r['test_s']:.1f} s wall, {r['test_cpu_s']:.1f} s CPU; load average "
          f"{r['load_before'][0]:.1f} before, {r['load_after'][0]:.1f} after ({r['machine']}); {r['cache']}")
    print(f"  compilation: {r['compile_s']:.1f} s, {r['compiles']} programs, {r['cache_hits']} from the run's persistent cache")
    for nodeid, t in r["tests"].items():
        if t.get("failure"):
            print(f"\n  FAILED {nodeid}:\n" + "\n".join("    " + line for line in t["failure"].splitlines()[-25:]))
    print(f"\n{'wall s':>7} {'cpu s':>7} {'programs':>8} {'compile s':>9}  slowest tests")
    for nodeid, t in sorted(r["tests"].items(), key=lambda kv: -kv[1]["duration_s"])[:top]:
        print(f"{t['duration_s']:7.1f} {t['cpu_s']:7.1f} {t['compiles']:8d} {t['compile_s']:9.1f}  {nodeid}")
    print(f"\n{'wall s':>7} {'cpu s':>7} {'programs':>8} {'compile s':>9}  slowest files (tests)")
    for path, f in sorted(r["files"].items(), key=lambda kv: -kv[1]["duration_s"])[:top]:
        print(f"{f['duration_s']:7.1f} {f['cpu_s']:7.1f} {f['compiles']:8d} {f['compile_s']:9.1f}  {path} ({f['tests']})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="*", help="test files or folders (default: the configured testpaths)")
    ap.add_argument("--workers", type=int, default=2, help="pytest-xdist workers (0: one process)")
    ap.add_argument("--marker", default="not slow", help="pytest -m expression ('' for every test)")
    ap.add_argument("--warm", metavar="DIR", default=None, help="keep the persistent compilation cache in DIR")
    ap.add_argument("--top", type=int, default=20, help="tests and files listed")
    ap.add_argument("--out", metavar="JSON", default=None, help="also write the whole report as JSON")
    ap.add_argument("--write-durations", action="store_true",
                    help=f"write each scheduling scope's seconds to {DURATIONS.relative_to(ROOT)} (the suite runs the long ones first)")
    a = ap.parse_args(argv)
    r = run_suite(a.paths, workers=a.workers, marker=a.marker, warm_dir=a.warm, top=a.top)
    print_report(r, a.top)
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=1))
    if a.write_durations:
        write_durations(r)
    return 0 if r["exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
