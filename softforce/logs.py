"""Robot logs: the CSV schema, its JSON sidecar, `read_log` (validation) and `write_log`.

Log schema (one CSV per file, one header row, comma separated, one row per sample):

=================  ====  ==========================================================
column             unit  meaning
=================  ====  ==========================================================
``t``              s     time; within a trial strictly increasing at the sample rate
``z``              m     tool position along the tool axis, positive into the
                         sponge, zeroed at trial start
``fz``             N     force along the tool axis, compressive positive, zeroed at
                         trial start (the tool already rests in the sponge)
``vz_cmd``         m/s   commanded tool velocity along the axis
``trial``          -     optional integer trial id; rows of a trial are contiguous
                         (absent: the whole file is trial 0)
``contact_lost``   -     optional 0/1 flag (known only in simulation)
``fault``          -     optional integer >= 0: bit field of the faults injected into
                         that sample (`softforce.sensors.FAULT_*`; simulation only)
=================  ====  ==========================================================

Other columns are ignored (a name close to a schema column is refused as a
likely misspelling). Next to ``run.csv`` an optional sidecar ``run.csv.json``
holds a free-form JSON object; its ``sample_rate_hz`` (Hz) declares the rate the
log must have (default: the ``sample_rate_hz`` argument of `read_log`, else 125 Hz).
A real robot log in this schema works wherever a simulated one does
(`softforce collect` writes simulated ones; `softforce.dataset` turns logs into the
model's features and targets).

Examples:
  >>> import numpy as np
  >>> t = np.arange(400) / 125.0                              # one trial of 3.2 s at 125 Hz
  >>> z = 0.003 * np.sin(2 * np.pi * 0.2 * t)                 # m
  >>> log = Log(t=t, z=z, fz=1500.0 * z, vz_cmd=np.gradient(z, t), trial=np.zeros(400, int))
  >>> log.n_samples, log.trial_ids, log.sample_rate_hz
  (400, (0,), 125.0)
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import io
import json
import math
import os
import typing
from pathlib import Path

import numpy as np

from . import _io
from ._version import __version__
from .errors import UsageError
from .timing import CONTROL_RATE_HZ as DEFAULT_SAMPLE_RATE_HZ

__all__ = [
    "CONVENTION_KEYS",
    "DEFAULT_SAMPLE_RATE_HZ",
    "DT_TOLERANCE",
    "MAX_COMMAND_MPS",
    "MAX_TOOL_TRAVEL_M",
    "MIN_DIRECTION_TRAVEL_M",
    "MIN_TRIAL_SAMPLES",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "Log",
    "LogConventions",
    "apply_conventions",
    "REMEDIES",
    "check_conventions", "check_magnitudes",
    "read_log",
    "sidecar_path",
    "write_log",
]

REQUIRED_COLUMNS = ("t", "z", "fz", "vz_cmd")
OPTIONAL_COLUMNS = ("trial", "contact_lost", "fault")
MIN_TRIAL_SAMPLES = 50
"""Fewest samples a trial may have: 50, more than twice the padding of the zero-phase filter that
`softforce.dataset` runs over each trial (tests/test_data.py checks it)."""
DT_TOLERANCE = 0.05
"""Allowed deviation of each time step from 1 / sample rate, as a fraction of it."""


# --------------------------------------------------------------------------- logs


@dataclasses.dataclass(frozen=True, eq=False)
class Log:
    """One robot or simulated log, validated.

    Attributes:
      t: time (s), shape (n,).
      z: tool position (m), positive into the sponge, shape (n,).
      fz: compressive force (N), shape (n,).
      vz_cmd: commanded velocity (m/s), shape (n,).
      trial: trial id of each row (int64), shape (n,); rows of a trial are contiguous.
      contact_lost: 0/1 flags (bool), shape (n,), or None when the log has no such column.
      fault: `softforce.sensors.FAULT_*` bit fields (int64), shape (n,), or None when the
        log has no such column (real logs).
      meta: the sidecar's JSON object ({} without a sidecar).
      sample_rate_hz: the rate the log was validated against (Hz).
      source: where it came from (file path or a description).
      ignored_columns: columns of the CSV outside the schema.

    Examples:
      >>> import numpy as np
      >>> t = np.tile(np.arange(400) / 125.0, 2)  # s
      >>> log = Log(t=t, z=np.zeros(800), fz=np.zeros(800), vz_cmd=np.zeros(800), trial=np.repeat([0, 1], 400))
      >>> [(tid, s.start, s.stop) for tid, s in log.trial_slices()]
      [(0, 0, 400), (1, 400, 800)]
    """

    t: np.ndarray
    z: np.ndarray
    fz: np.ndarray
    vz_cmd: np.ndarray
    trial: np.ndarray
    contact_lost: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)
    sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ
    source: str = "<memory>"
    ignored_columns: tuple[str, ...] = ()
    fault: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def trial_ids(self) -> tuple[int, ...]:
        """Trial ids in the order they appear."""
        ids, first = np.unique(self.trial, return_index=True)
        return tuple(int(i) for i in ids[np.argsort(first)])

    def trial_slices(self) -> list[tuple[int, slice]]:
        """``(trial_id, slice of rows)`` for each trial, in file order."""
        if self.n_samples == 0:
            return []
        change = np.flatnonzero(np.diff(self.trial) != 0) + 1
        starts = np.r_[0, change]
        ends = np.r_[change, self.n_samples]
        return [(int(self.trial[s]), slice(int(s), int(e))) for s, e in zip(starts, ends)]

    def write(self, path: str | os.PathLike) -> None:
        """Write this log with `write_log` (CSV + sidecar with `meta`)."""
        meta = dict(self.meta)
        meta.setdefault("sample_rate_hz", self.sample_rate_hz)
        write_log(path, self.t, self.z, self.fz, self.vz_cmd, trial=self.trial, contact_lost=self.contact_lost, meta=meta,
                  fault=self.fault)


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a log: ``run.csv`` -> ``run.csv.json``.

    Examples:
      >>> sidecar_path("logs/run.csv").as_posix()
      'logs/run.csv.json'
    """
    path = Path(path)
    return path.with_name(path.name + ".json")


