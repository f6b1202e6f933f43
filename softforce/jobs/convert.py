"""``softforce convert``: a ur-rtde or ROS CSV recording as a log in the softforce schema.

``softforce convert --in REC.csv [--in TOPIC2.csv ...] --out LOG.csv`` reads the recording
(`softforce.logformats.convert`: the format from its header unless ``--format`` says, the press
axis, its direction, the force's sign and the command's source from the options), checks its
units (`softforce.logs.check_conventions`) and writes ``LOG.csv`` with its sidecar
``LOG.csv.json`` (the conversion's settings, and ``vz_cmd_is_measured`` where the command is the
pose's derivative), both atomically. The log then works wherever a collected one does
(``softforce calibrate``, ``identify``, ``train``). An existing ``LOG.csv`` is refused unless
``--overwrite``.

Examples:
  >>> import argparse
  >>> parser = argparse.ArgumentParser()
  >>> add_arguments(parser)
  >>> args = parser.parse_args(["--in", "rec.csv", "--out", "log.csv", "--axis", "1", "--rate", "125"])
  >>> args.inputs, config_from_args(args).axis
  (['rec.csv'], 1)
"""

from __future__ import annotations

from pathlib import Path

from ..config import add_config_arguments, from_args
from ..errors import UsageError
from ..logformats import ConvertOptions, convert

__all__ = ["add_arguments", "config_from_args", "main", "CONFIG_CLASS"]

CONFIG_CLASS = ConvertOptions


def add_arguments(p) -> None:
    """The ``softforce convert`` options: ``--in`` (repeated), ``--out``, ``--overwrite`` and one per `ConvertOptions` field.

    Args:
      p: an `argparse.ArgumentParser` to add them to.
    """
    p.add_argument("--in", dest="inputs", action="append", required=True, metavar="CSV",
                   help="a recording: a ur-rtde startFileRecording CSV, or a rostopic echo -p CSV (one per topic: the "
                        "wrench, the pose and the velocity command); repeat for several")
    p.add_argument("--out", required=True, metavar="CSV", help="the log to write (and its sidecar CSV.json)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_config_arguments(p, ConvertOptions, aliases={"sample_rate_hz": ["--rate"]})


def config_from_args(args) -> ConvertOptions:
    """The `ConvertOptions` of parsed arguments (`softforce.config.from_args`)."""
    return from_args(ConvertOptions, args)


def main(args) -> int:
    """Convert ``args.inputs`` into ``args.out``; returns 0.

    Args:
      args: the `argparse.Namespace` of a parser set up by `add_arguments`.
    """
    opts = config_from_args(args)
    out = Path(args.out)
    if out.suffix.lower() != ".csv":
        raise UsageError(f"--out {out}: give a .csv file name (its sidecar is {out.name}.json)")
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out} exists; choose another --out or pass --overwrite")
    log = convert(args.inputs, opts)
    log.write(out)
    m = log.meta
    print(f"wrote {out} ({log.n_samples} samples, {len(log.trial_ids)} trials at {log.sample_rate_hz:g} Hz) from {m['source']}: "
          f"axis {m['axis']}, direction {m['direction']:+d}, force sign {m['force_sign']:+d}, vz_cmd from {m['vz_cmd_source']}")
    if m["vz_cmd_is_measured"]:
        print("note: vz_cmd is the measured velocity, not the command: fine for train and identify; calibrate needs the command")
    if m["dropped_segments"]:
        print(f"note: dropped {len(m['dropped_segments'])} stretches too short for a trial: {'; '.join(m['dropped_segments'][:3])}")
    return 0
