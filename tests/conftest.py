"""Shared test helpers."""

import os
import subprocess
import sys

import pytest


def _run_on_devices(script: str, n_devices: int, *args: str, timeout: int = 300) -> str:
    """Run `script` (``python -c``) in a fresh process that sees `n_devices` CPU devices; its stdout."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", script, *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout


@pytest.fixture
def run_on_devices():
    """`_run_on_devices(script, n_devices, *args)`: a script's stdout from a process with that many CPU devices."""
    return _run_on_devices
