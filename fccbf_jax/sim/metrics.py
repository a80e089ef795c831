"""Scalar summaries of a rollout.

* :func:`summarize`: NumPy, outside jit, as in ``summary.json``.
* :func:`rollout_measures`: the same kind of figures as pure JAX (jittable,
  vmappable, differentiable where it makes sense), shared by the Monte Carlo
  evaluation and by gain tuning so both score a run the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..status import BELIEF_VIOLATED, FILTER_INEXACT, JOINT_LIMIT_UNHELD, LIMIT_UNHELD, LOOP_STOPPED, TORQUE_CLIPPED
from .rollout import JOINT_LIMIT, NONFINITE, SINGULAR_JACOBIAN

__all__ = ["summarize", "settling_time", "Measures", "rollout_measures", "MEASURE_FIELDS", "MeasureSums",
           "measure_sums_init", "measures_step", "measures_of_sums"]

#: The :class:`~fccbf_jax.sim.rollout.Trajectory` fields :func:`rollout_measures` reads (what a
#: ``batch_rollout(fields=...)`` for tuning or a Monte Carlo needs to record)
MEASURE_FIELDS = ("time", "pose", "force_normal", "gamma", "status")


class Measures(NamedTuple):
    """Per-rollout figures (all scalars). Integrals are sums times ``dt``.

    ``peak_force``: max normal force (N). ``excess``: ``int relu(F - F_max)^2 dt``
    (N^2 s). ``overshoot``: ``int relu(F - F_d)^2 dt`` (N^2 s).
    ``tracking_abs`` / ``tracking_sq``: ``int |F - F_d| dt`` (N s) /
    ``int (F - F_d)^2 dt`` (N^2 s) from the first contact sample on (the whole
    horizon if the tool never touches). ``itae``: ``int (t - t_c) |F - F_d| dt``
    (N s^2), the same window. ``tangential``: ``int |P_t (p - p_ref)|^2 dt``
    (m^2 s). ``effort``: ``int |tau|^2 dt`` (N^2 m^2 s). ``settling_time``:
    2 % band, ``inf`` if outside it at the end. ``contact_time``: first
    contact (s, ``inf`` if none). ``diverged``: the ``NONFINITE`` flag was set.
    ``flagged``: the controller's ``BELIEF_VIOLATED`` bit was set (the
    measurements contradicted what it was told). ``clipped``: the robot's loop clipped a command to its
    torque or rate limit (``TORQUE_CLIPPED``; :mod:`fccbf_jax.sim.loop`); ``stopped``: the loop stopped the
    robot (``LOOP_STOPPED``: too many commands lost in a row). ``inexact``: the filter's QP ended a sample
    without its optimum (``FILTER_INEXACT``); ``unheld``: the force limit's half-space gave way inside the told torque
    and rate box in some sample (``LIMIT_UNHELD``: the barrier's condition could not hold there, the force
    itself may still stay below its limit); ``joint_unheld``: a told joint position or velocity limit gave way
    (``JOINT_LIMIT_UNHELD``).
    """

    peak_force: jax.Array
    excess: jax.Array
    overshoot: jax.Array
    tracking_abs: jax.Array
    tracking_sq: jax.Array
    itae: jax.Array
    tangential: jax.Array
    effort: jax.Array
    settling_time: jax.Array
    contact_time: jax.Array
    final_force: jax.Array
    diverged: jax.Array
    flagged: jax.Array
    clipped: jax.Array
    stopped: jax.Array
    inexact: jax.Array
    unheld: jax.Array
    joint_unheld: jax.Array


def rollout_measures(traj, force_desired, force_max, reference_position, normal, dt,
                     reference_velocity=None) -> Measures:
    """:class:`Measures` of one trajectory (pure JAX; vmap it over a batch); it reads the fields
    :data:`MEASURE_FIELDS` of ``traj`` only. ``reference_velocity`` ``(3,)``: a sliding reference's
    (the tangential error is then measured from where it is at each sample).

    The contact window starts at the first sample with ``F > 0``; where it
    starts is not differentiated (``stop_gradient``), the forces inside it are.
    """
    f = traj.force_normal
    steps = f.shape[0]
    idx = jnp.arange(steps)
    in_contact = f > 0
    touched = jnp.any(in_contact)
    first = jax.lax.stop_gradient(jnp.where(touched, jnp.argmax(in_contact), 0))
    window = (idx >= first).astype(f.dtype)
    err = f - force_desired
    abs_err = jnp.abs(err)
    relu = lambda x: jnp.maximum(x, 0.0)  # noqa: E731
    ref_at = reference_position[None, :]
    if reference_velocity is not None:
        ref_at = ref_at + (idx * dt)[:, None] * reference_velocity[None, :]
    dev = traj.pose[:, :3] - ref_at
    tang = dev - (dev @ normal)[:, None] * normal[None, :]
    outside = jnp.abs(err) > 0.02 * jnp.abs(force_desired)
    last_out = jnp.max(jnp.where(outside, idx, -1))
    settle = jnp.where(outside[-1], jnp.inf, (last_out + 1) * dt)
    t_rel = (idx - first) * dt
    return Measures(
        peak_force=jnp.max(f),
        excess=dt * jnp.sum(relu(f - force_max) ** 2),
        overshoot=dt * jnp.sum(relu(f - force_desired) ** 2),
        tracking_abs=dt * jnp.sum(window * abs_err),
        tracking_sq=dt * jnp.sum(window * err * err),
        itae=dt * jnp.sum(window * t_rel * abs_err),
        tangential=dt * jnp.sum(jnp.sum(tang * tang, axis=1)),
        effort=dt * jnp.sum(jnp.sum(traj.gamma * traj.gamma, axis=1)),
        settling_time=settle,
        contact_time=jnp.where(touched, first * dt, jnp.inf),
        final_force=f[-1],
        diverged=jnp.any((traj.status & NONFINITE) != 0),
        flagged=jnp.any((traj.status & BELIEF_VIOLATED) != 0),
        clipped=jnp.any((traj.status & TORQUE_CLIPPED) != 0),
        stopped=jnp.any((traj.status & LOOP_STOPPED) != 0),
        inexact=jnp.any((traj.status & FILTER_INEXACT) != 0),
        unheld=jnp.any((traj.status & LIMIT_UNHELD) != 0),
        joint_unheld=jnp.any((traj.status & JOINT_LIMIT_UNHELD) != 0),
    )


class MeasureSums(NamedTuple):
    """What :func:`measures_step` carries through a run to give its :class:`Measures` at the end
    (:func:`measures_of_sums`) without keeping the trajectory: running maxima, sums and indices, all
    scalars (a fused loop keeps them in registers)."""

    peak: jax.Array
    excess: jax.Array
    overshoot: jax.Array
    tracking_abs: jax.Array
    tracking_sq: jax.Array
    itae: jax.Array
    untouched_abs: jax.Array  # the three tracking sums over the samples before the first contact (the
    untouched_sq: jax.Array   # window of a run that never touches is the whole run)
    untouched_itae: jax.Array
    tangential: jax.Array
    effort: jax.Array
    first: jax.Array          # first contact sample (int32), -1 before it
    last_out: jax.Array       # last sample outside the 2 % band (int32), -1 if none
    out_now: jax.Array        # whether the last sample was outside it
    final_force: jax.Array
    bits: jax.Array           # every sample's status bits, or-ed


def measure_sums_init(dtype) -> MeasureSums:
    z = jnp.zeros((), dtype)
    return MeasureSums(peak=jnp.asarray(-jnp.inf, dtype), excess=z, overshoot=z, tracking_abs=z, tracking_sq=z,
                       itae=z, untouched_abs=z, untouched_sq=z, untouched_itae=z, tangential=z, effort=z,
                       first=jnp.int32(-1), last_out=jnp.int32(-1), out_now=jnp.zeros((), bool), final_force=z,
                       bits=jnp.int32(0))


def measures_step(acc: MeasureSums, k, force_normal, pose, gamma, status, force_desired, force_max,
                  reference_position, normal, dt, reference_velocity=None) -> MeasureSums:
    """:class:`MeasureSums` after sample ``k`` (its record's ``force_normal``, ``pose``, ``gamma`` and
    ``status``): the same figures as :func:`rollout_measures`, summed in the same order."""
    f = force_normal
    k = jnp.asarray(k, jnp.int32)
    first = jnp.where((acc.first < 0) & (f > 0), k, acc.first)
    in_window = first >= 0
    err = f - force_desired
    abs_err = jnp.abs(err)
    relu = lambda x: jnp.maximum(x, 0.0)  # noqa: E731
    ref_at = reference_position if reference_velocity is None else reference_position + (k * dt) * reference_velocity
    dev = pose[:3] - ref_at
    tang = dev - jnp.dot(dev, normal) * normal
    outside = abs_err > 0.02 * jnp.abs(force_desired)
    w = in_window.astype(f.dtype)
    t_rel = (k - jnp.maximum(first, 0)) * dt
    return MeasureSums(
        peak=jnp.maximum(acc.peak, f),
        excess=acc.excess + relu(f - force_max) ** 2,
        overshoot=acc.overshoot + relu(f - force_desired) ** 2,
        tracking_abs=acc.tracking_abs + w * abs_err,
        tracking_sq=acc.tracking_sq + w * err * err,
        itae=acc.itae + w * t_rel * abs_err,
        untouched_abs=acc.untouched_abs + (1 - w) * abs_err,
        untouched_sq=acc.untouched_sq + (1 - w) * err * err,
        untouched_itae=acc.untouched_itae + (1 - w) * (k * dt) * abs_err,
        tangential=acc.tangential + jnp.sum(tang * tang),
        effort=acc.effort + jnp.sum(gamma * gamma),
        first=first, last_out=jnp.where(outside, k, acc.last_out), out_now=outside, final_force=f,
        bits=acc.bits | status)


def measures_of_sums(acc: MeasureSums, dt) -> Measures:
    """The :class:`Measures` of a run from its :class:`MeasureSums`. A run that never touches has its
    tracking window from sample 0, as in :func:`rollout_measures`."""
    touched = acc.first >= 0
    return Measures(
        peak_force=acc.peak, excess=dt * acc.excess, overshoot=dt * acc.overshoot,
        tracking_abs=dt * jnp.where(touched, acc.tracking_abs, acc.untouched_abs),
        tracking_sq=dt * jnp.where(touched, acc.tracking_sq, acc.untouched_sq),
        itae=dt * jnp.where(touched, acc.itae, acc.untouched_itae),
        tangential=dt * acc.tangential, effort=dt * acc.effort,
        settling_time=jnp.where(acc.out_now, jnp.inf, (acc.last_out + 1) * dt),
        contact_time=jnp.where(touched, acc.first * dt, jnp.inf), final_force=acc.final_force,
        diverged=(acc.bits & NONFINITE) != 0, flagged=(acc.bits & BELIEF_VIOLATED) != 0,
        clipped=(acc.bits & TORQUE_CLIPPED) != 0, stopped=(acc.bits & LOOP_STOPPED) != 0,
        inexact=(acc.bits & FILTER_INEXACT) != 0, unheld=(acc.bits & LIMIT_UNHELD) != 0,
        joint_unheld=(acc.bits & JOINT_LIMIT_UNHELD) != 0)


def settling_time(time, signal, target, band=0.02):
    """First time after which ``|signal - target| <= band |target|`` for good.

    ``None`` if the signal is outside the band at the last sample.
    """
    time, signal = np.asarray(time), np.asarray(signal)
    outside = np.abs(signal - target) > band * abs(target)
    if outside[-1]:
        return None
    idx = np.nonzero(outside)[0]
    return float(time[0]) if idx.size == 0 else float(time[min(idx[-1] + 1, len(time) - 1)])


def summarize(traj, force_desired: float, force_max: float, reference_position, normal) -> dict:
    """Peak / final force, largest excess over ``F_max``, 2 % settling time,
    tangential drift from the reference, and the status flags seen."""
    f = np.asarray(traj.force_normal, dtype=float)
    t = np.asarray(traj.time, dtype=float)
    p = np.asarray(traj.pose, dtype=float)[:, :3]
    n = np.asarray(normal, dtype=float)
    dev = p - np.asarray(reference_position, dtype=float)[None, :]
    tangential = dev - np.outer(dev @ n, n)
    status = np.bitwise_or.reduce(np.asarray(traj.status, dtype=np.int64))
    est = np.asarray(traj.force_used_normal, dtype=float)
    contact = f > 0
    return {
        "peak_force_N": float(f.max()),
        "final_force_N": float(f[-1]),
        "max_violation_N": float(max(f.max() - force_max, 0.0)),
        "settling_time_s": settling_time(t, f, force_desired),
        "max_tangential_drift_m": float(np.linalg.norm(tangential, axis=1).max()),
        "max_orientation_drift_rad": float(np.abs(np.asarray(traj.pose)[:, 3:]).max()),
        "final_force_estimate_error_N": float(abs(est[-1] - f[-1])),
        "constraint_active_fraction": float(np.mean(np.asarray(traj.active))),
        "contact_onset_s": float(t[np.argmax(contact)]) if contact.any() else None,
        "diverged": bool(status & NONFINITE),
        "singular_jacobian": bool(status & SINGULAR_JACOBIAN),
        "joint_limit": bool(status & JOINT_LIMIT),
    }
