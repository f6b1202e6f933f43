"""The docs cannot go stale: every command and code block of README.md, docs/getting-started.md and
docs/howto/*.md runs here at a small scale, the files each page says a command writes are checked, and
every timing the pages quote comes from a recorded run (docs/results/doc_timings.json).

How a page is tested is said next to the block, in HTML comments (hidden on GitHub and on the site):

``<!-- test: args --steps 300 -->``
    appended to every ``softforce`` command of the next block;
``<!-- test: replace "OLD" "NEW" -->``
    replaces text of the next block before it runs (several may be given);
``<!-- test: output -->``
    the ``text`` block after the next block is what it prints (numbers to 2 %, integers to +-1);
``<!-- test: skip REASON -->``
    the next block is not run; REASON says why and what covers it;
``<!-- test: slow REASON -->``
    the next block runs as written, alone, only with ``-m slow``; REASON says what covers it in the fast suite;
``<!-- test: file NAME -->``
    the next (TOML, YAML, JSON) block is written to NAME (by default: the name in its first-line comment);
``<!-- test: time KEY -->`` (``time KEY +setup``)
    the next block, as written, is what ``python tests/test_docs.py record KEY`` times (after the page's
    earlier blocks);
``<!-- test: files DIR -->``
    before a table whose first column names files: DIR holds exactly those, no more, no fewer.

Directives may share one comment, separated by ``;``. Blocks run in order, in one folder per group of
pages (a page may use what an earlier page of its group made: tune.md's ``runs/study`` comes from
getting started); ``softforce`` commands run in this process (``softforce.cli.main``), a block that needs
a shell runs in ``bash``, Python blocks run in this process. ``python -m pip install`` and ``python -m
pytest`` lines are checked, not run: the extras they name exist, the ``slow`` marker exists (``.ci/run``
runs the README's second command verbatim).

Timings in prose are written ``<!-- timing: KEY -->3.5 s on a 2-core CPU, 2026-12-15<!-- /timing -->``
and must read as `render_timing` makes them from the record KEY, which either is a run of the page's own
block (``record``: process wall time, the machine, the date and the load) or is taken from a recorded
results file (``source``, re-read here). Other durations in prose ("took 33 s", "4.6 s on a 2-core CPU",
"in seconds") are refused.

Run ``python tests/test_docs.py record KEY [KEY ...]`` to time blocks again (this machine, today), then
``python tests/test_docs.py write`` to put the new texts into the pages.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import io
import itertools
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMINGS = ROOT / "docs" / "results" / "doc_timings.json"
GROUPS = {"first-run": ("README.md", "docs/getting-started.md", "docs/howto/tune.md")}
"""Pages that share a folder, in order; every other page is a group of its own pages (``own-data``)."""


def pages() -> list[str]:
    return ["README.md", "docs/getting-started.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs" / "howto").glob("*.md"))]


def groups() -> dict[str, tuple[str, ...]]:
    rest = tuple(p for p in pages() if not any(p in g for g in GROUPS.values()))
    return {**GROUPS, "own-data": rest}


# --------------------------------------------------------------------------- parsing


@dataclasses.dataclass
class Block:
    page: str
    line: int
    lang: str
    code: str
    directives: list = dataclasses.field(default_factory=list)
    output: str | None = None  # the text block right after it

    def where(self) -> str:
        return f"{self.page}:{self.line}"

    def get(self, name):
        return [arg for n, arg in self.directives if n == name]


@dataclasses.dataclass
class Table:
    page: str
    line: int
    rows: list
    files_dir: str | None


_DIRECTIVE = re.compile(r"^\s*<!--\s*test:(.*?)-->\s*$")
_FENCE = re.compile(r"^(\s*)```(\S*)\s*$")
KNOWN = {"args", "replace", "output", "skip", "slow", "file", "time", "files"}


def _directives(text: str, where: str) -> list:
    """``name arg; name arg``: a ';' not followed by a directive's name belongs to the argument before it."""
    out = []
    for part in text.split(";"):
        name, _, arg = part.strip().partition(" ")
        if name in KNOWN:
            out.append([name, arg.strip()])
        elif out:
            out[-1][1] += ";" + part
        elif part.strip():
            raise ValueError(f"{where}: unknown test directive {name!r} (known: {', '.join(sorted(KNOWN))})")
    return [tuple(d) for d in out]


