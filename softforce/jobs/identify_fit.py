"""The fit of a contact law to a log: its parametrisation, the prediction, Adam then L-BFGS, standard errors.

`identify` fits a law of `softforce.contact` to a `softforce.logs.Log` through
`softforce.contact.simulate_indentation` (the model of the log is ``fz = F(d0 + z) - F0``,
`predict_force`); the command, its configuration (`softforce.jobs.identify.IdentifyConfig`),
report and plots are in `softforce.jobs.identify`, which describes the method.

Examples:
  >>> from softforce.contact import default_sponge
  >>> from softforce.jobs.identify import IdentifyConfig, simulated_log
  >>> log = simulated_log(default_sponge(), n_trials=1, n_samples=300, seed=0)
  >>> res = identify(log, IdentifyConfig(adam_steps=5, lbfgs_steps=5))
  >>> sorted(res.params)
  ['k_branch_n_per_m', 'k_eq_n_per_m', 'preload_depth_m', 'tau_branch_s']
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import contact
from ..errors import SoftforceError, UsageError
from ..optim import cosine_decay, with_hyperparams

__all__ = [
    "DEFAULT_PRELOAD_DEPTH_M",
    "MAX_PRELOAD_DEPTH_M",
    "IdentifyResult",
    "initial_params",
    "law_of",
    "preprocess_position",
    "trial_arrays",
    "predict_force",
    "sidecar_preload",
    "identify",
]

_SIDECAR_PRELOAD_KEYS = ("preload_depth_m", "rest_depth_m")
_HC_REF_DEPTH_M = 0.005
DEFAULT_PRELOAD_DEPTH_M = 0.006
"""Starting guess of the preload depth (m), the plant's default."""
MAX_PRELOAD_DEPTH_M = 0.05
"""Upper bound of a fitted preload depth (m), as `softforce.plants.PlantParams` allows."""

LBFGS_RTOL = 1e-12
"""L-BFGS stops before `IdentifyConfig.lbfgs_steps` once its loss has changed by at most this fraction for
`LBFGS_PATIENCE` steps in a row: converged to float64 precision, where further steps change nothing. On a
simulated log of a three-branch sponge, the default fit stops after 82 of its 300 L-BFGS steps, 2.5 s against
10.0 s, with the same parameters (benchmarks/bench_identify.py)."""

LBFGS_PATIENCE = 5
"""Steps in a row within `LBFGS_RTOL` that end the L-BFGS phase."""


@dataclasses.dataclass(frozen=True)
class IdentifyResult:
    """What `identify` returns.

    Attributes:
      law: the fitted contact law (a `softforce.contact` pytree).
      params: physical parameters (floats or lists): the law's fields and ``preload_depth_m``.
      preload_source: ``"fit"``, ``"sidecar"`` or ``"given"``.
      rmse_fit_n: force RMSE (N) of the fitted model on the fitted samples.
      rmse_holdout_n: force RMSE (N) of the fitted model on the held-out samples (NaN
        without a hold-out).
      initial_rmse_fit_n: `rmse_fit_n` of the starting guess (N).
      initial_rmse_holdout_n: `rmse_holdout_n` of the starting guess (N).
      loss_history: loss (N^2) per optimiser step (Adam, then L-BFGS).
      wall_s: fitting time (s), compilation included.
      n_fit: samples fitted.
      n_holdout: samples held out.
      std_errors: approximate standard errors of the fitted parameters from the
        Gauss-Newton covariance ``s^2 (J^T J)^-1`` at the fit (J: the residual's Jacobian in
        the fitted log-parameters, s^2: the residual variance): relative for every
        log-parametrised quantity and the preload (``k_eq_n_per_m``: 0.01 is 1 %; lists per
        branch), absolute for the Hunt-Crossley ``exponent``; None for a parameter the loss
        does not depend on at the fit (e.g. the preload of a log without contact loss). They
        assume white residuals; large ones name the parameters the log does not determine.
    """

    law: object
    params: dict
    preload_source: str
    rmse_fit_n: float
    rmse_holdout_n: float
    initial_rmse_fit_n: float
    initial_rmse_holdout_n: float
    loss_history: list
    wall_s: float
    n_fit: int
    n_holdout: int
    std_errors: dict | None = None


