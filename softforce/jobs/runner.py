"""The one chunked, resumable runner of the jobs, and the named stages of a multi-step job.

A long job (a sweep, a robustness study) is a table of rows cut into chunks (`ChunkPlan`);
`run_chunks` calls the job's jitted chunk function on each chunk still to do and saves its
metrics atomically as ``DIR/chunks/<prefix>_<i:05d>.npz``. A rerun with the same
configuration skips the chunks on disk (a missing, damaged or truncated one is computed
again), so an interrupted job resumes where it stopped; `check_run_folder`, called first,
refuses a folder that holds another run's configuration. When every chunk is there,
`assemble` concatenates them and `write_csv` writes the job's tidy table.

`Stages` is the same idea for a job made of named steps (`softforce.jobs.reproduce`, the
actor-critic training of `softforce.jobs.robustness`): one ``DIR/stages/<name>.json`` (or
``.npz``) per finished stage; a damaged one is reported in one line and done again. Given a
`Writer`, the stage records are written by its background thread after the plots handed to it
before them, so a job draws one stage's plots while its next stage computes.

With several JAX processes (``jax.distributed``), every process computes its share of each
chunk, process 0 decides which chunks are left and is the only one that writes.

Examples:
  >>> import pathlib, tempfile
  >>> import numpy as np
  >>> out = pathlib.Path(tempfile.mkdtemp())
  >>> plan = ChunkPlan.fixed(n_rows=5, chunk_rows=2)
  >>> plan.n_chunks, [plan.bounds(i) for i in range(plan.n_chunks)]
  (3, [(0, 2), (2, 4), (4, 5)])
  >>> table = {"x": np.arange(5.0)}
  >>> square = lambda prefix, rows: {"y": rows["x"] ** 2}  # the job's (jitted) chunk function
  >>> run_chunks(out, plan, table, square, keys=("y",), progress=False)
  {'chunks': 3, 'computed_chunks': 3, 'skipped_chunks': 0}
  >>> run_chunks(out, plan, table, square, keys=("y",), progress=False)  # a rerun resumes: nothing left
  {'chunks': 3, 'computed_chunks': 0, 'skipped_chunks': 3}
  >>> assemble(out, plan, keys=("y",), what="the example")["y"].tolist()
  [0.0, 1.0, 4.0, 9.0, 16.0]
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import threading
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from .._io import (
    RUN_FILE,
    _json_default,
    atomic_write_json,
    atomic_write_npz,
    atomic_write_text,
    foreign_entries,
    legacy_command,
    read_run_file,
)
from .._version import __version__
from ..errors import UsageError
from ..plants.base import STATUS_PROTECTIVE_STOP, describe_status

__all__ = [
    "ChunkPlan",
    "Stages",
    "Writer",
    "assemble",
    "check_run_folder",
    "check_run_file",
    "file_digest",
    "format_cell",
    "load_chunk",
    "read_results",
    "run_chunks",
    "save_chunk",
    "status_text",
    "write_csv",
]


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    """How a table of rows is cut into chunks, and where each chunk is saved.

    Attributes:
      n_rows: rows of the table (>= 0).
      chunk_rows: rows per chunk (>= 1); the last chunk may have fewer.
      call_rows: rows of every call of the chunk function (>= ``chunk_rows``): a short chunk is
        padded to it by repeating its first row, so every call has one shape (one compilation).
      prefix: file-name prefix of the chunks (``chunks/<prefix>_00000.npz``).

    Examples:
      >>> ChunkPlan.fixed(10, 3, multiple=4).call_rows   # 3 rows padded for 4 devices
      4
      >>> p = ChunkPlan.equal(10, most_rows=4)            # equal chunks of at most 4 rows
      >>> p.n_chunks, p.chunk_rows, p.bounds(2)
      (3, 4, (8, 10))
    """

    n_rows: int
    chunk_rows: int
    call_rows: int | None = None
    prefix: str = "chunk"

    def __post_init__(self):
        if self.n_rows < 0 or self.chunk_rows < 1:
            raise UsageError(f"a chunk plan needs n_rows >= 0 and chunk_rows >= 1 (got {self.n_rows}, {self.chunk_rows})")
        if self.call_rows is None:
            object.__setattr__(self, "call_rows", self.chunk_rows)
        elif self.call_rows < self.chunk_rows:
            raise UsageError(f"call_rows ({self.call_rows}) must be >= chunk_rows ({self.chunk_rows})")

    @classmethod
    def fixed(cls, n_rows: int, chunk_rows: int, *, multiple: int = 1, prefix: str = "chunk") -> ChunkPlan:
        """Chunks of `chunk_rows` rows, each call padded to a multiple of `multiple` (the devices)."""
        return cls(n_rows, chunk_rows, math.ceil(chunk_rows / multiple) * multiple, prefix)

    @classmethod
    def equal(cls, n_rows: int, most_rows: int, *, prefix: str = "chunk") -> ChunkPlan:
        """The fewest chunks of at most `most_rows` rows, all of one size (but the last)."""
        n_chunks = max(1, math.ceil(n_rows / most_rows))
        return cls(n_rows, max(1, math.ceil(n_rows / n_chunks)), None, prefix)

    def with_prefix(self, prefix: str) -> ChunkPlan:
        """The same cut, saved under another prefix (one plan per controller, say)."""
        return dataclasses.replace(self, prefix=prefix)

    @property
    def n_chunks(self) -> int:
        """Number of chunks."""
        return math.ceil(self.n_rows / self.chunk_rows)

    def bounds(self, i: int) -> tuple[int, int]:
        """Rows ``[lo, hi)`` of chunk `i`."""
        lo = i * self.chunk_rows
        return lo, min(lo + self.chunk_rows, self.n_rows)

    def size(self, i: int) -> int:
        """Rows of chunk `i`."""
        lo, hi = self.bounds(i)
        return hi - lo

    def rows(self, table: dict[str, np.ndarray], i: int) -> tuple[dict[str, np.ndarray], int]:
        """Chunk `i` of `table` (columns of `n_rows`), padded to `call_rows`; and its true row count."""
        lo, hi = self.bounds(i)
        rows = {k: np.asarray(v)[lo:hi] for k, v in table.items()}
        n = hi - lo
        if n < self.call_rows:
            rows = {k: np.concatenate([v, np.repeat(v[:1], self.call_rows - n, axis=0)]) for k, v in rows.items()}
        return rows, n

    def path(self, out: str | os.PathLike, i: int) -> Path:
        """Where chunk `i` is saved under the output folder `out`."""
        return Path(out) / "chunks" / f"{self.prefix}_{i:05d}.npz"


def _json_ready(obj):
    return json.loads(json.dumps(obj, default=_json_default))


_HOW = "use another --out, or --overwrite to replace it"


def check_run_folder(out: str | os.PathLike, documents: dict[str, object], *, what: str,
                     resume_with: str = "the same options", write: bool = True, inputs: dict | None = None,
                     compatible: Callable[[str, object, object], bool] | None = None) -> None:
    """Refuse a folder that holds another run; else claim it and write the run's configuration files.

    The one check of every command that writes an output folder, called under its
    `softforce._io.OutputLock` before any work. The folder's claim (`softforce._io.RUN_FILE`)
    says what run it holds: a run of another kind (`what`), of other `inputs`, or whose
    `documents` differ is refused with one line naming the folder, the file that differs and
    the ways out: another ``--out``, the same options (to resume an unfinished run), or
    ``--overwrite`` (which clears the folder first, in `softforce._io.OutputLock`). The same run
    passes: an unfinished one resumes, a finished one is done again in place. A folder of an
    earlier softforce version (no claim) is compared by its documents alone.

    Args:
      out: the output folder.
      documents: file name -> JSON-ready object (``{"config.json": to_dict(cfg)}``); a file that
        exists must hold that object (or one `compatible` with it), one that does not is written.
      what: the run, for the messages and the claim (``"a sweep"``); runs of the same `what` are
        of one command.
      resume_with: what resumes it, for the message.
      write: write the claim and the documents (False on the processes that do not write).
      inputs: JSON-ready identity of what the run reads (content digests of its logs, say; see
        `file_digest`), kept in the claim; another run's inputs are refused.
      compatible: ``compatible(name, old, new)``: whether the document `name` on disk (`old`)
        may be continued as `new` (training to more epochs, say); default: equal. A ``cell.json``
        that differs only in its notes (`CELL_NOTES`) is the same run. A compatible but different
        document is rewritten.

    Raises:
      UsageError: the folder holds another run (or an unreadable claim or document): one line.

    Examples:
      >>> import pathlib, tempfile
      >>> out = pathlib.Path(tempfile.mkdtemp())
      >>> check_run_folder(out, {"config.json": {"seed": 0}}, what="a sweep")
      >>> check_run_folder(out, {"config.json": {"seed": 0}}, what="a sweep")   # the same run: resumes
      >>> check_run_folder(out, {"config.json": {"seed": 1}}, what="a sweep")  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: ... holds a sweep with other settings (.../config.json); use another --out, the same options to resume, or --overwrite to replace it
      >>> check_run_folder(out, {"config.json": {"epochs": 3}}, what="a training run")  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: ... holds a sweep (.../.softforce-run.json), not a training run; use another --out, or --overwrite to replace it
    """
    out = Path(out)
    claim = read_run_file(out)
    run_file = out / RUN_FILE
    if claim is not None:
        if "damaged" in claim:
            raise UsageError(f"{out}: its claim {run_file} is damaged ({claim['damaged']}); {_HOW}")
        if claim.get("what") != what:
            raise UsageError(f"{out} holds {claim.get('what') or 'another softforce run'} ({run_file}), not {what}; {_HOW}")
        if inputs is not None and claim.get("inputs") != _json_ready(inputs):
            old, new = claim.get("inputs") or {}, _json_ready(inputs)
            keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k)) if isinstance(old, dict) else []
            raise UsageError(f"{out} holds {what} of other inputs ({', '.join(keys) or 'inputs'} differ; {run_file}); "
                             f"use another --out, the same inputs to resume, or --overwrite to replace it")
    elif write:
        other = legacy_command(out)
        if other:
            raise UsageError(f"{out} holds a run of softforce {other} (its manifest.json), not {what}; {_HOW}")
    compatible = compatible or (lambda name, old, new: old == new)
    same_run = lambda name, old, new: compatible(name, old, new) or _same_cell_but_notes(name, old, new)  # noqa: E731
    rewrite = []
    for name, obj in documents.items():
        path = out / name
        if not path.exists():
            continue
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
            raise UsageError(f"{out} holds {what} whose {path} is unreadable ({type(e).__name__}); {_HOW}") from None
        new = _json_ready(obj)
        if not same_run(name, old, new):
            raise UsageError(f"{out} holds {what} with other settings ({path}); use another --out, {resume_with} to resume, "
                             f"or --overwrite to replace it")
        if old != new:
            rewrite.append(name)
    if not write:
        return
    if claim is None:
        foreign = foreign_entries(out, documents)
    else:
        foreign = claim.get("foreign", [])
    atomic_write_json(run_file, {"what": what, "inputs": None if inputs is None else _json_ready(inputs),
                                 "documents": list(documents), "foreign": foreign, "softforce_version": __version__})
    for name, obj in documents.items():
        if name in rewrite or not (out / name).exists():
            atomic_write_json(out / name, obj)


CELL_NOTES = ("description", "sources")
"""The fields of a ``cell.json`` that describe the cell rather than make it: another text there is the same run."""


def _same_cell_but_notes(name: str, old, new) -> bool:
    """Whether `old` and `new` are one ``cell.json`` but for its notes (`CELL_NOTES`): the same simulated cell, whose
    file a newer softforce describes in other words. The folder's copy is rewritten with the new text."""
    if name != "cell.json" or not isinstance(old, dict) or not isinstance(new, dict):
        return False
    return {k: v for k, v in old.items() if k not in CELL_NOTES} == {k: v for k, v in new.items() if k not in CELL_NOTES}


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes, or of a folder's files (names and bytes, sorted): an input's identity.

    Examples:
      >>> import pathlib, tempfile
      >>> p = pathlib.Path(tempfile.mkdtemp()) / "log.csv"
      >>> _ = p.write_text("t,z\\n")
      >>> file_digest(p)[:12]
      'f58494aadff5'
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(f.relative_to(path)).encode() + b"\0")
            h.update(hashlib.sha256(f.read_bytes()).digest())
        return h.hexdigest()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise UsageError(f"cannot read {path}: {e.strerror or e}") from None
    return h.hexdigest()


