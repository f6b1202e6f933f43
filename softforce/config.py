"""Frozen dataclass configurations: to and from JSON, with unknown keys refused."""

from __future__ import annotations

import dataclasses
import json
import typing
from pathlib import Path

from .errors import UsageError


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a (nested) dataclass config."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def from_dict(cls, data: dict, *, where: str | None = None):
    """Build dataclass `cls` from `data`, refusing unknown keys and wrong types with one clear message.

    Examples:
      >>> import dataclasses
      >>> @dataclasses.dataclass(frozen=True)
      ... class C:
      ...     kp: float = 1.0
      >>> from_dict(C, {"kp": 2})
      C(kp=2.0)
      >>> from_dict(C, {"kq": 2})
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: unknown key 'kq' in C; allowed keys: kp
    """
    where = where or cls.__name__
    if not isinstance(data, dict):
        raise UsageError(f"{where} must be a mapping of keys to values (got {type(data).__name__})")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise UsageError(f"unknown key {unknown[0]!r} in {where}; allowed keys: {', '.join(fields)}")
    kwargs = {}
    for key, value in data.items():
        kwargs[key] = _coerce(hints.get(key), value, f"{where}.{key}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        if isinstance(e, UsageError):
            raise
        raise UsageError(f"invalid {where}: {e}") from None


def _coerce(tp, value, where):
    if tp is None:
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where=where)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, where)
            except UsageError:
                continue
        raise UsageError(f"{where} has the wrong type (got {value!r}; allowed: {tp})")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise UsageError(f"{where} must be a list (got {value!r})")
        inner = args[0] if args else None
        return tuple(_coerce(inner, v, where) for v in value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"{where} must be a number (got {value!r})")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UsageError(f"{where} must be an integer (got {value!r})")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise UsageError(f"{where} must be true or false (got {value!r})")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise UsageError(f"{where} must be a string (got {value!r})")
        return value
    return value


def load_config(cls, path: str | Path):
    """Load `cls` from a JSON or TOML file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise UsageError(f"cannot read config file {path}: {e.strerror}") from None
    try:
        if path.suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except Exception as e:  # noqa: BLE001 - parse errors of two libraries
        raise UsageError(f"config file {path} is not valid {path.suffix.lstrip('.') or 'JSON'}: {e}") from None
    return from_dict(cls, data, where=path.name)
