"""The study's findings as data: a verdict per claim, with the numbers and a test against the seeds' noise.

Every controller of an evaluation runs on the same held-out seeds (the same sensor-noise draws), so
two controllers are compared with a **paired t-test** on their per-seed values (common random
numbers), one-sided in the direction of the claim, at `ALPHA`. A verdict is

* ``"reproduced"``: the simulation shows the claimed difference beyond the seeds' noise (or, for a
  claim of *no* difference, shows no difference in the other direction);
* ``"not reproduced"``: the simulation shows the opposite beyond the noise, or the controller the
  claim is about failed (protective stops);
* ``"inconclusive"``: the difference is inside the noise, or the claim cannot be tested (a
  controller failed, or the actor-critic is not competitive where the claim presumes it is).

Examples:
  >>> import numpy as np
  >>> p_less([1.0, 2.0, 3.0], [2.0, 3.1, 4.0]) < ALPHA  # lower on every seed
  True
  >>> round(p_less([1.0, 2.0], [1.0, 2.0]), 3)  # identical: no evidence
  1.0
"""

from __future__ import annotations

import numpy as np

from .study import FIXED_GAIN

__all__ = ["ALPHA", "FINDINGS", "p_less", "findings", "COMPETITIVE_RATIO", "variant_entry"]

ALPHA = 0.05
"""Significance level of every finding (one-sided paired t-test on the held-out seeds)."""
COMPETITIVE_RATIO = 2.0
"""The actor-critic counts as competitive when its old-sinusoid MSE is within this factor of the best fixed-gain controller's."""
FINDINGS = ("ff_helps_p_sinusoid", "ff_helps_pi_sinusoid", "ff_no_faster_step", "fixed_degrade_new",
            "ac_best_sinusoid", "ac_least_degraded", "ac_fastest_step")
"""The keys of ``results.json["findings"]``, one per claim of the study."""


def p_less(x, y) -> float:
    """One-sided paired t-test p-value of mean(x) < mean(y), per-seed pairs (x_i, y_i).

    Constant differences are decided exactly: 0 if every x_i < y_i by the same amount, 1 if all equal.
    """
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    d = x - y
    if d.size < 2 or not np.all(np.isfinite(d)):
        return 1.0
    if np.allclose(d, d[0], rtol=0.0, atol=1e-15 * max(1.0, float(np.abs(d).max()))):
        return 0.0 if d[0] < 0 else 1.0
    return float(stats.ttest_rel(x, y, alternative="less").pvalue)


def _entry(verdict, detail, **numbers):
    return {"verdict": verdict, "detail": detail, **({"numbers": numbers} if numbers else {})}


def _fmt(v):
    return f"{v:.3g}"


def _lower(name_a, a, name_b, b, what):
    """The claim 'a lower than b' on per-seed values -> (verdict, detail, p)."""
    p_lo, p_hi = p_less(a, b), p_less(b, a)
    text = f"{what}: {name_a} {_fmt(np.mean(a))} vs {name_b} {_fmt(np.mean(b))}"
    if p_lo < ALPHA:
        return "reproduced", f"{text} (lower, p={p_lo:.2g})", p_lo
    if p_hi < ALPHA:
        return "not reproduced", f"{text} (higher, p={p_hi:.2g})", p_lo
    return "inconclusive", f"{text}: the difference is inside the seeds' noise (p={p_lo:.2g})", p_lo


def _failed(r, shape, which, names):
    return {c: r[shape][which][c]["failed_trials"] for c in names if r[shape][which][c]["failed_trials"]}


