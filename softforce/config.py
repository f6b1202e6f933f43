"""Frozen dataclass configurations: typed fields, files (TOML, YAML, JSON) and command-line options.

Every command's settings are a frozen dataclass (`softforce.jobs.collect.CollectConfig`, ...)
whose ``__post_init__`` calls `check_fields` (types) and then checks ranges, so a
configuration that exists is a valid one, however it was made. This module turns
dicts, files and command-line options into such configurations:

* `from_dict` refuses unknown keys (naming the allowed ones, with a did-you-mean) and
  wrong types; `load_file` reads a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file;
  `load_config` is both;
* `add_config_arguments` generates a command's options from its config class: one
  ``--field-name`` per field, typed from the field's annotation (a `typing.Literal` gives
  the choices), its help from the class docstring's ``Attributes:`` section
  (`field_docs`); `from_args` builds the configuration from the options given;
* `to_dict` / `to_toml` write one back (``config.json`` next to every command's outputs,
  ``--print-config``).

Examples:
  >>> import argparse, dataclasses
  >>> @dataclasses.dataclass(frozen=True)
  ... class C:
  ...     '''Settings.
  ...
  ...     Attributes:
  ...       kp: gain (m/s per N).
  ...     '''
  ...     kp: float = 1.0
  ...     def __post_init__(self):
  ...         check_fields(self)
  >>> from_dict(C, {"kp": 2})
  C(kp=2.0)
  >>> parser = argparse.ArgumentParser()
  >>> add_config_arguments(parser, C)
  >>> from_args(C, parser.parse_args(["--kp", "0.5"]))
  C(kp=0.5)
  >>> print(to_toml(to_dict(C())), end="")
  kp = 1.0
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import math
import re
import types
import typing
from pathlib import Path

import numpy as np

from .errors import UsageError

__all__ = [
    "CONFIG_SUFFIXES",
    "add_config_arguments",
    "check_fields",
    "did_you_mean",
    "field_docs",
    "from_args",
    "from_dict",
    "load_config",
    "grid",
    "load_file",
    "parse_values",
    "to_dict",
    "to_toml",
    "SPACINGS",
]

CONFIG_SUFFIXES = (".toml", ".yaml", ".yml", ".json")
"""File name endings `load_file` reads."""


SPACINGS = ("log", "log-through-1", "linear")
"""How `grid` spaces ``n`` values from ``lo`` to ``hi``: ``log`` (geometric, ``0 < lo``), ``log-through-1``
(geometric with 1 among them when ``lo < 1 < hi``: scales of a nominal value), ``linear``."""


def grid(lo: float, hi: float, n: int, spacing: str = "log") -> tuple[float, ...]:
    """``n`` values from ``lo`` to ``hi`` (both included), spaced by one of `SPACINGS`; rounded for files.

    ``log`` keeps 12 significant digits, ``log-through-1`` 3 (scale factors), ``linear`` 6. One value
    (``n = 1``) is ``lo``.

    Examples:
      >>> grid(1e-4, 1e-2, 3)
      (0.0001, 0.001, 0.01)
      >>> grid(0.3, 3.0, 5, "log-through-1")
      (0.3, 0.548, 1.0, 1.73, 3.0)
      >>> grid(0.5, 1.5, 3, "linear")
      (0.5, 1.0, 1.5)
    """
    if spacing not in SPACINGS:
        raise UsageError(f"spacing must be one of {', '.join(SPACINGS)} (got {spacing!r})")
    if n <= 1:
        return (float(lo),)
    if spacing == "linear":
        return tuple(float(f"{v:.6g}") for v in np.linspace(lo, hi, n))
    if spacing == "log":
        return tuple(float(f"{v:.12g}") for v in np.exp(np.linspace(np.log(lo), np.log(hi), n)))
    if lo < 1.0 < hi:
        k_lo = max(1, round((n - 1) * np.log(1 / lo) / np.log(hi / lo)))
        k_hi = max(1, n - 1 - k_lo)
        vals = np.concatenate([np.geomspace(lo, 1.0, k_lo + 1), np.geomspace(1.0, hi, k_hi + 1)[1:]])
    else:
        vals = np.geomspace(lo, hi, n)
    return tuple(float(f"{v:.3g}") for v in vals)


def parse_values(text: str, option: str, spacing: str = "log", unit: str = "") -> tuple[float, ...]:
    """A list option's value: ``"a,b,c"`` (those numbers) or ``"lo:hi:n"`` (`grid` of ``n`` values, ``lo <= hi``).

    The one parser of the commands' value lists (``softforce sweep --kp``, ``softforce robust
    --stiffness``, ...). An empty item (``1,,2``) is refused, not dropped; a log spacing needs ``0 < lo``.
    Ranges of the values themselves are the config's to check.

    Args:
      text: what was typed.
      option: the option's name without dashes, for the message.
      spacing: one of `SPACINGS`, for ``lo:hi:n``.
      unit: the values' unit, named in the message.

    Raises:
      UsageError: one line naming the option, both forms and what was typed.

    Examples:
      >>> parse_values("1e-4:1e-2:3", "kp")
      (0.0001, 0.001, 0.01)
      >>> parse_values("0.5,1", "stiffness", "linear")
      (0.5, 1.0)
      >>> parse_values("1e-2:1e-3:3", "kp", unit="m/s per N")
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: --kp must be a comma-separated list of numbers (m/s per N) or lo:hi:n (n log-spaced values, 0 < lo <= hi, n >= 1); got '1e-2:1e-3:3'
    """
    if spacing not in SPACINGS:
        raise UsageError(f"spacing must be one of {', '.join(SPACINGS)} (got {spacing!r})")
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            lo, hi, n = float(lo), float(hi), int(n)
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo or n < 1 or (spacing != "linear" and lo <= 0):
                raise ValueError
            return grid(lo, hi, n, spacing)
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        kind = {"log": "log-spaced values", "log-through-1": "log-spaced values with 1 among them",
                "linear": "linearly spaced values"}[spacing]
        bounds = "lo <= hi" if spacing == "linear" else "0 < lo <= hi"
        raise UsageError(f"--{option} must be a comma-separated list of numbers{f' ({unit})' if unit else ''} or lo:hi:n "
                         f"(n {kind}, {bounds}, n >= 1); got {text!r}") from None


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a (nested) dataclass config."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def did_you_mean(key: str, allowed) -> str:
    """``"; did you mean 'x'?"`` for the allowed name closest to `key`, or ``""``.

    Examples:
      >>> did_you_mean("n_trial", ["n_trials", "seed"])
      "; did you mean 'n_trials'?"
    """
    close = difflib.get_close_matches(str(key).replace("-", "_").lower(), [str(a) for a in allowed], n=1, cutoff=0.6)
    return f"; did you mean {close[0]!r}?" if close else ""


def from_dict(cls, data: dict, *, where: str | None = None):
    """Build dataclass `cls` from `data`, refusing unknown keys and wrong types with one clear message.

    Examples:
      >>> import dataclasses
      >>> @dataclasses.dataclass(frozen=True)
      ... class C:
      ...     kp: float = 1.0
      >>> from_dict(C, {"kp": 2})
      C(kp=2.0)
      >>> from_dict(C, {"kpp": 2})
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: unknown key 'kpp' in C; did you mean 'kp'? allowed keys: kp
    """
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise UsageError(f"{where} must be a mapping of keys to values (got {type(data).__name__})")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    unknown = sorted((k for k in data if k not in fields), key=str)
    if unknown:
        k = unknown[0]
        raise UsageError(f"unknown key {k!r} in {where}{did_you_mean(k, fields) or ';'} allowed keys: {', '.join(fields)}")
    kwargs = {key: _coerce(hints.get(key), value, f"{cls.__name__}.{key}") for key, value in data.items()}
    return _construct(cls, kwargs, where)


def _construct(cls, kwargs, where, base=None):
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except UsageError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise UsageError(f"invalid {where}: {e}") from None


def _type_name(tp) -> str:
    names = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}
    if tp in names:
        return names[tp]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal:
        return f"one of {', '.join(map(str, args))}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join("none" if a is type(None) else _type_name(a) for a in args)
    if origin in (tuple, list):
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0]).removeprefix('a ').removeprefix('an ')}s"
        if args:
            return f"a list of {len(args)} ({', '.join(_type_name(a) for a in args)})"
        return "a list"
    return getattr(tp, "__name__", str(tp))


def _coerce(tp, value, where):
    """`value` as type `tp` (float accepts integers; tuples accept lists), else `UsageError`.

    A `typing.Literal` checks the type of its choices only: which choice is allowed is the
    config class's own check, in its own words.
    """
    if tp is None or tp is typing.Any:
        return value
    if dataclasses.is_dataclass(tp):
        return value if isinstance(value, tp) else from_dict(tp, value, where=where)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Literal:
        if isinstance(value, np.generic):
            value = value.item()
        if value in args or any(type(value) is type(a) for a in args):
            return value
        raise UsageError(f"{where} must be {_type_name(tp)} (got {_short(value)})")
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or isinstance(value, str) and value.strip().lower() == "none"):
            return None  # "none": the null of TOML, which has none
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where)
            except UsageError:
                continue
        raise UsageError(f"{where} must be {_type_name(tp)} (got {_short(value)})")
    if origin in (tuple, list):
        if isinstance(value, np.ndarray) and value.ndim == 1:
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"{where} must be {_type_name(tp)} (got {_short(value)})")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args:
            if len(value) != len(args):
                raise UsageError(f"{where} must be {_type_name(tp)} (got {_short(value)})")
            return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        return tuple(value)
    if tp is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise UsageError(f"{where} must be a number (got {_short(value)})")
        try:
            return float(value)
        except OverflowError:
            raise UsageError(f"{where} must be a finite number (got an integer of {len(str(value))} digits)") from None
    if tp is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise UsageError(f"{where} must be an integer (got {_short(value)})")
        return int(value)
    if tp is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise UsageError(f"{where} must be true or false (got {_short(value)})")
        return bool(value)
    if tp is str:
        if not isinstance(value, str):
            raise UsageError(f"{where} must be a string (got {_short(value)})")
        return value
    return value


def _short(value, n: int = 60) -> str:
    try:
        s = repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails must not hide the message
        s = f"a {type(value).__name__}"
    return s if len(s) <= n else s[: n - 3] + "..."


def check_fields(cfg) -> None:
    """Check every field of dataclass `cfg` against its type hint; normalise in place.

    Call it first in a frozen config's ``__post_init__``: integers become floats in
    float fields, lists and 1-D arrays become tuples, numpy scalars become Python ones.
    Range checks come after it, in the config's own ``__post_init__``.

    Raises:
      UsageError: ``"<Class>.<field> must be <type> (got <value>)"``.
    """
    hints = typing.get_type_hints(type(cfg))
    name = type(cfg).__name__
    for f in dataclasses.fields(cfg):
        if f.name not in hints:
            continue
        value = getattr(cfg, f.name)
        new = _coerce(hints[f.name], value, f"{name}.{f.name}")
        if new is not value:
            object.__setattr__(cfg, f.name, new)


def load_file(path: str | Path) -> dict:
    """The mapping in a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file.

    Raises:
      UsageError: unreadable file, another suffix, a parse error (with its line), a file
        that does not hold a mapping, or PyYAML missing for a YAML file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CONFIG_SUFFIXES:
        raise UsageError(f"config file {path} must end in {', '.join(CONFIG_SUFFIXES)} (got {path.suffix or 'no suffix'!r})")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise UsageError(f"cannot read config file {path}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise UsageError(f"config file {path} is not UTF-8 text (bad byte at offset {e.start})") from None
    kind = {".toml": "TOML", ".json": "JSON"}.get(suffix, "YAML")
    try:
        if kind == "TOML":
            import tomllib

            data = tomllib.loads(text)
        elif kind == "JSON":
            data = json.loads(text)
        else:
            data = _load_yaml(text, path)
    except UsageError:
        raise
    except (ValueError, TypeError, RecursionError) as e:  # tomllib/json errors are ValueErrors
        raise UsageError(f"config file {path} is not valid {kind}: {_one_line(e)}") from None
    except Exception as e:  # noqa: BLE001 - yaml.YAMLError and its kin, only known once imported
        raise UsageError(f"config file {path} is not valid {kind}: {_one_line(e)}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise UsageError(f"config file {path} must hold a mapping of keys to values (got {type(data).__name__})")
    return data


def _load_yaml(text: str, path: Path):
    try:
        import yaml
    except ImportError:
        raise UsageError(
            f"config file {path} is YAML, which needs PyYAML (pip install pyyaml); or use a .toml or .json file"
        ) from None
    return yaml.safe_load(text)


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())[:300]


def load_config(cls, path: str | Path):
    """Load `cls` from a TOML, YAML or JSON file (`load_file`, then `from_dict`)."""
    return from_dict(cls, load_file(path), where=Path(path).name)


def from_args(cls, args, *, base=None):
    """A command's configuration from parsed arguments: `base` with the fields `args` sets.

    The options `add_config_arguments` generates have no default (``argparse.SUPPRESS``),
    so a field is on `args` only when given on the command line (or, through
    `softforce.cli`, in the ``--config`` file); the others keep `base`'s values.

    Args:
      cls: the config dataclass; its fields share their names with the options' ``dest``.
      args: an `argparse.Namespace`.
      base: the configuration the given fields replace (default ``cls()``; e.g. a preset).

    Raises:
      UsageError: a value of the wrong type or out of its range, naming the field.
    """
    hints = typing.get_type_hints(cls)
    kwargs = {f.name: _coerce(hints.get(f.name), getattr(args, f.name), f"{cls.__name__}.{f.name}")
              for f in dataclasses.fields(cls) if f.init and hasattr(args, f.name)}
    return _construct(cls, kwargs, cls.__name__, base)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "_-" for c in k) else json.dumps(k)


