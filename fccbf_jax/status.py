"""Status bits of one control sample and of a rollout.

Every :class:`~fccbf_jax.control.controller.ControlOutput` carries ``status``, an
``int32`` OR of the bits below, computed inside ``jit`` (nothing is printed or
raised there); a rollout's ``Trajectory.status`` adds its own bits
(``NONFINITE``, ``JOINT_LIMIT``). Test a bit with ``status & fj.status.HOLD``,
name them with :func:`describe_status`.

What the controller does when a bit is set:

``NONFINITE_INPUT``
    the task state (pose, velocity, Jacobian, mass, bias, ``qd``) or, with a
    force sensor, the measured force has a NaN or inf. A non-finite measured
    force is replaced by the last finite one (zero before the first); a
    non-finite task state gives the ``HOLD`` torque. The observer and the lag
    bounds are not updated from a non-finite sample.
``HOLD``
    this sample's torque was not finite (a non-finite task state, or
    parameters that make the arithmetic fail): ``tau`` is the last finite
    torque the controller returned (before the first: the gravity/bias torque
    of the initial state; zero wherever the held torque is not finite itself, so
    the torque returned is always finite). It is a defined
    answer for one sample, not a recovery: stop the robot if it persists.
``SINGULAR_JACOBIAN``
    the LU pivot ratio of ``J`` is below ``ControllerConfig.rcond_min``.
``FILTER_ACTIVE``
    the FCCBF QP changed the nominal torque (``ControlOutput.active``).
``INADMISSIBLE_PARAMS``
    a gain or the belief is outside the range that the eager checks of
    :mod:`fccbf_jax.validation` accept (``a, b > 0`` with real roots,
    ``b^2 >= 4a``; ``F_max > 0``; positive impedance and observer gains;
    ``smoothing, force_margin >= 0``; ``0 < K_lo <= K_hi``, offset ``>= 0``,
    law exponent ``>= 1``; all finite). The controller still runs these
    values; its force limit is not guaranteed.
``BAD_SAMPLE_TIME``
    ``dt`` is not a finite positive number (``dt = 0`` freezes the observer).
``OBSERVER_UNSTABLE``
    (observer with ``ControllerConfig.observer_checks``, the default) ``dt * max eig(Lambda M^-1) >= 2``: explicit Euler of the
    NDOB diverges at this gain and sample time. (Computed without eigenvalues: the bit is set when
    ``M - (dt/2) Lambda`` is not positive definite, an equivalent condition.)
``OBSERVER_SLOW``
    (observer with ``observer_checks``) the contact's natural frequency with the believed
    stiffness (``K_hi`` with the robust barrier),
    ``omega_c = sqrt(K n^T J M^-1 J^T n)``, exceeds the observer's rate along
    the contact, ``rho = u^T Lambda M^-1 u / u^T u`` with ``u = J^T n``. The
    estimate then lags the force by more than the contact's own time scale
    and the paper's barrier, which predicts the acceleration from the lagging
    estimate, brakes against a force that is not there: on the Puma 560 with
    the paper's ``Lambda`` (``rho`` about 59 1/s) the NDOB-FCSCC reaches
    49.96 N of 50 at 1e5 N/m (``omega_c`` 66 1/s), 30.3 N at 1e6 and 4.3 N at
    1e7 in 3 s, safe but short of the target. Raise ``Lambda`` (within
    ``OBSERVER_UNSTABLE``) or use a force sensor on such surfaces.

``BELIEF_VIOLATED``
    (robust barrier) the measurements contradicted what the controller was
    told, from that sample on (sticky): the stiffness they prove (the secant
    from the point where the force reading established contact) exceeds
    ``K_hi``, contact was established where no stated surface can be
    (``s_hat + delta < 0``), or the reading is below what the softest stated
    surface gives at the smallest stated penetration. The barrier keeps
    working from the measurements (its stiffness bound raised to what they
    prove, its geometry from the contact point); the interval, offset or
    normal the controller was told should be revisited.

``DELAY_UNTOLERATED``
    the actuation delay the controller is told (``ControllerConfig.actuation_delay``)
    makes the impedance law's or the barrier's sampled loop unstable at these
    gains, or would with the gains 25 % higher (a gain margin;
    :mod:`fccbf_jax.control.delay`: a linear model of each axis, the surface
    stiffness the force feedback adds included; ``docs/real_loop.md``
    compares it with rollouts): lower the gains or the delay. The observer's
    own loop is outside the model.

``FILTER_LIMITED``
    (``ControllerConfig.limits_in_filter`` with a told torque, rate or joint limit) the filter's QP held
    a told torque or rate limit, or a joint limit's barrier, with equality: the torque is what the robot
    can do, not what the closed form asked (:func:`fccbf_jax.control.controller.command_box`,
    :func:`fccbf_jax.control.controller.joint_rows`).
``LIMIT_UNHELD``
    the barrier's half-space could not hold inside the told torque and rate limits: the torque holds
    it as nearly as the limits let it, and the force limit is not guaranteed this sample (lower the
    gains, or move more slowly).
``JOINT_LIMIT_UNHELD``
    a told joint position or velocity limit's barrier could not hold inside the told torque and rate
    limits (the joint moves too fast toward its limit to be stopped in time): it gave way, the torque
    and rate limits held. The force barrier gives way before a joint limit does (``LIMIT_UNHELD``).
``FILTER_INEXACT``
    the filter's QP search stopped before it proved its answer optimal (its step cap, or rounding on
    a very ill-conditioned metric): the torque satisfies every row but may not be the closest one.

The loop's bits (a :class:`~fccbf_jax.sim.loop.RobotLoop` plant reports them,
from the sample after): ``TORQUE_CLIPPED`` (the robot clipped the command to
its torque or rate limit), ``COMMAND_DROPPED`` (a command was lost: the last
torque was held), ``LOOP_STOPPED`` (too many lost in a row: the robot stopped
and holds the arm; sticky), ``JOINT_REFLEX`` (a joint left its position range or
exceeded its velocity limit, where the loop has them: the robot's reflex stopped it, as Franka's
``joint_position_limits_violation`` and ``joint_velocity_violation`` do; ``LOOP_STOPPED`` from then on).

The rollout's own bits: ``NONFINITE`` (the simulated state or torque stopped
being finite; the state is frozen at its last finite value and every later
sample carries the bit) and ``JOINT_LIMIT`` (a joint outside its range).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "NONFINITE",
    "SINGULAR_JACOBIAN",
    "JOINT_LIMIT",
    "NONFINITE_INPUT",
    "HOLD",
    "FILTER_ACTIVE",
    "INADMISSIBLE_PARAMS",
    "BAD_SAMPLE_TIME",
    "OBSERVER_UNSTABLE",
    "OBSERVER_SLOW",
    "BELIEF_VIOLATED",
    "TORQUE_CLIPPED",
    "COMMAND_DROPPED",
    "LOOP_STOPPED",
    "DELAY_UNTOLERATED",
    "FILTER_LIMITED",
    "LIMIT_UNHELD",
    "FILTER_INEXACT",
    "JOINT_LIMIT_UNHELD",
    "JOINT_REFLEX",
    "STATUS_BITS",
    "WARNING_BITS",
    "describe_status",
]

NONFINITE = 1
SINGULAR_JACOBIAN = 2
JOINT_LIMIT = 4
NONFINITE_INPUT = 8
HOLD = 16
FILTER_ACTIVE = 32
INADMISSIBLE_PARAMS = 64
BAD_SAMPLE_TIME = 128
OBSERVER_UNSTABLE = 256
OBSERVER_SLOW = 512
BELIEF_VIOLATED = 1024
TORQUE_CLIPPED = 2048
COMMAND_DROPPED = 4096
LOOP_STOPPED = 8192
DELAY_UNTOLERATED = 16384
FILTER_LIMITED = 32768
LIMIT_UNHELD = 65536
FILTER_INEXACT = 131072
JOINT_LIMIT_UNHELD = 262144
JOINT_REFLEX = 524288

STATUS_BITS = {
    "NONFINITE": NONFINITE,
    "SINGULAR_JACOBIAN": SINGULAR_JACOBIAN,
    "JOINT_LIMIT": JOINT_LIMIT,
    "NONFINITE_INPUT": NONFINITE_INPUT,
    "HOLD": HOLD,
    "FILTER_ACTIVE": FILTER_ACTIVE,
    "INADMISSIBLE_PARAMS": INADMISSIBLE_PARAMS,
    "BAD_SAMPLE_TIME": BAD_SAMPLE_TIME,
    "OBSERVER_UNSTABLE": OBSERVER_UNSTABLE,
    "OBSERVER_SLOW": OBSERVER_SLOW,
    "BELIEF_VIOLATED": BELIEF_VIOLATED,
    "TORQUE_CLIPPED": TORQUE_CLIPPED,
    "COMMAND_DROPPED": COMMAND_DROPPED,
    "LOOP_STOPPED": LOOP_STOPPED,
    "DELAY_UNTOLERATED": DELAY_UNTOLERATED,
    "FILTER_LIMITED": FILTER_LIMITED,
    "LIMIT_UNHELD": LIMIT_UNHELD,
    "FILTER_INEXACT": FILTER_INEXACT,
    "JOINT_LIMIT_UNHELD": JOINT_LIMIT_UNHELD,
    "JOINT_REFLEX": JOINT_REFLEX,
}

#: Every bit except ``FILTER_ACTIVE`` and ``FILTER_LIMITED`` (normal operation).
WARNING_BITS = sum(v for k, v in STATUS_BITS.items() if k not in ("FILTER_ACTIVE", "FILTER_LIMITED"))


def describe_status(status) -> list[str]:
    """Names of the bits set in ``status`` (an int or an array, OR-reduced)."""
    bits = int(np.bitwise_or.reduce(np.asarray(status, dtype=np.int64).ravel())) if np.ndim(status) else int(status)
    return [name for name, bit in STATUS_BITS.items() if bits & bit]
