"""The neural model and its training: shapes, training (loss, vmap, determinism, divergence), save/load, run_train.

The checkpoint file itself (damage, versions, structure) is tested in test_checkpoint.py.
"""

import argparse
import json
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from flax import nnx

from softforce import checkpoint
from softforce.dataset import Scaler, make_dataset
from softforce.errors import SoftforceError, UsageError
from softforce.jobs.synthetic import synthetic_log
from softforce.model import (
    MODEL_FILE,
    SpongeMLP,
    SpongeModel,
    apply,
    feedforward_velocity,
    load_model,
    neural_params_from_state,
    predict,
    save_model,
)
from softforce.training import TrainConfig, check_history, make_train, make_trainer, shuffle_indices
from softforce.jobs.train import add_train_arguments, run_train, train_main


@pytest.fixture(scope="module")
def small():
    """A tiny dataset: 2 trials of 400 samples."""
    ds = make_dataset(synthetic_log(n_trials=2, n_samples=400, seed=0), seed=0)
    return ds, ds.scaled("train"), ds.scaled("val")


@pytest.fixture(scope="module")
def log_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "run.csv"
    synthetic_log(n_trials=2, n_samples=300, seed=1).write(path)
    return path


_JITTED = {}


def _train_fn(small, epochs, **kw):
    """make_train for the small dataset, jitted once per setting (compiling dominates these tests)."""
    ds, (_, ytr), _ = small
    cache_key = (epochs, tuple(sorted(kw.items())))
    if cache_key not in _JITTED:
        train = make_train(TrainConfig(epochs=epochs, batch_size=32, **kw), len(ytr), float(ds.y_scaler.scale))
        _JITTED[cache_key] = (train, jax.jit(train))
    return _JITTED[cache_key]


def _trained(small, epochs=2, key=0, **kw):
    _, (Xtr, ytr), (Xva, yva) = small
    train, jitted = _train_fn(small, epochs, **kw)
    state, hist = jitted(jax.random.key(key), Xtr, ytr, Xva, yva)
    return train, state, hist


# ----------------------------------------------------------------- network and pure inference

# The module's forward pass and `apply` as references: one program per input shape, not one per operation.
_forward = nnx.jit(lambda module, x: module(x))
_apply = jax.jit(apply)


