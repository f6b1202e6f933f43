"""The signals a clip shows (`RenderTrace`), saved and loaded as ``.npz``, and which sample each frame shows.

`softforce.jobs.render` simulates a `RenderTrace`; `softforce.jobs.render_draw` draws it.

Examples:
  >>> frame_samples(250, 25.0)[:4].tolist()     # every 5th sample of 125 Hz
  [0, 5, 10, 15]
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .. import trajectories as tr
from .._io import atomic_write_npz
from ..errors import UsageError, check_range

__all__ = ["FORMATS", "RenderTrace", "load_trace", "frame_samples", "check_frame_size"]

FORMATS = (".gif", ".mp4")
"""The clip formats, by file ending."""

def check_frame_size(width, height) -> None:
    """Raise `UsageError` unless `width` and `height` are even pixel counts in [160, 3840] and [120, 2160]."""
    for name, v, lo, hi in (("width", width, 160, 3840), ("height", height, 120, 2160)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi or v % 2:
            raise UsageError(f"{name} must be an even number of pixels in [{lo}, {hi}] (got {v!r})")


def frame_samples(n_samples: int, fps: float) -> np.ndarray:
    """Sample index shown by each frame: the sample nearest each frame time k / fps (real-time playback).

    Examples:
      >>> frame_samples(10, 50.0).tolist()     # 125 Hz samples, 50 fps: 2.5 samples a frame
      [0, 3, 5, 8]
    """
    n_frames = max(int(np.floor((n_samples - 1) * tr.DT_S * fps + 1e-9)) + 1, 1)
    idx = np.floor(np.arange(n_frames) / fps / tr.DT_S + 0.5 + 1e-9).astype(int)
    return np.minimum(idx, n_samples - 1)


_TRACE_ARRAYS = ("time_s", "force_n", "force_ref_n", "force_true_n", "depth_m", "surface_m")


@dataclasses.dataclass(frozen=True)
class RenderTrace:
    """The signals a clip shows, one entry per control sample (numpy, host side).

    Attributes:
      time_s: sample times (s), increasing, from 0.
      force_n: measured force (N, zeroed at trial start, compressive positive).
      force_ref_n: reference force (N); NaN where there is none.
      force_true_n: true contact force (N, not zeroed): the sponge's colour.
      depth_m: tool-tip depth below the undeformed sponge top (m).
      surface_m: depth of the sponge top under the tool (m).
      preload_depth_m: tool depth at trial start (m): where the arm's home pose puts the tip.
      title: one line naming the run (controller, gains, reference, plant).
    """

    time_s: np.ndarray
    force_n: np.ndarray
    force_ref_n: np.ndarray
    force_true_n: np.ndarray
    depth_m: np.ndarray
    surface_m: np.ndarray
    preload_depth_m: float = 0.006
    title: str = ""

    def __post_init__(self):
        n = None
        for name in _TRACE_ARRAYS:
            a = np.asarray(getattr(self, name), dtype=float)
            if a.ndim != 1 or a.size < 2:
                raise UsageError(f"RenderTrace.{name} must be a 1-D array of at least 2 samples (got shape {a.shape})")
            if n is not None and a.size != n:
                raise UsageError(f"RenderTrace arrays must have one length (time_s has {n}, {name} has {a.size})")
            n = a.size
            if name != "force_ref_n" and not np.all(np.isfinite(a)):
                raise UsageError(f"RenderTrace.{name} must be finite")
            object.__setattr__(self, name, a)
        if np.any(np.diff(self.time_s) <= 0):
            raise UsageError("RenderTrace.time_s must be strictly increasing")
        check_range("RenderTrace.preload_depth_m", self.preload_depth_m, 0.0, 0.05)
        check_range("RenderTrace.depth_m", self.depth_m, -0.2, 0.2)
        check_range("RenderTrace.surface_m", self.surface_m, -0.2, 0.2)
        object.__setattr__(self, "preload_depth_m", float(self.preload_depth_m))

    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)

    @classmethod
    def from_rollout(cls, trace, preload_depth_m: float, title: str = "") -> "RenderTrace":
        """From a `softforce.rollout.Trace` of one rollout (shape (T,))."""
        f = np.asarray(trace.force_n, float)
        return cls(
            time_s=np.arange(f.size) * tr.DT_S,
            force_n=f,
            force_ref_n=np.asarray(trace.force_ref_n, float),
            force_true_n=np.asarray(trace.force_true_n, float),
            depth_m=np.asarray(trace.depth_m, float),
            surface_m=np.asarray(trace.surface_m, float),
            preload_depth_m=float(preload_depth_m),
            title=title,
        )

    def save(self, path) -> None:
        """Write the trace as ``.npz`` (atomically); `load_trace` reads it back."""
        atomic_write_npz(path, {**{k: getattr(self, k) for k in _TRACE_ARRAYS},
                                "preload_depth_m": np.float64(self.preload_depth_m), "title": np.str_(self.title)},
                         compressed=True)


def load_trace(path) -> RenderTrace:
    """Read a trace saved by `RenderTrace.save` (a clip's ``FILE.npz``).

    The file needs the arrays ``time_s, force_n, force_ref_n, force_true_n, depth_m, surface_m``
    (one length) and may hold ``preload_depth_m`` (m, default 0.006) and ``title``.

    Raises:
      UsageError: missing or unreadable file, missing or malformed arrays.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise UsageError(f"trace file {str(path)!r} does not exist") from None
    except (OSError, ValueError):
        raise UsageError(f"trace file {str(path)!r} is not a trace: give the FILE.npz a `softforce render --out FILE` "
                         "wrote beside its clip") from None
    missing = [k for k in _TRACE_ARRAYS if k not in data]
    if missing:
        raise UsageError(f"trace file {str(path)!r} lacks {', '.join(missing)}; needs {', '.join(_TRACE_ARRAYS)}")
    return RenderTrace(
        **{k: data[k] for k in _TRACE_ARRAYS},
        preload_depth_m=float(data.get("preload_depth_m", 0.006)),
        title=str(data.get("title", "")),
    )