def initial_params(cfg, preload_depth_m: float = DEFAULT_PRELOAD_DEPTH_M) -> dict:
    """A starting guess in physical units: the study's default laws, branch times spread 0.1-10 s.

    Args:
      cfg: the `softforce.jobs.identify.IdentifyConfig` (its ``law`` and ``n_branches``).
      preload_depth_m: the starting preload depth (m).

    Returns:
      The law's parameters, named with their units as in `IdentifyResult.params` (N/m, s,
      N s/m; per-branch values as arrays), and ``preload_depth_m`` (m).

    Examples:
      >>> from softforce.jobs.identify import IdentifyConfig
      >>> sorted(initial_params(IdentifyConfig(law="kelvin_voigt")))
      ['damping_ns_per_m', 'preload_depth_m', 'stiffness_n_per_m']
      >>> initial_params(IdentifyConfig(n_branches=5))["tau_branch_s"].round(2).tolist()
      [0.1, 0.32, 1.0, 3.16, 10.0]
    """
    if cfg.law == "hysteretic":
        d = contact.default_sponge()
        n = cfg.n_branches
        if n == 3:
            kb, tau = np.asarray(d.k_branch_n_per_m, float), np.asarray(d.tau_branch_s, float)
        else:
            kb = np.full(n, float(np.sum(d.k_branch_n_per_m)) / n)
            tau = np.exp(np.linspace(np.log(0.1), np.log(10.0), n)) if n > 1 else np.array([1.0])
        p = {"k_eq_n_per_m": float(d.k_eq_n_per_m), "k_branch_n_per_m": kb, "tau_branch_s": tau}
    elif cfg.law == "kelvin_voigt":
        d = contact.KelvinVoigt()
        p = {"stiffness_n_per_m": float(d.stiffness_n_per_m), "damping_ns_per_m": float(d.damping_ns_per_m)}
    else:
        d = contact.HuntCrossley()
        p = {"stiffness": float(d.stiffness), "exponent": float(d.exponent), "damping_s_per_m": float(d.damping_s_per_m)}
    return p | {"preload_depth_m": float(preload_depth_m)}


def _to_theta(law: str, p: dict) -> dict:
    log = lambda v: jnp.log(jnp.asarray(v, dtype=float))  # noqa: E731
    d0 = jnp.asarray(p["preload_depth_m"], dtype=float)
    th = {"u_d0": jnp.log(d0 / (MAX_PRELOAD_DEPTH_M - d0))}  # inverse of d0 = D sigmoid(u)
    if law == "hysteretic":
        return th | {"log_k_eq": log(p["k_eq_n_per_m"]), "log_k_branch": log(p["k_branch_n_per_m"]),
                     "log_tau": log(p["tau_branch_s"])}
    if law == "kelvin_voigt":
        return th | {"log_k": log(p["stiffness_n_per_m"]), "log_c": log(p["damping_ns_per_m"])}
    n = jnp.asarray(p["exponent"], dtype=float)
    u = jnp.log((n - 1.0) / (3.0 - n))  # inverse of n = 1 + 2 sigmoid(u)
    return th | {"log_f_ref": log(p["stiffness"] * _HC_REF_DEPTH_M ** p["exponent"]), "u_exponent": u,
                 "log_d": log(p["damping_s_per_m"])}


def _from_theta(law: str, th: dict) -> tuple[object, jax.Array]:
    d0 = MAX_PRELOAD_DEPTH_M * jax.nn.sigmoid(th["u_d0"])
    if law == "hysteretic":
        return contact.HystereticSponge(k_eq_n_per_m=jnp.exp(th["log_k_eq"]), k_branch_n_per_m=jnp.exp(th["log_k_branch"]),
                                        tau_branch_s=jnp.exp(th["log_tau"])), d0
    if law == "kelvin_voigt":
        return contact.KelvinVoigt(stiffness_n_per_m=jnp.exp(th["log_k"]), damping_ns_per_m=jnp.exp(th["log_c"])), d0
    n = 1.0 + 2.0 * jax.nn.sigmoid(th["u_exponent"])
    k = jnp.exp(th["log_f_ref"]) / _HC_REF_DEPTH_M ** n
    return contact.HuntCrossley(stiffness=k, exponent=n, damping_s_per_m=jnp.exp(th["log_d"])), d0


