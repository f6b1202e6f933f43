"""Robots: RTDERobot against a recording stand-in of ur-rtde, SimulatedRobot paced at 125 Hz, bad input."""

import math
import sys
import time
import types

import numpy as np
import pytest

from softforce.trajectories import Reference
from softforce.control import PIController, PIParams
from softforce.errors import SoftforceError, UsageError
from softforce.online import OnlineController, run
from softforce.robot import RTDE_INSTALL_HINT, RTDERobot, SimulatedRobot

def constant(value_n, n):
    return Reference(value=np.full(n, value_n), rate=np.zeros(n))


START_POSE = [0.4, -0.2, 0.3, 0.0, 3.14, 0.0]
FORCE_BIAS = [1.0, -2.0, 5.0, 0.1, 0.2, 0.3]  # what the arm reads before zeroing (gravity, offsets)
CONTROL_CALLS = ("speedL", "speedStop", "stopScript", "initPeriod", "waitPeriod", "zeroFtSensor", "disconnect",
                 "setWatchdog", "kickWatchdog")


class FakeArm:
    """Stand-in for RTDEControlInterface and RTDEReceiveInterface at once, recording every call in order.

    A linear sponge of stiffness `k_n_per_m` lies under the tool along `axis`; pressing along
    `direction` makes the external force on the TCP point the other way. ``speedL(xd, a, t)``
    moves the pose by ``xd * t``.
    """

    def __init__(self, axis=2, direction=-1, k_n_per_m=2000.0):
        self.axis, self.direction, self.k = axis, direction, k_n_per_m
        self.pose = list(START_POSE)
        self.calls = []
        self.protective = False
        self.extra_force_n = 0.0
        self.malformed = False
        self.fail_speed_stop = False
        self._clock = 0

    # receive side
    def getActualTCPForce(self):
        self.calls.append(("getActualTCPForce",))
        if self.malformed:
            return []
        depth = self.direction * (self.pose[self.axis] - START_POSE[self.axis])
        f = list(FORCE_BIAS)
        f[self.axis] += -self.direction * (self.k * max(depth, 0.0) + self.extra_force_n)
        return f

    def getActualTCPPose(self):
        self.calls.append(("getActualTCPPose",))
        return list(self.pose)

    def isProtectiveStopped(self):
        self.calls.append(("isProtectiveStopped",))
        return self.protective

    # control side
    def speedL(self, xd, acceleration, time):
        self.calls.append(("speedL", list(xd), acceleration, time))
        self.pose = [p + v * time for p, v in zip(self.pose, xd)]
        return True

    def speedStop(self, a):
        self.calls.append(("speedStop", a))
        if self.fail_speed_stop:
            raise RuntimeError("connection lost")
        return True

    def stopScript(self):
        self.calls.append(("stopScript",))

    def initPeriod(self):
        self._clock += 1
        self.calls.append(("initPeriod", self._clock))
        return self._clock

    def waitPeriod(self, t_start):
        self.calls.append(("waitPeriod", t_start))

    def zeroFtSensor(self):
        self.calls.append(("zeroFtSensor",))
        return True

    def disconnect(self):
        self.calls.append(("disconnect",))

    def setWatchdog(self, min_frequency):
        self.calls.append(("setWatchdog", min_frequency))

    def kickWatchdog(self):
        self.calls.append(("kickWatchdog",))

    def control_calls(self):
        return [c for c in self.calls if c[0] in CONTROL_CALLS]


def make(arm, **kw):
    return RTDERobot(control=arm, receive=arm, **kw)


def test_zero_command_read_and_shutdown_in_order():
    arm = FakeArm()
    with make(arm, zero_samples=3, zero_ft_sensor=True, watchdog_hz=20.0) as robot:
        assert robot.read() == (0.0, 0.0)  # zeroed at the start pose, bias removed
        robot.command(0.01)
        f, z = robot.read()
        robot.command(-0.002)
    np.testing.assert_allclose(z, 0.01 * 0.008, rtol=1e-9)  # 80 um into the sponge
    np.testing.assert_allclose(f, 2000.0 * 0.01 * 0.008, rtol=1e-6)  # 0.16 N, compressive positive
    assert arm.control_calls() == [
        ("zeroFtSensor",),
        ("initPeriod", 1), ("waitPeriod", 1), ("initPeriod", 2), ("waitPeriod", 2), ("initPeriod", 3),  # 3 zero samples
        ("initPeriod", 4),  # first control period starts
        ("setWatchdog", 20.0),
        ("speedL", [0.0, 0.0, -0.01, 0.0, 0.0, 0.0], 1.0, 0.008), ("kickWatchdog",), ("waitPeriod", 4), ("initPeriod", 5),
        ("speedL", [0.0, 0.0, 0.002, 0.0, 0.0, 0.0], 1.0, 0.008), ("kickWatchdog",), ("waitPeriod", 5), ("initPeriod", 6),
        ("speedStop", 10.0), ("stopScript",), ("disconnect",), ("disconnect",),
    ]


