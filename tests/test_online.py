"""The online loop reproduces the jitted rollout sample for sample; the actor-critic learns or is frozen."""

import jax
import numpy as np

from softforce import trajectories as tr
from softforce.control import ActorCriticController, ActorCriticParams, PIController, PIParams
from softforce.online import OnlineController, SimulatedRobot, run
from softforce.plants import AxisPlant
from softforce.rollout import rollout

REF = tr.sinusoid(3.0, 0.25, n_samples=120)


def test_online_loop_matches_rollout():
    plant = AxisPlant()
    params = plant.default_params()
    key = jax.random.key(4)
    k_plant, k_ctrl = jax.random.split(key)
    ref_out = rollout(plant, params, PIController(), PIParams(1e-3, 1e-2), key, force_ref=REF)
    robot = SimulatedRobot(plant, params, seed=0)
    robot.state = plant.reset(params, k_plant)
    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    log = run(robot, ctrl, REF)
    np.testing.assert_allclose(log["force_n"], np.asarray(ref_out.trace.force_n), atol=1e-6)
    np.testing.assert_allclose(log["v_cmd_mps"], np.asarray(ref_out.trace.v_cmd_mps), atol=1e-9)


def test_a_non_finite_reading_is_refused_and_the_state_kept_and_run_stops_on_one():
    import pytest

    from softforce.errors import UsageError

    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    v = ctrl.step(1.0, 0.0, 5.0)
    state = ctrl.state
    with pytest.raises(UsageError, match=r"non-finite input \(force_n=nan\) at sample 1"):
        ctrl.step(float("nan"), 0.0, 5.0)
    assert ctrl.state is state and ctrl.t == 1
    assert np.isfinite(ctrl.step(1.0, 0.0, 5.0)) and v != 0.0

    class Glitch(SimulatedRobot):
        n = 0

        def read(self):
            f, z = super().read()
            self.n += 1
            return (float("nan"), z) if self.n == 20 else (f, z)

    plant = AxisPlant()
    for glitch in (20, 21):  # the reading before the command, and the one after it (the protective stop's)
        robot = Glitch(plant, plant.default_params(), seed=0)
        robot.n = 20 - glitch
        log = run(robot, OnlineController(PIController(), PIParams(1e-3, 1e-2)), REF)
        first = int(np.flatnonzero(log["stopped"])[0])
        assert first == 10 and np.all(log["v_cmd_mps"][first:] == 0.0) and np.any(log["v_cmd_mps"][:first] != 0.0)


def test_actor_critic_learning_switch():
    ctrl = ActorCriticController()
    frozen = OnlineController(ctrl, ActorCriticParams(actor_lr=1e-9), learn=False)
    w0 = np.asarray(frozen.state.actor_w).copy()
    run(SimulatedRobot(seed=1), frozen, REF)
    np.testing.assert_array_equal(np.asarray(frozen.state.actor_w), w0)
    learning = OnlineController(ctrl, ActorCriticParams(actor_lr=1e-9), learn=True)
    run(SimulatedRobot(seed=1), learning, REF)
    assert not np.array_equal(np.asarray(learning.state.critic_w), w0)


# ---------------------------------------------------------------------------------------------
# Saved controllers: a fresh process resumes bit for bit

import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import pytest  # noqa: E402

from softforce import checkpoint, model, signal  # noqa: E402
from softforce.control import FeedforwardParams, FeedforwardPIController  # noqa: E402
from softforce.dataset import Scaler  # noqa: E402
from softforce.errors import UsageError  # noqa: E402
from softforce.online import CONTROLLER_FILE, load_controller, save_controller  # noqa: E402

RESUME = """
import json, sys
import numpy as np
from softforce.online import load_controller
for case in json.loads(sys.argv[1]):
    ctrl = load_controller(case["dir"])
    x = np.load(case["inputs"])
    t0 = ctrl.t
    v = np.array([ctrl.step(*row) for row in x])
    np.save(case["out"], v)
    print(case["dir"], t0, ctrl.t)
"""


