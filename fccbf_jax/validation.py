"""Input checks with clear errors, run outside ``jit``.

Every public entry point that builds or runs a controller calls these on its
concrete inputs; under ``jit``/``vmap``/``grad`` the values are tracers and the
checks that need numbers are skipped (the rollout's ``status`` flags take over,
see :mod:`fccbf_jax.sim.rollout`). Shapes are always checked.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["ValidationError", "check_rollout_inputs", "check_loop_inputs", "check_controller_params", "check_belief",
           "check_state", "check_observer_stability"]


class ValidationError(ValueError):
    """A parameter is outside its accepted range or has the wrong shape."""


def _concrete(x):
    """NumPy value of ``x``, or None when it is traced."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x)):
        return None
    return np.asarray(x)


def _shape(name, x, shape):
    got = tuple(np.shape(x))
    if got != tuple(shape):
        raise ValidationError(f"{name}: expected shape {tuple(shape)}, got {got}")


def _finite(name, v):
    if v is not None and not np.all(np.isfinite(v)):
        raise ValidationError(f"{name}: must be finite, got {v}")


def _positive(name, x, shape=None, allow_zero=False):
    if shape is not None:
        _shape(name, x, shape)
    v = _concrete(x)
    if v is None:
        return
    _finite(name, v)
    bad = v < 0 if allow_zero else v <= 0
    if np.any(bad):
        rng = ">= 0" if allow_zero else "> 0"
        raise ValidationError(f"{name}: accepted range is {rng} (every entry), got {v}")


