"""One controller step in plain NumPy: a fallback without JAX and a second implementation.

:func:`numpy_controller_step` computes what :func:`fccbf_jax.controller_step`
computes, for the paper's barrier (``ControllerConfig(barrier="paper")``):
impedance law, FCCBF projection in either metric (with the smooth option and
the damped ``J^-1`` near singularities), the NDOB, the safe output on
non-finite inputs and the status bits. Its torques match the JAX step to about
1e-12 (float64; ``tests/test_realtime.py``). Inputs are NumPy arrays or
anything ``np.asarray`` takes; the parameters may be JAX pytrees (they are
converted once by :func:`numpy_params`).

The robust barrier (:mod:`fccbf_jax.control.robust`) is not ported: a config with
``barrier="robust"`` is refused.
"""

from __future__ import annotations

import numpy as np

from .. import status as st
from ..control.controller import command_buffer, limits_in_filter
from ..validation import ValidationError

__all__ = ["numpy_params", "numpy_controller_init", "numpy_controller_step"]


def numpy_params(params, belief, reference) -> dict:
    """The gains, belief and reference as a dict of float64 NumPy arrays."""
    f = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    return {
        "md": f(params.impedance.mass), "dd": f(params.impedance.damping), "kd": f(params.impedance.stiffness),
        "a": float(params.barrier.a), "b": float(params.barrier.b), "fmax": float(params.barrier.force_max),
        "smoothing": float(params.barrier.smoothing), "margin": float(params.barrier.force_margin),
        "lam": f(params.observer.gain),
        "rot": f(belief.surface.rotation), "origin": f(belief.surface.origin),
        "k": float(np.asarray(belief.surface.stiffness)[2]), "k_lo": float(belief.stiffness_low),
        "k_hi": float(belief.stiffness_high), "offset": float(belief.surface_offset),
        "p_max": float(belief.law_exponent),
        "ref_pose": f(reference.pose), "ref_vel": f(reference.velocity), "ref_acc": f(reference.acceleration),
        "ref_force": f(reference.force),
    }


def numpy_controller_init(p: dict, ts) -> dict:
    """The state of :func:`fccbf_jax.controller_init` as a dict of arrays."""
    bias = np.asarray(ts.bias, np.float64)
    return {"z": -p["lam"] * np.asarray(ts.qd, np.float64), "lag_bound": np.zeros(2), "last_force": np.zeros(3),
            "last_tau": bias.copy() if np.all(np.isfinite(bias)) else np.zeros_like(bias)}


def _lu_rcond(a):
    """``min |u_ii| / max |u_ii|`` of the partially pivoted LU of ``a`` (as :func:`fccbf_jax.linalg.lu_rcond`)."""
    u = np.array(a, dtype=np.float64)
    n = u.shape[0]
    for k in range(n - 1):
        piv = k + int(np.argmax(np.abs(u[k:, k])))
        if piv != k:
            u[[k, piv]] = u[[piv, k]]
        if u[k, k] != 0:
            u[k + 1:, k:] -= np.outer(u[k + 1:, k] / u[k, k], u[k, k:])
    d = np.abs(np.diag(u))
    return float(np.min(d) / max(np.max(d), np.finfo(np.float64).tiny))


def _soft_relu(x, s):
    if s > 0:
        return s * np.logaddexp(0.0, x / s)
    return max(x, 0.0)


def _status_of_params(p, config, dt) -> int:
    vals = [p["a"], p["b"], p["fmax"], p["smoothing"], p["margin"], p["k"], p["k_lo"], p["k_hi"], p["offset"],
            p["p_max"]]
    ok = (p["a"] > 0 and p["b"] > 0 and p["b"] ** 2 >= 4 * p["a"] and p["fmax"] > 0 and p["smoothing"] >= 0
          and p["margin"] >= 0 and np.all(p["md"] > 0) and np.all(p["dd"] > 0) and np.all(p["kd"] > 0) and p["k"] > 0
          and np.all(np.isfinite(vals)) and all(np.all(np.isfinite(p[x])) for x in ("md", "dd", "kd", "rot", "origin")))
    if config.force_source == "observer":
        ok = ok and np.all(p["lam"] > 0) and np.all(np.isfinite(p["lam"]))
    dt_ok = np.isfinite(dt) and dt > 0
    return (0 if ok else st.INADMISSIBLE_PARAMS) | (0 if dt_ok else st.BAD_SAMPLE_TIME)


