"""Atomic output files, output folders (checks, locks, --overwrite) and run manifests.

An output folder is claimed by one run at a time (`OutputLock`); the run's job records what it
is in ``DIR/.softforce-run.json`` (`RUN_FILE`, written by `softforce.jobs.runner.check_run_folder`),
so another command, or the same command with other settings, is refused instead of overwriting
it. ``--overwrite`` (every command with ``--out``; `set_cli_output`) clears the folder's previous
outputs first. `check_output_path` refuses at once an output that cannot be written.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

from .errors import SoftforceError, UsageError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder, then rename.

    The file gets the usual permissions (0666 less the umask), not mkstemp's owner-only 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_files(files: dict) -> None:
    """Write several files so that either all of them are replaced or none is.

    Every file's bytes go to a temporary file next to it first (this is where a full disk or a
    read-only folder fails, before anything is replaced); then the temporary files are renamed,
    in the order given. A log and its sidecar are written this way, so a failed write leaves no
    sidecar without its log.

    Args:
      files: path -> bytes.

    Examples:
      >>> import pathlib, tempfile
      >>> d = pathlib.Path(tempfile.mkdtemp())
      >>> atomic_write_files({d / "a.json": b"{}", d / "a": b"data"})
      >>> sorted(p.name for p in d.iterdir())
      ['a', 'a.json']
    """
    temps = []
    try:
        for path, data in files.items():
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            temps.append((_write_temp(path, data), path))
        for tmp, path in temps:
            os.replace(tmp, path)
    finally:
        for tmp, _ in temps:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def _write_temp(path: Path, data: bytes) -> str:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return tmp


def atomic_write_npz(path: str | os.PathLike, arrays: dict, *, compressed: bool = False) -> None:
    """Atomically write numpy `arrays` as an ``.npz`` (``np.savez``, or ``np.savez_compressed``)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write a UTF-8 text file."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    """Atomically write `obj` as indented JSON."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


