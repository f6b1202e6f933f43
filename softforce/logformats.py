"""Robot recordings in the log schema: ur-rtde file recordings, ROS topic CSV exports, unit checks.

Two recording formats are read and converted to the schema of `softforce.logs` (t s, z m,
fz N, vz_cmd m/s, trial), on the one-axis convention of `softforce.robot.RTDERobot`: the
tool presses along base axis `ConvertOptions.axis` in direction `ConvertOptions.direction`,
``z = direction * (p - p0)``, ``fz = force_sign * (F - F0)`` (zeroed at each trial's first
sample), ``vz_cmd = direction * v``.

* ``rtde``: ``RTDEReceiveInterface.startFileRecording(filename, variables)`` of ur-rtde (checked
  against the 1.6.5 sources, ``src/rtde_receive_interface.cpp`` and
  ``include/ur_rtde/robot_state.h``): one header row naming each recorded variable, a vector
  split per component as ``name_0 .. name_5`` (``actual_TCP_pose_2``), a scalar by its name
  (``timestamp``); comma separated, no trailing comma, ``std::fixed`` with 6 decimals; one row
  per period of the receive frequency (125 Hz on a CB3, 500 Hz on an e-Series), written by a
  thread that samples the latest state, so a row may repeat the previous one. Needed:
  ``timestamp`` (s, the controller's clock), ``actual_TCP_pose`` (m), ``actual_TCP_force``
  (N, base frame) and the commanded velocity, ``target_TCP_speed`` (m/s) by default.
* ``ros-csv``: ``rostopic echo -p /topic > topic.csv`` (one file per topic: header
  ``%time,field.header.seq,field.header.stamp,field.header.frame_id,field.wrench.force.x,...``,
  times in ns) or the same columns without ``field.`` and with ``Time`` in s (bagpy's
  ``message_by_topic``). A wrench topic (``geometry_msgs/WrenchStamped`` or ``Wrench``), a pose
  topic (``PoseStamped``, ``Pose``, ``PoseWithCovarianceStamped``, ``TransformStamped``) and a
  command topic (``TwistStamped`` or ``Twist``) are recognised by their columns.

Times are put on a regular grid at ``sample_rate_hz`` by holding the latest sample (as a
controller reading the newest state does; it keeps the force's quantisation grid, which an
interpolation would blur); a gap longer than ``trial_gap_s`` starts a new trial. The command
can come from the pose's derivative instead (``velocity="pose-derivative"``, for ``train``); the
sidecar then says ``vz_cmd_is_measured``, and `softforce calibrate`, which replays commands,
refuses the log.

A converted log's units and signs are checked by `softforce.logs.check_conventions` (z in mm,
vz_cmd in mm/s, the command's or the force's sign flipped), with the `convert` options that mend
them; `read_log_checked` also names a time column in ms, us or ns and a recording that still
needs converting.

Examples:
  >>> detect_format(["timestamp", "actual_TCP_pose_0", "actual_TCP_force_0"])
  'rtde'
  >>> detect_format(["%time", "field.header.seq", "field.header.stamp", "field.wrench.force.z"])
  'ros-csv'
  >>> detect_format(["t", "z", "fz", "vz_cmd"])
  'softforce'
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import typing
from pathlib import Path

import numpy as np

from .config import check_fields
from .errors import UsageError, check_range
from .logs import MIN_TRIAL_SAMPLES, Log, check_conventions, read_log, sidecar_path
from .timing import CONTROL_RATE_HZ

__all__ = ["FORMATS", "ConvertOptions", "detect_format", "sniff_format", "read_rtde", "read_ros_csv", "convert",
           "read_log_checked", "RTDE_VARIABLES"]

FORMATS = ("auto", "rtde", "ros-csv")
"""The ``format`` values: ``auto`` (from the header), ``rtde`` (ur-rtde), ``ros-csv`` (ROS topics)."""
RTDE_VARIABLES = ("timestamp", "actual_TCP_pose", "actual_TCP_force", "target_TCP_speed")
"""The ur-rtde variables a recording needs (``startFileRecording(name, RTDE_VARIABLES)``)."""
_MEASURED = ("pose-derivative", "actual_TCP_speed")
_XYZ = "xyz"


@dataclasses.dataclass(frozen=True)
class ConvertOptions:
    """How a robot recording maps onto the schema's one axis.

    Attributes:
      format: auto (from the header), rtde (ur-rtde startFileRecording) or ros-csv (rostopic echo -p, one file per topic).
      axis: base-frame axis of the press, 0 (x), 1 (y) or 2 (z).
      direction: +1 or -1, the sign of that axis along which the tool presses (-1: down along -z).
      force_sign: +1 or -1 (dimensionless) on the force along its axis; 0: -direction, as softforce.robot.RTDERobot.
      force_axis: axis index (dimensionless) of the force in its own frame (0, 1, 2); -1: the same as axis.
      velocity: the commanded velocity (m/s): auto (target_TCP_speed for rtde, the command topic for ros-csv), a
        ur-rtde vector (target_TCP_speed) or scalar column (output_double_register_24), or pose-derivative (measured).
      sample_rate_hz: rate of the written log (Hz).
      trial_gap_s: a gap in the recording longer than this starts a new trial (s).
      ros_time: ROS time of a message: header (its stamp, where it has one) or receipt (%time).
    """

    format: typing.Literal["auto", "rtde", "ros-csv"] = "auto"
    axis: typing.Literal[0, 1, 2] = 2
    direction: typing.Literal[-1, 1] = -1
    force_sign: typing.Literal[-1, 0, 1] = 0
    force_axis: typing.Literal[-1, 0, 1, 2] = -1
    velocity: str = "auto"
    sample_rate_hz: float = CONTROL_RATE_HZ
    trial_gap_s: float = 0.1
    ros_time: typing.Literal["header", "receipt"] = "header"

    def __post_init__(self):
        check_fields(self)
        if self.format not in FORMATS:
            raise UsageError(f"ConvertOptions.format must be one of {', '.join(FORMATS)} (got {self.format!r})")
        for name, allowed in (("axis", (0, 1, 2)), ("direction", (-1, 1)), ("force_sign", (-1, 0, 1)),
                              ("force_axis", (-1, 0, 1, 2))):
            v = getattr(self, name)
            if isinstance(v, bool) or v not in allowed:
                raise UsageError(f"ConvertOptions.{name} must be one of {', '.join(map(str, allowed))} (got {v!r})")
        if self.ros_time not in ("header", "receipt"):
            raise UsageError(f"ConvertOptions.ros_time must be 'header' or 'receipt' (got {self.ros_time!r})")
        if not self.velocity.strip():
            raise UsageError("ConvertOptions.velocity must be a name (auto, target_TCP_speed, pose-derivative, ...)")
        check_range("ConvertOptions.sample_rate_hz", self.sample_rate_hz, 1.0, 10000.0)
        check_range("ConvertOptions.trial_gap_s", self.trial_gap_s, 0.0, 3600.0, low_inclusive=False)

    @property
    def signs(self) -> tuple[int, int, int]:
        """(axis, force_axis, force_sign) with the defaults resolved."""
        return self.axis, self.axis if self.force_axis < 0 else self.force_axis, self.force_sign or -self.direction


def detect_format(header) -> str | None:
    """The format of a CSV from its header row: ``rtde``, ``ros-csv``, ``softforce`` (the schema) or None.

    The module docstring's examples show the three.
    """
    h = [c.strip() for c in header]
    if "timestamp" in h and any(c.startswith(("actual_TCP_pose_", "actual_TCP_force_", "target_TCP_speed_")) for c in h):
        return "rtde"
    if (h and h[0].startswith("%time")) or any(c.startswith("field.") for c in h):
        return "ros-csv"
    if "Time" in h and any(_role_column(c) for c in h):
        return "ros-csv"
    if {"t", "z", "fz", "vz_cmd"} <= set(h):
        return "softforce"
    return None


def _read_csv(path: Path):
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"cannot read {path}: {e}") from None
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(f.strip() for f in r)]
    if not rows:
        raise UsageError(f"{path} is empty; expected a CSV with a header row")
    return [c.strip() for c in rows[0]], rows[1:]


def sniff_format(path) -> str | None:
    """`detect_format` of a file's header row (None if unreadable or unknown)."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError):
        return None
    return detect_format(header)


