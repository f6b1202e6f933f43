"""The neural sponge model: an MLP from [force, previous position, position] to velocity.

The study's network (Keras, reproduced in Flax NNX): 3 inputs, two hidden layers of 32
softsign units, one linear output, on standardised inputs; the target velocity is standardised
too (`softforce.training` says why). Everything public speaks m/s: `predict`, `apply` and
`feedforward_velocity` undo the scaling. `softforce.training` trains it, `save_model` /
`load_model` keep it (one `softforce.checkpoint` file, ``DIR/model.ckpt``).

Controller use (pure, jittable, inside ``jax.lax.scan``)::

    model = load_model("runs/train/model")        # or softforce.jobs.train.run_train(...) then load
    nn = model.params                             # NeuralParams pytree: weights + scalers
    v_ff = feedforward_velocity(nn, force_n, z_prev_m, z_m)   # m/s, scalars or batches
    v_ff = apply(nn, jnp.stack([force_n, z_prev_m, z_m], -1))  # the same, x shape (..., 3)

`NeuralParams` is a plain pytree of arrays (no Flax objects), so it can be a
field of a controller's parameter pytree, be vmapped over or closed over.
Inputs are in the units of the logs: force in N (compressive positive, zeroed
at trial start), positions in m (positive into the sponge, zeroed at trial
start); online the study fed the reference force F_r (unfiltered) and the
causally filtered positions (`softforce.signal.lowpass_step`, 300 warm-up samples).

Examples:
  >>> import jax
  >>> model = SpongeModel.init(jax.random.key(0))      # untrained weights, identity scalers
  >>> model.hidden, predict(model, [[5.0, 0.001, 0.0012]]).shape
  ((32, 32), (1,))
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from . import checkpoint
from .dataset import FEATURE_NAMES, TARGET_NAME, Scaler
from .errors import UsageError
from .jit import eager_jit

__all__ = [
    "MODEL_FILE",
    "SpongeMLP",
    "NeuralParams",
    "SpongeModel",
    "apply",
    "feedforward_velocity",
    "predict",
    "neural_params_from_state",
    "check_params",
    "save_model",
    "load_model",
]

ACTIVATION = "softsign"
MODEL_FILE = "model.ckpt"
"""The checkpoint file in a model folder (`softforce.checkpoint` format, kind ``"model"``)."""
_OLD_FILES = ("model.json", "model.npz")
_RETRAIN = ("retrain the model (softforce train --data LOGS --out DIR, or softforce reproduce), "
            "which writes it in the current format")


# --------------------------------------------------------------------------- network


@jax.custom_jvp
def softsign(x):
    """``x / (|x| + 1)``, the values of ``jax.nn.soft_sign``, with a cheaper derivative.

    The derivative ``1 / (|x| + 1)^2`` is computed as ``(1 - |softsign(x)|)^2`` from the
    output, without the divisions and selects of differentiating through ``abs``
    (a cheaper backward pass in training).
    """
    return x / (jnp.abs(x) + 1)


@softsign.defjvp
def _softsign_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = softsign(x)
    d = 1 - jnp.abs(y)
    return y, t * (d * d)


class SpongeMLP(nnx.Module):
    """MLP on standardised inputs: n_inputs -> hidden... (softsign) -> n_outputs (linear).

    Weights are Glorot-uniform and biases zero, the Keras defaults of the study.

    Args:
      n_inputs: input features (3: force, previous position, position).
      hidden: widths of the hidden layers.
      n_outputs: outputs (1: velocity).
      rngs: `nnx.Rngs` for the initial weights.
    """

    def __init__(self, n_inputs: int = 3, hidden: tuple[int, ...] = (32, 32), n_outputs: int = 1, *, rngs: nnx.Rngs):
        sizes = (n_inputs, *hidden)
        init = nnx.initializers.glorot_uniform()
        self.hidden = nnx.List(
            [nnx.Linear(i, o, kernel_init=init, rngs=rngs) for i, o in zip(sizes[:-1], sizes[1:])]
        )
        self.out = nnx.Linear(sizes[-1], n_outputs, kernel_init=init, rngs=rngs)

    def __call__(self, x):
        """Scaled inputs (..., n_inputs) -> scaled outputs (..., n_outputs)."""
        for layer in self.hidden:
            x = softsign(layer(x))
        return self.out(x)


@struct.dataclass
class NeuralParams:
    """Everything `apply` needs: weights and the input/target scalers, as a pytree of arrays.

    Attributes:
      kernels: weight matrices, layer by layer, shapes (3, 32), (32, 32), (32, 1).
      biases: bias vectors, shapes (32,), (32,), (1,).
      x_mean: input mean [N, m, m], shape (3,).
      x_scale: input standard deviation [N, m, m], shape (3,).
      y_mean: target mean (m/s), shape ().
      y_scale: target standard deviation (m/s), shape ().
    """

    kernels: tuple
    biases: tuple
    x_mean: jax.Array
    x_scale: jax.Array
    y_mean: jax.Array
    y_scale: jax.Array

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(int(np.shape(k)[-1]) for k in self.kernels[:-1])

    @classmethod
    def template(cls, hidden: tuple[int, ...] = (32, 32)) -> "NeuralParams":
        """Zeros of the shapes and dtypes (float32) of a network with these hidden widths.

        The structure `load_model` restores a checkpoint into.

        Examples:
          >>> [k.shape for k in NeuralParams.template((8,)).kernels]
          [(3, 8), (8, 1)]
        """
        sizes = (len(FEATURE_NAMES), *hidden, 1)
        z = lambda *shape: jax.device_put(np.zeros(shape, np.float32))  # noqa: E731 (no program compiled per shape)
        return cls(
            kernels=tuple(z(i, o) for i, o in zip(sizes[:-1], sizes[1:])), biases=tuple(z(o) for o in sizes[1:]),
            x_mean=z(3), x_scale=z(3), y_mean=z(), y_scale=z(),
        )


@eager_jit  # called eagerly, one program per input shape; traced (scan, vmap, grad), inline
def apply(params: NeuralParams, x):
    """Velocity (m/s) predicted from inputs ``x = [force_n, z_prev_m, z_m]`` of shape (..., 3).

    Pure and jittable; call it inside ``jax.lax.scan``, ``jax.vmap`` or ``jax.grad``.

    Returns:
      Array of shape (...,), m/s.

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> model = SpongeModel.init(jax.random.key(0))    # untrained weights
      >>> apply(model.params, jnp.zeros((4, 3))).shape   # 4 samples of [force_n, z_prev_m, z_m]
      (4,)
    """
    h = (x - params.x_mean) / params.x_scale
    n = len(params.kernels)
    for i, (w, b) in enumerate(zip(params.kernels, params.biases)):
        h = h @ w + b
        if i < n - 1:
            h = softsign(h)
    return h[..., 0] * params.y_scale + params.y_mean


@eager_jit
def feedforward_velocity(params: NeuralParams, force_n, z_prev_m, z_m):
    """The network's feedforward velocity (m/s) for one sample (or broadcastable batches).

    Args:
      params: `NeuralParams`, e.g. ``load_model(dir).params``.
      force_n: force (N), compressive positive (online: the reference force).
      z_prev_m: position at the previous sample (m), positive into the sponge.
      z_m: position now (m).

    Returns:
      v (m/s), shaped like the broadcast of the inputs (a scalar for scalars).

    Examples:
      >>> import jax
      >>> model = SpongeModel.init(jax.random.key(0))
      >>> float(feedforward_velocity(model.params, 5.0, 0.001, 0.001)) == float(feedforward_velocity(model.params, 5.0, 0.001, 0.001))
      True
    """
    f, zp, z = jnp.broadcast_arrays(jnp.asarray(force_n), jnp.asarray(z_prev_m), jnp.asarray(z_m))
    return apply(params, jnp.stack([f, zp, z], axis=-1))


def neural_params_from_state(graphdef, state, x_scaler: Scaler, y_scaler: Scaler) -> NeuralParams:
    """Convert a trained `SpongeMLP`'s nnx (graphdef, state) and the scalers into `NeuralParams`."""
    module = nnx.merge(graphdef, state)
    layers = list(module.hidden) + [module.out]
    return NeuralParams(
        kernels=tuple(jnp.asarray(layer.kernel[...]) for layer in layers),
        biases=tuple(jnp.asarray(layer.bias[...]) for layer in layers),
        x_mean=jnp.asarray(x_scaler.mean, jnp.float32),
        x_scale=jnp.asarray(x_scaler.scale, jnp.float32),
        y_mean=jnp.asarray(y_scaler.mean, jnp.float32),
        y_scale=jnp.asarray(y_scaler.scale, jnp.float32),
    )


