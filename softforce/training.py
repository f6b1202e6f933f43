"""Training the neural sponge model: `TrainConfig`, and the training loop as pure functions.

The study's recipe (Keras, reproduced here): log-cosh loss; Adamax (lr 1e-3, beta1 0.9,
beta2 0.999) with Keras' time decay ``lr / (1 + 1e-4 * iteration)``; 300 epochs of
minibatches of 128, reshuffled every epoch. One deviation, on by default
(``TrainConfig.scale_target``): the target velocity is standardised with its training-split
mean and std, as the inputs are (the study fed m/s targets of ~1e-3 to the net; with Adamax at
lr 1e-3 such targets cannot reach 1e-4 m/s).

`make_train` is a pure function of a key and the scaled data, one jit for the whole loop,
vmappable over seeds; `train_seeds` shards seeds over devices. `softforce.jobs.train` runs it
in resumable chunks and writes the checkpoint (`softforce.model.save_model`)::

    ds = softforce.dataset.make_dataset(logs)
    (X_tr, y_tr), (X_va, y_va) = ds.scaled("train"), ds.scaled("val")
    train = make_train(TrainConfig(), n_train=len(y_tr), target_scale_mps=ds.y_scaler.scale)
    state, history = jax.jit(train)(jax.random.key(0), X_tr, y_tr, X_va, y_va)
    check_history(state)                          # SoftforceError on a non-finite loss
    model = SpongeModel.from_train_state(train.trainer, state, ds.x_scaler, ds.y_scaler)
    states, histories = jax.jit(jax.vmap(train, in_axes=(0, None, None, None, None)))(
        jax.random.split(jax.random.key(0), 8), X_tr, y_tr, X_va, y_va)   # 8 seeds at once
    states, histories = train_seeds(TrainConfig(), jax.random.split(jax.random.key(0), 8),
                                    X_tr, y_tr, X_va, y_va)                # the same, over all devices

Examples:
  >>> import jax, numpy as np
  >>> X, y = np.zeros((64, 3), np.float32), np.zeros(64, np.float32)
  >>> train = make_train(TrainConfig(epochs=2, batch_size=32), n_train=64)
  >>> state, history = jax.jit(train)(jax.random.key(0), X, y, X[:8], y[:8])
  >>> int(state.epoch), history["train_loss"].shape
  (2, (2,))
"""

from __future__ import annotations

import dataclasses
import typing
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from .config import check_fields
from .errors import SoftforceError, UsageError
from .jit import eager_jit
from .model import SpongeMLP

__all__ = [
    "HISTORY_KEYS",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "make_trainer",
    "make_train",
    "train_seeds",
    "seeds_train_fn",
    "check_history",
    "shuffle_indices",
]

HISTORY_KEYS = ("train_loss", "val_loss", "train_mae_mps", "val_mae_mps")
"""The per-epoch history's columns: log-cosh losses (scaled target) and MAEs (m/s)."""


