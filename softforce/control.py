"""Force controllers: P, PI, P/PI with neural feedforward, the compliance controller, the RBF actor-critic.

Every controller is a small static Python object with two pure, jittable methods,

* ``init(params, key) -> state``
* ``step(params, state, inp: ControlInput) -> (state, v_cmd_mps)``

and its parameters are a pytree (a `flax.struct` dataclass), so a sweep is
``jax.vmap`` over parameters or keys and a real 125 Hz loop calls ``step`` once a
sample. ``v_cmd_mps`` is the commanded tool velocity along the tool axis (m/s,
positive presses into the sponge); ``e = F_r - F`` (N).

Examples:
  >>> import jax
  >>> ctrl = PIController()
  >>> params = PIParams(kp_mps_per_n=1e-3, ki_mps_per_ns=2e-3)
  >>> state = ctrl.init(params, jax.random.key(0))
  >>> state, v = ctrl.step(params, state, ControlInput.of(force_n=1.0, force_ref_n=3.0))
  >>> round(float(v), 6)  # 1e-3 * 2 + 2e-3 * 2 * 0.008
  0.002032
"""

from __future__ import annotations

import abc

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .errors import UsageError, check_range

__all__ = [
    "MAX_GAINS",
    "ControlInput",
    "Controller",
    "PParams",
    "PController",
    "PIParams",
    "PIController",
    "FeedforwardParams",
    "FeedforwardPIController",
    "ComplianceParams",
    "ComplianceController",
    "ActorCriticParams",
    "ActorCriticController",
    "rbf_features",
    "EitherParams",
    "EitherController",
    "CONTROL_DT_S",
]

from .timing import CONTROL_DT_S  # noqa: E402 (re-exported)


@struct.dataclass
class ControlInput:
    """What a controller sees at one sample.

    Attributes:
      force_n: measured force (N), zeroed at trial start.
      z_m: measured tool position (m), zeroed at trial start, positive into the sponge.
      force_ref_n: reference force (N).
      z_ref_m: reference position (m) (compliance controller).
      z_ref_rate_mps: reference velocity (m/s) (compliance controller).
      step: sample index within the trial.
      active: False while the arm is halted (protective stop): learning controllers pause.
    """

    force_n: jax.Array
    z_m: jax.Array
    force_ref_n: jax.Array
    z_ref_m: jax.Array
    z_ref_rate_mps: jax.Array
    step: jax.Array
    active: jax.Array = True

    @classmethod
    def of(cls, force_n=0.0, z_m=0.0, force_ref_n=0.0, z_ref_m=0.0, z_ref_rate_mps=0.0, step=0, active=True):
        f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
        return cls(f(force_n), f(z_m), f(force_ref_n), f(z_ref_m), f(z_ref_rate_mps), jnp.asarray(step, jnp.int32),
                   jnp.asarray(active, bool))


MAX_GAINS = {"kp_mps_per_n": 1.0, "ki_mps_per_ns": 10.0, "ff_scale": 10.0}
"""The largest gains the fixed-gain controllers take: kp (m/s per N), ki (m/s per N s), the feedforward's weight
(dimensionless). Their ``validate``, the jobs' options and `softforce.jobs.tune_grad`'s projection use them."""


