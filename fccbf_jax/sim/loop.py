"""A robot's loop between the controller and the arm: delays, filters, limits, dropped commands, friction.

Every figure of an ideal loop assumes that the torque computed at a sample acts at once, that the force
and the joint state are read without lag, and that any torque is available. :class:`RobotLoop` wraps any
plant of the closed loop (:mod:`fccbf_jax.sim.plant`: the analytic one, MJX, a user's) with what a
torque-controlled arm's interface does instead, as described by a :class:`LoopSpec`:

* ``command_filter_hz``: a first-order low-pass on the command before it is sent (libfranka's
  ``Robot::control(..., cutoff_frequency)``, on by default there), in libfranka's form
  ``y = g x + (1 - g) y_last``, ``g = dt / (dt + 1 / (2 pi f_c))``;
* ``actuation_delay`` (samples): the command computed at sample ``k`` acts from sample ``k + d``; until
  the first command arrives the robot holds the arm (gravity and bias torque at the start);
* ``measurement_delay`` (samples): the joint state the controller reads is ``d`` samples old (the task
  quantities of that sample: pose, velocity, Jacobian, mass matrix, bias);
* ``force_delay`` (samples) and ``force_filter_hz`` (a first-order low-pass, or ``force_filter_order = 2``
  cascaded sections) on the force reading, after the sensor's noise; ``force_quantum`` (N) rounds it;
* ``velocity_filter_hz`` (first order) and ``velocity_quantum`` (rad/s) on the joint velocity read
  (the task velocity is recomputed from it; the bias torque is the plant's, at the true velocity);
* ``torque_limit`` (N m, one per joint) and ``torque_rate_limit`` (N m/s) clip what the robot executes
  (``TORQUE_CLIPPED`` when they had to), ``first_command_zero``: the first sample executes the hold torque;
* ``drop_rate``: each command is lost with this probability (the last executed torque is held;
  ``COMMAND_DROPPED``); after ``max_drops`` in a row the robot stops (``LOOP_STOPPED``, sticky: the arm is
  held where it is, as a robot's brakes do);
* ``reports_torque``: each observation carries the torque the robot executes at that sample
  (``Observation.applied``; Franka's ``tau_J_d``, of the same, possibly late, sample as the joint state; with
  no actuation delay the one it executed last), and the command's low-pass starts from it, as libfranka's
  does (else from its own last output); the controller is told it
  (:attr:`fccbf_jax.control.controller.ControllerConfig.reported_torque`);
* ``viscous_friction`` (N m s/rad) and ``coulomb_friction`` (N m, smoothed over 1 mrad/s) per joint act
  against the joint velocity, unknown to the controller;
* ``joint_limits`` and ``joint_velocity_limit`` (rad/s, one value or one per joint): the joint limits the
  robot has (its model's position range, these velocities), which the controller is told and its filter
  keeps (:attr:`fccbf_jax.control.controller.ControllerConfig.joint_position_limits`); the robot's reflex
  stops it where a joint is outside them at a sample (``JOINT_REFLEX``, then ``LOOP_STOPPED``, sticky:
  Franka's ``joint_position_limits_violation`` and ``joint_velocity_violation``).

Presets (:data:`LOOP_PRESETS`): ``ideal`` (today's loop) and ``franka`` (Franka Emika's FCI, the numbers of
its published documents, each with its source in ``docs/real_loop.md``). A spec is static (hashable):
it defines the compiled program. ``RobotLoop(plant, seed, frame, spec)`` is a plant itself; ``seed`` (an
int array, one per run in a batch) draws the dropped commands, ``frame`` is the reference's orientation
frame (the task state's coordinates).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..control.controller import command_filter_gain, lowpass_pole
from ..linalg import mv
from ..status import COMMAND_DROPPED, JOINT_REFLEX, LOOP_STOPPED, TORQUE_CLIPPED
from ..struct import Struct
from ..validation import ValidationError, check_integer, check_number
from .plant import Observation

__all__ = ["LoopSpec", "RobotLoop", "LoopState", "LOOP_PRESETS", "loop_preset", "as_loop"]


def _vec(x, n, name):
    """A per-joint value from a number or a tuple of ``n`` numbers."""
    arr = np.broadcast_to(np.asarray(x, float), (n,)) if np.ndim(x) == 0 else np.asarray(x, float)
    if arr.shape != (n,):
        raise ValidationError(f"{name}: expected one value or one per joint ({n}), got {np.shape(x)}")
    return arr


@dataclasses.dataclass(frozen=True)
class LoopSpec:
    """What the robot's loop does between the controller and the arm (module docstring). Hashable."""

    actuation_delay: int = 0
    command_filter_hz: float = 0.0
    measurement_delay: int = 0
    force_delay: int = 0
    force_filter_hz: float = 0.0
    force_filter_order: int = 1
    velocity_filter_hz: float = 0.0
    torque_limit: Any = None              # N m: None (none), one value, or a tuple per joint
    torque_rate_limit: float = float("inf")   # N m/s
    drop_rate: float = 0.0
    max_drops: int = 20
    viscous_friction: Any = 0.0           # N m s/rad
    coulomb_friction: Any = 0.0           # N m
    force_quantum: float = 0.0            # N
    velocity_quantum: float = 0.0         # rad/s
    first_command_zero: bool = False
    joint_limits: bool = False            # the arm's joint position range: told to the controller, the reflex
    joint_velocity_limit: Any = None      # rad/s: None (none), one value, or a tuple per joint
    reports_torque: bool = False          # each observation carries the executed torque (tau_J_d)
    name: str = "custom"

    def __post_init__(self):
        check_integer("--actuation-delay (samples)", self.actuation_delay, 0, 50)
        check_integer("--measurement-delay (samples)", self.measurement_delay, 0, 50)
        check_integer("--force-delay (samples)", self.force_delay, 0, 50)
        check_integer("force_filter_order", self.force_filter_order, 1, 2)
        check_integer("max_drops", self.max_drops, 1, 10**6)
        check_number("--force-filter-hz", self.force_filter_hz, 0.0, 1e5)
        check_number("--command-filter-hz", self.command_filter_hz, 0.0, 1e5)
        check_number("--velocity-filter-hz", self.velocity_filter_hz, 0.0, 1e5)
        check_number("--torque-rate-limit (N m/s)", self.torque_rate_limit, 0.0, strict=True, inf_ok=True)
        check_number("--drop-rate", self.drop_rate, 0.0, 0.999)
        check_number("force_quantum (N)", self.force_quantum, 0.0)
        check_number("velocity_quantum (rad/s)", self.velocity_quantum, 0.0)
        for flag, v in (("--torque-limit (N m)", self.torque_limit), ("viscous friction (N m s/rad)",
                                                                     self.viscous_friction),
                        ("coulomb friction (N m)", self.coulomb_friction)):
            if v is None:
                continue
            arr = np.asarray(v, float)
            if arr.ndim > 1 or not np.all(np.isfinite(arr) | (arr == np.inf)) or np.any(arr < 0) or np.any(np.isnan(arr)):
                raise ValidationError(f"{flag}: expected one number >= 0 or one per joint, got {v!r}")
        if self.torque_limit is not None and np.any(np.asarray(self.torque_limit, float) <= 0):
            raise ValidationError(f"--torque-limit (N m): accepted range is > 0, got {self.torque_limit!r}")
        if self.joint_velocity_limit is not None and (np.ndim(self.joint_velocity_limit) > 1 or np.any(np.isnan(
                np.asarray(self.joint_velocity_limit, float))) or np.any(np.asarray(self.joint_velocity_limit, float) <= 0)):
            raise ValidationError(f"--joint-velocity-limit (rad/s): expected one number > 0 or one per joint, got "
                                  f"{self.joint_velocity_limit!r}")
        for flag in ("joint_limits", "first_command_zero", "reports_torque"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise ValidationError(f"{flag}: expected true or false, got {getattr(self, flag)!r}")
        for name in ("torque_limit", "viscous_friction", "coulomb_friction", "joint_velocity_limit"):   # hashable
            v = getattr(self, name)
            if v is not None and np.ndim(v) == 1:
                object.__setattr__(self, name, tuple(float(x) for x in v))

    @property
    def is_ideal(self) -> bool:
        return self == LoopSpec(name=self.name)

    def torque_limits(self, n: int) -> np.ndarray:
        """Per-joint torque limits (N m; ``inf`` where there are none)."""
        return np.full(n, np.inf) if self.torque_limit is None else _vec(self.torque_limit, n, "--torque-limit")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        """One line: what this loop does (``ideal`` where it does nothing)."""
        if self.is_ideal:
            return "the ideal loop (every command acts at once, every signal read without lag, no limits)"
        parts = []
        for label, v in (("actuation delay", self.actuation_delay), ("joint-state delay", self.measurement_delay),
                         ("force delay", self.force_delay)):
            if v:
                parts.append(f"{label} {v} sample{'s' * (v > 1)}")
        if self.command_filter_hz:
            parts.append(f"command low-pass {self.command_filter_hz:g} Hz")
        if self.force_filter_hz:
            parts.append(f"force low-pass {self.force_filter_hz:g} Hz (order {self.force_filter_order})")
        if self.velocity_filter_hz:
            parts.append(f"joint-velocity low-pass {self.velocity_filter_hz:g} Hz")
        if self.torque_limit is not None:
            lim = np.unique(np.asarray(self.torque_limit, float))
            parts.append("torque limits " + "/".join(f"{x:g}" for x in lim) + " N m")
        if np.isfinite(self.torque_rate_limit):
            parts.append(f"torque-rate limit {self.torque_rate_limit:g} N m/s")
        if self.drop_rate:
            parts.append(f"{self.drop_rate:g} of commands lost ({self.max_drops} in a row stop the robot)")
        if np.any(np.asarray(self.viscous_friction, float) > 0) or np.any(np.asarray(self.coulomb_friction, float) > 0):
            parts.append(f"friction {np.max(self.viscous_friction):g} N m s/rad viscous, "
                         f"{np.max(self.coulomb_friction):g} N m Coulomb")
        if self.force_quantum or self.velocity_quantum:
            parts.append(f"quantisation {self.force_quantum:g} N, {self.velocity_quantum:g} rad/s")
        if self.first_command_zero:
            parts.append("the first command zero")
        if self.joint_limits or self.joint_velocity_limit is not None:
            what = ["joint position limits"] if self.joint_limits else []
            if self.joint_velocity_limit is not None:
                lim = np.unique(np.asarray(self.joint_velocity_limit, float))
                what.append("joint velocity limits " + "/".join(f"{x:g}" for x in lim) + " rad/s")
            parts.append(" and ".join(what) + " (told to the filter; beyond them the robot's reflex stops it)")
        if self.reports_torque:
            parts.append("the executed torque reported with each state (tau_J_d)")
        return f"the {self.name} loop: " + ", ".join(parts)

    def replace(self, **changes) -> "LoopSpec":
        return dataclasses.replace(self, **changes)


#: Franka Emika's FCI (torque control at 1 kHz), from its published documents and libfranka's sources
#: (``docs/real_loop.md`` gives each source): one sample of actuation delay; libfranka's default 100 Hz
#: low-pass on the commanded torque (``kDefaultCutoffFrequency``: libfranka filters the command, not the
#: measured signals); torque limits 87 N m (joints 1-4) and 12 N m (5-7); torque-rate limit 1000 N m/s
#: (``kMaxTorqueRate``); a lost packet holds the last torque, 20 in a row stop the robot (the issue's
#: reading of the FCI documents); the first command is zero; the joint position limits of the arm's model
#: and joint velocity limits 2.175 rad/s (joints 1-4) and 2.61 rad/s (5-7), both told to the filter (the
#: FCI stops the motion where they are broken); the robot state's ``tau_J_d``, the torque the robot
#: executes, from which libfranka's low-pass and rate limit start (``reports_torque``).
FRANKA = LoopSpec(actuation_delay=1, command_filter_hz=100.0,
                  torque_limit=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0), torque_rate_limit=1000.0,
                  drop_rate=1e-3, max_drops=20, first_command_zero=True, joint_limits=True,
                  joint_velocity_limit=(2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61), reports_torque=True,
                  name="franka")
