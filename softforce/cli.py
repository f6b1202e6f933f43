"""The `softforce` command line: one command, a subcommand per job.

A subcommand is a module of `softforce.jobs` with ``add_arguments(parser)`` and
``main(args)``; with a configuration, also ``CONFIG_CLASS`` (a frozen dataclass) and
``config_from_args(args)``. Its ``add_arguments`` declares the options that are not
configuration fields (``--out``, ``--data``, ``--no-progress``, ...) and generates one
option per field with `softforce.config.add_config_arguments` (type, choices, help with
units and default from the config class), so no field is declared twice.

Every subcommand but ``info`` takes ``--config FILE`` (``.toml``, ``.yaml``/``.yml`` or
``.json``): its keys are the command's configuration fields (the names in its config
dataclass and in the ``config.json`` it writes next to its outputs) and its other
options by name (``out``, ``data``, ...; a dash may be written as ``_``). Flags given
on the command line override the file. Unknown keys, wrong types and values out of
range are refused naming what is allowed. ``--print-config`` prints the effective
configuration as TOML (readable by ``--config``) and exits.

Usage errors exit with code 2, failures with 1, each with one line on stderr;
``--debug`` shows the traceback instead. A value that starts with ``-`` may follow its
option (``--kp -1e-3,1e-3`` reads as ``--kp=-1e-3,1e-3``).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import textwrap
import types
import typing

from .config import _coerce, did_you_mean, load_file, to_dict, to_toml
from .errors import SoftforceError, UsageError

__all__ = ["main", "build_parser", "COMMANDS"]

COMMANDS = (
    ("train", "train", "train the neural sponge model on logs"),
    ("collect", "collect", "collect data with the compliance controller (simulated logs)"),
    ("reproduce", "reproduce", "re-run the whole study in simulation"),
    ("sweep", "sweep", "evaluate a grid of gains x references x sponges x seeds"),
    ("tune", "tune", "gradient-based tuning of controller gains through the simulator"),
    ("identify", "identify", "fit the contact model's physical parameters to a log"),
    ("calibrate", "calibrate", "fit the whole simulated cell (arm, latency, sensors, sponge, preload) to a log"),
    ("convert", "convert", "convert a ur-rtde or ROS CSV recording into the softforce log schema"),
    ("robustness", "robust", "evaluate controllers over a distribution of sponges, latencies and noise"),
    ("render", "render", "render a rollout offscreen to MP4 or GIF with a force trace"),
    ("ac_variants", "ac-variants", "the actor-critic question: Algorithm 1 literally, and its smallest departures"),
)
"""(module of softforce, subcommand, one-line help) of every subcommand but ``info``."""

_INTERNAL = frozenset({"help", "debug", "no_cache", "config", "print_config", "command"})


@dataclasses.dataclass(frozen=True)
class _Command:
    name: str
    help: str
    add: object
    main: object
    config_class: type | None = None
    config_from_args: object = None
    unavailable: bool = False
    stub: bool = False


def _cmd_info(args) -> int:
    import jax

    from ._version import __version__
    from ._io import versions
    from .assets import asset_path

    print(f"softforce {__version__}")
    for name, ver in versions().items():
        if name != "softforce":
            print(f"  {name:12s} {ver}")
    print(f"  devices      {', '.join(str(d) for d in jax.devices())}")
    print(f"  assets       {asset_path()}")
    return 0


def _subcommands(only: str | None = None) -> list[_Command]:
    """Every subcommand; with `only`, that one's module alone is imported and the others are stubs.

    A stub (``stub=True``) has its name and help and no options: ``softforce --help`` lists the
    commands and ``softforce sweep ...`` imports only `softforce.jobs.sweep`, so a command
    starts without importing every job's dependencies (MJX, flax, matplotlib). A module not
    written yet is left out.
    """
    import importlib

    cmds = [_Command("info", "print versions, devices and the asset path", lambda p: None, _cmd_info)]
    for modname, name, help_ in COMMANDS:
        if only is not None and name != only:
            cmds.append(_Command(name, help_, None, None, stub=True))
            continue
        try:
            mod = importlib.import_module(f"softforce.jobs.{modname}")
        except ModuleNotFoundError as e:
            if e.name == f"softforce.jobs.{modname}":
                continue
            if e.name and not e.name.startswith("softforce"):  # an optional dependency: say so when it is run
                cmds.append(_unavailable(name, help_, e.name))
                continue
            raise
        if hasattr(mod, "add_arguments") and hasattr(mod, "main"):
            cmds.append(_Command(name, help_, mod.add_arguments, mod.main,
                                 getattr(mod, "CONFIG_CLASS", None), getattr(mod, "config_from_args", None)))
    return cmds


def _unavailable(name: str, help_: str, package: str) -> _Command:
    """A subcommand whose module needs a package that is not installed: it says which."""
    def add(p):
        p.add_argument("rest", nargs=argparse.REMAINDER, help="its options (shown once it can run)")

    def main(args):
        raise UsageError(f"softforce {name} needs the Python package {package!r}, which is not installed (pip install {package})")

    return _Command(name, f"{help_} (needs {package})", add, main, unavailable=True)


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in the help, except where they say nothing or are said already."""

    def _get_help_string(self, action):
        text = action.help or ""
        if getattr(action, "softforce_required", False):
            return text + " (required, here or in --config)"
        if "%(default)" in text or "(default" in text or not action.option_strings or action.dest == "help":
            return text
        if action.nargs == 0:
            return text + " (default: off)"
        if action.default is argparse.SUPPRESS:
            return text
        if action.default is None:
            return text if "default" in text else text + " (default: none)"
        if isinstance(action.default, float):
            return text + f" (default: {action.default:.6g})"
        return super()._get_help_string(action)

    def _split_lines(self, text, width):
        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