# --------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings; the defaults are the study's.

    Attributes:
      epochs: passes over the training split (300).
      batch_size: minibatch size (128); the last partial batch of an epoch is dropped
        (each epoch reshuffles, so every sample is used).
      learning_rate: Adamax learning rate (1e-3).
      lr_decay: Keras time decay: lr / (1 + lr_decay * iteration) (1e-4).
      b1: Adamax first-moment decay (0.9).
      b2: Adamax second-moment decay (0.999).
      seed: seed of the weights, the shuffling and the data split.
      val_fraction: fraction of the non-test samples used for validation (0.2).
      test_fraction: fraction of all samples held out for test (0.2).
      hidden: hidden layer widths ((32, 32)).
      scale_target: standardise the target velocity (True; the study did not, see
        the module docstring).
      cutoff_hz: cutoff (Hz) of the zero-phase low-pass of position and force (0.5).
      filter_order: order of that low-pass (2).
      drop_contact_lost: drop samples flagged contact_lost from the dataset (False).
      chunk_epochs: epochs per jitted chunk in `softforce.jobs.train.run_train` (progress,
        resumption); does not change the results.
      device: where `softforce.jobs.train.run_train` trains: ``"cpu"`` (the default: one seed of this
        small network trains as fast on the host as on an H100, and the stage's small eager
        operations run faster there; timings in docs/performance.md) or ``"default"`` (JAX's
        default device).
    """

    epochs: int = 300
    batch_size: int = 128
    learning_rate: float = 1e-3
    lr_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999
    seed: int = 0
    val_fraction: float = 0.2
    test_fraction: float = 0.2
    hidden: tuple[int, ...] = (32, 32)
    scale_target: bool = True
    cutoff_hz: float = 0.5
    filter_order: int = 2
    drop_contact_lost: bool = False
    chunk_epochs: int = 10
    device: typing.Literal["cpu", "default"] = "cpu"

    def __post_init__(self):
        check_fields(self)
        self.check()

    def check(self) -> "TrainConfig":
        """Raise `UsageError` naming the first field out of its range; returns self."""
        def integer(name, lo, hi=None):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
                rng = f">= {lo}" if hi is None else f"in {lo}..{hi}"
                raise UsageError(f"TrainConfig.{name} must be an integer {rng} (got {v!r})")

        def number(name, lo, hi, lo_incl=False, hi_incl=False):
            v = getattr(self, name)
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and np.isfinite(v)
            ok = ok and (v >= lo if lo_incl else v > lo) and (hi is None or (v <= hi if hi_incl else v < hi))
            if not ok:
                lb = "[" if lo_incl else "("
                rb = "]" if hi_incl else ")"
                raise UsageError(f"TrainConfig.{name} must be a number in {lb}{lo}, {'inf' if hi is None else hi}{rb} (got {v!r})")

        integer("epochs", 1, 10**6)
        integer("batch_size", 1, 2**24 - 1)
        integer("seed", 0, 2**32 - 1)
        integer("chunk_epochs", 1, 10**6)
        integer("filter_order", 1, 8)
        number("learning_rate", 0.0, None)
        number("lr_decay", 0.0, None, lo_incl=True)
        number("b1", 0.0, 1.0, lo_incl=True)
        number("b2", 0.0, 1.0, lo_incl=True)
        number("val_fraction", 0.0, 1.0)
        number("test_fraction", 0.0, 1.0)
        number("cutoff_hz", 0.0, None)
        if (not isinstance(self.hidden, tuple) or not self.hidden or len(self.hidden) > 16
                or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or not 1 <= h <= 4096 for h in self.hidden)):
            raise UsageError(f"TrainConfig.hidden must be 1 to 16 layer widths, integers in 1..4096 (got {self.hidden!r})")
        if self.device not in ("cpu", "default"):
            raise UsageError(f"TrainConfig.device must be 'cpu' or 'default' (got {self.device!r})")
        for name in ("scale_target", "drop_contact_lost"):
            if not isinstance(getattr(self, name), bool):
                raise UsageError(f"TrainConfig.{name} must be true or false (got {getattr(self, name)!r})")
        return self


# --------------------------------------------------------------------------- training


@struct.dataclass
class TrainState:
    """Carry of the training loop (a pytree; `softforce.jobs.train` saves it between chunks).

    Attributes:
      params: the network's nnx state (its `nnx.Param`s).
      opt_state: Adamax state.
      key: base PRNG key; epoch e shuffles with ``fold_in(key, e)``.
      epoch: epochs done (int32).
      diverged_epoch: 0-based epoch whose loss was first non-finite, -1 if none; from
        then on the params stay at the last finite epoch's and the history is NaN.
    """

    params: typing.Any
    opt_state: typing.Any
    key: jax.Array
    epoch: jax.Array
    diverged_epoch: jax.Array


class Trainer(NamedTuple):
    """The pure pieces of the training loop (from `make_trainer`).

    Attributes:
      graphdef: the `SpongeMLP` graph definition (nnx.merge it with ``state.params``).
      init: ``init(key) -> TrainState``.
      run: ``run(state, X_train, y_train, X_val, y_val, n_epochs) -> (state, history)``;
        n_epochs is static; history maps `HISTORY_KEYS` to arrays of shape (n_epochs,).
      optimizer: the optax transformation.
    """

    graphdef: typing.Any
    init: typing.Callable
    run: typing.Callable
    optimizer: optax.GradientTransformation


def _mix32(h):
    """A 32-bit integer hash (murmur3's finaliser)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _divmod_small(x, d: int):
    """``(x // d, x % d)`` for int32 ``0 <= x < 2**24`` and a constant d, without integer division.

    XLA's CPU integer division does not vectorise; a float32 estimate (off by at most
    one, as x is exact in float32) and an integer correction do.
    """
    q = jnp.floor(x.astype(jnp.float32) * np.float32(1.0 / d)).astype(jnp.int32)
    r = x - q * d
    q, r = jnp.where(r < 0, q - 1, q), jnp.where(r < 0, r + d, r)
    q, r = jnp.where(r >= d, q + 1, q), jnp.where(r >= d, r - d, r)
    return q, r


def shuffle_indices(key, n: int, rounds: int = 4):
    """A pseudorandom permutation of ``range(n)`` drawn from `key`, without sorting.

    ``jax.random.permutation`` sorts, which took ~35 ms for 38,400 indices on a
    2-core CPU, more than the epoch it shuffles. This is a keyed bijection instead: a
    `rounds`-round alternating-radix Feistel network on Z_a x Z_b (a = ceil(sqrt(n)),
    b = ceil(n / a)) with cycle walking back into [0, n) (Black & Rogaway, "Ciphers
    with arbitrary finite domains", 2002), with murmur3's finaliser as round function;
    elementwise and vectorised, well under a millisecond for 38,400 indices.

    Args:
      key: a PRNG key.
      n: static size, 1 <= n < 2**24.
      rounds: Feistel rounds (even, >= 2; 4 by default, as Luby-Rackoff).

    Returns:
      int32 array of shape (n,), a permutation of 0..n-1.

    Examples:
      >>> import jax
      >>> perm = shuffle_indices(jax.random.key(0), 10)
      >>> sorted(perm.tolist()) == list(range(10))
      True
    """
    if not 1 <= n < 2**24:
        raise UsageError(f"shuffle_indices supports 1 <= n < 2**24 samples (got {n})")
    return _shuffle_indices(key, n, rounds)


@eager_jit(static_argnums=(1, 2))  # called eagerly, one program, not one per operation
def _shuffle_indices(key, n: int, rounds: int):
    a = int(np.ceil(np.sqrt(n)))
    b = -(-n // a)
    round_keys = jax.random.bits(key, (rounds,), jnp.uint32)

    def encrypt(x):
        ra, rb = a, b
        for i in range(rounds):
            left, right = _divmod_small(x, rb)  # left in Z_ra, right in Z_rb
            h = _mix32(right.astype(jnp.uint32) * jnp.uint32(0x9E3779B1) ^ round_keys[i])
            f = (((h >> 16) * jnp.uint32(ra)) >> 16).astype(jnp.int32)  # in [0, ra)
            w = left + f
            w = jnp.where(w >= ra, w - ra, w)
            x = right * ra + w  # now radices (rb, ra)
            ra, rb = rb, ra
        return x

    x = encrypt(jnp.arange(n, dtype=jnp.int32))
    return jax.lax.while_loop(lambda x: jnp.any(x >= n), lambda x: jnp.where(x >= n, encrypt(x), x), x)


_UNROLL = 1  # lax.scan unroll of the minibatch loop (larger: slower compile, no clear gain on 2 cores)
_EVAL_CHUNK = 1024  # validation samples per chunk: activations stay in cache when vmapped over seeds


def _schedule(config: TrainConfig):
    lr, decay = config.learning_rate, config.lr_decay
    return lambda count: lr / (1.0 + decay * count)


def make_trainer(config: TrainConfig, n_train: int, target_scale_mps: float = 1.0, n_inputs: int = 3) -> Trainer:
    """Build the pure, jittable, vmappable training loop.

    Args:
      config: `TrainConfig` (checked here).
      n_train: samples in the training split (needs >= batch_size).
      target_scale_mps: the target's scale (m/s per scaled unit), to report MAE in m/s.
      n_inputs: input features (3).

    Returns:
      A `Trainer`. Data passed to ``run`` is scaled: X (n, 3), y (n,), float32.
    """
    config.check()
    if isinstance(n_train, bool) or not isinstance(n_train, (int, np.integer)) or n_train < config.batch_size:
        raise UsageError(
            f"the training split has {n_train} samples, fewer than batch_size={config.batch_size}; "
            f"lower the batch size or add data"
        )
    n_train = int(n_train)
    batch = config.batch_size
    steps = n_train // batch
    y_scale = float(np.asarray(target_scale_mps))
    tx = optax.adamax(_schedule(config), b1=config.b1, b2=config.b2)
    hidden = tuple(config.hidden)
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: SpongeMLP(n_inputs, hidden, rngs=nnx.Rngs(0))))

    def forward(params, x):
        return nnx.merge(graphdef, params)(x)[..., 0]

    def loss_fn(params, xb, yb):
        err = forward(params, xb) - yb
        return jnp.mean(optax.log_cosh(err)), jnp.mean(jnp.abs(err))

    def evaluate(params, Xv, yv):
        """Mean log-cosh loss and MAE over a whole split, in chunks that stay in cache."""
        n = Xv.shape[0]
        chunk = min(_EVAL_CHUNK, n)
        n_chunks = -(-n // chunk)
        pad = n_chunks * chunk - n
        Xc = jnp.pad(Xv, ((0, pad), (0, 0))).reshape(n_chunks, chunk, Xv.shape[1])
        yc = jnp.pad(yv, (0, pad)).reshape(n_chunks, chunk)
        wc = (jnp.arange(n_chunks * chunk) < n).astype(yv.dtype).reshape(n_chunks, chunk)

        def body(acc, xs):
            xb, yb, wb = xs
            err = forward(params, xb) - yb
            return (acc[0] + jnp.sum(wb * optax.log_cosh(err)), acc[1] + jnp.sum(wb * jnp.abs(err))), None

        zero = jnp.zeros((), yv.dtype)
        (loss, mae), _ = jax.lax.scan(body, (zero, zero), (Xc, yc, wc))
        return loss / n, mae / n

    def init(key) -> TrainState:
        k_init, k_shuffle = jax.random.split(key)
        _, params = nnx.split(SpongeMLP(n_inputs, hidden, rngs=nnx.Rngs(params=k_init)))
        return TrainState(
            params=params, opt_state=tx.init(params), key=k_shuffle,
            epoch=jnp.zeros((), jnp.int32), diverged_epoch=jnp.full((), -1, jnp.int32),
        )

    def one_epoch(state: TrainState, Xy, Xv, yv):
        perm = shuffle_indices(jax.random.fold_in(state.key, state.epoch), n_train)
        # One gather per epoch, then each step slices its batch at a loop-counter offset
        # (under vmap over seeds this avoids both per-step gathers and a transpose).
        shuffled = Xy.at[perm[: steps * batch]].get(mode="promise_in_bounds")

        def step(carry, i):
            params, opt_state = carry
            b = jax.lax.dynamic_slice_in_dim(shuffled, i * batch, batch, axis=0)
            (loss, mae), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, b[:, :-1], b[:, -1])
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), (loss, mae)

        (params, opt_state), (losses, maes) = jax.lax.scan(
            step, (state.params, state.opt_state), jnp.arange(steps), unroll=_UNROLL
        )
        val_loss, val_mae = evaluate(params, Xv, yv)
        hist = {
            "train_loss": jnp.mean(losses),
            "val_loss": val_loss,
            "train_mae_mps": jnp.mean(maes) * y_scale,
            "val_mae_mps": val_mae * y_scale,
        }
        finite = jnp.all(jnp.stack([jnp.isfinite(v) for v in hist.values()]))
        finite &= jnp.all(jnp.stack([jnp.all(jnp.isfinite(p)) for p in jax.tree.leaves(params)]))
        return params, opt_state, hist, finite

    def run(state: TrainState, X, y, Xv, yv, n_epochs: int):
        Xy = jnp.concatenate([X, y[:, None].astype(X.dtype)], axis=1)

        def body(state, _):
            def live(state):
                params, opt_state, hist, finite = one_epoch(state, Xy, Xv, yv)
                keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)  # noqa: E731
                new = state.replace(
                    params=keep(params, state.params), opt_state=keep(opt_state, state.opt_state),
                    diverged_epoch=jnp.where(finite, state.diverged_epoch, state.epoch),
                )
                return new, hist

            def dead(state):
                return state, {k: jnp.full((), jnp.nan, jnp.float32) for k in HISTORY_KEYS}

            state, hist = jax.lax.cond(state.diverged_epoch < 0, live, dead, state)
            hist = {k: hist[k].astype(jnp.float32) for k in HISTORY_KEYS}
            return state.replace(epoch=state.epoch + 1), hist

        return jax.lax.scan(body, state, None, length=n_epochs)

    return Trainer(graphdef=graphdef, init=init, run=run, optimizer=tx)