class Controller(abc.ABC):
    """Abstract base: a static object with pure ``init`` and ``step``; subclasses are frozen dataclasses.

    A subclass implements `init` and `step`; `default_params`, `new_trial` and `validate` have defaults.
    """

    name = "controller"
    dt_s: float = CONTROL_DT_S

    @abc.abstractmethod
    def init(self, params, key):
        """The controller's state at the start of a run."""

    @abc.abstractmethod
    def step(self, params, state, inp: ControlInput):
        """One control period: ``(state, inp) -> (state, v_cmd_mps)``."""

    def new_trial(self, params, state, key):
        """State at the start of a new trial (default: a fresh `init`; the actor-critic keeps its weights)."""
        return self.init(params, key)

    def validate(self, params) -> None:
        """Check parameters before jit (raises `UsageError`)."""

    def check(self, params) -> None:
        """`validate`, and another controller's parameters refused by name (raises `UsageError`).

        Examples:
          >>> PIController().check(PParams(1e-3))
          Traceback (most recent call last):
          ...
          softforce.errors.UsageError: PIController takes PIParams, not PParams
        """
        try:
            self.validate(params)
        except AttributeError:  # a field this controller reads is not there: another controller's parameters
            try:
                expected = type(self.default_params()).__name__
            except UsageError:  # no defaults (the feedforward needs a trained model)
                expected = "its own parameters"
            raise UsageError(f"{type(self).__name__} takes {expected}, not {type(params).__name__}") from None

    def default_params(self):
        """The controller's default parameter pytree (a controller that needs a trained model has none)."""
        raise UsageError(f"{type(self).__name__} has no default parameters; build them (e.g. softforce.jobs.study.make_controller)")


# ---------------------------------------------------------------------------------------------
# P and PI


@struct.dataclass
class PParams:
    """P gain: V = kp e.

    Attributes:
      kp_mps_per_n: proportional gain (m/s per N), >= 0.
    """

    kp_mps_per_n: jax.Array = 1.0e-3


@struct.dataclass
class PIParams:
    """PI gains: V = kp e + ki integral(e dt).

    Attributes:
      kp_mps_per_n: proportional gain (m/s per N), >= 0.
      ki_mps_per_ns: integral gain (m/s per N s), >= 0.
    """

    kp_mps_per_n: jax.Array = 1.0e-3
    ki_mps_per_ns: jax.Array = 1.0e-3


@struct.dataclass
class IntegralState:
    integral_ns: jax.Array


@dataclasses.dataclass(frozen=True)
class PController(Controller):
    """P force controller, V = kp (F_r - F)."""

    name = "P"

    def default_params(self):
        return PParams()

    def init(self, params, key):
        return IntegralState(integral_ns=jnp.zeros(()))

    def step(self, params, state, inp):
        e = inp.force_ref_n - inp.force_n
        return state, params.kp_mps_per_n * e

    def validate(self, params):
        check_range("PParams.kp_mps_per_n", params.kp_mps_per_n, 0.0, MAX_GAINS["kp_mps_per_n"])


@dataclasses.dataclass(frozen=True)
class PIController(Controller):
    """PI force controller, V = kp e + ki integral(e dt), integral by the rectangle rule."""

    name = "PI"

    def default_params(self):
        return PIParams()

    def init(self, params, key):
        return IntegralState(integral_ns=jnp.zeros(()))

    def step(self, params, state, inp):
        e = inp.force_ref_n - inp.force_n
        integral = state.integral_ns + e * self.dt_s
        return IntegralState(integral), params.kp_mps_per_n * e + params.ki_mps_per_ns * integral

    def validate(self, params):
        check_range("PIParams.kp_mps_per_n", params.kp_mps_per_n, 0.0, MAX_GAINS["kp_mps_per_n"])
        check_range("PIParams.ki_mps_per_ns", params.ki_mps_per_ns, 0.0, MAX_GAINS["ki_mps_per_ns"])


# ---------------------------------------------------------------------------------------------
# Feedforward


@struct.dataclass
class FeedforwardParams:
    """P/PI with the neural sponge model's velocity as feedforward.

    V = ff_scale * v_NN(F_r, p_(t-1), p_t) + kp e + ki integral(e dt), with the
    positions through the online causal Butterworth filter; the feedforward is
    off during the filter's warm-up (the first `warmup_samples` samples).

    Attributes:
      kp_mps_per_n: proportional gain (m/s per N).
      ki_mps_per_ns: integral gain (m/s per N s); 0 gives P+FF.
      ff_scale: feedforward weight (1 in the study).
      neural: the neural model's pytree (`softforce.model.NeuralParams`).
      filter: online low-pass coefficients (`softforce.signal` coefficients pytree).
      warmup_samples: samples before the feedforward switches on.
    """

    kp_mps_per_n: jax.Array
    ki_mps_per_ns: jax.Array
    neural: object
    filter: object
    ff_scale: jax.Array = 1.0
    warmup_samples: jax.Array = 300