_DASH_VALUE = re.compile(r"-\.?\d")


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors, values that start with '-', and config fields' own messages."""

    def parse_known_args(self, args=None, namespace=None):
        if args is not None:
            args = _join_dash_values(self, list(args))
        return super().parse_known_args(args, namespace)

    def _get_value(self, action, arg_string):
        if getattr(action, "config_field", None):  # its UsageError names the field and what is allowed
            try:
                return action.type(arg_string)
            except UsageError as e:
                text = str(e)
                raise UsageError(text if text.startswith("--") else f"{'/'.join(action.option_strings)}: {text}") from None
        return super()._get_value(action, arg_string)

    def error(self, message):
        m = re.match(r"argument (--[\w-]+).*: expected one argument$", message)
        if m:
            message += f" (one that starts with '-' is written {m.group(1)}=VALUE)"
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def _join_dash_values(p: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--kp -1e-3`` as ``--kp=-1e-3``: argparse takes a token that starts with '-' for an option."""
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok == "--":
            return out + argv[i:]
        a = p._option_string_actions.get(tok)
        if (a is not None and a.nargs is None and i + 1 < len(argv) and _DASH_VALUE.match(argv[i + 1])
                and argv[i + 1] not in p._option_string_actions):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def _defer_required(p: argparse.ArgumentParser) -> None:
    """Make required options optional to argparse (a --config file may set them); `_merge_config` checks them."""
    usage = p.format_usage().removeprefix("usage: ").rstrip("\n")
    for a in p._actions:
        if a.required and a.option_strings:
            a.required = False
            a.softforce_required = True
    p.usage = usage.replace("%", "%%")


_NO_CACHE_HELP = ("compile every program afresh: neither load from nor write to the persistent compilation cache "
                  "($SOFTFORCE_CACHE_DIR, else $XDG_CACHE_HOME/softforce/jax or ~/.cache/softforce/jax; SOFTFORCE_NO_CACHE=1 "
                  "does the same for every command; default: off, the cache is used)")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``softforce`` parser with one subparser per subcommand.

    Args:
      command: build only this subcommand's options (the others are listed, with their help);
        None builds them all.
    """
    parser = _Parser(
        prog="softforce",
        description="Differentiable simulation and data-driven force control of a UR10 pressing a sponge.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS, help=_NO_CACHE_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in _subcommands(command):
        if cmd.stub:
            sub.add_parser(cmd.name, help=cmd.help, description=cmd.help, add_help=False)
            continue
        if cmd.unavailable:  # takes any arguments (no option prefix), to say what is missing
            p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help, prefix_chars="\0", add_help=False)
            cmd.add(p)
            p.set_defaults(_cmd=cmd, _parser=p)
            continue
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help, formatter_class=_Formatter)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        cmd.add(p)
        if cmd.name != "info" and "--no-progress" not in p._option_string_actions:  # see softforce.jobs.progress
            p.add_argument("--no-progress", action="store_true",
                           help="no progress bars (there are none either where stderr is not a terminal)")
        if cmd.name != "info":  # taken out of the arguments before they are parsed (`main`): listed here for --help
            p.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS, help=_NO_CACHE_HELP)
        if "--out" in p._option_string_actions and "--overwrite" not in p._option_string_actions:  # see softforce._io.OutputLock
            p.add_argument("--overwrite", action="store_true",
                           help="replace what --out holds (another run, or one with other settings): its previous outputs "
                                "are removed first; without it such an --out is refused, and the same run resumes")
        if cmd.name != "info" and "--config" not in p._option_string_actions:
            g = p.add_argument_group("configuration file")
            g.add_argument("--config", default=None, metavar="FILE",
                           help="settings from a .toml, .yaml/.yml or .json file: keys are the "
                                + (f"{cmd.config_class.__name__} fields above (as in the config.json this command writes) "
                                   if cmd.config_class else "")
                                + "and the other options by name; flags given here override the file (default: none)")
            g.add_argument("--print-config", action="store_true",
                           help="print the effective configuration as TOML (readable by --config) and exit")
        _defer_required(p)
        p.set_defaults(_cmd=cmd, _parser=p)
    return parser