def make_train(config: TrainConfig, n_train: int, target_scale_mps: float = 1.0):
    """The whole training loop as one pure function, for ``jax.jit`` (and ``jax.vmap`` over keys).

    Args:
      config: `TrainConfig`.
      n_train: samples in the training split.
      target_scale_mps: the target's scale (m/s per scaled unit) for the MAE columns.

    Returns:
      ``train(key, X_train, y_train, X_val, y_val) -> (state, history)``: scaled
      float32 data in; `TrainState` after ``config.epochs`` epochs (``state.params``
      is the nnx state of a `SpongeMLP`) and the per-epoch history (dict of
      ``(epochs,)`` arrays: train_loss, val_loss, train_mae_mps, val_mae_mps). Check
      it with `check_history` (it raises on a non-finite loss).
    """
    trainer = make_trainer(config, n_train, target_scale_mps)

    def train(key, X_train, y_train, X_val, y_val):
        if X_train.shape[0] != n_train:
            raise UsageError(f"X_train has {X_train.shape[0]} rows but make_train was built for n_train={n_train}")
        return trainer.run(trainer.init(key), X_train, y_train, X_val, y_val, config.epochs)

    train.trainer = trainer
    return train


def train_seeds(config: TrainConfig, keys, X_train, y_train, X_val, y_val, *, target_scale_mps: float = 1.0, devices=None):
    """Train one model per key at once: `make_train` vmapped over seeds, the seed axis sharded over devices.

    Args:
      config: `TrainConfig`.
      keys: PRNG keys, shape (S,): one model each.
      X_train: scaled training features (N, 3), float32, shared by every seed.
      y_train: scaled training targets (N,).
      X_val: scaled validation features.
      y_val: scaled validation targets.
      target_scale_mps: the target's scale (m/s per scaled unit) for the MAE columns.
      devices: devices to spread the seeds over (default ``jax.devices()``); the seeds are
        sharded when their number is a multiple of the device count, else run on the first.
        On a CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (set before JAX
        starts) exposes N cores as devices: on this workplace's 2 cores that brought 8 seeds
        from 4.3x to about 3x one seed's time (docs/neural_model.md).

    Returns:
      ``(states, histories)`` with a leading seed axis; the same numbers whatever the devices, to
      float32 rounding (each device's share of the seeds is its own batched program).

    Examples:
      >>> import jax, numpy as np
      >>> X, y = np.zeros((64, 3), np.float32), np.zeros(64, np.float32)
      >>> states, hist = train_seeds(TrainConfig(epochs=2, batch_size=32), jax.random.split(jax.random.key(0), 2),
      ...                            X, y, X[:8], y[:8])
      >>> hist["val_loss"].shape
      (2, 2)
    """
    fn = seeds_train_fn(config, int(np.shape(y_train)[0]), int(np.shape(keys)[0]), target_scale_mps, devices)
    return fn(keys, X_train, y_train, X_val, y_val)


