"""Controllers against hand-computed steps; the actor-critic against a NumPy transcription."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from softforce import control as C
from softforce.errors import UsageError

DT = 0.008


def test_p_and_pi_hand_computed():
    inp = C.ControlInput.of(force_n=1.0, force_ref_n=4.0)
    s, v = C.PController().step(C.PParams(2e-3), None, inp)
    assert float(v) == pytest.approx(2e-3 * 3.0)
    ctrl, p = C.PIController(), C.PIParams(1e-3, 5e-3)
    s = ctrl.init(p, jax.random.key(0))
    s, v1 = ctrl.step(p, s, inp)
    s, v2 = ctrl.step(p, s, C.ControlInput.of(force_n=2.0, force_ref_n=4.0))
    assert float(v1) == pytest.approx(1e-3 * 3 + 5e-3 * 3 * DT)
    assert float(v2) == pytest.approx(1e-3 * 2 + 5e-3 * (3 + 2) * DT)


def test_compliance_hand_computed():
    p = C.ComplianceParams(a_mps_per_n=2e-4, kp_per_s=1.5)
    inp = C.ControlInput.of(force_n=3.0, z_m=0.001, z_ref_m=0.002, z_ref_rate_mps=0.004)
    _, v = C.ComplianceController().step(p, None, inp)
    assert float(v) == pytest.approx(0.004 - 2e-4 * 3.0 + 1.5 * 0.001)


def test_pi_vmaps_over_gains():
    ctrl = C.PIController()
    kp = jnp.array([1e-3, 2e-3, 3e-3])

    def one(kp):
        p = C.PIParams(kp, 0.0)
        return ctrl.step(p, ctrl.init(p, None), C.ControlInput.of(force_ref_n=1.0))[1]

    np.testing.assert_allclose(jax.vmap(one)(kp), kp, rtol=1e-6)


def test_feedforward_adds_network_velocity_after_warmup():
    from softforce import model, signal

    coeffs = signal.butterworth_coeffs(0.5, 125.0, 2)
    neural = model.SpongeModel.init(jax.random.key(0)).params
    ctrl = C.FeedforwardPIController()
    p = C.FeedforwardParams(kp_mps_per_n=1e-3, ki_mps_per_ns=0.0, neural=neural, filter=coeffs, warmup_samples=2)
    s = ctrl.init(p, None)
    outs, ffs, z_prev = [], [], 0.0
    fstate = signal.lowpass_init(coeffs, 0.0)
    for t in range(4):
        z = 1e-3 * t
        s, v = ctrl.step(p, s, C.ControlInput.of(force_n=0.0, force_ref_n=1.0, z_m=z, step=t))
        fstate, zf = signal.lowpass_step(coeffs, fstate, z)
        ffs.append(float(model.apply(neural, jnp.stack([jnp.float32(1.0), jnp.float32(z_prev), zf]))))
        z_prev = float(zf)
        outs.append(float(v))
    assert outs[0] == pytest.approx(1e-3) and outs[1] == pytest.approx(1e-3)  # warm-up: feedback only
    for t in (2, 3):
        assert outs[t] == pytest.approx(1e-3 + ffs[t], rel=1e-5, abs=1e-9)
    assert ffs[2] != 0.0


def test_bad_gains_raise():
    with pytest.raises(UsageError, match="kp_mps_per_n must be in"):
        C.PIController().validate(C.PIParams(-1.0, 0.0))
    with pytest.raises(UsageError, match="reward weights are <= 0"):
        C.ActorCriticController().validate(C.ActorCriticParams(q11=1.0))


# --- actor-critic vs a NumPy transcription ----------------------------------------------------


def _np_actor_critic(params, forces, refs, noises, n=41):
    """Plain NumPy transcription of the study's algorithm (separable features, saturated state)."""
    ce, ci = np.linspace(-2, 2, n), np.linspace(-1, 1, n)
    we, wi = 4 / (n - 1), 2 / (n - 1)

    def phi(x):
        e, i = np.clip(x[0], -2, 2), np.clip(x[1], -1, 1)
        return np.concatenate([np.exp(-0.5 * ((e - ce) / we) ** 2), np.exp(-0.5 * ((i - ci) / wi) ** 2)])

    psi, theta, z = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n)
    integral, x_prev, du_prev, u_prev, has_prev = 0.0, None, 0.0, 0.0, False
    us = []
    for t, (f, fr, eps) in enumerate(zip(forces, refs, noises)):
        e = fr - f
        integral += e * DT
        x = np.array([e, integral])
        decay = np.exp(-t / params["decay"])
        lr = 1.0 + (params["boost"] - 1.0) * decay
        if has_prev:
            r = params["q11"] * x_prev[0] ** 2 + params["q22"] * x_prev[1] ** 2 + params["r"] * u_prev**2
            delta = r + params["gamma"] * theta @ phi(x) - theta @ phi(x_prev)
            z = params["lam"] * params["gamma"] * z + phi(x_prev)
            theta = theta + lr * params["alpha_c"] * delta * z
            psi = psi + lr * params["alpha_a"] * delta * du_prev * phi(x_prev)
        std = params["std"] + (params["std0"] - params["std"]) * decay  # the study's du = beta N(0, 1)
        du = std * eps
        u = psi @ phi(x) + du
        us.append(u)
        x_prev, du_prev, u_prev, has_prev = x, du, u, True
    return np.array(us), psi, theta