def law_of(cfg, params: dict):
    """The `softforce.contact` law of physical parameters (as in `IdentifyResult.params`).

    Args:
      cfg: the `softforce.jobs.identify.IdentifyConfig` (its ``law``).
      params: physical parameters, named with their units (N/m, s, N s/m, m), as
        `initial_params` or `IdentifyResult.params`.

    Examples:
      >>> from softforce.jobs.identify import IdentifyConfig
      >>> p = {"stiffness_n_per_m": 1300.0, "damping_ns_per_m": 20.0, "preload_depth_m": 0.006}
      >>> law = law_of(IdentifyConfig(law="kelvin_voigt"), p)
      >>> type(law).__name__, round(float(law.stiffness_n_per_m), 1), round(float(law.damping_ns_per_m), 1)
      ('KelvinVoigt', 1300.0, 20.0)
    """
    law, _ = _from_theta(cfg.law, _to_theta(cfg.law, params))
    return law


def _physical(law_name: str, law, d0) -> dict:
    val = lambda x: np.asarray(x, float).tolist()  # noqa: E731
    names = {"hysteretic": ("k_eq_n_per_m", "k_branch_n_per_m", "tau_branch_s"),
             "kelvin_voigt": ("stiffness_n_per_m", "damping_ns_per_m"),
             "hunt_crossley": ("stiffness", "exponent", "damping_s_per_m")}[law_name]
    out = {k: val(getattr(law, k)) for k in names}
    if law_name == "hysteretic":  # report the branches from fast to slow
        order = np.argsort(out["tau_branch_s"])
        out["tau_branch_s"] = [out["tau_branch_s"][i] for i in order]
        out["k_branch_n_per_m"] = [out["k_branch_n_per_m"][i] for i in order]
    return out | {"preload_depth_m": float(d0)}


def preprocess_position(z_m, cfg, sample_rate_hz: float) -> np.ndarray:
    """One trial's position after the configured despiking and zero-phase low-pass (m)."""
    z = np.asarray(z_m, np.float64)
    if cfg.despike and len(z) >= 3:
        p = np.pad(z, 1, mode="edge")
        z = np.median(np.stack([p[:-2], p[1:-1], p[2:]]), axis=0)
    if cfg.z_filter_hz is not None:
        from ..signal import butterworth_lowpass

        if not cfg.z_filter_hz < 0.5 * sample_rate_hz:
            raise UsageError(
                f"z_filter_hz must be below the Nyquist frequency {0.5 * sample_rate_hz:g} Hz (got {cfg.z_filter_hz:g})"
            )
        # Odd extension over three filter time constants at both ends (the filter's own padding
        # is a few samples), so the first sample, which fixes the trial's zero, stays put.
        pad = min(len(z) - 1, int(np.ceil(3.0 * sample_rate_hz / cfg.z_filter_hz)))
        zp = np.concatenate([2 * z[0] - z[pad:0:-1], z, 2 * z[-1] - z[-2 : -pad - 2 : -1]])
        with jax.enable_x64(True):
            zp = np.asarray(butterworth_lowpass(zp, cfg.z_filter_hz, sample_rate_hz, 2, zero_phase=True), np.float64)
        z = zp[pad : pad + len(z)]
    return z