def _fmt_num(v: float) -> str:
    return repr(float(v))


def write_log(path, t, z, fz, vz_cmd, trial=None, contact_lost=None, meta=None, fault=None) -> None:
    """Write a log as CSV plus its JSON sidecar, both atomically.

    Args:
      path: the CSV file to write (folders are created).
      t: time (s), shape (n,).
      z: tool position (m), positive into the sponge, shape (n,).
      fz: compressive force (N), shape (n,).
      vz_cmd: commanded tool velocity (m/s), shape (n,).
      trial: optional integer trial ids, shape (n,).
      contact_lost: optional 0/1 (or bool) flags, shape (n,).
      meta: optional JSON-serialisable dict for the sidecar (plant and sponge
        parameters, seed, ...). ``sample_rate_hz`` is filled in from `t` when
        absent; ``softforce_version`` is added.
      fault: optional fault bit fields (integers >= 0, `softforce.sensors.FAULT_*`), shape (n,).

    Raises:
      UsageError: arrays of different lengths, non-finite values, bad flags or meta.

    Values are written with ``repr`` (shortest round-trip), so `read_log` gives the
    same float64 numbers back. The log and its sidecar are replaced together or not at all
    (`softforce._io.atomic_write_files`): a full disk leaves neither half-written.

    Examples:
      >>> import json, tempfile
      >>> import numpy as np
      >>> from pathlib import Path
      >>> tmp = tempfile.TemporaryDirectory()
      >>> path = Path(tmp.name) / "run.csv"
      >>> t = np.arange(100) / 125.0  # s, at 125 Hz
      >>> write_log(path, t, z=0.002 * np.sin(t), fz=5.0 * np.sin(t), vz_cmd=0.002 * np.cos(t))
      >>> path.read_text().splitlines()[0]
      't,z,fz,vz_cmd'
      >>> json.loads(sidecar_path(path).read_text())["sample_rate_hz"]
      125.0
      >>> tmp.cleanup()
    """
    cols = {"t": t, "z": z, "fz": fz, "vz_cmd": vz_cmd}
    arrays = {}
    for name, v in cols.items():
        a = np.asarray(v, dtype=float)
        if a.ndim != 1:
            raise UsageError(f"write_log: {name} must be a 1-D array (got shape {a.shape})")
        if not np.all(np.isfinite(a)):
            raise UsageError(f"write_log: {name} must be finite (found NaN or inf)")
        arrays[name] = a
    n = arrays["t"].shape[0]
    for name, a in arrays.items():
        if a.shape[0] != n:
            raise UsageError(f"write_log: {name} has {a.shape[0]} samples but t has {n}; all columns must have the same length")
    if trial is not None:
        tr = np.asarray(trial)
        if tr.shape != (n,) or not np.all(np.isfinite(tr.astype(float))) or np.any(tr.astype(float) != np.round(tr.astype(float))):
            raise UsageError(f"write_log: trial must be {n} integers")
        arrays["trial"] = tr.astype(np.int64)
    if contact_lost is not None:
        cl = np.asarray(contact_lost)
        if cl.shape != (n,) or not np.all(np.isin(cl.astype(float), (0.0, 1.0))):
            raise UsageError(f"write_log: contact_lost must be {n} flags of 0 or 1")
        arrays["contact_lost"] = cl.astype(np.int64)
    if fault is not None:
        fl = np.asarray(fault)
        ok = fl.shape == (n,) and np.all(np.isfinite(fl.astype(float)))
        if not ok or np.any(fl.astype(float) != np.round(fl.astype(float))) or np.any(fl.astype(float) < 0):
            raise UsageError(f"write_log: fault must be {n} integers >= 0 (bit fields of softforce.sensors.FAULT_*)")
        arrays["fault"] = fl.astype(np.int64)
    meta = {} if meta is None else dict(meta)
    if not isinstance(meta, dict):
        raise UsageError(f"write_log: meta must be a dict (got {type(meta).__name__})")
    if "sample_rate_hz" not in meta and n >= 2:
        meta["sample_rate_hz"] = float(np.round(1.0 / np.median(np.diff(arrays["t"])), 9))
    meta.setdefault("softforce_version", __version__)
    try:
        json.dumps(meta, default=_io._json_default)
    except (TypeError, ValueError) as e:
        raise UsageError(f"write_log: meta must be JSON-serialisable ({e})") from None

    names = list(arrays)
    lines = [",".join(names)]
    cols_as_text = []
    for name in names:
        a = arrays[name]
        cols_as_text.append([str(int(v)) for v in a] if a.dtype == np.int64 else [_fmt_num(v) for v in a.tolist()])
    lines.extend(",".join(row) for row in zip(*cols_as_text))
    side = json.dumps(meta, indent=2, default=_io._json_default) + "\n"
    _io.atomic_write_files({path: ("\n".join(lines) + "\n").encode("utf-8"), sidecar_path(path): side.encode("utf-8")})


# --------------------------------------------------------------------------- units and signs


