"""Closed-loop rollouts on ``jax.lax.scan``: one loop for every plant.

:func:`closed_loop` runs the controller against any plant of the interface
in :mod:`fccbf_jax.sim.plant` (the analytic model here, MJX in
:mod:`fccbf_jax.sim.mjx_plant`, a user's own simulator). :func:`rollout` is
that loop on the analytic plant: a robot model (DH or kinematic tree) and a
contact law. The controller samples the plant every ``dt`` (1 kHz by default)
and holds its torque over the sample. The plant is integrated with
``substeps`` steps of semi-implicit Euler per sample (default 1: the
controller's dynamic quantities are reused by the plant, one dynamics
evaluation per step) or classical RK4 (``integrator="rk4"``).

``rollout`` is pure and not jitted: the caller jits it (``config``, ``steps``,
``substeps`` and ``integrator`` are static) and vmaps it, e.g. over the
plant's stiffness::

    run = jax.jit(fj.rollout, static_argnames=fj.STATIC_ARGNAMES)
    batch = jax.vmap(lambda k: run(robot, params, belief, plant.replace(stiffness=k), ref, q0, qd0,
                                   config=cfg, steps=3000))(stiffnesses)

Failures inside the compiled loop (of every plant) never pass silently as NaN. Each sample's
``status`` has the controller's bits (:mod:`fccbf_jax.status`: singular
Jacobian below ``config.rcond_min``, inadmissible parameters, bad ``dt``,
observer unstable or slow, filter active, ...) and the rollout's own:
``NONFINITE`` (state or torque not finite: from then on the state is frozen at
its last finite value and every later sample carries the bit) and
``JOINT_LIMIT`` (a joint outside ``[q_min, q_max]``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..control.belief import EnvironmentBelief
from ..control.controller import (
    ControllerConfig,
    ControllerParams,
    ControlOutput,
    controller_init,
    controller_step,
)
from ..control.impedance import Reference
from ..control.task import TaskState
from ..environment import PlaneContact
from ..linalg import cholesky_solve, dot, lu_factor, lu_solve_transpose, mm, mv
from .plant import INTEGRATORS, AnalyticPlant, Plant
from ..status import JOINT_LIMIT, NONFINITE, SINGULAR_JACOBIAN, STATUS_BITS
from ..validation import ValidationError, check_rollout_inputs

__all__ = ["Trajectory", "rollout", "rollout_jit", "closed_loop", "closed_loop_configs", "rollout_configs", "LoopCarry", "loop_init", "loop_step", "STATIC_ARGNAMES",
           "LOOP_STATIC_ARGNAMES", "STATUS_BITS",
           "NONFINITE", "SINGULAR_JACOBIAN", "JOINT_LIMIT", "INTEGRATORS"]

#: The arguments of :func:`rollout` that must be static under ``jax.jit``.
STATIC_ARGNAMES = ("config", "steps", "integrator", "substeps", "remat", "loop", "engine")
#: The arguments of :func:`closed_loop` that must be static under ``jax.jit``.
LOOP_STATIC_ARGNAMES = ("config", "steps", "remat")


class Trajectory(NamedTuple):
    """Time series of a rollout; leading axis = sample ``k`` at ``t = k dt``.

    Quantities are those at the start of the sample (the state the controller
    saw) and the torque it applied over the sample.
    """

    time: jax.Array  # (T,)
    q: jax.Array  # (T, n)
    qd: jax.Array  # (T, n)
    pose: jax.Array  # (T, 6) zeta
    force: jax.Array  # (T, 3) true contact force (robot on environment), base frame
    force_normal: jax.Array  # (T,) true force along the contact axis (N)
    force_used: jax.Array  # (T, 3) force the controller used (sensor or estimate)
    force_used_normal: jax.Array  # (T,)
    gamma: jax.Array  # (T, n) applied torque
    gamma_d: jax.Array  # (T, n) nominal (impedance) torque
    gamma_cartesian: jax.Array  # (T, 6) J^{-T} gamma ((J J^T)^{-1} J gamma for n > 6 joints)
    gamma_d_cartesian: jax.Array  # (T, 6) J^{-T} gamma_d
    h: jax.Array  # (T,) barrier value with the controller's model (N)
    active: jax.Array  # (T,) bool: the filter changed the torque
    stiffness_bound: jax.Array  # (T,) K_bar of the robust barrier (the believed K with the paper's)
    status: jax.Array  # (T,) int32 status bits
    applied: Any = None  # (T, n) the torque the plant reported it executed (a RobotLoop with reports_torque:
    #                     Franka's tau_J_d, what the controller was given), None where it reports none


def check_integration(integrator: str, substeps: int) -> None:
    """The integrator options of :func:`rollout` (and of ``batch_rollout``'s fused path), by name."""
    if integrator not in INTEGRATORS:
        raise ValidationError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if int(substeps) < 1:
        raise ValidationError(f"substeps must be >= 1, got {substeps}")


def rollout(
    robot,
    params: ControllerParams,
    belief: EnvironmentBelief,
    plant: PlaneContact,
    reference: Reference,
    q0: jax.Array,
    qd0: jax.Array,
    *,
    config: ControllerConfig,
    steps: int,
    dt=1e-3,
    integrator: str = "euler",
    substeps: int = 1,
    remat: bool = False,
    force_noise: jax.Array | None = None,
    schedule: ControllerParams | None = None,
    loop=None,
    loop_seed=0,
    engine: str = "auto",
) -> Trajectory:
    """Simulate ``steps`` control samples from ``(q0, qd0)`` on the analytic plant.

    ``plant`` is the true environment; ``belief`` is what the controller
    believes about it (:mod:`fccbf_jax.control.belief`). The loop is
    :func:`closed_loop` with an :class:`~fccbf_jax.sim.plant.AnalyticPlant`
    of ``robot`` and ``plant``. Nothing here is jitted; see the module docstring.
    ``remat=True`` wraps the scan body in ``jax.checkpoint``: reverse-mode
    gradients then store only the carry per step and recompute the rest.
    ``force_noise``: optional ``(steps, 3)`` base-frame error (N) added to the
    force sensor's reading each sample (what a ``"sensor"`` controller sees;
    the recorded ``force`` stays the true one; an ``"observer"`` controller
    does not read the sensor).
    ``schedule``: optional time-varying gains, a :class:`ControllerParams`
    whose every leaf has a leading axis of length ``steps``; sample ``k``
    uses ``schedule[k]`` instead of ``params`` (which still sets the
    controller's initial state and is what the eager checks see; the
    schedule's samples are checked in ``jit`` by the ``INADMISSIBLE_PARAMS``
    bit).
    ``loop``: a :class:`~fccbf_jax.sim.loop.LoopSpec` (static): the robot's loop between the controller
    and the arm (delays, filters, limits, dropped commands; default the ideal loop); ``loop_seed`` draws
    its dropped commands.

    ``engine`` (:mod:`fccbf_jax.sim.engine`; static): ``"auto"`` (default) runs the loop as generated C
    where that runs (the CPU with a C compiler, the ideal loop, no ``schedule``, no limits' QP;
    :func:`~fccbf_jax.sim.batch.fused_rollout`: the same numbers to rounding, its first call builds the C
    loop, later ones run about twenty times as fast as XLA's on the sec. V rollout: docs/library.md), else XLA's ``lax.scan`` loop; ``"fused"`` and
    ``"vmap"`` (XLA's loop) ask for one. :func:`~fccbf_jax.sim.engine.choose_engine` says which runs and
    why; the ``fccbf_jax`` logger says it at INFO. ``remat`` has no effect on the fused loop.
    """
    check_integration(integrator, substeps)
    q0, qd0 = joint_arrays(q0, qd0)
    check_rollout_inputs(robot, params, belief, plant, reference, q0, qd0, dt, config)
    from .engine import choose_engine, log_choice

    name, why = choose_engine(engine, loop=loop, schedule=schedule, config=config)
    log_choice(name, why, "rollout")
    if name == "fused":
        from .batch import fused_rollout

        return fused_rollout(robot, params, belief, plant, reference, q0, qd0, config=config, steps=steps, dt=dt,
                             integrator=integrator, substeps=substeps, force_noise=force_noise)
    # one dtype for the loop's state: the state's and the parameters' promoted together
    # (a float32 state with float64 gains runs in float64)
    dtype = jnp.result_type(q0, qd0, params.barrier.a, float)
    analytic = AnalyticPlant(robot=robot, contact=plant, dt=jnp.asarray(dt, dtype), integrator=integrator,
                             substeps=int(substeps))
    return closed_loop(with_loop(analytic, loop, loop_seed, reference), params, belief, reference,
                       jnp.asarray(q0, dtype), jnp.asarray(qd0, dtype), config=config, steps=steps, remat=remat,
                       force_noise=force_noise, schedule=schedule)


def rollout_configs(robot, params, belief: EnvironmentBelief, plant: PlaneContact, reference: Reference, q0, qd0, *,
                    configs: tuple, steps: int, dt=1e-3, integrator: str = "euler", substeps: int = 1, loop=None,
                    loop_seed=0) -> Trajectory:
    """:func:`rollout` of several controllers (``configs[i]`` with gains ``params[i]``) on the same
    analytic plant, as one program (:func:`closed_loop_configs`): what ``fccbf-jax reproduce`` compiles.
    The arguments as :func:`rollout`'s (``configs`` and ``steps`` static); the leaves of the returned
    :class:`Trajectory` have a leading axis of ``len(configs)``. Jitted with ``robot`` and ``dt`` closed
    over (constants: XLA folds the arm's fixed geometry away), it compiles in less than half the time."""
    check_integration(integrator, substeps)
    q0, qd0 = joint_arrays(q0, qd0)
    configs, params = tuple(configs), tuple(params)
    if not configs or len(params) != len(configs):
        raise ValidationError(f"params: one ControllerParams per config, got {len(params)} for {len(configs)} configs")
    for p, c in zip(params, configs):
        check_rollout_inputs(robot, p, belief, plant, reference, q0, qd0, dt, c)
    dtype = jnp.result_type(q0, qd0, *[p.barrier.a for p in params], float)
    analytic = AnalyticPlant(robot=robot, contact=plant, dt=jnp.asarray(dt, dtype), integrator=integrator,
                             substeps=int(substeps))
    return closed_loop_configs(with_loop(analytic, loop, loop_seed, reference), params, belief, reference,
                               jnp.asarray(q0, dtype), jnp.asarray(qd0, dtype), configs=configs, steps=steps)


#: :func:`rollout` compiled, with its static arguments (:data:`STATIC_ARGNAMES`) already chosen: call it as
#: ``rollout`` (``config``, ``steps`` and the rest by keyword); one program per distinct static value, cached.
rollout_jit = jax.jit(rollout, static_argnames=STATIC_ARGNAMES)


def with_loop(plant, loop, seed, reference):
    """``plant`` behind the robot's loop ``loop`` (a :class:`~fccbf_jax.sim.loop.LoopSpec`; None or the
    ideal loop: ``plant`` itself)."""
    if loop is None or loop.is_ideal:
        return plant
    from .loop import RobotLoop

    return RobotLoop(inner=plant, seed=jnp.asarray(seed, jnp.int32), frame=reference.orientation_frame, spec=loop)


def joint_arrays(q0, qd0):
    """``(q0, qd0)`` as arrays (lists and tuples too), or an error that names them."""
    try:  # lists and tuples too
        return jnp.asarray(q0), jnp.asarray(qd0)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"q0, qd0: expected arrays of joint values, got {exc}") from None


