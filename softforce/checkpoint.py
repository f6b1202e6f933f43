"""One checkpoint format for every saved pytree: the neural model, a controller, the training state.

A checkpoint is one file, written atomically: a one-line JSON header, a newline, then the
pytree's leaves as msgpack (`flax.serialization.msgpack_serialize`, the encoding of Flax's own
checkpoints; never pickle)::

    {"format": "softforce-checkpoint", "format_version": 2, "softforce_version": "0.1.0",
     "kind": "model", "payload_bytes": 1562, "payload_sha256": "9f2c...",
     "leaves": [{"path": ["kernels", 0], "shape": [3, 32], "dtype": "float32"}, ...],
     "meta": {...}}
    <msgpack: a nested dict of the leaves, keyed by their pytree paths>

``head -1 FILE`` shows the header: what the file holds, which versions wrote it, the caller's
``meta``. Leaves are arrays (any bool, integer or floating dtype), PRNG keys (saved as their key
data, restored as keys of the same implementation) and Python ``bool``/``int``/``float``
(restored as the same Python type, so a gain given as ``1e-3`` comes back as ``1e-3``).

`load` checks everything before it returns: the format and its version, the kind, the
payload's length and SHA-256, and that every leaf has the shape and dtype the header lists.
`Checkpoint.restore` then puts the leaves into a template of the expected structure and refuses a
tree of another structure. Every refusal is one `UsageError` naming the file, its format and
softforce versions and the ones this softforce reads.

Format versions: 1 was the folder of ``.json`` + ``.npz`` files softforce 0.1.0 wrote before
this module (``model.json``/``model.npz``, ``controller.json``/``controller.npz``,
``train_state.npz``); the loaders of `softforce.model` and `softforce.online` recognise those
files and say how to make them again. 2 is this file.

Examples:
  >>> import tempfile, jax.numpy as jnp
  >>> from pathlib import Path
  >>> tree = {"w": jnp.ones((2, 3)), "gain": 1e-3, "layers": (jnp.zeros(3), jnp.arange(2))}
  >>> path = save(Path(tempfile.mkdtemp()) / "demo.ckpt", tree, {"note": "a demo"}, kind="demo")
  >>> ck = load(path, kind="demo")
  >>> ck.meta, ck.header["format_version"], sorted(ck.tree)
  ({'note': 'a demo'}, 2, ['gain', 'layers', 'w'])
  >>> back = ck.restore(tree)                       # the template: structure, shapes, dtypes
  >>> back["gain"], back["layers"][1].tolist()
  (0.001, [0, 1])
  >>> ck.restore({"w": jnp.ones((2, 3))})  # doctest: +ELLIPSIS
  Traceback (most recent call last):
  ...
  softforce.errors.UsageError: demo checkpoint ... holds a tree of another structure: 3 leaves that the expected tree lacks (gain, layers/0, layers/1)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from . import _io
from ._version import __version__
from .errors import UsageError

__all__ = ["FORMAT", "FORMAT_VERSION", "Checkpoint", "save", "load"]

FORMAT = "softforce-checkpoint"
"""The header's ``format``: what marks a file as a softforce checkpoint."""

FORMAT_VERSION = 2
"""Version of the file format `save` writes and `load` reads (1: the .json + .npz files before it)."""

_PY_TYPES = {bool: "python:bool", int: "python:int", float: "python:float"}
_MAX_LISTED = 4


def _versions(header: dict | None) -> str:
    ours = f"this softforce {__version__} reads format_version {FORMAT_VERSION}"
    if header is None:
        return ours
    return (f"format_version {header.get('format_version')!r}, written by softforce "
            f"{header.get('softforce_version')!r}; {ours}")


def _name(path: Path, kind: str, header: dict | None = None) -> str:
    return f"{kind} checkpoint {path} ({_versions(header)})"


