"""Benchmark: how long a fresh process takes to import softforce, and where the time goes.

Every softforce command, every subprocess the test suite starts and every xdist worker pays this before it
does any work. Each round starts one fresh interpreter per environment and command, in turn (so the
machine's drift meets every environment alike), and times it whole; the table gives each one's median and
its ratio to the first environment's. ``--peer NAME=DIR`` adds an environment: the same interpreter with
DIR first on ``PYTHONPATH`` (for example another version of one dependency, ``pip install --no-deps
--target DIR pkg==X``). ``--importtime`` prints the slowest imports of one ``import softforce``
(``python -X importtime``).

Usage::

    python benchmarks/bench_startup.py --rounds 10 --out startup.json
    python benchmarks/bench_startup.py --peer ml_dtypes-0.7=/tmp/ml07 --importtime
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
import time

COMMANDS = {
    "import softforce": [sys.executable, "-c", "import softforce"],
    "import softforce.cli": [sys.executable, "-c", "import softforce.cli"],
    "softforce --help": [sys.executable, "-m", "softforce", "--help"],
}


def _env(pythonpath: str | None) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pythonpath, env.get("PYTHONPATH", "")) if p)
    return env


def _versions(env: dict) -> str:
    code = ("import ml_dtypes, numpy, jax; print(f'jax {jax.__version__} numpy {numpy.__version__} "
            "ml_dtypes {ml_dtypes.__version__}')")
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.strip()


def _time(cmd: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, capture_output=True, check=True)
    return time.perf_counter() - t0


def _importtime(env: dict, top: int) -> list[tuple[float, str]]:
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", "import softforce"], env=env, capture_output=True, text=True, check=True)
    rows = []
    for line in p.stderr.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and parts[0].startswith("import time:") and parts[1].strip().isdigit():
            rows.append((int(parts[0].split(":")[1]) / 1e6, parts[2].rstrip()))  # self time, module
    return sorted(rows, reverse=True)[:top]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--peer", action="append", default=[], metavar="NAME=DIR", help="another environment: DIR first on PYTHONPATH")
    ap.add_argument("--importtime", action="store_true", help="also list the slowest imports (self time) of each environment")
    ap.add_argument("--out", default=None, help="write the results as JSON")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error(f"--rounds must be at least 1, got {args.rounds}")
    envs = {"this environment": None}
    for spec in args.peer:
        name, sep, path = spec.partition("=")
        if not sep or not name or not os.path.isdir(path):
            ap.error(f"--peer wants NAME=DIR with an existing folder DIR, got {spec!r}")
        envs[name] = path
    versions = {name: _versions(_env(path)) for name, path in envs.items()}
    seconds = {name: {c: [] for c in COMMANDS} for name in envs}
    for _ in range(args.rounds):
        for c, cmd in COMMANDS.items():
            for name, path in envs.items():
                seconds[name][c].append(_time(cmd, _env(path)))
    first = next(iter(envs))
    print(f"{platform.machine()}, {os.cpu_count()} cores, {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%dT%H:%MZ}, "
          f"{args.rounds} rounds, load average {os.getloadavg()[0]:.1f}")
    for name in envs:
        print(f"  {name}: {versions[name]}")
    print(f"{'command':<24}" + "".join(f"{name[:28]:>30}" for name in envs))
    for c in COMMANDS:
        cells = []
        for name in envs:
            med = statistics.median(seconds[name][c])
            ratio = med / statistics.median(seconds[first][c])
            cells.append(f"{med:.2f} s" + ("" if name == first else f" ({ratio:.2f})"))
        print(f"{c:<24}" + "".join(f"{cell:>30}" for cell in cells))
    slow = {}
    if args.importtime:
        for name, path in envs.items():
            slow[name] = _importtime(_env(path), 8)
            print(f"slowest imports (self time), {name}:")
            for s, mod in slow[name]:
                print(f"  {s:6.3f} s  {mod.strip()}")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump({"date": datetime.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                       "rounds": args.rounds, "versions": versions, "seconds": seconds,
                       "median_s": {n: {c: round(statistics.median(v), 3) for c, v in d.items()} for n, d in seconds.items()},
                       "slowest_imports_s": slow}, f, indent=1)


if __name__ == "__main__":
    main()