def check_integer(flag, x, low, high):
    """An option that is an integer in ``low .. high`` (not a bool, not a float), or a
    :class:`ValidationError` naming ``flag`` and the range."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)) or not low <= x <= high:
        raise ValidationError(f"{flag}: accepted range is an integer {low} .. {high:g}, got {x!r}")


def check_number(flag, x, low=None, high=None, strict=False, inf_ok=False):
    """An option that is a real number (not a bool, not NaN, finite unless ``inf_ok`` allows ``+inf``) with
    ``x >= low`` (``> low`` if ``strict``) and ``x <= high`` where given, or a :class:`ValidationError`
    naming ``flag`` and the range."""
    ok = isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_)) and not np.isnan(x)
    ok = ok and (np.isfinite(x) or (inf_ok and x == np.inf))
    ok = ok and (low is None or (x > low if strict else x >= low)) and (high is None or x <= high)
    if not ok:
        lo = "" if low is None else (f"> {low:g}" if strict else f">= {low:g}")
        hi = "" if high is None else f"<= {high:g}"
        raise ValidationError(f"{flag}: accepted range is {' and '.join(r for r in (lo, hi) if r) or 'finite'}, "
                              f"got {x!r}")


def check_cbf_coefficients(a, b):
    """``s^2 + b s + a`` must have real, negative roots: ``a > 0, b > 0, b^2 >= 4a``."""
    av, bv = _concrete(a), _concrete(b)
    if av is None or bv is None:
        return
    _finite("barrier.a", av)
    _finite("barrier.b", bv)
    if np.any(av <= 0) or np.any(bv <= 0):
        raise ValidationError(
            f"barrier.a and barrier.b: accepted range is a > 0 and b > 0 (roots of s^2 + b s + a "
            f"must be negative), got a={av}, b={bv}"
        )
    if np.any(bv * bv < 4 * av):
        raise ValidationError(
            f"barrier.a, barrier.b: s^2 + b s + a has complex roots (b^2 < 4a: {bv}^2 < 4*{av}); "
            "the accepted range is b >= 2 sqrt(a). Build a, b from two positive poles with "
            "fccbf_jax.cbf_coefficients_from_poles."
        )


def check_plane(name, env, require_positive_normal=True):
    _shape(f"{name}.rotation", env.rotation, (3, 3))
    _shape(f"{name}.origin", env.origin, (3,))
    _shape(f"{name}.stiffness", env.stiffness, (3,))
    _positive(f"{name}.stiffness", env.stiffness, allow_zero=True)
    k = _concrete(env.stiffness)
    if require_positive_normal and k is not None and k[2] <= 0:
        raise ValidationError(f"{name}.stiffness[2] (normal stiffness, N/m): accepted range is > 0, got {k[2]}")
    _positive(f"{name}.smoothing", env.smoothing, shape=(), allow_zero=True)
    r = _concrete(env.rotation)
    if r is not None:
        _finite(f"{name}.rotation", r)
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValidationError(f"{name}.rotation: must be a proper rotation matrix (R^T R = I, det R = 1)")
    o = _concrete(env.origin)
    _finite(f"{name}.origin", o)


def check_belief(belief, name="belief"):
    """Plane, interval ``0 < K_lo <= K_hi``, ``surface_offset >= 0``, ``law_exponent >= 1``."""
    check_plane(f"{name}.surface", belief.surface)
    for field in ("stiffness_low", "stiffness_high", "surface_offset", "law_exponent"):
        _shape(f"{name}.{field}", getattr(belief, field), ())
    _positive(f"{name}.stiffness_low (K_lo, N/m)", belief.stiffness_low)
    _positive(f"{name}.stiffness_high (K_hi, N/m)", belief.stiffness_high)
    _positive(f"{name}.surface_offset (delta, m)", belief.surface_offset, allow_zero=True)
    lo, hi = _concrete(belief.stiffness_low), _concrete(belief.stiffness_high)
    if lo is not None and hi is not None and lo > hi:
        raise ValidationError(
            f"{name}.stiffness_low, stiffness_high: accepted is 0 < K_lo <= K_hi, got K_lo={lo} > K_hi={hi}"
        )
    p = _concrete(belief.law_exponent)
    if p is not None and not (np.isfinite(p) and p >= 1.0):
        raise ValidationError(f"{name}.law_exponent (p_max): accepted range is >= 1 and finite, got {p}")


def check_controller_params(params, n_joints: int):
    imp = params.impedance
    for field in ("mass", "damping", "stiffness"):
        _positive(f"impedance.{field}", getattr(imp, field), shape=(6,))
    bp = params.barrier
    for field in ("a", "b", "force_max", "smoothing"):
        _shape(f"barrier.{field}", getattr(bp, field), ())
    check_cbf_coefficients(bp.a, bp.b)
    _positive("barrier.force_max (F_max, N)", bp.force_max)
    _positive("barrier.smoothing", bp.smoothing, allow_zero=True)
    _shape("barrier.force_margin", bp.force_margin, ())
    _positive("barrier.force_margin (N)", bp.force_margin, allow_zero=True)
    _shape("barrier.contact_force", bp.contact_force, ())
    _positive("barrier.contact_force (N; 0: automatic)", bp.contact_force, allow_zero=True)
    fm, fmax = _concrete(bp.force_margin), _concrete(bp.force_max)
    if fm is not None and fmax is not None and fm >= fmax:
        raise ValidationError(f"barrier.force_margin: accepted range is 0 <= margin < F_max = {fmax} N, got {fm}")
    _positive("observer.gain (Lambda diagonal)", params.observer.gain, shape=(n_joints,))
    ns = getattr(params, "nullspace", None)
    if ns is None and n_joints > 6:
        raise ValidationError(f"params.nullspace: a redundant arm (n = {n_joints} > 6 joints) needs null-space "
                              "posture gains (fccbf_jax.NullSpaceGains)")
    if ns is not None:
        _positive("nullspace.stiffness (N m/rad)", ns.stiffness, shape=(n_joints,), allow_zero=True)
        _positive("nullspace.damping (N m s/rad)", ns.damping, shape=(n_joints,), allow_zero=True)
        _shape("nullspace.posture (rad)", ns.posture, (n_joints,))
        _finite("nullspace.posture (rad)", _concrete(ns.posture))


def _check_joint_values(n, q, qd, name="robot", model=None):
    """Joint count >= 6, ``q0``/``qd0`` of shape ``(n,)`` and finite; returns ``q0`` as NumPy (None if traced)."""
    if n < 6:
        who = "it" if model is None else repr(model)
        raise ValidationError(f"{name}: the controllers need at least 6 joints for a 6-D task "
                              f"(position and orientation), {who} has {n}")
    _shape("q0", q, (n,))
    _shape("qd0", qd, (n,))
    qv, qdv = _concrete(q), _concrete(qd)
    if qv is not None and not np.all(np.isfinite(qv)):
        raise ValidationError(f"q0: must be finite (no NaN/inf), got {qv}")
    if qdv is not None and not np.all(np.isfinite(qdv)):
        raise ValidationError(f"qd0: must be finite (no NaN/inf), got {qdv}")
    return qv


def check_loop_inputs(n_joints, params, belief, reference, q0, qd0):
    """The checks of a closed loop on a plant that is not a model of this
    library (e.g. MJX): gains, belief, reference, and the start state's shape."""
    check_controller_params(params, n_joints)
    check_belief(belief)
    check_reference(reference)
    _check_joint_values(n_joints, q0, qd0, name="plant")


