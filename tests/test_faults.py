"""Faults in the simulated cell and numerical health, for every controller kind.

Each controller compiles once: one jit vmaps its rollout over a batch of cells, one per fault
kind (plus a fault-free cell, a force spike large enough to trip the protective stop, and a cell
whose reference turns NaN mid-trial). Every cell must stay bounded (|v| <= the clamp, nothing
non-finite in the trace), its faults must be flagged sample by sample (`Trace.fault`) and counted
(`softforce.metrics.fault_metrics`), and the NaN cell must be reported by index and first sample.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import control as C
from softforce import metrics
from softforce import trajectories as tr
from softforce.errors import UsageError
from softforce.plants import STATUS_DIVERGED, STATUS_NONFINITE, STATUS_PROTECTIVE_STOP, AxisPlant
from softforce.rollout import SafetyLimits, failures, rollout
from softforce.sensors import (
    FAULT_CONTACT_LOSS,
    FAULT_FORCE_DROPOUT,
    FAULT_FORCE_SPIKE,
    FAULT_KINDS,
    FAULT_LATENCY_JITTER,
    FAULT_POSITION_SPIKE,
    FAULT_SLIDE,
    FAULT_SWAP,
    FaultParams,
    describe_faults,
)

N = 400
AT = 150  # sample of the slide, the swap and the contact loss
LOSS = 60
NAN_AT = 123  # sample where the last cell's reference turns NaN
SAFETY = SafetyLimits()

# name -> (faults, the one flag they raise, how many trace samples it flags: "from AT" (the readings at
# t come from period t - 1, so a fault from sample AT on flags N - 1 - AT), "loss" (LOSS), 0, or None:
# random, at least one)
CASES = {
    "none": (FaultParams(), 0, 0),
    "force dropouts": (FaultParams(force_dropout_prob=0.2), FAULT_FORCE_DROPOUT, None),
    "force spikes": (FaultParams(force_spike_prob=0.02, force_spike_n=8.0), FAULT_FORCE_SPIKE, None),
    "position spikes": (FaultParams(position_spike_prob=0.02, position_spike_m=0.002), FAULT_POSITION_SPIKE, None),
    "latency jitter": (FaultParams(latency_jitter_prob=0.3), FAULT_LATENCY_JITTER, None),
    "sponge slides": (FaultParams(slide_step=AT, slide_m=0.003), FAULT_SLIDE, "from AT"),
    "stiffer sponge": (FaultParams(swap_step=AT, swap_stiffness_factor=3.0), FAULT_SWAP, "from AT"),
    "contact loss": (FaultParams(loss_step=AT, loss_samples=LOSS, loss_m=0.02), FAULT_CONTACT_LOSS, "loss"),
    "spike trips the stop": (FaultParams(force_spike_prob=0.01, force_spike_n=60.0), FAULT_FORCE_SPIKE, None),
}
NAMES = list(CASES)
NAN_CELL = len(NAMES)  # index of the extra cell (no fault) whose reference turns NaN


def _cells(at, loss):
    """The fault configurations stacked into one batch, their events moved to sample `at`."""
    cells = []
    for faults, _, _ in CASES.values():
        cells.append(faults.replace(
            slide_step=at if faults.slide_step >= 0 else -1, swap_step=at if faults.swap_step >= 0 else -1,
            loss_step=at if faults.loss_step >= 0 else -1, loss_samples=loss,
        ))
    cells.append(FaultParams())
    return jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *cells)  # numpy: no eager programs


def _with_nan(ref: tr.Reference, nan_at: int) -> tr.Reference:
    """The reference of every cell, the last one's turning NaN at `nan_at`."""
    value, rate = np.asarray(ref.value), np.asarray(ref.rate)
    bad = value.copy()
    bad[nan_at:] = np.nan
    return tr.Reference(value=np.stack([value] * NAN_CELL + [bad]), rate=np.stack([rate] * (NAN_CELL + 1)))