def _columns(path: Path, header, rows, names) -> dict:
    """Float columns `names` of a CSV; a last row cut short (a recording stopped mid-write) is dropped."""
    if rows and len(rows[-1]) != len(header):
        rows = rows[:-1]
    idx = {c: i for i, c in enumerate(header)}
    out = {c: np.empty(len(rows)) for c in names}
    for r, fields in enumerate(rows, start=2):
        if len(fields) != len(header):
            raise UsageError(f"{path} line {r}: expected {len(header)} fields, found {len(fields)}")
        for c in names:
            try:
                out[c][r - 2] = float(fields[idx[c]])
            except ValueError:
                raise UsageError(f"{path} line {r}, column {c}: not a number ({fields[idx[c]]!r})") from None
    return out


def _segments(t, gap_s):
    """Index ranges of `t` (strictly increasing after duplicates are dropped) split at gaps > `gap_s`."""
    cuts = np.flatnonzero(np.diff(t) > gap_s) + 1
    return list(zip(np.r_[0, cuts], np.r_[cuts, len(t)]))


def _hold(t_src, x_src, t_grid, eps):
    """Zero-order hold of (t_src, x_src) at t_grid: the latest sample at or before each grid time (within `eps`)."""
    i = np.searchsorted(t_src, t_grid + eps, side="right") - 1
    return x_src[np.clip(i, 0, len(t_src) - 1)]