@jax.jit
def _jacobian(robot, q):
    """``robot.jacobian(q)`` as one compiled program (op by op, a first run compiled some 35 small ones)."""
    return robot.jacobian(q)


def check_state(robot, q, qd, orientation_frame=None, rcond_min=1e-6):
    n = robot.n_joints
    qv = _check_joint_values(n, q, qd, model=robot.name)
    if qv is None or _concrete(robot.mass) is None:
        return
    with jax.ensure_compile_time_eval():
        jac = np.asarray(_jacobian(robot, qv))
    sv = np.linalg.svd(jac, compute_uv=False)
    if sv[-1] <= rcond_min * sv[0]:
        raise ValidationError(
            f"q0: the Jacobian is singular there (singular values {sv}); the controllers need "
            "J invertible (paper's Assumption 1): start away from the singularity"
        )


def check_reference(ref):
    for field in ("pose", "velocity", "acceleration", "force"):
        _shape(f"reference.{field}", getattr(ref, field), (6,))
        _finite(f"reference.{field}", _concrete(getattr(ref, field)))
    _shape("reference.orientation_frame", ref.orientation_frame, (3, 3))


def check_rollout_inputs(robot, params, belief, plant, reference, q0, qd0, dt, config=None):
    check_controller_params(params, robot.n_joints)
    check_belief(belief)
    check_plane("plant", plant)
    _positive("plant.exponent (contact law p)", plant.exponent, shape=())
    _positive("plant.damping (Hunt-Crossley alpha, s/m)", plant.damping, shape=(), allow_zero=True)
    check_reference(reference)
    check_state(robot, q0, qd0)
    _positive("dt (s)", dt, shape=())
    if config is not None and config.force_source == "observer":
        check_observer_stability(robot, params, q0, dt)


def check_observer_stability(robot, params, q0, dt):
    """Refuse an observer gain for which explicit Euler at ``dt`` is unstable
    at ``q0`` (``dt * max eig(Lambda M^-1) >= 2``); skipped when traced."""
    d, m = _concrete(dt), _concrete(robot.mass)
    gain = _concrete(params.observer.gain)
    qv = _concrete(q0)
    if d is not None and m is not None and gain is not None and qv is not None:
        with jax.ensure_compile_time_eval():
            mass = np.asarray(robot.mass_matrix(qv))
        margin = float(d) * np.max(np.real(np.linalg.eigvals(np.diag(gain) @ np.linalg.inv(mass))))
        if margin >= 2.0:
            raise ValidationError(
                f"observer.gain: dt * max eig(Lambda M^-1) = {margin:.3g} at q0; explicit Euler "
                "of the observer is unstable at >= 2: lower the gain or dt"
            )