def test_actor_critic_matches_numpy_transcription():
    with jax.enable_x64(True):
        ctrl = C.ActorCriticController(max_speed_mps=1e3)
        p = C.ActorCriticParams(actor_lr=1e-3, critic_lr=1e-2, gamma=0.95, lam=0.8, q11=-2.0, q22=-3.0, r=-0.5,
                                explore_std_mps=1e-2, explore_std_init_mps=1e-1, lr_boost=3.0, decay_samples=5.0)
        key = jax.random.key(7)
        state = ctrl.init(p, key)
        rng = np.random.default_rng(0)
        forces = rng.normal(0, 1.0, 12)
        refs = np.sin(np.arange(12) / 3.0)
        us, noises = [], []
        for t in range(12):
            k_next, k_noise = jax.random.split(state.key)
            noises.append(float(jax.random.normal(k_noise)))
            state, u = ctrl.step(p, state, C.ControlInput.of(force_n=forces[t], force_ref_n=refs[t], step=t))
            us.append(float(u))
        ref_us, psi, theta = _np_actor_critic(
            dict(alpha_a=1e-3, alpha_c=1e-2, gamma=0.95, lam=0.8, q11=-2.0, q22=-3.0, r=-0.5, std=1e-2, std0=1e-1,
                 boost=3.0, decay=5.0), forces, refs, noises)
        np.testing.assert_allclose(us, ref_us, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(state.actor_w), psi, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(np.asarray(state.critic_w), theta, rtol=1e-9, atol=1e-14)


def test_actor_critic_frozen_when_not_learning():
    ctrl = C.ActorCriticController()
    w = jnp.linspace(-1e-3, 1e-3, ctrl.n_features)
    p = C.ActorCriticParams(learn=0.0, actor_w=w, critic_w=w)
    s = ctrl.init(p, jax.random.key(0))
    for t in range(5):
        s, _ = ctrl.step(p, s, C.ControlInput.of(force_n=0.3 * t, force_ref_n=1.0, step=t))
    np.testing.assert_array_equal(s.actor_w, w)
    np.testing.assert_array_equal(s.critic_w, w)


def test_rbf_product_grid_shape():
    f = C.rbf_features(jnp.zeros(2), jnp.linspace(-2, 2, 41), jnp.linspace(-1, 1, 41), 0.1, 0.05, "product")
    assert f.shape == (41 * 41,) and float(f.max()) == pytest.approx(1.0)


def test_feedforward_controller_without_feedforward_is_exactly_pi():
    """reproduce runs P and PI through FeedforwardPIController (ff_scale 0): commands must be bitwise equal."""
    from softforce import model, signal

    neural = model.SpongeModel.init(jax.random.key(0)).params
    coeffs = signal.butterworth_coeffs(0.5, 125.0, 2)
    ff, pi = C.FeedforwardPIController(), C.PIController()
    pf = C.FeedforwardParams(kp_mps_per_n=1.3e-3, ki_mps_per_ns=7e-3, neural=neural, filter=coeffs, ff_scale=0.0, warmup_samples=0)
    pp = C.PIParams(1.3e-3, 7e-3)
    sf_, sp = ff.init(pf, None), pi.init(pp, None)
    rng = np.random.default_rng(1)
    for t in range(20):
        inp = C.ControlInput.of(force_n=rng.normal(), force_ref_n=rng.normal(), z_m=1e-3 * rng.normal(), step=t)
        sf_, vf = ff.step(pf, sf_, inp)
        sp, vp = pi.step(pp, sp, inp)
        assert float(vf) == float(vp)


def _np_actor_critic_variant(params, forces, refs, noises, *, delay=0, actor_trace=False, normalize=False, tau=0.0, n=41):
    """NumPy transcription of the departures (delay-aware credit, actor trace, TD normalisation, force filter)."""
    ce, ci = np.linspace(-2, 2, n), np.linspace(-1, 1, n)
    we, wi = 4 / (n - 1), 2 / (n - 1)

    def phi(x):
        e, i = np.clip(x[0], -2, 2), np.clip(x[1], -1, 1)
        return np.concatenate([np.exp(-0.5 * ((e - ce) / we) ** 2), np.exp(-0.5 * ((i - ci) / wi) ** 2)])

    psi, theta, z, za = np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n), np.zeros(2 * n)
    du_hist, phi_hist = [0.0] * (delay + 1), [np.zeros(2 * n)] * (delay + 1)
    integral, x_prev, du_prev, u_prev, has_prev, ms, ff = 0.0, None, 0.0, 0.0, False, 0.0, 0.0
    us = []
    for t, (f, fr, eps) in enumerate(zip(forces, refs, noises)):
        if tau:
            a = np.exp(-DT / tau)
            ff = a * ff + (1 - a) * f if has_prev else f
            f = ff
        e = fr - f
        integral += e * DT
        x = np.array([e, integral])
        decay = np.exp(-t / params["decay"])
        lr = 1.0 + (params["boost"] - 1.0) * decay
        if has_prev:
            r = params["q11"] * x_prev[0] ** 2 + params["q22"] * x_prev[1] ** 2 + params["r"] * u_prev**2
            delta = r + params["gamma"] * theta @ phi(x) - theta @ phi(x_prev)
            z = params["lam"] * params["gamma"] * z + phi(x_prev)
            theta = theta + lr * params["alpha_c"] * delta * z
            du_c, phi_c = (du_hist[-1], phi_hist[-1]) if delay else (du_prev, phi(x_prev))
            if normalize:
                ms = ms + 1e-3 * (delta**2 - ms)
                delta = delta / np.sqrt(ms + 1e-30) if ms > 0 else 0.0
            if actor_trace:
                za = params["lam"] * params["gamma"] * za + du_c * phi_c
                psi = psi + lr * params["alpha_a"] * delta * za
            else:
                psi = psi + lr * params["alpha_a"] * delta * du_c * phi_c
        std = params["std"] + (params["std0"] - params["std"]) * decay
        du = std * eps
        u = psi @ phi(x) + du
        us.append(u)
        du_hist, phi_hist = [du] + du_hist[:-1], [phi(x)] + phi_hist[:-1]
        x_prev, du_prev, u_prev, has_prev = x, du, u, True
    return np.array(us), psi