_LENGTH_UNITS = {"m": 1.0, "mm": 1e-3}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3}
MAX_TOOL_TRAVEL_M = 0.05
"""The largest ``|z|`` (m) a plausible log reaches: a tool moves a few mm, at most some cm, in a sponge."""
MAX_COMMAND_MPS = 1.0
"""The largest ``|vz_cmd|`` (m/s) a plausible log reaches (the study's arm clamps at 0.05 m/s)."""
MIN_PRESS_FORCE_N = 0.05
"""A log whose tool travels `MIN_PRESS_TRAVEL_M` or more but whose ``|fz|`` never reaches this (N) did not press a
sponge in newtons: its force is in kN, or the tool never touched (the study's sensor resolves 0.1 N)."""
MIN_PRESS_TRAVEL_M = 1e-3
"""The travel (m) within a trial from which a log must show its force (`MIN_PRESS_FORCE_N`)."""
MIN_DIRECTION_TRAVEL_M = 2e-4
"""How far (m) z must travel within a trial for the command's direction to be read against it: a trial that
holds a force moves by the position's noise, against which a command's integral correlates by chance."""
MAX_APPARENT_STIFFNESS_N_PER_M = 1e6
"""The stiffest a log's force against its travel may look (N/m), as a cell file's stiffnesses (`softforce.cells`):
beyond it z is too small by 1000 (metres declared as millimetres, say)."""
CONVENTION_KEYS = ("units", "force_sign", "z_sign")
"""The sidecar keys (and `LogConventions` fields) that declare a log's units and signs."""


@dataclasses.dataclass(frozen=True)
class LogConventions:
    """How a log's columns map onto the schema: its units and signs, checked or declared.

    By default (``"auto"``, 0) `read_log` checks that the log looks like the schema's (z and
    vz_cmd in m and m/s, t in s, the force compressive-positive, z positive into the sponge) and
    refuses one that does not, naming the likely cause and the value that declares it; a value
    given here (or under the same key in the log's sidecar) declares the log's convention: it is
    converted to the schema's and not checked.

    Attributes:
      units: the log's units: auto (the schema's m, m/s and s, checked), or a length unit (m; mm: z in mm
        and vz_cmd in mm/s) and/or a time unit (s; ms: t in milliseconds), comma separated (mm, ms, mm,ms).
      force_sign: the force's sign, a dimensionless multiplier: 0 (compressive positive, checked against the
        indentation), 1 (compressive positive, not checked), -1 (positive in tension: negated).
      z_sign: the direction of z and vz_cmd, a dimensionless multiplier: 0 (positive into the sponge,
        checked), 1 (into the sponge, not checked), -1 (positive out of the sponge, as a robot's
        base-frame z pointing up while the tool presses down: both negated).

    Examples:
      >>> LogConventions(units="mm,ms").scales   # z (and vz_cmd) and t to m (m/s) and s
      (0.001, 0.001)
      >>> LogConventions(units="inch")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: units must be auto, or one or two of m, mm (length) and s, ms (time), comma separated (got 'inch')
    """

    units: str = "auto"
    force_sign: typing.Literal[0, 1, -1] = 0
    z_sign: typing.Literal[0, 1, -1] = 0

    def __post_init__(self):
        from .config import check_fields

        check_fields(self)
        self._parse_units()
        for name in ("force_sign", "z_sign"):
            v = getattr(self, name)
            if isinstance(v, bool) or v not in (0, 1, -1):
                raise UsageError(f"{name} must be 0 (checked), 1 or -1 (got {v!r})")

    def _parse_units(self) -> tuple[str | None, str | None]:
        parts = [p.strip() for p in str(self.units).split(",")]
        if parts == ["auto"]:
            return None, None
        length = [p for p in parts if p in _LENGTH_UNITS]
        time_ = [p for p in parts if p in _TIME_UNITS]
        if not parts or len(length) > 1 or len(time_) > 1 or len(length) + len(time_) != len(parts):
            raise UsageError("units must be auto, or one or two of m, mm (length) and s, ms (time), comma separated "
                             f"(got {self.units!r})")
        return (length or [None])[0], (time_ or [None])[0]

    @property
    def length_unit(self) -> str | None:
        """The declared length unit (``"m"``, ``"mm"``), or None: checked."""
        return self._parse_units()[0]

    @property
    def time_unit(self) -> str | None:
        """The declared time unit (``"s"``, ``"ms"``), or None: checked."""
        return self._parse_units()[1]

    @property
    def scales(self) -> tuple[float, float]:
        """(length, time) factors to the schema's m and s (1 for a unit not declared)."""
        length, time_ = self._parse_units()
        return _LENGTH_UNITS.get(length, 1.0), _TIME_UNITS.get(time_, 1.0)

    def merged(self, meta: dict, side: Path) -> LogConventions:
        """These conventions with the sidecar's declarations filled in where these are the defaults.

        Raises:
          UsageError: the sidecar declares another value than one given here.
        """
        declared = {k: meta[k] for k in CONVENTION_KEYS if k in meta}
        if not declared:
            return self
        try:
            from_side = LogConventions(**declared)
        except UsageError as e:
            raise UsageError(f"sidecar {side}: {e}") from None
        out = {}
        default = LogConventions()
        for k in CONVENTION_KEYS:
            mine, theirs = getattr(self, k), getattr(from_side, k)
            if k in declared and mine != getattr(default, k) and mine != theirs:
                raise UsageError(f"sidecar {side} declares {k}={theirs!r} but {mine!r} was given; fix the sidecar or drop the option")
            out[k] = theirs if k in declared and mine == getattr(default, k) else mine
        return LogConventions(**out)


def _option(name: str, value) -> str:
    return f"--{name.replace('_', '-')} {value} (or {name} = {value!r} in the log's sidecar or a --config file)"


def _moving_trials(log: Log):
    """(z, vz_cmd, fz, time step) of each trial long enough that moves, for the checks."""
    for _, sl in log.trial_slices():
        z, v, f = log.z[sl], log.vz_cmd[sl], log.fz[sl]
        if len(z) >= 3 and np.ptp(z) > 0:
            yield z, v, f


