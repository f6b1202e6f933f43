"""The `softforce` command line: one command, a subcommand per job.

Usage errors exit with code 2, failures with 1, each with one line on stderr;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys

from .errors import SoftforceError, UsageError


def _cmd_info(args) -> int:
    import jax

    from . import __version__
    from ._io import versions
    from .assets import asset_path

    print(f"softforce {__version__}")
    for name, ver in versions().items():
        if name != "softforce":
            print(f"  {name:12s} {ver}")
    print(f"  devices      {', '.join(str(d) for d in jax.devices())}")
    print(f"  assets       {asset_path()}")
    return 0


def _subcommands():
    """(name, help, add_arguments, main) of every subcommand, imported lazily."""
    cmds = [("info", "print versions, devices and the asset path", lambda p: None, _cmd_info)]
    try:
        from .train import add_train_arguments, train_main

        cmds.append(("train", "train the neural sponge model on logs", add_train_arguments, train_main))
    except ImportError:
        pass
    for modname, cmd, help_ in [
        ("collect", "collect", "collect data with the compliance controller (simulated logs)"),
        ("reproduce", "reproduce", "re-run the whole study in simulation"),
        ("sweep", "sweep", "evaluate a grid of gains x references x sponges x seeds"),
        ("tune", "tune", "gradient-based tuning of controller gains through the simulator"),
        ("identify", "identify", "fit the contact model's physical parameters to a log"),
        ("robustness", "robust", "evaluate controllers over a distribution of sponges, latencies and noise"),
        ("render", "render", "render a rollout offscreen to MP4 or GIF with a force trace"),
    ]:
        try:
            mod = __import__(f"softforce.{modname}", fromlist=["add_arguments", "main"])
        except ImportError:
            continue
        if hasattr(mod, "add_arguments") and hasattr(mod, "main"):
            cmds.append((cmd, help_, mod.add_arguments, mod.main))
    return cmds


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softforce",
        description="Differentiable simulation and data-driven force control of a UR10 pressing a sponge.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_, add, main in _subcommands():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        add(p)
        p.set_defaults(_main=main)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args._main(args) or 0)
    except UsageError as e:
        if args.debug:
            raise
        print(f"softforce {args.command}: error: {e}", file=sys.stderr)
        return 2
    except SoftforceError as e:
        if args.debug:
            raise
        print(f"softforce {args.command}: failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"softforce {args.command}: interrupted; run it again with the same arguments to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