def trial_arrays(log, cfg):
    """Trials padded to one length: z (J, T) preprocessed, fz (J, T), fit mask, holdout mask."""
    sl = log.trial_slices()
    if not sl:
        raise UsageError(f"log {log.source} has no samples")
    T = max(s.stop - s.start for _, s in sl)
    J = len(sl)
    holdout_fraction = cfg.holdout_fraction
    z, fz = np.zeros((J, T)), np.zeros((J, T))
    fit, hold = np.zeros((J, T), bool), np.zeros((J, T), bool)
    for j, (_, s) in enumerate(sl):
        n = s.stop - s.start
        z[j, :n], fz[j, :n] = preprocess_position(log.z[s], cfg, float(log.sample_rate_hz)), log.fz[s]
        z[j, n:], fz[j, n:] = z[j, n - 1], log.fz[s.stop - 1]  # hold: causal, masked out
        n_fit = n - int(round(holdout_fraction * n))
        fit[j, :n_fit] = True
        hold[j, n_fit:n] = True
    return z, fz, fit, hold


def predict_force(law, z_m, preload_depth_m, dt_s: float) -> jax.Array:
    """The log's force as the model predicts it: ``F(d0 + z) - F0`` (N), zeroed at trial start.

    Args:
      law: a contact law.
      z_m: tool position (m), zeroed at trial start, positive into the sponge, shape (..., T).
      preload_depth_m: depth d0 (m) at trial start, the sponge relaxed there.
      dt_s: sample period (s).

    Returns:
      Predicted zeroed force (N), shaped like `z_m`.

    Examples:
      >>> from softforce.contact import KelvinVoigt
      >>> f = predict_force(KelvinVoigt(), jnp.array([0.0, 0.001, 0.002]), 0.006, 0.008)
      >>> f.shape, float(f[0]), bool(f[2] > f[1] > 0)  # zero at the start, then pressing harder
      ((3,), 0.0, True)
    """
    out = contact.simulate_indentation(law, preload_depth_m + z_m, dt_s, initial_depth_m=preload_depth_m)
    return out.force - out.force[..., :1]


def sidecar_preload(log):
    """The preload depth (m) a log's sidecar declares (``preload_depth_m`` or ``rest_depth_m``), or None."""
    for k in _SIDECAR_PRELOAD_KEYS:
        v = log.meta.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 < v <= 0.05:
            return float(v)
    return None


def identify(log, cfg, *, init: dict | None = None, progress: bool = False) -> IdentifyResult:
    """Fit a contact law to a log by Adam then L-BFGS (optax) through `simulate_indentation`.

    The fit runs in float64 (``jax.enable_x64``): near the optimum the loss changes in its
    sixth digit, below float32's resolution over thousands of samples, and L-BFGS's line
    search would stop early.

    Args:
      log: a `softforce.logs.Log` (from `softforce.logs.read_log`).
      cfg: the `softforce.jobs.identify.IdentifyConfig`.
      init: starting parameters in physical units (as `initial_params`, whose output is the
        default); its ``preload_depth_m`` starts (or, when not fitted, is replaced by) the preload.
      progress: show a tqdm bar over the steps.

    Returns:
      `IdentifyResult` (its law's leaves are float64 arrays).

    Raises:
      UsageError: the preload must come from the sidecar but the sidecar has none; no fit samples.
      SoftforceError: the loss is not finite at the start.
    """
    with jax.enable_x64(True):
        return _identify(log, cfg, init, progress)


# The fit's programs. The log's arrays are arguments (not constants baked into the program), so
# the next log of the same shape and sample period runs the programs already compiled (in this
# process, or from the persistent cache), and a long log does not make XLA constant-fold it.


def _residual(law_name: str, dt: float, th, u_d0, z, fz):
    law, d0 = _from_theta(law_name, th | {"u_d0": u_d0})
    return predict_force(law, z, d0, dt) - fz


def _masked_mse(r, m):
    return jnp.sum(jnp.where(m, r * r, 0.0)) / jnp.maximum(jnp.sum(m), 1)


def _loss(law_name, dt, th, u_d0, z, fz, m):
    """The fit's loss: the force MSE (N^2) over the samples of mask `m`."""
    return _masked_mse(_residual(law_name, dt, th, u_d0, z, fz), m)


def _split_u(t):
    return {k: v for k, v in t.items() if k != "u_d0"}, t["u_d0"]