def save_chunk(path: str | os.PathLike, metrics: dict[str, np.ndarray]) -> None:
    """Write one chunk's metrics atomically (the one place chunks are saved; tests interrupt here)."""
    atomic_write_npz(path, metrics)


def load_chunk(path: str | os.PathLike, keys: Sequence[str], n_rows: int) -> dict[str, np.ndarray] | None:
    """A saved chunk's `keys`, or None when it is missing, damaged, or not `n_rows` long.

    Examples:
      >>> import pathlib, tempfile
      >>> p = pathlib.Path(tempfile.mkdtemp()) / "c.npz"
      >>> save_chunk(p, {"mse": np.ones(3)})
      >>> load_chunk(p, ("mse",), 3)["mse"].tolist(), load_chunk(p, ("mse",), 4), load_chunk(p, ("x",), 3)
      ([1.0, 1.0, 1.0], None, None)
    """
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in keys}
    except Exception:  # noqa: BLE001 - a missing or damaged chunk is recomputed
        return None
    return data if all(len(v) == n_rows for v in data.values()) else None


def _broadcast_from_process_0(x: np.ndarray) -> np.ndarray:
    import jax

    if jax.process_count() == 1:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(x))


def run_chunks(
    out: str | os.PathLike,
    plans: ChunkPlan | Sequence[ChunkPlan],
    table: dict[str, np.ndarray],
    compute: Callable[[str, dict[str, np.ndarray]], dict],
    *,
    keys: Sequence[str],
    progress: bool = True,
    desc: str = "chunks",
    log: Callable[[str], object] = print,
) -> dict:
    """Compute and save every chunk of `plans` not already on disk.

    Args:
      out: the output folder (chunks go to ``out/chunks/``).
      plans: one `ChunkPlan`, or several over the same table (one per controller, each its
        own prefix); chunks run plan by plan.
      table: the rows, columns of ``n_rows`` (the plans' ``n_rows``).
      compute: ``compute(prefix, rows) -> metrics``: ``rows`` one chunk padded to ``call_rows``;
        ``metrics`` a dict of arrays with the rows first (at least the chunk's rows; the
        padding is cut off here). Called only for the chunks left, so the caller may build
        (and compile) its function on the first call.
      keys: the metrics a saved chunk must hold to count as done.
      progress: a tqdm bar over the chunks.
      desc: the bar's label.
      log: where the one-line ``resuming: ...`` message goes.

    Returns:
      ``{"chunks", "computed_chunks", "skipped_chunks"}``.
    """
    import jax

    from .progress import bar as progress_bar

    plans = [plans] if isinstance(plans, ChunkPlan) else list(plans)
    jobs = [(p, i) for p in plans for i in range(p.n_chunks)]
    todo = np.asarray([load_chunk(p.path(out, i), keys, p.size(i)) is None for p, i in jobs], bool)
    todo = _broadcast_from_process_0(todo)
    done = int((~todo).sum())
    if todo.any() and done:
        log(f"resuming: {done} of {len(jobs)} chunks done earlier")
    writer = jax.process_index() == 0
    bar = progress_bar(total=len(jobs), desc=desc, unit="chunk", initial=done, enabled=progress and writer)
    for j in np.flatnonzero(todo):
        plan, i = jobs[int(j)]
        rows, n = plan.rows(table, i)
        metrics = {k: np.asarray(v)[:n] for k, v in compute(plan.prefix, rows).items()}
        if writer:
            save_chunk(plan.path(out, i), metrics)
        bar.update(1)
    bar.close()
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("softforce chunks written")
    return {"chunks": len(jobs), "computed_chunks": int(todo.sum()), "skipped_chunks": done}