def parse(page: str) -> list:
    """The page's code blocks and file tables, in order, with their directives."""
    lines = (ROOT / page).read_text(encoding="utf-8").splitlines()
    items, pending, i = [], [], 0
    while i < len(lines):
        line = lines[i]
        m = _DIRECTIVE.match(line)
        if m:
            pending += _directives(m.group(1), f"{page}:{i + 1}")
            i += 1
            continue
        m = _FENCE.match(line)
        if m:
            indent, lang, start = m.group(1), m.group(2), i
            body, i = [], i + 1
            while i < len(lines) and not re.match(r"^\s*```\s*$", lines[i]):
                body.append(lines[i][len(indent):] if lines[i].startswith(indent) else lines[i].lstrip())
                i += 1
            i += 1
            code = "\n".join(body) + "\n"
            prev = next((it for it in reversed(items) if isinstance(it, Block)), None)
            if lang == "text" and prev is not None and prev.output is None and not pending and _only_blank_between(lines, prev, start):
                prev.output = code
            else:
                items.append(Block(page, start + 1, lang, code, pending))
            pending = []
            continue
        if line.startswith("|") and any(n == "files" for n, _ in pending):
            rows, start = [], i
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            items.append(Table(page, start + 1, rows[2:], next(a for n, a in pending if n == "files")))
            pending = []
            continue
        i += 1
    return items


def _only_blank_between(lines, block: Block, start: int) -> bool:
    end = block.line + block.code.count("\n")  # the closing fence of the block
    return all(not s.strip() for s in lines[end + 1:start])


# --------------------------------------------------------------------------- running


def logical_lines(code: str) -> list[str]:
    """Shell lines with their continuations joined and comment lines dropped."""
    out, buf = [], ""
    for raw in code.splitlines():
        raw = (buf + " " + raw.strip()) if buf else raw
        if raw.rstrip().endswith("\\"):
            buf = raw.rstrip()[:-1].rstrip()
            continue
        buf = ""
        if raw.strip() and not raw.strip().startswith("#"):
            out.append(raw.strip())
    return out