# --------------------------------------------------------------------------- model


@dataclasses.dataclass(frozen=True, eq=False)
class SpongeModel:
    """A trained (or freshly initialised) model: `NeuralParams` plus its description.

    Attributes:
      params: `NeuralParams` (weights + scalers), the pytree a controller uses.
      meta: free-form JSON-ready description (sample rate, filter, training config, metrics).
    """

    params: NeuralParams
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def hidden(self) -> tuple[int, ...]:
        return self.params.hidden

    @property
    def architecture(self) -> dict:
        return _architecture(self.params)

    @classmethod
    def init(cls, key, hidden=(32, 32), x_scaler: Scaler | None = None, y_scaler: Scaler | None = None, meta=None):
        """An untrained model (random weights, identity scalers unless given)."""
        graphdef, state = _init_module(tuple(hidden))(key)
        xs = x_scaler or Scaler(mean=np.zeros(3), scale=np.ones(3))
        ys = y_scaler or Scaler(mean=np.zeros(()), scale=np.ones(()))
        return cls(neural_params_from_state(graphdef, state, xs, ys), dict(meta or {}))

    @classmethod
    def from_train_state(cls, trainer, state, x_scaler: Scaler, y_scaler: Scaler, meta=None):
        """Wrap the result of training with its scalers.

        Args:
          trainer: the `softforce.training.Trainer` that trained it (``make_train(...).trainer``).
          state: the `softforce.training.TrainState` it ended in.
          x_scaler: the inputs' `Scaler` (``Dataset.x_scaler``).
          y_scaler: the target's `Scaler` (m/s).
          meta: JSON-ready description.
        """
        return cls(neural_params_from_state(trainer.graphdef, state.params, x_scaler, y_scaler), dict(meta or {}))

    def module(self) -> SpongeMLP:
        """A `SpongeMLP` holding these weights (on scaled inputs; no scalers)."""
        m = SpongeMLP(3, self.hidden, rngs=nnx.Rngs(0))
        for layer, w, b in zip(list(m.hidden) + [m.out], self.params.kernels, self.params.biases):
            layer.kernel[...] = jnp.asarray(w)
            layer.bias[...] = jnp.asarray(b)
        return m