def _objective(law_name, dt, fit_d0, u_fixed, z, fz, m):
    """The L-BFGS objective of the fitted parameters (the preload among them when `fit_d0`)."""
    if fit_d0:
        return lambda t: _loss(law_name, dt, *_split_u(t), z, fz, m)
    return lambda t: _loss(law_name, dt, t, u_fixed, z, fz, m)


_STATIC = ("law_name", "dt")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _loss_j(th, u_d0, z, fz, m, *, law_name, dt):
    return _loss(law_name, dt, th, u_d0, z, fz, m)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _loss_grid(th, u_grid, z, fz, m, *, law_name, dt):
    return jax.vmap(lambda u: _loss(law_name, dt, th, u, z, fz, m))(u_grid)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _rmses(th, u_d0, z, fz, fit, hold, *, law_name, dt):
    r = _residual(law_name, dt, th, u_d0, z, fz)
    return jnp.sqrt(_masked_mse(r, fit)), jnp.sqrt(_masked_mse(r, hold))


@functools.lru_cache(maxsize=None)
def _adam():
    """Adam with its learning rate a traced hyperparameter (`optax.inject_hyperparams`): set per step by `_adam_step`."""
    import optax

    return optax.inject_hyperparams(optax.adam)(learning_rate=0.0)


@jax.jit
def _adam_init(th, hp):
    return with_hyperparams(_adam().init(th), learning_rate=hp["lr"])


@functools.partial(jax.jit, static_argnames=_STATIC)
def _adam_step(th, st, u, z, fz, m, hp, *, law_name, dt):
    """One Adam step of the loss; the learning rate decays by cosine from ``hp["lr"]`` to a tenth of it over
    ``hp["steps"]`` steps (`softforce.optim.cosine_decay`). The rate and the step count are arguments:
    another ``adam_lr`` or ``adam_steps`` compiles nothing new."""
    import optax

    v, g = jax.value_and_grad(lambda t: _loss(law_name, dt, t, u, z, fz, m))(th)
    lr = cosine_decay(hp["lr"], st.count, hp["steps"], 0.1)
    upd, st = _adam().update(g, with_hyperparams(st, learning_rate=lr), th)
    return optax.apply_updates(th, upd), st, v


@functools.lru_cache(maxsize=None)
def _lbfgs():
    import optax

    return optax.lbfgs()


def _strong(tree):
    """Every leaf a strongly typed array of its own dtype (optax's L-BFGS starts with weak-typed scalars)."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


@functools.partial(jax.jit, static_argnames=_STATIC + ("fit_d0",))
def _lbfgs_step(x, st, u_fixed, z, fz, m, *, law_name, dt, fit_d0):
    import optax

    obj = _objective(law_name, dt, fit_d0, u_fixed, z, fz, m)
    v, g = optax.value_and_grad_from_state(obj)(x, state=st)
    upd, st = _lbfgs().update(g, st, x, value=v, grad=g, value_fn=obj)
    return optax.apply_updates(x, upd), st, v


@functools.partial(jax.jit, static_argnames=_STATIC + ("fit_d0",))
def _objective_j(x, u_fixed, z, fz, m, *, law_name, dt, fit_d0):
    return _objective(law_name, dt, fit_d0, u_fixed, z, fz, m)(x)


@functools.partial(jax.jit, static_argnames=_STATIC + ("fit_d0",))
def _jacobian(t, u_fixed, z, fz, *, law_name, dt, fit_d0):
    """d residual / d t (N per unit of each fitted parameter), every sample: a dict of (J * T, *leaf) arrays."""
    def residual(t):
        th, u = _split_u(t) if fit_d0 else (t, u_fixed)
        return _residual(law_name, dt, th, u, z, fz).ravel()

    return jax.jacfwd(residual)(t)


# The fit's few eager steps as one program each (the same arithmetic; not one program per operation).
_to_theta_j = jax.jit(_to_theta, static_argnums=0)
_from_theta_j = jax.jit(_from_theta, static_argnums=0)


@jax.jit
def _lbfgs_init(x):
    return _strong(_lbfgs().init(x))


def _unravel_like(tree, flat: np.ndarray):
    """`flat` (the leaves of `tree` raveled and concatenated, as ``jax.flatten_util.ravel_pytree``) as numpy in
    `tree`'s structure."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    parts = np.split(flat, np.cumsum([np.size(a) for a in leaves])[:-1])
    return jax.tree_util.tree_unflatten(treedef, [p.reshape(np.shape(a)) for p, a in zip(parts, leaves)])