def assemble(out: str | os.PathLike, plan: ChunkPlan, *, keys: Sequence[str], what: str) -> dict[str, np.ndarray]:
    """Every chunk of `plan` concatenated: ``{key: (n_rows, ...)}``.

    Raises:
      UsageError: a chunk is missing or damaged (names it and `what` it belongs to).
    """
    parts = []
    for i in range(plan.n_chunks):
        data = load_chunk(plan.path(out, i), keys, plan.size(i))
        if data is None:
            raise UsageError(f"chunk {i} of {what} in {out} is missing or damaged; run again to recompute it")
        parts.append(data)
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def status_text(status: int) -> str:
    """A rollout's status bits in words (the CSVs' ``status_text``): ``"ok"`` for 0.

    Examples:
      >>> status_text(0), status_text(STATUS_PROTECTIVE_STOP)
      ('ok', 'protective stop (force limit exceeded)')
    """
    status = int(status)
    text = describe_status(status & ~STATUS_PROTECTIVE_STOP) if status & ~STATUS_PROTECTIVE_STOP else ""
    if status & STATUS_PROTECTIVE_STOP:
        text = "; ".join(t for t in (text, "protective stop (force limit exceeded)") if t)
    return text or "ok"


def format_cell(v) -> str:
    """A CSV cell: floats in full (``repr``), non-finite floats empty, the rest as ``str``.

    Examples:
      >>> format_cell(0.1), format_cell(float("nan")), format_cell(3), format_cell("")
      ('0.1', '', '3', '')
    """
    if isinstance(v, (float, np.floating)):
        return "" if not np.isfinite(v) else repr(float(v))
    return str(v)