def _inputs(seed, n):
    """A recorded measurement sequence: force (N), z (m), force reference (N)."""
    rng = np.random.default_rng(seed)
    f = 2.0 + 0.5 * rng.standard_normal(n)
    z = 1e-3 * np.cumsum(rng.standard_normal(n)) / np.sqrt(n)
    return np.stack([f, z, np.full(n, 3.0)], axis=1)


def _ff_controller():
    neural = model.SpongeModel.init(
        jax.random.key(3),
        x_scaler=Scaler(mean=np.array([3.0, 2e-3, 2e-3]), scale=np.array([1.5, 1e-3, 1e-3])),
        y_scaler=Scaler(mean=np.array(1e-4), scale=np.array(2e-3)),
    ).params
    params = FeedforwardParams(1e-3, 1e-2, neural, signal.butterworth_coeffs(0.5, 125.0, 2), warmup_samples=40)
    return OnlineController(FeedforwardPIController(), params)


def _ac_controller():
    params = ActorCriticParams(actor_lr=1e-9, critic_lr=1e-4, explore_std_mps=1e-3, explore_std_init_mps=3.1623e-3, lr_boost=3.0)
    return OnlineController(ActorCriticController(), params, seed=5, learn=True)


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """PI+FF saved mid-warm-up (t = 25 of 40) and a learning actor-critic, each continued here and in a fresh process."""
    root = tmp_path_factory.mktemp("saved")
    cases, here = [], {}
    for name, make in [("ff", _ff_controller), ("ac", _ac_controller)]:
        ctrl = make()
        for row in _inputs(0, 25):
            ctrl.step(*row)
        save_controller(root / name, ctrl)
        x = _inputs(1, 40)
        np.save(root / f"{name}_x.npy", x)
        here[name] = (np.array([ctrl.step(*row) for row in x]), ctrl)
        cases.append({"dir": str(root / name), "inputs": str(root / f"{name}_x.npy"), "out": str(root / f"{name}_v.npy")})
    proc = subprocess.run([sys.executable, "-c", RESUME, json.dumps(cases)], capture_output=True, text=True,
                          env=os.environ.copy(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    there = {name: np.load(root / f"{name}_v.npy") for name in here}
    return root, here, there, proc.stdout


@pytest.mark.parametrize("name", ["ff", "ac"])
def test_saved_controller_resumes_bitwise_in_a_fresh_process(resumed, name):
    root, here, there, stdout = resumed
    v_here, ctrl = here[name]
    assert f"{root / name} 25 65" in stdout  # resumed at sample 25
    np.testing.assert_array_equal(there[name], v_here)  # 0 ulp
    assert np.any(v_here != 0)
    if name == "ff":  # the feedforward switched on inside the compared window, at sample 40
        assert float(np.asarray(ctrl.state.v_ff_mps)) != 0.0
    else:  # learning went on: the critic's weights moved
        assert np.any(np.asarray(ctrl.state.critic_w) != 0)


def test_load_rebuilds_the_same_controller(resumed):
    root, here, _, _ = resumed
    ac = load_controller(root / "ac")
    assert ac.t == 25 and float(ac.params.learn) == 1.0 and float(ac.params.lr_boost) == 3.0
    frozen = load_controller(root / "ac", learn=False)
    assert float(frozen.params.learn) == 0.0
    ff = load_controller(root / "ff")
    assert isinstance(ff.controller, FeedforwardPIController) and int(ff.params.warmup_samples) == 40
    np.testing.assert_array_equal(np.asarray(ff.params.neural.x_scale), np.float32([1.5, 1e-3, 1e-3]))
    assert sorted(p.name for p in (root / "ff").iterdir()) == [CONTROLLER_FILE]  # one file, the model inside
    doc = _header(root / "ff")["meta"]
    assert doc["kind"] == "PI+FF" and doc["params"]["kp_mps_per_n"] == 1e-3 and doc["step"] == 25
    assert doc["neural_architecture"]["hidden"] == [32, 32] and doc["has_state"] is True
    assert type(ff.params.kp_mps_per_n) is float and ff.params.kp_mps_per_n == 1e-3  # Python scalars stay Python
    for a, b in zip(jax.tree.leaves(ff.params.neural), jax.tree.leaves(here["ff"][1].params.neural)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _pi_saved(path):
    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    ctrl.step(1.0, 0.0, 3.0)
    return save_controller(path, ctrl)


@pytest.fixture(scope="module")
def pi_saved(tmp_path_factory):
    """A saved PI controller, built once (its step compiles once): each damage test breaks a copy of it."""
    return _pi_saved(tmp_path_factory.mktemp("pi") / "pi")


def _header(d):
    return json.loads((d / CONTROLLER_FILE).read_bytes().split(b"\n", 1)[0])


def _edit(d, header=None, **meta):
    """Change the header (its `header` keys, its meta's `meta` keys); the leaves and their checksum stay valid."""
    line, payload = (d / CONTROLLER_FILE).read_bytes().split(b"\n", 1)
    doc = json.loads(line)
    doc.update(header or {})
    doc["meta"].update(meta)
    (d / CONTROLLER_FILE).write_bytes(json.dumps(doc).encode() + b"\n" + payload)


def _resave(d, params=None, state=None):
    """Rewrite the file with other leaves (a consistent checkpoint of other content)."""
    ck = checkpoint.load(d / CONTROLLER_FILE, kind="controller")
    tree = ck.tree
    tree["params"].update(params or {})
    tree["state"] = state if state is not None else tree.get("state")
    checkpoint.save(d / CONTROLLER_FILE, tree, ck.meta, kind="controller")


def _old_format(d):
    (d / CONTROLLER_FILE).unlink()
    (d / "controller.json").write_text(json.dumps({"format": "softforce-controller", "format_version": 1}))


@pytest.mark.parametrize("damage, match", [
    (lambda d: shutil.rmtree(d), "does not exist"),
    (lambda d: (d / CONTROLLER_FILE).unlink(), "controller.ckpt is missing"),
    (lambda d: (d / CONTROLLER_FILE).write_text("{not json"), "is not a softforce checkpoint"),
    (lambda d: _edit(d, {"format_version": 3}), r"format_version 3, .*this softforce .* reads format_version 2\) is of a newer"),
    (lambda d: _edit(d, {"format_version": "1"}), "format_version must be an integer"),
    (lambda d: _edit(d, {"kind": "model"}), "holds a 'model', not a 'controller'"),
    (lambda d: _edit(d, kind="PID"), "unknown controller kind 'PID'"),
    (lambda d: _edit(d, step=-3), "step must be an integer"),
    (lambda d: (d / CONTROLLER_FILE).write_bytes((d / CONTROLLER_FILE).read_bytes()[:-5]), "corrupt or truncated"),
    (lambda d: _resave(d, params={"kp_mps_per_n": -1.0}), "out of range"),
    (lambda d: _resave(d, state={"integral": np.zeros(())}), "holds a tree of another structure at state"),
    (_old_format, r"previous format \(controller.json \+ controller.npz, format_version 1\).*save it again"),
])
def test_load_refuses_damaged_folders(tmp_path, pi_saved, damage, match):
    d = shutil.copytree(pi_saved, tmp_path / "pi")
    damage(d)
    with pytest.raises(UsageError, match=match) as e:
        load_controller(d)
    assert str(d) in str(e.value) and "\n" not in str(e.value)


def test_save_refuses_bad_input(tmp_path):
    ctrl = OnlineController(PIController(), PIParams(1e-3, 1e-2))
    with pytest.raises(UsageError, match="needs PIParams"):
        save_controller(tmp_path / "x", PIController(), ActorCriticParams())
    with pytest.raises(UsageError, match="do not pass params"):
        save_controller(tmp_path / "x", ctrl, PIParams())
    with pytest.raises(UsageError, match="JSON-ready"):
        save_controller(tmp_path / "x", ctrl, meta={"bad": object()})
    with pytest.raises(UsageError, match="must be <= 1.0|in \\[0.0, 1.0\\]"):
        save_controller(tmp_path / "x", PIController(), PIParams(kp_mps_per_n=2.0))
    assert not (tmp_path / "x" / CONTROLLER_FILE).exists()