def _entry_key(entry):
    """One step of a pytree path as a msgpack map key: a dict key, attribute name or index."""
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            k = getattr(entry, attr)
            if isinstance(k, str) or (isinstance(k, (int, np.integer)) and not isinstance(k, bool)):
                return k if isinstance(k, str) else int(k)
            break
    raise UsageError(f"cannot save a pytree whose path has the step {entry!r}: keys must be strings or integers")


def _show(keys) -> str:
    return "/".join(str(k) for k in keys) or "(root)"


def _spec(x) -> tuple[tuple[int, ...], str]:
    """(shape, dtype name) of a leaf, Python scalars as ``python:TYPE``, PRNG keys as ``key<impl>``."""
    if type(x) in _PY_TYPES:
        return (), _PY_TYPES[type(x)]
    dtype = getattr(x, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return tuple(x.shape), str(dtype)
    a = np.asarray(x)
    return tuple(a.shape), a.dtype.name


def _encode(x, where: str):
    """A leaf as msgpack takes it: Python scalars as they are, keys as their key data, arrays as numpy."""
    if type(x) in _PY_TYPES:
        return x
    dtype = getattr(x, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(x))
    a = np.asarray(x)
    if a.dtype.kind not in "biuf":
        raise UsageError(f"cannot save the leaf {where} of type {type(x).__name__} and dtype {a.dtype}: "
                         f"allowed are arrays of bool, integer or floating dtype, PRNG keys, and Python bool, int, float")
    return a


def save(path: str | os.PathLike, tree, meta: dict | None = None, *, kind: str) -> Path:
    """Write `tree` and `meta` to the checkpoint file `path`, atomically (folders are created).

    Args:
      path: the file to write.
      tree: any pytree of arrays, PRNG keys and Python bool/int/float (None is an empty subtree).
      meta: JSON-ready description stored in the header (``{}`` if None).
      kind: what the file holds (``"model"``, ``"controller"``, ``"train_state"``, ...); `load`
        refuses a file of another kind.

    Returns:
      The file's path.

    Raises:
      UsageError: a leaf that cannot be saved (object, string or complex arrays, a Python int
        beyond 64 bits), a path step that is not a string or integer, or `meta` not JSON-ready.
    """
    path = Path(path)
    nested: dict = {}
    leaves = []
    for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = tuple(_entry_key(e) for e in p)
        if not keys:
            raise UsageError(f"cannot save a bare leaf as a {kind} checkpoint: put it in a dict or dataclass")
        node = nested
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = _encode(leaf, _show(keys))
        shape, dtype = _spec(leaf)
        entry = {"path": list(keys), "shape": list(shape), "dtype": dtype}
        if dtype.startswith("key<"):
            entry["impl"] = str(jax.random.key_impl(leaf))
        leaves.append(entry)
    try:
        payload = serialization.msgpack_serialize(nested, in_place=True)
    except (OverflowError, TypeError, ValueError) as e:
        raise UsageError(f"cannot save {path} as a {kind} checkpoint: {e}") from None
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "softforce_version": __version__,
        "kind": kind,
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
        "leaves": leaves,
        "meta": dict(meta or {}),
    }
    try:
        line = json.dumps(header, default=_io._json_default, ensure_ascii=True)
    except (TypeError, ValueError) as e:
        raise UsageError(f"cannot save {path}: its meta must be JSON-ready ({e})") from None
    _io.atomic_write_bytes(path, line.encode("ascii") + b"\n" + payload)
    return path


