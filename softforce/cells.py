"""Simulated cells as files: every parameter of the cell with units, named or loaded from JSON.

A *cell* is what the controllers face: the sponge, the preload, the arm's velocity response, the
command latency and the force and position sensors. The named cells ship as JSON files in
``assets/cells/`` (`CELL_NAMES`): ``study`` (calibrated to the study's measurements; each
figure's source is in the file's ``"sources"``) and ``ideal`` (the quiet cell softforce used
before). `load_cell` takes a name or a path; a file with a missing, unknown or out-of-range
field is refused naming the field and the allowed range.

Examples:
  >>> cell = load_cell("study")
  >>> cell.name, cell.latency_steps, cell.sensor["force_noise_std_n"]
  ('study', 3, 0.22)
  >>> pp = cell.plant_params()
  >>> float(pp.preload_depth_m)
  0.01
  >>> load_cell("lab")
  Traceback (most recent call last):
  ...
  softforce.errors.UsageError: unknown cell 'lab': give a cell file (.json) or one of ideal, study
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from .errors import UsageError

__all__ = ["Cell", "CELL_NAMES", "DEFAULT_CELL", "load_cell", "check_cell", "check_axis_step", "cell_path", "FIELDS", "MAX_AXIS_STEP"]

DEFAULT_CELL = "study"
"""The cell of `softforce reproduce` and the other simulating jobs unless told otherwise."""

# field -> (low, high, integer); None: unbounded on that side. Every field is required.
FIELDS = {
    "sponge.k_eq_n_per_m": (1.0, 1e6, False),
    "sponge.k_branch_n_per_m": (0.0, 1e6, False),
    "sponge.tau_branch_s": (1e-3, 1e4, False),
    "preload_depth_m": (1e-4, 0.05, False),
    "arm.mass_kg": (0.1, 1e3, False),
    "arm.stiffness_n_per_m": (1.0, 1e8, False),
    "arm.damping_ns_per_m": (0.0, 1e6, False),
    "latency_steps": (0, 7, True),
    "sensor.force_noise_std_n": (0.0, 10.0, False),
    "sensor.force_resolution_n": (0.0, 5.0, False),
    "sensor.position_noise_std_m": (0.0, 0.01, False),
    "sensor.position_spike_prob": (0.0, 1.0, False),
    "sensor.position_spike_m": (0.0, 0.05, False),
    "rest_between_trials_s": (0.0, 3600.0, False),
}
"""Every numeric field of a cell file, dotted, with its allowed range (low, high, integer)."""
MAX_AXIS_STEP = 1.0
"""The largest ``h sqrt(k / m)`` a cell may give the axis plant (dimensionless: its 2 ms substep ``h`` times the
undamped frequency of the arm's mass ``m`` on its servo and the sponge, ``k`` their stiffnesses summed). Its
semi-implicit Euler is unstable from 2, and already inaccurate below: an undamped 0.1 kg arm at 1.47 gave 3.7 times the
force MSE of the same cell at 64 substeps (docs/results/axis_step_limit_s16.txt); the study cell is at 0.15."""
_UNITS = {"n_per_m": "N/m", "_s": "s", "_m": "m", "_kg": "kg", "ns_per_m": "N s/m", "_n": "N"}
_TOP = ("name", "description", "sponge", "preload_depth_m", "arm", "latency_steps", "sensor", "rest_between_trials_s", "sources")
_OPTIONAL = ("description", "sources")


def _cells_dir() -> Path:
    from .assets import asset_path

    return Path(asset_path()) / "cells"


def cell_path(name: str) -> Path:
    """The file of a named cell (``assets/cells/NAME.json``)."""
    return _cells_dir() / f"{name}.json"


CELL_NAMES = ("ideal", "study")
"""The cells that ship with softforce (files in ``assets/cells/``)."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """A simulated cell; hashable (a jit cache key), convertible to `PlantParams`.

    Attributes:
      name: the cell's name (a named cell's, or the file's ``"name"``).
      description: one line on what it models.
      sponge_items: the hysteretic sponge (`softforce.contact.HystereticSponge`), read as the dict
        `sponge`: ``{"k_eq_n_per_m", "k_branch_n_per_m" (list), "tau_branch_s" (list)}``.
      preload_depth_m: tool depth at trial start, sponge relaxed there (m).
      arm_items: the axis plant's velocity servo, read as `arm`: ``{"mass_kg",
        "stiffness_n_per_m", "damping_ns_per_m"}`` (the MJX plant uses its MuJoCo UR10 instead).
      latency_steps: command latency (control samples of 8 ms).
      sensor_items: the sensors, read as `sensor`: ``{"force_noise_std_n", "force_resolution_n",
        "position_noise_std_m", "position_spike_prob", "position_spike_m"}``
        (`softforce.sensors.SensorParams`).
      rest_between_trials_s: rest at the preload between the trials of a multi-trial run (s).
      sources_items: field -> where its value comes from (text), read as `sources`.
    """

    name: str
    description: str
    sponge_items: tuple
    preload_depth_m: float
    arm_items: tuple
    latency_steps: int
    sensor_items: tuple
    rest_between_trials_s: float
    sources_items: tuple = ()

    @staticmethod
    def _thaw(items):
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in items}

    @property
    def sponge(self) -> dict:
        return self._thaw(self.sponge_items)

    @property
    def arm(self) -> dict:
        return self._thaw(self.arm_items)

    @property
    def sensor(self) -> dict:
        return self._thaw(self.sensor_items)

    @property
    def sources(self) -> dict:
        return self._thaw(self.sources_items)

    def to_dict(self) -> dict:
        """The cell as its JSON file holds it (every parameter, units in the names)."""
        return {"name": self.name, "description": self.description, "sponge": self.sponge,
                "preload_depth_m": self.preload_depth_m, "arm": self.arm, "latency_steps": self.latency_steps,
                "sensor": self.sensor, "rest_between_trials_s": self.rest_between_trials_s, "sources": self.sources}

    def plant_params(self, base=None):
        """The cell as `softforce.plants.PlantParams` (faults from `base`, default none).

        Args:
          base: `PlantParams` whose other fields (faults) are kept; default ``PlantParams()``.
        """
        from .contact import HystereticSponge
        from .plants.base import AxisArmParams, PlantParams
        from .sensors import SensorParams

        import jax.numpy as jnp

        base = PlantParams() if base is None else base
        s = self.sponge
        law = HystereticSponge(k_eq_n_per_m=s["k_eq_n_per_m"], k_branch_n_per_m=jnp.asarray(s["k_branch_n_per_m"]),
                               tau_branch_s=jnp.asarray(s["tau_branch_s"]))
        return base.replace(contact=law, sensor=SensorParams(**self.sensor), arm=AxisArmParams(**self.arm),
                            latency_steps=self.latency_steps, preload_depth_m=self.preload_depth_m)

    @classmethod
    def from_dict(cls, data, where: str = "cell") -> "Cell":
        """A validated cell from a dict (a cell file's content); `UsageError` naming a bad field."""
        if not isinstance(data, dict):
            raise UsageError(f"{where}: a cell file holds a JSON object (got {type(data).__name__})")
        unknown = sorted(set(data) - set(_TOP))
        if unknown:
            raise UsageError(f"{where}: unknown field {unknown[0]!r}; allowed: {', '.join(_TOP)}")
        for key in _TOP:
            if key not in data and key not in _OPTIONAL:
                raise UsageError(f"{where}: missing field {key!r} (every cell file has {', '.join(k for k in _TOP if k not in _OPTIONAL)})")
        groups = {g: sorted(k.split(".")[1] for k in FIELDS if k.startswith(g + ".")) for g in ("sponge", "arm", "sensor")}
        for g, keys in groups.items():
            sub = data[g]
            if not isinstance(sub, dict):
                raise UsageError(f"{where}: field {g!r} must be an object with {', '.join(keys)}")
            extra = sorted(set(sub) - set(keys))
            if extra:
                raise UsageError(f"{where}: unknown field '{g}.{extra[0]}'; allowed: {', '.join(keys)}")
            missing = [k for k in keys if k not in sub]
            if missing:
                raise UsageError(f"{where}: missing field '{g}.{missing[0]}'")
        for dotted, (lo, hi, integer) in FIELDS.items():
            g, _, k = dotted.partition(".")
            value = data[g][k] if k else data[g]
            for v in (value if isinstance(value, list) else [value]):
                _check(where, dotted, v, lo, hi, integer)
        s = data["sponge"]
        if not isinstance(s["k_branch_n_per_m"], list) or not isinstance(s["tau_branch_s"], list) or \
                len(s["k_branch_n_per_m"]) != len(s["tau_branch_s"]) or not s["tau_branch_s"]:
            raise UsageError(f"{where}: sponge.k_branch_n_per_m and sponge.tau_branch_s must be lists of the same length >= 1")
        name = data["name"]
        if not isinstance(name, str) or not name:
            raise UsageError(f"{where}: field 'name' must be a non-empty string")
        if not isinstance(data.get("description", ""), str):
            raise UsageError(f"{where}: field 'description' must be a string")
        sources = data.get("sources") or {}
        if not isinstance(sources, dict) or not all(isinstance(v, str) for v in sources.values()):
            raise UsageError(f"{where}: field 'sources' must be an object of field -> where its value comes from (text)")
        from .plants.base import DIVERGED_FORCE_N

        preload_n = float(s["k_eq_n_per_m"]) * float(data["preload_depth_m"])
        if preload_n >= DIVERGED_FORCE_N:
            raise UsageError(f"{where}: the preload force sponge.k_eq_n_per_m x preload_depth_m = {preload_n:.3g} N is at or beyond "
                             f"the {DIVERGED_FORCE_N:g} N at which a simulation counts as diverged: every rollout would fail at "
                             f"its first sample; lower the stiffness or the preload depth")
        check_axis_step(where, data["arm"], s)
        freeze = lambda d: tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in sorted(d.items()))  # noqa: E731
        sponge = {"k_eq_n_per_m": float(s["k_eq_n_per_m"]), "k_branch_n_per_m": [float(v) for v in s["k_branch_n_per_m"]],
                  "tau_branch_s": [float(v) for v in s["tau_branch_s"]]}
        return cls(name=name, description=str(data.get("description", "")), sponge_items=freeze(sponge),
                   preload_depth_m=float(data["preload_depth_m"]), arm_items=freeze({k: float(v) for k, v in data["arm"].items()}),
                   latency_steps=int(data["latency_steps"]), sensor_items=freeze({k: float(v) for k, v in data["sensor"].items()}),
                   rest_between_trials_s=float(data["rest_between_trials_s"]),
                   sources_items=freeze({str(k): v for k, v in sources.items()}))

    def save(self, path: str | os.PathLike) -> Path:
        """Write the cell as a cell file (atomically)."""
        from ._io import atomic_write_json

        path = Path(path)
        atomic_write_json(path, self.to_dict())
        return path