def numpy_controller_step(p: dict, config, state: dict, ts, measured_force, dt) -> tuple[dict, dict]:
    """One sample; ``(new_state, out)`` with ``out`` holding ``tau``, ``tau_nominal``, ``force``, ``h``,
    ``violation``, ``active``, ``jacobian_rcond``, ``status`` (the fields of
    :class:`~fccbf_jax.control.controller.ControlOutput` that the paper's barrier defines)."""
    if config.barrier != "paper":
        raise ValidationError(f"numpy_controller_step: barrier must be 'paper' (the robust barrier is not ported), "
                              f"got {config.barrier!r}")
    if limits_in_filter(config) or command_buffer(config) > 0:
        raise ValidationError("numpy_controller_step: a told loop (actuation delay, command stage, limits in the "
                              "filter) is not ported; use ControllerConfig without them, or the JAX step")
    pose, vel, jac, jdq, mass, bias, qd = (np.asarray(x, np.float64) for x in ts[:7])
    dt = float(dt)
    ts_ok = all(np.all(np.isfinite(x)) for x in (pose, vel, jac, jdq, mass, bias, qd))
    input_ok = ts_ok
    n_q = qd.shape[0]
    rcond = _lu_rcond(jac) if ts_ok else float("nan")
    with np.errstate(all="ignore"):
        w = min(max(1.0 - rcond / config.singular_rcond, 0.0), 1.0) if config.singular_damping > 0 else 0.0
        if w > 0:
            lam2 = (config.singular_damping * w) ** 2
            dls = jac.T @ jac + lam2 * np.eye(n_q)
            jac_solve = lambda v: np.linalg.solve(dls, jac.T @ v)  # noqa: E731
            jac_solve_t = lambda v: jac @ np.linalg.solve(dls, v)  # noqa: E731
        else:
            jac_solve = lambda v: _safe_solve(jac, v)  # noqa: E731
            jac_solve_t = lambda v: _safe_solve(jac.T, v)  # noqa: E731
        mass_solve = lambda v: _safe_solve(mass, v)  # noqa: E731

        if config.force_source == "sensor":
            mf = np.asarray(measured_force, np.float64)
            force_ok = bool(np.all(np.isfinite(mf)))
            input_ok = input_ok and force_ok
            force = mf if force_ok else state["last_force"]
            f_ext = np.concatenate([force, np.zeros(3)])
            tau_ext = jac.T @ f_ext
        else:
            tau_ext = -(state["z"] + p["lam"] * qd)
            f_ext = jac_solve_t(tau_ext)
            force = f_ext[:3]

        acc = p["ref_acc"] + (p["ref_force"] - f_ext - p["dd"] * (vel - p["ref_vel"])
                              - p["kd"] * (pose - p["ref_pose"])) / p["md"]
        tau_nominal = mass @ jac_solve(acc - jdq) + bias + tau_ext

        n = p["rot"][:, 2]
        s = n @ (pose[:3] - p["origin"])
        s_dot = n @ vel[:3]
        g = mass_solve(jac[:3].T @ n)
        offset = p["a"] * (p["fmax"] / p["k"] - s) - p["b"] * s_dot - n @ jdq[:3] + g @ (bias + tau_ext)
        h, h_dot = p["fmax"] - p["k"] * s, -p["k"] * s_dot
        violation = g @ tau_nominal - offset
        if config.safety_filter:
            direction = g if config.metric == "torque" else mass @ jac_solve(np.concatenate([n, np.zeros(3)]))
            tau = tau_nominal - _soft_relu(violation, p["smoothing"]) / (g @ direction) * direction
        else:
            tau = tau_nominal

        tau_ok = ts_ok and bool(np.all(np.isfinite(tau)))
        if not tau_ok:
            tau = state["last_tau"]
        active = bool(config.safety_filter and violation > 0)
        status = ((0 if input_ok else st.NONFINITE_INPUT) | (0 if tau_ok else st.HOLD)
                  | (st.SINGULAR_JACOBIAN if rcond < config.rcond_min else 0) | (st.FILTER_ACTIVE if active else 0)
                  | _status_of_params(p, config, dt))
        z = state["z"]
        if config.force_source == "observer":
            z_new = z + dt * p["lam"] * mass_solve(bias - tau - p["lam"] * qd - z)
            if config.observer_checks:
                status |= _observer_status(p, config, jac, mass, dt)
            z = z_new if ts_ok else z
    new_state = {"z": z, "lag_bound": state["lag_bound"], "last_tau": tau,
                 "last_force": force if np.all(np.isfinite(force)) else state["last_force"]}
    out = {"tau": tau, "tau_nominal": tau_nominal, "force": force, "tau_ext": tau_ext, "h": h, "h_dot": h_dot,
           "violation": violation, "active": active, "jacobian_rcond": rcond, "status": status}
    return new_state, out


def _observer_status(p, config, jac, mass, dt) -> int:
    """``OBSERVER_UNSTABLE`` / ``OBSERVER_SLOW`` as in :mod:`fccbf_jax.control.controller`."""
    lam = p["lam"]
    # dt * max eig(Lambda M^-1) < 2  <=>  M - (dt / 2) Lambda positive definite (the JAX step's test)
    try:
        pivots = np.diag(np.linalg.cholesky(mass - 0.5 * (dt if np.isfinite(dt) else 0.0) * np.diag(np.abs(lam))))
        stable = bool(np.all(pivots > 0))
    except np.linalg.LinAlgError:
        stable = False
    u = jac[:3].T @ p["rot"][:, 2]
    mu = _safe_solve(mass, u)
    rho = (u @ (lam * mu)) / max(u @ u, np.finfo(np.float64).tiny)
    k = p["k_hi"] if config.barrier == "robust" else p["k"]
    return (0 if stable else st.OBSERVER_UNSTABLE) | (st.OBSERVER_SLOW if k * (u @ mu) > rho * abs(rho) else 0)


def _safe_solve(a, v):
    try:
        return np.linalg.solve(a, v)
    except np.linalg.LinAlgError:
        return np.full(np.shape(v), np.nan)