def to_toml(data: dict, comments: dict | None = None) -> str:
    """A flat mapping as TOML text, one ``key = value`` line each, read back by `load_file`.

    TOML has no null: a None value is written as a comment (``# key = none``), so reading
    the text back leaves that key at its default.

    Examples:
      >>> print(to_toml({"kp": [0.001, 0.002], "plant": "axis", "depth_m": None}), end="")
      kp = [0.001, 0.002]
      plant = "axis"
      # depth_m: not set (TOML has no null)
    """
    lines = []
    for k, v in data.items():
        if comments and k in comments:
            lines.append(f"# {comments[k]}")
        if v is None or (isinstance(v, (list, tuple)) and any(x is None for x in v)):
            lines.append(f"# {_toml_key(k)}: not set (TOML has no null)")
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- command-line options

_ENTRY = re.compile(r"(\w+)(?:\s*\([^)]*\))?:\s*(.*)")


def field_docs(cls) -> dict[str, str]:
    """Each field's entry in the ``Attributes:`` section of `cls`'s docstring, on one line.

    Reads Google style (``name: text``, continued on lines indented further); RST literals
    become plain text.

    Examples:
      >>> @dataclasses.dataclass(frozen=True)
      ... class C:
      ...     '''Settings.
      ...
      ...     Attributes:
      ...       rate_hz: sample rate (Hz), 125 in the
      ...         study.
      ...       plant: ``"axis"`` or ``"mjx"``.
      ...
      ...     Examples: none.
      ...     '''
      >>> field_docs(C)
      {'rate_hz': 'sample rate (Hz), 125 in the study.', 'plant': 'axis or mjx.'}
    """
    docs, name, section, indent = {}, None, None, None
    for line in (cls.__doc__ or "").expandtabs().splitlines():
        text, depth = line.strip(), len(line) - len(line.lstrip())
        if section is None:
            section = depth if text == "Attributes:" else None
            continue
        if not text:
            continue
        if depth <= section:
            break
        indent = depth if indent is None else indent
        entry = _ENTRY.fullmatch(text) if depth == indent else None
        if entry:
            name = entry.group(1)
            docs[name] = entry.group(2)
        elif name is not None and depth > indent:
            docs[name] += " " + text
    return {k: _plain(v) for k, v in docs.items()}