def _identify(log, cfg, init, progress: bool) -> IdentifyResult:
    from .progress import bar as progress_bar

    t_start = time.perf_counter()
    side = sidecar_preload(log)
    if cfg.preload_depth_m is not None:
        d0, source = cfg.preload_depth_m, "given"
    elif cfg.preload == "sidecar" or (cfg.preload == "auto" and side is not None):
        if side is None:
            raise UsageError(
                f"log {log.source}: --preload sidecar needs the sidecar to declare preload_depth_m (m); it has none"
            )
        d0, source = side, "sidecar"
    else:
        d0, source = None, "fit"
    p0 = dict(initial_params(cfg) if init is None else init)
    if d0 is not None:
        p0["preload_depth_m"] = d0
    dt = 1.0 / float(log.sample_rate_hz)
    z, fz, fit, hold = trial_arrays(log, cfg)
    if not fit.any():
        raise UsageError("no samples left to fit; lower holdout_fraction")
    z, fz, fit_j, hold_j = jax.device_put((z, fz, fit, hold))  # no program compiled per array
    theta0 = _to_theta_j(cfg.law, p0)
    fit_d0 = source == "fit"
    u_start = theta0.pop("u_d0")
    static = {"law_name": cfg.law, "dt": dt}

    l0 = float(_loss_j(theta0, u_start, z, fz, fit_j, **static))
    if not np.isfinite(l0):
        raise SoftforceError("the loss is not finite at the starting parameters; check the log's units (m, N)")
    history = []
    best = [l0, theta0, u_start]

    def keep(v, th, u):
        v = float(v)
        history.append(v)
        if np.isfinite(v) and v < best[0]:
            best[:] = [v, th, u]

    bar = progress_bar(total=cfg.adam_steps + cfg.lbfgs_steps, desc="identify", unit="step", enabled=progress)
    # 1. Adam on the law's parameters, the preload held at its start.
    th, u = theta0, u_start
    if cfg.adam_steps:
        hp = {"lr": np.float64(cfg.adam_lr), "steps": np.float64(cfg.adam_steps)}
        st = _adam_init(th, hp)
        for _ in range(cfg.adam_steps):
            new, st, v = _adam_step(th, st, u, z, fz, fit_j, hp, **static)
            keep(v, th, u)
            th = new
            bar.update(1)
        keep(_loss_j(th, u, z, fz, fit_j, **static), th, u)
        _, th, u = best
    # 2. The preload: the best of a log grid with those parameters (its gradient vanishes
    #    wherever the model keeps contact, so descent alone can stall on a too-deep preload).
    if fit_d0:
        d = np.r_[np.geomspace(1e-3, 3e-2, 30), MAX_PRELOAD_DEPTH_M / (1.0 + np.exp(-float(u)))]
        cand = jax.device_put(np.log(d / (MAX_PRELOAD_DEPTH_M - d)))
        losses = np.asarray(_loss_grid(th, cand, z, fz, fit_j, **static))
        u = jax.device_put(np.asarray(cand)[int(np.nanargmin(losses))])
        keep(np.nanmin(losses), th, u)
    # 3. L-BFGS on everything fitted.
    if cfg.lbfgs_steps:
        x = th | {"u_d0": u} if fit_d0 else th
        u_fixed = u
        split = _split_u if fit_d0 else (lambda t: (t, u_fixed))
        st = _lbfgs_init(x)  # the step returns strong types: a weak-typed start would compile it twice
        prev, still = None, 0
        for _ in range(cfg.lbfgs_steps):
            new, st, v = _lbfgs_step(x, st, u_fixed, z, fz, fit_j, **static, fit_d0=fit_d0)
            keep(v, *split(x))
            v = float(v)
            if not np.isfinite(v):
                break
            x = new
            bar.update(1)
            still = still + 1 if prev is not None and abs(prev - v) <= LBFGS_RTOL * abs(v) else 0
            prev = v
            if still >= LBFGS_PATIENCE:  # converged: the remaining steps would not move the loss
                break
        keep(_objective_j(x, u_fixed, z, fz, fit_j, **static, fit_d0=fit_d0), *split(x))
    bar.close()
    _, th, u = best
    law, d0_fit = _from_theta_j(cfg.law, th | {"u_d0": u})
    r_fit, r_hold = (float(v) for v in _rmses(th, u, z, fz, fit_j, hold_j, **static))
    i_fit, i_hold = (float(v) for v in _rmses(theta0, u_start, z, fz, fit_j, hold_j, **static))
    fit_idx = np.flatnonzero(fit.ravel())
    t_fit = th | {"u_d0": u} if fit_d0 else th

    def jacobian():
        jac = _jacobian(t_fit, u, z, fz, **static, fit_d0=fit_d0)
        cols = [np.asarray(leaf, np.float64).reshape(leaf.shape[0], -1) for leaf in jax.tree_util.tree_leaves(jac)]
        return np.concatenate(cols, axis=1)[fit_idx]  # the order of ravel_pytree(t_fit)

    std = _std_errors(cfg.law, t_fit, jacobian, r_fit**2)
    return IdentifyResult(
        law=jax.tree_util.tree_map(np.asarray, law),
        params=_physical(cfg.law, law, d0_fit),
        preload_source=source,
        rmse_fit_n=r_fit,
        rmse_holdout_n=r_hold if hold.any() else float("nan"),
        initial_rmse_fit_n=i_fit,
        initial_rmse_holdout_n=i_hold if hold.any() else float("nan"),
        loss_history=history,
        wall_s=time.perf_counter() - t_start,
        n_fit=int(fit.sum()),
        n_holdout=int(hold.sum()),
        std_errors=std,
    )