def check_magnitudes(log: Log, *, declared_units: str | None = None) -> None:
    """Refuse a log whose force and travel are not those of a tool pressing a sponge, in N and m.

    Two checks over the trials that move: a tool that travels `MIN_PRESS_TRAVEL_M` or more while ``|fz|``
    never reaches `MIN_PRESS_FORCE_N` (a force in kN, or no contact at all), and a force that changes by
    more than 1 N over so little travel that it would take a stiffness beyond `MAX_APPARENT_STIFFNESS_N_PER_M`
    (z 1000x too small: a log in metres declared as millimetres). `declared_units` names the ``units``
    the user declared, for the message.

    Raises:
      UsageError: one line naming the log, the column, what was found and the likely cause.

    Examples:
      >>> t = np.arange(400) / 125.0
      >>> z = 0.004 * np.sin(2 * np.pi * 0.2 * t) ** 2   # m
      >>> check_magnitudes(Log(t=t, z=z, fz=1.3 * z, vz_cmd=np.gradient(z, t), trial=np.zeros(400, int), source="run.csv"))
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: log run.csv: column fz never exceeds 0.0052 N while z travels 4 mm: the force looks like kN (the schema's fz is in N: multiply it by 1000), or the tool never touched the sponge
    """
    trials = list(_moving_trials(log))
    if not trials:
        return
    src = f"log {log.source}"
    travel = max(float(np.ptp(z)) for z, _, _ in trials)
    fmax = float(np.max(np.abs(log.fz))) if log.n_samples else 0.0
    if travel >= MIN_PRESS_TRAVEL_M and fmax < MIN_PRESS_FORCE_N:
        raise UsageError(f"{src}: column fz never exceeds {fmax:.2g} N while z travels {travel * 1e3:.3g} mm: the force looks "
                         f"like kN (the schema's fz is in N: multiply it by 1000), or the tool never touched the sponge")
    stiff = [float(np.ptp(f) / np.ptp(z)) for z, _, f in trials if np.ptp(f) > 1.0]
    if stiff and float(np.median(stiff)) > MAX_APPARENT_STIFFNESS_N_PER_M:
        k = float(np.median(stiff))
        why = (f"declared --units {declared_units}: is z in metres already?" if declared_units == "mm"
               else "z looks 1000x too small (the schema's z is in m)")
        raise UsageError(f"{src}: column fz changes by more than 1 N while z travels {travel * 1e6:.3g} um, a stiffness of "
                         f"{k:.3g} N/m, beyond the {MAX_APPARENT_STIFFNESS_N_PER_M:g} N/m of any sponge: {why}")


def _corr(a, b) -> float:
    a, b = a - a.mean(), b - b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


def _floor_side(f, z) -> int:
    """+1 when the force sits flat at its minimum while z moves on (a compressive-positive force after contact
    loss), -1 when it does so at its maximum (a tensile-positive one), 0 when neither is clear.

    Flat: within twice the sample-to-sample noise of its 1st (99th) percentile; moving on: z spans 14 % or
    more of its travel there, 4 times what it spans at the other end (at a turning point the force dwells
    too, but so does z).
    """
    lo, hi = np.quantile(f, [0.01, 0.99])
    span = hi - lo
    if not span > 0:
        return 0
    noise = float(np.median(np.abs(np.diff(f)))) + 1e-3 * span
    spread = [float(np.ptp(z[m]) / np.ptp(z)) if m.mean() > 0.03 else 0.0
              for m in (f <= lo + 2 * noise, f >= hi - 2 * noise)]
    if spread[0] >= 0.14 and spread[1] <= spread[0] / 4:
        return 1
    if spread[1] >= 0.14 and spread[0] <= spread[1] / 4:
        return -1
    return 0


REMEDIES = ("declare", "convert")
"""What `check_conventions`'s messages tell the user to do: ``declare`` the log's convention (`LogConventions`:
an option, or a key of the log's sidecar), or ``convert`` the recording again with other `softforce convert`
options (`softforce.logformats.ConvertOptions`)."""