def seeds_train_fn(config: TrainConfig, n_train: int, n_seeds: int, target_scale_mps: float = 1.0, devices=None):
    """The jitted function behind `train_seeds`, ``fn(keys, X_train, y_train, X_val, y_val)``, for AOT use
    (``fn.lower(...).compile()``); the arguments are those of `train_seeds` and `make_train`."""
    devices = list(jax.devices() if devices is None else devices)
    if n_seeds % len(devices):
        devices = devices[:1]
    mesh = jax.sharding.Mesh(np.asarray(devices), ("seed",))
    by_seed = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seed"))
    shared = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    train = make_train(config, n_train, target_scale_mps)
    return jax.jit(jax.vmap(train, in_axes=(0, None, None, None, None)), in_shardings=(by_seed,) + (shared,) * 4)


def check_history(state: TrainState, offset: int = 0) -> None:
    """Raise `SoftforceError` if training diverged (a non-finite loss), naming the epoch (1-based).

    Args:
      state: the `TrainState` returned by training (possibly vmapped over seeds).
      offset: unused epochs before this state's history (kept for chunked runs).
    """
    div = np.asarray(state.diverged_epoch).reshape(-1)
    bad = div[div >= 0]
    if bad.size:
        which = "" if div.size == 1 else f" (in {bad.size} of {div.size} runs)"
        raise SoftforceError(
            f"training loss became non-finite at epoch {int(bad.min()) + 1 + offset}{which}; the parameters of the "
            f"last finite epoch were kept. Lower the learning rate or check the data for outliers"
        )