def _feedforward_params():
    from softforce import model, signal
    from softforce.dataset import Scaler

    neural = model.SpongeModel.init(jax.random.key(7), hidden=(8, 8),
                                    y_scaler=Scaler(mean=np.zeros(()), scale=np.full((), 1e-3))).params
    return C.FeedforwardParams(kp_mps_per_n=1e-3, ki_mps_per_ns=1e-2, neural=neural,
                               filter=signal.butterworth_coeffs(0.5, 125.0, 2), warmup_samples=100)


CONTROLLERS = {
    "P": (C.PController(), lambda: C.PParams(2e-3), "force"),
    "PI": (C.PIController(), lambda: C.PIParams(2e-3, 2e-2), "force"),
    "PI+FF": (C.FeedforwardPIController(), _feedforward_params, "force"),
    "compliance": (C.ComplianceController(), lambda: C.ComplianceParams(2e-4, 1.0), "position"),
    "AC": (C.ActorCriticController(n_centres=11), lambda: C.ActorCriticParams(explore_std_init_mps=2.236e-3), "force"),
}


def _batch(plant, ctrl, cparams, kind, n, at, loss, nan_at, jit=jax.jit, runs=1):
    """One compiled rollout, vmapped over the fault cells (same key: same sensor noise in every cell).

    Returns the result, or a list of `runs` results of the same compiled function.
    """
    base = plant.default_params()

    def one(faults, ref):
        refs = {"force_ref": ref} if kind == "force" else {"position_ref": ref}
        return rollout(plant, base.replace(faults=faults), ctrl, cparams, jax.random.key(3), safety=SAFETY, **refs)

    ref = tr.sinusoid(3.0, 0.25, n_samples=n) if kind == "force" else tr.study_position_reference("sinusoid", n_samples=n)
    fn, args = jit(jax.vmap(one)), (_cells(at, loss), _with_nan(ref, nan_at))
    outs = [jax.device_get(fn(*args)) for _ in range(runs)]
    return outs[0] if runs == 1 else outs


@pytest.fixture(scope="module", params=list(CONTROLLERS))
def axis_run(request):
    ctrl, make_params, kind = CONTROLLERS[request.param]
    return request.param, _batch(AxisPlant(), ctrl, make_params(), kind, N, AT, LOSS, NAN_AT)


def _check_cells(out, n_steps, at, loss, *, nan_at):
    tr_ = out.trace
    for field in ("force_n", "z_m", "v_cmd_mps", "force_true_n", "depth_m", "surface_m"):
        assert np.all(np.isfinite(getattr(tr_, field))), field
    assert np.all(np.abs(tr_.v_cmd_mps) <= SAFETY.max_speed_mps)
    fm = jax.device_get(jax.jit(metrics.fault_metrics)(tr_.fault, tr_.contact, tr_.stopped))
    kinds = list(FAULT_KINDS)
    for i, name in enumerate(NAMES):
        faults, flag, count = CASES[name]
        assert int(out.status[i]) & (STATUS_NONFINITE | STATUS_DIVERGED) == 0, (name, int(out.status[i]))
        assert np.all((tr_.fault[i] & ~flag) == 0), f"{name}: flags {describe_faults(np.bitwise_or.reduce(tr_.fault[i]))}"
        n_flagged = int(fm.fault_samples[i])
        if count is not None:
            expected = {"from AT": n_steps - 1 - at, "loss": loss, 0: 0}[count]
            assert n_flagged == expected, (name, n_flagged, expected)
        else:
            assert 0 < n_flagged < n_steps, (name, n_flagged)
        for j, bit in enumerate(kinds):
            assert int(fm.samples_by_fault[i, j]) == (n_flagged if bit == flag else 0), (name, FAULT_KINDS[bit])
        stopped = bool(int(out.status[i]) & STATUS_PROTECTIVE_STOP)
        assert int(fm.protective_stops[i]) == int(stopped)
        if stopped:
            assert np.all(tr_.v_cmd_mps[i, int(out.stop_step[i]) + 1 :] == 0.0)
    # The stop trips on the first spike beyond the force limit: the reading of that period.
    i = NAMES.index("spike trips the stop")
    assert int(out.status[i]) & STATUS_PROTECTIVE_STOP
    big = np.flatnonzero(((tr_.fault[i] & FAULT_FORCE_SPIKE) != 0) & (np.abs(tr_.force_n[i]) > SAFETY.max_force_n))
    assert int(out.stop_step[i]) + 1 == big[0]
    # The forced contact loss is counted as one (an untrained actor-critic may lose contact on its own too).
    assert int(fm.contact_losses[NAMES.index("contact loss")]) >= 1
    # The NaN cell alone is reported, by index, with the sample where the NaN appeared.
    bad = failures(out, include_stops=False)
    assert [(f.index, f.status & STATUS_NONFINITE, f.first_bad_step) for f in bad] == [(NAN_CELL, STATUS_NONFINITE, nan_at)]
    assert f"environment {NAN_CELL}: non-finite state (NaN or inf) first at sample {nan_at}" in bad[0].text