def _trials(streams, t_master, opts: ConvertOptions, source: str):
    """Cut the master clock into trials, put every stream on each trial's grid; returns the Log's columns."""
    _, _, force_sign = opts.signs
    dt = 1.0 / opts.sample_rate_hz
    eps = 1e-3 * dt  # a sample stamped a rounding error after a grid time is that grid time's
    origin = min(s[0][0] for s in streams.values())  # times since the first sample: clocks in ns since 1970 lose digits
    streams = {k: (t - origin, x) for k, (t, x) in streams.items()}
    t_master = t_master - origin
    cols = {k: [] for k in ("t", "z", "fz", "vz_cmd", "trial")}
    dropped = []
    start = max(s[0][0] for s in streams.values())
    stop = min(s[0][-1] for s in streams.values())
    for a, b in _segments(t_master, opts.trial_gap_s):
        t0, t1 = max(t_master[a], start), min(t_master[b - 1], stop)
        if t1 <= t0:
            continue
        grid = t0 + dt * np.arange(int(math.floor((t1 - t0) / dt + 1e-9)) + 1)
        if len(grid) < MIN_TRIAL_SAMPLES:
            dropped.append(f"{len(grid)} samples at t={t0:.3f} s")
            continue
        p = _hold(*streams["pose"], grid, eps)
        f = _hold(*streams["force"], grid, eps)
        if opts.velocity == "pose-derivative":
            v = np.gradient(p, dt)
        else:
            v = _hold(*streams["velocity"], grid, eps)
        k = len(cols["trial"]) and cols["trial"][-1][0] + 1
        cols["t"].append(grid - grid[0])
        cols["z"].append(opts.direction * (p - p[0]))
        cols["fz"].append(force_sign * (f - f[0]))
        cols["vz_cmd"].append(opts.direction * v)
        cols["trial"].append(np.full(len(grid), k, np.int64))
    if not cols["t"]:
        raise UsageError(f"{source}: no stretch of at least {MIN_TRIAL_SAMPLES} samples at {opts.sample_rate_hz:g} Hz "
                         f"without a gap above {opts.trial_gap_s:g} s")
    return {k: np.concatenate(v) for k, v in cols.items()}, dropped


def _dedupe(t, *xs):
    keep = np.r_[True, np.diff(t) > 0]
    if np.any(np.diff(t[keep]) < 0):
        i = int(np.flatnonzero(np.diff(t) < 0)[0])
        raise UsageError(f"time goes back in the recording (row {i + 2}: {t[i + 1]!r} after {t[i]!r}); "
                         "convert each recording separately")
    return (t[keep],) + tuple(x[keep] for x in xs)


