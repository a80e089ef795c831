"""The three controllers of the paper as one pure init/step pair.

* impedance: ``ControllerConfig(safety_filter=False)``, eq. (10) alone;
* FCSCC: ``ControllerConfig()``, eq. (10) filtered by the FCCBF QP (16), with
  the contact force from a sensor;
* NDOB-FCSCC: ``ControllerConfig(force_source="observer")``, the same with the
  contact force estimated by the observer (17)-(18).

The step takes the robot's dynamic quantities (:class:`~fccbf_jax.control.task.TaskState`),
not a robot model, so it serves any arm and any plant (the DH model, MuJoCo
MJX, a real robot at 1 kHz), and what the controller believes about the
surface (:class:`~fccbf_jax.control.belief.EnvironmentBelief`) apart from its gains::

    state = controller_init(params, config, ts0)
    state, out = controller_step(params, belief, config, state, ts, ref, f_meas, dt)
    apply(out.tau)

The barrier is the paper's (``ControllerConfig(barrier="paper")``, default:
``h = F_max - K s`` with the belief's ``K`` and surface) or the robust one
(``barrier="robust"``, :mod:`fccbf_jax.control.robust`: only the interval
``[K_lo, K_hi]`` and a surface offset bound are needed).

Everything numeric is a traced pytree leaf (:class:`ControllerParams`,
:class:`~fccbf_jax.control.belief.EnvironmentBelief`); only :class:`ControllerConfig`
is static.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import status as st
from ..linalg import (
    cholesky_factor,
    cholesky_solve_factored,
    dot,
    is_positive_definite,
    lu_factor,
    lu_rcond,
    lu_solve,
    lu_solve_transpose,
    mm,
    mtv,
    mv,
)
from ..struct import Struct
from ..validation import ValidationError, check_integer
from .belief import EnvironmentBelief
from .delay import delay_tolerated
from .fccbf import (
    METRICS,
    BarrierParams,
    fccbf_constraint,
    filter_metric,
    project_halfspace,
    projection_direction,
)
from .impedance import (
    ImpedanceGains,
    NullSpaceGains,
    Reference,
    impedance_torque,
    nullspace_torque,
)
from .qp import project_box_halfspace, project_limits
from .ndob import (
    ObserverParams,
    ObserverState,
    observer_estimate,
    observer_init,
    observer_reconstruction,
    observer_update,
)
from .robust import (
    CONTACT_VIOLATED,
    adapted_stiffness_high,
    contact_init,
    observer_normal_force,
    robust_constraint,
    sensor_lag_init,
    sensor_lag_size,
    sensor_lag_update,
)
from .task import TaskState

__all__ = [
    "ControllerConfig",
    "ControllerParams",
    "ControllerState",
    "ControlOutput",
    "FORCE_SOURCES",
    "BARRIERS",
    "controller_init",
    "controller_step",
    "reported_index",
]

FORCE_SOURCES = ("sensor", "observer")
BARRIERS = ("paper", "robust")


@dataclasses.dataclass(frozen=True)
class ControllerConfig(Struct):
    """Static structure of a controller (hashable; changing it recompiles).

    ``safety_filter``: apply the FCCBF QP (False: plain impedance control).
    ``force_source``: ``"sensor"`` (measured contact force) or ``"observer"``
    (NDOB estimate; the measurement passed to the step is ignored).
    ``metric``: the QP's metric, ``"task"`` (default) or ``"torque"`` (the
    paper's literal norm); see :mod:`fccbf_jax.control.fccbf`.
    ``barrier``: ``"paper"`` (eq. 15 with the believed stiffness and surface,
    default) or ``"robust"`` (:mod:`fccbf_jax.control.robust`).
    ``singular_damping`` (``lambda_max``, 0 = off, the paper's exact ``J^-1``)
    and ``singular_rcond``: near a singularity (LU pivot ratio ``r`` of ``J``
    below ``singular_rcond``) every ``J^-1 v`` becomes the damped
    least-squares ``(J^T J + lambda^2 I)^-1 J^T v`` (and ``J^-T`` likewise),
    ``lambda = lambda_max (1 - r / singular_rcond)``; away from it nothing changes.
    ``rcond_min``: pivot ratio below which the output's status carries
    ``SINGULAR_JACOBIAN`` (:mod:`fccbf_jax.status`).
    ``observer_checks``: compute the ``OBSERVER_UNSTABLE`` / ``OBSERVER_SLOW``
    bits each sample (observer only: a 6x6 Cholesky of ``M - dt/2 Lambda``,
    which is positive definite exactly when ``dt max eig(Lambda M^-1) < 2``,
    and one solve ``M^-1 J^T n``). ``False`` skips them.

    What the controller is told about its loop (``docs/real_loop.md``):
    ``actuation_delay`` (samples): a command acts that many samples after it
    is computed; the observer then compares the model with the torque that
    acts (the controller keeps its last commands). ``measurement_delay``
    (samples): the task state the controller is given is that many samples old;
    the impedance law, the barrier and the filter use it predicted to now
    (:func:`predict_task_state`: the model at the old state under the torques
    that acted since), the observer the old state with the torque that acted then. ``command_filter_hz``,
    ``torque_rate_limit`` (N m/s, 0: none) and ``torque_limit`` (N m, one per
    joint, None: none): what the robot's interface does to a command before it
    acts (libfranka's low-pass ``y = g x + (1 - g) y_last``, then its rate
    limit against the last command, then the torque limits); the controller
    still returns its own torque, and the observer compares the model with the
    command as that stage leaves it (:func:`command_stage`). ``command_drops``: the robot may lose a
    command and hold the torque it executed last (Franka's interface, ``LoopSpec.drop_rate``); the filter's
    rate box then also holds around the command before the last (:func:`command_box`), so that one lost
    command does not make the next break the rate limit. ``reported_torque``: the robot reports, with each
    state, the torque it executes (Franka's ``tau_J_d``, gravity added back; the controller step's
    ``applied_torque``): the controller's record of the command that acts at the measured sample becomes
    the report, so the observer compares the model with what acted (a lost command included), libfranka's
    low-pass starts from it as libfranka's does, and the rate box is around it (the robot's own check) where
    it is the last command (one sample of actuation delay and none of measurement, Franka's loop); a lost
    command then costs nothing, and ``command_drops`` is not needed. Where the report is older than the last
    command (a joint state ``measurement_delay`` samples old) it cannot say whether the last command arrived,
    and ``command_drops`` still holds the box around the one before (:func:`drops_in_box`; it halves the slew
    rate the filter can ask for, docs/real_loop.md). ``force_delay`` (samples)
    and ``force_filter_hz`` / ``force_filter_order`` (the sensor's low-pass):
    the robust barrier with a sensor bounds what the force can have grown
    above the late, filtered reading it gets
    (:func:`fccbf_jax.control.robust.sensor_lag_update`); the paper's barrier
    and the NDOB do not use them.

    ``limits_in_filter`` (default on; used where a torque or rate limit is told and the filter is on):
    the safety filter's QP holds the barrier's half-space and the torques the told command stage passes
    unclipped (:func:`command_box`) at once, exactly
    (:func:`fccbf_jax.control.qp.project_box_halfspace`), so that what acts is what the barrier chose;
    the box is hard (it is what the robot can do) and the half-space is held as nearly as the box lets
    it (``LIMIT_UNHELD``). Where the closed form's torque is inside the box it is the answer (the fast
    path; then ``smoothing`` applies, and not in the box's QP). ``False``: the closed form alone, the
    robot's interface clips.
    """

    safety_filter: bool = True
    force_source: Literal["sensor", "observer"] = "sensor"
    metric: Literal["task", "torque"] = "task"
    singular_damping: float = 0.0
    singular_rcond: float = 0.01
    barrier: Literal["paper", "robust"] = "paper"
    rcond_min: float = 1e-3
    observer_checks: bool = True
    actuation_delay: int = 0
    measurement_delay: int = 0
    force_delay: int = 0
    force_filter_hz: float = 0.0
    force_filter_order: int = 1
    command_filter_hz: float = 0.0
    torque_rate_limit: float = 0.0
    torque_limit: Any = None
    limits_in_filter: bool = True
    command_drops: bool = False
    reported_torque: bool = False
    joint_position_limits: Any = None
    joint_velocity_limit: Any = None
    joint_barrier_rate: float = 10.0

    def __post_init__(self):
        for f in dataclasses.fields(self):   # a flag is a bool, a number a finite real (not "no", not inf)
            v = getattr(self, f.name)
            if f.type in (bool, "bool") and not isinstance(v, (bool, np.bool_)):
                raise ValidationError(f"{f.name}: expected true or false, got {v!r}")
            if f.type in (float, "float") and (isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.number))
                                               or not np.isfinite(v)):
                raise ValidationError(f"{f.name}: expected a finite number, got {v!r}")
        if not (self.singular_damping >= 0 and self.singular_rcond > 0):
            raise ValidationError(
                f"singular_damping must be >= 0 and singular_rcond > 0, got {self.singular_damping}, {self.singular_rcond}"
            )
        for name, lo, hi in (("actuation_delay", 0, 50), ("measurement_delay", 0, 50), ("force_delay", 0, 50),
                             ("force_filter_order", 1, 2)):
            check_integer(name, getattr(self, name), lo, hi)
        if not self.force_filter_hz >= 0:
            raise ValidationError(f"force_filter_hz: accepted range is >= 0 (0: no filter), got {self.force_filter_hz}")
        if not self.command_filter_hz >= 0:
            raise ValidationError(f"command_filter_hz: accepted range is >= 0 (0: no filter), got {self.command_filter_hz}")
        if not self.torque_rate_limit >= 0:
            raise ValidationError(f"torque_rate_limit: accepted range is >= 0 N m/s (0: none), got {self.torque_rate_limit}")
        if self.torque_limit is not None:
            lim = np.asarray(self.torque_limit, float)
            if lim.ndim > 1 or not np.all(lim > 0) or np.any(np.isnan(lim)):
                raise ValidationError(f"torque_limit: expected one number > 0 or one per joint (N m), got "
                                      f"{self.torque_limit!r}")
            object.__setattr__(self, "torque_limit", float(lim) if lim.ndim == 0 else tuple(float(x) for x in lim))
        if self.joint_position_limits is not None:
            try:
                q_lim = np.asarray(self.joint_position_limits, float)
            except (TypeError, ValueError):
                q_lim = np.zeros((0,))
            if q_lim.ndim != 2 or q_lim.shape[0] != 2 or np.any(np.isnan(q_lim)) or np.any(q_lim[0] >= q_lim[1]):
                raise ValidationError("joint_position_limits: expected (q_min, q_max), one value per joint each "
                                      f"(rad, q_min < q_max, inf where a joint has none), got {self.joint_position_limits!r}")
            object.__setattr__(self, "joint_position_limits", tuple(tuple(float(x) for x in r) for r in q_lim))
        if self.joint_velocity_limit is not None:
            v_lim = np.asarray(self.joint_velocity_limit, float)
            if v_lim.ndim > 1 or not np.all(v_lim > 0) or np.any(np.isnan(v_lim)):
                raise ValidationError("joint_velocity_limit: expected one number > 0 or one per joint (rad/s), got "
                                      f"{self.joint_velocity_limit!r}")
            object.__setattr__(self, "joint_velocity_limit",
                               float(v_lim) if v_lim.ndim == 0 else tuple(float(x) for x in v_lim))
        if not self.joint_barrier_rate > 0:
            raise ValidationError(f"joint_barrier_rate: accepted range is > 0 (1/s), got {self.joint_barrier_rate}")
        if not 0 <= self.rcond_min < 1:
            raise ValidationError(f"rcond_min: accepted range is [0, 1), got {self.rcond_min}")
        if self.force_source not in FORCE_SOURCES:
            raise ValidationError(f"force_source must be one of {FORCE_SOURCES}, got {self.force_source!r}")
        if self.metric not in METRICS:
            raise ValidationError(f"metric must be one of {METRICS}, got {self.metric!r}")
        if self.barrier not in BARRIERS:
            raise ValidationError(f"barrier must be one of {BARRIERS}, got {self.barrier!r}")

    @property
    def label(self) -> str:
        if not self.safety_filter:
            return "impedance" + ("_ndob" if self.force_source == "observer" else "")
        name = "fcscc_ndob" if self.force_source == "observer" else "fcscc"
        name = name if self.metric == "task" else f"{name}_{self.metric}"
        return name if self.barrier == "paper" else f"{name}_{self.barrier}"


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerParams(Struct):
    """All tunable numbers: impedance gains, FCCBF, observer gain, and for a
    redundant arm (``n > 6``) the null-space posture gains (``None`` for 6
    joints). What the controller believes about the surface is not a gain: it
    is the :class:`~fccbf_jax.control.belief.EnvironmentBelief` passed beside these."""

    impedance: ImpedanceGains
    barrier: BarrierParams
    observer: ObserverParams
    nullspace: NullSpaceGains | None = None



def command_buffer(config: "ControllerConfig") -> int:
    """The commands the controller keeps (:attr:`ControllerState.commands`): those on their way
    (``actuation_delay``) and those that acted since the measured sample (``measurement_delay``), at least
    the last one where a command stage is told (:func:`command_stage`)."""
    staged = config.command_filter_hz > 0 or config.torque_rate_limit > 0 or config.torque_limit is not None
    kept = 1 if staged else 0
    if drops_in_box(config):
        kept = 2    # the command before the last: where a lost command leaves the robot (command_box)
    d_act, d_meas = int(config.actuation_delay), int(config.measurement_delay)
    if config.reported_torque:   # the reported one is kept too (reported_index)
        kept = max(kept, d_meas + 1)
    return max(d_act + d_meas, kept)


def drops_in_box(config: "ControllerConfig") -> bool:
    """Whether the filter's rate box also holds around the command before the last (:func:`command_box`):
    ``command_drops`` told with a rate limit, and no report of the executed torque that already says
    whether the last command arrived. A report does where it is the last command (one sample of actuation
    delay, none of measurement: Franka's loop); a late one (a joint state ``measurement_delay`` samples old,
    or more actuation delay) says it only for an older command, so the box still needs the one before."""
    if not (config.command_drops and config.torque_rate_limit > 0):
        return False
    if not config.reported_torque:
        return True
    return int(config.measurement_delay) + max(int(config.actuation_delay), 1) > 1


def reported_index(config: "ControllerConfig") -> int:
    """Where the robot's reported torque (:attr:`ControllerConfig.reported_torque`) goes in
    :attr:`ControllerState.commands`: the command that acts at the measured sample (``actuation_delay``
    samples before it), or with no actuation delay the one before (the one that acts is being computed)."""
    d_act, d_meas = int(config.actuation_delay), int(config.measurement_delay)
    return command_buffer(config) - d_meas - max(d_act, 1)


def predict_task_state(ts: TaskState, torques, tau_ext, mass_solve, dt) -> TaskState:
    """The task state ``len(torques)`` samples after ``ts`` under ``torques`` (oldest first, each held one
    sample), by the plant's semi-implicit Euler with the dynamics of ``ts`` held over the window
    (``qdd = M^-1 (tau - C qd - G - tau_ext)``, ``zeta_dot = J qd``; the Jacobian, mass matrix, bias and
    contact torque stay those of the old sample): a told measurement delay's predictor."""
    qd, q, pose = ts.qd, ts.q, ts.pose
    for tau in torques:
        qd = qd + dt * mass_solve(tau - ts.bias - tau_ext)
        pose = pose + dt * mv(ts.jacobian, qd)
        q = None if q is None else q + dt * qd
    return ts._replace(pose=pose, velocity=mv(ts.jacobian, qd), qd=qd, q=q)


def lowpass_pole(hz, dt):
    """The pole ``a = exp(-2 pi f_c dt)`` of a first-order low-pass section ``y = a y_last + (1 - a) x``
    (the force and velocity filters of :mod:`fccbf_jax.sim.loop`; 0 for ``hz = 0``: no filter)."""
    return jnp.exp(-2.0 * jnp.pi * hz * dt) if hz > 0 else 0.0


def command_filter_gain(hz, dt):
    """libfranka's low-pass gain ``g = dt / (dt + 1 / (2 pi f_c))`` (``y = g x + (1 - g) y_last``)."""
    return dt / (dt + 1.0 / (2.0 * np.pi * hz))


def command_stage(config: "ControllerConfig", tau, last, dt, filter_last=None):
    """The command as the robot's interface leaves it (the stage the controller is told): libfranka's
    low-pass ``g tau + (1 - g) filter_last``, ``g = dt / (dt + 1 / (2 pi f_c))``, then the rate limit
    against the last command ``last``, then the torque limits (``fccbf_jax.sim.loop.RobotLoop`` does the
    same to what it executes). ``filter_last``: what the low-pass starts from (default ``last``; the
    robot's reported torque where it reports one, as libfranka filters against ``tau_J_d``)."""
    sent = tau
    if config.command_filter_hz > 0:
        g = command_filter_gain(config.command_filter_hz, dt)
        sent = g * sent + (1.0 - g) * (last if filter_last is None else filter_last)
    if config.torque_rate_limit > 0:
        step = config.torque_rate_limit * dt
        sent = jnp.clip(sent, last - step, last + step)
    if config.torque_limit is not None:
        lim = _torque_limits(config, sent.shape[-1], sent.dtype)
        sent = jnp.clip(sent, -lim, lim)
    return sent


def _torque_limits(config: "ControllerConfig", n: int, dtype) -> jax.Array:
    """The told torque limits ``(n,)`` (N m), from one value or one per joint."""
    if np.ndim(config.torque_limit) == 1 and len(config.torque_limit) != n:
        raise ValidationError(f"torque_limit: expected one value or one per joint ({n}), got "
                              f"{len(config.torque_limit)} values")
    return jnp.broadcast_to(jnp.asarray(config.torque_limit, dtype), (n,))


def limits_in_filter(config: "ControllerConfig") -> bool:
    """Whether the safety filter holds the told torque and rate limits (:func:`command_box`) beside the
    barrier's half-space."""
    return bool(config.safety_filter and config.limits_in_filter
                and (config.torque_limit is not None or config.torque_rate_limit > 0 or joint_limits_told(config)))


def joint_limits_told(config: "ControllerConfig") -> bool:
    """Whether the controller is told joint position or velocity limits (:class:`ControllerConfig`)."""
    return config.joint_position_limits is not None or config.joint_velocity_limit is not None


def joint_rows(config: "ControllerConfig", ts: TaskState, mass_solve, tau_ext):
    """The told joint limits as rows on the torque, ``(a_lo, a_hi)`` with ``a_lo <= M^-1 tau <= a_hi``: the
    bounds the joint-acceleration barriers of :class:`ControllerConfig` give, moved by
    ``M^-1 (C qd + G + tau_ext)`` (the rows' matrix ``M^-1`` is the QP's to form, where it runs).

    ``tau_ext``: the contact torque, or a tuple of candidates for it (the NDOB's estimate and its
    one-sample-late reconstruction, :func:`~fccbf_jax.control.ndob.observer_reconstruction`): the rows then
    hold for every contact torque between them (the tightest bound of each side; where the two sides
    cross, the row is the upper side's value)."""
    n = ts.qd.shape[0]
    dtype = ts.qd.dtype
    if ts.q is None:
        raise ValidationError("ts.q: the told joint position limits need the joint position in the task state")
    w = config.joint_barrier_rate
    acc_hi = jnp.full(n, jnp.inf, dtype)
    acc_lo = jnp.full(n, -jnp.inf, dtype)
    if config.joint_position_limits is not None:
        q_lim = np.asarray(config.joint_position_limits, float)
        if q_lim.shape[1] != n:
            raise ValidationError(f"joint_position_limits: expected one value per joint ({n}), got {q_lim.shape[1]}")
        q_min, q_max = jnp.asarray(q_lim[0], dtype), jnp.asarray(q_lim[1], dtype)
        acc_hi = w * w * (q_max - ts.q) - 2.0 * w * ts.qd
        acc_lo = w * w * (q_min - ts.q) - 2.0 * w * ts.qd
    if config.joint_velocity_limit is not None:
        if np.ndim(config.joint_velocity_limit) == 1 and len(config.joint_velocity_limit) != n:
            raise ValidationError(f"joint_velocity_limit: expected one value or one per joint ({n}), got "
                                  f"{len(config.joint_velocity_limit)} values")
        v_max = jnp.broadcast_to(jnp.asarray(config.joint_velocity_limit, dtype), (n,))
        acc_hi = jnp.minimum(acc_hi, w * (v_max - ts.qd))
        acc_lo = jnp.maximum(acc_lo, w * (-v_max - ts.qd))
    candidates = tau_ext if isinstance(tau_ext, tuple) else (tau_ext,)
    drifts = [mass_solve(ts.bias + t) for t in candidates]
    a_lo = functools.reduce(jnp.maximum, [acc_lo + d for d in drifts])
    a_hi = functools.reduce(jnp.minimum, [acc_hi + d for d in drifts])
    return jnp.minimum(a_lo, a_hi), a_hi


def command_box(config: "ControllerConfig", last, dt, n: int, dtype, before=None, filter_last=None):
    """The torques the told command stage (:func:`command_stage`) passes unclipped, ``(lo, hi)`` on the
    controller's torque: the rate limit's box around the last command ``last`` met with the torque limits,
    and through libfranka's low-pass ``g tau + (1 - g) last`` the box of ``tau`` that it maps into it.
    Where the last command is itself beyond a torque limit by more than a rate step (the first samples of
    an arm whose hold torque exceeds it), the box is the limit, as the stage's clip makes it.

    ``before``: the command before the last, where the robot may lose a command
    (:attr:`ControllerConfig.command_drops`): if the last is lost, the robot holds ``before`` when this one
    arrives, and its rate limit is taken against that; the rate box is then the one around both (one lost
    command in a row covered; it narrows the box only while the torque moves at the rate limit).
    ``filter_last``: what the low-pass starts from (:func:`command_stage`; default ``last``)."""
    lo = jnp.full(n, -jnp.inf, dtype)
    hi = jnp.full(n, jnp.inf, dtype)
    if config.torque_rate_limit > 0:
        step = config.torque_rate_limit * dt
        lo, hi = last - step, last + step
        if before is not None:
            lo, hi = jnp.maximum(lo, before - step), jnp.minimum(hi, before + step)
            lo = jnp.minimum(lo, hi)
    if config.torque_limit is not None:
        lim = _torque_limits(config, n, dtype)
        lo, hi = jnp.maximum(lo, -lim), jnp.minimum(hi, lim)
        lo = jnp.minimum(lo, hi)
    if config.command_filter_hz > 0:
        g = command_filter_gain(config.command_filter_hz, dt)
        start = last if filter_last is None else filter_last
        lo, hi = (lo - (1 - g) * start) / g, (hi - (1 - g) * start) / g
    return lo, hi


def sensor_lag_used(config: "ControllerConfig") -> bool:
    """Whether the robust barrier bounds a stated sensor delay or filter (:func:`lag_size`)."""
    return (config.barrier == "robust" and config.force_source == "sensor"
            and (config.force_delay > 0 or config.force_filter_hz > 0))


def _sensor_filter_sections(config: "ControllerConfig") -> int:
    """The stated force filter's first-order sections (0: no filter)."""
    return config.force_filter_order if config.force_filter_hz > 0 else 0


def lag_size(config: "ControllerConfig") -> int:
    """The length of :attr:`ControllerState.lag_bound`: 2, and with a stated sensor delay or filter
    (robust barrier) the state of :func:`fccbf_jax.control.robust.sensor_lag_update` after them."""
    if not sensor_lag_used(config):
        return 2
    return 2 + sensor_lag_size(config.force_delay, _sensor_filter_sections(config))


class ControllerState(NamedTuple):
    """``observer``: the NDOB's state; ``lag_bound``: ``(2,)``, the robust
    barrier's bounds on the NDOB's lag, grown with ``K_hi`` and with the
    stiffness bound (N; 0 with a sensor or the paper's barrier); with a sensor
    whose delay or filter the controller is told (robust barrier), the bound
    of that lag in the second entry and its state after (:func:`lag_size`).
    ``last_force`` ``(3,)`` and ``last_tau`` ``(n,)``: the last finite
    measured force and returned torque, what a non-finite sample falls back to
    (:mod:`fccbf_jax.status`). ``contact``: ``(13,)``, the robust barrier's
    contact evidence (:data:`fccbf_jax.control.robust.CONTACT_FIELDS`: contact
    established by the force reading and where, the stiffness the
    measurements prove, whether they contradicted the belief; zeros with the
    paper's barrier). ``last_tau_ext`` ``(n,)``: the observer's contact-torque
    estimate of the last sample (zeros with a sensor), from which the robust
    barrier reconstructs the last sample's force
    (:func:`fccbf_jax.control.robust.observer_normal_force`). ``commands``
    ``(command_buffer(config), n)``: the last commands, oldest first: with a
    told measurement delay ``d`` the first ``d`` acted since the measured
    sample, the rest are on their way (the next one to act first)."""

    observer: ObserverState
    lag_bound: jax.Array
    last_force: jax.Array
    last_tau: jax.Array
    contact: jax.Array
    last_tau_ext: jax.Array
    commands: jax.Array


class ControlOutput(NamedTuple):
    """One step's result.

    ``tau`` (gamma) and ``tau_nominal`` (gamma_d): ``(n,)`` joint torques.
    ``force``: ``(3,)`` contact force the controller used (measured or
    estimated), base frame. ``tau_ext``: its joint torque. ``h``, ``h_dot``:
    barrier value (N) and rate. ``violation``: ``g^T tau_d - beta``
    (m/s^2; > 0 where the filter cut the nominal torque). ``active``: whether
    it did. ``jacobian_rcond``: pivot ratio of the Jacobian's LU (0 = singular).
    ``stiffness_bound``: the robust barrier's ``K_bar`` (N/m; the believed
    ``K`` with the paper's barrier). ``status``: ``int32`` bits of
    :mod:`fccbf_jax.status` (non-finite input and the torque held, singular
    Jacobian, filter active, inadmissible parameters, bad ``dt``, observer
    unstable or too slow for the believed contact).
    """

    tau: jax.Array
    tau_nominal: jax.Array
    force: jax.Array
    tau_ext: jax.Array
    h: jax.Array
    h_dot: jax.Array
    violation: jax.Array
    active: jax.Array
    jacobian_rcond: jax.Array
    stiffness_bound: jax.Array
    status: jax.Array


def _jacobian_solves(config: ControllerConfig, jac, jac_lu):
    """``v -> J^-1 v`` and ``v -> J^-T v``, damped near singularities if configured."""
    exact = lambda v: lu_solve(jac_lu, v)  # noqa: E731
    exact_t = lambda v: lu_solve_transpose(jac_lu, v)  # noqa: E731
    if config.singular_damping <= 0:
        return exact, exact_t
    w = jnp.clip(1.0 - lu_rcond(jac_lu) / config.singular_rcond, 0.0, 1.0)
    lam2 = (config.singular_damping * w) ** 2
    dls = cholesky_factor(mm(jac.T, jac) + lam2 * jnp.eye(jac.shape[-1], dtype=jac.dtype))
    damped = w > 0
    solve = lambda v: jnp.where(damped, cholesky_solve_factored(dls, mtv(jac, v)), exact(v))  # noqa: E731
    solve_t = lambda v: jnp.where(damped, mv(jac, cholesky_solve_factored(dls, v)), exact_t(v))  # noqa: E731
    return solve, solve_t


def _redundant_solves(config: ControllerConfig, jac, mass_solve):
    """``v -> Jbar v`` and ``tau -> Jbar^T tau`` for a ``(6, n > 6)`` Jacobian, and a conditioning indicator.

    ``Jbar = M^-1 J^T Lambda`` is the dynamically consistent inverse,
    ``Lambda = (J M^-1 J^T)^-1`` the task-space inertia: ``J Jbar = I``, so
    every use of ``J^-1`` in the square case keeps its meaning (the commanded
    task acceleration is met exactly; ``M Jbar = J^T Lambda``). The indicator
    is the ratio of the smallest to the largest diagonal entry of the Cholesky
    factor of ``J J^T`` (0 when ``J`` loses rank), in the role of the square
    case's LU pivot ratio. With ``singular_damping`` configured, ``Lambda``
    becomes ``(J M^-1 J^T + lambda^2 mu I)^-1`` near a singularity, ``mu`` the
    ratio of the traces of ``J M^-1 J^T`` and ``J J^T`` (``lambda`` keeps the
    square case's units).
    """
    minv_jt = jax.vmap(mass_solve, in_axes=1, out_axes=1)(jac.T)  # (n, 6)
    task_inv = mm(jac, minv_jt)  # J M^-1 J^T
    jjt = mm(jac, jac.T)
    diag = jnp.abs(jnp.diagonal(cholesky_factor(jjt).l))
    rcond = jnp.nan_to_num(jnp.min(diag) / jnp.max(diag))
    if config.singular_damping > 0:
        w = jnp.clip(1.0 - rcond / config.singular_rcond, 0.0, 1.0)
        mu = jnp.trace(task_inv) / jnp.trace(jjt)
        task_inv = task_inv + (config.singular_damping * w) ** 2 * mu * jnp.eye(6, dtype=jac.dtype)
    chol = cholesky_factor(task_inv)
    solve = lambda v: mv(minv_jt, cholesky_solve_factored(chol, v))  # noqa: E731
    solve_t = lambda tau: cholesky_solve_factored(chol, mtv(minv_jt, tau))  # noqa: E731
    return solve, solve_t, rcond


def controller_init(params: ControllerParams, config: ControllerConfig, ts: TaskState) -> ControllerState:
    """Initial state at the task state ``ts`` (the robot at rest or moving, out of contact)."""
    dtype = ts.pose.dtype
    bias = jnp.asarray(ts.bias, dtype)
    return ControllerState(observer=observer_init(params.observer, ts.qd),
                           lag_bound=(jnp.concatenate([jnp.zeros(2, dtype), sensor_lag_init(
                               jnp.asarray(ts.pose[:3], dtype), config.force_delay, _sensor_filter_sections(config))])
                               if sensor_lag_used(config) else jnp.zeros(2, dtype)),
                           last_force=jnp.zeros(3, dtype),
                           last_tau=jnp.where(jnp.all(jnp.isfinite(bias)), bias, 0.0),
                           contact=contact_init(dtype, ts.pose[:3]),
                           last_tau_ext=jnp.zeros_like(bias),
                           commands=jnp.broadcast_to(jnp.where(jnp.all(jnp.isfinite(bias)), bias, 0.0),
                                                     (command_buffer(config),) + bias.shape))


def _all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _params_status(params: ControllerParams, belief: EnvironmentBelief, config: ControllerConfig, dt) -> jax.Array:
    """``INADMISSIBLE_PARAMS`` and ``BAD_SAMPLE_TIME`` bits (the eager checks' ranges, in ``jit``)."""
    params, belief, dt = jax.lax.stop_gradient((params, belief, dt))
    bar, imp = params.barrier, params.impedance
    ok = (
        (bar.a > 0) & (bar.b > 0) & (bar.b * bar.b >= 4 * bar.a) & (bar.force_max > 0)
        & (bar.smoothing >= 0) & (bar.force_margin >= 0) & (bar.contact_force >= 0)
        & jnp.all(imp.mass > 0) & jnp.all(imp.damping > 0) & jnp.all(imp.stiffness > 0)
        & (belief.stiffness > 0)
        & _all_finite((bar, imp, belief))
    )
    if config.force_source == "observer":
        ok = ok & jnp.all(params.observer.gain > 0) & _all_finite(params.observer)
    if params.nullspace is not None:
        ns = params.nullspace
        ok = ok & jnp.all(ns.stiffness >= 0) & jnp.all(ns.damping >= 0) & _all_finite(ns)
    if config.barrier == "robust":
        ok = ok & (belief.stiffness_low > 0) & (belief.stiffness_high >= belief.stiffness_low) \
            & (belief.surface_offset >= 0) & (belief.law_exponent >= 1)
    dt_ok = jnp.isfinite(dt) & (dt > 0)
    return jnp.where(ok, 0, st.INADMISSIBLE_PARAMS) | jnp.where(dt_ok, 0, st.BAD_SAMPLE_TIME)


def _delay_status(params: ControllerParams, belief: EnvironmentBelief, config: ControllerConfig, dt) -> jax.Array:
    """``DELAY_UNTOLERATED``: the told actuation delay makes the impedance law's or the barrier's sampled
    loop unstable at these gains (:mod:`fccbf_jax.control.delay`; 0 without a told delay)."""
    if config.actuation_delay == 0:
        return jnp.int32(0)
    params, belief, dt = jax.lax.stop_gradient((params, belief, dt))
    imp, bar, d = params.impedance, params.barrier, config.actuation_delay
    k_env = belief.stiffness_high if config.barrier == "robust" else belief.stiffness
    beta = imp.damping / imp.mass
    ok = jnp.all(delay_tolerated(imp.stiffness / imp.mass, beta, dt, d))
    ok = ok & jnp.all(delay_tolerated((imp.stiffness[:3] + k_env) / imp.mass[:3], beta[:3], dt, d))
    if config.safety_filter:
        ok = ok & delay_tolerated(bar.a, bar.b, dt, d)
    return jnp.where(ok, 0, st.DELAY_UNTOLERATED)


def _observer_status(params: ControllerParams, belief: EnvironmentBelief, config: ControllerConfig,
                     ts: TaskState, mass_chol, dt) -> jax.Array:
    """``OBSERVER_UNSTABLE`` and ``OBSERVER_SLOW`` (see :mod:`fccbf_jax.status`); no gradient flows here."""
    sg = jax.lax.stop_gradient
    gain, jacobian, mass_chol, dt = sg((params.observer.gain, ts.jacobian, mass_chol, dt))
    mass_solve = lambda v: cholesky_solve_factored(mass_chol, v)  # noqa: E731
    # dt * max eig(Lambda M^-1) < 2  <=>  M - (dt / 2) Lambda is positive definite (two Schur complements
    # of [[M, R], [R, (2 / dt) I]] with R = Lambda^(1/2)): one 6x6 Cholesky instead of M^-1 and an eigvalsh
    half_dt = 0.5 * jnp.where(jnp.isfinite(dt), dt, 0.0)  # a non-finite dt is BAD_SAMPLE_TIME's, not this bit's
    stable = is_positive_definite(sg(ts.mass) - half_dt * jnp.diag(jnp.abs(gain)))
    u = mtv(jacobian[:3], sg(belief.normal))  # J^T n
    mu = mass_solve(u)
    uu = jnp.maximum(dot(u, u), jnp.finfo(gain.dtype).tiny)
    rho = dot(u, gain * mu) / uu  # observer rate along the contact
    k = sg(belief.stiffness_high if config.barrier == "robust" else belief.stiffness)
    omega2 = k * dot(u, mu)  # K n^T J M^-1 J^T n
    return (jnp.where(stable, 0, st.OBSERVER_UNSTABLE)
            | jnp.where(omega2 > rho * jnp.abs(rho), st.OBSERVER_SLOW, 0))


def _limited_filter(config: ControllerConfig, ts: TaskState, mass_solve, hs, tau_closed, tau_nominal, last, dt,
                    tau_ext, before=None, filter_last=None):
    """The filter with the told torque, rate and joint limits (:attr:`ControllerConfig.limits_in_filter`):
    the closed form's torque where it is inside :func:`command_box` (and the joint rows, :func:`joint_rows`),
    else the QP of the half-space, the box (and the joint rows) in the filter's metric; ``(tau, status
    bits)``."""
    n = tau_nominal.shape[0]
    dtype = tau_nominal.dtype
    lo, hi = command_box(config, last, dt, n, dtype, before, filter_last)
    inside = jnp.all((tau_closed >= lo) & (tau_closed <= hi))
    if joint_limits_told(config):
        a_lo, a_hi = joint_rows(config, ts, mass_solve, tau_ext)
        acc = mass_solve(tau_closed)
        inside = inside & jnp.all((acc >= a_lo) & (acc <= a_hi))

    def fast(_):
        return tau_closed, jnp.int32(0)

    def qp_rows(_):   # M^-1 (symmetric) formed here: the fast path needs one solve, not n
        minv = jax.vmap(mass_solve)(jnp.eye(n, dtype=dtype))
        sol = project_limits(tau_nominal, filter_metric(config.metric, ts, mass_solve), hs.normal, hs.offset,
                             lo, hi, minv, a_lo, a_hi)
        limited = jnp.any(sol.at_lower | sol.at_upper | sol.rows_lower | sol.rows_upper)
        bits = (jnp.where(limited, st.FILTER_LIMITED, 0) | jnp.where(sol.held, 0, st.LIMIT_UNHELD)
                | jnp.where(jnp.all(sol.rows_held), 0, st.JOINT_LIMIT_UNHELD)
                | jnp.where(sol.converged, 0, st.FILTER_INEXACT))
        return sol.u, bits.astype(jnp.int32)

    if joint_limits_told(config):
        return jax.lax.cond(inside, fast, qp_rows, None)

    def qp(_):
        sol = project_box_halfspace(tau_nominal, filter_metric(config.metric, ts, mass_solve), hs.normal,
                                    hs.offset, lo, hi)
        bits = (jnp.where(jnp.any(sol.at_lower | sol.at_upper), st.FILTER_LIMITED, 0)
                | jnp.where(sol.held, 0, st.LIMIT_UNHELD) | jnp.where(sol.converged, 0, st.FILTER_INEXACT))
        return sol.u, bits.astype(jnp.int32)

    return jax.lax.cond(inside, fast, qp, None)


def controller_step(
    params: ControllerParams,
    belief: EnvironmentBelief,
    config: ControllerConfig,
    state: ControllerState,
    ts: TaskState,
    ref: Reference,
    measured_force: jax.Array,
    dt,
    applied_torque: jax.Array | None = None,
) -> tuple[ControllerState, ControlOutput]:
    """One control sample: nominal impedance torque, FCCBF filter, observer update.

    ``measured_force``: ``(3,)`` contact force the robot applies on the
    environment, base frame (used when ``force_source == "sensor"``).
    ``belief``: what the controller assumes about the surface.
    ``dt``: sample time (s), for the observer.
    ``applied_torque``: ``(n,)`` the torque the robot reports it executes at the measured sample
    (N m, gravity included: Franka's ``tau_J_d`` plus the gravity torque the FCI adds), required with
    :attr:`ControllerConfig.reported_torque` and not used without it; a non-finite report is not taken
    (``NONFINITE_INPUT``).

    Never returns a silent NaN torque: a non-finite measured force is
    replaced by the last finite one, a torque that is not finite by the last
    finite torque, and ``out.status`` says so (:mod:`fccbf_jax.status`).
    """
    n_q = ts.jacobian.shape[-1]
    if ts.jacobian.shape[0] != 6 or n_q < 6:
        raise ValidationError(f"ts.jacobian: the controllers need a (6, n) task Jacobian with n >= 6 joints "
                              f"(a 6-D task), got shape {tuple(ts.jacobian.shape)}")
    if n_q > 6 and (params.nullspace is None or ts.q is None):
        raise ValidationError(f"params.nullspace and ts.q: a redundant arm (n = {n_q} > 6) needs null-space "
                              "posture gains (NullSpaceGains) and the joint position in its task state")
    ts_ok = _all_finite(ts)
    mass_chol = cholesky_factor(ts.mass)  # one factorisation serves the filter and the observer
    mass_solve = lambda v: cholesky_solve_factored(mass_chol, v)  # noqa: E731
    if n_q == 6:
        jac_lu = lu_factor(ts.jacobian)
        jac_solve, jac_solve_t = _jacobian_solves(config, ts.jacobian, jac_lu)
        jac_rcond = lu_rcond(jac_lu)
    else:
        jac_solve, jac_solve_t, jac_rcond = _redundant_solves(config, ts.jacobian, mass_solve)
    zeros3 = jnp.zeros(3, ts.pose.dtype)

    input_ok = ts_ok
    if config.force_source == "sensor":
        measured_force = jnp.asarray(measured_force, ts.pose.dtype)
        force_ok = jnp.all(jnp.isfinite(measured_force))
        input_ok = input_ok & force_ok
        force = jnp.where(force_ok, measured_force, state.last_force)
        f_ext = jnp.concatenate([force, zeros3])
        tau_ext = mtv(ts.jacobian, f_ext)
    else:
        tau_ext = observer_estimate(params.observer, state.observer, ts.qd)
        f_ext = jac_solve_t(tau_ext)
        force = f_ext[:3]

    ts_meas = ts     # the state as measured: the observer's (with the torque that acted then)
    d_meas = int(config.measurement_delay)
    # commands[old] acted at the measured sample (the buffer may keep one more for command_drops)
    commands = state.commands
    old = commands.shape[0] - (d_meas + int(config.actuation_delay))
    filter_last, applied_ok = None, True
    if config.reported_torque:   # the record of what acted at the measured sample becomes the robot's report
        if applied_torque is None:
            raise ValidationError(f"applied_torque: ControllerConfig(reported_torque=True) needs the torque the "
                                  f"robot reports it executes, ({n_q},) N m, at each step")
        applied = jnp.asarray(applied_torque, ts.pose.dtype)
        if applied.shape != (n_q,):
            raise ValidationError(f"applied_torque: expected shape ({n_q},) (N m, one per joint), got "
                                  f"{tuple(applied.shape)}")
        r = reported_index(config)
        applied_ok = jnp.all(jnp.isfinite(applied))
        report = jnp.where(applied_ok, applied, commands[r])
        commands = jnp.concatenate([commands[:r], report[None], commands[r + 1:]])   # (no scatter: C-translatable)
        filter_last = commands[r]
    if d_meas > 0:   # the rest of the step works on the state predicted to now
        ts = predict_task_state(ts, [commands[old + j] for j in range(d_meas)], tau_ext, mass_solve, dt)
    tau_nominal = impedance_torque(params.impedance, ref, ts, f_ext, tau_ext, jac_solve)
    if n_q > 6:  # no effect on the task acceleration, hence none on the barrier's constraint
        tau_nominal = tau_nominal + nullspace_torque(params.nullspace, ts, jac_solve_t)

    lag_bound, contact = state.lag_bound, state.contact
    if config.barrier == "robust":
        n = belief.normal
        force_normal, force_late, force_vec = dot(n, force), None, force
        if config.force_source == "observer":
            force_normal, lag_bound, force_late, force_vec = observer_normal_force(
                params.barrier, belief, ts, tau_ext, force_normal, lag_bound, params.observer.gain, jac_solve,
                jac_solve_t, mass_solve, dt, contact, state.last_tau_ext)
        elif sensor_lag_used(config):   # the reading is late and filtered: bound what the force can be above it
            order = _sensor_filter_sections(config)
            alpha = lowpass_pole(config.force_filter_hz, dt)
            e, rest = sensor_lag_update(belief, ts, lag_bound[2:], adapted_stiffness_high(belief, contact),
                                        config.force_delay, alpha, order)
            lag_bound = jnp.concatenate([jnp.stack([e, e]), rest])
        hs, k_bar, contact, contact_n = robust_constraint(params.barrier, belief, ts, force_normal, lag_bound[1],
                                                          tau_ext, mass_solve, contact, dt, force_late, force_vec,
                                                          state.last_tau)
    else:
        hs = fccbf_constraint(params.barrier, belief.surface, ts, tau_ext, mass_solve)
        k_bar, contact_n = belief.stiffness, belief.normal
    limit_bits = jnp.int32(0)
    if config.safety_filter:
        direction = projection_direction(config.metric, ts, contact_n, hs.normal, jac_solve)
        tau, violation = project_halfspace(
            tau_nominal, hs.normal, hs.offset, direction, params.barrier.smoothing
        )
        if limits_in_filter(config):
            rows_ext = tau_ext
            if config.force_source == "observer" and joint_limits_told(config):
                # the joint rows hold for the NDOB's estimate and for the contact torque its last update
                # measured: the estimate lags the contact by 1 / L, enough on the Panda's wrist to break a
                # velocity limit (docs/real_loop.md, "Joint limits inside the filter")
                late = observer_reconstruction(params.observer, tau_ext, state.last_tau_ext, ts_meas.mass, dt)
                rows_ext = (tau_ext, jnp.where(jnp.all(jnp.isfinite(late)), late, tau_ext))
            kept = commands.shape[0]
            drops = drops_in_box(config) and kept > 1
            tau, limit_bits = _limited_filter(config, ts, mass_solve, hs, tau, tau_nominal,
                                              commands[-1] if kept else tau_nominal, dt, rows_ext,
                                              commands[-2] if drops else None, filter_last)
    else:
        tau = tau_nominal
        violation = dot(hs.normal, tau_nominal) - hs.offset

    # a non-finite task state or torque: the last finite torque instead, zero if that is not finite either
    # (a state the caller built or carried across a fault): the torque returned is always finite
    tau_ok = ts_ok & jnp.all(jnp.isfinite(tau))
    held = jnp.where(jnp.all(jnp.isfinite(state.last_tau)), state.last_tau, 0.0)
    tau = jnp.where(tau_ok, tau, held)
    active = jnp.logical_and(config.safety_filter, violation > 0)
    status = (
        jnp.where(input_ok & applied_ok, 0, st.NONFINITE_INPUT)
        | jnp.where(tau_ok, 0, st.HOLD)
        | jnp.where(jac_rcond < config.rcond_min, st.SINGULAR_JACOBIAN, 0)
        | jnp.where(active, st.FILTER_ACTIVE, 0)
        | jnp.where(contact[CONTACT_VIOLATED] > 0.5, st.BELIEF_VIOLATED, 0)
        | _params_status(params, belief, config, dt)
        | _delay_status(params, belief, config, dt)
        | limit_bits
    )

    # the torque that acts on the arm this sample: the command of actuation_delay samples ago, as the
    # robot's interface leaves it (the command stage the controller is told)
    sent = tau
    if commands.shape[0] > 0:
        sent = command_stage(config, tau, commands[-1], dt, filter_last)
    # (with a told measurement delay d the observer's sample is d old: commands[old] is the torque that acted
    # then; with an actuation delay alone commands[old] is the one acting now)
    acting = commands[old] if (d_meas > 0 or config.actuation_delay > 0) else sent
    if commands.shape[0] > 0:
        commands = jnp.concatenate([commands[1:], sent[None]])
    if config.force_source == "observer":
        new_obs = observer_update(params.observer, state.observer, mass_solve, ts_meas.bias, ts_meas.qd, acting, dt)
        if config.observer_checks:
            status = status | _observer_status(params, belief, config, ts_meas, mass_chol, dt)
        # a non-finite sample does not enter the observer or the lag bounds
        new_obs, lag_bound = jax.tree_util.tree_map(lambda new, old: jnp.where(ts_ok, new, old),
                                                    (new_obs, lag_bound), (state.observer, state.lag_bound))
    else:  # the observer is not used: do not integrate it (its gain may not suit this dt)
        new_obs = state.observer
        lag_bound = jnp.where(ts_ok, lag_bound, state.lag_bound)
    out = ControlOutput(
        tau=tau,
        tau_nominal=tau_nominal,
        force=force,
        tau_ext=tau_ext,
        h=hs.h,
        h_dot=hs.h_dot,
        violation=violation,
        active=active,
        jacobian_rcond=jac_rcond,
        stiffness_bound=k_bar,
        status=status.astype(jnp.int32),
    )
    # nor into the contact evidence
    contact = jnp.where(input_ok & jnp.all(jnp.isfinite(contact)), contact, state.contact)
    last_ext = state.last_tau_ext
    if config.force_source == "observer":
        last_ext = jnp.where(ts_ok & jnp.all(jnp.isfinite(tau_ext)), tau_ext, state.last_tau_ext)
    new_state = ControllerState(observer=new_obs, lag_bound=lag_bound,
                                last_force=jnp.where(jnp.all(jnp.isfinite(force)), force, state.last_force),
                                last_tau=tau, contact=contact, last_tau_ext=last_ext, commands=commands)
    return new_state, out