@dataclasses.dataclass(frozen=True, eq=False)
class Checkpoint:
    """A checkpoint file read and checked by `load`.

    Attributes:
      path: the file.
      kind: what it holds.
      header: the JSON header (format, versions, leaves, meta).
      meta: the header's ``meta``, as saved.
      leaves: every leaf by its path (a tuple of keys): numpy arrays, PRNG keys, Python scalars.
    """

    path: Path
    kind: str
    header: dict
    meta: dict
    leaves: dict

    @property
    def tree(self) -> dict:
        """The leaves as nested dicts keyed by their path steps (what is there, without a template)."""
        out: dict = {}
        for keys, v in self.leaves.items():
            node = out
            for k in keys[:-1]:
                node = node.setdefault(k, {})
            node[keys[-1]] = v
        return out

    def restore(self, template, at: tuple = ()):
        """The saved (sub)tree, in the structure of `template`.

        Args:
          template: a pytree of the expected structure; its leaves give the expected shapes and
            dtypes (a Python scalar leaf expects the same Python type) and the types of the result
            (a `jax.Array` leaf gives a `jax.Array`, a numpy leaf a numpy array).
          at: the path (keys) of the subtree to restore, () for the whole tree.

        Raises:
          UsageError: the saved tree has other paths, shapes or dtypes than `template` (the message
            names the file, its versions and the first differences).
        """
        at = tuple(at)
        saved = {k[len(at):]: v for k, v in self.leaves.items() if k[:len(at)] == at}
        flat, treedef = jax.tree_util.tree_flatten_with_path(template)
        want = {tuple(_entry_key(e) for e in p): leaf for p, leaf in flat}
        where = f" at {_show(at)}" if at else ""

        def refuse(detail):
            return UsageError(f"{_name(self.path, self.kind, self.header)} holds a tree of another structure{where}: {detail}")

        missing = [k for k in want if k not in saved]
        extra = [k for k in saved if k not in want]
        if missing:
            raise refuse(f"{len(missing)} expected leaves are missing ({_listing(missing)})")
        if extra:
            raise refuse(f"{len(extra)} leaves that the expected tree lacks ({_listing(extra)})")
        out = []
        for keys, ref in want.items():
            got, exp = _spec(saved[keys]), _spec(ref)
            if got != exp:
                raise refuse(f"leaf {_show(keys)} is {exp[1]} of shape {exp[0]} in the expected tree, "
                             f"{got[1]} of shape {got[0]} in the file")
            v = saved[keys]
            out.append(jax.device_put(v) if isinstance(ref, jax.Array) and not isinstance(v, jax.Array) else v)
        return jax.tree_util.tree_unflatten(treedef, out)


def _listing(keys) -> str:
    shown = ", ".join(_show(k) for k in keys[:_MAX_LISTED])
    return shown + (", ..." if len(keys) > _MAX_LISTED else "")