def _unit(field: str) -> str:
    for suffix, unit in sorted(_UNITS.items(), key=lambda kv: -len(kv[0])):
        if field.endswith(suffix):
            return f" {unit}"
    return ""


def _check(where, field, v, lo, hi, integer):
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok_type or (not integer and not math.isfinite(v)):
        raise UsageError(f"{where}: field {field!r} must be {kind} in [{lo:g}, {hi:g}]{_unit(field)} (got {v!r})")
    if not lo <= v <= hi:
        raise UsageError(f"{where}: field {field!r} = {v:g} is out of range; allowed [{lo:g}, {hi:g}]{_unit(field)}")


def load_cell(name_or_path: str | os.PathLike | Cell) -> Cell:
    """A cell by name (`CELL_NAMES`) or from a cell file (``.json``).

    Args:
      name_or_path: a named cell, a path to a cell file, or a `Cell` (returned as is).

    Raises:
      UsageError: an unknown name, an unreadable file, or a missing, unknown or out-of-range field.
    """
    if isinstance(name_or_path, Cell):
        return name_or_path
    text = str(name_or_path)
    if text in CELL_NAMES:
        path = cell_path(text)
    elif text.endswith(".json") or os.sep in text or Path(text).is_file():
        path = Path(text)
        if path.is_dir() and (path / "cell.json").is_file():
            path = path / "cell.json"
    else:
        raise UsageError(f"unknown cell {text!r}: give a cell file (.json) or one of {', '.join(CELL_NAMES)}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"cell file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UsageError(f"cell file {path} is not readable JSON ({e})") from None
    return Cell.from_dict(data, where=f"cell file {path}")


def check_axis_step(where: str, arm: dict, sponge: dict, stiffness_scale: float = 1.0) -> float:
    """``h sqrt(k / m)`` of the axis plant on an arm and a sponge (`MAX_AXIS_STEP`); `UsageError` above it.

    Args:
      where: what the message names first (the cell file, or the option that scales the sponge).
      arm: a cell's ``arm`` (``mass_kg``, ``stiffness_n_per_m``).
      sponge: a cell's ``sponge`` (``k_eq_n_per_m``, ``k_branch_n_per_m``).
      stiffness_scale: the sponge's stiffnesses scaled by this (a sweep's largest stiffness scale).

    Examples:
      >>> study = load_cell("study")
      >>> round(check_axis_step("cell", study.arm, study.sponge), 2)
      0.15
      >>> check_axis_step("--stiffness 2000 on cell study", study.arm, study.sponge, 2000.0)
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: --stiffness 2000 on cell study: the axis plant cannot integrate this arm: its 2 ms substep times sqrt((arm.stiffness_n_per_m + the sponge's stiffnesses) / arm.mass_kg) = sqrt(6.834e+06 / 6.76) is 2.01, above 1 (the study cell's is 0.15; at 2 the integration is unstable, and a chattering tool reads as protective stops): a heavier or softer arm, or a softer sponge
    """
    from .plants.base import Plant

    k_sponge = float(sponge["k_eq_n_per_m"]) + sum(map(float, sponge["k_branch_n_per_m"]))
    k_total = float(arm["stiffness_n_per_m"]) + stiffness_scale * k_sponge
    h_s = Plant.dt_s / Plant.n_substeps
    step = h_s * math.sqrt(k_total / float(arm["mass_kg"]))
    if step > MAX_AXIS_STEP:
        raise UsageError(f"{where}: the axis plant cannot integrate this arm: its {h_s * 1e3:g} ms substep times "
                         f"sqrt((arm.stiffness_n_per_m + the sponge's stiffnesses) / arm.mass_kg) = "
                         f"sqrt({k_total:.4g} / {float(arm['mass_kg']):.4g}) is {step:.3g}, above {MAX_AXIS_STEP:g} (the study "
                         f"cell's is 0.15; at 2 the integration is unstable, and a chattering tool reads as protective stops): "
                         f"a heavier or softer arm, or a softer sponge")
    return step


def check_cell(field: str, name_or_path) -> Cell:
    """`load_cell`, its `UsageError` prefixed with the config field it came from (``"SweepConfig.cell"``).

    Examples:
      >>> check_cell("SweepConfig.cell", "lab")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: SweepConfig.cell: unknown cell 'lab': give a cell file (.json) or one of ideal, study
    """
    try:
        return load_cell(name_or_path)
    except UsageError as e:
        raise UsageError(f"{field}: {e}") from None
