"""Offscreen rendering of a rollout: the UR10 pressing the sponge beside its force trace, to GIF or MP4.

``softforce render --out clip.gif`` runs one closed loop (by default PI on the study's old
sinusoid, 10 s, on the MJX plant), renders it with `mujoco.Renderer` offscreen and writes
a clip at real-time speed. Each frame shows

* the arm, posed at the frame's sample: the tool tip at the simulated depth, x, y and
  orientation held at the trial start as the plant holds them (inverse kinematics on the
  MuJoCo model; the plant's servo deflection moves the tip, which is exact, and leaves the
  joints within a fraction of a millimetre of this pose);
* a close-up of the tool in the sponge (the inset): the XML's sponge box is hidden and drawn
  instead as a grid of columns whose tops follow the simulated sponge surface under the tool,
  falling off smoothly around it, and coloured from the sponge's yellow towards red with the
  contact force. The simulation is one-dimensional (the depth of the tool and of the sponge
  top under it); the dent's lateral shape (`softforce.jobs.render_draw.DENT_FALLOFF_M`) is
  drawn, not simulated;
* beside them, the reference and measured force (N, zeroed at trial start) and the depth of
  the tool tip and of the sponge top (mm below the undeformed top) against time (s), with a
  cursor at the frame's time.

OpenGL: the backend comes from ``MUJOCO_GL``: ``egl`` (GPU, headless) or ``osmesa`` (CPU,
software; the system library ``libOSMesa``, Debian package ``libosmesa6``). With
``MUJOCO_GL`` unset, EGL is tried, then OSMesa, each in a short subprocess (a failed OpenGL
start cannot be undone inside a process); none working is a `SoftforceError` that says what
to install (`softforce.jobs.render_gl.INSTALL_HINT`).

Where it lives: this module holds the `RenderConfig`, the closed loop (`simulate`) and the
command (`render`); `softforce.jobs.render_signals` the `RenderTrace` a clip shows;
`softforce.jobs.render_gl` the OpenGL backend; `softforce.jobs.render_draw` the drawing
(`softforce.jobs.render_draw.ClipRenderer`) and the writers
(`softforce.jobs.render_draw.render_trace`).

Outputs of ``--out FILE``: ``FILE`` (``.gif`` through Pillow; ``.mp4`` through imageio-ffmpeg,
``pip install "softforce[render]"``), ``FILE.json`` (the manifest: ``config``, the `RenderConfig`;
``clip``, what was made: gains used and their source, rollout status, the cell, frames, size,
backend, timings; versions and command line), ``FILE.npz`` (the `RenderTrace`; render it again
with ``--trace FILE.npz``) and ``FILE.cell.json`` (the simulated cell, ``--cell``, default
``study``; not written with ``--trace``). Every file is written atomically.

Examples:
  >>> cfg = RenderConfig(seconds=2.0, fps=25.0)
  >>> cfg.n_samples, cfg.n_frames
  (250, 50)
  >>> frame_samples(250, 25.0)[:4].tolist()     # every 5th sample of 125 Hz
  [0, 5, 10, 15]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Literal

import numpy as np

from .. import trajectories as tr
from .._io import atomic_write_json, write_manifest
from ..cells import DEFAULT_CELL, check_cell, load_cell
from ..control import MAX_GAINS
from ..errors import UsageError, check_range
from .render_draw import render_trace, require_mp4
from .render_gl import BACKENDS, gl_backend
from .render_signals import FORMATS, RenderTrace, check_frame_size, frame_samples, load_trace
from .runner import check_run_file
from .study import FF_CONTROLLERS, FIXED_GAIN, load_feedforward, make_controller, parse_reference

__all__ = [
    "CONTROLLERS",
    "PLANTS",
    "DEFAULT_GAINS",
    "RenderConfig",
    "clip_gains",
    "simulate",
    "render",
    "add_arguments",
    "config_from_args",
    "main",
]

CONTROLLERS = FIXED_GAIN
"""Controllers a clip can show (`softforce.jobs.study.FIXED_GAIN`); the +FF ones need the neural model of a ``--from`` run."""
PLANTS = ("mjx", "axis")
"""The plants a clip can simulate."""
DEFAULT_GAINS = {
    ("P", "sinusoid"): (1.0e-2, 0.0),
    ("PI", "sinusoid"): (3.7e-3, 3.7e-2),
    ("P", "step"): (6.4e-3, 0.0),
    ("PI", "step"): (3.7e-3, 1.9e-3),
}
"""(kp m/s per N, ki m/s per N s) per (controller, reference shape): the tuned gains of a CPU
reproduction (``softforce reproduce --scale cpu``), rounded."""


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What `render` simulates and how it draws it; saved in the clip's ``FILE.json``.

    Attributes:
      controller: one of `CONTROLLERS`.
      kp_mps_per_n: proportional gain (m/s per N); None: the ``from_run``'s tuned gain, else
        `DEFAULT_GAINS`.
      ki_mps_per_ns: integral gain (m/s per N s), PI and PI+FF only; None as for kp.
      reference: force reference, ``shape/which`` as in `softforce.jobs.study.REFERENCES`.
      seconds: clip length (s of simulated time, played in real time), in (0, 600].
      fps: frames per second of the clip, in (0, 125] (125 Hz is the sample rate).
      width: frame width (pixels, even): the 3-D view on the left, the trace on the right.
      height: frame height (pixels, even).
      plant: ``"mjx"`` (the UR10 in MJX) or ``"axis"`` (the one-axis plant, seconds to compile).
      cell: the simulated cell (sponge, preload, latency, sensors), a name (``"study"``:
        calibrated to the study's measurements, ``"ideal"``: the quiet cell of earlier
        versions) or a cell file (`softforce.cells.load_cell`); written to ``FILE.cell.json``.
      seed: seed of the sensor noise.
      from_run: folder of a finished ``softforce reproduce`` run whose tuned gains (and, for
        +FF, neural model) to use, or None.
    """

    controller: Literal["P", "PI", "P+FF", "PI+FF"] = "PI"
    kp_mps_per_n: float | None = None
    ki_mps_per_ns: float | None = None
    reference: Literal["sinusoid/old", "sinusoid/new", "step/old", "step/new"] = "sinusoid/old"
    seconds: float = 10.0
    fps: float = 25.0
    width: int = 960
    height: int = 400
    plant: Literal["mjx", "axis"] = "mjx"
    cell: str = DEFAULT_CELL
    seed: int = 0
    from_run: str | None = None

    def __post_init__(self):
        from ..config import check_fields

        check_fields(self)
        check_cell("RenderConfig.cell", self.cell)
        if self.controller not in CONTROLLERS:
            raise UsageError(f"controller must be one of {', '.join(CONTROLLERS)} (got {self.controller!r})")
        if self.plant not in PLANTS:
            raise UsageError(f"plant must be one of {', '.join(PLANTS)} (got {self.plant!r})")
        parse_reference(self.reference)
        if self.controller.endswith("+FF") and self.from_run is None:
            raise UsageError(f"controller {self.controller} needs the neural model of a reproduce run: pass --from RUN_DIR")
        if self.kp_mps_per_n is not None:
            check_range("kp_mps_per_n", self.kp_mps_per_n, 0.0, MAX_GAINS["kp_mps_per_n"])
        if self.ki_mps_per_ns is not None:
            if self.controller in ("P", "P+FF") and self.ki_mps_per_ns != 0.0:
                raise UsageError(f"controller {self.controller} has no integral gain (got ki {self.ki_mps_per_ns}); "
                                 "use PI or PI+FF, or give kp only")
            check_range("ki_mps_per_ns", self.ki_mps_per_ns, 0.0, MAX_GAINS["ki_mps_per_ns"])
        check_range("seconds", self.seconds, 0.0, 600.0, low_inclusive=False)
        check_range("fps", self.fps, 0.0, tr.SAMPLE_RATE_HZ, low_inclusive=False)
        check_frame_size(self.width, self.height)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise UsageError(f"seed must be an integer >= 0 (got {self.seed!r})")

    @property
    def n_samples(self) -> int:
        """Control samples simulated (125 Hz)."""
        return max(int(round(self.seconds / tr.DT_S)), 2)

    @property
    def n_frames(self) -> int:
        """Frames of the clip."""
        return len(frame_samples(self.n_samples, self.fps))