def read_rtde(paths, opts: ConvertOptions = ConvertOptions()) -> Log:
    """Read ur-rtde ``startFileRecording`` CSVs (one trial or more each) into a `Log`.

    Args:
      paths: a path or a list of paths, in the order of the trials.
      opts: the `ConvertOptions`.

    Raises:
      UsageError: a missing variable (naming the variables to record), a malformed row, time going back.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    axis, f_axis, _ = opts.signs
    vel = "target_TCP_speed" if opts.velocity == "auto" else opts.velocity
    cols, meta_dropped = None, []
    for path in paths:
        header, rows = _read_csv(path)
        need = ["timestamp", f"actual_TCP_pose_{axis}", f"actual_TCP_force_{f_axis}"]
        vcol = None
        if vel != "pose-derivative":
            vcol = vel if vel in header else f"{vel}_{axis}"  # a scalar column by its name, a vector's component
            need.append(vcol)
        missing = [c for c in need if c not in header]
        if missing:
            raise UsageError(f"{path}: missing column {missing[0]!r} of a ur-rtde recording; record at least "
                             f"rtde_r.startFileRecording(filename, {list(RTDE_VARIABLES)!r}) (vectors are written as "
                             f"name_0..name_5; found: {', '.join(header[:12])}{', ...' if len(header) > 12 else ''})")
        c = _columns(path, header, rows, need)
        t, p, f, *v = _dedupe(c["timestamp"], c[need[1]], c[need[2]], *([c[vcol]] if vcol else []))
        streams = {"pose": (t, p), "force": (t, f)}
        if vcol:
            streams["velocity"] = (t, v[0])
        part, dropped = _trials(streams, t, dataclasses.replace(opts, velocity=vel), str(path))
        meta_dropped += [f"{path.name}: {d}" for d in dropped]
        if cols is not None:
            part["trial"] = part["trial"] + cols["trial"][-1] + 1
            cols = {k: np.concatenate([cols[k], part[k]]) for k in cols}
        else:
            cols = part
    meta = _meta("ur-rtde startFileRecording", paths, opts, vel, meta_dropped)
    return Log(t=cols["t"], z=cols["z"], fz=cols["fz"], vz_cmd=cols["vz_cmd"], trial=cols["trial"], meta=meta,
               sample_rate_hz=float(opts.sample_rate_hz), source=", ".join(map(str, paths)))


_ROLES = {
    "force": ("wrench.force.{c}", "force.{c}"),
    "pose": ("pose.position.{c}", "pose.pose.position.{c}", "transform.translation.{c}", "position.{c}"),
    "velocity": ("twist.linear.{c}", "twist.twist.linear.{c}", "linear.{c}"),
}


def _bare(c: str) -> str:
    c = c.lstrip("%")
    return c.removeprefix("field.")


def _role_column(col: str, comp: str | None = None):
    """(role, component) of a ROS column name, or None."""
    b = _bare(col)
    for role, pats in _ROLES.items():
        for pat in pats:
            for k in ([comp] if comp else list(_XYZ)):
                if b == pat.format(c=k):
                    return role, k
    return None


def _ros_times(path: Path, header, c: dict, opts: ConvertOptions) -> np.ndarray:
    bare = [_bare(h) for h in header]
    if opts.ros_time == "header" and "header.stamp" in bare:
        return c[header[bare.index("header.stamp")]] * 1e-9
    if opts.ros_time == "header" and "header.stamp.secs" in bare and "header.stamp.nsecs" in bare:
        return c[header[bare.index("header.stamp.secs")]] + 1e-9 * c[header[bare.index("header.stamp.nsecs")]]
    if header[0].startswith("%time"):
        return c[header[0]] * 1e-9
    if "Time" in header:
        return c["Time"]
    raise UsageError(f"{path}: no time column (%time of rostopic echo -p, Time of bagpy, or field.header.stamp)")


def read_ros_csv(paths, opts: ConvertOptions = ConvertOptions()) -> Log:
    """Read ROS topic CSV exports (a wrench, a pose and a command topic, one file each) into a `Log`.

    Args:
      paths: the topic files (any order; each one's role comes from its columns).
      opts: the `ConvertOptions`.

    Raises:
      UsageError: a file of no known topic, two files of one role, a missing wrench or pose topic,
        or no command topic without ``velocity="pose-derivative"``.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    axis, f_axis, _ = opts.signs
    streams, files = {}, {}
    for path in paths:
        header, rows = _read_csv(path)
        found = {}
        for h in header:
            rc = _role_column(h)
            if rc:
                found.setdefault(rc[0], {})[rc[1]] = h
        if "force" in found and "pose" in found:
            found.pop("pose")  # a wrench message's force.x matches no pose; pose.position wins only alone
        if not found:
            raise UsageError(f"{path}: no wrench (wrench.force.x), pose (pose.position.x) or twist (twist.linear.x) "
                             f"columns; found: {', '.join(header[:10])}")
        for role, comps in found.items():
            if role in files:
                raise UsageError(f"{path} and {files[role]} both hold a {role} topic; give one of each")
            k = _XYZ[f_axis if role == "force" else axis]
            if k not in comps:
                raise UsageError(f"{path}: no {k} component of the {role} ({', '.join(comps.values())})")
            names = [h for h in header if h.startswith("%time") or h == "Time" or _bare(h).startswith("header.stamp")]
            c = _columns(path, header, rows, list(dict.fromkeys(names + [comps[k]])))
            t = _ros_times(path, header, c, opts)
            order = np.argsort(t, kind="stable")
            t, x = _dedupe(t[order], c[comps[k]][order])
            streams[role] = (t, x)
            files[role] = path
    vel = opts.velocity
    for role in ("force", "pose"):
        if role not in streams:
            raise UsageError(f"no {'wrench' if role == 'force' else 'pose'} topic among {', '.join(map(str, paths))}: "
                             "give its rostopic echo -p CSV too")
    if vel in ("auto", "twist"):
        if "velocity" not in streams:
            raise UsageError("no command topic (geometry_msgs/Twist or TwistStamped, twist.linear.x) among the files: "
                             "give the velocity command's CSV, or velocity=pose-derivative (the measured velocity, which "
                             "cannot show the arm's response or the latency)")
        vel = "twist"
    elif vel != "pose-derivative":
        raise UsageError(f"ConvertOptions.velocity for ros-csv must be auto, twist or pose-derivative (got {vel!r})")
    if vel == "pose-derivative":
        streams.pop("velocity", None)
    cols, dropped = _trials(streams, streams["force"][0], dataclasses.replace(opts, velocity=vel), ", ".join(map(str, paths)))
    meta = _meta("ROS topics (rostopic echo -p CSV)", paths, opts, vel, dropped)
    meta["topics"] = {role: str(p) for role, p in files.items()}
    return Log(t=cols["t"], z=cols["z"], fz=cols["fz"], vz_cmd=cols["vz_cmd"], trial=cols["trial"], meta=meta,
               sample_rate_hz=float(opts.sample_rate_hz), source=", ".join(map(str, paths)))


def _meta(kind, paths, opts, vel, dropped) -> dict:
    axis, f_axis, force_sign = opts.signs
    return {"sample_rate_hz": float(opts.sample_rate_hz), "source": kind, "converted_from": [str(p) for p in paths],
            "axis": axis, "force_axis": f_axis, "direction": opts.direction, "force_sign": force_sign,
            "vz_cmd_source": vel, "vz_cmd_is_measured": vel in _MEASURED,
            "resampling": "zero-order hold (latest sample) on a regular grid; a gap above "
                          f"{opts.trial_gap_s:g} s starts a trial", "dropped_segments": dropped}


def convert(paths, opts: ConvertOptions = ConvertOptions()) -> Log:
    """A recording (ur-rtde or ROS CSV, `ConvertOptions.format`, ``auto`` from the header) as a `Log`.

    Args:
      paths: a file or a list of files (ROS: one per topic; ur-rtde: one or more recordings).
      opts: the `ConvertOptions`.

    Raises:
      UsageError: an unknown format, or files of different formats.
    """
    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    if not paths:
        raise UsageError("give at least one recording to convert")
    for p in paths:
        if not p.is_file():
            raise UsageError(f"{p}: " + ("is a folder, not a recording" if p.is_dir() else "no such file"))
        if p.stat().st_size == 0:
            raise UsageError(f"{p}: the file is empty")
    fmt = opts.format
    if fmt == "auto":
        kinds = {p: sniff_format(p) for p in paths}
        unknown = [p for p, k in kinds.items() if k not in ("rtde", "ros-csv")]
        if unknown:
            k = kinds[unknown[0]]
            raise UsageError(f"{unknown[0]}: " + ("already in the softforce log schema (t, z, fz, vz_cmd): nothing to convert"
                                                  if k == "softforce" else
                                                  "the header is neither a ur-rtde recording (timestamp, actual_TCP_pose_0, ...) "
                                                  "nor a ROS topic CSV (%time, field.header.stamp, field.wrench.force.x, ...); "
                                                  "give --format"))
        if len(set(kinds.values())) > 1:
            raise UsageError("the files mix formats (" + ", ".join(f"{p.name}: {k}" for p, k in kinds.items()) + ")")
        fmt = next(iter(kinds.values()))
    log = read_rtde(paths, opts) if fmt == "rtde" else read_ros_csv(paths, opts)
    for name in ("t", "z", "fz", "vz_cmd"):
        bad = np.flatnonzero(~np.isfinite(getattr(log, name)))
        if bad.size:
            i = int(bad[0])
            more = f" and {bad.size - 1} more" if bad.size > 1 else ""
            raise UsageError(f"{', '.join(map(str, paths))}: {name} is not finite (NaN or inf) at sample {i} (t = "
                             f"{float(log.t[i]):.4g} s){more}: the recording holds a NaN or inf there; "
                             f"remove those rows or repair the file")
    check_conventions(log, remedy="convert")
    return log


def _time_unit(path: Path, rate_hz: float | None) -> str | None:
    """'milliseconds', 'microseconds' or 'nanoseconds' if the log's t steps fit that unit at the rate, else None."""
    try:
        header, rows = _read_csv(path)
        i = header.index("t")
        t = np.asarray([float(r[i]) for r in rows[:5000] if len(r) > i], np.float64)
    except (UsageError, ValueError, IndexError):
        return None
    steps = np.diff(t)
    steps = steps[steps > 0]
    if steps.size == 0:
        return None
    dt = float(np.median(steps))
    rate = rate_hz or CONTROL_RATE_HZ
    for factor, name in ((1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds")):
        if abs(dt / factor * rate - 1.0) < 0.05:
            return name
    return None


def read_log_checked(path, sample_rate_hz: float | None = None) -> Log:
    """`softforce.logs.read_log` (which checks units and signs), with the time unit and unconverted recordings named.

    Args:
      path: the log CSV.
      sample_rate_hz: as `read_log`.

    Raises:
      UsageError: the `read_log` errors, a time column in ms, us or ns (named), a ur-rtde or ROS
        recording (convert it first), or a unit or sign `softforce.logs.check_conventions` finds.
    """
    path = Path(path)
    try:
        log = read_log(path, sample_rate_hz)
    except UsageError as e:
        kind = sniff_format(path)
        if kind in ("rtde", "ros-csv"):
            raise UsageError(f"{path} is a {'ur-rtde recording' if kind == 'rtde' else 'ROS topic CSV'}, not a softforce log: "
                             f"convert it first (softforce convert --format {kind} --in {path} --out LOG.csv)") from None
        rate = sample_rate_hz
        if rate is None and sidecar_path(path).is_file():
            try:
                import json

                rate = float(json.loads(sidecar_path(path).read_text()).get("sample_rate_hz") or 0) or None
            except (OSError, ValueError, TypeError):
                rate = None
        unit = _time_unit(path, rate)
        if unit:
            raise UsageError(f"log {path}: column t looks like {unit} (its steps fit {rate or CONTROL_RATE_HZ:g} Hz in "
                             f"{unit}); the schema's t is in seconds: convert it") from None
        raise e from None
    return log