def load(path: str | os.PathLike, *, kind: str, regenerate: str = "") -> Checkpoint:
    """Read and check the checkpoint file `path`; `Checkpoint.restore` gives its tree.

    Args:
      path: the file written by `save`.
      kind: the kind expected (as given to `save`).
      regenerate: how to make the file again, added to the message on a file of an older format.

    Returns:
      A `Checkpoint` whose leaves match its header.

    Raises:
      UsageError: one line naming the file and the versions: a missing or unreadable file, one
        that is not a softforce checkpoint (or is one of the previous .npz format), another
        format version or kind, a truncated or corrupt file (length, checksum, leaves).
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise UsageError(f"{_name(path, kind)} does not exist") from None
    except OSError as e:
        raise UsageError(f"cannot read {_name(path, kind)}: {e.strerror or e}") from None
    if blob.startswith(b"PK\x03\x04"):
        raise UsageError(f"{_name(path, kind)} is an .npz of the previous format (format_version 1), which this "
                         f"softforce no longer reads" + (f"; {regenerate}" if regenerate else ""))
    end = blob.find(b"\n")
    try:
        header = json.loads(blob[:end].decode("utf-8")) if end >= 0 else None
    except (UnicodeDecodeError, ValueError, RecursionError):
        header = None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise UsageError(f"{_name(path, kind)} is not a softforce checkpoint (no JSON header line with "
                         f"\"format\": \"{FORMAT}\"): corrupt, or another kind of file")
    fv = header.get("format_version")
    if isinstance(fv, bool) or not isinstance(fv, int):
        raise UsageError(f"{_name(path, kind, header)} is corrupt: format_version must be an integer")
    if fv > FORMAT_VERSION:
        raise UsageError(f"{_name(path, kind, header)} is of a newer format; upgrade softforce")
    if fv < FORMAT_VERSION:
        raise UsageError(f"{_name(path, kind, header)} is of an older format, which this softforce no longer "
                         f"reads" + (f"; {regenerate}" if regenerate else ""))
    if header.get("kind") != kind:
        raise UsageError(f"{_name(path, kind, header)} holds a {header.get('kind')!r}, not a {kind!r}")

    def corrupt(detail):
        return UsageError(f"{_name(path, kind, header)} is corrupt or truncated: {detail}")

    payload = blob[end + 1:]
    if header.get("payload_bytes") != len(payload):
        raise corrupt(f"{len(payload)} bytes of leaves, the header says {header.get('payload_bytes')!r}")
    if hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise corrupt("the leaves do not match the header's SHA-256")
    meta = header.get("meta")
    specs = header.get("leaves")
    if not isinstance(meta, dict) or not isinstance(specs, list):
        raise corrupt("the header needs a meta object and a list of leaves")
    try:
        nested = serialization.msgpack_restore(payload)
    except Exception as e:  # noqa: BLE001 -- msgpack and numpy raise many types on crafted bytes
        raise corrupt(f"the leaves are not readable msgpack ({type(e).__name__})") from None
    leaves = {}
    for spec in specs:
        keys, v = _read_leaf(nested, spec, corrupt)
        if keys in leaves:
            raise corrupt(f"the header lists the leaf {_show(keys)} twice")
        leaves[keys] = v
    if _count(nested) != len(leaves):
        raise corrupt(f"the leaves hold {_count(nested)} values, the header lists {len(leaves)}")
    return Checkpoint(path=path, kind=kind, header=header, meta=meta, leaves=leaves)


def _count(node) -> int:
    return sum(_count(v) for v in node.values()) if isinstance(node, dict) else 1


def _read_leaf(nested, spec, corrupt):
    """(path keys, value) of one header entry, checked against the payload."""
    ok = isinstance(spec, dict) and isinstance(spec.get("path"), list) and spec["path"]
    ok = ok and isinstance(spec.get("shape"), list) and isinstance(spec.get("dtype"), str)
    ok = ok and all(isinstance(k, (str, int)) and not isinstance(k, bool) for k in spec["path"])
    ok = ok and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in spec["shape"])
    if not ok:
        raise corrupt(f"a leaf entry of the header is malformed ({str(spec)[:80]})")
    keys, shape, dtype = tuple(spec["path"]), tuple(spec["shape"]), spec["dtype"]
    node = nested
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            raise corrupt(f"the leaf {_show(keys)} listed in the header is missing")
        node = node[k]
    v = node
    if dtype in _PY_TYPES.values():
        if _PY_TYPES.get(type(v)) != dtype or shape:
            raise corrupt(f"the leaf {_show(keys)} is not the {dtype} the header lists")
        return keys, v
    if not isinstance(v, np.ndarray):
        raise corrupt(f"the leaf {_show(keys)} is not an array")
    if dtype.startswith("key<"):
        try:
            key = jax.random.wrap_key_data(jnp.asarray(v), impl=str(spec.get("impl")))
        except (KeyError, TypeError, ValueError):
            raise corrupt(f"the leaf {_show(keys)} is not a PRNG key of {dtype}") from None
        if str(key.dtype) != dtype or tuple(key.shape) != shape:
            raise corrupt(f"the PRNG key {_show(keys)} is {key.dtype} of shape {tuple(key.shape)}, the header "
                          f"lists {dtype} of shape {shape}")
        return keys, key
    if v.dtype.name != dtype or v.shape != shape:
        raise corrupt(f"the leaf {_show(keys)} is {v.dtype.name} of shape {v.shape}, the header lists {dtype} of shape {shape}")
    return keys, v
