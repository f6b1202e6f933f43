"""Contact laws between the tool and the sponge: Kelvin-Voigt, Hunt-Crossley and a hysteretic sponge.

All laws are `flax.struct` pytrees of parameters (so a batch of sponges is a pytree
of arrays, ready for `jax.vmap`) with pure methods:

* ``law.init_state(depth_m)`` -> contact state, relaxed at a constant tool depth;
* ``law.step(state, depth_m, dt_s)`` -> ``(state, force_n, surface_m)``.

Sign convention (one axis): ``depth_m`` is the tool tip's depth below the
*undeformed* sponge top, positive into the sponge, negative above it. ``force_n``
is the compressive force on the tool, never negative. ``surface_m`` is the depth of
the (possibly still compressed) sponge top.

The hysteretic sponge (the default) is a generalized-Maxwell solid behind a
massless surface: an equilibrium spring ``k_eq`` in parallel with Maxwell branches
(spring ``k_i`` in series with a dashpot of time constant ``tau_i``). With branch
states ``q_i`` (m), the sponge pushes on its surface at depth ``s`` with
``k_eq s + sum_i k_i (s - q_i)``; the free surface rests where that vanishes,
``s_free = sum_i k_i q_i / (k_eq + sum_i k_i)``. The tool is in contact when it is
below ``s_free``; then ``s = depth`` and::

    F = (k_eq + sum_i k_i) * max(depth - s_free, 0)

The branches relax exactly over a step, ``q_i <- s + (q_i - s) exp(-dt / tau_i)``.
Consequences, as on the real sponge: force leads displacement (a loss per cycle);
after unloading the surface recovers with the branch time constants, and the
longer it was held, the more the slow branches relaxed, so the slower it recovers;
a tool retracting faster than that loses contact and regains it continuously; the
force is never negative. ``smooth_width_m > 0`` replaces ``max`` by a softplus of
that width (the smooth variant for gradients); ``0`` is the exact law.

Examples:
  >>> import jax.numpy as jnp
  >>> sponge = default_sponge()
  >>> depth = jnp.linspace(0.0, 0.006, 200)
  >>> out = simulate_indentation(sponge, depth, 0.008)
  >>> out.force.shape, bool((out.force >= 0).all())
  ((200,), True)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .errors import UsageError, check_range

__all__ = [
    "KelvinVoigt",
    "HuntCrossley",
    "HystereticSponge",
    "Indentation",
    "default_sponge",
    "scaled_sponge",
    "simulate_indentation",
    "validate_law",
]


def _softplus_max(x, width):
    """max(x, 0), or its softplus smoothing of `width` (m) when width > 0."""
    w = jnp.maximum(width, 1e-12)
    smooth = w * jax.nn.softplus(x / w)
    return jnp.where(width > 0, smooth, jnp.maximum(x, 0.0))


@struct.dataclass
class KelvinVoigt:
    """Spring-damper contact, F = max(k x + c x', 0) for depth x > 0.

    Attributes:
      stiffness_n_per_m: k (N/m), > 0.
      damping_ns_per_m: c (N s/m), >= 0.
      smooth_width_m: softplus width (m) of the contact switch; 0 for the exact law.

    Examples:
      >>> import jax.numpy as jnp
      >>> law = KelvinVoigt()
      >>> state, force_n, surface_m = law.step(law.init_state(0.0), jnp.asarray(0.002), 0.008)
      >>> round(float(force_n), 2)  # 1700 N/m * 2 mm + 60 N s/m * 0.25 m/s
      18.4
    """

    stiffness_n_per_m: jax.Array = 1700.0
    damping_ns_per_m: jax.Array = 60.0
    smooth_width_m: jax.Array = 0.0

    def init_state(self, depth_m):
        return {"prev_depth_m": jnp.asarray(depth_m, dtype=float)}

    def step(self, state, depth_m, dt_s):
        x = _softplus_max(depth_m, self.smooth_width_m)
        xdot = (depth_m - state["prev_depth_m"]) / dt_s
        w = jnp.maximum(self.smooth_width_m, 1e-12)
        in_contact = jnp.where(self.smooth_width_m > 0, jax.nn.sigmoid(depth_m / w), (depth_m > 0).astype(float))
        force = _softplus_max(in_contact * (self.stiffness_n_per_m * x + self.damping_ns_per_m * xdot), self.smooth_width_m * self.stiffness_n_per_m)
        surface = jnp.maximum(depth_m, 0.0)
        return {"prev_depth_m": jnp.asarray(depth_m, dtype=float)}, force, surface

    def check(self, where="KelvinVoigt"):
        check_range(f"{where}.stiffness_n_per_m", self.stiffness_n_per_m, 0.0, None, low_inclusive=False)
        check_range(f"{where}.damping_ns_per_m", self.damping_ns_per_m, 0.0, None)
        check_range(f"{where}.smooth_width_m", self.smooth_width_m, 0.0, 0.01)


@struct.dataclass
class HuntCrossley:
    """Hunt-Crossley contact, F = k x^n (1 + d x') for depth x > 0, clipped at 0.

    Attributes:
      stiffness: k (N / m^n), > 0.
      exponent: n, in [1, 3].
      damping_s_per_m: d (s/m), >= 0.
      smooth_width_m: softplus width (m) of the contact switch; 0 for the exact law.

    Examples:
      >>> import jax.numpy as jnp
      >>> law = HuntCrossley()
      >>> state, force_n, surface_m = law.step(law.init_state(0.0), jnp.asarray(0.002), 0.008)
      >>> round(float(force_n), 1)
      37.2
    """

    stiffness: jax.Array = 2.0e4
    exponent: jax.Array = 1.3
    damping_s_per_m: jax.Array = 20.0
    smooth_width_m: jax.Array = 0.0

    def init_state(self, depth_m):
        return {"prev_depth_m": jnp.asarray(depth_m, dtype=float)}

    def step(self, state, depth_m, dt_s):
        x = _softplus_max(depth_m, self.smooth_width_m)
        xdot = (depth_m - state["prev_depth_m"]) / dt_s
        elastic = self.stiffness * jnp.power(x + 1e-12, self.exponent)
        force = jnp.maximum(elastic * (1.0 + self.damping_s_per_m * xdot), 0.0)
        surface = jnp.maximum(depth_m, 0.0)
        return {"prev_depth_m": jnp.asarray(depth_m, dtype=float)}, force, surface

    def check(self, where="HuntCrossley"):
        check_range(f"{where}.stiffness", self.stiffness, 0.0, None, low_inclusive=False)
        check_range(f"{where}.exponent", self.exponent, 1.0, 3.0)
        check_range(f"{where}.damping_s_per_m", self.damping_s_per_m, 0.0, None)
        check_range(f"{where}.smooth_width_m", self.smooth_width_m, 0.0, 0.01)


@struct.dataclass
class HystereticSponge:
    """Generalized-Maxwell sponge behind a massless surface (see the module docstring).

    Attributes:
      k_eq_n_per_m: equilibrium stiffness (N/m), > 0: the force per depth after a long hold.
      k_branch_n_per_m: Maxwell branch stiffnesses (N/m), shape (n_branches,), >= 0.
      tau_branch_s: branch relaxation times (s), shape (n_branches,), > 0.
      smooth_width_m: softplus width (m) of the contact switch; 0 for the exact law.

    Examples:
      >>> import jax.numpy as jnp
      >>> law = HystereticSponge()
      >>> float(law.instant_stiffness_n_per_m)  # 1300 + 900 + 600 + 600 N/m
      3400.0
      >>> state, force_n, surface_m = law.step(law.init_state(0.0), jnp.asarray(0.002), 0.008)
      >>> round(float(force_n), 2), round(float(surface_m), 4)  # a fast 2 mm poke: N, m
      (6.8, 0.002)
    """

    k_eq_n_per_m: jax.Array = 1300.0
    k_branch_n_per_m: jax.Array = struct.field(default_factory=lambda: jnp.array([900.0, 600.0, 600.0]))
    tau_branch_s: jax.Array = struct.field(default_factory=lambda: jnp.array([0.1, 1.0, 10.0]))
    smooth_width_m: jax.Array = 0.0

    @property
    def instant_stiffness_n_per_m(self):
        """Stiffness of a fast poke (N/m): k_eq + sum of branch stiffnesses."""
        return self.k_eq_n_per_m + jnp.sum(self.k_branch_n_per_m, axis=-1)

    def init_state(self, depth_m):
        """Branch states relaxed at a constant depth (the sponge held there for a long time)."""
        d = jnp.maximum(jnp.asarray(depth_m, dtype=float), 0.0)
        return {"q_m": jnp.broadcast_to(d, jnp.shape(self.tau_branch_s)).astype(float)}

    def free_surface(self, state):
        """Depth (m) where the sponge top rests with no tool on it."""
        k_sum = self.instant_stiffness_n_per_m
        return jnp.sum(self.k_branch_n_per_m * state["q_m"], axis=-1) / k_sum

    def step(self, state, depth_m, dt_s):
        s_free = self.free_surface(state)
        gap = depth_m - s_free
        pen = _softplus_max(gap, self.smooth_width_m)
        force = self.instant_stiffness_n_per_m * pen
        surface = s_free + pen
        decay = jnp.exp(-dt_s / self.tau_branch_s)
        q = surface + (state["q_m"] - surface) * decay
        return {"q_m": q}, force, surface

    def check(self, where="HystereticSponge"):
        check_range(f"{where}.k_eq_n_per_m", self.k_eq_n_per_m, 0.0, None, low_inclusive=False)
        check_range(f"{where}.k_branch_n_per_m", self.k_branch_n_per_m, 0.0, None)
        check_range(f"{where}.tau_branch_s", self.tau_branch_s, 0.0, None, low_inclusive=False)
        check_range(f"{where}.smooth_width_m", self.smooth_width_m, 0.0, 0.01)
        kb, tb = np.shape(self.k_branch_n_per_m), np.shape(self.tau_branch_s)
        if not isinstance(self.k_branch_n_per_m, jax.core.Tracer) and kb != tb:
            raise UsageError(
                f"{where}.k_branch_n_per_m and tau_branch_s must have the same shape (got {kb} and {tb})"
            )


ContactLaw = KelvinVoigt | HuntCrossley | HystereticSponge


def validate_law(law, where: str | None = None) -> None:
    """Check a contact law's parameters before jit; raises `UsageError` naming the field and range.

    Args:
      law: a contact law (`HystereticSponge`, `KelvinVoigt`, `HuntCrossley`).
      where: name to report the fields under (default: the law's class name).

    Examples:
      >>> validate_law(default_sponge())
      >>> validate_law(KelvinVoigt(stiffness_n_per_m=-1.0))
      Traceback (most recent call last):
        ...
      softforce.errors.UsageError: KelvinVoigt.stiffness_n_per_m must be > 0.0 (got -1.0)
    """
    if not isinstance(law, (KelvinVoigt, HuntCrossley, HystereticSponge)):
        raise UsageError(
            f"contact law must be KelvinVoigt, HuntCrossley or HystereticSponge (got {type(law).__name__})"
        )
    law.check(where or type(law).__name__)


def default_sponge(smooth: bool = False) -> HystereticSponge:
    """The default kitchen sponge: about 10 N at 6 mm on a slow (0.1 Hz) press.

    Args:
      smooth: if True, the smooth contact switch (0.2 mm softplus) for gradients.

    Examples:
      >>> default_sponge().k_eq_n_per_m
      1300.0
    """
    return HystereticSponge(smooth_width_m=2e-4 if smooth else 0.0)


def scaled_sponge(law: HystereticSponge, stiffness_scale=1.0, recovery_scale=1.0) -> HystereticSponge:
    """A hysteretic sponge with every stiffness times `stiffness_scale` and every branch time constant times `recovery_scale`.

    ``k_eq`` and the branch stiffnesses scale together (the force per depth, fast or slow, scales by
    `stiffness_scale`); the branch relaxation times ``tau_i`` scale by `recovery_scale` (> 1: the
    sponge recovers more slowly). Both may be traced (vmap them for a distribution of sponges).

    Args:
      law: the `HystereticSponge` to scale.
      stiffness_scale: factor (dimensionless) on ``k_eq_n_per_m`` and ``k_branch_n_per_m``.
      recovery_scale: factor (dimensionless) on ``tau_branch_s``.

    Returns:
      A new `HystereticSponge` (``law`` is unchanged).

    Examples:
      >>> s = scaled_sponge(default_sponge(), 1.5, 2.0)
      >>> float(s.k_eq_n_per_m), float(s.tau_branch_s[1])
      (1950.0, 2.0)
    """
    return law.replace(
        k_eq_n_per_m=law.k_eq_n_per_m * stiffness_scale,
        k_branch_n_per_m=law.k_branch_n_per_m * stiffness_scale,
        tau_branch_s=law.tau_branch_s * recovery_scale,
    )


@struct.dataclass
class Indentation:
    """Result of `simulate_indentation`.

    Attributes:
      force: compressive force on the tool (N), shaped like the depth.
      surface: depth of the sponge top (m), shaped like the depth.

    Examples:
      >>> import jax.numpy as jnp
      >>> out = simulate_indentation(default_sponge(), jnp.zeros(5), 0.008)
      >>> out.force.shape, out.surface.shape
      ((5,), (5,))
    """

    force: jax.Array
    surface: jax.Array


def _simulate_1d(law, depth, dt_s, init_depth):
    def body(state, d):
        state, f, s = law.step(state, d, dt_s)
        return state, (f, s)

    _, (force, surface) = jax.lax.scan(body, law.init_state(init_depth), depth)
    return force, surface


MAX_DEPTH_M = 0.1
"""The deepest a tool goes into a sponge (m) in `simulate_indentation`: beyond it a depth is not in metres."""


def simulate_indentation(law, depth, dt, *, initial_depth_m=None) -> Indentation:
    """Force and surface of a contact law under a prescribed tool depth trajectory.

    Args:
      law: a contact law (`HystereticSponge`, `KelvinVoigt`, `HuntCrossley`).
      depth: tool depth (m, positive into the undeformed sponge), shape (..., T);
        the last axis is time, leading axes are a batch.
      dt: sample period (s), > 0.
      initial_depth_m: depth (m) at which the sponge was relaxed before the first sample,
        a scalar or shaped like the batch axes of ``depth`` (default: fully relaxed,
        undeformed sponge).

    Returns:
      `Indentation` with ``force`` (N) and ``surface`` (m) shaped like ``depth``.

    Works under `jax.jit`, `jax.vmap` (over laws or depths) and `jax.grad`.

    Examples:
      >>> import jax.numpy as jnp
      >>> out = simulate_indentation(default_sponge(), jnp.full(10, 0.006), 0.008)
      >>> round(float(out.force[0]), 1)
      20.4
    """
    if not isinstance(dt, jax.core.Tracer):
        check_range("dt (s)", dt, 0.0, 1.0, low_inclusive=False)  # the study samples at 8 ms; 8 here would be ms
    if not isinstance(law, (KelvinVoigt, HuntCrossley, HystereticSponge)):
        raise UsageError(
            f"law must be KelvinVoigt, HuntCrossley or HystereticSponge (got {type(law).__name__})"
        )
    if not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(law)):
        law.check()
    if not isinstance(depth, jax.core.Tracer):
        host = np.asarray(depth, dtype=float)
        if host.ndim == 0:
            raise UsageError("depth must have a time axis (shape (..., T)); got a scalar")
        if not np.all(np.isfinite(host)):
            raise UsageError("depth must be finite (found NaN or inf)")
        if host.shape[-1] == 0:
            raise UsageError("depth has no samples (its time axis is empty)")
        if np.max(np.abs(host)) > MAX_DEPTH_M:
            raise UsageError(f"depth reaches {np.max(np.abs(host)):.4g} m, beyond the {MAX_DEPTH_M:g} m of any sponge: "
                             "is it in mm? depth is in m (6 mm is 0.006)")
    if initial_depth_m is not None and not isinstance(initial_depth_m, jax.core.Tracer):
        check_range("initial_depth_m (m; 6 mm is 0.006)", initial_depth_m, -MAX_DEPTH_M, MAX_DEPTH_M)
    force, surface = _simulate(law, depth, dt, initial_depth_m)
    return Indentation(force=force, surface=surface)


@jax.jit
def _simulate(law, depth, dt, initial_depth_m):
    """`simulate_indentation`'s arithmetic as one program (inlined where it is traced; called eagerly, the
    scan would compile again on every call)."""
    depth = jnp.asarray(depth, dtype=float)
    init = jnp.zeros(depth.shape[:-1]) if initial_depth_m is None else jnp.broadcast_to(initial_depth_m, depth.shape[:-1])
    fn = lambda d, i: _simulate_1d(law, d, dt, i)  # noqa: E731
    for _ in range(depth.ndim - 1):
        fn = jax.vmap(fn)
    return fn(depth, init)
