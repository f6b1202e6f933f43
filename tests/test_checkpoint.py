"""The one checkpoint format (`softforce.checkpoint`): exact round trips, and one clear error for every bad file.

Round trips cover every leaf type a saved pytree holds (arrays of each dtype, PRNG keys, Python
scalars, nnx state, optax state, None subtrees). Bad files are made by hand (versions, kind,
structure) and by hypothesis (truncated, flipped, random bytes, edited headers, payloads of
other leaves with a consistent checksum); each must be refused with one `UsageError` line naming
the file, or load as what the header says. The model's and the training state's loaders are
fuzzed the same way (they moved here from test_fuzz.py with the format).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softforce import checkpoint
from softforce._version import __version__
from softforce.errors import UsageError
from softforce.jobs import train as train_mod
from softforce.model import MODEL_FILE, SpongeModel, load_model, save_model
from softforce.training import HISTORY_KEYS, TrainConfig, make_trainer

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _same(a, b):
    """Leaf-wise equal in value, dtype and type (Python scalars stay Python scalars; keys stay keys)."""
    la, ta = jax.tree.flatten(a)
    lb, tb = jax.tree.flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert type(x) is type(y) or (isinstance(x, jax.Array) and isinstance(y, jax.Array)), (type(x), type(y))
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            assert x.dtype == y.dtype
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _split(path):
    line, payload = Path(path).read_bytes().split(b"\n", 1)
    return json.loads(line), payload


def _write(path, header, payload):
    Path(path).write_bytes(json.dumps(header).encode() + b"\n" + payload)


# --------------------------------------------------------------------------- round trips


def test_every_leaf_type_round_trips_exactly(tmp_path):
    tree = {
        "arrays": {d: (np.arange(6) % 2 if d == "bool" else np.arange(6) - 2).astype(d).reshape(2, 3)
                   for d in ("bool", "int8", "uint16", "int32", "int64", "float16", "float32", "float64")},
        "jax": (jnp.linspace(0.0, 1.0, 5), jnp.full((), 7, jnp.int32), jnp.zeros((0, 3))),
        "python": {"f": 1e-3, "i": -(2**62), "b": True},
        "keys": [jax.random.key(3), jax.random.split(jax.random.key(4, impl="rbg"), 2)],
        "none": None,
        "deep": {"a": {"b": {"c": [np.float32(2.5)]}}},
    }
    path = checkpoint.save(tmp_path / "t.ckpt", tree, {"note": "every leaf"}, kind="test")
    ck = checkpoint.load(path, kind="test")
    back = ck.restore(tree)
    _same(back["python"], tree["python"])
    _same(back["keys"], tree["keys"])
    _same(back["jax"], tree["jax"])
    for d, a in tree["arrays"].items():
        assert isinstance(back["arrays"][d], np.ndarray) and back["arrays"][d].dtype == a.dtype
        np.testing.assert_array_equal(back["arrays"][d], a)
    assert back["none"] is None and float(back["deep"]["a"]["b"]["c"][0]) == 2.5
    assert ck.meta == {"note": "every leaf"}
    header, payload = _split(path)
    assert header["format"] == checkpoint.FORMAT and header["format_version"] == checkpoint.FORMAT_VERSION == 2
    assert header["softforce_version"] == __version__ and header["kind"] == "test"
    assert header["payload_sha256"] == hashlib.sha256(payload).hexdigest()
    assert {"path": ["python", "f"], "shape": [], "dtype": "python:float"} in header["leaves"]
    assert serialization.msgpack_restore(payload)["python"] == {"f": 1e-3, "i": -(2**62), "b": True}  # plain msgpack


def test_training_state_round_trips_and_trains_on_identically(tmp_path):
    """An nnx/optax TrainState with its PRNG key: restored, the next epochs are bitwise those of the original."""
    trainer = make_trainer(TrainConfig(batch_size=8, hidden=(4,)), 32)
    run = jax.jit(trainer.run, static_argnums=5)  # one program, as softforce train runs it
    X = np.random.default_rng(1).normal(size=(32, 3)).astype(np.float32)
    y = X[:, 0] * 0.5
    state, _ = run(trainer.init(jax.random.key(0)), X, y, X, y, 2)
    checkpoint.save(tmp_path / "s.ckpt", state, kind="train_state")
    back = checkpoint.load(tmp_path / "s.ckpt", kind="train_state").restore(trainer.init(jax.random.key(9)))
    _same(back, state)
    a, ha = run(state, X, y, X, y, 2)
    b, hb = run(back, X, y, X, y, 2)
    _same(a, b)
    _same(ha, hb)


def test_restore_a_subtree_and_the_raw_tree(tmp_path):
    tree = {"params": {"w": jnp.ones(3), "g": 0.5}, "state": {"n": jnp.zeros((), jnp.int32)}}
    ck = checkpoint.load(checkpoint.save(tmp_path / "c.ckpt", tree, kind="x"), kind="x")
    _same(ck.restore({"n": jnp.ones((), jnp.int32)}, at=("state",)), tree["state"])
    raw = ck.tree
    assert sorted(raw) == ["params", "state"] and raw["params"]["g"] == 0.5
    assert isinstance(raw["params"]["w"], np.ndarray)


def test_save_is_atomic_and_refuses_what_it_cannot_write(tmp_path):
    path = checkpoint.save(tmp_path / "a.ckpt", {"w": np.ones(2)}, kind="x")
    before = path.read_bytes()
    for tree, meta, match in [
        ({"s": np.array(["a"])}, None, "cannot save the leaf s of type ndarray and dtype <U1"),
        ({"o": np.array([object()])}, None, "dtype object"),
        ({"c": np.ones(2, np.complex64)}, None, "complex64"),
        ({"i": 2**70}, None, "cannot save"),
        ({"w": np.ones(2)}, {"bad": object()}, "meta must be JSON-ready"),
        (np.ones(2), None, "cannot save a bare leaf"),
    ]:
        with pytest.raises(UsageError, match=match):
            checkpoint.save(path, tree, meta, kind="x")
        assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ckpt"]  # no temporary left behind


# --------------------------------------------------------------------------- refusals, made by hand


@pytest.fixture
def saved(tmp_path):
    tree = {"w": jnp.ones((2, 3)), "b": jnp.zeros(3), "gain": 1e-3, "key": jax.random.key(0)}
    return checkpoint.save(tmp_path / "m.ckpt", tree, {"n": 1}, kind="model"), tree


def _refused(path, match, kind="model", template=None):
    with pytest.raises(UsageError) as e:
        ck = checkpoint.load(path, kind=kind, regenerate="retrain it")
        if template is not None:
            ck.restore(template)
    msg = str(e.value)
    assert str(path) in msg and "\n" not in msg, msg
    assert f"this softforce {__version__} reads format_version 2" in msg, msg
    assert __import__("re").search(match, msg), msg
    return msg


def test_versions_and_kind_are_named(saved):
    path, tree = saved
    header, payload = _split(path)
    _write(path, dict(header, format_version=3, softforce_version="9.9"), payload)
    _refused(path, r"format_version 3, written by softforce '9.9'; .* is of a newer format; upgrade softforce")
    _write(path, dict(header, format_version=1), payload)
    _refused(path, r"format_version 1, .* is of an older format, which this softforce no longer reads; retrain it")
    _write(path, dict(header, format_version="2"), payload)
    _refused(path, "format_version must be an integer")
    _write(path, header, payload)
    _refused(path, "holds a 'model', not a 'controller'", kind="controller")
    with open(path, "wb") as f:
        np.savez(f, w=np.ones(2))  # the previous format's .npz
    _refused(path, r"is an .npz of the previous format \(format_version 1\), which this softforce no longer reads; retrain")
    _refused(path.with_name("none.ckpt"), "does not exist")


def test_corrupt_and_truncated_files(saved):
    path, tree = saved
    header, payload = _split(path)
    path.write_bytes(json.dumps(header).encode() + b"\n" + payload[:-1])
    _refused(path, r"is corrupt or truncated: \d+ bytes of leaves, the header says \d+")
    flipped = bytearray(payload)
    flipped[3] ^= 0x10
    _write(path, header, bytes(flipped))
    _refused(path, "the leaves do not match the header's SHA-256")
    path.write_bytes(b"garbage without a header")
    _refused(path, "is not a softforce checkpoint")
    # a consistent checksum over leaves that disagree with the header's list
    other = serialization.msgpack_serialize({"w": np.ones((2, 3), np.float64)})
    _write(path, dict(header, payload_bytes=len(other), payload_sha256=hashlib.sha256(other).hexdigest()), other)
    _refused(path, r"the leaf (b|gain|key) listed in the header is missing")
    leaves = [dict(e, dtype="float32") if e["path"] == ["w"] else e for e in header["leaves"]]
    _write(path, dict(header, leaves=leaves[:1]), payload)
    _refused(path, "the leaves hold 4 values, the header lists 1")


def test_a_tree_of_another_structure_is_named(saved):
    path, tree = saved
    _refused(path, r"another structure: 1 expected leaves are missing \(extra\)", template=dict(tree, extra=jnp.ones(1)))
    _refused(path, r"another structure: 1 leaves that the expected tree lacks \(key\)",
             template={k: v for k, v in tree.items() if k != "key"})
    _refused(path, r"leaf w is float32 of shape \(3, 2\) in the expected tree, float32 of shape \(2, 3\) in the file",
             template=dict(tree, w=jnp.ones((3, 2))))
    _refused(path, r"leaf b is int32 of shape \(3,\) in the expected tree, float32", template=dict(tree, b=jnp.zeros(3, jnp.int32)))
    _refused(path, r"leaf gain is python:int of shape \(\) in the expected tree, python:float", template=dict(tree, gain=1))
    _refused(path, r"leaf key is key<rbg>", template=dict(tree, key=jax.random.key(0, impl="rbg")))


# --------------------------------------------------------------------------- refusals, fuzzed


@st.composite
def damaged(draw, good: bytes):
    """The bytes of a good checkpoint with one or two damages."""
    blob = good
    for kind in draw(st.lists(st.sampled_from(["truncate", "flip", "random", "header", "leaves", "payload"]),
                              min_size=1, max_size=2)):
        line, _, payload = blob.partition(b"\n")
        if kind == "truncate" and blob:
            blob = blob[: draw(st.integers(0, len(blob) - 1))]
        elif kind == "flip" and blob:
            b = bytearray(blob)
            b[draw(st.integers(0, len(b) - 1))] ^= 1 << draw(st.integers(0, 7))
            blob = bytes(b)
        elif kind == "random":
            blob = draw(st.binary(max_size=300))
        else:
            try:
                header = json.loads(line)
            except ValueError:
                continue
            if not isinstance(header, dict):
                continue
            if kind == "header":
                key = draw(st.sampled_from(["format", "format_version", "kind", "payload_bytes", "payload_sha256",
                                            "leaves", "meta", "softforce_version"]))
                header[key] = draw(st.sampled_from([None, 0, 1, 2, 3, -1, True, 2.0, "x", [], {}, [[]], 10**30]))
            elif kind == "leaves" and isinstance(header.get("leaves"), list) and header["leaves"]:
                i = draw(st.integers(0, len(header["leaves"]) - 1))
                entry = dict(header["leaves"][i]) if isinstance(header["leaves"][i], dict) else {}
                field = draw(st.sampled_from(["path", "shape", "dtype", "impl"]))
                entry[field] = draw(st.sampled_from([[], [0], ["kernels", 9], [-1], [3, 3], "float64", "python:int",
                                                     "key<fry>", "bool", "rbg", None, 5]))
                header["leaves"][i] = entry
            elif kind == "payload":  # other leaves, with a checksum that matches them
                tree = serialization.msgpack_restore(payload) if payload else {}
                if isinstance(tree, dict) and tree:
                    k = draw(st.sampled_from(sorted(tree, key=str)))
                    tree[k] = draw(st.sampled_from([np.zeros((1,), np.float32), np.full(3, np.nan, np.float32), 1.5,
                                                    {"x": np.zeros(2)}, np.zeros(3, np.int64), None]))
                payload = serialization.msgpack_serialize(tree)
                header.update(payload_bytes=len(payload), payload_sha256=hashlib.sha256(payload).hexdigest())
            blob = json.dumps(header).encode() + b"\n" + payload
    return blob


@pytest.fixture(scope="module")
def good_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("model") / "model"
    save_model(d, SpongeModel.init(jax.random.key(0), hidden=(4,)))
    return (d / MODEL_FILE).read_bytes()


@FUZZ
@given(data=st.data())
def test_load_model_refuses_damaged_checkpoints(good_model, data):
    blob = data.draw(damaged(good_model))
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "model"
        folder.mkdir()
        (folder / MODEL_FILE).write_bytes(blob)
        try:
            model = load_model(folder)
        except UsageError as e:
            assert str(e) and "\n" not in str(e) and str(folder) in str(e)
        else:  # only harmless damage (e.g. a flipped bit in a header string): what loads is sound
            p = model.params
            sizes = (3, *model.hidden, 1)
            assert [np.shape(w) for w in p.kernels] == list(zip(sizes[:-1], sizes[1:]))
            assert all(np.all(np.isfinite(np.asarray(a))) for a in (*p.kernels, *p.biases, p.x_mean, p.x_scale))
            assert np.all(np.asarray(p.x_scale) > 0) and float(p.y_scale) > 0


@pytest.fixture(scope="module")
def train_state(tmp_path_factory):
    trainer = make_trainer(TrainConfig(batch_size=4, hidden=(4,)), 16)
    template = trainer.init(jax.random.key(0))
    path = tmp_path_factory.mktemp("state") / train_mod.STATE_FILE
    train_mod._save_state(path, template.replace(epoch=jnp.full((), 2, jnp.int32)),
                          {k: [0.5, 0.25] for k in HISTORY_KEYS}, "fp")
    return template, path.read_bytes()


def test_train_state_round_trip_and_stale_fingerprint(train_state, tmp_path):
    template, good = train_state
    path = tmp_path / train_mod.STATE_FILE
    path.write_bytes(good)
    state, history = train_mod._load_state(path, template, "fp")
    assert int(state.epoch) == 2 and history == {k: [0.5, 0.25] for k in HISTORY_KEYS}
    assert train_mod._load_state(path, template, "other data") is None
    assert train_mod._load_state(tmp_path / "absent.ckpt", template, "fp") is None


def test_a_training_state_of_the_previous_format_is_not_resumed(train_state, tmp_path, capsys):
    template, _ = train_state
    np.savez(tmp_path / "train_state.npz", leaf_000=np.zeros(3))
    assert train_mod._load_state(tmp_path / train_mod.STATE_FILE, template, "fp") is None
    err = capsys.readouterr().err
    assert "train_state.npz is a training state of the previous format (format_version 1)" in err
    assert "training starts afresh" in err


@FUZZ
@given(data=st.data())
def test_train_resume_ignores_damaged_states(train_state, data):
    template, good = train_state
    blob = data.draw(damaged(good))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / train_mod.STATE_FILE
        path.write_bytes(blob)
        loaded = train_mod._load_state(path, template, "fp")
    if loaded is not None:  # harmless damage only: the state has the template's structure
        state, history = loaded
        assert jax.tree.structure(state) == jax.tree.structure(template)
        assert all(len(v) == int(state.epoch) for v in history.values())
        for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(template)):
            assert np.shape(a) == np.shape(b)