@functools.lru_cache(maxsize=None)
def _init_module(hidden: tuple[int, ...]):
    """``key -> (graphdef, state)`` of a freshly initialised `SpongeMLP`, the initialisers run as one program."""
    graphdef = nnx.graphdef(nnx.eval_shape(lambda: SpongeMLP(3, hidden, rngs=nnx.Rngs(0))))
    state = jax.jit(lambda key: nnx.split(SpongeMLP(3, hidden, rngs=nnx.Rngs(params=key)))[1])
    return lambda key: (graphdef, state(key))


def predict(model: SpongeModel | NeuralParams, X) -> np.ndarray:
    """Velocities (m/s) for a batch of inputs ``X = [force_n, z_prev_m, z_m]``, shape (..., 3).

    Raises:
      UsageError: X not of shape (..., 3) or not finite.
    """
    params = model.params if isinstance(model, SpongeModel) else model
    X = np.asarray(X, dtype=np.float32)
    if X.ndim < 1 or X.shape[-1] != 3:
        raise UsageError(f"X must have shape (..., 3) with columns {', '.join(FEATURE_NAMES)} (got {X.shape})")
    if not np.all(np.isfinite(X)):
        raise UsageError("X must be finite (found NaN or inf)")
    return np.asarray(apply(params, X))


# --------------------------------------------------------------------------- checkpoints


def _architecture(params: NeuralParams) -> dict:
    return {
        "type": "SpongeMLP",
        "n_inputs": int(np.shape(params.kernels[0])[0]),
        "hidden": list(params.hidden),
        "n_outputs": int(np.shape(params.kernels[-1])[-1]),
        "activation": ACTIVATION,
        "inputs": list(FEATURE_NAMES),
        "output": TARGET_NAME,
    }


def check_params(params: NeuralParams, where: str) -> NeuralParams:
    """Raise `UsageError` (naming `where`) unless the weights are finite and the scales positive."""
    everything = [*params.kernels, *params.biases, params.x_mean, params.x_scale, params.y_mean, params.y_scale]
    if not all(np.all(np.isfinite(np.asarray(a))) for a in everything):
        raise UsageError(f"{where} is corrupt: non-finite parameters")
    if np.any(np.asarray(params.x_scale) <= 0) or float(params.y_scale) <= 0:
        raise UsageError(f"{where} is corrupt: scaler scales must be > 0")
    return params