# ---------------------------------------------------------------------------------------------
# The closed loop


def clip_gains(cfg: RenderConfig) -> tuple[float, float, str]:
    """``(kp (m/s per N), ki (m/s per N s), where they came from)``: given, the ``--from`` run's, or `DEFAULT_GAINS`."""
    shape = cfg.reference.split("/")[0]
    kp, ki, source = cfg.kp_mps_per_n, cfg.ki_mps_per_ns, "given"
    if kp is None or ki is None:
        if cfg.from_run is not None:
            r = _run_results(cfg.from_run)
            key = f"{cfg.controller}/{shape}"
            g = r.get("gains", {}).get(key)
            if g is None:
                raise UsageError(f"{cfg.from_run}/results.json has no tuned gains for {key} "
                                 f"(has {', '.join(sorted(r.get('gains', {}))) or 'none'})")
            tuned, source = (float(g["kp_mps_per_n"]), float(g["ki_mps_per_ns"])), f"tuned in {cfg.from_run}"
        else:
            tuned, source = DEFAULT_GAINS[(cfg.controller, shape)], "default (CPU reproduction)"
        kp = tuned[0] if kp is None else kp
        ki = tuned[1] if ki is None else ki
    if cfg.controller in ("P", "P+FF"):
        ki = 0.0
    return float(kp), float(ki), source