def closed_loop(
    plant: Plant,
    params: ControllerParams,
    belief: EnvironmentBelief,
    reference: Reference,
    q0: jax.Array,
    qd0: jax.Array,
    *,
    config: ControllerConfig,
    steps: int,
    remat: bool = False,
    force_noise: jax.Array | None = None,
    schedule: ControllerParams | None = None,
) -> Trajectory:
    """The controller against any :class:`~fccbf_jax.sim.plant.Plant` for ``steps`` samples.

    One loop for every plant (the analytic model, MJX, a user's own): each
    sample the plant is observed, the controller computes the torque from the
    task-space quantities and the sensed force (the true one plus
    ``force_noise[k]``), the plant steps with the torque held, and the status
    and NaN guard of the module docstring apply. ``remat``, ``force_noise``
    and ``schedule`` as in :func:`rollout`; the arguments are checked by the
    plant's wrapper (:func:`rollout`, :func:`~fccbf_jax.sim.mjx_plant.mjx_rollout`),
    only the loop's own here. ``config``, ``steps`` and ``remat`` are static
    under ``jit``.
    """
    if int(steps) < 1:
        raise ValidationError(f"steps must be >= 1, got steps={steps}")
    if force_noise is not None and tuple(jnp.shape(force_noise)) != (int(steps), 3):
        raise ValidationError(f"force_noise: expected shape {(int(steps), 3)}, got {tuple(jnp.shape(force_noise))}")
    if schedule is not None:
        if jax.tree_util.tree_structure(schedule) != jax.tree_util.tree_structure(params):
            raise ValidationError("schedule: expected a ControllerParams with the same fields as params")
        for (path, leaf), base in zip(jax.tree_util.tree_leaves_with_path(schedule), jax.tree_util.tree_leaves(params),
                                      strict=True):
            want = (int(steps),) + tuple(jnp.shape(base))
            if tuple(jnp.shape(leaf)) != want:
                raise ValidationError(f"schedule{jax.tree_util.keystr(path)}: expected shape {want} "
                                      f"(steps x the gain's shape), got {tuple(jnp.shape(leaf))}")

    carry0 = loop_init(plant, params, config, reference, q0, qd0)

    def body(carry, xs):
        k, noise, gains = xs
        return loop_step(plant, params if gains is None else gains, belief, config, reference, carry, k, noise)

    noise = None if force_noise is None else jnp.asarray(force_noise, jnp.result_type(q0, float))
    xs = (jnp.arange(int(steps)), noise, schedule)
    _, traj = jax.lax.scan(jax.checkpoint(body) if remat else body, carry0, xs)
    return traj