def test_zero_averages_and_tracks_the_configured_axis():
    arm = FakeArm(axis=0, direction=1)
    robot = make(arm, axis=0, direction=1, acceleration_mps2=0.5, pace=False, zero_samples=1)
    robot.zero()
    robot.command(0.2)  # clamped to +0.05 m/s along +x
    robot.command(-1.0)  # clamped to -0.05
    f, z = robot.read()
    assert z == pytest.approx(0.0, abs=1e-15) and f == pytest.approx(0.0, abs=1e-9)
    robot.command(0.01)
    f, z = robot.read()
    assert z == pytest.approx(8e-5) and f == pytest.approx(0.16)  # force_sign = -direction reads compression positive
    sent = [c for c in arm.calls if c[0] == "speedL"]
    assert [c[1][0] for c in sent] == [0.05, -0.05, 0.01] and all(c[1][1:] == [0.0] * 5 for c in sent)
    assert all(c[2] == 0.5 and c[3] == 0.008 for c in sent)
    assert not any(c[0] in ("initPeriod", "waitPeriod") for c in arm.calls)  # pace=False


def test_force_limit_trips_protective_stop_until_next_zero():
    arm = FakeArm()
    robot = make(arm, pace=False, zero_samples=1)
    robot.zero()
    robot.command(0.01)
    arm.extra_force_n = 45.0  # beyond the 40 N limit
    f, _ = robot.read()
    assert f > 40 and robot.stopped and "40" in robot.stop_reason
    assert arm.control_calls()[-1] == ("speedStop", 10.0)
    n = len(arm.calls)
    robot.command(0.01)  # halted: nothing is sent
    robot.read()  # already stopped: no second speedStop
    assert not [c for c in arm.calls[n:] if c[0] in ("speedL", "speedStop")]
    arm.extra_force_n = 0.0
    robot.zero()  # new trial
    assert not robot.stopped
    robot.command(0.01)
    assert arm.calls[-1][0] == "speedL"
    arm.protective = True  # the arm's own protective stop
    robot.read()
    assert robot.stopped and "arm reports" in robot.stop_reason


def test_stop_on_exit_after_an_exception_even_if_speed_stop_fails():
    arm = FakeArm()
    with pytest.raises(RuntimeError, match="controller bug"):
        with make(arm, zero_samples=1) as robot:
            robot.command(0.01)
            raise RuntimeError("controller bug")
    assert arm.control_calls()[-4:] == [("speedStop", 10.0), ("stopScript",), ("disconnect",), ("disconnect",)]
    with pytest.raises(SoftforceError, match="stopped"):
        robot.command(0.0)
    arm = FakeArm()
    arm.fail_speed_stop = True
    robot = make(arm, zero_samples=1, pace=False)
    with pytest.raises(RuntimeError, match="connection lost"):
        robot.close()
    assert [c[0] for c in arm.calls[-4:]] == ["speedStop", "stopScript", "disconnect", "disconnect"]
    robot.close()  # idempotent: no second stop
    assert [c[0] for c in arm.calls].count("stopScript") == 1


def test_non_finite_command_and_malformed_reading_stop_the_arm():
    arm = FakeArm()
    robot = make(arm, pace=False, zero_samples=1)
    robot.zero()
    with pytest.raises(SoftforceError, match="non-finite velocity"):
        robot.command(math.nan)
    assert robot.stopped and arm.calls[-1] == ("speedStop", 10.0)
    arm.malformed = True
    with pytest.raises(SoftforceError, match="malformed reading"):
        robot.read()


