"""Data collection, the study's object identification step: the compliance controller on position references.

`collect(config)` runs ``config.n_trials`` rollouts of the compliance controller
``V = p_r' - a F + kp (p_r - p)`` in batched, jitted chunks (a progress bar per
chunk), over a mix of the study's position references and random families
(sinusoids over frequencies and amplitudes, multi-sines, random steps), with
per-trial sponge variation and seeds. `softforce collect --out DIR` writes
``DIR/logs.csv`` (columns t, z, fz, vz_cmd, trial, contact_lost, fault) with its JSON
sidecar, a manifest and two plots of the first trial of each family: ``tracking.png``
(position reference and measured position in mm, force in N, against time in s) and
``hysteresis.png`` (force in N against depth in mm, the sponge's loops). Faults (`softforce.sensors.FaultParams`, none by default) are
injected with ``collect(cfg, faults=...)``; the ``fault`` column flags each sample
they acted on and the sidecar records them.

Examples:
  >>> cfg = CollectConfig(n_trials=2, n_samples=400)
  >>> logs = collect(cfg)
  >>> logs["z"].shape
  (2, 400)
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from .. import trajectories as tr
from ..timing import CONTROL_RATE_HZ
from .._io import OutputLock, write_manifest
from ..config import add_config_arguments, check_fields, from_args, to_dict
from ..control import ComplianceController, ComplianceParams
from ..errors import UsageError, check_range
from ..cells import DEFAULT_CELL, load_cell
from ..plants import make_plant
from ..jit import fast_jit
from ..rollout import batch_axes, rollout_batch
from .runner import check_run_folder

__all__ = ["CollectConfig", "collect", "failed_trials", "write_collected", "plot_collected", "add_arguments", "config_from_args", "main"]

FAMILIES = ("study_sinusoid", "study_step", "sinusoid", "multisine", "steps")


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Data collection settings (defaults: about 80,000 samples, the study's scale).

    Attributes:
      n_trials: number of trials (rollouts).
      n_samples: samples per trial at 125 Hz (3300 = 26.4 s in the study).
      seed: PRNG seed.
      plant: ``"axis"`` or ``"mjx"``.
      cell: the simulated cell, a name (``"study"``, ``"ideal"``) or a cell file
        (`softforce.cells.load_cell`); recorded in the log's sidecar.
      a_mps_per_n: compliance admittance a (m/s per N).
      kp_per_s: compliance position gain (1/s).
      stiffness_spread: per-trial sponge stiffness variation, relative (dimensionless; 0: the
        nominal sponge; scales drawn in [1 - spread, 1 + spread]).
      amplitude_range_m: (low, high) amplitudes of the random position references (m).
      frequency_range_hz: (low, high) frequencies of the random references (Hz).
      chunk_trials: trials per jitted chunk.
      device: where the trials run: ``"auto"`` (the default: the host CPU for the axis plant, whose
        many small per-sample operations compile and run faster there than as a GPU's kernels, and
        JAX's default devices for MJX), ``"cpu"`` or ``"default"`` (JAX's default devices).

    Raises:
      UsageError: a field out of range, naming it.

    Examples:
      >>> cfg = CollectConfig(n_trials=2, n_samples=400)
      >>> cfg.plant, cfg.a_mps_per_n, cfg.amplitude_range_m  # -, m/s per N, m
      ('axis', 0.0002, (0.001, 0.005))
      >>> CollectConfig(plant="ur5")
      Traceback (most recent call last):
        ...
      softforce.errors.UsageError: CollectConfig.plant must be 'axis' or 'mjx' (got 'ur5')
    """

    n_trials: int = 24
    n_samples: int = tr.EPISODE_SAMPLES
    seed: int = 0
    plant: Literal["axis", "mjx"] = "axis"
    cell: str = DEFAULT_CELL
    a_mps_per_n: float = 2.0e-4
    kp_per_s: float = 1.0
    stiffness_spread: float = 0.0
    amplitude_range_m: tuple[float, float] = (0.001, 0.005)
    frequency_range_hz: tuple[float, float] = (0.03, 0.5)
    chunk_trials: int = 32
    device: Literal["auto", "cpu", "default"] = "auto"

    def __post_init__(self):
        check_fields(self)
        load_cell(self.cell)
        check_range("CollectConfig.n_trials", self.n_trials, 1, 100000)
        check_range("CollectConfig.n_samples", self.n_samples, 100, 10**6)
        check_range("CollectConfig.a_mps_per_n", self.a_mps_per_n, 0.0, 1.0)
        check_range("CollectConfig.kp_per_s", self.kp_per_s, 0.0, 1000.0)
        check_range("CollectConfig.stiffness_spread", self.stiffness_spread, 0.0, 0.9)
        check_range("CollectConfig.chunk_trials", self.chunk_trials, 1, 1 << 20)
        check_range("CollectConfig.seed", self.seed, 0, 2**32 - 1)
        nyquist_hz = 0.5 / tr.DT_S
        check_range("CollectConfig.amplitude_range_m", self.amplitude_range_m, 0.0, 0.05, low_inclusive=False)
        check_range("CollectConfig.frequency_range_hz", self.frequency_range_hz, 0.0, nyquist_hz,
                    low_inclusive=False, high_inclusive=False)
        for name in ("amplitude_range_m", "frequency_range_hz"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise UsageError(f"CollectConfig.{name} must be (low, high) with low <= high (got {getattr(self, name)!r})")
        if self.plant not in ("axis", "mjx"):
            raise UsageError(f"CollectConfig.plant must be 'axis' or 'mjx' (got {self.plant!r})")
        if self.device not in ("auto", "cpu", "default"):
            raise UsageError(f"CollectConfig.device must be 'auto', 'cpu' or 'default' (got {self.device!r})")


def _reference(family: int, key, cfg: CollectConfig) -> tr.Reference:
    n = cfg.n_samples
    if family == 0:
        return tr.study_position_reference("sinusoid", n_samples=n)
    if family == 1:
        return tr.study_position_reference("step", n_samples=n)
    if family == 2:
        return tr.random_sinusoid(key, amplitude_range=cfg.amplitude_range_m, frequency_range_hz=cfg.frequency_range_hz, n_samples=n)
    if family == 3:
        return tr.multisine(key, 4, amplitude=cfg.amplitude_range_m[1], frequency_range_hz=cfg.frequency_range_hz, n_samples=n)
    return tr.random_steps(key, level_range=(0.0, cfg.amplitude_range_m[1]), n_samples=n)


def _families(cfg: CollectConfig) -> np.ndarray:
    return np.arange(cfg.n_trials) % len(FAMILIES)


@functools.partial(jax.jit, static_argnums=0)  # one compile instead of dozens of eager ops (slow on a GPU)
def _references(cfg: CollectConfig, key) -> tr.Reference:
    """Trial i's reference from family i mod 5 and key i; one vmap per family keeps the program small."""
    keys = jax.random.split(key, cfg.n_trials)
    fams = _families(cfg)
    rows, parts = [], []
    for f in range(len(FAMILIES)):
        idx = np.flatnonzero(fams == f)
        if len(idx):
            rows.append(idx)
            parts.append(jax.vmap(lambda k, f=f: _reference(f, k, cfg))(keys[idx]))
    order = np.argsort(np.concatenate(rows))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[order], *parts)