def _plain(text: str) -> str:
    text = re.sub(r"``[\"']?(.*?)[\"']?``", r"\1", text)
    return " ".join(re.sub(r"`([^`]*)`", r"\1", text).split())


def add_config_arguments(parser: argparse.ArgumentParser, cls, *, aliases=None, syntax=None, presets=None,
                         title: str | None = None) -> None:
    """Add one option per field of config dataclass `cls`: ``--field-name``, its dest the field's name.

    The option's form comes from the field's annotation: ``int``, ``float``, ``str``; a
    `typing.Literal` (its values are the choices); ``bool`` (``--name`` / ``--no-name``);
    ``X | None`` (the word ``none`` gives None); a tuple (``a,b,c``). Its help is the
    field's entry in the class docstring (`field_docs`) and the default. The options have
    no default of their own (``argparse.SUPPRESS``): a field not given is not on the parsed
    namespace, and `from_args` keeps the config's value. A bad value raises `UsageError`
    naming the field (a plain argparse parser reports it as an invalid value).

    Args:
      parser: an `argparse.ArgumentParser`; the options go into a group of their own.
      cls: the config dataclass.
      aliases: field name -> more option strings for it (a command's shorter names).
      syntax: field name -> ``(parse, text)``, a command's own syntax for a value (sweep's
        ``lo:hi:n``): `parse` takes the text and returns the value or raises `UsageError`;
        `text` describes the syntax in the help.
      presets: ``(field, {name: config})``: the field whose value picks a preset, and the
        presets the other fields default to.
      title: the group's title in the help (default: the class's fields, keys of ``--config``
        and ``config.json``).

    Raises:
      TypeError: a field whose annotation has no command-line form.

    Examples:
      >>> @dataclasses.dataclass(frozen=True)
      ... class C:
      ...     '''Settings.
      ...
      ...     Attributes:
      ...       plant: ``"axis"`` or ``"mjx"``.
      ...       kp: gains (m/s per N).
      ...     '''
      ...     plant: typing.Literal["axis", "mjx"] = "axis"
      ...     kp: tuple[float, ...] = (1e-3,)
      >>> parser = argparse.ArgumentParser()
      >>> add_config_arguments(parser, C, aliases={"kp": ["--gains"]})
      >>> vars(parser.parse_args(["--gains", "1e-3,2e-3"]))
      {'kp': (0.001, 0.002)}
      >>> [a.help for a in parser._actions if a.dest == "plant"]
      ['axis or mjx (default: axis)']
    """
    aliases, syntax = aliases or {}, syntax or {}
    selector, choices = presets or (None, {})
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    default = cls()
    group = parser.add_argument_group(title or f"{cls.__name__} fields (each also a key of --config and of config.json)")
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        where = f"{cls.__name__}.{f.name}"
        kw = _option_form(hints[f.name], where)
        text = docs.get(f.name, "").rstrip(".")
        if f.name in syntax:
            parse, how = syntax[f.name]
            kw.update(type=_named(parse, where), metavar="LIST")
            text += f"; {how}"
        if kw.get("metavar", "").startswith("TEXT") and f.name.endswith(("_dir", "_run")):
            kw["metavar"] = kw["metavar"].replace("TEXT", "DIR")
        if f.name == selector:
            text += f"; picks the preset ({', '.join(choices)}) the other options default to"
        values = {k: getattr(c, f.name) for k, c in choices.items()}
        if kw.get("action") is argparse.BooleanOptionalAction:
            shown = "on" if getattr(default, f.name) else "off"
        elif f.name != selector and len({repr(v) for v in values.values()}) > 1:
            shown = f"the --{selector.replace('_', '-')} preset's: " + ", ".join(f"{k} {_show(v)}" for k, v in values.items())
        else:
            shown = _show(getattr(default, f.name))
        action = group.add_argument("--" + f.name.replace("_", "-"), *aliases.get(f.name, ()), dest=f.name,
                                    default=argparse.SUPPRESS, help=f"{text} (default: {shown})".replace("%", "%%"), **kw)
        action.config_field = where