def closed_loop_configs(
    plant: Plant,
    params,
    belief: EnvironmentBelief,
    reference: Reference,
    q0: jax.Array,
    qd0: jax.Array,
    *,
    configs: tuple,
    steps: int,
) -> Trajectory:
    """Several controllers, each on its own copy of one plant, as one program: :func:`closed_loop` of each
    ``configs[i]`` with gains ``params[i]``, from the same ``(q0, qd0)``, believing ``belief``.

    The plant's code (its dynamics, contact and record) is traced once and runs on every controller's copy
    at once (``jax.vmap`` over the copies); each controller is traced once, on its own copy. A program of
    all the controllers a scenario compares then compiles in about the time of one or two rollouts
    (``fccbf-jax reproduce``), and every copy's numbers are those of its own :func:`closed_loop`
    (``tests/test_rollout.py::test_simulate_takes_a_scenario_whole``: equal bit for bit). ``configs`` and ``steps`` are static. Returns a
    :class:`Trajectory` whose leaves have a leading axis of ``len(configs)``.
    """
    configs = tuple(configs)
    params = tuple(params)
    if not configs or len(params) != len(configs):
        raise ValidationError(f"params: one ControllerParams per config, got {len(params)} for {len(configs)} configs")
    if int(steps) < 1:
        raise ValidationError(f"steps must be >= 1, got steps={steps}")
    state0 = plant.init(q0, qd0)
    task0 = plant.observe(state0, reference.orientation_frame).task       # loop_init's, traced once
    ctrl0 = tuple(controller_init(p, c, task0) for p, c in zip(params, configs))
    lanes = len(configs)
    states0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (lanes,) + jnp.shape(x)), state0)
    lane = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa: E731

    def body(carry, k):
        states, ctrls, failed = carry
        ref, obs, sensed = jax.vmap(lambda s: _sense(plant, reference, s, k, None))(states)
        steps_ = [_control(plant, p, belief, c, ctrl, lane(ref, i), lane(obs, i), sensed[i])
                  for i, (p, c, ctrl) in enumerate(zip(params, configs, ctrls))]
        outs = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[o for _, o in steps_])
        ok = jnp.stack([_controller_finite(c) for c, _ in steps_])
        states_next, failed_next, records = jax.vmap(
            lambda s, f, o, out, fin: _advance(plant, s, f, o, out, fin, k))(states, failed, obs, outs, ok)
        ctrls_next = tuple(_keep(failed_next[i], c, old) for i, ((c, _), old) in enumerate(zip(steps_, ctrls)))
        return (states_next, ctrls_next, failed_next), records

    _, traj = jax.lax.scan(body, (states0, ctrl0, jnp.zeros((lanes,), bool)), jnp.arange(int(steps)))
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, 1), traj)