@functools.lru_cache(maxsize=None)
def _collect_fn(plant_name: str, devices: tuple):
    """The jitted chunk of trials (compiled once per plant, device set and chunk shape), its trial
    sharding and the plant.

    Each chunk is sharded along its trials over `devices` (the caller pads it to a multiple of
    their count); a trial's numbers depend on the device count only through float32 rounding.
    """
    plant = make_plant(plant_name)
    ctrl = ComplianceController()
    mesh = jax.sharding.Mesh(np.asarray(devices), ("trial",))
    by_trial = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trial"))
    shared = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def batch(base, cparams, ref, s, k):
        c = base.contact
        scaled = jax.vmap(lambda s: c.replace(k_eq_n_per_m=c.k_eq_n_per_m * s, k_branch_n_per_m=c.k_branch_n_per_m * s))(s)
        params = base.replace(contact=scaled)
        out = rollout_batch(plant, params, ctrl, cparams, k, in_axes=(batch_axes(params, "contact"), None), position_ref=ref)
        return out.trace, out.status

    return fast_jit(batch, in_shardings=(shared, shared) + (by_trial,) * 3), by_trial, shared, plant  # MJX on a CPU needs it


@functools.partial(jax.jit, static_argnums=(1,))
def _trial_keys(seed, n_trials: int, stiffness_spread):
    """The references' key, each trial's stiffness scale and rollout key, of a collection's seed (one program)."""
    k_ref, k_sponge, k_run = jax.random.split(jax.random.key(seed), 3)
    scale = 1.0 + stiffness_spread * jax.random.uniform(k_sponge, (n_trials,), minval=-1.0, maxval=1.0)
    return k_ref, scale, jax.random.split(k_run, n_trials)


