"""The plant interface of the closed loop, and the analytic plant.

:func:`fccbf_jax.sim.rollout.closed_loop` runs one controller against any
plant that offers (as a pytree, so that ``jit``/``vmap``/``grad`` pass through
it):

``dt``
    the control period (s); the controller samples the plant every ``dt`` and
    holds its torque over the sample.
``normal``
    ``(3,)`` the contact axis into the surface (the loop records the force
    along it).
``q_min``, ``q_max``
    ``(n,)`` joint limits (the loop's ``JOINT_LIMIT`` bit; ``-inf``/``inf``
    where a joint has none).
``init(q0, qd0) -> state``
    the plant's state (any pytree) at the start.
``joints(state) -> (q, qd)``
    the joint positions and velocities of a state.
``observe(state, orientation_frame) -> Observation``
    what the controller and the record need at the start of a sample: the
    task-space quantities (:class:`~fccbf_jax.control.task.TaskState`), the
    true contact force, and a ``context`` the plant passes to its own ``step``
    (work already done, e.g. the dynamics evaluated for the controller).
``step(state, observation, tau) -> state``
    the state one sample later with ``tau`` held.

and optionally ``read(observation, state)`` (what the force sensor reads, from
``observation.reading``, the true force plus the sensor's noise; default:
that raw reading) and ``hold(state)`` (the state with the joints at rest,
where a robot stops). :class:`~fccbf_jax.sim.loop.RobotLoop` wraps any plant
with a real robot's loop (delays, filters, limits, dropped commands).

:class:`AnalyticPlant` is a robot model of this library (DH or kinematic
tree) with a contact law; :class:`fccbf_jax.sim.mjx_plant.MjxPlant` is
MuJoCo MJX. A user's own simulator becomes a plant by offering the same six
members.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax

from ..control.task import TaskState, task_state_from_geometric
from ..environment import PlaneContact, contact_force
from ..linalg import cholesky_solve, mtv, mv
from ..struct import Struct

__all__ = ["Observation", "Plant", "AnalyticPlant", "INTEGRATORS"]

INTEGRATORS = ("euler", "rk4")


class Observation(NamedTuple):
    """What a plant reports at the start of a sample."""

    task: TaskState  # the controller's inputs (pose, velocity, J, Jdot qd, M, C qd + G)
    force: jax.Array  # (3,) true contact force, robot on environment, base frame (N)
    context: Any  # the plant's own, handed back to its step
    status: Any = 0  # the plant's own status bits (int32; fccbf_jax.status), OR-ed into the record's
    reading: Any = None  # set by the loop: the force sensor's raw reading (the true force plus its noise)
    applied: Any = None  # (n,) the torque the robot reports it executes (RobotLoop with reports_torque), or None


class Plant(Protocol):
    """The members a closed loop needs from a plant (module docstring)."""

    dt: jax.Array
    normal: jax.Array
    q_min: jax.Array
    q_max: jax.Array

    def init(self, q0: jax.Array, qd0: jax.Array) -> Any: ...

    def joints(self, state: Any) -> tuple[jax.Array, jax.Array]: ...

    def observe(self, state: Any, orientation_frame: jax.Array) -> Observation: ...

    def step(self, state: Any, observation: Observation, tau: jax.Array) -> Any: ...


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class AnalyticPlant(Struct):
    """A robot model of this library in contact with a surface.

    ``robot``: a :class:`~fccbf_jax.robots.dh.SerialArm` or
    :class:`~fccbf_jax.robots.tree.KinematicTree` (anything with
    ``dynamics(q, qd)``, ``n_joints``, ``q_min``, ``q_max``). ``contact``: the
    true surface (:class:`~fccbf_jax.environment.PlaneContact`). The plant is
    integrated with ``substeps`` steps of semi-implicit Euler per sample
    (default 1: the dynamics evaluated for the controller are reused, one
    evaluation per sample) or classical RK4 (``integrator="rk4"``).
    """

    robot: Any
    contact: PlaneContact
    dt: jax.Array
    integrator: str = dataclasses.field(default="euler", metadata=dict(static=True))
    substeps: int = dataclasses.field(default=1, metadata=dict(static=True))

    @property
    def normal(self):
        return self.contact.normal

    @property
    def q_min(self):
        return self.robot.q_min

    @property
    def q_max(self):
        return self.robot.q_max

    def init(self, q0, qd0):
        return (q0, qd0)

    def joints(self, state):
        return state

    def hold(self, state):
        q, qd = state
        return (q, qd * 0.0)

    def observe(self, state, orientation_frame) -> Observation:
        q, qd = state
        dyn = self.robot.dynamics(q, qd)
        ts = task_state_from_geometric(
            dyn.tool_pose, dyn.jacobian, dyn.jdot_qd, dyn.mass, dyn.bias, qd, orientation_frame, q
        )
        return Observation(task=ts, force=contact_force(self.contact, ts.pose[:3], ts.velocity[:3]), context=dyn)

    def acceleration(self, q, qd, tau, dyn=None):
        """``qdd`` of the arm under ``tau`` and the contact force (``dyn``: the
        dynamics at ``(q, qd)`` if already evaluated)."""
        if dyn is None:
            dyn = self.robot.dynamics(q, qd)
        f = contact_force(self.contact, dyn.tool_pose[:3, 3], mv(dyn.jacobian[:3], qd))
        tau_e = mtv(dyn.jacobian[:3], f)
        return cholesky_solve(dyn.mass, tau - dyn.bias - tau_e)

    def step(self, state, observation: Observation, tau):
        q, qd = state
        h = self.dt / self.substeps
        for i in range(self.substeps):
            dyn = observation.context if i == 0 else None
            if self.integrator == "euler":
                qdd = self.acceleration(q, qd, tau, dyn)
                qd = qd + h * qdd
                q = q + h * qd
            else:
                k1v, k1a = qd, self.acceleration(q, qd, tau, dyn)
                k2v, k2a = qd + 0.5 * h * k1a, self.acceleration(q + 0.5 * h * k1v, qd + 0.5 * h * k1a, tau)
                k3v, k3a = qd + 0.5 * h * k2a, self.acceleration(q + 0.5 * h * k2v, qd + 0.5 * h * k2a, tau)
                k4v, k4a = qd + h * k3a, self.acceleration(q + h * k3v, qd + h * k3a, tau)
                q = q + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
                qd = qd + h / 6 * (k1a + 2 * k2a + 2 * k3a + k4a)
        return (q, qd)