class LoopCarry(NamedTuple):
    """What the closed loop carries from one sample to the next."""

    plant: Any  # the plant's state
    controller: Any  # the controller's state (fccbf_jax.control.controller.ControllerState)
    failed: jax.Array  # () bool: a state or torque was not finite (the state is frozen since)


def loop_init(plant: Plant, params: ControllerParams, config: ControllerConfig, reference: Reference, q0, qd0
              ) -> LoopCarry:
    """The carry of :func:`loop_step` at ``(q0, qd0)``: the plant's state and the controller's."""
    state0 = plant.init(q0, qd0)
    ctrl0 = controller_init(params, config, plant.observe(state0, reference.orientation_frame).task)
    return LoopCarry(state0, ctrl0, jnp.asarray(False))


def loop_step(plant: Plant, params: ControllerParams, belief: EnvironmentBelief, config: ControllerConfig,
              reference: Reference, carry: LoopCarry, k, noise=None) -> tuple[LoopCarry, Trajectory]:
    """One sample of the closed loop: the body of :func:`closed_loop`'s scan, for loops of one's own.

    ``k``: the sample's index (its record's time is ``k dt``); ``noise``: the
    force sensor's error this sample, or ``None``. Returns the next carry and
    the sample's record (a :class:`Trajectory` without the time axis). Pure:
    :func:`fccbf_jax.jaxc.fused.fused_scan` runs it in one GPU kernel.
    """
    state, ctrl, failed = carry
    ref, obs, sensed = _sense(plant, reference, state, k, noise)
    ctrl_next, out = _control(plant, params, belief, config, ctrl, ref, obs, sensed)
    state_next, failed_next, record = _advance(plant, state, failed, obs, out, _controller_finite(ctrl_next), k)
    return LoopCarry(state_next, _keep(failed_next, ctrl_next, ctrl), failed_next), record