@struct.dataclass
class FeedforwardState:
    integral_ns: jax.Array
    filter_state: object
    z_filt_prev_m: jax.Array
    v_ff_mps: jax.Array


@dataclasses.dataclass(frozen=True)
class FeedforwardPIController(Controller):
    """PI (or P, with ki = 0) plus the neural feedforward velocity."""

    name = "PI+FF"

    def init(self, params, key):
        from . import signal

        return FeedforwardState(
            integral_ns=jnp.zeros(()),
            filter_state=signal.lowpass_init(params.filter, 0.0),
            z_filt_prev_m=jnp.zeros(()),
            v_ff_mps=jnp.zeros(()),
        )

    def step(self, params, state, inp):
        from . import model, signal

        e = inp.force_ref_n - inp.force_n
        integral = state.integral_ns + e * self.dt_s
        fstate, z_filt = signal.lowpass_step(params.filter, state.filter_state, inp.z_m)
        x = jnp.stack([inp.force_ref_n, state.z_filt_prev_m, z_filt])
        v_ff = model.apply(params.neural, x)
        on = (inp.step >= params.warmup_samples).astype(v_ff.dtype)
        v = params.ff_scale * on * v_ff + params.kp_mps_per_n * e + params.ki_mps_per_ns * integral
        return FeedforwardState(integral, fstate, z_filt, v_ff), v

    def validate(self, params):
        check_range("FeedforwardParams.kp_mps_per_n", params.kp_mps_per_n, 0.0, MAX_GAINS["kp_mps_per_n"])
        check_range("FeedforwardParams.ki_mps_per_ns", params.ki_mps_per_ns, 0.0, MAX_GAINS["ki_mps_per_ns"])
        check_range("FeedforwardParams.ff_scale", params.ff_scale, 0.0, MAX_GAINS["ff_scale"])
        check_range("FeedforwardParams.warmup_samples", params.warmup_samples, 0, None)


# ---------------------------------------------------------------------------------------------
# Compliance (data collection)


@struct.dataclass
class ComplianceParams:
    """Compliance controller of the data collection: V = p_r' - a F + kp (p_r - p).

    Attributes:
      a_mps_per_n: force admittance (m/s per N), >= 0.
      kp_per_s: position gain (1/s), >= 0.
    """

    a_mps_per_n: jax.Array = 2.0e-4
    kp_per_s: jax.Array = 1.0


@dataclasses.dataclass(frozen=True)
class ComplianceController(Controller):
    """Tracks a position reference while yielding to force, to keep contact without large forces."""

    name = "compliance"

    def default_params(self):
        return ComplianceParams()

    def init(self, params, key):
        return IntegralState(integral_ns=jnp.zeros(()))

    def step(self, params, state, inp):
        v = inp.z_ref_rate_mps - params.a_mps_per_n * inp.force_n + params.kp_per_s * (inp.z_ref_m - inp.z_m)
        return state, v

    def validate(self, params):
        check_range("ComplianceParams.a_mps_per_n", params.a_mps_per_n, 0.0, 1.0)
        check_range("ComplianceParams.kp_per_s", params.kp_per_s, 0.0, 1000.0)


# ---------------------------------------------------------------------------------------------
# RBF actor-critic


def rbf_centres(n: int = 41, error_range_n=(-2.0, 2.0), integral_range_ns=(-1.0, 1.0)):
    """Centres spread linearly: `n` over the error range (N) and `n` over its integral (N s)."""
    return np.linspace(*error_range_n, n), np.linspace(*integral_range_ns, n)