@contextlib.contextmanager
def atomic_savefig(path: str | os.PathLike):
    """Yield a temporary PNG path; rename it to `path` when the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


RUN_FILE = ".softforce-run.json"
"""The claim a run leaves in its output folder (`softforce.jobs.runner.check_run_folder` writes it):
``what`` run it is, its ``inputs``, its ``documents`` (``config.json``, ...) and the ``foreign``
entries the folder held before the run claimed it (which ``--overwrite`` leaves alone)."""
LOCK_FILE = ".softforce.lock"
_TRASH_PREFIX = ".softforce-trash-"
_CLI_OUTPUT: dict | None = None


def set_cli_output(out, *, overwrite: bool = False, kind: str = "folder") -> None:
    """Record the command line's ``--out`` and ``--overwrite`` (`softforce.cli.main` calls it first).

    The output is checked at once (`check_output_path`), before the command does any work. The
    `OutputLock` of that folder then clears its previous outputs when `overwrite` is set; a
    folder the command makes inside it (``reproduce``'s ``train/``) is not cleared again.

    Args:
      out: the ``--out`` value, or None to forget it (after the command).
      overwrite: ``--overwrite`` was given.
      kind: ``"folder"`` (``--out DIR``) or ``"file"`` (``--out FILE``, render's clip).
    """
    global _CLI_OUTPUT
    if out is None:
        _CLI_OUTPUT = None
        return
    check_output_path(out, kind=kind)
    _CLI_OUTPUT = {"out": Path(out).absolute(), "overwrite": bool(overwrite), "kind": kind}


def cli_overwrite(out) -> bool:
    """Whether the command line asked for ``--overwrite`` of `out` (its own ``--out``, nothing inside it)."""
    return bool(_CLI_OUTPUT and _CLI_OUTPUT["overwrite"] and Path(out).absolute() == _CLI_OUTPUT["out"])


def check_output_path(out, *, kind: str = "folder") -> Path:
    """Refuse at once an output that cannot be written: one line naming it and what to do.

    A folder (``kind="folder"``) must not be an existing file, and it, or the nearest folder above
    it that exists, must take a new file (tried, so a read-only file system or a folder without
    write permission is found whoever runs it). A file (``kind="file"``) must not be an existing
    folder, and its folder must take a new file.

    Raises:
      UsageError: naming `out` and why.

    Examples:
      >>> import pathlib, tempfile
      >>> d = pathlib.Path(tempfile.mkdtemp())
      >>> check_output_path(d / "new" / "run").name
      'run'
      >>> _ = (d / "f").write_text("x")
      >>> check_output_path(d / "f")  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: --out .../f exists and is not a folder; choose a folder (it is created if missing)
    """
    out = Path(out)
    if kind == "folder" and out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a folder; choose a folder (it is created if missing)")
    if kind == "file" and out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the name of a file to write (in it, or elsewhere)")
    probe = out if kind == "folder" else out.parent
    probe = probe if str(probe) else Path(".")
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise UsageError(f"--out {out}: {probe} is a file, not a folder; choose another --out")
    try:
        fd, tmp = tempfile.mkstemp(dir=probe, prefix=".softforce-probe-")
    except OSError as e:
        why = {errno.EROFS: "is on a read-only file system", errno.EACCES: "is not writable (permission denied)",
               errno.EPERM: "is not writable (permission denied)", errno.ENOSPC: "is on a full disk"}.get(
            e.errno, f"cannot be written ({e.strerror or e})")
        raise UsageError(f"--out {out}: {probe} {why}; choose another --out") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)
    return out


def read_run_file(out) -> dict | None:
    """The claim `RUN_FILE` in folder `out`: a dict, None when there is none, ``{"damaged": ...}`` when unreadable."""
    path = Path(out) / RUN_FILE
    try:
        claim = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        return {"damaged": f"{type(e).__name__}: {e}"}
    return claim if isinstance(claim, dict) else {"damaged": f"a JSON {type(claim).__name__}, not an object"}


def folder_entries(out) -> set[str]:
    """The names in folder `out` but the lock and the hidden files of a clearing or a probe (empty if no folder)."""
    try:
        names = os.listdir(out)
    except FileNotFoundError:
        return set()
    return {n for n in names if n != LOCK_FILE and not n.startswith((_TRASH_PREFIX, ".softforce-probe-"))}


def _softforce_manifest(out: Path) -> bool:
    try:
        m = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(m, dict) and isinstance(m.get("versions"), dict) and "softforce" in m["versions"]


def legacy_command(out) -> str | None:
    """The other command whose run an unclaimed folder of an earlier softforce version holds, or None.

    Known only when both that run and this one came from the command line: its ``manifest.json``
    names ``softforce COMMAND`` and the command running now (`set_command_line`) is another.
    """
    if not _COMMAND_LINE or len(_COMMAND_LINE) < 2 or (Path(out) / RUN_FILE).exists():
        return None
    try:
        m = json.loads((Path(out) / "manifest.json").read_text(encoding="utf-8"))
        line = m["command_line"]
        if m["versions"]["softforce"] and line[0] == "softforce" and line[1] != _COMMAND_LINE[1]:
            return str(line[1])
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, KeyError, IndexError, TypeError):
        pass
    return None


def foreign_entries(out, documents=()) -> list[str]:
    """The entries of folder `out` that no softforce run wrote, recorded when a run first claims it.

    All but `documents` and ``manifest.json``; none in a folder of an earlier softforce version
    (a softforce ``manifest.json`` there: everything in it is that run's).
    """
    if _softforce_manifest(Path(out)):
        return []
    return sorted(folder_entries(out) - set(documents) - {"manifest.json"})


def _inputs_named(keep) -> list[Path]:
    """Existing paths this run reads: `keep`, and those named on the command line (`set_command_line`)."""
    paths = [Path(p) for p in keep]
    for tok in (_COMMAND_LINE or [])[2:]:  # after "softforce COMMAND"
        tok = str(tok).split("=", 1)[-1]
        if tok and not tok.startswith("-") and len(tok) < 4096:
            paths.append(Path(tok))
    out = []
    for p in paths:
        with contextlib.suppress(OSError, ValueError):
            if p.exists():
                out.append(p.resolve())
    return out


def clear_run_folder(out, *, keep=()) -> list[str]:
    """Remove the previous outputs of the softforce run in folder `out` (what ``--overwrite`` does).

    Removed: every entry but those the folder held before that run claimed it (`RUN_FILE`'s
    ``foreign``); a folder of an earlier softforce version (a ``manifest.json`` of softforce, no
    `RUN_FILE`) loses all its entries. Nothing is removed from a folder that holds no softforce
    run. The entries are first moved into one hidden folder inside `out`, the claim last (a run
    stopped meanwhile leaves a folder still claimed by the previous run, refused until cleared
    again), and that folder is then deleted.

    Args:
      out: the output folder.
      keep: paths this run reads (besides those named on the command line): an entry that is,
        or holds, one of them is not removed, and the clearing is refused.

    Returns:
      The names removed.

    Raises:
      UsageError: an input of this run lies in what would be removed.
    """
    out = Path(out)
    claim = read_run_file(out)
    entries = folder_entries(out)
    if claim is None and not _softforce_manifest(out):
        return []
    foreign = set(claim.get("foreign", [])) if claim and isinstance(claim.get("foreign"), list) else set()
    names = sorted(entries - foreign - {RUN_FILE}) + ([RUN_FILE] if RUN_FILE in entries else [])
    root = out.resolve()
    for p in _inputs_named(keep):
        for name in names:
            entry = root / name
            if p == entry or entry in p.parents:
                raise UsageError(f"--overwrite would remove {out / name}, which this command reads; move it out of {out} "
                                 f"or choose another --out")
    if not names:
        return []
    trash = out / f"{_TRASH_PREFIX}{uuid.uuid4().hex[:12]}"
    trash.mkdir()
    for name in names:
        os.rename(out / name, trash / name)
    shutil.rmtree(trash, ignore_errors=True)
    return names


class OutputLock:
    """Claim an output folder: check it, lock it, clear it on ``--overwrite``, undo an empty claim on failure.

    On entry: the folder is checked (`check_output_path`; a file or a read-only place is refused
    before any work), created if missing, and locked: an exclusive lock on ``DIR/.softforce.lock``
    (`filelock.FileLock`, ``flock`` on Linux and macOS: the operating system drops it when its
    process ends, however that happens, so the lock of a killed run is simply taken; the holder
    writes its pid into the file, for the message another run gets). Then, with `overwrite`, the
    previous run's outputs are removed (`clear_run_folder`).

    On exit the lock is released and its file removed. When the block failed (an exception,
    Ctrl-C) before writing anything but the run's bookkeeping (`RUN_FILE`, ``manifest.json`` and
    the documents the claim names) into a folder no run had claimed, that bookkeeping is removed
    again, and the folder too when this lock made it: a command that fails on its input leaves
    nothing behind. A run that did work (chunks, a training state) keeps its folder, to resume.

    Args:
      out_dir: the folder.
      overwrite: clear the previous run's outputs first; None: as the command line said for
        its own ``--out`` (`set_cli_output`).
      keep: paths the run reads, never removed by `overwrite` (see `clear_run_folder`).

    Raises:
      UsageError: on entry, the folder cannot be written, or `overwrite` would remove an input.
      SoftforceError: on entry, when another process holds the folder (the message names its pid).

    Examples:
      >>> import tempfile
      >>> out = tempfile.mkdtemp()
      >>> with OutputLock(out):
      ...     OutputLock(out).__enter__()  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.SoftforceError: output folder ... is in use by another softforce run (pid ...); wait for it or choose another --out
    """

    def __init__(self, out_dir: str | os.PathLike, *, overwrite: bool | None = None, keep=()):
        import filelock

        self.dir = Path(out_dir)
        self.path = self.dir / LOCK_FILE
        self.overwrite = cli_overwrite(out_dir) if overwrite is None else bool(overwrite)
        self.keep = tuple(keep)
        self.cleared: list[str] = []
        self._lock = filelock.FileLock(self.path, on_acquired=_write_pid)

    def __enter__(self):
        import filelock

        check_output_path(self.dir)
        self._created = not self.dir.exists()
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UsageError(f"--out {self.dir} cannot be made ({e.strerror or e}); choose another --out") from None
        try:
            self._lock.acquire(blocking=False)
        except filelock.Timeout:
            pid = _read_pid(self.path)
            raise SoftforceError(
                f"output folder {self.path.parent} is in use by another softforce run (pid {pid or 'unknown'}); "
                f"wait for it or choose another --out"
            ) from None
        except OSError as e:
            raise SoftforceError(f"could not lock output folder {self.path.parent}: {e.strerror or e}") from None
        try:
            for stale in self.dir.glob(f"{_TRASH_PREFIX}*"):  # left by a clearing that was stopped
                shutil.rmtree(stale, ignore_errors=True)
            if self.overwrite:
                self.cleared = clear_run_folder(self.dir, keep=self.keep)
            self._before = folder_entries(self.dir)
            self._claimed_before = RUN_FILE in self._before
        except BaseException:
            self._release()
            raise
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None and not self._claimed_before:
                self._undo_claim()
        finally:
            self._release()
            if self._created and exc_type is not None:
                with contextlib.suppress(OSError):
                    self.dir.rmdir()  # only when empty
        return False

    def _undo_claim(self) -> None:
        new = folder_entries(self.dir) - self._before
        claim = read_run_file(self.dir) or {}
        documents = claim.get("documents") if isinstance(claim.get("documents"), list) else []
        bookkeeping = {RUN_FILE, "manifest.json", *map(str, documents)}
        if new and new <= bookkeeping:
            for name in new:
                with contextlib.suppress(OSError):
                    os.unlink(self.dir / name)

    def _release(self) -> None:
        if self._lock.is_locked:
            # Unlinked while still held: a run that opened the old file meanwhile finds it unlinked (filelock
            # checks) and does not take it.
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
            self._lock.release()


def _write_pid(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)


def _read_pid(path: Path):
    try:
        return int(path.read_text().strip() or "0") or None
    except (OSError, ValueError):
        return None


def versions() -> dict:
    """Versions of softforce and the libraries whose numbers matter for reproducibility."""
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for name in ["softforce", "jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "numpy", "scipy"]:
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


_COMMAND_LINE: list[str] | None = None


def set_command_line(argv) -> None:
    """Record the command line of this run for `write_manifest` (`softforce.cli.main` calls it).

    Without it the manifest holds ``sys.argv``, which is not the command when
    `softforce.cli.main` is called with its own argument list (tests, notebooks).
    """
    global _COMMAND_LINE
    _COMMAND_LINE = None if argv is None else [str(a) for a in argv]


def write_manifest(out_dir: str | os.PathLike, config: dict, *, seed=None, name: str = "manifest.json") -> None:
    """Write the configuration, seed, versions and command line of a run next to its outputs.

    Args:
      out_dir: the run's output folder.
      config: the run's full configuration (JSON-ready).
      seed: its master seed (None for a command that draws no random numbers).
      name: file name in `out_dir`.
    """
    import jax

    atomic_write_json(
        Path(out_dir) / name,
        {
            "config": config,
            "seed": seed,
            "versions": versions(),
            "command_line": list(sys.argv) if _COMMAND_LINE is None else _COMMAND_LINE,
            "cwd": os.getcwd(),
            "devices": [str(d) for d in jax.devices()],
            "created_unix_s": time.time(),
        },
    )