LOOP_PRESETS = {"ideal": LoopSpec(name="ideal"), "franka": FRANKA}


def as_loop(value, name: str = "loop"):
    """``value`` as a :class:`LoopSpec` or None (the ideal loop): a spec, its ``to_dict()`` (a saved spec),
    or None; anything else is refused."""
    if isinstance(value, dict):
        value = dict(value)
        if "torque_rate_limit" in value and value["torque_rate_limit"] is None:   # JSON has no infinity: a saved
            value["torque_rate_limit"] = float("inf")                            # spec writes "no limit" as null
        value = LoopSpec(**value)
    if value is not None and not isinstance(value, LoopSpec):
        raise ValidationError(f"{name}: expected a LoopSpec (fccbf_jax.sim.loop) or None, got {type(value).__name__}")
    return None if value is None or value.is_ideal else value


def loop_preset(name: str, n_joints: int | None = None) -> LoopSpec:
    """A preset by name; ``franka``'s per-joint torque limits need 7 joints (on another arm its 87 N m
    applies to every joint but the last three, 12 N m)."""
    if name not in LOOP_PRESETS:
        raise ValidationError(f"--loop: accepted values are {tuple(LOOP_PRESETS)}, got {name!r}")
    spec = LOOP_PRESETS[name]
    if name == "franka" and n_joints is not None and n_joints != 7:
        spec = spec.replace(torque_limit=tuple([87.0] * (n_joints - 3) + [12.0] * 3),
                            joint_velocity_limit=tuple([2.175] * (n_joints - 3) + [2.61] * 3))
    return spec


