"""Admissible gains by construction: every tuned gain is the exponential of a
free parameter, and the FCCBF coefficients come from two positive poles.

``theta`` is a dict of log-parameters (NumPy/JAX arrays), one entry per group
of :data:`GROUPS`:

* ``"poles"``: ``log(lambda_1, lambda_2)``; ``a = lambda_1 lambda_2``,
  ``b = lambda_1 + lambda_2``, so ``s^2 + b s + a`` has the real negative
  roots ``-lambda_1, -lambda_2`` for every ``theta``.
* ``"observer_gain"``: ``log`` of the diagonal of Lambda.
* ``"mass"``, ``"damping"``, ``"stiffness"``: ``log`` of the diagonals of
  ``M_d``, ``D_d``, ``K_d``.
* ``"margin"``: the robust barrier's force margin as ``logit(margin / F_max)``,
  so ``0 < margin < F_max`` for every ``theta`` (a start at margin 0 is
  moved to :data:`MIN_MARGIN_FRACTION` of ``F_max``).

Groups left out of the tuned set stay at the template's values.

Gain schedules (:func:`encode` with ``knots > 0``): every tuned group gets a
leading axis of ``knots`` values, log-linearly interpolated in time between
knots spread evenly over the horizon (:func:`decode_schedule`), so the
gains change during the rollout; ``knots`` times as many parameters.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fccbf_jax import ControllerParams, ValidationError, cbf_coefficients_from_poles
from fccbf_jax.validation import check_controller_params

__all__ = ["GROUPS", "DEFAULT_GROUPS", "encode", "decode", "decode_schedule", "knot_weights", "poles_from_coefficients",
           "describe"]

GROUPS = ("poles", "observer_gain", "mass", "damping", "stiffness", "margin")
#: What ``fccbf-tune`` tunes by default (the margin only with the robust barrier).
DEFAULT_GROUPS = ("poles", "observer_gain", "mass", "damping", "stiffness")
MIN_MARGIN_FRACTION = 1e-3


def poles_from_coefficients(a, b):
    """``(lambda_1, lambda_2)``, ``0 < lambda_1 <= lambda_2``, with ``s^2 + b s + a = (s + l1)(s + l2)``."""
    a, b = float(a), float(b)
    disc = b * b - 4.0 * a
    if not (a > 0 and b > 0) or disc < 0:
        raise ValidationError(
            f"barrier.a, barrier.b: a = {a:g}, b = {b:g} are not admissible: tuning needs a > 0, b > 0 and "
            f"b^2 >= 4a (real negative roots of s^2 + b s + a; here b^2 - 4a = {disc:g})"
        )
    r = np.sqrt(disc)
    return (b - r) / 2.0, (b + r) / 2.0


def encode(params: ControllerParams, groups=DEFAULT_GROUPS, knots: int = 0) -> dict:
    """Log-parameters of ``params`` (refused with a clear error when inadmissible);
    ``knots > 0``: a constant schedule of ``knots`` copies per group."""
    if int(knots) < 0:
        raise ValidationError(f"knots: accepted range is >= 0 (0 = constant gains), got {knots}")
    if int(knots) > 0:
        theta = encode(params, groups)
        return {g: jnp.broadcast_to(v, (int(knots),) + v.shape) for g, v in theta.items()}
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValidationError(f"tuned groups: accepted are {GROUPS}, got unknown {sorted(unknown)}")
    n = int(np.shape(params.observer.gain)[0])
    check_controller_params(params, n)  # positive gains, real negative CBF roots, shapes
    theta = {}
    dtype = jnp.result_type(params.barrier.a)
    if "poles" in groups:
        l1, l2 = poles_from_coefficients(params.barrier.a, params.barrier.b)
        if l1 <= 0:
            raise ValidationError(f"barrier.a: must be > 0 for a positive slow pole, got {float(params.barrier.a)}")
        theta["poles"] = jnp.log(jnp.asarray([l1, l2], dtype))
    if "observer_gain" in groups:
        theta["observer_gain"] = jnp.log(jnp.asarray(params.observer.gain, dtype))
    for g in ("mass", "damping", "stiffness"):
        if g in groups:
            theta[g] = jnp.log(jnp.asarray(getattr(params.impedance, g), dtype))
    if "margin" in groups:
        frac = max(float(params.barrier.force_margin) / float(params.barrier.force_max), MIN_MARGIN_FRACTION)
        theta["margin"] = jnp.asarray(np.log(frac / (1.0 - frac)), dtype)
    return theta


def decode(theta: dict, template: ControllerParams) -> ControllerParams:
    """Gains for ``theta`` (traceable); groups absent from ``theta`` come from ``template``."""
    p = template
    if "poles" in theta:
        lam = jnp.exp(theta["poles"])
        a, b = cbf_coefficients_from_poles(lam[0], lam[1])
        p = p.replace(barrier=p.barrier.replace(a=a, b=b))
    if "observer_gain" in theta:
        p = p.replace(observer=p.observer.replace(gain=jnp.exp(theta["observer_gain"])))
    imp = {g: jnp.exp(theta[g]) for g in ("mass", "damping", "stiffness") if g in theta}
    if imp:
        p = p.replace(impedance=p.impedance.replace(**imp))
    if "margin" in theta:
        p = p.replace(barrier=p.barrier.replace(force_margin=p.barrier.force_max * jax.nn.sigmoid(theta["margin"])))
    return p


def knot_weights(knots: int, steps: int, dtype=np.float64) -> np.ndarray:
    """``(steps, knots)`` hat-function weights: sample ``k``'s value is the
    linear interpolation between the knots at ``linspace(0, steps - 1, knots)``."""
    if int(knots) < 1 or int(steps) < 1:
        raise ValidationError(f"knots and steps: accepted range is >= 1, got {knots}, {steps}")
    if int(knots) == 1:
        return np.ones((int(steps), 1), dtype)
    pos = np.arange(int(steps)) * (int(knots) - 1) / max(int(steps) - 1, 1)
    return np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(int(knots))[None, :])).astype(dtype)


def decode_schedule(theta: dict, template: ControllerParams, steps: int) -> ControllerParams:
    """Per-sample gains (every leaf with a leading axis of ``steps``) of a
    schedule ``theta`` (each group ``(knots, ...)``), for ``rollout(schedule=...)``."""
    knots = {int(jnp.shape(v)[0]) for v in theta.values()}
    if len(knots) != 1:
        raise ValidationError(f"schedule theta: every group needs the same number of knots, got {sorted(knots)}")
    w = jnp.asarray(knot_weights(knots.pop(), steps), jnp.result_type(*theta.values()))
    per_step = {g: jnp.tensordot(w, v, axes=1) for g, v in theta.items()}
    return jax.vmap(lambda th: decode(th, template))(per_step)


def describe(params: ControllerParams) -> dict:
    """Readable gains (for JSON and logs): a, b, the CBF poles, diagonals."""
    a, b = float(params.barrier.a), float(params.barrier.b)
    disc = b * b - 4 * a
    poles = [(-b - np.sqrt(disc)) / 2, (-b + np.sqrt(disc)) / 2] if disc >= 0 else None
    f = lambda x: [float(v) for v in np.asarray(x)]  # noqa: E731
    return {
        "a": a, "b": b, "cbf_roots": poles,
        "observer_gain": f(params.observer.gain),
        "mass": f(params.impedance.mass), "damping": f(params.impedance.damping),
        "stiffness": f(params.impedance.stiffness),
        "force_margin": float(params.barrier.force_margin),
    }