def write_csv(path: str | os.PathLike, header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """Write a tidy CSV atomically, every cell through `format_cell`."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([format_cell(v) for v in row])
    atomic_write_text(path, buf.getvalue())


def read_results(path) -> dict[str, np.ndarray]:
    """Read a job's ``results.csv`` back into columns (numbers as float; empty cells NaN; text as str).

    Examples:
      >>> import tempfile, pathlib
      >>> p = pathlib.Path(tempfile.mkdtemp()) / "r.csv"
      >>> _ = p.write_text("index,reference,mse\\n0,step/old,0.5\\n")
      >>> cols = read_results(p)
      >>> cols["reference"].tolist(), cols["mse"].tolist()
      (['step/old'], [0.5])
    """
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {}
    for k in rows[0] if rows else []:
        vals = [r[k] for r in rows]
        try:
            cols[k] = np.asarray([float(v) if v != "" else np.nan for v in vals])
        except ValueError:
            cols[k] = np.asarray(vals)
    return cols


class Writer:
    """A job's plots and stage records, written one at a time, in the order given, by a background thread.

    Drawing a PNG is 0.2-1 s of Python (matplotlib); while a stage runs its XLA programs the interpreter
    is free (XLA releases it), so a job that hands its plots to a `Writer` draws them while its next stage
    computes. A stage record submitted after its stage's plots (`Stages` with a writer) reaches the disk
    only once they have: a run stopped before then does that stage again on its rerun. After a task
    fails, the tasks queued behind it are skipped, and the failure is raised again by every later
    `submit`, by `wait` and on leaving the ``with``, which waits for every task (also when the block
    raised: nothing is left half-written; an interrupt while waiting cancels what has not started).

    Args:
      background: False runs each task at once in the caller's thread (the same files, in the same order).

    Examples:
      >>> done = []
      >>> with Writer() as writer:
      ...     writer.submit(done.append, "plot")
      ...     writer.submit(done.append, "record")
      >>> done
      ['plot', 'record']
    """

    def __init__(self, *, background: bool = True):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="softforce-writer") if background else None
        self._futures: list[Future] = []
        self._lock = threading.Lock()
        self._error: BaseException | None = None

    @property
    def failed(self) -> bool:
        """Whether a task failed (everything queued after it is skipped)."""
        return self._error is not None

    def submit(self, fn: Callable, *args, **kwargs) -> None:
        """Queue ``fn(*args, **kwargs)`` after the tasks before it; raises an earlier task's failure first."""
        self._raise_failed()
        if self._pool is None:
            self._run(fn, args, kwargs)
            return
        with self._lock:
            self._futures = [f for f in self._futures if not f.done()]
            self._futures.append(self._pool.submit(self._run, fn, args, kwargs))

    def _run(self, fn, args, kwargs) -> None:
        if self._error is not None:
            return  # after a failure nothing more is written: a later stage's record would claim what is not there
        try:
            fn(*args, **kwargs)
        except BaseException as e:
            self._error = e
            raise

    def _raise_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def wait(self) -> None:
        """Block until every queued task has run; raises the first failure (every time it is asked)."""
        with self._lock:
            futures, self._futures = self._futures, []
        for i, f in enumerate(futures):
            try:
                f.result()
            except (KeyboardInterrupt, SystemExit):
                for g in futures[i + 1:]:
                    g.cancel()
                raise
            except BaseException:  # noqa: BLE001, S110 - kept in self._error, raised below
                pass
        self._raise_failed()

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.wait()
            else:
                try:
                    self.wait()
                except Exception:  # noqa: BLE001, S110 - the block's own error is the one to raise
                    pass
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True, cancel_futures=True)