def test_every_fault_is_survived_and_flagged(axis_run):
    name, out = axis_run
    _check_cells(out, N, AT, LOSS, nan_at=NAN_AT)
    assert not np.all(out.trace.contact[NAMES.index("contact loss"), AT + 1 : AT + 1 + LOSS]), name
    if name not in ("P", "PI"):
        return
    # Force feedback alone ignores the position: a position spike changes the reading, never the tool.
    i, ref = NAMES.index("position spikes"), NAMES.index("none")
    np.testing.assert_array_equal(out.trace.depth_m[i], out.trace.depth_m[ref])
    np.testing.assert_array_equal(out.trace.force_n[i], out.trace.force_n[ref])
    flagged = (out.trace.fault[i] & FAULT_POSITION_SPIKE) != 0
    dz = out.trace.z_m[i] - out.trace.z_m[ref]
    np.testing.assert_allclose(np.abs(dz[flagged]), 0.002, rtol=1e-3)
    assert np.all(dz[~flagged] == 0.0)
    # Up to the first spike the cells are identical; the spike adds +-8 N to that reading (0.1 N quantised).
    i = NAMES.index("force spikes")
    first = int(np.flatnonzero(out.trace.fault[i] & FAULT_FORCE_SPIKE)[0])
    np.testing.assert_array_equal(out.trace.force_n[i, :first], out.trace.force_n[ref, :first])
    assert abs(abs(out.trace.force_n[i, first] - out.trace.force_n[ref, first]) - 8.0) <= 0.1 + 1e-4
    # A dropout repeats the last reading.
    i = NAMES.index("force dropouts")
    dropped = np.flatnonzero(out.trace.fault[i] & FAULT_FORCE_DROPOUT)
    dropped = dropped[dropped > 1]
    assert dropped.size and np.all(out.trace.force_n[i, dropped] == out.trace.force_n[i, dropped - 1])


@pytest.fixture(scope="module")
def mjx_run():
    """The same cells on the MJX plant (float32), PI, 250 samples, one compilation (about 25 s on 2 cores)."""
    from softforce.plants.mjx import MJXPlant, fast_jit

    n, at, loss, nan_at = 250, 100, 40, 80
    outs = _batch(MJXPlant(), C.PIController(), C.PIParams(2e-3, 2e-2), "force", n, at, loss, nan_at, jit=fast_jit,
                  runs=2)
    return outs, (n, at, loss, nan_at)


@pytest.mark.e2e
def test_mjx_plant_survives_and_flags_every_fault(mjx_run):
    """Every fault at once on a float32 MJX batch. In the fast suite: the same faults on the axis plant for each
    controller (`test_every_fault_is_survived_and_flagged`), and tests/test_mjx_plant.py's NaN and absurd
    commands flagged on the MJX plant (float64)."""
    (out, again), (n, at, loss, nan_at) = mjx_run
    assert out.trace.force_n.shape == (NAN_CELL + 1, n)
    assert out.trace.z_m.dtype == np.float32  # the default dtype's MJX batch (test_mjx_plant.py runs float64)
    _check_cells(out, n, at, loss, nan_at=nan_at)
    for a, b in zip(jax.tree_util.tree_leaves(out.trace), jax.tree_util.tree_leaves(again.trace)):
        np.testing.assert_array_equal(a, b)  # same seed, same configuration: the same bits on a CPU