_THETA_NAMES = {"u_d0": "preload_depth_m", "log_k_eq": "k_eq_n_per_m", "log_k_branch": "k_branch_n_per_m",
                "log_tau": "tau_branch_s", "log_k": "stiffness_n_per_m", "log_c": "damping_ns_per_m",
                "log_f_ref": "force_at_5mm_n", "u_exponent": "exponent", "log_d": "damping_s_per_m"}


def _std_errors(law_name: str, th: dict, jacobian, sigma2: float):
    """Gauss-Newton standard errors per parameter (see `IdentifyResult.std_errors`), or None on failure.

    `jacobian()` gives the fitted samples' residual Jacobian in the order of ``ravel_pytree(th)``.
    """
    try:
        J = np.asarray(jacobian(), np.float64)
        norms = np.linalg.norm(J, axis=0)
        cov = sigma2 * np.linalg.pinv(J.T @ J)
    except Exception:  # noqa: BLE001 - a diagnostic; the fit stands without it
        return None
    var = np.clip(np.diag(cov), 0.0, None)
    var = np.where(norms > 1e-9 * max(norms.max(), 1e-300), var, np.nan)  # no sensitivity: not determined
    sd = _unravel_like(th, np.asarray(np.sqrt(var), jnp.result_type(float)))
    out = {}
    for k, v in sd.items():
        v = np.asarray(v, float)
        if k == "u_exponent":
            sig = 1.0 / (1.0 + np.exp(-float(th[k])))
            v = 2.0 * sig * (1.0 - sig) * v
        if k == "u_d0":
            v = (1.0 - 1.0 / (1.0 + np.exp(-float(th[k])))) * v  # relative: d ln d0 / du = 1 - sigmoid(u)
        v = np.where(np.isfinite(v), v, None) if v.ndim else (float(v) if np.isfinite(v) else None)
        if law_name == "hysteretic" and k in ("log_k_branch", "log_tau"):
            order = np.argsort(np.asarray(th["log_tau"]))  # the order of `_physical`
            v = v[order]
        out[_THETA_NAMES[k]] = v.tolist() if isinstance(v, np.ndarray) else v
    return out