# --------------------------------------------------------------------------- --config


_UNSET = object()


def _sub_argv(argv: list[str], command: str) -> list[str]:
    """The arguments after the subcommand (the top level has only flags before it)."""
    for i, tok in enumerate(argv):
        if not tok.startswith("-"):
            return argv[i + 1 :] if tok == command else []
    return []


def _given(p: argparse.ArgumentParser, sub_argv: list[str]) -> set[str]:
    """The dests set on the command line (not by a default)."""
    ns = argparse.Namespace(**{a.dest: _UNSET for a in p._actions if a.dest != argparse.SUPPRESS})
    p.parse_known_args(sub_argv, namespace=ns)
    return {k for k, v in vars(ns).items() if v is not _UNSET}


def _option_value(a: argparse.Action, value, where: str):
    """A file value for option `a`, checked as the flag would be."""
    if a.nargs == 0:
        if not isinstance(value, bool):
            raise UsageError(f"{where} must be true or false (got {value!r})")
        return value
    many = a.nargs in ("+", "*") or isinstance(a.nargs, int)
    if many:
        values = list(value) if isinstance(value, (list, tuple)) else [value]
        if a.nargs == "+" and not values:
            raise UsageError(f"{where} needs at least one value")
        return [_scalar(a, v, where) for v in values]
    return _scalar(a, value, where)


def _scalar(a: argparse.Action, v, where: str):
    if a.type is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise UsageError(f"{where} must be an integer (got {v!r})")
    elif a.type is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise UsageError(f"{where} must be a number (got {v!r})")
        v = float(v)
    elif a.type is None:
        if not isinstance(v, str):
            raise UsageError(f"{where} must be a string (got {v!r})")
    elif isinstance(v, str):
        try:
            v = a.type(v)
        except (argparse.ArgumentTypeError, TypeError, ValueError) as e:
            raise UsageError(f"{where}: {e}") from None
    if a.choices is not None and v not in a.choices:
        raise UsageError(f"{where} must be one of {', '.join(map(str, a.choices))} (got {v!r})")
    return v


def _merge_config(args, cmd: _Command, p: argparse.ArgumentParser, sub_argv: list[str]) -> None:
    """Fill `args` from the --config file where no flag was given; check the required options."""
    actions = {a.dest: a for a in p._actions if a.dest not in _INTERNAL and a.dest != argparse.SUPPRESS}
    path = getattr(args, "config", None)
    if path:
        given = _given(p, sub_argv) - _INTERNAL
        data = load_file(path)
        fields = [f.name for f in dataclasses.fields(cmd.config_class) if f.init] if cmd.config_class else []
        hints = typing.get_type_hints(cmd.config_class) if cmd.config_class else {}
        names = {d: d for d in [*fields, *actions]}
        for d, a in actions.items():  # the long options' names too (trials for n_trials)
            for s in a.option_strings:
                if s.startswith("--") and a.nargs != 0:
                    names.setdefault(s[2:].replace("-", "_"), d)
        allowed = list(dict.fromkeys([*fields, *actions]))
        source = {}
        for key, value in data.items():
            dest = names.get(str(key).replace("-", "_"))
            if dest is None:
                raise UsageError(f"unknown key {key!r} in {path}{did_you_mean(key, names) or ';'} allowed keys: {', '.join(allowed)}")
            if dest in source:
                raise UsageError(f"{path} sets {dest} twice (as {source[dest]!r} and {key!r})")
            source[dest] = key
            a = actions.get(dest)
            where = f"{path}: {key}"
            if dest in fields:  # the type here, the range with the whole configuration
                if a.choices is not None and value not in a.choices:
                    raise UsageError(f"{where} must be one of {', '.join(map(str, a.choices))} (got {value!r})")
                if isinstance(value, str) and _is_sequence(hints[dest]):  # a flag's syntax: "0.5,2", "lo:hi:n"
                    try:
                        value = a.type(value)
                    except UsageError as e:
                        raise UsageError(f"{where}: {e}") from None
                else:
                    _coerce(hints[dest], value, f"{cmd.config_class.__name__}.{dest}")
            else:
                value = _option_value(a, value, where)
            if dest not in given:  # the command line wins
                setattr(args, dest, value)
    if not getattr(args, "print_config", False):
        missing = [a for a in actions.values() if getattr(a, "softforce_required", False) and getattr(args, a.dest, None) is None]
        if missing:
            p.error("the following arguments are required (here or in --config): "
                    + ", ".join("/".join(a.option_strings) for a in missing))