def _devices(cfg: CollectConfig) -> tuple:
    """The devices of ``cfg.device``: the host CPU's for ``cpu`` (and ``auto`` on the axis plant), else JAX's default ones."""
    if cfg.device == "cpu" or (cfg.device == "auto" and cfg.plant == "axis"):
        try:
            return tuple(jax.devices("cpu"))
        except RuntimeError:  # JAX_PLATFORMS without cpu: run where JAX can
            pass
    return tuple(jax.devices())


def collect(cfg: CollectConfig = CollectConfig(), *, progress: bool = False, faults=None, devices=None) -> dict:
    """Run the data collection; returns numpy arrays of shape (n_trials, n_samples).

    Args:
      cfg: the `CollectConfig`.
      progress: show a progress bar over the chunks.
      faults: `softforce.sensors.FaultParams` injected into every trial (default: none).
      devices: devices to shard each chunk's trials over (default: those of ``cfg.device``); the logs
        depend on them only through float32 rounding (tests/test_collect.py).

    Returns:
      dict with ``t`` (s), ``z`` (m), ``fz`` (N), ``vz_cmd`` (m/s), ``contact_lost`` (bool),
      ``fault`` (`softforce.sensors.FAULT_*` bits per sample), ``z_ref`` (m), ``family``
      (index into `FAMILIES`), ``stiffness_scale``, ``status``, and ``faults`` (the injected
      `FaultParams` as a dict, or None).

    The module docstring's example runs a tiny collection (its jit compile takes seconds, so it is
    not repeated here).
    """
    devs = tuple(_devices(cfg) if devices is None else devices)
    run, by_trial, shared, plant = _collect_fn(cfg.plant, devs)
    base = load_cell(cfg.cell).plant_params(plant.default_params())
    if faults is not None:
        base = base.replace(faults=faults)
    plant.validate(base)
    base = jax.device_put(base, shared)
    with jax.default_device(devs[0]):  # the references and keys too: the logs are those devices' alone
        k_ref, scale, keys = _trial_keys(cfg.seed, cfg.n_trials, cfg.stiffness_spread)
        refs, fams = _references(cfg, k_ref), _families(cfg)
    refs, scale = jax.device_get((refs, scale))  # chunks are sliced on the host: no gather program per chunk size
    cparams = jax.device_put(ComplianceParams(cfg.a_mps_per_n, cfg.kp_per_s), shared)
    chunks = []
    starts = range(0, cfg.n_trials, cfg.chunk_trials)
    if progress:
        from .progress import bar

        starts = bar(list(starts), desc="collect", unit="chunk")
    for i in starts:
        j = min(i + cfg.chunk_trials, cfg.n_trials)
        rows = np.arange(i, j)
        rows = np.concatenate([rows, np.full(-len(rows) % len(devs), i)])
        sl = jax.tree_util.tree_map(lambda x: jax.device_put(x[rows], by_trial), (refs, scale, keys))
        chunks.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[: j - i], jax.device_get(run(base, cparams, *sl))))
    trace = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *[c[0] for c in chunks])
    status = np.concatenate([c[1] for c in chunks])
    t = np.arange(cfg.n_samples) * plant.dt_s
    return {
        "t": np.broadcast_to(t, trace.z_m.shape).copy(),
        "z": np.asarray(trace.z_m, float),
        "fz": np.asarray(trace.force_n, float),
        "vz_cmd": np.asarray(trace.v_cmd_mps, float),
        "contact_lost": ~np.asarray(trace.contact),
        "fault": np.asarray(trace.fault, np.int64),
        "z_ref": np.asarray(trace.z_ref_m, float),
        "family": fams,
        "stiffness_scale": np.asarray(scale),
        "status": status,
        "faults": None if faults is None else to_dict_params(base.faults),
    }