def test_run_drives_the_rtde_robot_and_halts_on_the_arms_stop():
    arm = FakeArm()
    n = 120
    ctrl = OnlineController(PIController(), PIParams(2e-3, 5e-2))
    with make(arm, zero_samples=2) as robot:
        log = run(robot, ctrl, constant(3.0, n))
    sent = [c for c in arm.calls if c[0] == "speedL"]
    assert len(sent) == n
    np.testing.assert_array_equal([c[1][2] for c in sent], -log["v_cmd_mps"])  # xd_z = -v (press along -z)
    assert np.all(np.abs(log["v_cmd_mps"]) <= 0.05) and not log["stopped"].any()
    assert 1.0 < log["force_n"][-1] < 5.0  # the loop pressed towards 3 N
    waits = [c for c in arm.calls if c[0] == "waitPeriod"]
    assert len(waits) == n + 1  # one per control period, after the zeroing one

    arm = FakeArm()
    ctrl = OnlineController(PIController(), PIParams(2e-3, 5e-2))
    with make(arm, zero_samples=1, pace=False) as robot:
        original = robot.command

        def command_then_trip(v, _count=[0]):
            original(v)
            _count[0] += 1
            arm.protective = _count[0] >= 30

        robot.command = command_then_trip
        log = run(robot, ctrl, constant(3.0, 60))
    assert log["stopped"].sum() == 30 and np.all(log["v_cmd_mps"][30:] == 0)
    assert len([c for c in arm.calls if c[0] == "speedL"]) == 30  # nothing sent after the stop


def test_lazy_connection_and_missing_package(monkeypatch):
    made = []

    def fake_module(name, cls_name):
        mod = types.ModuleType(name)

        class Iface(FakeArm):
            def __init__(self, host, frequency):
                super().__init__()
                made.append((cls_name, host, frequency))

        setattr(mod, cls_name, Iface)
        return mod

    monkeypatch.setitem(sys.modules, "rtde_control", fake_module("rtde_control", "RTDEControlInterface"))
    monkeypatch.setitem(sys.modules, "rtde_receive", fake_module("rtde_receive", "RTDEReceiveInterface"))
    robot = RTDERobot("192.168.1.10")
    assert sorted(made) == [("RTDEControlInterface", "192.168.1.10", 125.0), ("RTDEReceiveInterface", "192.168.1.10", 125.0)]
    robot.close()
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # import fails as when ur-rtde is not installed
    with pytest.raises(SoftforceError) as e:
        RTDERobot("192.168.1.10")
    assert RTDE_INSTALL_HINT in str(e.value) and 'pip install "softforce[rtde]"' in str(e.value)


@pytest.mark.parametrize("kw, match", [
    ({"axis": 3}, "axis must be 0"), ({"axis": True}, "axis"), ({"direction": 0}, "direction must be"),
    ({"force_sign": 2}, "force_sign"), ({"acceleration_mps2": 0.0}, "acceleration_mps2"),
    ({"dt_s": math.nan}, "dt_s"), ({"zero_samples": 0}, "zero_samples"), ({"watchdog_hz": 500.0}, "watchdog_hz"),
])
def test_bad_rtde_arguments(kw, match):
    arm = FakeArm()
    with pytest.raises(UsageError, match=match):
        make(arm, **kw)


def test_bad_rtde_use():
    arm = FakeArm()
    with pytest.raises(UsageError, match="both control= and receive="):
        RTDERobot(control=arm)
    with pytest.raises(UsageError, match="host must be"):
        RTDERobot()
    robot = make(arm, pace=False)
    with pytest.raises(UsageError, match="call zero"):
        robot.read()
    with pytest.raises(UsageError, match="call zero"):
        robot.command(0.0)
    assert not [c for c in arm.calls if c[0] == "speedL"]


def test_simulated_robot_paced_at_125_hz():
    robot = SimulatedRobot(seed=0, realtime=True)
    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    ctrl.step(0.0, 0.0, 1.0)  # compile the controller step
    robot.command(0.0)  # and the plant step
    robot._next = None
    ctrl.reset()
    t0 = time.perf_counter()
    log = run(robot, ctrl, constant(1.0, 50))
    wall = time.perf_counter() - t0
    assert 0.39 <= wall < 0.55, wall  # 50 periods of 8 ms = 0.4 s
    assert log["force_n"].shape == (50,) and robot.status == 0
    with pytest.raises(UsageError, match="finite"):
        robot.command(math.nan)