def rbf_features(x, centres_e, centres_i, width_e, width_i, kind: str = "separable"):
    """Gaussian RBF features phi(x) = exp(-1/2 (x - c)^T B^-1 (x - c)) of x = [e, int e].

    Args:
      x: state [e (N), integral of e (N s)], shape (2,).
      centres_e: centres along the error axis (N), shape (n,).
      centres_i: centres along the integral axis (N s), shape (n,).
      width_e: standard deviation along the error axis (N); B = diag(width_e^2, width_i^2).
      width_i: standard deviation along the integral axis (N s).
      kind: ``"separable"`` (2n features: one 1-D RBF per axis, concatenated) or
        ``"product"`` (n^2 features on the product grid).

    Returns:
      Features, shape (2n,) or (n^2,).

    Examples:
      >>> import jax.numpy as jnp
      >>> ce, ci = jnp.linspace(-2.0, 2.0, 41), jnp.linspace(-1.0, 1.0, 41)   # the study's centres
      >>> phi = rbf_features(jnp.zeros(2), ce, ci, 0.1, 0.05)
      >>> phi.shape, float(phi[20])                     # centre 20 of the error axis sits at e = 0
      ((82,), 1.0)
      >>> rbf_features(jnp.zeros(2), ce, ci, 0.1, 0.05, kind="product").shape
      (1681,)
    """
    ge = jnp.exp(-0.5 * ((x[0] - centres_e) / width_e) ** 2)
    gi = jnp.exp(-0.5 * ((x[1] - centres_i) / width_i) ** 2)
    if kind == "separable":
        return jnp.concatenate([ge, gi])
    if kind == "product":
        return (ge[:, None] * gi[None, :]).reshape(-1)
    raise UsageError(f"unknown RBF feature kind {kind!r}; allowed: 'separable', 'product'")


@struct.dataclass
class ActorCriticParams:
    """Hyperparameters (and initial weights) of the RBF actor-critic.

    Reward r = Q11 e^2 + Q22 (int e)^2 + R u^2 with Q11, Q22, R <= 0 (the study's
    convention: it maximised negative weights). Exploration du = sigma N(0, 1) (the study's
    du ~ beta N(0, 1): `explore_std_mps` is a standard deviation, as the study's text gives
    it), sigma decaying from `explore_std_init_mps` to `explore_std_mps` and the learning
    rates from `lr_boost` times their value to it, with time constant
    `decay_samples` (samples counted over all trials, so training episodes carry over).

    Attributes:
      actor_lr: actor learning rate alpha_a.
      critic_lr: critic learning rate alpha_c.
      gamma: discount.
      lam: eligibility-trace decay lambda.
      q11: reward weight of e^2 (per N^2, <= 0).
      q22: reward weight of (int e)^2 (per (N s)^2, <= 0).
      r: reward weight of u^2 (per (m/s)^2, <= 0).
      explore_std_mps: final exploration standard deviation (m/s); Table 4.1's "Exploration"
        column (5e-7 sinusoid, 1e-7 step) read as a standard deviation.
      explore_std_init_mps: initial exploration standard deviation (m/s); the text's "standard
        deviation 5e-5" early in training.
      lr_boost: initial learning-rate multiplier (>= 1).
      decay_samples: decay time constant of exploration and learning rates (samples).
      learn: 1.0 keeps learning (online), 0.0 freezes the weights.
      actor_w: initial actor weights psi (m/s per feature).
      critic_w: initial critic weights theta (reward units per feature).
    """

    actor_lr: jax.Array = 1e-4
    critic_lr: jax.Array = 1e-4
    gamma: jax.Array = 0.99
    lam: jax.Array = 0.9
    q11: jax.Array = -1e7
    q22: jax.Array = -1e7
    r: jax.Array = 0.0
    explore_std_mps: jax.Array = 5e-7
    explore_std_init_mps: jax.Array = 5e-5
    lr_boost: jax.Array = 1.0
    decay_samples: jax.Array = 3300.0
    learn: jax.Array = 1.0
    actor_w: jax.Array | None = None
    critic_w: jax.Array | None = None