def write_collected(out_dir, logs: dict, cfg: CollectConfig) -> Path:
    """Write ``logs.csv`` (one file, a ``trial`` column) and its JSON sidecar; returns the CSV path.

    Args:
      out_dir: output folder (created if missing).
      logs: what `collect` returns (``t`` in s, ``z`` in m, ``fz`` in N, ``vz_cmd`` in m/s, shape
        (n_trials, n_samples)).
      cfg: the `CollectConfig` the logs were collected with (recorded in the sidecar).

    Returns:
      The path of ``logs.csv``; `softforce.logs.read_log` reads it back.

    Examples:
      >>> import tempfile
      >>> import numpy as np
      >>> cfg = CollectConfig(n_trials=1, n_samples=100)
      >>> n = cfg.n_samples
      >>> logs = {"t": np.arange(n)[None] / 125.0, "z": np.zeros((1, n)), "fz": np.zeros((1, n)),
      ...         "vz_cmd": np.zeros((1, n)), "contact_lost": np.zeros((1, n), bool), "family": np.array([0]),
      ...         "stiffness_scale": np.ones(1), "status": np.zeros(1, int)}  # a stand-in for collect(cfg)
      >>> tmp = tempfile.TemporaryDirectory()
      >>> path = write_collected(tmp.name, logs, cfg)
      >>> path.name, sorted(p.name for p in path.parent.iterdir())
      ('logs.csv', ['logs.csv', 'logs.csv.json'])
      >>> tmp.cleanup()
    """
    from .._version import __version__
    from ..logs import write_log

    n_trials, n = logs["z"].shape
    path = Path(out_dir) / "logs.csv"
    cell = load_cell(cfg.cell)
    plant_params = cell.plant_params(make_plant(cfg.plant).default_params())
    meta = {
        "cell": cell.to_dict(),
        "sample_rate_hz": CONTROL_RATE_HZ,
        "source": f"softforce collect ({cfg.plant} plant)",
        "plant": cfg.plant,
        "sponge": to_dict_params(plant_params.contact),
        "preload_depth_m": float(plant_params.preload_depth_m),
        "stiffness_scale": logs["stiffness_scale"].tolist(),
        "families": [FAMILIES[int(f)] for f in logs["family"]],
        "status": logs["status"].tolist(),
        "faults": logs.get("faults"),
        "seed": cfg.seed,
        "config": to_dict(cfg),
        "softforce_version": __version__,
    }
    write_log(
        path,
        t=logs["t"].reshape(-1),
        z=logs["z"].reshape(-1),
        fz=logs["fz"].reshape(-1),
        vz_cmd=logs["vz_cmd"].reshape(-1),
        trial=np.repeat(np.arange(n_trials), n),
        contact_lost=logs["contact_lost"].reshape(-1).astype(int),
        fault=logs["fault"].reshape(-1) if "fault" in logs else None,
        meta=meta,
    )
    return path


def to_dict_params(tree) -> dict:
    """A JSON-ready dict of a parameter pytree (flax.struct dataclass)."""
    out = {}
    for f in dataclasses.fields(tree):
        v = getattr(tree, f.name)
        out[f.name] = to_dict_params(v) if dataclasses.is_dataclass(v) else np.asarray(v).tolist()
    return out


def add_arguments(p) -> None:
    """The ``softforce collect`` options: ``--out``, and one per `CollectConfig` field (`add_config_arguments`).

    Args:
      p: an `argparse.ArgumentParser` (or subparser) to add them to.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> args = parser.parse_args(["--out", "run", "--trials", "4"])
      >>> args.out, args.n_trials
      ('run', 4)
    """
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (logs.csv and its sidecar, tracking.png, hysteresis.png, config.json, manifest.json)")
    add_config_arguments(p, CollectConfig, aliases={"n_trials": ["--trials"], "n_samples": ["--samples"]})