def check_conventions(log: Log, conventions: LogConventions = None, *, remedy: str = "declare") -> None:
    """Refuse a log whose units or signs do not look like the schema's, naming the likely cause.

    The one check of a log's units and signs: `read_log` runs it on every log it reads, `softforce convert`
    on every recording it converts (``remedy="convert"``) and `softforce calibrate` on the log it fits.
    Checked where `conventions` leaves them ``auto``/0, on the trials that move:

    * magnitudes (`check_magnitudes`): a force in kN, a z 1000x too small;
    * length: ``|z|`` beyond `MAX_TOOL_TRAVEL_M` (z in mm, or not zeroed at trial start),
      ``|vz_cmd|`` beyond `MAX_COMMAND_MPS` (mm/s), and where the command's integral follows z
      (correlation > 0.5), their travels 30x or more apart (one of the two in mm);
    * signs: the force must rise as the tool presses (its correlation with z > -0.5). When it
      falls, the command tells z's direction, and a force that sits flat at its minimum while z
      moves on (contact loss of a compressive-positive force) or at its maximum (a force
      positive in tension) tells which of the two is reversed; the message names both otherwise.
      The command must move with z (the correlation of its integral with z > -0.5), whatever is
      declared: no convention reverses it alone.

    A log without motion, or without a recorded command, passes what it cannot show.

    Args:
      log: the `Log`, in the schema's units and signs once `conventions` are applied (`apply_conventions`).
      conventions: what the user declared (`LogConventions`; default: nothing, everything checked).
      remedy: one of `REMEDIES`: what the messages say to do.

    Raises:
      UsageError: one line naming the log, the column, what was found, the likely cause and
        the remedy: the `LogConventions` value (option and sidecar key) that declares it, or the
        `softforce convert` option.

    Examples:
      >>> t = np.arange(400) / 125.0
      >>> z = 3.0 * np.sin(2 * np.pi * 0.2 * t)   # mm, not m
      >>> log = Log(t=t, z=z, fz=1.5 * z, vz_cmd=np.gradient(z, t), trial=np.zeros(400, int), source="run.csv")
      >>> check_conventions(log)  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: log run.csv: column z reaches 3 ..., beyond the 0.05 m a tool moves in a sponge: z (and vz_cmd) look like millimetres; ...
      >>> z = 0.003 * np.sin(2 * np.pi * 0.2 * t)
      >>> check_conventions(Log(t=t, z=z, fz=3e3 * z, vz_cmd=-np.gradient(z, t), trial=np.zeros(400, int), source="run.csv"))
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: log run.csv: vz_cmd has the sign opposite to z's motion (correlation of its integral with z -1.00), but the schema's vz_cmd is positive when the tool presses (z increasing): negate column vz_cmd in the log
    """
    if remedy not in REMEDIES:
        raise UsageError(f"remedy must be one of {', '.join(REMEDIES)} (got {remedy!r})")
    conventions = conventions or LogConventions()
    converting = remedy == "convert"
    check_magnitudes(log, declared_units=conventions.units if conventions.length_unit is not None else None)
    src = f"log {log.source}"
    trials = list(_moving_trials(log))
    dt = 1.0 / float(log.sample_rate_hz)
    if conventions.length_unit is None and log.n_samples:
        zmax, vmax = float(np.max(np.abs(log.z))), float(np.max(np.abs(log.vz_cmd)))
        travel = max((float(np.ptp(z)) for z, _, _ in trials), default=0.0)
        ratios = []  # how far the command's integral travels against z, where it follows z
        for z, v, _ in trials:
            iv = np.cumsum(v) * dt
            if np.ptp(iv) > 0 and _corr(iv, z) > 0.5:
                ratios.append(float(np.ptp(iv) / np.ptp(z)))
        r = float(np.median(ratios)) if ratios else 1.0
        z_mm = (f"{src}: z travels {1 / r:.3g}x as far as the integral of vz_cmd: z looks like millimetres while vz_cmd "
                f"is in m/s; the schema has z in m: convert z (divide by 1000)")
        v_mm = (f"{src}: the integral of vz_cmd travels {r:.3g}x as far as z: vz_cmd looks like mm/s while z is in m; "
                f"the schema has vz_cmd in m/s: convert vz_cmd (divide by 1000)")
        if zmax > MAX_TOOL_TRAVEL_M:
            if travel <= MAX_TOOL_TRAVEL_M:
                start = max((abs(float(log.z[sl][0])) for _, sl in log.trial_slices()), default=0.0)
                raise UsageError(
                    f"{src}: column z reaches {zmax:.4g} m but moves {travel:.4g} m within a trial: z is not zeroed at "
                    f"trial start (a trial starts at {start:.4g}); the schema's z is zeroed at each trial's first sample: "
                    f"subtract it (or declare {_option('units', 'm')} to use z as it is)")
            if r < 1 / 30.0:
                raise UsageError(z_mm)
            fix = ("the recording's positions are not in metres (ur-rtde and ROS record metres): convert them to m"
                   if converting else f"declare {_option('units', 'mm')}, or convert the log to m and m/s")
            raise UsageError(
                f"{src}: column z reaches {zmax:.4g} (m?), beyond the {MAX_TOOL_TRAVEL_M:g} m a tool moves in a sponge: "
                f"z (and vz_cmd) look like millimetres; {fix}")
        if vmax > MAX_COMMAND_MPS:
            raise UsageError(v_mm if r > 30.0 else
                             f"{src}: column vz_cmd reaches {vmax:.4g} (m/s?), beyond {MAX_COMMAND_MPS:g} m/s: vz_cmd looks "
                             f"like mm/s while z is in m; the schema's vz_cmd is in m/s: convert it (divide by 1000)")
        if r > 30.0:
            raise UsageError(v_mm)
        if r < 1 / 30.0:
            raise UsageError(z_mm)
    c_fz = [_corr(f, z) for z, _, f in trials if np.ptp(f) > 0]
    c_fz = float(np.median(c_fz)) if c_fz else 1.0
    with_v = [(z, np.cumsum(v) * dt, f) for z, v, f in trials if np.ptp(v) > 0 and np.ptp(z) >= MIN_DIRECTION_TRAVEL_M]
    c_zv = float(np.median([_corr(iv, z) for z, iv, _ in with_v])) if with_v else 0.0
    if c_zv < -0.5 and c_fz >= -0.5:
        fix = ("the --velocity column is not the command along the press axis, or has its own sign (--direction "
               "turns z and vz_cmd together)" if converting else "negate column vz_cmd in the log")
        raise UsageError(f"{src}: vz_cmd has the sign opposite to z's motion (correlation of its integral with z "
                         f"{c_zv:+.2f}), but the schema's vz_cmd is positive when the tool presses (z increasing): {fix}")
    if (conventions.force_sign != 0 and conventions.z_sign != 0) or c_fz >= -0.5:
        return
    floor = int(np.sign(sum(_floor_side(f, z) for z, _, f in trials)))
    found = f"{src}: the force falls as z rises (correlation of fz with z {c_fz:+.2f}), but the schema's fz is compressive-positive and its z positive into the sponge"
    if converting:
        z_hint = "the press axis points the other way: convert again with the other --direction"
        f_hint = "the force is positive in tension along the press: convert again with the other --force-sign"
    else:
        z_hint = f"z is positive out of the sponge, as a robot's base-frame z pointing up (pressing makes z decrease): declare {_option('z_sign', -1)}"
        f_hint = f"the force is positive in tension: declare {_option('force_sign', -1)}"
    if c_zv < -0.5:
        fix = ("the --velocity column has a sign of its own, and the press axis points the other way (--direction)"
               if converting else "z alone is reversed (a base-frame z pointing up beside a command along the tool): "
               "negate column z in the log")
        raise UsageError(f"{found}; z also moves against the integral of vz_cmd (correlation {c_zv:+.2f}): {fix}")
    if conventions.z_sign != 0:  # the axis is declared: the force is reversed
        raise UsageError(f"{found}: {f_hint}")
    if conventions.force_sign != 0:  # the force is declared: the axis is reversed
        raise UsageError(f"{found}: {z_hint}")
    if floor == 1:
        raise UsageError(f"{found}: {z_hint} (the force sits flat at its minimum while z moves on, as a compressive-positive "
                         f"force does when the tool leaves the sponge)")
    if floor == -1:
        raise UsageError(f"{found}: {f_hint} (the force sits flat at its maximum while z moves on, as a tensile-positive "
                         f"force does when the tool leaves the sponge)")
    raise UsageError(f"{found}: either {z_hint}, or {f_hint}")