@pytest.mark.parametrize("opts", [dict(delay=2), dict(actor_trace=True), dict(normalize=True), dict(tau=0.05),
                                  dict(delay=3, normalize=True, actor_trace=True)])
def test_actor_critic_departures_match_numpy_transcription(opts):
    with jax.enable_x64(True):
        ctrl = C.ActorCriticController(max_speed_mps=1e3, credit_delay=opts.get("delay", 0), actor_trace=opts.get("actor_trace", False),
                                       normalize_td=opts.get("normalize", False), force_filter_tau_s=opts.get("tau", 0.0))
        p = C.ActorCriticParams(actor_lr=1e-3, critic_lr=1e-2, gamma=0.95, lam=0.8, q11=-2.0, q22=-3.0, r=-0.5,
                                explore_std_mps=1e-2, explore_std_init_mps=1e-1, lr_boost=3.0, decay_samples=5.0)
        state = ctrl.init(p, jax.random.key(7))
        rng = np.random.default_rng(1)
        forces, refs = rng.normal(0, 1.0, 14), np.sin(np.arange(14) / 3.0)
        us, noises = [], []
        for t in range(14):
            noises.append(float(jax.random.normal(jax.random.split(state.key)[1])))
            state, u = ctrl.step(p, state, C.ControlInput.of(force_n=forces[t], force_ref_n=refs[t], step=t))
            us.append(float(u))
        ref_us, psi = _np_actor_critic_variant(
            dict(alpha_a=1e-3, alpha_c=1e-2, gamma=0.95, lam=0.8, q11=-2.0, q22=-3.0, r=-0.5, std=1e-2, std0=1e-1,
                 boost=3.0, decay=5.0), forces, refs, noises, **opts)
        np.testing.assert_allclose(us, ref_us, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(state.actor_w), psi, rtol=1e-9, atol=1e-14)


def test_pi_warm_start_acts_like_the_pi_inside_the_centres():
    ac = C.ActorCriticController()
    w = jnp.asarray(ac.pi_actor_weights(3.7e-3, 3.7e-2))
    for e, i in ((0.5, 0.2), (-1.5, -0.7), (1.9, 0.9)):
        assert float(w @ ac.phi(jnp.array([e, i]))) == pytest.approx(3.7e-3 * e + 3.7e-2 * i, rel=0.02, abs=2e-5)



def test_actor_critic_weights_of_another_length_are_refused():
    import pytest

    from softforce.control import ActorCriticController, ActorCriticParams
    from softforce.errors import UsageError

    ctrl = ActorCriticController()
    with pytest.raises(UsageError, match=rf"actor_w must have {ctrl.n_features} weights"):
        ctrl.validate(ActorCriticParams(actor_w=np.zeros(5)))
    ctrl.validate(ActorCriticParams(actor_w=np.zeros(ctrl.n_features)))