def findings(r: dict) -> dict:
    """Verdicts of the study's claims from a results dict with per-seed values.

    Args:
      r: ``results.json`` of `softforce.jobs.reproduce` (needs ``mse_seeds`` per controller on the
        sinusoids and ``transition_mean_seeds`` on the steps).

    Returns:
      ``{key: {"verdict", "detail", "numbers"}}`` for each key of `FINDINGS`.
    """
    so, sn, st = r["sinusoid"]["old"], r["sinusoid"]["new"], r["step"]["old"]
    mse = lambda d, c: np.asarray(d[c]["mse_seeds"], float)  # noqa: E731
    trans = lambda d, c: np.asarray(d[c]["transition_mean_seeds"], float)  # noqa: E731
    out = {}

    for key, a, b in (("ff_helps_p_sinusoid", "P+FF", "P"), ("ff_helps_pi_sinusoid", "PI+FF", "PI")):
        failed = _failed(r, "sinusoid", "old", (a, b))
        if failed:
            out[key] = _entry("inconclusive", f"failed trials on the old sinusoid: {failed}")
            continue
        v, d, p = _lower(a, mse(so, a), b, mse(so, b), "old-sinusoid MSE (N^2)")
        out[key] = _entry(v, d, p_value=p, mse=[float(np.mean(mse(so, a))), float(np.mean(mse(so, b)))])

    parts, faster, failed = [], [], _failed(r, "step", "old", FIXED_GAIN)
    for a, b in (("P+FF", "P"), ("PI+FF", "PI")):
        p = p_less(trans(st, a), trans(st, b))
        parts.append(f"{a} {_fmt(np.mean(trans(st, a)))} vs {b} {_fmt(np.mean(trans(st, b)))} samples (p={p:.2g})")
        if p < ALPHA:
            faster.append(a)
    if failed:
        out["ff_no_faster_step"] = _entry("inconclusive", f"failed trials on the old step: {failed}")
    elif faster:
        out["ff_no_faster_step"] = _entry("not reproduced", f"the feedforward shortens the transitions of {', '.join(faster)}: " + "; ".join(parts))
    else:
        out["ff_no_faster_step"] = _entry("reproduced", "the feedforward does not shorten the transitions beyond the noise: " + "; ".join(parts))

    fixed_failed = {w: f for w in ("old", "new") if (f := _failed(r, "sinusoid", w, FIXED_GAIN))}
    worse, parts = [], []
    for c in FIXED_GAIN:
        p = p_less(mse(so, c), mse(sn, c))
        parts.append(f"{c} x{np.mean(mse(sn, c)) / max(np.mean(mse(so, c)), 1e-12):.2g} (p={p:.2g})")
        worse.append(p < ALPHA)
    if fixed_failed:  # a failed trial's MSE is that of a frozen or stopped trace: no comparison
        out["fixed_degrade_new"] = _entry("inconclusive", f"failed trials on the sinusoids: {fixed_failed}")
    else:
        verdict = "reproduced" if all(worse) else ("not reproduced" if not any(worse) else "inconclusive")
        out["fixed_degrade_new"] = _entry(verdict, "new/old sinusoid MSE: " + ", ".join(parts))

    best = min(FIXED_GAIN, key=lambda c: so[c]["mse"])
    ac_failed = {w: r["sinusoid"][w]["AC"]["failed_trials"] for w in ("old", "new") if r["sinusoid"][w]["AC"]["failed_trials"]}
    if "old" in fixed_failed:
        out["ac_best_sinusoid"] = _entry("inconclusive", f"the fixed-gain controllers failed on the old sinusoid "
                                                         f"({fixed_failed['old']}): there is no best one to compare with")
    elif ac_failed:
        out["ac_best_sinusoid"] = _entry("not reproduced", f"the actor-critic failed (a protective stop or a flagged "
                                                           f"simulation) on {ac_failed} seeds; best fixed: {best}")
    else:
        v, d, p = _lower("AC", mse(so, "AC"), best, mse(so, best), "old-sinusoid MSE (N^2) against the best fixed-gain controller")
        out["ac_best_sinusoid"] = _entry(v, d, p_value=p)

    ratio = so["AC"]["mse"] / max(so[best]["mse"], 1e-12)
    if fixed_failed:
        out["ac_least_degraded"] = _entry("inconclusive", f"failed fixed-gain trials on the sinusoids: {fixed_failed}")
    elif ac_failed or ratio > COMPETITIVE_RATIO:
        why = f"failed on {ac_failed} seeds" if ac_failed else f"its old-sinusoid MSE is {ratio:.3g}x the best fixed-gain controller's ({best})"
        out["ac_least_degraded"] = _entry("inconclusive", f"the actor-critic is not competitive ({why}, more than {COMPETITIVE_RATIO:g}x): "
                                                          "how little it degrades says nothing")
    else:
        deg = {c: np.log(mse(sn, c)) - np.log(mse(so, c)) for c in FIXED_GAIN + ("AC",)}
        lower = [p_less(deg["AC"], deg[c]) < ALPHA for c in FIXED_GAIN]
        higher = [p_less(deg[c], deg["AC"]) < ALPHA for c in FIXED_GAIN]
        detail = "log(new/old MSE): " + ", ".join(f"{c} {np.mean(v):.2g}" for c, v in deg.items())
        out["ac_least_degraded"] = _entry("reproduced" if all(lower) else ("not reproduced" if any(higher) else "inconclusive"), detail)

    fastest = min(FIXED_GAIN, key=lambda c: st[c]["transition_mean"])
    if failed:  # the fixed gains' failures on the old step (above)
        out["ac_fastest_step"] = _entry("inconclusive", f"failed fixed-gain trials on the old step: {failed}")
    elif st["AC"]["failed_trials"]:
        out["ac_fastest_step"] = _entry("not reproduced", f"the actor-critic failed on {st['AC']['failed_trials']} seeds of the old step")
    else:
        v, d, p = _lower("AC", trans(st, "AC"), fastest, trans(st, fastest), "old-step mean transition (samples) against the fastest fixed-gain controller")
        out["ac_fastest_step"] = _entry(v, d, p_value=p)
    return out


def variant_entry(by_shape: dict, departures: list[str]) -> dict:
    """The ``results.json["ac_variants"][NAME]`` entry of an actor-critic variant.

    Args:
      by_shape: ``{shape: {which: results entry}}`` (entries as in the main tables, with
        ``learning_curve_mse``).
      departures: what the variant changes from the study's Algorithm 1 (empty: faithful).
    """
    sin, step = by_shape["sinusoid"], by_shape["step"]
    frac = lambda e: e["failed_trials"] / max(e["seeds"], 1)  # noqa: E731
    return {
        "departures": list(departures),
        "sinusoid": {w: {"mse": sin[w]["mse"], "mse_std": sin[w]["mse_std"], "fail_fraction": frac(sin[w])} for w in sin},
        "step": {w: {"transition_mean": step[w]["transition_mean"], "fail_fraction": frac(step[w])} for w in step},
        "learning_curve_mse": sin["old"]["learning_curve_mse"],
    }