class Stages:
    """The finished stages of a job: ``DIR/stages/<name>.json`` (a JSON result) or ``.npz`` (arrays).

    A stage file is written atomically once its stage is done. One that cannot be read back
    (truncated, damaged) counts as not done: `done` says so in one line through `log` and the
    stage is computed again; `load` of it is a `UsageError` naming the file, never a
    ``JSONDecodeError``.

    Args:
      out: the job's output folder.
      log: where the one-line messages go.
      writer: a `Writer` that writes the records of `save` (after what was handed to it before);
        until then `done` and `load` answer from memory. None: `save` writes at once.

    Examples:
      >>> import pathlib, tempfile
      >>> stages = Stages(pathlib.Path(tempfile.mkdtemp()))
      >>> stages.done("tune")
      False
      >>> stages.save("tune", {"kp": 0.001})
      >>> stages.done("tune"), stages.load("tune")
      (True, {'kp': 0.001})
      >>> _ = stages.path("tune").write_text('{"kp": 0.0')  # a truncated file
      >>> stages.done("tune")  # doctest: +ELLIPSIS
      [tune] .../stages/tune.json is damaged (...); doing the stage again
      False
    """

    def __init__(self, out: str | os.PathLike, *, log: Callable[[str], object] = print, writer: Writer | None = None):
        self.dir = Path(out) / "stages"
        self._log = log
        self._writer = writer
        self._pending: dict[str, object] = {}
        self._pending_lock = threading.Lock()

    def _pending_record(self, name: str):
        """The record of `name` not yet on disk, or None (none, or the writer failed: it never will be)."""
        if self._writer is None or self._writer.failed:
            return None
        with self._pending_lock:
            return self._pending.get(name)

    def path(self, name: str, suffix: str = ".json") -> Path:
        """The file of stage `name`."""
        return self.dir / f"{name}{suffix}"

    def _read(self, name: str):
        path = self.path(name)
        try:
            return json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise
        except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
            raise UsageError(f"[{name}] {path} is damaged ({type(e).__name__}: {e})") from None

    def done(self, name: str, *, arrays: str | None = None) -> bool:
        """Whether stage `name` finished (its file exists and reads back); a damaged file is reported.

        Args:
          name: the stage.
          arrays: the stage's arrays (``stages/<arrays>.npz``, written before its JSON), which must
            read back too: a missing or damaged one is reported and the stage is done again.
        """
        if self._pending_record(name) is None:
            try:
                self._read(name)
            except FileNotFoundError:
                return False
            except UsageError as e:
                self._log(f"{e}; doing the stage again")
                return False
        return arrays is None or self._read_arrays(arrays, None, name) is not None

    def load(self, name: str):
        """The JSON result of stage `name`.

        Raises:
          UsageError: the stage has not run, or its file is damaged (one line naming it).
        """
        if (pending := self._pending_record(name)) is not None:
            return json.loads(json.dumps(pending))
        try:
            return self._read(name)
        except FileNotFoundError:
            raise UsageError(f"[{name}] stage not done: {self.path(name)} is missing; run the job again") from None

    def save(self, name: str, obj) -> None:
        """Record stage `name` as done with its JSON-ready result `obj` (through the writer, if any: in its order)."""
        if self._writer is None:
            atomic_write_json(self.path(name), obj)
            return
        obj = json.loads(json.dumps(obj, default=_json_default))  # as it will read back
        with self._pending_lock:
            self._pending[name] = obj

        def write():
            atomic_write_json(self.path(name), obj)
            with self._pending_lock:
                if self._pending.get(name) is obj:
                    del self._pending[name]

        self._writer.submit(write)

    def load_arrays(self, name: str, keys: Sequence[str] | None = None, *, required: bool = False) -> dict[str, np.ndarray] | None:
        """The arrays of stage `name` (``.npz``; `keys`, or all), or None when missing or damaged (then done again).

        Raises:
          UsageError: with `required`, a missing or damaged file, named.
        """
        data = self._read_arrays(name, keys, name, log=not required)
        if data is None and required:
            raise UsageError(f"[{name}] {self.path(name, '.npz')} is missing or damaged; run the job again to redo its stage")
        return data

    def _read_arrays(self, name: str, keys, stage: str, *, log: bool = True):
        path = self.path(name, ".npz")
        if not path.exists():
            if log and stage != name:
                self._log(f"[{stage}] {path} is missing; doing the stage again")
            return None
        try:
            with np.load(path) as z:
                return {k: z[k] for k in (z.files if keys is None else keys)}
        except Exception as e:  # noqa: BLE001 - any damage: the stage is done again
            if log:
                self._log(f"[{stage}] {path} is damaged ({type(e).__name__}); doing the stage again")
            return None

    def save_arrays(self, name: str, arrays: dict[str, np.ndarray], *, compressed: bool = False) -> None:
        """Record stage `name` as done with its arrays (``.npz``, written atomically)."""
        atomic_write_npz(self.path(name, ".npz"), arrays, compressed=compressed)