def apply_conventions(log: Log, conventions: LogConventions) -> Log:
    """`log` converted to the schema's units and signs from what `conventions` declares (z, vz_cmd, fz).

    The time unit is applied by `read_log` before the sample rate is checked.

    Examples:
      >>> log = Log(t=np.arange(3.0), z=np.array([0.0, 1.0, 2.0]), fz=np.array([0.0, -1.0, -2.0]),
      ...           vz_cmd=np.ones(3), trial=np.zeros(3, int))
      >>> out = apply_conventions(log, LogConventions(units="mm", force_sign=-1))
      >>> out.z.tolist(), out.fz.tolist(), out.vz_cmd.tolist()
      ([0.0, 0.001, 0.002], [0.0, 1.0, 2.0], [0.001, 0.001, 0.001])
    """
    length, _ = conventions.scales
    zs = -1.0 if conventions.z_sign == -1 else 1.0
    fs = -1.0 if conventions.force_sign == -1 else 1.0
    if length == 1.0 and zs == 1.0 and fs == 1.0:
        return log
    return dataclasses.replace(log, z=log.z * (zs * length) + 0.0, vz_cmd=log.vz_cmd * (zs * length) + 0.0,
                               fz=log.fz * fs + 0.0)


# --------------------------------------------------------------------------- reading


class _LogError:
    """Builds the one-line messages of `read_log`: file, row (1-based data row), column."""

    def __init__(self, path):
        self.path = str(path)

    def __call__(self, msg, row=None, column=None, line=None):
        where = [f"log {self.path}"]
        if row == 0:
            where.append("header row")
        elif row is not None:
            where.append(f"row {row}" + (f" (line {line})" if line is not None and line != row + 1 else ""))
        if column is not None:
            where.append(f"column {column!r}")
        return UsageError(", ".join(where) + ": " + msg)


def _read_sidecar(path: Path, err: _LogError) -> dict:
    side = sidecar_path(path)
    if not side.exists():
        return {}
    try:
        text = side.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"cannot read sidecar {side}: {getattr(e, 'strerror', None) or e}") from None
    try:
        meta = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise UsageError(f"sidecar {side} is not valid JSON ({str(e) or 'nested too deeply'}); fix it or remove it") from None
    if not isinstance(meta, dict):
        raise UsageError(f"sidecar {side} must hold a JSON object (got {type(meta).__name__})")
    return meta


def _declared_rate(path: Path, meta: dict, sample_rate_hz) -> tuple[float, str]:
    side = sidecar_path(path)
    arg = None
    if sample_rate_hz is not None:
        try:
            arg = float(sample_rate_hz)
        except (TypeError, ValueError):
            arg = float("nan")
        if not (math.isfinite(arg) and arg > 0):
            raise UsageError(f"sample_rate_hz must be a finite number > 0 Hz (got {sample_rate_hz!r})")
    if "sample_rate_hz" in meta:
        v = meta["sample_rate_hz"]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise UsageError(f"sidecar {side}: sample_rate_hz must be a number > 0 Hz (got {v!r})")
        v = float(v)
        if arg is not None and abs(arg - v) > 1e-9 * v:
            raise UsageError(
                f"log {path}: the sidecar {side.name} declares sample_rate_hz={v:g} Hz but {arg:g} Hz was "
                f"requested; fix the sidecar or drop the --sample-rate argument"
            )
        return v, f"sidecar {side.name}"
    if arg is not None:
        return arg, "the sample_rate_hz argument"
    return DEFAULT_SAMPLE_RATE_HZ, "the default (no sidecar sample_rate_hz, no argument)"


def _parse_float(text, err, row, col, line):
    s = text.strip()
    if s == "":
        raise err("empty value; expected a number", row, col, line)
    try:
        v = float(s)
    except ValueError:
        raise err(f"{_short(s)!r} is not a number", row, col, line) from None
    if not math.isfinite(v):
        raise err(f"{_short(s)!r} is not finite (NaN and inf are not allowed)", row, col, line)
    return v


def _parse_columns(rows, index, ncols):
    """Every named column as float64 at once (numpy parses a string as ``float`` does), or None where a row has
    another field count, or a field is empty, not a number or not finite: then `read_log` names the first."""
    if any(len(fields) != ncols for _, fields in rows):
        return None
    try:
        data = {name: np.array([fields[j] for _, fields in rows], dtype=np.float64) for name, j in index.items()}
    except ValueError:
        return None
    return data if all(np.isfinite(v).all() for v in data.values()) else None


def _short(s: str, n: int = 40) -> str:
    return s if len(s) <= n else s[: n - 3] + "..."