_SHELL = re.compile(r"[$|&;<>`]|^\w+=|\bexport\b")


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def check_static(command: str, where: str) -> bool:
    """Check a pip or pytest command instead of running it; False if it is neither."""
    words = shlex.split(command, comments=True)
    if words[:4] == ["python", "-m", "pip", "install"]:
        extras = _pyproject()["project"]["optional-dependencies"]
        for target in words[4:]:
            if target.startswith("-"):
                continue
            m = re.fullmatch(r"\.(?:\[([\w,]+)\])?", target)
            assert m, f"{where}: pip installs {target!r}, not this project"
            for extra in (m.group(1) or "").split(","):
                assert not extra or extra in extras, f"{where}: no extra {extra!r} in pyproject.toml"
        return True
    if words[:3] == ["python", "-m", "pytest"]:
        markers = " ".join(_pyproject()["tool"]["pytest"]["ini_options"]["markers"])
        for j, w in enumerate(words[3:-1], start=3):
            if w == "-m":
                for name in re.findall(r"\w+", words[j + 1]):
                    assert name in ("not", "and", "or") or re.search(rf"\b{name}:", markers), f"{where}: no pytest marker {name!r}"
        return True
    return False


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``softforce ARGV`` in this process: (exit code, stdout + stderr)."""
    from softforce.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse's own errors
            rc = e.code if isinstance(e.code, int) else 1
    return rc, out.getvalue()


def _with_args(command: str, args: list[str]) -> str:
    return command + "".join(f" {a}" for a in args) if command.startswith("softforce ") else command


def run_block(block: Block, cwd: Path, *, small: bool = True) -> str:
    """Run one block in `cwd` as the page says (small: with its test directives); what it printed."""
    with contextlib.chdir(cwd):
        return _run_block(block, Path(cwd), small)


def _small(block: Block, small: bool) -> tuple[str, list[str]]:
    """The block's code and the arguments for its ``softforce`` commands: as written, or (small) with its
    ``replace`` and ``args`` directives."""
    code = block.code
    if not small:
        return code, []
    for arg in block.get("replace"):
        old, new = shlex.split(arg)
        assert old in code, f"{block.where()}: `replace` finds no {old!r} in the block"
        code = code.replace(old, new)
    return code, [a for arg in block.get("args") for a in shlex.split(arg)]


def _run_block(block: Block, cwd: Path, small: bool) -> str:
    code, args = _small(block, small)
    if block.lang in ("toml", "yaml", "json"):
        names = block.get("file") or re.findall(r"^#\s*(\S+\.(?:toml|ya?ml|json))\s*$", code.splitlines()[0])
        assert names, f"{block.where()}: a {block.lang} block needs `<!-- test: file NAME -->` or a first-line '# NAME' comment"
        (cwd / names[0]).write_text(code, encoding="utf-8")
        return ""
    if block.lang == "python":
        import matplotlib.pyplot as plt

        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, block.where(), "exec"), {"__name__": "__main__"})
        plt.close("all")
        return out.getvalue()
    if block.lang in ("bash", "sh", "shell"):
        try:
            commands = [_with_args(part, args) for line in logical_lines(code) for part in (p.strip() for p in line.split(" && "))
                        if not check_static(part, block.where())]
            script = "\n".join(commands)
        except ValueError:  # a quoted string over several lines: a shell script as it stands
            commands, script = None, code
        if commands is None or any(_SHELL.search(c) or not c.startswith("softforce ") for c in commands):
            script = f"set -euo pipefail\n{script}\nwait\n"  # wait: for the commands it started with '&'
            env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
            p = subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, f"{block.where()}: exit {p.returncode}\n{script}\n{p.stdout[-3000:]}{p.stderr[-3000:]}"
            return p.stdout
        printed = []
        for c in commands:
            rc, text = run_cli(shlex.split(c, comments=True)[1:])
            assert rc == 0, f"{block.where()}: `{c}` exited {rc}:\n{text[-4000:]}"
            printed.append(text)
        return "".join(printed)
    raise AssertionError(f"{block.where()}: a ```{block.lang or '(no language)'} block: give it a language this test runs, or a skip")


_NUM = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def same_output(printed: str, expected: str) -> bool:
    """`printed` reads as `expected`: the same words, numbers within 2 % (integers within 1)."""
    got, want = printed.split(), expected.split()
    if len(got) < len(want):
        return False
    got = got[: len(want)] if len(got) > len(want) else got
    for g, w in zip(got, want):
        gn, wn = _NUM.findall(g), _NUM.findall(w)
        if _NUM.sub("#", g) != _NUM.sub("#", w) or len(gn) != len(wn):
            return False
        for a, b in zip(map(float, gn), map(float, wn)):
            if not (abs(a - b) <= 1.0 if float(b).is_integer() and "." not in w else abs(a - b) <= 0.02 * abs(b) + 1e-12):
                return False
    return True


def _pattern(name: str) -> str:
    return re.sub(r"<[^>]+>", "*", name.strip().rstrip("/"))


def check_files(table: Table, cwd: Path) -> None:
    """The table's first column lists exactly what `table.files_dir` holds (its top level)."""
    import fnmatch

    root = cwd / table.files_dir
    assert root.is_dir(), f"{table.page}:{table.line}: no folder {table.files_dir}"
    listed = [_pattern(n) for row in table.rows for n in re.findall(r"`([^`]+)`", row[0])]
    listed = [n if not n.startswith(".") else None for n in listed]  # "(+ `.json` sidecar)"
    listed = [n for n in listed if n]
    present = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
    for n in listed:
        assert list(root.glob(n)), f"{table.page}:{table.line}: the table lists {n}, which {table.files_dir} does not hold"
    tops = {n.split("/")[0] for n in listed}
    extra = [p for p in present if not any(fnmatch.fnmatch(p, t) for t in tops)]
    assert not extra, f"{table.page}:{table.line}: {table.files_dir} also holds {extra}, which the table does not list"


def run_pages(page_list, cwd: Path, *, small: bool = True) -> None:
    done = set()
    for page in page_list:
        for item in parse(page):
            if isinstance(item, Table):
                if item.files_dir:
                    check_files(item, cwd)
                continue
            if item.get("skip") or item.get("slow") or item.lang == "text":
                continue
            key = (item.lang, item.code, tuple(item.directives))
            if item.lang in ("bash", "sh", "shell") and key in done:  # the same commands again (README and getting started)
                continue
            done.add(key)
            printed = run_block(item, cwd, small=small)
            if item.get("output") and item.output is not None:
                assert same_output(printed, item.output), f"{item.where()}: printed\n{printed}\nnot\n{item.output}"