def check_run_file(out: str | os.PathLike, config: dict, *, what: str, companions: Sequence[str | os.PathLike] = (),
                   overwrite: bool | None = None, keep: Sequence[str | os.PathLike] = ()) -> None:
    """`check_run_folder` for a command whose output is a file (``render --out clip.gif``), called before any work.

    The run is the file, its companions and its manifest ``FILE.json``, whose ``config`` says
    how it was made. Another run's file (other settings, or no manifest: not made by
    softforce) is refused with one line; the same settings make it again in place. With
    `overwrite`, the existing files are removed first (but those in `keep`, the run's inputs).

    Args:
      out: the output file.
      config: the run's JSON-ready configuration (its manifest's ``config``).
      what: the run, for the message (``"softforce render"``).
      companions: the other files the run writes (``FILE.npz``).
      overwrite: remove them first; None: as the command line's ``--overwrite`` of this `out`.
      keep: files the run reads.

    Raises:
      UsageError: the file belongs to another run, or cannot be written.

    Examples:
      >>> import json, pathlib, tempfile
      >>> out = pathlib.Path(tempfile.mkdtemp()) / "clip.gif"
      >>> check_run_file(out, {"fps": 25}, what="softforce render")   # nothing there yet
      >>> _ = out.write_bytes(b"GIF89a")
      >>> _ = out.with_name("clip.gif.json").write_text(json.dumps({"config": {"fps": 10}}))
      >>> check_run_file(out, {"fps": 25}, what="softforce render")  # doctest: +ELLIPSIS
      Traceback (most recent call last):
      ...
      softforce.errors.UsageError: .../clip.gif was made by softforce render with other settings (.../clip.gif.json); use another --out, or --overwrite to replace it
      >>> check_run_file(out, {"fps": 25}, what="softforce render", overwrite=True)
      >>> out.exists()
      False
    """
    from .._io import check_output_path, cli_overwrite

    out = Path(out)
    check_output_path(out, kind="file")
    manifest = out.with_name(out.name + ".json")
    files = [out, *map(Path, companions), manifest]
    existing = [p for p in files if p.exists()]
    if not existing:
        return
    if cli_overwrite(out) if overwrite is None else overwrite:
        kept = {Path(p).resolve() for p in keep if Path(p).exists()}
        for p in existing:
            if p.resolve() not in kept:
                p.unlink()
        return
    try:
        old = json.loads(manifest.read_text(encoding="utf-8")).get("config")
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, AttributeError):
        old = None
    if old is None:
        raise UsageError(f"{existing[0]} exists and was not made by {what} (no readable {manifest.name} beside it); "
                         f"use another --out, or --overwrite to replace it")
    if old != _json_ready(config):
        raise UsageError(f"{out} was made by {what} with other settings ({manifest}); use another --out, or --overwrite "
                         f"to replace it")