# loop_step in its parts, so that several controllers can share one plant's code (closed_loop_configs):
# what the plant reports, the controller, and the plant's step with the NaN guard and the record.

def _sense(plant, reference, state, k, noise):
    """The sample's reference (a sliding one moves), the plant's observation and the force the controller
    is given (the true one, plus ``noise``, through the plant's sensor where it has one)."""
    obs = plant.observe(state, reference.orientation_frame)
    raw = obs.force if noise is None else obs.force + noise
    obs = obs._replace(reading=raw)
    sensed = plant.read(obs, state) if hasattr(plant, "read") else raw
    return reference.at(k * plant.dt), obs, sensed


def _control(plant, params, belief, config, ctrl, reference, obs, sensed):
    if config.reported_torque and obs.applied is None:
        raise ValidationError("config.reported_torque: this plant reports no executed torque (a RobotLoop whose "
                              "LoopSpec has reports_torque=True does, e.g. the franka loop)")
    return controller_step(params, belief, config, ctrl, obs.task, reference, sensed, plant.dt,
                           obs.applied if config.reported_torque else None)


def _controller_finite(ctrl):
    return jnp.all(jnp.isfinite(ctrl.observer.z)) & jnp.all(jnp.isfinite(ctrl.lag_bound))


def _keep(failed, new, old):
    """``new`` where nothing failed, else ``old`` (the state frozen at its last finite value)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(failed, b, a), new, old)


def _advance(plant, state, failed, obs, out: ControlOutput, controller_finite, k):
    """The plant's step under ``out.tau``, the NaN guard and the sample's status and record."""
    q, qd = plant.joints(state)
    state_next = plant.step(state, obs, out.tau)
    q_next, qd_next = plant.joints(state_next)
    finite = (
        jnp.all(jnp.isfinite(q_next))
        & jnp.all(jnp.isfinite(qd_next))
        & jnp.all(jnp.isfinite(out.tau))
        & controller_finite
    )
    failed_next = failed | ~finite
    status = (
        jnp.where(failed_next, NONFINITE, 0)
        | out.status
        | obs.status
        | jnp.where(jnp.any((q < plant.q_min) | (q > plant.q_max)), JOINT_LIMIT, 0)
    ).astype(jnp.int32)
    record = _record(k, q, qd, obs.task, obs.force, out, plant.normal, status, plant.dt)._replace(applied=obs.applied)
    return _keep(failed_next, state_next, state), failed_next, record


def _record(k, q, qd, ts: TaskState, force, out: ControlOutput, n, status, dt):
    if ts.jacobian.shape[-1] == 6:
        jac_lu = lu_factor(ts.jacobian)
        cartesian = lambda tau: lu_solve_transpose(jac_lu, tau)  # noqa: E731
    else:  # redundant: the least-squares wrench (J J^T)^-1 J tau
        jjt = mm(ts.jacobian, ts.jacobian.T)
        cartesian = lambda tau: cholesky_solve(jjt, mv(ts.jacobian, tau))  # noqa: E731
    return Trajectory(
        time=k * dt,
        q=q,
        qd=qd,
        pose=ts.pose,
        force=force,
        force_normal=dot(n, force),
        force_used=out.force,
        force_used_normal=dot(n, out.force),
        gamma=out.tau,
        gamma_d=out.tau_nominal,
        gamma_cartesian=cartesian(out.tau),
        gamma_d_cartesian=cartesian(out.tau_nominal),
        h=out.h,
        active=out.active,
        stiffness_bound=out.stiffness_bound,
        status=status,
    )