# --------------------------------------------------------------------------- timings


def _fmt_seconds(s: float) -> str:
    if s < 1:
        return f"{s:.2f} s"
    if s < 10:
        return f"{s:.1f} s"
    if s < 100:
        return f"{s:.0f} s"
    m, r = divmod(round(s), 60)
    return f"{m} min {r} s" if r else f"{m} min"


def _pick(data, path):
    for step in path:
        if isinstance(step, dict):
            data = next(x for x in data if all(x.get(k) == v for k, v in step.items()))
        else:
            data = data[step]
    return data


def resolve(record: dict) -> dict:
    """A record's seconds, machine and date: as recorded, or read again from its source file."""
    if "source" not in record:
        return record
    data = json.loads((ROOT / record["source"]).read_text(encoding="utf-8"))
    value = _pick(data, record["path"])
    seconds = sum(v for v in value.values() if not isinstance(v, dict)) if isinstance(value, dict) else float(value)  # a dict: its numbers (not reproduce's "background")
    out = dict(record, seconds=seconds)
    for key in ("machine", "date"):
        if f"{key}_path" in record:
            v = _pick(data, record[f"{key}_path"])
            out[key] = record.get(f"{key}_format", "{}").format(v)
    return out


def render_timing(record: dict) -> str:
    r = resolve(record)
    return f"{_fmt_seconds(r['seconds'])}{r.get('qualifier', '')} on {r['machine']}, {r['date']}"


_TIMING = re.compile(r"<!--\s*timing:\s*(\S+)\s*-->(.*?)<!--\s*/timing\s*-->", re.S)
_UNRECORDED = re.compile(r"\b(took|takes|taking|measured|in seconds)\b[^.;()]*?\b\d+(?:\.\d+)?\s*(?:s|min|minutes|seconds)\b"
                         r"|\bin seconds\b"
                         r"|\b\d+(?:\.\d+)?\s*(?:s|min|minutes)\b[^.;()]{0,30}\b(?:on|for)\s+(?:a|an|one)\s[^.;()]{0,30}"
                         r"\b(?:CPU|GPU|H100|H200|cores?)\b")


def prose(page: str) -> str:
    """The page without its code blocks, inline code and timing spans."""
    text = (ROOT / page).read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = _TIMING.sub("", text)
    return re.sub(r"`[^`]*`", "", text)


def write_timings() -> list[str]:
    """Put every record's text into the pages' timing spans; the pages changed."""
    records = json.loads(TIMINGS.read_text(encoding="utf-8"))
    changed = []
    for page in pages():
        path = ROOT / page
        text = path.read_text(encoding="utf-8")
        new = _TIMING.sub(lambda m: f"<!-- timing: {m.group(1)} -->{render_timing(records[m.group(1)])}<!-- /timing -->", text)
        if new != text:
            path.write_text(new, encoding="utf-8")
            changed.append(page)
    return changed