class LoopState(NamedTuple):
    """The wrapped plant's state and the loop's own."""

    inner: Any
    commands: jax.Array        # (actuation_delay, n): commands on their way, oldest first
    command_filter: jax.Array  # (n,): the command low-pass's last output
    applied: jax.Array         # (n,): the torque the robot executed in the last sample
    observations: Any          # the TaskStates of the last measurement_delay samples (stacked), oldest first
    reports: Any               # (measurement_delay, n) their reported torques (reports_torque), or None
    forces: jax.Array          # (force_delay, 3): readings on their way, oldest first
    force_filter: jax.Array    # (order, 3): the force low-pass's sections
    velocity_filter: jax.Array  # (n,)
    drops: jax.Array           # () int32: commands lost in a row
    flags: jax.Array           # () int32: the loop's status bits to report at the next observation
    k: jax.Array               # () int32: the sample


def _quantize(x, q):
    return x if q <= 0 else q * jnp.round(x / q)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RobotLoop(Struct):
    """``inner`` (any plant) behind the loop ``spec`` (module docstring); ``seed``: the drops' seed."""

    inner: Any
    seed: jax.Array
    frame: jax.Array            # the reference's orientation frame (the task state's coordinates)
    spec: LoopSpec = dataclasses.field(default=LoopSpec(), metadata=dict(static=True))

    # -- the plant interface -----------------------------------------------------------------------
    @property
    def dt(self):
        return self.inner.dt

    @property
    def normal(self):
        return self.inner.normal

    @property
    def q_min(self):
        return self.inner.q_min

    @property
    def q_max(self):
        return self.inner.q_max

    def joints(self, state: LoopState):
        return self.inner.joints(state.inner)

    def init(self, q0, qd0) -> LoopState:
        s = self.spec
        inner = self.inner.init(q0, qd0)
        dtype = jnp.result_type(q0, float)
        obs = self.inner.observe(inner, self.frame)
        hold = jnp.asarray(obs.task.bias, dtype)       # what the robot applies before the first command
        stack = lambda x, d: jnp.broadcast_to(x, (d,) + jnp.shape(x))  # noqa: E731
        queue = reports = None
        if s.measurement_delay > 0:        # before the first sample: the start, as often as the delay
            queue = jax.tree_util.tree_map(lambda x: stack(jnp.asarray(x), s.measurement_delay), obs.task)
            if s.reports_torque:
                reports = stack(hold, s.measurement_delay)
        return LoopState(
            inner=inner,
            commands=stack(hold, s.actuation_delay),
            command_filter=hold,
            applied=hold,
            observations=queue,
            reports=reports,
            forces=jnp.zeros((s.force_delay, 3), dtype),
            force_filter=jnp.zeros((s.force_filter_order, 3), dtype),
            velocity_filter=jnp.asarray(qd0, dtype),
            drops=jnp.int32(0),
            flags=jnp.int32(0),
            k=jnp.int32(0),
        )

    def observe(self, state: LoopState, orientation_frame) -> Observation:
        s = self.spec
        true = self.inner.observe(state.inner, orientation_frame)
        ts = true.task
        a = lowpass_pole(s.velocity_filter_hz, self.dt)
        qd_f = a * state.velocity_filter + (1.0 - a) * ts.qd if s.velocity_filter_hz > 0 else ts.qd
        qd_read = _quantize(qd_f, s.velocity_quantum)
        now = ts._replace(qd=qd_read, velocity=mv(ts.jacobian, qd_read)) if (
            s.velocity_filter_hz > 0 or s.velocity_quantum > 0) else ts
        queue, reports, applied, decided = state.observations, state.reports, None, None
        if s.reports_torque:     # what the robot executes now (decided before the command now computed acts)
            if s.actuation_delay > 0:
                decided = self._execute(state, ts.bias)      # step executes this, not a second evaluation
                applied = decided[0]
            else:
                applied = state.applied
        push = lambda q, x: jnp.concatenate([q[1:], x[None]])  # noqa: E731
        if s.measurement_delay > 0:
            visible = jax.tree_util.tree_map(lambda x: x[0], queue)
            queue = jax.tree_util.tree_map(push, queue, now)
            if s.reports_torque:
                applied, reports = reports[0], push(reports, applied)
        else:
            visible = now
        context = (true.context, true.task, qd_f, queue, reports, applied, decided)
        status = state.flags | getattr(true, "status", 0)
        return Observation(task=visible, force=true.force, context=context, status=status, applied=applied)

    def _read(self, state: LoopState, raw):
        """The force reading after the delay, the filter and the quantum, and the new pipeline states."""
        s = self.spec
        forces, filt = state.forces, state.force_filter
        if s.force_delay > 0:
            delayed, forces = forces[0], jnp.concatenate([forces[1:], raw[None]])
            delayed = jnp.where(state.k < s.force_delay, jnp.zeros_like(raw), delayed)   # nothing read yet
        else:
            delayed = raw
        out = delayed
        if s.force_filter_hz > 0:
            a = lowpass_pole(s.force_filter_hz, self.dt)
            sections = []
            for i in range(s.force_filter_order):
                y = a * filt[i] + (1.0 - a) * out
                sections.append(y)
                out = y
            filt = jnp.stack(sections)
        return _quantize(out, s.force_quantum), forces, filt

    def read(self, observation: Observation, state: LoopState):
        """What the force sensor reads this sample (``observation.reading``: the true force plus noise)."""
        return self._read(state, observation.reading)[0]

    def _reflex(self, state: LoopState):
        """Whether a joint is outside the loop's joint limits now (the true joint state): the position
        range of the arm (``joint_limits``) or ``joint_velocity_limit``."""
        s = self.spec
        out = jnp.zeros((), bool)
        if not s.joint_limits and s.joint_velocity_limit is None:
            return out
        q, qd = self.inner.joints(state.inner)
        if s.joint_limits:
            out = out | jnp.any(q < self.inner.q_min) | jnp.any(q > self.inner.q_max)
        if s.joint_velocity_limit is not None:
            v = jnp.asarray(_vec(s.joint_velocity_limit, jnp.shape(qd)[0], "--joint-velocity-limit"), qd.dtype)
            out = out | jnp.any(jnp.abs(qd) > v)
        return out

    def _execute(self, state: LoopState, bias, arriving=None):
        """What the robot executes this sample: ``arriving`` (default: the command on its way that arrives
        now), the first command zero (the hold torque ``bias``), the last executed torque held where it is
        lost, the robot's torque and rate limits, the hold torque where it has stopped; ``(executed,
        dropped, drops, stopped, reflex, was_clipped)``. With an actuation delay it depends on the state
        alone, so that :meth:`observe` reports it (``reports_torque``) and :meth:`step` executes it."""
        s = self.spec
        dtype = jnp.result_type(state.applied)
        if arriving is None:
            arriving = state.commands[0]
        hold = jnp.asarray(bias, dtype)
        if s.first_command_zero:
            arriving = jnp.where(state.k == 0, hold, arriving)
        # dropped: the last executed torque is held
        dropped = jnp.zeros((), bool)
        if s.drop_rate > 0:
            u = jax.random.uniform(jax.random.fold_in(jax.random.key(self.seed), state.k), (), dtype)
            dropped = u < s.drop_rate
        drops = jnp.where(dropped, state.drops + 1, 0).astype(jnp.int32)
        reflex = self._reflex(state)
        stopped = ((state.flags & LOOP_STOPPED) != 0) | (drops >= s.max_drops) | reflex
        executed = jnp.where(dropped, state.applied, arriving)
        # the robot's limits
        n = jnp.shape(arriving)[0]
        limit = jnp.asarray(s.torque_limits(n), dtype)
        clipped = jnp.clip(executed, -limit, limit)
        if np.isfinite(s.torque_rate_limit):
            step_max = s.torque_rate_limit * self.dt
            clipped = jnp.clip(clipped, state.applied - step_max, state.applied + step_max)
        was_clipped = jnp.any(jnp.abs(clipped - executed) > 1e-9 * (1.0 + jnp.abs(executed)))
        executed = jnp.where(stopped, hold, clipped)
        return executed, dropped, drops, stopped, reflex, was_clipped

    def step(self, state: LoopState, observation: Observation, tau) -> LoopState:
        s = self.spec
        inner_ctx, true_task, qd_f, queue, reports, reported, decided = observation.context
        dtype = jnp.result_type(tau)
        _, forces, filt = self._read(state, observation.reading)
        # the client's low-pass on the command (from the torque the robot reports where it does, as
        # libfranka's from tau_J_d; else from its own last output), then the command on its way, or the one
        # arriving now
        sent = tau
        if s.command_filter_hz > 0:
            g = command_filter_gain(s.command_filter_hz, self.dt)
            sent = g * tau + (1.0 - g) * (reported if s.reports_torque else state.command_filter)
        if s.actuation_delay > 0:
            arriving, commands = state.commands[0], jnp.concatenate([state.commands[1:], sent[None]])
        else:
            arriving, commands = sent, state.commands
        if decided is None:
            decided = self._execute(state, true_task.bias, arriving)
        executed, dropped, drops, stopped, reflex, was_clipped = decided
        n = jnp.shape(tau)[0]
        # friction the controller does not know
        applied = executed
        visc = _vec(s.viscous_friction, n, "viscous friction")
        coul = _vec(s.coulomb_friction, n, "coulomb friction")
        qd = true_task.qd
        if np.any(visc > 0) or np.any(coul > 0):
            applied = applied - jnp.asarray(visc, dtype) * qd - jnp.asarray(coul, dtype) * jnp.tanh(qd / 1e-3)
        inner = self.inner.step(state.inner, Observation(task=true_task, force=observation.force,
                                                         context=inner_ctx), applied)
        if hasattr(self.inner, "hold"):
            inner = jax.tree_util.tree_map(lambda held, moved: jnp.where(stopped, held, moved),
                                           self.inner.hold(state.inner), inner)
        flags = (jnp.where(was_clipped, TORQUE_CLIPPED, 0) | jnp.where(dropped, COMMAND_DROPPED, 0)
                 | jnp.where(stopped, LOOP_STOPPED, 0) | jnp.where(reflex, JOINT_REFLEX, 0)).astype(jnp.int32)
        return LoopState(inner=inner, commands=commands, command_filter=sent, applied=executed, observations=queue,
                         reports=reports, forces=forces,
                         force_filter=filt, velocity_filter=qd_f, drops=drops, flags=flags, k=state.k + 1)