def _option_form(tp, where: str) -> dict:
    """argparse keywords (type and metavar, choices, or action) of a field of type `tp`."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is bool:
        return {"action": argparse.BooleanOptionalAction}
    if origin is typing.Literal:
        return {"type": _named(_scalar_parser(type(args[0]), where), where), "choices": args}
    if origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
        kw = _option_form(next(a for a in args if a is not type(None)), where)
        if "metavar" not in kw:
            raise TypeError(f"{where}: no command-line form for {tp}")
        inner = kw["type"]
        kw["type"] = _named(lambda text: None if text.strip().lower() == "none" else inner(text), where)
        kw["metavar"] += "|none"
        return kw
    if origin in (tuple, list):
        many = len(args) == 2 and args[1] is Ellipsis
        items = [_scalar_parser(a, where) for a in (args[:1] if many else args)]

        def parse(text: str):
            parts = [p.strip() for p in text.split(",")] if text.strip() else []
            if not many and len(parts) != len(items):
                raise UsageError(f"{where} must be {len(items)} comma-separated values, {_type_name(tp)} (got {text!r})")
            try:
                return tuple((items[0] if many else items[i])(p) for i, p in enumerate(parts))
            except UsageError:
                raise UsageError(f"{where} must be {_type_name(tp)}, comma-separated (got {text!r})") from None

        metavar = "A,B,..." if many else "LO,HI" if len(items) == 2 else ",".join("X" * len(items))
        return {"type": _named(parse, where), "metavar": metavar}
    return {"type": _named(_scalar_parser(tp, where), where), "metavar": {int: "N", float: "X", str: "TEXT"}[tp]}


def _scalar_parser(tp, where: str):
    """str -> a value of type `tp` (int, float, str; a Literal's base type), else `UsageError` naming `where`."""
    if typing.get_origin(tp) is typing.Literal:
        tp = type(typing.get_args(tp)[0])
    if tp is str:
        return str
    if tp not in (int, float):
        raise TypeError(f"{where}: no command-line form for {tp}")

    def parse(text: str):
        try:
            return tp(text)
        except ValueError:
            raise UsageError(f"{where} must be {_type_name(tp)} (got {text!r})") from None

    return parse


def _named(fn, where: str):
    """`fn` named after the field, so that a plain argparse parser's message names it."""
    def parse(text: str):
        return fn(text)

    parse.__name__ = where
    return parse


def _show(v) -> str:
    """A default as the help shows it: lists as ``a,b,c`` (long ones cut: ``a,b,...,z (n values)``)."""
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (tuple, list)):
        if len(v) > 5 and all(isinstance(x, float) for x in v):
            return ",".join(f"{x:.3g}" for x in v[:2]) + f",...,{v[-1]:.3g} ({len(v)} values)"
        return ",".join(_show(x) for x in v) or "empty"
    return str(v)