def save_model(directory: str | os.PathLike, model: SpongeModel, *, extra: dict | None = None) -> Path:
    """Write the checkpoint ``directory/model.ckpt`` (weights and scalers), atomically.

    Its header (``head -1 model.ckpt``) holds the format and softforce versions, the
    architecture, the scalers (readable by humans), `model.meta` (as ``description``) and `extra`.

    Returns:
      The checkpoint folder.

    Examples:
      >>> import jax, jax.numpy as jnp, tempfile
      >>> model = SpongeModel.init(jax.random.key(0))
      >>> folder = save_model(tempfile.mkdtemp() + "/model", model)
      >>> x = jnp.array([5.0, 0.001, 0.0012])            # force (N), previous and current z (m)
      >>> float(apply(load_model(folder).params, x)) == float(apply(model.params, x))
      True
    """
    directory = Path(directory)
    p = model.params
    meta = {
        "architecture": _architecture(p),
        "scaler": {
            "x_mean": np.asarray(p.x_mean).tolist(), "x_scale": np.asarray(p.x_scale).tolist(),
            "y_mean": float(p.y_mean), "y_scale": float(p.y_scale),
        },
        "description": model.meta,
        **({"extra": extra} if extra else {}),
    }
    checkpoint.save(directory / MODEL_FILE, p, meta, kind="model")
    return directory


def load_model(directory: str | os.PathLike, *, hidden: tuple[int, ...] | None = None) -> SpongeModel:
    """Load a checkpoint written by `save_model` (in any process).

    Args:
      directory: the checkpoint folder.
      hidden: if given, the hidden widths the caller expects; a checkpoint of
        another architecture is refused.

    Raises:
      UsageError: a missing folder or file, a checkpoint of the previous format (model.json +
        model.npz: retrain), a corrupt file (`softforce.checkpoint.load`), another architecture,
        non-finite weights.
    """
    directory = Path(directory)
    path = directory / MODEL_FILE
    if not directory.is_dir():
        what = "is a file, not" if directory.exists() else "does not exist: expected"
        raise UsageError(f"model checkpoint folder {directory} {what} a folder with {MODEL_FILE} in it "
                         f"(softforce train writes one as OUT/model)")
    if not path.is_file():
        if any((directory / name).exists() for name in _OLD_FILES):
            raise UsageError(
                f"{directory} holds a model checkpoint of the previous format ({' + '.join(_OLD_FILES)}, "
                f"format_version 1), which this softforce no longer reads (it reads {MODEL_FILE}, format_version "
                f"{checkpoint.FORMAT_VERSION}); {_RETRAIN}"
            )
        raise UsageError(f"{directory} is not a softforce model checkpoint: {MODEL_FILE} is missing")
    ck = checkpoint.load(path, kind="model", regenerate=_RETRAIN)
    arch = ck.meta.get("architecture")
    try:
        arch_hidden = tuple(int(h) for h in arch["hidden"])
        n_in, n_out, act = int(arch["n_inputs"]), int(arch["n_outputs"]), arch["activation"]
        kind = arch.get("type", "SpongeMLP")
    except (KeyError, TypeError, ValueError, AttributeError):
        raise UsageError(f"model checkpoint {path} is corrupt: its architecture needs hidden, n_inputs, n_outputs, "
                         f"activation") from None
    if kind != "SpongeMLP" or n_in != 3 or n_out != 1 or act != ACTIVATION or not arch_hidden or min(arch_hidden) < 1:
        raise UsageError(
            f"model checkpoint {path} has a different architecture ({kind}, {n_in} inputs, hidden "
            f"{list(arch_hidden)}, {n_out} outputs, {act}); this softforce loads SpongeMLP with 3 inputs, "
            f"1 output, {ACTIVATION} hidden units"
        )
    if hidden is not None and tuple(hidden) != arch_hidden:
        raise UsageError(f"model checkpoint {path} has hidden layers {list(arch_hidden)}, but {list(hidden)} were expected")
    params = check_params(ck.restore(NeuralParams.template(arch_hidden)), f"model checkpoint {path}")
    meta = ck.meta.get("description")
    return SpongeModel(params=params, meta=meta if isinstance(meta, dict) else {})
