"""Sweeps: the points, the tidy CSV against single rollouts, resume, sharding over 4 devices, bad input."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from softforce import cli
from softforce import trajectories as tr
from softforce.control import PIController, PIParams
from softforce.errors import UsageError
from softforce.plants import AxisPlant
from softforce.rollout import rollout
from softforce.contact import scaled_sponge
from softforce.jobs.runner import read_results
from softforce.jobs.sweep import SweepConfig, run_sweep
from softforce.jobs.sweep_eval import sweep_points

ARGS = ["--cell", "ideal", "--kp", "1e-3,3e-3", "--ki", "1e-2,3e-2", "--references", "sinusoid/old,step/old", "--stiffness", "0.7,1",
        "--recovery", "1,2", "--seeds", "1", "--steps", "1100", "--chunk-size", "8", "--no-progress"]


def test_points_order_and_counts():
    cfg = SweepConfig(kp=(1e-3, 2e-3), ki=(1e-2, 2e-2, 3e-2), references=("sinusoid/old", "step/new"),
                      stiffness_scales=(0.5, 1.0), n_seeds=3, n_steps=100, chunk_size=7)
    p = sweep_points(cfg)
    assert cfg.n_points == 2 * 3 * 2 * 2 * 3 == len(p["kp"]) and cfg.n_chunks == 11
    assert p["seed"][:3].tolist() == [0, 1, 2]  # seeds innermost
    assert p["kp"][0] == 1e-3 and p["ki"][0] == 1e-2 and p["kp"][-1] == 2e-3 and p["ki"][-1] == 3e-2
    rnd = sweep_points(SweepConfig(kp=(1e-4, 1e-2), ki=(1e-3, 1e-1), n_random=5, references=("step/old",), n_seeds=1))
    assert len(rnd["kp"]) == 5 and np.all((rnd["kp"] >= 1e-4) & (rnd["kp"] <= 1e-2))
    assert np.all((rnd["ki"] >= 1e-3) & (rnd["ki"] <= 1e-1))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"controller": "PID"}, "controller must be one of P, PI"),
        ({"references": ("sinus/old",)}, "unknown reference 'sinus/old'; allowed: sinusoid/old"),
        ({"kp": (0.0,)}, r"SweepConfig.kp must be in \(0.0, 1.0\]"),
        ({"stiffness_scales": ()}, "stiffness_scales needs at least one value"),
        ({"n_seeds": 0}, "n_seeds must be an integer >= 1"),
    ],
)
def test_bad_config(kwargs, match):
    with pytest.raises(UsageError, match=match):
        SweepConfig(**kwargs)


def test_cli_sweep_csv_matches_rollouts_and_resumes(tmp_path, capsys):
    out = tmp_path / "sw"
    assert cli.main(["sweep", "--out", str(out), *ARGS]) == 0
    cols = read_results(out / "results.csv")
    n = 2 * 2 * 2 * 2 * 2
    assert len(cols["index"]) == n
    for k in ("kp_mps_per_n", "ki_mps_per_ns", "stiffness_scale", "recovery_scale", "seed", "mse",
              "transition_mean", "steady_state_mse", "contact_losses", "status", "status_text"):
        assert k in cols
    step = cols["shape"] == "step"
    assert np.all(np.isfinite(cols["transition_mean"][step])) and np.all(np.isnan(cols["transition_mean"][~step]))
    assert np.all(np.isfinite(cols["mse"]))
    for ref in ("sinusoid_old", "step_old"):
        assert (out / f"heatmap_{ref}.png").stat().st_size > 1000
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["chunk_size"] == 8 and manifest["devices"]
    best = json.loads((out / "summary.json").read_text())
    assert set(best) == {"sinusoid/old", "step/old"}

    # One row against a direct rollout with the same sponge, gains and key (the ideal cell: the plant's defaults).
    i = int(np.flatnonzero(step & (cols["stiffness_scale"] == 0.7) & (cols["recovery_scale"] == 2.0))[-1])
    plant = AxisPlant()
    pp = plant.default_params()
    pp = pp.replace(contact=scaled_sponge(pp.contact, 0.7, 2.0))
    ref = tr.study_force_reference("step", "old", n_samples=1100)
    res = jax.jit(lambda: rollout(plant, pp, PIController(), PIParams(cols["kp_mps_per_n"][i], cols["ki_mps_per_ns"][i]),
                                  jax.random.fold_in(jax.random.key(0), 0), force_ref=ref))()
    mse = float(np.mean((np.asarray(res.trace.force_ref_n) - np.asarray(res.trace.force_n)) ** 2))
    np.testing.assert_allclose(cols["mse"][i], mse, rtol=1e-5)

    # Resume: a lost chunk is recomputed, the others are skipped, the CSV is unchanged.
    before = (out / "results.csv").read_bytes()
    (out / "chunks" / "chunk_00002.npz").unlink()
    summary = run_sweep(out, SweepConfig(**{**_cfg_dict(out)}), progress=False, plots=False, log=lambda *_: None)
    assert summary["computed_chunks"] == 1 and summary["skipped_chunks"] == 3
    assert (out / "results.csv").read_bytes() == before

    # Other options into the same folder are refused with one clear line.
    capsys.readouterr()
    assert cli.main(["sweep", "--out", str(out), *ARGS[:-3], "--chunk-size", "4"]) == 2
    assert "holds a sweep with other settings" in capsys.readouterr().err


def _cfg_dict(out):
    d = json.loads((out / "config.json").read_text())
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def test_cli_bad_values(tmp_path, capsys):
    assert cli.main(["sweep", "--out", str(tmp_path), "--kp", "1e-3:x:4"]) == 2
    assert "--kp must be a comma-separated list of numbers (m/s per N) or lo:hi:n" in capsys.readouterr().err


def test_p_random_sweep_plots(tmp_path):
    cfg = SweepConfig(controller="P", kp=(1e-4, 1e-2), ki=(0.0,), n_random=3, references=("sinusoid/new",),
                      n_seeds=1, n_steps=60, chunk_size=4)
    s = run_sweep(tmp_path, cfg, progress=False, log=lambda *_: None)
    assert s["n_points"] == 3 and s["best"]["sinusoid/new"]["ki_mps_per_ns"] == 0.0
    assert (tmp_path / "heatmap_sinusoid_new.png").exists()


_SCRIPT = textwrap.dedent(
    """
    import sys, jax
    from softforce.jobs.runner import ChunkPlan
    from softforce.jobs.sweep import SweepConfig, run_sweep
    from softforce.jobs.sweep_eval import make_evaluator, shard_rows, sweep_points
    cfg = SweepConfig(kp=(1e-3, 4e-3), ki=(2e-2,), references=("sinusoid/old", "step/new"), n_seeds=3,
                      stiffness_scales=(0.8,), n_steps=300, chunk_size=6)
    fn, sharding = make_evaluator(cfg)
    rows, _ = ChunkPlan.fixed(cfg.n_points, cfg.chunk_size, multiple=len(jax.devices())).rows(sweep_points(cfg), 0)
    x = shard_rows(rows, sharding)["kp"]
    print("SHARDS", len(jax.devices()), len(x.addressable_shards), x.addressable_shards[0].data.shape[0], len(rows["kp"]))
    run_sweep(sys.argv[1], cfg, progress=False, plots=False)
    """
)


def _shards(stdout):
    return [line for line in stdout.splitlines() if line.startswith("SHARDS")][0].split()[1:]


@pytest.mark.e2e
def test_four_devices_identical_to_one(tmp_path, run_on_devices):
    """The same bytes from one device and four, compiled at the user's XLA optimisation level (tests/conftest.py).

    In the fast suite: tests/test_collect.py's two devices against one (the same sharded runner, the same bytes)."""
    one = _shards(run_on_devices(_SCRIPT, 1, tmp_path / "one", users_level=True))
    four = _shards(run_on_devices(_SCRIPT, 4, tmp_path / "four", users_level=True))
    assert one == ["1", "1", "6", "6"]  # one device: the chunk of 6 unpadded
    assert four == ["4", "4", "2", "8"]  # four devices: padded to 8, 2 rows a device
    a = (tmp_path / "one" / "results.csv").read_bytes()
    b = (tmp_path / "four" / "results.csv").read_bytes()
    assert a == b


@pytest.mark.slow
def test_two_processes_identical_to_one_device(tmp_path):
    """`softforce sweep --coordinator ...` on CPU (gloo): 2 processes x 2 devices, only process 0 writes."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = str(s.getsockname()[1])
    args = ["--kp", "1e-3,4e-3", "--ki", "2e-2", "--references", "sinusoid/old,step/new", "--stiffness", "0.8",
            "--seeds", "3", "--steps", "300", "--chunk-size", "6", "--no-progress", "--no-plots"]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    cmd = [sys.executable, "-m", "softforce.cli", "sweep", "--out", str(tmp_path / "multi"), *args,
           "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id"]
    procs = [subprocess.Popen([*cmd, str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
    manifest = json.loads((tmp_path / "multi" / "manifest.json").read_text())
    assert len(manifest["devices"]) == 4
    assert cli.main(["sweep", "--out", str(tmp_path / "one"), *args]) == 0
    assert (tmp_path / "multi" / "results.csv").read_bytes() == (tmp_path / "one" / "results.csv").read_bytes()