def test_mlp_shapes_and_apply_matches_module():
    m = SpongeMLP(rngs=nnx.Rngs(0))
    assert [layer.kernel.shape for layer in list(m.hidden) + [m.out]] == [(3, 32), (32, 32), (32, 1)]
    x = np.random.default_rng(1).normal(size=(7, 3)).astype(np.float32)
    assert _forward(m, x).shape == (7, 1)
    xs = Scaler(mean=np.array([1.0, 2e-3, 2e-3]), scale=np.array([5.0, 4e-3, 4e-3]))
    ys = Scaler(mean=np.array(1e-4), scale=np.array(3e-3))
    g, s = nnx.split(m)
    nn = neural_params_from_state(g, s, xs, ys)
    X = np.array([[3.0, 1e-3, 1.1e-3], [0.0, 0.0, 0.0]])
    ref = np.asarray(_forward(m, xs.transform(X).astype(np.float32)))[:, 0] * 3e-3 + 1e-4
    np.testing.assert_allclose(apply(nn, X), ref, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(predict(SpongeModel(nn), X), ref, rtol=1e-5, atol=1e-9)
    # the module view of a model holds the same weights
    model = SpongeModel(nn)
    ones = np.ones((1, 3), np.float32)
    np.testing.assert_allclose(np.asarray(_forward(model.module(), ones))[:, 0], np.asarray(_forward(m, ones))[:, 0],
                               rtol=1e-6)


def test_feedforward_velocity_scalar_jit_scan_vmap():
    model = SpongeModel.init(jax.random.key(0))
    nn = model.params
    v = feedforward_velocity(nn, 5.0, 1e-3, 1.1e-3)
    assert v.shape == ()
    assert float(v) == pytest.approx(float(_apply(nn, np.array([5.0, 1e-3, 1.1e-3], np.float32))), rel=1e-6)
    f = np.linspace(0.0, 10.0, 20, dtype=np.float32)
    z = np.linspace(0.0, 5e-3, 21, dtype=np.float32)

    def body(carry, inp):  # how a controller calls it
        fk, zp, zk = inp
        return carry, feedforward_velocity(carry, fk, zp, zk)

    _, vs = jax.jit(lambda p: jax.lax.scan(body, p, (f, z[:-1], z[1:])))(nn)
    np.testing.assert_allclose(vs, _apply(nn, np.stack([f, z[:-1], z[1:]], -1)), rtol=1e-5, atol=1e-9)
    # the batch and the gradient each one program (jitted), not one per operation
    batched = jax.jit(jax.vmap(feedforward_velocity, in_axes=(None, 0, 0, 0)))(nn, f, z[:-1], z[1:])
    np.testing.assert_allclose(batched, vs, rtol=1e-5, atol=1e-9)
    g = jax.jit(jax.grad(lambda fk: feedforward_velocity(nn, fk, 1e-3, 1e-3)))(2.0)
    assert np.isfinite(g)
    assert len(jax.tree.leaves(nn)) == 10  # a plain pytree: 3 kernels, 3 biases, 4 scaler arrays


def test_predict_rejects_bad_inputs():
    model = SpongeModel.init(jax.random.key(0))
    with pytest.raises(UsageError, match=r"shape \(\.\.\., 3\)"):
        predict(model, np.ones((4, 2)))
    with pytest.raises(UsageError, match="finite"):
        predict(model, np.full((2, 3), np.nan))


_shuffle = jax.jit(shuffle_indices, static_argnums=1)  # as training runs it: one program per size


@pytest.mark.parametrize("n", [1, 7, 4099])
def test_shuffle_indices_is_a_permutation(n):
    p = np.asarray(_shuffle(jax.random.key(3), n))
    np.testing.assert_array_equal(np.sort(p), np.arange(n))
    if n > 100:
        assert not np.array_equal(p, np.asarray(_shuffle(jax.random.key(4), n)))


def test_shuffle_indices_limits():
    with pytest.raises(UsageError, match="2\\*\\*24"):
        shuffle_indices(jax.random.key(0), 2**24)


# ----------------------------------------------------------------- training


def test_loss_decreases_and_history_shapes(small):
    ds = small[0]
    train, state, hist = _trained(small, epochs=2)
    check_history(state)
    assert set(hist) == {"train_loss", "val_loss", "train_mae_mps", "val_mae_mps"}
    assert all(v.shape == (2,) for v in hist.values())
    hist = {k: np.asarray(v) for k, v in hist.items()}
    assert hist["train_loss"][1] < hist["train_loss"][0] and hist["val_loss"][1] < hist["val_loss"][0]
    assert int(state.epoch) == 2 and int(state.diverged_epoch) == -1
    # the trained network beats its own initialisation on held-out data
    X, y = ds.split("test")
    init = SpongeModel.from_train_state(train.trainer, train.trainer.init(jax.random.key(0)), ds.x_scaler, ds.y_scaler)
    trained = SpongeModel.from_train_state(train.trainer, state, ds.x_scaler, ds.y_scaler)
    assert np.mean(np.abs(predict(trained, X) - y)) < 0.9 * np.mean(np.abs(predict(init, X) - y))


def test_deterministic_bitwise(small):
    _, s1, h1 = _trained(small, key=5)
    _, s2, h2 = _trained(small, key=5)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        np.testing.assert_array_equal(a, b)
    for k in h1:
        np.testing.assert_array_equal(h1[k], h2[k])


def test_vmap_over_seeds(small):
    ds, (Xtr, ytr), (Xva, yva) = small
    train, jitted = _train_fn(small, 2)
    keys = jax.random.split(jax.random.key(0), 8)
    states, hist = jax.jit(jax.vmap(train, in_axes=(0, None, None, None, None)))(keys, Xtr, ytr, Xva, yva)
    assert hist["val_loss"].shape == (8, 2)
    check_history(states)
    k0 = np.asarray(jax.tree.leaves(states.params)[0])
    assert k0.shape[0] == 8 and not np.allclose(k0[0], k0[1])
    one, h_one = jitted(keys[3], Xtr, ytr, Xva, yva)
    np.testing.assert_allclose(np.asarray(hist["train_loss"])[3], h_one["train_loss"], rtol=1e-4)
    for a, b in zip(jax.tree.leaves(states.params), jax.tree.leaves(one.params)):
        np.testing.assert_allclose(np.asarray(a)[3], b, rtol=1e-3, atol=1e-5)


def test_nonfinite_loss_is_reported_with_epoch(small):
    _, state, hist = _trained(small, epochs=2, learning_rate=1e38)
    with pytest.raises(SoftforceError, match=r"non-finite at epoch 1\b"):
        check_history(state)
    assert not np.isfinite(hist["train_loss"]).any()
    assert all(np.all(np.isfinite(p)) for p in jax.tree.leaves(state.params))  # last finite params kept


@pytest.mark.parametrize(
    "field,value",
    [("epochs", 0), ("batch_size", -1), ("learning_rate", 0.0), ("lr_decay", -1.0), ("b2", 1.0),
     ("val_fraction", 1.5), ("hidden", ()), ("seed", -3), ("epochs", 2.5), ("scale_target", 1)],
)
def test_config_check(field, value):
    with pytest.raises(UsageError, match=f"TrainConfig.{field}"):
        TrainConfig(**{field: value}).check()


def test_trainer_needs_a_full_batch():
    with pytest.raises(UsageError, match="fewer than batch_size=128"):
        make_trainer(TrainConfig(), 100)


# ----------------------------------------------------------------- checkpoints


@pytest.mark.e2e
def test_checkpoint_round_trip_in_fresh_process(small, tmp_path):
    """A saved model predicts the same bits in a fresh process. In the fast suite: tests/test_online.py's saved
    PI+FF controller (its model inside) resuming bit for bit in a fresh process, and tests/test_checkpoint.py's
    round trips in this process."""
    ds = small[0]
    train, state, _ = _trained(small)
    model = SpongeModel.from_train_state(train.trainer, state, ds.x_scaler, ds.y_scaler, meta={"note": "x"})
    save_model(tmp_path / "ck", model)
    X = ds.X[:50]
    np.save(tmp_path / "X.npy", X)
    here = predict(model, X)
    code = textwrap.dedent(
        f"""
        import numpy as np
        from softforce.model import load_model, predict, feedforward_velocity
        m = load_model({str(tmp_path / 'ck')!r}, hidden=(32, 32))
        X = np.load({str(tmp_path / 'X.npy')!r})
        np.save({str(tmp_path / 'out.npy')!r}, predict(m, X))
        print(m.meta["note"], float(feedforward_velocity(m.params, *X[0])))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), here)
    note, v0 = r.stdout.split()
    assert note == "x" and float(v0) == pytest.approx(float(here[0]), rel=1e-6)
    loaded = load_model(tmp_path / "ck")
    assert loaded.hidden == (32, 32) and loaded.architecture["activation"] == "softsign"


def _saved(tmp_path, model=None):
    d = tmp_path / "ck"
    save_model(d, model or SpongeModel.init(jax.random.key(0)))
    return d


def _resave(d, meta=None, params=None):
    """Rewrite the checkpoint with another header meta or parameters (a consistent file, other content)."""
    ck = checkpoint.load(d / MODEL_FILE, kind="model")
    checkpoint.save(d / MODEL_FILE, ck.tree if params is None else params, meta or ck.meta, kind="model")


def test_checkpoint_is_one_file_with_a_readable_header(tmp_path):
    model = SpongeModel.init(jax.random.key(0), hidden=(8,), meta={"sample_rate_hz": 125.0})
    d = _saved(tmp_path, model)
    assert sorted(p.name for p in d.iterdir()) == [MODEL_FILE]
    header = json.loads((d / MODEL_FILE).read_bytes().split(b"\n", 1)[0])
    assert header["format_version"] == checkpoint.FORMAT_VERSION and header["kind"] == "model"
    assert header["meta"]["architecture"]["hidden"] == [8] and header["meta"]["description"] == {"sample_rate_hz": 125.0}
    assert header["meta"]["scaler"] == {"x_mean": [0.0] * 3, "x_scale": [1.0] * 3, "y_mean": 0.0, "y_scale": 1.0}
    loaded = load_model(d)
    for a, b in zip(jax.tree.leaves(loaded.params), jax.tree.leaves(model.params)):
        assert a.dtype == b.dtype and isinstance(a, jax.Array)
        np.testing.assert_array_equal(a, b)
    assert loaded.meta == {"sample_rate_hz": 125.0}


def test_checkpoint_errors(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        load_model(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UsageError, match="model.ckpt is missing"):
        load_model(tmp_path / "empty")

    d = _saved(tmp_path)
    with pytest.raises(UsageError, match=r"hidden layers \[32, 32\], but \[64, 64\] were expected"):
        load_model(d, hidden=(64, 64))

    ck = checkpoint.load(d / MODEL_FILE, kind="model")
    _resave(d, meta=dict(ck.meta, architecture=dict(ck.meta["architecture"], activation="relu")))
    with pytest.raises(UsageError, match="different architecture"):
        load_model(d)

    d = _saved(tmp_path)
    _resave(d, meta=dict(ck.meta, architecture=dict(ck.meta["architecture"], hidden=[16, 32])))
    with pytest.raises(UsageError, match=r"holds a tree of another structure: leaf kernels/0 is float32 of shape \(3, 16\)"):
        load_model(d)

    d = _saved(tmp_path)
    _resave(d, meta={"description": {}})
    with pytest.raises(UsageError, match="architecture needs hidden"):
        load_model(d)

    tree = ck.tree
    for name, value, match in [("y_scale", np.zeros((), np.float32), "scales must be > 0"),
                               ("x_mean", np.full(3, np.nan, np.float32), "non-finite parameters")]:
        d = _saved(tmp_path)
        _resave(d, params=dict(tree, **{name: value}))
        with pytest.raises(UsageError, match=match):
            load_model(d)

    d = _saved(tmp_path)
    blob = bytearray((d / MODEL_FILE).read_bytes())
    blob[-10] ^= 0xFF
    (d / MODEL_FILE).write_bytes(bytes(blob))
    with pytest.raises(UsageError, match="is corrupt or truncated: the leaves do not match the header's SHA-256"):
        load_model(d)


def test_a_checkpoint_of_the_previous_format_says_to_retrain(tmp_path):
    """model.json + model.npz (format_version 1, written before softforce.checkpoint): refused with the way out."""
    d = tmp_path / "old"
    d.mkdir()
    (d / "model.json").write_text(json.dumps({"format_version": 1, "softforce_version": "0.1.0"}))
    np.savez(d / "model.npz", kernel_0=np.zeros((3, 32), np.float32))
    with pytest.raises(UsageError) as e:
        load_model(d)
    msg = str(e.value)
    assert "previous format (model.json + model.npz, format_version 1)" in msg and "format_version 2" in msg
    assert "retrain the model (softforce train" in msg and "\n" not in msg
    (d / MODEL_FILE).write_bytes((d / "model.npz").read_bytes())  # an .npz under the new name
    with pytest.raises(UsageError, match=r"is an .npz of the previous format \(format_version 1\).*retrain"):
        load_model(d)


# ----------------------------------------------------------------- run_train end to end


def _arrays(d):
    return {k: np.asarray(v) for k, v in checkpoint.load(d / "model" / MODEL_FILE, kind="model").leaves.items()}


def test_run_train_end_to_end_deterministic_and_resumable(log_file, tmp_path):
    cfg = TrainConfig(epochs=4, batch_size=32, chunk_epochs=2, seed=3)
    s1 = run_train([log_file], tmp_path / "a", cfg, progress=False, keep_worse=True)
    out = tmp_path / "a"
    for name in ["history.csv", "metrics.json", "manifest.json", "model/model.ckpt",
                 "inputs_filtered.png", "features_scaled.png", "loss.png", "predictions.png", "train_state.ckpt"]:
        assert (out / name).is_file(), name
    assert not list(out.rglob(".*tmp*")) and not (out / ".softforce.lock").exists()
    lines = (out / "history.csv").read_text().splitlines()
    assert lines[0] == "epoch,train_loss,val_loss,train_mae_mps,val_mae_mps" and len(lines) == 5
    metrics = json.loads((out / "metrics.json").read_text())
    for k in ("test_mae_mps", "test_max_abs_error_mps", "n_samples", "n_train", "n_test"):
        assert k in metrics
    assert s1["metrics"]["test_mae_mps"] == metrics["test_mae_mps"] and s1["resumed_from_epoch"] == 0
    model = load_model(out / "model")
    X = np.array([[2.0, 1e-3, 1.2e-3]])
    assert np.isfinite(predict(model, X)).all()

    # same seed -> bitwise identical; a shorter run continued to 4 epochs -> the same again
    run_train([log_file], tmp_path / "b", cfg, progress=False, plots=False, keep_worse=True)
    run_train([log_file], tmp_path / "c", TrainConfig(epochs=2, batch_size=32, chunk_epochs=2, seed=3), progress=False, plots=False,
              keep_worse=True)
    s3 = run_train([log_file], tmp_path / "c", cfg, progress=False, plots=False, keep_worse=True)
    assert s3["resumed_from_epoch"] == 2

    # a run killed after its first chunk resumes from the state saved atomically in DIR
    import softforce.jobs.train as train_module

    real_save = train_module._save_state

    def save_then_die(*args, **kwargs):
        real_save(*args, **kwargs)
        raise KeyboardInterrupt

    train_module._save_state = save_then_die
    try:
        with pytest.raises(KeyboardInterrupt):
            run_train([log_file], tmp_path / "d", cfg, progress=False, plots=False, keep_worse=True)
    finally:
        train_module._save_state = real_save
    assert not (tmp_path / "d" / "model").exists() and not (tmp_path / "d" / ".softforce.lock").exists()
    s4 = run_train([log_file], tmp_path / "d", cfg, progress=False, plots=False, keep_worse=True)
    assert s4["resumed_from_epoch"] == 2

    a = _arrays(tmp_path / "a")
    for other in ("b", "c", "d"):
        b = _arrays(tmp_path / other)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
        assert (tmp_path / other / "history.csv").read_text() == (out / "history.csv").read_text()


def test_train_main_and_errors(log_file, tmp_path, capsys):
    parser = add_train_arguments(argparse.ArgumentParser())
    # 2 epochs: the chunk program of test_run_train_end_to_end_deterministic_and_resumable's run (same log, same loop)
    args = parser.parse_args(["--data", str(log_file), "--out", str(tmp_path / "o"), "--epochs", "2",
                              "--batch-size", "32", "--seed", "3", "--no-progress", "--no-plots", "--keep-worse"])
    assert train_main(args) == 0
    assert "test MAE" in capsys.readouterr().out
    bad = parser.parse_args(["--data", str(log_file), "--out", str(tmp_path / "o2"), "--epochs", "0"])
    with pytest.raises(UsageError, match="TrainConfig.epochs"):
        train_main(bad)
    with pytest.raises(UsageError, match="cannot read log"):
        run_train([tmp_path / "missing.csv"], tmp_path / "o3", TrainConfig(epochs=1), progress=False)
    with pytest.raises(SoftforceError, match="non-finite at epoch 1"):
        run_train([log_file], tmp_path / "o4", TrainConfig(epochs=2, batch_size=32, learning_rate=1e38), progress=False)
    assert not (tmp_path / "o4" / "model").exists()


@pytest.mark.slow
def test_quality_target_on_synthetic_study_sized_data(tmp_path):
    """300 epochs on ~60,000 synthetic samples: held-out test MAE <= 1e-4 m/s (about 20 s)."""
    path = tmp_path / "study.csv"
    synthetic_log(seed=0).write(path)
    s = run_train([path], tmp_path / "out", TrainConfig(), progress=False)
    assert s["metrics"]["test_mae_mps"] <= 1.0e-4, s["metrics"]


_SEEDS_SCRIPT = """
import sys, jax, numpy as np
from softforce.dataset import make_dataset
from softforce.jobs.synthetic import synthetic_log
from softforce.training import TrainConfig, train_seeds
ds = make_dataset(synthetic_log(n_trials=2, n_samples=400, seed=0), seed=0)
(X, y), (Xv, yv) = ds.scaled("train"), ds.scaled("val")
states, hist = train_seeds(TrainConfig(epochs=3, batch_size=32), jax.random.split(jax.random.key(0), 4), X, y, Xv, yv)
leaves = jax.tree.leaves(states.params)
print("SHARDS", len(leaves[0].sharding.device_set))
np.savez(sys.argv[1], val=np.asarray(hist["val_mae_mps"]), *[np.asarray(a) for a in leaves])
"""


@pytest.mark.e2e
def test_train_seeds_shards_over_devices_to_float32_rounding(tmp_path, run_on_devices, capsys):
    """`train_seeds` over 1 device and 4 (a fresh process). In the fast suite: `test_vmap_over_seeds` (the seeds'
    vmap equals each seed alone) and tests/test_collect.py's two devices against one (sharding over devices)."""
    assert len(jax.devices()) == 1  # the test's own process runs the one-device case: one subprocess fewer
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["-", str(tmp_path / "d1.npz")])
        exec(_SEEDS_SCRIPT, {"__name__": "__seeds__"})  # noqa: S102 - the subprocess's own script, run here
    assert "SHARDS 1" in capsys.readouterr().out
    out[1] = dict(np.load(tmp_path / "d1.npz"))
    assert "SHARDS 2" in run_on_devices(_SEEDS_SCRIPT, 2, tmp_path / "d2.npz")
    out[2] = dict(np.load(tmp_path / "d2.npz"))
    assert out[1]["val"].shape == (4, 3)
    for k in out[1]:
        np.testing.assert_allclose(out[1][k], out[2][k], rtol=1e-6, atol=1e-7, err_msg=k)