@struct.dataclass
class ActorCriticState:
    actor_w: jax.Array
    critic_w: jax.Array
    trace: jax.Array
    integral_ns: jax.Array
    prev_x: jax.Array
    prev_du: jax.Array
    prev_u: jax.Array
    has_prev: jax.Array
    samples: jax.Array
    key: jax.Array
    actor_trace: jax.Array | None = None
    du_hist: jax.Array | None = None
    phi_hist: jax.Array | None = None
    td_ms: jax.Array | None = None
    force_filt_n: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class ActorCriticController(Controller):
    """The study's model-free RBF actor-critic with an accumulating eligibility trace.

    Per sample, with x = [e, int e] measured now and the previous (x_, u_, du_):
    r = rho(x_, u_); delta = r + gamma V(x) - V(x_); z = lam gamma z + phi(x_);
    theta += alpha_c delta z; psi += alpha_a delta du_ phi(x_); then
    u = psi^T phi(x) + du with du ~ N(0, var). Learning continues while evaluated.

    Attributes:
      n_centres: RBF centres per axis (41 in the study).
      error_range_n: (low, high) span of the error centres (N).
      integral_range_ns: (low, high) span of the integral centres (N s).
      features: ``"separable"`` (default) or ``"product"``.
      max_speed_mps: clamp on the actor's output (the study's |v| < 0.05 m/s).
      actor_trace: departure: an eligibility trace on the actor too,
        z_a = lam gamma z_a + du phi, psi += alpha_a delta z_a.
      credit_delay: departure: pair the TD error of x_{t-1} -> x_t with the exploration (and
        features) of `credit_delay` samples earlier, the action that could have caused it under
        a command latency of that many samples (0: Algorithm 1).
      normalize_td: departure: the actor's step uses delta divided by a running RMS of delta
        (time constant 1000 samples), so its size does not scale with Q e^2.
      force_filter_tau_s: departure: a first-order low-pass (time constant, s) on the measured
        force before the state is formed (0: none).

    The defaults are the study's Algorithm 1; every option is a documented departure
    (docs/reproduction.md, the actor-critic question).
    """

    n_centres: int = 41
    error_range_n: tuple = (-2.0, 2.0)
    integral_range_ns: tuple = (-1.0, 1.0)
    features: str = "separable"
    max_speed_mps: float = 0.05
    actor_trace: bool = False
    credit_delay: int = 0
    normalize_td: bool = False
    force_filter_tau_s: float = 0.0

    name = "AC"

    @property
    def n_features(self) -> int:
        return 2 * self.n_centres if self.features == "separable" else self.n_centres**2

    def default_params(self):
        return ActorCriticParams()

    def phi(self, x):
        """Features of x, saturated at the edges of the centre ranges.

        Saturating keeps states beyond the centres from looking like V = 0, which
        with negative rewards would be the best value of all and lure the actor out.
        """
        x = jnp.stack([jnp.clip(x[0], *self.error_range_n), jnp.clip(x[1], *self.integral_range_ns)])
        ce, ci = rbf_centres(self.n_centres, self.error_range_n, self.integral_range_ns)
        we = (self.error_range_n[1] - self.error_range_n[0]) / (self.n_centres - 1)
        wi = (self.integral_range_ns[1] - self.integral_range_ns[0]) / (self.n_centres - 1)
        return rbf_features(x, jnp.asarray(ce), jnp.asarray(ci), we, wi, self.features)

    def init(self, params, key):
        n = self.n_features
        aw = jnp.zeros(n) if params.actor_w is None else jnp.broadcast_to(jnp.asarray(params.actor_w, float), (n,))
        cw = jnp.zeros(n) if params.critic_w is None else jnp.broadcast_to(jnp.asarray(params.critic_w, float), (n,))
        return ActorCriticState(
            actor_w=aw,
            critic_w=cw,
            trace=jnp.zeros(n),
            integral_ns=jnp.zeros(()),
            prev_x=jnp.zeros(2),
            prev_du=jnp.zeros(()),
            prev_u=jnp.zeros(()),
            has_prev=jnp.zeros((), bool),
            samples=jnp.zeros((), jnp.int32),
            key=key,
            **self._variant_state(n),
        )

    def _variant_state(self, n):
        out = {}
        if self.actor_trace:
            out["actor_trace"] = jnp.zeros(n)
        if self.credit_delay:
            out["du_hist"] = jnp.zeros(self.credit_delay + 1)
            out["phi_hist"] = jnp.zeros((self.credit_delay + 1, n))
        if self.normalize_td:
            out["td_ms"] = jnp.zeros(())
        if self.force_filter_tau_s:
            out["force_filt_n"] = jnp.zeros(())
        return out

    def new_trial(self, params, state: ActorCriticState, key) -> ActorCriticState:
        """Keep the learnt weights and schedules, reset the integral and the trace for a new trial."""
        fresh = {k: jnp.zeros_like(v) for k, v in self._variant_state(self.n_features).items() if k != "td_ms"}
        return state.replace(
            key=key,
            trace=jnp.zeros_like(state.trace),
            integral_ns=jnp.zeros(()),
            has_prev=jnp.zeros((), bool),
            **fresh,
        )

    def reward(self, params, x, u):
        return params.q11 * x[0] ** 2 + params.q22 * x[1] ** 2 + params.r * u**2

    def step(self, params, state, inp):
        if self.credit_delay or self.actor_trace or self.normalize_td or self.force_filter_tau_s:
            return self._step_variant(params, state, inp)
        e = inp.force_ref_n - inp.force_n
        integral = state.integral_ns + e * self.dt_s
        x = jnp.stack([e, integral])
        decay = jnp.exp(-state.samples.astype(float) / params.decay_samples)
        lr_mult = params.learn * inp.active * (1.0 + (params.lr_boost - 1.0) * decay)

        phi_prev = self.phi(state.prev_x)
        r = self.reward(params, state.prev_x, state.prev_u)
        delta = r + params.gamma * (state.critic_w @ self.phi(x)) - state.critic_w @ phi_prev
        delta = jnp.where(state.has_prev, delta, 0.0)
        trace = jnp.where(state.has_prev, params.lam * params.gamma * state.trace + phi_prev, state.trace)
        critic_w = state.critic_w + lr_mult * params.critic_lr * delta * trace
        actor_w = state.actor_w + lr_mult * params.actor_lr * delta * state.prev_du * phi_prev

        key, k = jax.random.split(state.key)
        std = params.explore_std_mps + (params.explore_std_init_mps - params.explore_std_mps) * decay
        du = std * jax.random.normal(k) * jnp.minimum(params.learn, 1.0)
        u = jnp.clip(actor_w @ self.phi(x) + du, -self.max_speed_mps, self.max_speed_mps)
        new = ActorCriticState(
            actor_w=actor_w,
            critic_w=critic_w,
            trace=trace,
            integral_ns=integral,
            prev_x=x,
            prev_du=du,
            prev_u=u,
            has_prev=jnp.ones((), bool),
            samples=state.samples + 1,
            key=key,
        )
        return new, u

    def _step_variant(self, params, state, inp):
        """`step` with the departures switched on (the same algorithm when all are off)."""
        force = inp.force_n
        updates = {}
        if self.force_filter_tau_s:
            a = jnp.exp(-self.dt_s / self.force_filter_tau_s)
            force = jnp.where(state.has_prev, a * state.force_filt_n + (1.0 - a) * force, force)
            updates["force_filt_n"] = force
        e = inp.force_ref_n - force
        integral = state.integral_ns + e * self.dt_s
        x = jnp.stack([e, integral])
        decay = jnp.exp(-state.samples.astype(float) / params.decay_samples)
        lr_mult = params.learn * inp.active * (1.0 + (params.lr_boost - 1.0) * decay)

        phi_prev = self.phi(state.prev_x)
        r = self.reward(params, state.prev_x, state.prev_u)
        delta = r + params.gamma * (state.critic_w @ self.phi(x)) - state.critic_w @ phi_prev
        delta = jnp.where(state.has_prev, delta, 0.0)
        trace = jnp.where(state.has_prev, params.lam * params.gamma * state.trace + phi_prev, state.trace)
        critic_w = state.critic_w + lr_mult * params.critic_lr * delta * trace

        if self.credit_delay:
            du_c, phi_c = state.du_hist[-1], state.phi_hist[-1]
        else:
            du_c, phi_c = state.prev_du, phi_prev
        delta_a = delta
        if self.normalize_td:
            ms = jnp.where(state.has_prev, state.td_ms + 1e-3 * (delta**2 - state.td_ms), state.td_ms)
            delta_a = delta / jnp.sqrt(ms + 1e-30)
            delta_a = jnp.where(ms > 0, delta_a, 0.0)
            updates["td_ms"] = ms
        if self.actor_trace:
            z_a = jnp.where(state.has_prev, params.lam * params.gamma * state.actor_trace + du_c * phi_c, state.actor_trace)
            actor_w = state.actor_w + lr_mult * params.actor_lr * delta_a * z_a
            updates["actor_trace"] = z_a
        else:
            actor_w = state.actor_w + lr_mult * params.actor_lr * delta_a * du_c * phi_c

        key, k = jax.random.split(state.key)
        std = params.explore_std_mps + (params.explore_std_init_mps - params.explore_std_mps) * decay
        du = std * jax.random.normal(k) * jnp.minimum(params.learn, 1.0)
        phi_x = self.phi(x)
        u = jnp.clip(actor_w @ phi_x + du, -self.max_speed_mps, self.max_speed_mps)
        if self.credit_delay:
            updates["du_hist"] = jnp.concatenate([du[None], state.du_hist[:-1]])
            updates["phi_hist"] = jnp.concatenate([phi_x[None], state.phi_hist[:-1]])
        new = state.replace(actor_w=actor_w, critic_w=critic_w, trace=trace, integral_ns=integral, prev_x=x, prev_du=du,
                            prev_u=u, has_prev=jnp.ones((), bool), samples=state.samples + 1, key=key, **updates)
        return new, u

    def pi_actor_weights(self, kp_mps_per_n, ki_mps_per_ns) -> np.ndarray:
        """Actor weights psi whose policy approximates a PI, u = kp e + ki int e (least squares).

        The warm start of the ``warm`` variants: the actor starts as the tuned PI inside the
        centre ranges (and saturates outside them, where the features saturate). Separable
        features only.

        Examples:
          >>> import jax.numpy as jnp
          >>> ac = ActorCriticController()
          >>> w = ac.pi_actor_weights(1e-3, 1e-2)
          >>> round(float(w @ ac.phi(jnp.array([1.0, 0.5]))), 4)  # 1e-3 * 1 + 1e-2 * 0.5
          0.006
        """
        if self.features != "separable":
            raise UsageError("pi_actor_weights needs separable features")
        ce, ci = rbf_centres(self.n_centres, self.error_range_n, self.integral_range_ns)
        we = (self.error_range_n[1] - self.error_range_n[0]) / (self.n_centres - 1)
        wi = (self.integral_range_ns[1] - self.integral_range_ns[0]) / (self.n_centres - 1)
        ge = np.linspace(*self.error_range_n, 801)
        gi = np.linspace(*self.integral_range_ns, 801)
        fe = np.exp(-0.5 * ((ge[:, None] - ce[None, :]) / we) ** 2)
        fi = np.exp(-0.5 * ((gi[:, None] - ci[None, :]) / wi) ** 2)
        w_e = np.linalg.lstsq(fe, kp_mps_per_n * ge, rcond=None)[0]
        w_i = np.linalg.lstsq(fi, ki_mps_per_ns * gi, rcond=None)[0]
        return np.concatenate([w_e, w_i])

    def validate(self, params):
        for name in ["actor_lr", "critic_lr"]:
            check_range(f"ActorCriticParams.{name}", getattr(params, name), 0.0, 1.0)
        check_range("ActorCriticParams.gamma", params.gamma, 0.0, 1.0)
        check_range("ActorCriticParams.lam", params.lam, 0.0, 1.0)
        for name in ["q11", "q22", "r"]:
            check_range(f"ActorCriticParams.{name} (reward weights are <= 0)", getattr(params, name), None, 0.0)
        check_range("ActorCriticParams.explore_std_mps", params.explore_std_mps, 0.0, 0.05)
        check_range("ActorCriticParams.explore_std_init_mps", params.explore_std_init_mps, 0.0, 0.05)
        check_range("ActorCriticParams.lr_boost", params.lr_boost, 1.0, None)
        check_range("ActorCriticParams.decay_samples", params.decay_samples, 0.0, None, low_inclusive=False)
        check_range("ActorCriticParams.learn", params.learn, 0.0, 1.0)
        if params.actor_w is not None and not isinstance(params.actor_w, jax.core.Tracer):
            n = np.shape(params.actor_w)[-1] if np.ndim(params.actor_w) else 1
            if np.ndim(params.actor_w) and n != self.n_features:
                raise UsageError(f"ActorCriticParams.actor_w must have {self.n_features} weights, one per feature of this "
                                 f"controller (got {n})")