def config_from_args(args) -> CollectConfig:
    """The `CollectConfig` of parsed arguments (`softforce.config.from_args`).

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Examples:
      >>> import argparse
      >>> parser = argparse.ArgumentParser()
      >>> add_arguments(parser)
      >>> cfg = config_from_args(parser.parse_args(["--out", "run", "--trials", "4", "--stiffness-spread", "0.2"]))
      >>> cfg.n_trials, cfg.stiffness_spread, cfg.n_samples
      (4, 0.2, 3300)
    """
    return from_args(CollectConfig, args)


CONFIG_CLASS = CollectConfig


def plot_collected(out: Path, logs: dict, csv_path: Path) -> None:
    """Write ``tracking.png`` (position reference vs measured, force) and ``hysteresis.png`` (force vs depth).

    One curve per reference family, its first trial; the depth is the sidecar's preload plus z.

    Args:
      out: output folder.
      logs: what `collect` returns (positions in m, forces in N; plotted in mm and N).
      csv_path: the ``logs.csv`` `write_collected` wrote (its sidecar gives the preload depth).
    """
    import json

    from .. import plots
    from ..logs import sidecar_path

    preload_depth_m = float(json.loads(sidecar_path(csv_path).read_text())["preload_depth_m"])
    first = [int(np.flatnonzero(logs["family"] == f)[0]) for f in range(len(FAMILIES)) if (logs["family"] == f).any()]

    def name(j):
        return f"trial {j}: {FAMILIES[int(logs['family'][j])]}"

    plots.position_tracking(out / "tracking.png", logs["t"][0],
                            [(name(j), logs["z_ref"][j], logs["z"][j], logs["fz"][j]) for j in first],
                            title="data collection: compliance controller on position references")
    plots.hysteresis(out / "hysteresis.png",
                     [plots.Loop(name(j), 1e3 * (preload_depth_m + logs["z"][j]), logs["fz"][j]) for j in first],
                     title=f"collected logs (depth = preload {preload_depth_m * 1e3:.1f} mm + z)")


def main(args) -> int:
    """``softforce collect``: run `collect` and write its outputs into ``args.out``.

    The outputs: ``logs.csv`` with its sidecar, ``tracking.png``, ``hysteresis.png``, ``config.json``
    and ``manifest.json``. No example: a collection at the study's scale takes a while.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status: 0, or 1 where a trial's simulation failed (its status is in the sidecar, and
      `softforce.logs.read_log` refuses the log).
    """
    cfg = config_from_args(args)
    out = Path(args.out)
    with OutputLock(out):
        check_run_folder(out, {"config.json": to_dict(cfg)}, what="a collect run")
        logs = collect(cfg, progress=True)
        path = write_collected(out, logs, cfg)
        plot_collected(out, logs, path)
        write_manifest(out, to_dict(cfg), seed=cfg.seed)
    lost = logs["contact_lost"].mean()
    print(f"wrote {path} ({logs['z'].size} samples, {cfg.n_trials} trials, contact lost in {lost:.1%} of samples)")
    print(f"outputs in {out}/ (logs.csv, logs.csv.json, tracking.png, hysteresis.png, config.json, manifest.json)")
    failed = failed_trials(logs)
    if failed:
        print(f"softforce collect: {failed}: logs.csv keeps them to look at, and train, identify and calibrate refuse it; "
              f"a cell the plant cannot simulate? (softforce sweep and robust flag the same)", file=sys.stderr)
        return 1
    return 0


def failed_trials(logs: dict, where: str = "") -> str | None:
    """``"N of M trials failed in the simulation<where> (trial i: what)"`` of `collect`'s logs, or None if none did.

    Examples:
      >>> failed_trials({"status": np.array([0, 2, 0])})
      '1 of 3 trials failed in the simulation (trial 1: diverged (tool further than 0.2 m from the sponge or force above 10 kN))'
      >>> failed_trials({"status": np.zeros(3, int)}) is None
      True
    """
    from ..plants.base import describe_status

    status = np.asarray(logs["status"])
    failed = np.flatnonzero(status != 0)
    if not failed.size:
        return None
    return (f"{failed.size} of {status.size} trials failed in the simulation{where} (trial {int(failed[0])}: "
            f"{describe_status(int(status[failed[0]]))})")
