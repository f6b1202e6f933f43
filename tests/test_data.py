"""Logs (`softforce.logs`: schema, validation, CSV round trip) and the dataset (`softforce.dataset`: features
per trial, split, scalers), on logs of `softforce.jobs.synthetic`."""

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from softforce.dataset import FILTER_ORDER, Scaler, make_dataset, trial_features
from softforce.errors import UsageError
from softforce.jobs.synthetic import synthetic_log
from softforce.logs import MIN_TRIAL_SAMPLES, Log, read_log, sidecar_path, write_log
from softforce.signal import filtfilt_padlen

DT = 0.008


def _arrays(n=120, trials=1, seed=0):
    rng = np.random.default_rng(seed)
    t = np.tile(np.arange(n) * DT, trials)
    z = rng.normal(0, 1e-3, n * trials)
    fz = rng.normal(0, 1.0, n * trials)
    v = rng.normal(0, 1e-2, n * trials)
    tr = np.repeat(np.arange(trials), n)
    return t, z, fz, v, tr


def _write_csv(path, header, rows):
    Path(path).write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


def _good_rows(n=120):
    return [[f"{i * DT:.3f}", f"{1e-4 * i:.6f}", f"{0.01 * i:.3f}", "0.001"] for i in range(n)]


# ----------------------------------------------------------------- round trip


def test_round_trip(tmp_path):
    t, z, fz, v, tr = _arrays(trials=3)
    cl = (np.arange(t.size) % 7 == 0)
    path = tmp_path / "sub" / "run.csv"
    write_log(path, t, z, fz, v, trial=tr, contact_lost=cl, meta={"seed": 3, "sponge": {"k": [1.0, 2.0]}})
    log = read_log(path)
    for name, ref in [("t", t), ("z", z), ("fz", fz), ("vz_cmd", v)]:
        np.testing.assert_array_equal(getattr(log, name), ref)  # bitwise: repr round trip
    np.testing.assert_array_equal(log.trial, tr)
    np.testing.assert_array_equal(log.contact_lost, cl)
    assert log.trial_ids == (0, 1, 2)
    assert log.meta["seed"] == 3 and log.meta["sponge"] == {"k": [1.0, 2.0]}
    assert log.meta["sample_rate_hz"] == 125.0 and "softforce_version" in log.meta
    assert log.sample_rate_hz == 125.0
    assert not list(path.parent.glob(".*tmp"))  # nothing half-written left behind


def test_minimal_robot_log_without_sidecar_or_trials(tmp_path):
    """A real robot log: only the four columns plus unrelated ones, no sidecar, 100 Hz."""
    n = 300
    path = tmp_path / "robot.csv"
    rows = [[f"{i * 0.01:.2f}", f"{1e-3 * np.sin(i / 30):.6f}", f"{np.cos(i / 30):.3f}", "0.0", "1.5", "x"] for i in range(n)]
    _write_csv(path, ["t", "z", "fz", "vz_cmd", "fx", "note"], rows)
    log = read_log(path, sample_rate_hz=100.0)
    assert log.n_samples == n and log.trial_ids == (0,) and log.contact_lost is None
    assert log.ignored_columns == ("fx", "note") and log.meta == {}
    ds = make_dataset(log)
    assert ds.X.shape == (n - 2, 3) and ds.sample_rate_hz == 100.0


def test_sidecar_rate_and_argument(tmp_path):
    t, z, fz, v, tr = _arrays()
    path = tmp_path / "a.csv"
    write_log(path, t, z, fz, v, meta={"sample_rate_hz": 125.0})
    assert read_log(path, sample_rate_hz=125.0).sample_rate_hz == 125.0
    with pytest.raises(UsageError, match="sidecar a.csv.json declares sample_rate_hz=125"):
        read_log(path, sample_rate_hz=100.0)
    os.unlink(sidecar_path(path))
    with pytest.raises(UsageError, match=r"sampled at 125 Hz but the declared sample rate is 100 Hz"):
        read_log(path, sample_rate_hz=100.0)


def test_write_log_rejects_bad_arrays(tmp_path):
    t, z, fz, v, tr = _arrays()
    with pytest.raises(UsageError, match="fz has 119 samples"):
        write_log(tmp_path / "x.csv", t, z, fz[:-1], v)
    with pytest.raises(UsageError, match="z must be finite"):
        write_log(tmp_path / "x.csv", t, np.full_like(z, np.nan), fz, v)
    with pytest.raises(UsageError, match="contact_lost"):
        write_log(tmp_path / "x.csv", t, z, fz, v, contact_lost=np.full(t.size, 2))
    with pytest.raises(UsageError, match="JSON"):
        write_log(tmp_path / "x.csv", t, z, fz, v, meta={"f": object()})


