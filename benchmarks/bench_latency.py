"""Latency of one online controller step (`softforce.online.OnlineController.step`), the 125 Hz budget being 8 ms.

Times PI, PI+FF (neural feedforward and online filter; also as reloaded by `load_controller`
from a saved folder) and the actor-critic, one sample at a time from Python, after warm-up:
median and 99th percentile over ``--steps`` calls. The last row is the whole host-side loop
body with a real-robot wrapper: ``RTDERobot.read`` + PI+FF step + ``RTDERobot.command`` on a
stand-in of ur-rtde that returns at once (no network, no ``waitPeriod``), i.e. what the host
adds to each 8 ms period besides the RTDE traffic itself. Targets (issue #7): median <= 100 us,
p99 <= 1 ms for one controller step.

    python benchmarks/bench_latency.py --steps 5000
"""

import argparse
import datetime
import json
import os
import platform
import tempfile
import time

import jax
import numpy as np

from softforce import model, signal
from softforce._io import versions
from softforce.control import ActorCriticController, ActorCriticParams, FeedforwardParams, FeedforwardPIController, PIController, PIParams
from softforce.online import OnlineController, load_controller, save_controller
from softforce.robot import RTDERobot

TARGET_MEDIAN_US, TARGET_P99_US = 100.0, 1000.0


class InstantArm:
    """ur-rtde stand-in answering at once (control and receive in one object)."""

    def getActualTCPForce(self):
        return [0.0, 0.0, 2.0, 0.0, 0.0, 0.0]

    def getActualTCPPose(self):
        return [0.4, -0.2, 0.3, 0.0, 3.14, 0.0]

    def isProtectiveStopped(self):
        return False

    def speedL(self, xd, acceleration, time):
        return True

    def speedStop(self, a):
        return True

    def stopScript(self):
        pass


def timed(fn, steps, rng):
    for _ in range(200):
        fn(rng.normal(), 1e-3 * rng.normal())
    dt = np.empty(steps)
    for i in range(steps):
        f, z = rng.normal(), 1e-3 * rng.normal()
        t0 = time.perf_counter()
        fn(f, z)
        dt[i] = time.perf_counter() - t0
    return dt


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=5000)
    a = ap.parse_args()
    neural = model.SpongeModel.init(jax.random.key(0)).params
    coeffs = signal.butterworth_coeffs(0.5, 125.0, 2)
    ff = lambda: OnlineController(FeedforwardPIController(), FeedforwardParams(1e-3, 1e-2, neural, coeffs, warmup_samples=0))  # noqa: E731
    with tempfile.TemporaryDirectory() as d:
        save_controller(d, ff())
        loaded = load_controller(d)
    cases = {
        "PI": OnlineController(PIController(), PIParams(1e-3, 1e-2)),
        "PI+FF": ff(),
        "PI+FF (loaded)": loaded,
        "AC (learning)": OnlineController(ActorCriticController(), ActorCriticParams(actor_lr=1e-10)),
    }
    rng = np.random.default_rng(0)
    print(json.dumps({"date": datetime.date.today().isoformat(), "cpu": platform.processor() or platform.machine(),
                      "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
                      "devices": [str(d) for d in jax.devices()], "versions": versions()}))
    print(f"{'controller':34s}{'median (us)':>14s}{'p99 (us)':>12s}{'max (us)':>12s}  target")
    for name, c in cases.items():
        dt = timed(lambda f, z, c=c: c.step(f, z, 1.0), a.steps, rng)
        med, p99 = np.median(dt) * 1e6, np.quantile(dt, 0.99) * 1e6
        ok = "met" if med <= TARGET_MEDIAN_US and p99 <= TARGET_P99_US else "MISSED"
        print(f"{name:34s}{med:14.1f}{p99:12.1f}{dt.max() * 1e6:12.1f}  {ok}")
    arm, ctrl = InstantArm(), ff()
    robot = RTDERobot(control=arm, receive=arm, pace=False, zero_samples=1)
    robot.zero()

    def loop_body(f, z):
        f, z = robot.read()
        robot.command(ctrl.step(f, z, 1.0))

    dt = timed(loop_body, a.steps, rng)
    print(f"{'read + PI+FF step + command (RTDE)':34s}{np.median(dt) * 1e6:14.1f}{np.quantile(dt, 0.99) * 1e6:12.1f}"
          f"{dt.max() * 1e6:12.1f}  (stand-in arm)")


if __name__ == "__main__":
    main()