def read_log(
    path: str | os.PathLike,
    sample_rate_hz: float | None = None,
    *,
    conventions: LogConventions | None = None,
    min_trial_samples: int = MIN_TRIAL_SAMPLES,
    dt_tolerance: float = DT_TOLERANCE,
) -> Log:
    """Read and validate a log CSV (and its optional JSON sidecar).

    Args:
      path: the CSV file.
      sample_rate_hz: the rate (Hz) the log must have when its sidecar declares none
        (default 125 Hz); if the sidecar declares one, it must agree.
      conventions: the log's units and signs (`LogConventions`; default: checked, or as its
        sidecar declares them under the same keys); the log is converted to the schema's and
        checked where they are left to be checked (`check_conventions`).
      min_trial_samples: fewest rows a trial may have (default 50).
      dt_tolerance: allowed deviation of each time step from 1 / rate, as a fraction
        (default 0.05). A log with dropped samples or jitter beyond it must be
        resampled, or split into trials at the gaps with the ``trial`` column.

    Returns:
      A `Log` of float64 arrays.

    Raises:
      UsageError: one line naming the file, the data row (1-based; the header is
        "header row") and the column: unreadable or empty file, missing or misspelled
        column (with the closest name), wrong field count, a value that is not a
        finite number, a bad trial id or flag, time not increasing or irregular
        within a trial, a sample rate other than the declared one (t in ms is named), a
        trial too short, units or signs that do not look like the schema's (`check_conventions`).

    Examples:
      >>> import tempfile
      >>> import numpy as np
      >>> from pathlib import Path
      >>> tmp = tempfile.TemporaryDirectory()
      >>> path = Path(tmp.name) / "run.csv"
      >>> t = np.arange(100) / 125.0  # s
      >>> write_log(path, t, z=np.zeros(100), fz=np.zeros(100), vz_cmd=np.zeros(100))
      >>> log = read_log(path)
      >>> log.n_samples, log.sample_rate_hz, log.trial_ids, log.contact_lost is None
      (100, 125.0, (0,), True)
      >>> tmp.cleanup()
    """
    path = Path(path)
    err = _LogError(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise UsageError(f"cannot read log {path}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise UsageError(f"log {path} is not UTF-8 text (bad byte at offset {e.start}); expected a CSV with header t,z,fz,vz_cmd") from None
    if "\x00" in text:
        raise UsageError(f"log {path} contains NUL bytes; expected a CSV text file with header t,z,fz,vz_cmd")
    if not text.strip():
        raise UsageError(f"log {path} is empty; expected a CSV with header t,z,fz,vz_cmd[,trial,contact_lost]")
    meta = _read_sidecar(path, err)
    _check_simulation_status(path, meta)
    conv = (conventions or LogConventions()).merged(meta, sidecar_path(path))
    rate, rate_source = _declared_rate(path, meta, sample_rate_hz)

    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    header = None
    rows: list[tuple[int, list[str]]] = []
    try:
        for fields in reader:
            if not fields or all(not f.strip() for f in fields):
                continue
            if header is None:
                header = [f.strip() for f in fields]
                continue
            rows.append((reader.line_num, fields))
    except csv.Error as e:
        raise err(f"not valid CSV ({e})", None if header is None else len(rows) + 1, line=reader.line_num) from None

    index = _check_header(header, err)
    if not rows:
        raise err("the file has a header but no data rows")
    n = len(rows)
    ncols = len(header)
    data = _parse_columns(rows, index, ncols)
    if data is None:  # a bad field: found again cell by cell, and named by its row and column
        data = {name: np.empty(n) for name in index}
        for r, (line, fields) in enumerate(rows, start=1):
            if len(fields) != ncols:
                raise err(f"expected {ncols} fields ({', '.join(header)}), found {len(fields)}", r, line=line)
            for name, j in index.items():
                data[name][r - 1] = _parse_float(fields[j], err, r, name, line)
    lines = [line for line, _ in rows]
    if conv.scales[1] != 1.0:
        data["t"] = data["t"] * conv.scales[1]

    if "trial" in data:
        tr = data["trial"]
        bad = np.flatnonzero((tr != np.round(tr)) | (np.abs(tr) > 2**53))
        if bad.size:
            r = int(bad[0]) + 1
            raise err(f"trial id must be an integer (got {rows[r - 1][1][index['trial']].strip()!r})", r, "trial", lines[r - 1])
        trial = tr.astype(np.int64)
    else:
        trial = np.zeros(n, np.int64)
    contact = None
    if "contact_lost" in data:
        cl = data["contact_lost"]
        bad = np.flatnonzero((cl != 0) & (cl != 1))
        if bad.size:
            r = int(bad[0]) + 1
            raise err(f"contact_lost must be 0 or 1 (got {rows[r - 1][1][index['contact_lost']].strip()!r})", r, "contact_lost", lines[r - 1])
        contact = cl.astype(bool)
    fault = None
    if "fault" in data:
        fl = data["fault"]
        bad = np.flatnonzero((fl != np.round(fl)) | (fl < 0) | (fl > 2**31 - 1))
        if bad.size:
            r = int(bad[0]) + 1
            raise err(f"fault must be an integer >= 0, a bit field of softforce.sensors.FAULT_* (got "
                      f"{rows[r - 1][1][index['fault']].strip()!r})", r, "fault", lines[r - 1])
        fault = fl.astype(np.int64)

    declared = {k: getattr(conv, k) for k in CONVENTION_KEYS if getattr(conv, k) != getattr(LogConventions(), k)}
    meta = {k: v for k, v in meta.items() if k not in CONVENTION_KEYS} | ({"converted_from": declared} if declared else {})
    log = Log(
        t=data["t"], z=data["z"], fz=data["fz"], vz_cmd=data["vz_cmd"], trial=trial, contact_lost=contact,
        meta=meta, sample_rate_hz=rate, source=str(path),
        ignored_columns=tuple(h for h in header if h not in index), fault=fault,
    )
    if conv.time_unit is None:
        _check_time_unit(log, err, rate, rate_source, dt_tolerance)
    _check_trials(log, err, lines, rate, rate_source, min_trial_samples, dt_tolerance, "trial" in index)
    log = apply_conventions(log, conv)
    check_conventions(log, conv)
    return log


def _check_simulation_status(path: Path, meta: dict) -> None:
    """Refuse a simulated log (``softforce collect``'s sidecar ``status``, one per trial) with failed trials.

    A trial whose simulation was flagged (non-finite, diverged, a protective stop) holds a frozen or
    stopped trace, not a sponge's response: a model trained on it, or a cell fitted to it, would be
    fitted to the failure.
    """
    status = meta.get("status")
    if not isinstance(status, list):
        return
    bad = [(i, int(s)) for i, s in enumerate(status) if isinstance(s, (int, float)) and not isinstance(s, bool) and int(s)]
    if not bad:
        return
    from .plants.base import describe_status

    i, s = bad[0]
    more = f", and {len(bad) - 1} more" if len(bad) > 1 else ""
    raise UsageError(f"log {path}: its sidecar marks {len(bad)} of {len(status)} trials as failed in the simulation (trial {i}: "
                     f"{describe_status(s)}{more}): their samples are a frozen or stopped simulation, not a sponge's "
                     f"response; collect again with a cell the plant can simulate, or remove those trials from the log "
                     f"and from its sidecar's status")


def _check_time_unit(log: Log, err, rate, rate_source, tol) -> None:
    """Refuse time steps that are 1 / rate in milliseconds: t in ms, where the schema has s."""
    steps = [np.median(np.diff(log.t[sl])) for _, sl in log.trial_slices() if sl.stop - sl.start >= 2]
    if not steps:
        return
    dt = float(np.median(steps))
    if abs(dt * 1e-3 * rate - 1.0) <= tol:
        raise err(f"is t in milliseconds? Its steps are {dt:g} (at the declared {rate:g} Hz, from {rate_source}, "
                  f"{1e3 / rate:g} ms), but the schema's t is in seconds: declare {_option('units', 'ms')}, "
                  f"or convert t to seconds", None, "t")


def _shown(field: str) -> str:
    """A header field as a message shows it: quoted and escaped when it holds a newline or another control."""
    return field if field.isprintable() else repr(field)


def _check_header(header, err) -> dict[str, int]:
    known = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
    seen = {}
    for j, h in enumerate(header):
        if h in seen:
            raise err(f"column {h!r} appears twice (fields {seen[h] + 1} and {j + 1})", 0)
        seen[h] = j
    unknown = [h for h in header if h not in known]
    for sep, what in ((";", "semicolon"), ("\t", "tab")):
        if len(header) == 1 and sep in header[0]:
            raise err(f"the header is one field, {_short(header[0])!r}: the file looks {what}-separated, but a log is "
                      f"comma-separated with a decimal point (t,z,fz,vz_cmd); convert it, e.g. with pandas: "
                      f"pd.read_csv(path, sep={sep!r}, decimal=...).to_csv(new_path, index=False)", 0)
    for name in REQUIRED_COLUMNS:
        if name not in seen:
            close = difflib.get_close_matches(name, unknown, n=1, cutoff=0.3)
            hint = f"; did you mean {close[0]!r}? (rename it to {name!r})" if close else ""
            raise err(
                f"missing column {name!r}{hint}; required columns: {', '.join(REQUIRED_COLUMNS)}; "
                f"optional: {', '.join(OPTIONAL_COLUMNS)}; found: {', '.join(map(_shown, header)) or 'none'}",
                0, name,
            )
    for h in unknown:
        close = difflib.get_close_matches(h, [c for c in known if c not in seen], n=1, cutoff=0.75)
        if close:
            raise err(
                f"unknown column {h!r}; did you mean {close[0]!r}? Schema columns: {', '.join(known)} "
                f"(other columns are ignored unless their name is this close to one of them)",
                0, h,
            )
    return {name: seen[name] for name in known if name in seen}


def _check_trials(log: Log, err, lines, rate, rate_source, min_samples, tol, has_trial_column):
    dt = 1.0 / rate
    seen = set()
    for tid, sl in log.trial_slices():
        first, last = sl.start + 1, sl.stop  # 1-based data rows
        if tid in seen:
            raise err(
                f"trial {tid} appears again after another trial; the rows of a trial must be contiguous",
                first, "trial", lines[first - 1],
            )
        seen.add(tid)
        n = sl.stop - sl.start
        if n < min_samples:
            raise err(
                f"trial {tid} (rows {first}-{last}) has {n} samples; at least {min_samples} are needed "
                "(the dataset's zero-phase filter pads both ends of each trial)",
                first, "trial" if has_trial_column else None, lines[first - 1],
            )
        t = log.t[sl]
        steps = np.diff(t)
        back = np.flatnonzero(steps <= 0)
        if back.size:
            r = first + int(back[0]) + 1
            raise err(
                f"time does not increase within trial {tid} (t={_fmt_num(t[back[0] + 1])} s after {_fmt_num(t[back[0]])} s); "
                f"start a new trial id where time restarts",
                r, "t", lines[r - 1],
            )
        mean_dt = (t[-1] - t[0]) / (n - 1)
        if abs(mean_dt - dt) > tol * dt:
            rate_if_ms = 1.0 / (1e-3 * mean_dt)
            hint = (f"; is t in milliseconds? It would be {rate_if_ms:.4g} Hz in ms ({_option('units', 'ms')})"
                    if 1.0 / mean_dt < 1.0 <= rate_if_ms <= 1e5 else "")
            raise err(
                f"trial {tid} (rows {first}-{last}) is sampled at {1.0 / mean_dt:.4g} Hz but the declared sample "
                f"rate is {rate:g} Hz (from {rate_source}); resample the log, or declare its rate in the sidecar's "
                f"sample_rate_hz or with --sample-rate{hint}",
                None, "t",
            )
        off = np.flatnonzero(np.abs(steps - dt) > tol * dt)
        if off.size:
            r = first + int(off[0]) + 1
            raise err(
                f"irregular time step {steps[off[0]]:.6g} s within trial {tid}; expected {dt:.6g} s "
                f"({rate:g} Hz) within {tol:.0%}; resample, or split the log into trials at gaps with the 'trial' column",
                r, "t", lines[r - 1],
            )