def test_fault_params_are_validated():
    from softforce.plants import PlantParams

    plant = AxisPlant()
    for bad, match in [(FaultParams(position_spike_prob=1.5), "position_spike_prob"),
                       (FaultParams(position_spike_m=-1e-3), "position_spike_m"),
                       (FaultParams(loss_m=np.inf), "loss_m must be finite")]:
        with pytest.raises(UsageError, match=match):
            plant.validate(PlantParams(faults=bad))
    assert describe_faults(0) == "none"
    assert describe_faults(FAULT_SLIDE | FAULT_SWAP) == "sponge slid; stiffer sponge"


class _FragileAxis(AxisPlant):
    """The axis plant whose physics turns NaN at sample 100 on a soft sponge (k_eq below 1000 N/m)."""

    def step(self, params, state, v_cmd_mps):
        hit = (params.contact.k_eq_n_per_m < 1000.0) & (state.step == 100)
        z = jnp.where(hit, jnp.nan, state.physics.z_m)
        return super().step(params, state.replace(physics=state.physics.replace(z_m=z)), v_cmd_mps)


def test_sweep_rows_flag_nan_with_index_and_first_sample(tmp_path):
    from softforce.jobs.runner import read_results
    from softforce.jobs.sweep import SweepConfig, run_sweep

    cfg = SweepConfig(kp=(3e-3,), ki=(3e-2,), references=("sinusoid/old",), stiffness_scales=(0.5, 1.0), n_seeds=2,
                      n_steps=300, chunk_size=4)
    lines = []
    run_sweep(tmp_path, cfg, plant=_FragileAxis(), plots=False, progress=False, log=lines.append)
    cols = read_results(tmp_path / "results.csv")
    soft = cols["stiffness_scale"] == 0.5
    assert soft.tolist() == [True, True, False, False]
    assert np.all(cols["status"][soft] == STATUS_NONFINITE) and np.all(cols["status"][~soft] == 0)
    assert set(cols["status_text"][soft]) == {"non-finite state (NaN or inf)"} and set(cols["status_text"][~soft]) == {"ok"}
    assert cols["first_bad_step"].tolist() == [100, 100, -1, -1]
    assert np.all(np.isfinite(cols["mse"]))  # the frozen physics keeps the metrics finite
    assert "  rollout 0: non-finite state (NaN or inf) first at sample 100" in lines
    assert "  rollout 1: non-finite state (NaN or inf) first at sample 100" in lines


def test_collected_logs_flag_faults_and_real_logs_stay_valid(tmp_path):
    from softforce.jobs.collect import CollectConfig, collect, write_collected
    from softforce.logs import read_log, write_log

    # The faults are an argument of the collection's program, not constants in it: this is the program of
    # the softforce.jobs.collect docstring's and tests/test_feedforward_filter.py's collections (2 x 400).
    cfg = CollectConfig(n_trials=2, n_samples=400)
    faults = FaultParams(force_dropout_prob=0.1, loss_step=100, loss_samples=30)
    logs = collect(cfg, faults=faults)
    path = write_collected(tmp_path, logs, cfg)
    log = read_log(path)
    assert log.fault is not None and log.fault.shape == (800,)
    np.testing.assert_array_equal(log.fault, logs["fault"].reshape(-1))
    per_trial = log.fault.reshape(2, 400)
    for f in per_trial:
        assert np.all((f & ~(FAULT_FORCE_DROPOUT | FAULT_CONTACT_LOSS)) == 0)
        assert np.flatnonzero(f & FAULT_CONTACT_LOSS).tolist() == list(range(101, 131))
        assert (f & FAULT_FORCE_DROPOUT).any()
    assert log.meta["faults"]["loss_step"] == 100
    # A real log has no fault column: still valid, fault None; a bad flag is refused naming the row.
    write_log(tmp_path / "real.csv", log.t[:400], log.z[:400], log.fz[:400], log.vz_cmd[:400])
    assert read_log(tmp_path / "real.csv").fault is None
    text = (tmp_path / "real.csv").read_text().splitlines()
    bad = [text[0] + ",fault"] + [line + (",-1" if i == 4 else ",0") for i, line in enumerate(text[1:], start=1)]
    (tmp_path / "bad.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(UsageError, match=r"row 4, column 'fault': fault must be an integer >= 0"):
        read_log(tmp_path / "bad.csv")
