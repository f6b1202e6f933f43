"""Data collection sharded over devices gives the logs of one device, to float32 rounding.

A device's share of the trials is its own compiled program, so the positions may differ in the last bit
and the 0.1 N-quantised force by one quantum where a rounding flips (seen at 64 trials x 3300 samples).
"""

import os
import subprocess
import sys

import numpy as np

_SCRIPT = """
import sys, jax, numpy as np
from softforce.collect import CollectConfig, collect
logs = collect(CollectConfig(n_trials=3, n_samples=200, chunk_trials=3))
print("DEVICES", len(jax.devices()))
np.savez(sys.argv[1], **{k: v for k, v in logs.items() if isinstance(v, np.ndarray)})
"""


def test_two_devices_collect_the_same_logs_as_one(tmp_path):
    out = {}
    for n in (1, 2):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}", JAX_PLATFORMS="cpu")
        p = subprocess.run([sys.executable, "-c", _SCRIPT, str(tmp_path / f"d{n}.npz")], env=env,
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        assert f"DEVICES {n}" in p.stdout
        out[n] = dict(np.load(tmp_path / f"d{n}.npz"))
    assert out[1]["z"].shape == (3, 200)  # 3 trials: padded to 4 on two devices, trimmed back
    np.testing.assert_array_equal(out[1]["status"], out[2]["status"])
    np.testing.assert_allclose(out[1]["z"], out[2]["z"], rtol=0, atol=1e-6)
    assert np.max(np.abs(out[1]["fz"] - out[2]["fz"])) <= 0.1 + 1e-4
    assert np.mean(out[1]["fz"] == out[2]["fz"]) > 0.99