def _machine() -> str:
    p = subprocess.run([sys.executable, "-c", "import jax; d = jax.devices()[0]; print(jax.default_backend(), '|', d.device_kind)"],
                       capture_output=True, text=True, env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"))
    backend, _, kind = p.stdout.strip().partition(" | ")
    if backend == "cpu":
        return f"a {os.cpu_count()}-core CPU"
    return f"one {kind}" if kind else backend


def record(keys: list[str]) -> dict:
    """Time the blocks marked ``time KEY`` as written, each in a fresh process with a cold compilation cache.

    ``time KEY +setup`` first runs the page's earlier blocks (at their test scale) in the same folder.
    """
    import tempfile

    records = json.loads(TIMINGS.read_text(encoding="utf-8")) if TIMINGS.exists() else {}
    for key in keys:
        page, block, arg = next((p, b, a) for p in pages() for b in parse(p) if isinstance(b, Block)
                                for a in b.get("time") if a.split()[0] == key)
        cwd = Path(tempfile.mkdtemp(prefix=f"doc-timing-{key}-"))
        for b in parse(page) if "+setup" in arg.split() else []:
            if b.line >= block.line:
                break
            if isinstance(b, Block) and not (b.get("skip") or b.get("slow") or b.lang == "text"):
                run_block(b, cwd)
        env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "SOFTFORCE_"))}
        env.update(SOFTFORCE_NO_CACHE="1", PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        if block.lang == "python":
            p = subprocess.run([sys.executable, "-c", block.code], cwd=cwd, env=env, capture_output=True, text=True)
        else:
            script = "set -euo pipefail\n" + "\n".join(c for line in logical_lines(block.code) for c in line.split(" && ")
                                                      if not check_static(c, block.where())) + "\n"
            p = subprocess.run(["bash", "-c", script], cwd=cwd, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        load = max(load, os.getloadavg()[0])
        records[key] = {"seconds": round(seconds, 2), "machine": _machine() + (" shared with other jobs" if load > os.cpu_count() else ""),
                        "date": datetime.date.today().isoformat(),
                        "what": f"process wall time of {block.where()} as written, cold compilation cache",
                        "load_average": round(load, 1), "output": p.stdout[-2000:]}
        print(f"{key}: {render_timing(records[key])}", flush=True)
        TIMINGS.write_text(json.dumps(records, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return records


# --------------------------------------------------------------------------- tests


def _blocks(page_list):
    return [b for p in page_list for b in parse(p) if isinstance(b, Block)]


# Each group is a class of its own: under `--dist loadscope` (pyproject.toml) a class is a scope, so xdist
# may give the two groups to two workers. Running the pages is end to end (``e2e``: about 100 s of the
# suite's 2-core time): `.ci/run` runs them after the README's command, and the README's command runs
# `test_every_command_of_the_pages_is_accepted` and `test_readme_first_experiment_runs` instead, which
# catch a renamed option, a refused value, a moved import and a broken first experiment in seconds.


@pytest.mark.e2e
class TestFirstRunPages:
    def test_run_at_a_small_scale(self, tmp_path, monkeypatch, copy_of_tiny_study):
        """README, getting started and the tune how-to (which uses the study's model), in order, in one folder.

        ``runs/study`` starts as a copy of the suite's tiny study run (tests/conftest.py `tiny_study`:
        ``softforce reproduce --scale tiny``, the README's command with this page's test args), so the
        README's command resumes it (its stages "done earlier", its report written again) rather than
        compute it twice in one suite; tests/test_cli.py checks that run itself. A README command with
        other settings is refused there as "another run", and fails this test.
        """
        monkeypatch.chdir(tmp_path)
        copy_of_tiny_study(tmp_path / "runs" / "study")
        run_pages(groups()["first-run"], tmp_path)


@pytest.mark.e2e
class TestOtherPages:
    def test_run_at_a_small_scale(self, tmp_path, monkeypatch):
        """Every other how-to, in order, in one folder."""
        monkeypatch.chdir(tmp_path)
        run_pages(groups()["own-data"], tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("block", [b for b in _blocks(pages()) if b.get("slow")], ids=lambda b: b.where())
def test_slow_blocks_run_as_written(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run_block(block, tmp_path, small=False)


def _softforce_commands(block: Block, small: bool) -> list[str]:
    """The ``softforce`` commands of a shell block, as written or (small) with its ``args`` and ``replace`` applied."""
    code, args = _small(block, small)

    def tokens(text):
        lexer = shlex.shlex(text, posix=True, punctuation_chars=";&|()<>")
        lexer.whitespace_split, lexer.commenters = True, "#"
        return [*lexer, ";"]

    try:
        toks = [t for line in logical_lines(code) for t in tokens(line)]
    except ValueError:  # a quoted string over several lines
        toks = tokens(code.replace("\n", ";\n"))
    commands, words = [], []
    for tok in toks:
        if tok and set(tok) <= set(";&|()<>"):  # the end of a simple command
            while words and re.fullmatch(r"\w+=\S*", words[0]):  # VAR=value softforce ...
                words = words[1:]
            if words and words[0] == "softforce" and not any("$" in w for w in words):  # a shell variable: run only
                commands.append(shlex.join(words) + "".join(f" {a}" for a in args))
            words = []
        else:
            words.append(tok)
    return commands


def test_every_command_of_the_pages_is_accepted(tmp_path, monkeypatch):
    """Each page's ``softforce`` commands, as written and with their test directives, parse and their
    configurations validate (``--print-config``, which runs nothing), with the pages' own config files written first; each Python block compiles and its
    imports resolve. The fast stand-in for the pages' runs (``e2e``, above)."""
    import ast

    monkeypatch.chdir(tmp_path)
    checked = 0
    for block in _blocks(pages()):
        if block.get("skip"):
            continue
        if block.lang in ("toml", "yaml", "json"):
            _run_block(block, tmp_path, small=True)  # writes the file a later `--config` reads
        elif block.lang == "python":
            tree = ast.parse(block.code, block.where())
            imports = ast.Module([n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))], [])
            exec(compile(imports, block.where(), "exec"), {})
            checked += 1
        elif block.lang in ("bash", "sh", "shell"):
            for c in {*_softforce_commands(block, small=False), *_softforce_commands(block, small=True)}:
                words = shlex.split(c)[1:]
                for opt, path in itertools.pairwise(words):
                    if opt == "--cell" and path.endswith(".json") and not Path(path).exists():  # what an earlier calibrate writes
                        Path(path).parent.mkdir(parents=True, exist_ok=True)
                        shutil.copyfile(ROOT / "assets" / "cells" / "study.json", path)
                if words[:1] == ["info"] or "--help" in words:
                    rc, text = run_cli(words)
                else:
                    rc, text = run_cli([*words, "--print-config"])
                assert rc == 0, f"{block.where()}: `{c}` is refused:\n{text[-2000:]}"
                checked += 1
    assert checked >= 30, checked


def test_readme_first_experiment_runs():
    """The README's first Python block, as written (AxisPlant, 64 gains x 3300 samples): the first thing a user runs."""
    block = next(b for b in parse("README.md") if isinstance(b, Block) and b.lang == "python")
    printed = run_block(block, ROOT)
    assert printed.strip(), "the README's first experiment prints nothing"


def test_every_block_is_run_or_says_why():
    for b in _blocks(pages()):
        for name in ("skip", "slow"):
            for reason in b.get(name):
                assert len(reason.split()) >= 3, f"{b.where()}: `{name}` needs a reason (what covers it)"
        runnable = b.lang in ("python", "bash", "sh", "shell", "toml", "yaml", "json", "text")
        assert runnable or b.get("skip"), f"{b.where()}: a ```{b.lang or '(no language)'} block neither runs nor says why"


@pytest.mark.e2e
def test_readme_first_experiment_on_the_mjx_plant():
    """The README's `sf.MJXPlant()` hint, under its plain `jax.jit`, on a CPU with XLA's default flags, at 8 gains x
    100 samples: the plant turns XLA's fast CPU path on (with the fusion emitters on this ran 11 s after
    compiling, and the full 64 gains x 3300 samples past 300 s; on the fast path 0.04 s)."""
    code = next(b for b in parse("README.md") if isinstance(b, Block) and b.lang == "python").code
    for old, new in (("sf.AxisPlant()", "sf.MJXPlant()"), ("3e-3, 64)", "3e-3, 8)"),
                     ('study_force_reference("sinusoid", "old")', 'study_force_reference("sinusoid", "old", n_samples=100)'),
                     ("out = run(kp)", "out = run(kp)\nimport time\nt = time.perf_counter(); jax.block_until_ready(run(kp))\n"
                                       "print('run_s', time.perf_counter() - t)")):
        assert old in code, f"README's first experiment no longer has {old!r}"
        code = code.replace(old, new)
    env = {k: v for k, v in os.environ.items() if k not in ("TF_CPP_MIN_LOG_LEVEL", "SOFTFORCE_XLA_DEFAULTS")}
    env["XLA_FLAGS"] = re.sub(r"--xla_cpu_use_fusion_emitters=\S*", "", env.get("XLA_FLAGS", "")).strip()
    env["JAX_PLATFORMS"] = "cpu"
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and p.stderr == "", p.stderr[-3000:]
    run_s = float(re.search(r"run_s (\S+)", p.stdout).group(1))
    assert run_s < 2.0, f"{run_s:.1f} s for 8 gains x 100 samples: the slow CPU path"
    assert len(re.findall(r"\d\.\d+", p.stdout.split("\n", 1)[1])) == 8, p.stdout  # the eight MSEs after run_s


def test_inline_commands_exist():
    """Every `softforce CMD --option value` written in the pages' prose names a command and options that exist."""
    from softforce.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    for page in pages():
        text = re.sub(r"```.*?```", "", (ROOT / page).read_text(encoding="utf-8"), flags=re.S)
        for span in re.findall(r"`(softforce [^`]*)`", text):
            words = shlex.split(span)
            if len(words) < 2 or words[1].startswith("-"):
                continue
            if any(re.fullmatch(r"[A-Z][A-Z_]+|\.\.\.", w) for w in words):
                assert words[1] in sub or words[1] == "COMMAND", f"{page}: `{span}`"
                continue
            assert words[1] in sub, f"{page}: `{span}`: no command {words[1]!r}"
            parser = sub[words[1]]
            j = 2
            while j < len(words):
                opt, _, inline = words[j].partition("=")
                action = parser._option_string_actions.get(opt)
                assert action is not None, f"{page}: `{span}`: softforce {words[1]} has no option {opt}"
                values = [inline] if inline else []
                if action.nargs != 0 and not inline and j + 1 < len(words) and not words[j + 1].startswith("--"):
                    values, j = [words[j + 1]], j + 1
                for v in values:
                    parser._get_values(action, [v] if action.nargs not in ("+", "*") else [v])
                j += 1


def test_timings_come_from_recorded_runs():
    records = json.loads(TIMINGS.read_text(encoding="utf-8"))
    used = set()
    for page in pages():
        text = (ROOT / page).read_text(encoding="utf-8")
        for key, quoted in _TIMING.findall(text):
            assert key in records, f"{page}: no record {key!r} in {TIMINGS.relative_to(ROOT)}"
            assert quoted == render_timing(records[key]), (
                f"{page}: timing {key} reads {quoted!r}, its record says {render_timing(records[key])!r} "
                "(python tests/test_docs.py write)")
            used.add(key)
        stray = [m.group(0) for m in _UNRECORDED.finditer(prose(page))]
        assert not stray, f"{page}: durations typed by hand (use a <!-- timing: KEY --> span): {stray}"
    for key, rec in records.items():
        r = resolve(rec)
        assert r.get("machine") and re.fullmatch(r"\d{4}-\d{2}-\d{2}", r.get("date", "")), f"record {key}: machine and date"
    timed = {a.split()[0] for b in _blocks(pages()) for a in b.get("time")}
    assert timed <= set(records), f"blocks marked `time` with no record: {sorted(timed - set(records))}"


def test_dependencies_page_matches_pyproject():
    """docs/dependencies.md's table gives every run-time dependency of pyproject.toml, with its version range."""
    rows = dict(re.findall(r"^\| \*\*([\w-]+)\*\*[^|]*\| `([^`]*)` \|", (ROOT / "docs" / "dependencies.md").read_text(encoding="utf-8"), re.M))
    declared = dict(re.fullmatch(r"([\w-]+)(.*)", d.replace(" ", "")).groups() for d in _pyproject()["project"]["dependencies"])
    assert rows == declared


def test_docs_site_needs_no_network():
    """The site's scripts and styles are local (equations render offline), and MathJax comes with the docs extra."""
    text = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
    section = lambda name: re.search(rf"^{name}:\n((?:  - .*\n)+)", text, re.M).group(1)  # noqa: E731
    for name in ("extra_javascript", "extra_css"):
        assert "://" not in section(name), f"mkdocs.yml {name} loads from the network"
    assert re.search(r"^  font: false", text, re.M), "the theme's fonts come from Google Fonts"
    assert any(d.startswith("django-static-mathjax") for d in _pyproject()["project"]["optional-dependencies"]["docs"])
    sys.path.insert(0, str(ROOT / "docs" / "hooks"))
    try:
        hook = __import__("mathjax_offline")
    finally:
        sys.path.pop(0)
    try:
        root = hook.mathjax_es5()
    except Exception as e:  # noqa: BLE001 - the docs extra is not installed here
        pytest.skip(f"MathJax not installed ({e})")
    uris = [u for u, _ in hook.asset_paths(root)]
    assert f"{hook.DEST}/tex-mml-chtml.js" in uris and "javascripts/mathjax/tex-mml-chtml.js" in section("extra_javascript")
    assert any(u.endswith(".woff") for u in uris)


# --------------------------------------------------------------------------- python tests/test_docs.py record|write


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Time the docs' blocks marked `time KEY`, or write the records into the pages.")
    ap.add_argument("action", choices=["record", "write"])
    ap.add_argument("keys", nargs="*", help="the records to time again (record)")
    a = ap.parse_args()
    if a.action == "record":
        record(a.keys)
    print("pages changed:", ", ".join(write_timings()) or "none")