# ---------------------------------------------------------------------------------------------
# Two kinds in one batch


@struct.dataclass
class EitherParams:
    """Parameters of an `EitherController`: both controllers' and which one drives.

    Attributes:
      first: the first controller's parameters.
      second: the second controller's parameters.
      use_second: True where the second controller's command is sent (bool; one per environment
        of a batch).
    """

    first: object
    second: object
    use_second: jax.Array = False


@dataclasses.dataclass(frozen=True)
class EitherController(Controller):
    """One of two controllers per environment: a batch of two kinds (an actor-critic and a PI) as one rollout.

    Both controllers run every sample and keep their own state; `EitherParams.use_second` picks
    whose command is sent. Each environment's numbers are those of its own controller alone (the
    other one's state never reaches it), so one time loop on a device serves both kinds, where
    two rollouts would run two loops one after the other.

    Attributes:
      first: a controller.
      second: another controller.

    Examples:
      >>> import jax, jax.numpy as jnp
      >>> ctrl = EitherController(PController(), PIController())
      >>> params = EitherParams(PParams(1e-3), PIParams(1e-3, 1.0), use_second=jnp.asarray([False, True]))
      >>> states = jax.vmap(ctrl.init, in_axes=(EitherParams(None, None, 0), None))(params, jax.random.key(0))
      >>> inp = ControlInput.of(force_n=1.0, force_ref_n=3.0)
      >>> _, v = jax.vmap(ctrl.step, in_axes=(EitherParams(None, None, 0), 0, None))(params, states, inp)
      >>> [round(float(x), 6) for x in v]  # P: 1e-3 * 2; PI: 1e-3 * 2 + 1.0 * 2 * 0.008
      [0.002, 0.018]
    """

    first: Controller
    second: Controller

    name = "either"

    def init(self, params: EitherParams, key):
        return self.first.init(params.first, key), self.second.init(params.second, key)

    def step(self, params: EitherParams, state, inp):
        s1, v1 = self.first.step(params.first, state[0], inp)
        s2, v2 = self.second.step(params.second, state[1], inp)
        return (s1, s2), jnp.where(params.use_second, v2, v1)

    def new_trial(self, params: EitherParams, state, key):
        return self.first.new_trial(params.first, state[0], key), self.second.new_trial(params.second, state[1], key)

    def validate(self, params: EitherParams) -> None:
        self.first.validate(params.first)
        self.second.validate(params.second)
