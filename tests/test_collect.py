"""Data collection sharded over devices gives the logs of one device, to float32 rounding.

A device's share of the trials is its own compiled program, so the positions may differ in the last bit
and the 0.1 N-quantised force by one quantum where a rounding flips (seen at 64 trials x 3300 samples).
"""

import numpy as np

_SCRIPT = """
import sys, jax, numpy as np
from softforce.jobs.collect import CollectConfig, collect
logs = collect(CollectConfig(n_trials=3, n_samples=200, chunk_trials=3))
print("DEVICES", len(jax.devices()))
np.savez(sys.argv[1], **{k: v for k, v in logs.items() if isinstance(v, np.ndarray)})
"""


def test_two_devices_collect_the_same_logs_as_one(tmp_path, run_on_devices):
    import jax

    from softforce.jobs.collect import CollectConfig, collect

    assert len(jax.devices()) == 1  # the test's own process: one device, no subprocess to start
    out = {1: collect(CollectConfig(n_trials=3, n_samples=200, chunk_trials=3))}
    assert "DEVICES 2" in run_on_devices(_SCRIPT, 2, tmp_path / "d2.npz")
    out[2] = dict(np.load(tmp_path / "d2.npz"))
    assert out[1]["z"].shape == (3, 200)  # 3 trials: padded to 4 on two devices, trimmed back
    np.testing.assert_array_equal(out[1]["status"], out[2]["status"])
    np.testing.assert_allclose(out[1]["z"], out[2]["z"], rtol=0, atol=1e-6)
    assert np.max(np.abs(out[1]["fz"] - out[2]["fz"])) <= 0.1 + 1e-4
    assert np.mean(out[1]["fz"] == out[2]["fz"]) > 0.99


def test_the_axis_plant_collects_on_the_host_and_a_bad_device_is_refused():
    """``CollectConfig.device``: ``auto`` runs the axis plant on the host CPU's devices and MJX on JAX's default ones."""
    import jax
    import pytest

    from softforce.errors import UsageError
    from softforce.jobs.collect import CollectConfig, _devices

    cpus, gpus = tuple(jax.devices("cpu")), ("gpu:0", "gpu:1")  # a GPU host, as _devices sees it
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(jax, "devices", lambda backend=None: list(cpus) if backend == "cpu" else list(gpus))
        assert _devices(CollectConfig()) == cpus
        assert _devices(CollectConfig(plant="mjx")) == gpus
        assert _devices(CollectConfig(plant="mjx", device="cpu")) == cpus
        assert _devices(CollectConfig(device="default")) == gpus
    with pytest.raises(UsageError, match=r"CollectConfig.device must be 'auto', 'cpu' or 'default' \(got 'gpu'\)"):
        CollectConfig(device="gpu")