def _run_results(run_dir) -> dict:
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        raise UsageError(f"--from {run_dir}: no results.json there; pass the folder of a finished `softforce reproduce` run")
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"--from {run_dir}: cannot read results.json ({e})") from None


def _feedforward(run_dir) -> dict:
    """The neural feedforward of a reproduce run, with the filter its model was trained with."""
    r = _run_results(run_dir)
    return load_feedforward(Path(run_dir) / r.get("model", {}).get("model_dir", "train/model"))


def simulate(cfg: RenderConfig = RenderConfig()) -> tuple[RenderTrace, dict]:
    """Run the clip's closed loop: one rollout of ``cfg.n_samples`` samples on the cell ``cfg.cell``.

    Args:
      cfg: the `RenderConfig` (controller, gains, reference, plant, cell, seed).

    Returns:
      ``(trace, info)``: the `RenderTrace` and ``{"kp_mps_per_n", "ki_mps_per_ns",
      "gains_source", "status", "status_text", "simulate_s", "cell"}`` (cell: the cell's
      `softforce.cells.Cell.to_dict`).
    """
    import jax

    from ..plants import describe_status, make_plant
    from ..jit import fast_jit
    from ..rollout import rollout

    kp, ki, source = clip_gains(cfg)
    shape, which = cfg.reference.split("/")
    plant = make_plant(cfg.plant)
    cell = load_cell(cfg.cell)
    params = cell.plant_params(plant.default_params())
    ref = tr.study_force_reference(shape, which, n_samples=cfg.n_samples)
    ff = _feedforward(cfg.from_run) if cfg.controller in FF_CONTROLLERS else None
    ctrl, cparams = make_controller(cfg.controller, kp, ki, ff)
    ctrl.validate(cparams)
    t0 = time.perf_counter()
    run = fast_jit(lambda key: rollout(plant, params, ctrl, cparams, key, force_ref=ref))
    out = jax.device_get(run(jax.random.key(cfg.seed)))
    status = int(out.status)
    gains = f"kp {kp:.3g} m/s/N" + (f", ki {ki:.3g} m/s/(N s)" if cfg.controller in ("PI", "PI+FF") else "")
    title = f"{cfg.controller} ({gains}), {cfg.reference} reference, {cfg.plant} plant"
    trace = RenderTrace.from_rollout(out.trace, float(params.preload_depth_m), title)
    info = {"kp_mps_per_n": kp, "ki_mps_per_ns": ki, "gains_source": source, "status": status,
            "status_text": describe_status(status), "simulate_s": time.perf_counter() - t0, "cell": cell.to_dict()}
    return trace, info


# ---------------------------------------------------------------------------------------------
# OpenGL backend

# ---------------------------------------------------------------------------------------------
# The clip


