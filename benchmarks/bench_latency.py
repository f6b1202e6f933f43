"""Latency of one online controller step (`softforce.online.OnlineController.step`), the 125 Hz budget being 8 ms.

Times PI, PI+FF (neural feedforward and online filter) and the actor-critic, one sample at a time
from Python, after warm-up: median and 99th percentile over ``--steps`` calls.

    python benchmarks/bench_latency.py --steps 5000
"""

import argparse
import datetime
import json
import platform
import time

import jax
import numpy as np

from softforce import model, signal
from softforce._io import versions
from softforce.control import ActorCriticController, ActorCriticParams, FeedforwardParams, FeedforwardPIController, PIController, PIParams
from softforce.online import OnlineController


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=5000)
    a = ap.parse_args()
    neural = model.SpongeModel.init(jax.random.key(0)).params
    coeffs = signal.butterworth_coeffs(0.5, 125.0, 2)
    cases = {
        "PI": OnlineController(PIController(), PIParams(1e-3, 1e-2)),
        "PI+FF": OnlineController(FeedforwardPIController(), FeedforwardParams(1e-3, 1e-2, neural, coeffs, warmup_samples=0)),
        "AC (learning)": OnlineController(ActorCriticController(), ActorCriticParams(actor_lr=1e-10)),
    }
    rng = np.random.default_rng(0)
    print(json.dumps({"date": datetime.date.today().isoformat(), "cpu": platform.processor() or platform.machine(),
                      "devices": [str(d) for d in jax.devices()], "versions": versions()}))
    print(f"{'controller':16s}{'median (us)':>14s}{'p99 (us)':>12s}")
    for name, c in cases.items():
        for _ in range(200):
            c.step(rng.normal(), 1e-3 * rng.normal(), 1.0)
        dt = np.empty(a.steps)
        for i in range(a.steps):
            f, z = rng.normal(), 1e-3 * rng.normal()
            t0 = time.perf_counter()
            c.step(f, z, 1.0)
            dt[i] = time.perf_counter() - t0
        print(f"{name:16s}{np.median(dt) * 1e6:14.1f}{np.quantile(dt, 0.99) * 1e6:12.1f}")


if __name__ == "__main__":
    main()