# ----------------------------------------------------------------- bad logs


def _case(tmp_path, kind):
    """Write one broken log; return (path, words the message must contain)."""
    path = tmp_path / f"{kind}.csv"
    header = ["t", "z", "fz", "vz_cmd"]
    rows = _good_rows()
    words = [path.name]
    if kind == "missing_column":
        header = ["t", "z", "Fz", "vz_cmd"]
        words += ["header row", "column 'fz'", "did you mean 'Fz'"]
    elif kind == "misspelled_optional":
        header = header + ["trail"]
        rows = [r + ["0"] for r in rows]
        words += ["header row", "'trail'", "did you mean 'trial'"]
    elif kind == "duplicate_column":
        header = header + ["z"]
        rows = [r + ["0"] for r in rows]
        words += ["header row", "'z' appears twice"]
    elif kind == "non_numeric":
        rows[4][1] = "abc"
        words += ["row 5", "column 'z'", "'abc' is not a number"]
    elif kind == "nan":
        rows[6][2] = "nan"
        words += ["row 7", "column 'fz'", "not finite"]
    elif kind == "inf":
        rows[8][3] = "-inf"
        words += ["row 9", "column 'vz_cmd'", "not finite"]
    elif kind == "overflow":
        rows[8][3] = "1e999"
        words += ["row 9", "column 'vz_cmd'", "not finite"]
    elif kind == "empty_value":
        rows[2][0] = ""
        words += ["row 3", "column 't'", "empty value"]
    elif kind == "field_count":
        rows[10] = rows[10][:3]
        words += ["row 11", "expected 4 fields", "found 3"]
    elif kind == "non_monotonic":
        rows[9][0] = rows[7][0]
        words += ["row 10", "column 't'", "does not increase"]
    elif kind == "irregular":
        for i in range(20, len(rows)):
            rows[i][0] = f"{(i + 1) * DT:.3f}"
        words += ["row 21", "column 't'", "irregular time step"]
    elif kind == "wrong_rate":
        rows = [[f"{i * 0.01:.3f}"] + r[1:] for i, r in enumerate(rows)]
        words += ["column 't'", "sampled at 100 Hz", "declared sample rate is 125 Hz"]
    elif kind == "too_few_rows":
        rows = rows[:20]
        words += ["row 1", "20 samples", f"at least {MIN_TRIAL_SAMPLES}"]
    elif kind == "bad_trial":
        header = header + ["trial"]
        rows = [r + ["0"] for r in rows]
        rows[3][4] = "1.5"
        words += ["row 4", "column 'trial'", "integer"]
    elif kind == "non_contiguous_trial":
        header = header + ["trial"]
        rows = [r + [str(i // 60 % 2 if i < 120 else 0)] for i, r in enumerate(_good_rows(180))]
        rows = [[f"{(i % 60) * DT:.3f}"] + r[1:] for i, r in enumerate(rows)]
        words += ["row 121", "column 'trial'", "trial 0 appears again"]
    elif kind == "bad_flag":
        header = header + ["contact_lost"]
        rows = [r + ["0"] for r in rows]
        rows[11][4] = "2"
        words += ["row 12", "column 'contact_lost'", "0 or 1"]
    elif kind == "blank_lines_shift_rows":
        _write_csv(path, header, [])
        text = ",".join(header) + "\n\n" + "\n".join(",".join(r) for r in rows[:5]) + "\n1,x,1,1\n"
        path.write_text(text)
        return path, [path.name, "row 6 (line 8)", "column 'z'"]
    else:
        raise AssertionError(kind)
    _write_csv(path, header, rows)
    return path, words


BAD_KINDS = [
    "missing_column", "misspelled_optional", "duplicate_column", "non_numeric", "nan", "inf", "overflow",
    "empty_value", "field_count", "non_monotonic", "irregular", "wrong_rate", "too_few_rows", "bad_trial",
    "non_contiguous_trial", "bad_flag", "blank_lines_shift_rows",
]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_log_names_file_row_column(tmp_path, kind):
    path, words = _case(tmp_path, kind)
    with pytest.raises(UsageError) as e:
        read_log(path)
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg, (w, msg)


def test_unreadable_empty_and_binary(tmp_path):
    with pytest.raises(UsageError, match="cannot read log .*nope.csv"):
        read_log(tmp_path / "nope.csv")
    with pytest.raises(UsageError, match="cannot read log"):
        read_log(tmp_path)  # a folder
    (tmp_path / "empty.csv").write_text("\n  \n")
    with pytest.raises(UsageError, match="empty.csv is empty"):
        read_log(tmp_path / "empty.csv")
    (tmp_path / "header.csv").write_text("t,z,fz,vz_cmd\n")
    with pytest.raises(UsageError, match="header but no data rows"):
        read_log(tmp_path / "header.csv")
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00t,z")
    with pytest.raises(UsageError, match="bin.csv is not UTF-8"):
        read_log(tmp_path / "bin.csv")


def test_bad_sidecar(tmp_path):
    path = tmp_path / "s.csv"
    _write_csv(path, ["t", "z", "fz", "vz_cmd"], _good_rows())
    sidecar_path(path).write_text("{not json")
    with pytest.raises(UsageError, match="sidecar .*s.csv.json is not valid JSON"):
        read_log(path)
    sidecar_path(path).write_text(json.dumps({"sample_rate_hz": -5}))
    with pytest.raises(UsageError, match="sample_rate_hz must be a number > 0"):
        read_log(path)
    sidecar_path(path).write_text("[1, 2]")
    with pytest.raises(UsageError, match="JSON object"):
        read_log(path)


def test_bad_sample_rate_argument(tmp_path):
    path = tmp_path / "s.csv"
    _write_csv(path, ["t", "z", "fz", "vz_cmd"], _good_rows())
    with pytest.raises(UsageError, match="sample_rate_hz must be a finite number > 0"):
        read_log(path, sample_rate_hz=0)


_TOKENS = st.sampled_from(
    ["t", "z", "fz", "vz_cmd", "trial", "contact_lost", "Fz", "0", "1", "0.008", "-1e-3", "nan", "inf", "1e999",
     "abc", "", " ", '"', '"a,b"', "1_0", "0x10", "é", "\t", "2", "1.5", "-0", "1e-300"]
)
_LINE = st.lists(_TOKENS, min_size=0, max_size=7).map(",".join)
_HEADERS = st.sampled_from(["t,z,fz,vz_cmd", "t,z,fz,vz_cmd,trial", "t,z,fz,vz_cmd,contact_lost,trial", "t,z,fz", ""])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    header=_HEADERS,
    lines=st.lists(_LINE, max_size=12),
    good=st.integers(0, 70),
    sep=st.sampled_from(["\n", "\r\n", "\r"]),
    raw=st.one_of(st.none(), st.binary(max_size=64)),
    sidecar=st.one_of(st.none(), st.sampled_from(["{}", "{bad", '{"sample_rate_hz": "x"}', '{"sample_rate_hz": 125}', "null"])),
)
@example(header="", lines=['",t', 't,"'], good=0, sep="\n", raw=None, sidecar=None)  # a quoted newline in a header field
def test_garbage_only_raises_usage_error(header, lines, good, sep, raw, sidecar):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "g.csv"
        if raw is not None:
            path.write_bytes(raw)
        else:
            body = [",".join(r) for r in _good_rows(good)]
            k = len(body) // 2
            body = body[:k] + lines + body[k:]
            path.write_bytes(sep.join([header] + body).encode("utf-8"))
        if sidecar is not None:
            sidecar_path(path).write_text(sidecar)
        try:
            log = read_log(path)
        except UsageError as e:
            assert str(e) and "\n" not in str(e)
        else:
            assert isinstance(log, Log) and log.n_samples >= MIN_TRIAL_SAMPLES


# ----------------------------------------------------------------- features and dataset


def test_features_per_trial_match_scipy_and_do_not_cross_trials():
    log = synthetic_log(n_trials=3, n_samples=200, seed=1)
    ds = make_dataset(log, seed=0)
    assert ds.X.shape == (3 * 198, 3) and ds.y.shape == (3 * 198,)
    b, a = scipy.signal.butter(2, 0.5, fs=125.0)
    for g, (_, sl) in enumerate(log.trial_slices()):
        zf = scipy.signal.filtfilt(b, a, log.z[sl])
        ff = scipy.signal.filtfilt(b, a, log.fz[sl])
        rows = ds.group == g
        np.testing.assert_allclose(ds.X[rows, 0], ff[1:-1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(ds.X[rows, 1], zf[:-2], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(ds.X[rows, 2], zf[1:-1], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(ds.y[rows], (zf[2:] - zf[1:-1]) / DT, rtol=1e-7, atol=1e-12)
        np.testing.assert_array_equal(ds.sample[rows], np.arange(1, 199))
    # the first sample of trial 1 uses trial 1's own previous position, not trial 0's last
    first = np.flatnonzero(ds.group == 1)[0]
    assert ds.sample[first] == 1


def test_trial_features_shapes():
    X, y, zf, ff = trial_features(np.linspace(0, 1e-3, 60), np.linspace(0, 1, 60), 125.0)
    assert X.shape == (58, 3) and y.shape == (58,) and zf.shape == ff.shape == (60,)
    assert X.dtype == np.float64


def test_split_deterministic_disjoint_and_sized():
    log = synthetic_log(n_trials=2, n_samples=500, seed=0)
    a, b, c = make_dataset(log, seed=5), make_dataset(log, seed=5), make_dataset(log, seed=6)
    n = a.n_samples
    for name in ("train_idx", "val_idx", "test_idx"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.test_idx, c.test_idx)
    allidx = np.concatenate([a.train_idx, a.val_idx, a.test_idx])
    np.testing.assert_array_equal(np.sort(allidx), np.arange(n))
    assert a.test_idx.size == round(0.2 * n)
    assert a.val_idx.size == round(0.2 * (n - a.test_idx.size))


def test_scalers_fitted_on_train_only():
    log = synthetic_log(n_trials=2, n_samples=400, seed=2)
    ds = make_dataset(log, seed=0)
    Xtr, ytr = ds.split("train")
    np.testing.assert_allclose(ds.x_scaler.mean, Xtr.mean(0))
    np.testing.assert_allclose(ds.x_scaler.scale, Xtr.std(0))
    np.testing.assert_allclose(ds.y_scaler.mean, ytr.mean())
    np.testing.assert_allclose(ds.y_scaler.scale, ytr.std())
    assert not np.allclose(ds.x_scaler.mean, ds.X.mean(0), rtol=1e-9, atol=0)
    xs, ys = ds.scaled("train", dtype=np.float64)
    np.testing.assert_allclose(xs.mean(0), 0, atol=1e-9)
    np.testing.assert_allclose(xs.std(0), 1, atol=1e-9)
    np.testing.assert_allclose(ys.std(), 1, atol=1e-9)
    xt, _ = ds.scaled("test")
    assert xt.dtype == np.float32


def test_scaler_pytree_and_dict():
    import jax

    s = Scaler.fit(np.array([[1.0, 5.0], [3.0, 5.0]]))
    np.testing.assert_array_equal(s.scale, [1.0, 1.0])  # zero std -> 1
    assert len(jax.tree.leaves(s)) == 2
    s2 = Scaler.from_dict(json.loads(json.dumps(s.to_dict())))
    np.testing.assert_array_equal(s2.inverse_transform(s2.transform(np.array([2.0, 1.0]))), [2.0, 1.0])


def test_drop_contact_lost():
    log = synthetic_log(n_trials=2, n_samples=1500, seed=0)
    assert log.contact_lost.any()
    ds = make_dataset(log, drop_contact_lost=True)
    full = make_dataset(log)
    assert ds.n_samples == full.n_samples - sum(log.contact_lost[sl][1:-1].sum() for _, sl in log.trial_slices())


def test_make_dataset_errors():
    a = synthetic_log(n_trials=1, n_samples=100, seed=0)
    b = synthetic_log(n_trials=1, n_samples=100, seed=0, sample_rate_hz=100.0)
    with pytest.raises(UsageError, match="same sample rate"):
        make_dataset([a, b])
    with pytest.raises(UsageError, match="at least one log"):
        make_dataset([])
    with pytest.raises(UsageError, match="test_fraction"):
        make_dataset(a, test_fraction=1.0)
    with pytest.raises(UsageError, match="seed"):
        make_dataset(a, seed=-1)
    with pytest.raises(UsageError, match="split"):
        make_dataset(a).indices("holdout")


@settings(max_examples=100, deadline=None)
@given(text=st.text(max_size=300))
def test_arbitrary_text_only_raises_usage_error(text):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "g.csv"
        path.write_text("t,z,fz,vz_cmd\n" + text, encoding="utf-8", errors="surrogatepass")
        try:
            read_log(path)
        except UsageError:
            pass


def test_a_valid_log_has_trials_long_enough_for_the_dataset_filter():
    assert MIN_TRIAL_SAMPLES > 2 * filtfilt_padlen(FILTER_ORDER)