def render(out, cfg: RenderConfig = RenderConfig(), *, trace=None, backend: str | None = None,
           progress: bool = False, log=print) -> dict:
    """Simulate (unless `trace` is given) and render a clip; write ``out``, ``out.json`` and ``out.npz``.

    Args:
      out: the clip's path (``.gif`` or ``.mp4``).
      cfg: the `RenderConfig` (with a `trace`, only its fps, width and height are used).
      trace: a `RenderTrace`, or the path of a saved one (``--trace``), to draw instead of
        simulating; ``out.npz`` is then not written.
      backend: OpenGL backend (`gl_backend`).
      progress: progress bar over the frames.
      log: where one-line messages go.

    Returns:
      The manifest's ``clip`` entry (frames, timings, backend, gains, status).
    """
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise UsageError(f"--out must end in {' or '.join(FORMATS)} (got {str(out)!r})")
    if out.suffix.lower() == ".mp4":
        require_mp4()  # fail before a long simulation, as the next two
    from ..config import to_dict

    check_run_file(out, to_dict(cfg), what="softforce render", keep=[trace] if isinstance(trace, (str, os.PathLike)) else [],
                   companions=[out.with_name(out.name + suffix) for suffix in (".npz", ".cell.json")])
    info = {"source": "simulated"}
    if isinstance(trace, (str, os.PathLike)):
        info = {"source": f"trace {trace}"}
        trace = load_trace(trace)  # a bad file is refused before the OpenGL backend is chosen (which sets MUJOCO_GL)
    elif trace is not None:
        info = {"source": "given trace"}
    backend = gl_backend(backend)
    if trace is None:
        trace, sim = simulate(cfg)
        info |= sim
        if info["status"]:
            log(f"render: the rollout ended with status {info['status']} ({info['status_text']}); rendering it anyway")
        trace.save(out.with_name(out.name + ".npz"))
        atomic_write_json(out.with_name(out.name + ".cell.json"), info["cell"])
    res = render_trace(trace, out, fps=cfg.fps, width=cfg.width, height=cfg.height, backend=backend, progress=progress)

    clip = info | res | {"samples": trace.n_samples, "title": trace.title}
    manifest = out.with_name(out.name + ".json")
    write_manifest(out.parent, to_dict(cfg), seed=cfg.seed, name=manifest.name)
    atomic_write_json(manifest, json.loads(manifest.read_text()) | {"clip": clip})  # what this run made
    log(f"render: wrote {out} ({res['frames']} frames, {res['width']}x{res['height']}, {res['bytes'] / 1e6:.1f} MB, "
        f"{res['s_per_frame'] * 1e3:.0f} ms/frame with {res['backend']})")
    return clip


# ---------------------------------------------------------------------------------------------
# Command line


def _parse_gains(text: str | None, controller: str) -> tuple[float | None, float | None]:
    if text is None:
        return None, None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    want = 1 if controller in ("P", "P+FF") else 2
    if len(vals) != want:
        form = "KP" if want == 1 else "KP,KI"
        raise UsageError(f"--gains for {controller} must be {form} (m/s per N{', m/s per N s' if want == 2 else ''}); got {text!r}")
    return vals[0], (vals[1] if want == 2 else None)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``softforce render`` options: the clip, ``--gains``, a saved trace, the backend, then one per `RenderConfig` field.

    Args:
      p: the parser to add them to.
    """
    from ..config import add_config_arguments

    p.add_argument("--out", required=True, help="the clip: FILE.gif or FILE.mp4 (MP4 needs pip install 'softforce[render]'); "
                                                "FILE.json (manifest), FILE.npz (trace) and FILE.cell.json (the cell) "
                                                "are written beside it")
    p.add_argument("--gains", default=None, metavar="KP[,KI]",
                   help="gains: kp (m/s per N), and ki (m/s per N s) for PI and PI+FF, setting kp_mps_per_n and ki_mps_per_ns; "
                        "default: --from's tuned gains, else the CPU reproduction's (PI sinusoid: 3.7e-3,3.7e-2)")
    p.add_argument("--trace", default=None, metavar="FILE.npz",
                   help="draw this saved trace (a clip's FILE.npz) instead of simulating; controller options are ignored")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="OpenGL backend (default: MUJOCO_GL, else egl if it works, else osmesa)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_config_arguments(p, RenderConfig, aliases={"from_run": ["--from"]})


CONFIG_CLASS = RenderConfig


def config_from_args(args) -> RenderConfig:
    """The `RenderConfig` of parsed arguments (`softforce.config.from_args`); ``--gains`` sets kp and ki."""
    from ..config import from_args

    cfg = from_args(RenderConfig, args)
    if getattr(args, "gains", None) is not None:
        kp, ki = _parse_gains(args.gains, cfg.controller)
        cfg = dataclasses.replace(cfg, kp_mps_per_n=kp, ki_mps_per_ns=ki)
    return cfg


def main(args) -> int:
    """Run ``softforce render``: simulate (or read ``--trace``) and write the clip ``args.out``.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.

    Returns:
      The exit status, 0.
    """
    cfg = config_from_args(args)
    render(args.out, cfg, trace=args.trace, backend=args.backend, progress=not args.no_progress)
    return 0