def _is_sequence(tp) -> bool:
    """Whether a field of type `tp` holds a tuple (perhaps or None): a string in a file is then a flag's syntax."""
    args = [a for a in typing.get_args(tp) if a is not type(None)] if typing.get_origin(tp) in (typing.Union, types.UnionType) else [tp]
    return any(typing.get_origin(a) in (tuple, list) for a in args)


def effective_config(args) -> dict:
    """The command's effective configuration and options, as `--print-config` shows them."""
    cmd, p = args._cmd, args._parser
    out = to_dict(cmd.config_from_args(args)) if cmd.config_from_args else {}
    out = {k: "none" if v is None else v for k, v in out.items()}  # a field's None, in TOML (which has no null)
    for a in p._actions:
        if a.dest not in _INTERNAL and a.dest != argparse.SUPPRESS and a.dest not in out and hasattr(args, a.dest):
            out[a.dest] = getattr(args, a.dest)
    return out


# --------------------------------------------------------------------------- main


def main(argv=None) -> int:
    """Run ``softforce ARGS``; returns the exit code (argparse's own errors exit with 2)."""
    from ._cache import compile_stats, split_no_cache, start_cli_cache
    from ._startup import collect_less

    argv, no_cache = split_no_cache(list(sys.argv[1:] if argv is None else argv))  # --no-cache: see softforce._cache
    parser = build_parser(_command_of(argv))
    try:
        args = parser.parse_args(argv)
    except UsageError as e:  # a configuration field's value, in its config class's words
        if "--debug" in argv:
            raise
        name = next((t for t in argv if not t.startswith("-")), "")
        print(f"softforce {name}: error: {_line(e)}", file=sys.stderr)
        return 2
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    name = args.command
    from ._io import set_cli_output, set_command_line

    set_command_line(["softforce", *argv])  # what the manifests record; cleared in `finally`
    try:
        if name != "info" and not args._cmd.unavailable:
            _merge_config(args, args._cmd, args._parser, _sub_argv(argv, name))
            if getattr(args, "print_config", False):
                cls = args._cmd.config_class
                head = f"# softforce {name}: effective configuration" + (f" ({cls.__name__} fields, then options)" if cls else "")
                print(head + "\n" + to_toml(effective_config(args)), end="")
                return 0
        # Set-up that every command shares before it runs (such as JAX's compilation cache) goes here.
        out_action = args._parser._option_string_actions.get("--out")
        kind = "folder" if getattr(out_action, "metavar", None) == "DIR" else "file"
        if getattr(args, "out", None) is not None and not str(args.out).strip():  # Path("") is the working folder
            raise UsageError(f"--out is empty: name the {kind} to write to")
        if getattr(args, "out", None) and not args._cmd.unavailable:  # checked now, before any work
            set_cli_output(args.out, overwrite=bool(getattr(args, "overwrite", False)), kind=kind)
        start_cli_cache(no_cache)
        collect_less()  # softforce._startup: the imports are done; tracing allocates by the million
        before = compile_stats()
        from .jobs.progress import bars

        with bars(not getattr(args, "no_progress", False)):
            rc = int(args._cmd.main(args) or 0)
        if name != "info":
            print((compile_stats() - before).line())
        return rc
    except UsageError as e:
        if args.debug:
            raise
        print(f"softforce {name}: error: {_line(e)}", file=sys.stderr)
        return 2
    except SoftforceError as e:
        if args.debug:
            raise
        print(f"softforce {name}: failed: {_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"softforce {name}: interrupted; run it again with the same arguments to resume", file=sys.stderr)
        return 130
    except OSError as e:
        if args.debug:
            raise
        print(f"softforce {name}: failed: {_line(e)}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001 - a bug: say so in one line, the traceback with --debug
        if args.debug:
            raise
        print(f"softforce {name}: internal error ({type(e).__name__}: {_line(e)}); "
              f"please report it with the output of --debug", file=sys.stderr)
        return 1
    finally:
        set_command_line(None)
        set_cli_output(None)


def _command_of(argv: list[str]) -> str:
    """The subcommand `argv` names ("" for none or an unknown one: only the list of commands is built)."""
    word = next((t for t in argv if not t.startswith("-")), "")
    return word if word in {"info", *(n for _, n, _ in COMMANDS)} else ""


def _line(e: BaseException) -> str:
    return " ".join(str(e).splitlines()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
