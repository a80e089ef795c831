"""The robot's loop (fccbf_jax.sim.loop): every wrapper on a case with a known answer, and the
sensorless controller told its actuation delay staying stable (issue 28).

The wrappers are driven around a probe plant that records the torque it is given and reports a
scripted force and joint velocity, so each answer is exact: a delay shifts the torque record by exactly
``d`` samples, a first-order low-pass's step response is ``1 - a^(k+1)``, a clipped torque is the limit,
20 drops in a row stop the run with ``LOOP_STOPPED``.
"""

from __future__ import annotations

import dataclasses

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.control.task import TaskState
from fccbf_jax.sim.loop import FRANKA, LoopSpec, RobotLoop, loop_preset
from fccbf_jax.sim.plant import Observation
from fccbf_jax.status import COMMAND_DROPPED, LOOP_STOPPED, NONFINITE, TORQUE_CLIPPED
from fccbf_jax.validation import ValidationError
from conftest import needs_erd

N = 3
DT = 1e-3



@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Probe:
    """A plant that keeps the torque it was given and reports the force ``[0, 0, k >= 5]`` and the joint
    velocity ``[1, 0, 0] (k >= 5)`` at sample ``k``; bias torque ``[0.5, 0.5, 0.5]``."""

    dt: float = DT

    normal = property(lambda self: jnp.array([0.0, 0.0, 1.0]))
    q_min = property(lambda self: -jnp.ones(N))
    q_max = property(lambda self: jnp.ones(N))

    def init(self, q0, qd0):
        return (jnp.int32(0), jnp.zeros(N))

    def joints(self, state):    # the first joint at 0.1 k rad (its velocity, 1 rad/s from k = 5, is the scripted one)
        k, _ = state
        return jnp.array([0.1, 0.0, 0.0]) * k, jnp.array([1.0, 0.0, 0.0]) * (k >= 5)

    def observe(self, state, frame):
        k, _ = state
        on = (k >= 5).astype(float)
        qd = jnp.array([1.0, 0.0, 0.0]) * on
        task = TaskState(pose=jnp.zeros(6), velocity=jnp.zeros(6), jacobian=jnp.eye(6, N), jdot_qd=jnp.zeros(6),
                         mass=jnp.eye(N), bias=jnp.full(N, 0.5), qd=qd)
        return Observation(task=task, force=jnp.array([0.0, 0.0, 1.0]) * on, context=None)

    def step(self, state, obs, tau):
        return (state[0] + 1, tau)


def drive(spec: LoopSpec, commands, seed=0):
    """Run the loop ``spec`` around the probe with the controller's ``commands`` (K, N); returns the torque
    the probe received, the velocity and force read, and the status bits, one row per sample."""
    plant = RobotLoop(Probe(), jnp.int32(seed), jnp.eye(3), spec)

    def body(state, tau):
        obs = plant.observe(state, jnp.eye(3))
        obs = obs._replace(reading=obs.force)
        read = plant.read(obs, state)
        new = plant.step(state, obs, tau)
        return new, (new.inner[1], obs.task.qd, read, obs.status)

    _, out = jax.lax.scan(body, plant.init(jnp.zeros(N), jnp.zeros(N)), jnp.asarray(commands, float))
    return [np.asarray(x) for x in out]


COMMANDS = np.arange(1.0, 41.0)[:, None] * np.array([1.0, -2.0, 0.5])   # 40 distinct samples


@pytest.mark.parametrize("d", [1, 2, 5])
def test_an_actuation_delay_shifts_the_torque_record_by_exactly_d_samples(d):
    applied, *_ = drive(LoopSpec(actuation_delay=d), COMMANDS)
    np.testing.assert_array_equal(applied[d:], COMMANDS[:-d])
    np.testing.assert_array_equal(applied[:d], np.full((d, N), 0.5))      # the hold torque until then
    ideal, *_ = drive(LoopSpec(), COMMANDS)
    np.testing.assert_array_equal(ideal, COMMANDS)


def test_the_first_command_is_the_hold_torque_when_the_robot_asks_for_it():
    applied, *_ = drive(LoopSpec(first_command_zero=True), COMMANDS)
    np.testing.assert_array_equal(applied[0], np.full(N, 0.5))
    np.testing.assert_array_equal(applied[1:], COMMANDS[1:])


@pytest.mark.parametrize("hz", [10.0, 100.0])
def test_the_force_and_velocity_filters_give_the_first_order_step_response(hz):
    a = np.exp(-2 * np.pi * hz * DT)
    _, qd, force, _ = drive(LoopSpec(force_filter_hz=hz, velocity_filter_hz=hz), COMMANDS)
    k = np.arange(40) - 5
    expect = np.where(k >= 0, 1.0 - a ** (k + 1), 0.0)      # the step arrives at sample 5
    np.testing.assert_allclose(force[:, 2], expect, atol=1e-12)
    np.testing.assert_allclose(qd[:, 0], expect, atol=1e-12)
    # second order: two equal sections, y_k = 1 - a^(k+1) - (k+1)(1-a) a^(k+1)
    _, _, force2, _ = drive(LoopSpec(force_filter_hz=hz, force_filter_order=2), COMMANDS)
    expect2 = np.where(k >= 0, 1.0 - a ** (k + 1) - (k + 1) * (1 - a) * a ** (k + 1), 0.0)
    np.testing.assert_allclose(force2[:, 2], expect2, atol=1e-12)


def test_the_command_filter_is_libfrankas_low_pass_before_the_delay():
    """libfranka's ``lowpassFilter``: ``y = g x + (1 - g) y_last``, ``g = dt / (dt + 1 / (2 pi f_c))``, from
    the hold torque; with one sample of delay the robot executes the filtered command one sample later."""
    g = DT / (DT + 1.0 / (2 * np.pi * 100.0))
    y, expect = np.full(N, 0.5), []
    for tau in COMMANDS:
        y = g * tau + (1 - g) * y
        expect.append(y)
    applied, *_ = drive(LoopSpec(command_filter_hz=100.0), COMMANDS)
    np.testing.assert_allclose(applied, np.array(expect), rtol=0, atol=1e-12)
    late, *_ = drive(LoopSpec(command_filter_hz=100.0, actuation_delay=1), COMMANDS)
    np.testing.assert_allclose(late[1:], np.array(expect)[:-1], rtol=0, atol=1e-12)


def test_a_force_delay_and_a_quantum():
    _, _, force, _ = drive(LoopSpec(force_delay=3), COMMANDS)
    np.testing.assert_array_equal(force[:, 2], (np.arange(40) >= 8).astype(float))
    spec = LoopSpec(force_filter_hz=100.0, force_quantum=0.25)
    _, _, fq, _ = drive(spec, COMMANDS)
    _, _, ff, _ = drive(spec.replace(force_quantum=0.0), COMMANDS)
    np.testing.assert_array_equal(fq[:, 2], 0.25 * np.round(ff[:, 2] / 0.25))


def test_torque_and_rate_limits_clip_what_the_robot_executes_and_say_so():
    applied, _, _, status = drive(LoopSpec(torque_limit=(10.0, 30.0, 1e3)), COMMANDS)
    np.testing.assert_array_equal(applied, np.clip(COMMANDS, -np.array([10.0, 30.0, 1e3]),
                                                   np.array([10.0, 30.0, 1e3])))
    clipped = np.any(np.abs(COMMANDS) > [10.0, 30.0, 1e3], axis=1)
    # the bit of sample k's clipping is reported with the next observation
    np.testing.assert_array_equal((status[1:] & TORQUE_CLIPPED) != 0, clipped[:-1])
    rate = 1500.0   # N m/s: 1.5 N m a sample, against steps of 1, 2 and 0.5
    applied, *_ = drive(LoopSpec(torque_rate_limit=rate), COMMANDS)
    expect, last = [], np.full(N, 0.5)
    for tau in COMMANDS:
        last = np.clip(tau, last - rate * DT, last + rate * DT)
        expect.append(last)
    np.testing.assert_allclose(applied, np.array(expect), rtol=0, atol=1e-12)
    assert np.all(np.abs(np.diff(applied, axis=0)) <= rate * DT + 1e-12)


def test_dropped_commands_hold_the_last_torque_and_twenty_in_a_row_stop_the_robot():
    spec = LoopSpec(drop_rate=0.6, max_drops=3)
    applied, _, _, status = drive(spec, COMMANDS, seed=4)
    dropped = (status[1:] & COMMAND_DROPPED) != 0
    assert dropped.any() and not dropped.all()
    # LOOP_STOPPED from the sample that completes max_drops in a row, sticky, with the hold torque
    run, first = 0, None
    for k, dk in enumerate(dropped):
        run = run + 1 if dk else 0
        if run >= spec.max_drops and first is None:
            first = k
    assert first is not None and dropped[:first].any()
    for k in np.flatnonzero(dropped[:first]):   # before it, a lost command holds the last executed torque
        np.testing.assert_array_equal(applied[k], applied[k - 1] if k else np.full(N, 0.5))
    stopped = (status[1:] & LOOP_STOPPED) != 0
    assert not stopped[:first].any() and stopped[first:].all()
    np.testing.assert_array_equal(applied[first:], np.full((len(applied) - first, N), 0.5))
    # the robot's own number: 20 in a row (the drops' draws are the seed's: reproducible)
    _, _, _, s2 = drive(LoopSpec(drop_rate=0.99), COMMANDS, seed=1)
    drops = (s2[1:] & COMMAND_DROPPED) != 0
    runs = np.convolve(drops.astype(int), np.ones(20, int), "valid")
    assert (runs == 20).any() and ((s2[1:] & LOOP_STOPPED) != 0)[np.argmax(runs == 20) + 19:].all()
    assert np.array_equal(s2, drive(LoopSpec(drop_rate=0.99), COMMANDS, seed=1)[3])


@pytest.mark.parametrize("d_act, d_meas", [(1, 0), (0, 0), (2, 2)])
def test_the_reported_torque_is_what_the_robot_executes_and_the_low_pass_starts_from_it(d_act, d_meas):
    """``reports_torque`` (Franka's ``tau_J_d``): each observation carries the torque the probe receives in
    that sample (with no actuation delay the one it received last; with a joint-state delay that of the
    sample the state is of), a lost command included, and libfranka's low-pass filters the next command
    against it, not against its own last output."""
    spec = LoopSpec(actuation_delay=d_act, measurement_delay=d_meas, command_filter_hz=100.0, drop_rate=0.3,
                    reports_torque=True)
    plant = RobotLoop(Probe(), jnp.int32(2), jnp.eye(3), spec)

    def body(state, tau):
        obs = plant.observe(state, jnp.eye(3))
        new = plant.step(state, obs._replace(reading=obs.force), tau)
        return new, (new.inner[1], obs.applied, obs.status)

    _, (received, reported, status) = jax.lax.scan(body, plant.init(jnp.zeros(N), jnp.zeros(N)),
                                                   jnp.asarray(COMMANDS))
    received, reported = np.asarray(received), np.asarray(reported)
    assert np.sum(np.asarray(status) & COMMAND_DROPPED > 0) >= 5
    hold = np.full(N, 0.5)
    executed_before = np.vstack([hold, received])     # [k]: what the probe received before sample k
    now = received if d_act > 0 else executed_before[:-1]
    want = np.vstack([np.tile(hold, (d_meas, 1)), now[:len(now) - d_meas]])
    np.testing.assert_array_equal(reported, want)
    # libfranka's filter from the reported torque: y = g tau + (1 - g) tau_J_d, y acting d_act samples later
    g = DT / (DT + 1.0 / (2 * np.pi * 100.0))
    sent = g * COMMANDS + (1 - g) * reported
    lost = (np.asarray(status)[d_act + 1:] & COMMAND_DROPPED) != 0
    k = np.arange(d_act, len(COMMANDS) - 1)[~lost[:len(COMMANDS) - 1 - d_act]]   # received, not held
    np.testing.assert_allclose(received[k], sent[k - d_act], rtol=0, atol=1e-12)
    assert spec.describe().endswith("(tau_J_d)") and FRANKA.reports_torque


@pytest.mark.parametrize("limits, first", [(dict(joint_limits=True), 11), (dict(joint_velocity_limit=0.5), 5)])
def test_the_robots_reflex_stops_it_beyond_its_joint_limits(limits, first):
    """Beyond its joint position range (the probe's first joint passes 1 rad at sample 11) or its velocity
    limit (1 rad/s from sample 5, against 0.5): ``JOINT_REFLEX`` at that sample, then ``LOOP_STOPPED``,
    sticky, with the hold torque; before it, the commands act."""
    from fccbf_jax.status import JOINT_REFLEX

    applied, _, _, status = drive(LoopSpec(**limits), COMMANDS)
    reflex = (status[1:] & JOINT_REFLEX) != 0
    stopped = (status[1:] & LOOP_STOPPED) != 0
    assert np.flatnonzero(reflex)[0] == first and not stopped[:first].any() and stopped[first:].all()
    np.testing.assert_array_equal(applied[:first], COMMANDS[:first])
    np.testing.assert_array_equal(applied[first:], np.full((len(applied) - first, N), 0.5))
    _, _, _, free = drive(LoopSpec(), COMMANDS)     # without limits: no reflex
    assert not np.any(free & (JOINT_REFLEX | LOOP_STOPPED))


def test_loop_specs_refuse_what_a_robot_cannot_mean():
    for bad, match in [(dict(actuation_delay=-1), "--actuation-delay"), (dict(actuation_delay=1.5), "--actuation-delay"),
                       (dict(force_filter_hz=float("nan")), "--force-filter-hz"),
                       (dict(torque_rate_limit=0.0), "--torque-rate-limit"), (dict(drop_rate=1.0), "--drop-rate"),
                       (dict(torque_limit=-1.0), "--torque-limit"), (dict(force_filter_order=3), "force_filter_order")]:
        with pytest.raises(ValidationError, match=match):
            LoopSpec(**bad)
    with pytest.raises(ValidationError, match="--loop"):
        loop_preset("kuka")
    assert loop_preset("franka", 7) == FRANKA and loop_preset("franka", 6).torque_limit == (87.0,) * 3 + (12.0,) * 3
    assert hash(FRANKA) == hash(loop_preset("franka")) and LoopSpec().is_ideal and not FRANKA.is_ideal


# -- the controller told its loop ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def sim():
    return fj.paper_scenario("simulation")


def _run_delayed(sc, d, told, steps):
    cfg = fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust", singular_damping=0.05,
                                               actuation_delay=d if told else 0)
    run = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)
    return run(sc.robot, sc.params["fcscc_ndob"], sc.interval_belief(100.0, 2000.0), sc.plant, sc.reference,
               sc.q0, sc.qd0, config=cfg, steps=steps, loop=LoopSpec(actuation_delay=d))


@pytest.mark.parametrize("d", [1, pytest.param(2, marks=pytest.mark.extended),
                               pytest.param(3, marks=pytest.mark.extended)])
def test_the_ndob_told_its_actuation_delay_stays_stable_in_free_space_and_in_contact(sim, d):
    """NDOB-FCSCC with the torque acting ``d`` samples late, the robust barrier told [100, 2000] N/m (the
    paper's simulation surface inside), the ideal loop otherwise: told the delay, its observer compares the
    model with the torque that acts, and the run is finite, holds F_max and settles pressing (the paper's
    simulation: free space first, contact after). Not told (d = 1), it diverges, as it did before the
    controller kept its commands. d = 2 and 3 (40 s each here) are in the extended run."""
    steps = 1200
    tr = _run_delayed(sim, d, True, steps)
    f = np.asarray(tr.force_normal)
    bits = int(np.bitwise_or.reduce(np.asarray(tr.status)))
    assert not bits & NONFINITE and np.all(np.isfinite(np.asarray(tr.gamma)))
    t_contact = int(np.argmax(f > 0.1))
    assert 100 < t_contact < steps - 300, "free space, then contact"
    F_max = float(sim.params["fcscc_ndob"].barrier.force_max)
    assert f.max() <= 1.005 * F_max
    assert np.ptp(f[-100:]) < 0.05 and f[-1] > 0.5 * F_max   # settled, pressing


def test_the_predictor_of_a_told_measurement_delay_is_the_plants_step():
    """predict_task_state on the Puma's dynamics: one sample predicted from the plant's state under the
    torque that acted is the plant's own next state where the dynamics are held (free space, the same
    semi-implicit Euler: to rounding in qd; in the pose and task velocity, to the first-order term of the
    Jacobian's change over the sample)."""
    from fccbf_jax.control.controller import predict_task_state
    from fccbf_jax.linalg import cholesky_solve

    from fccbf_jax.sim.plant import AnalyticPlant

    sc = fj.paper_scenario("simulation")
    plant = AnalyticPlant(robot=sc.robot, contact=sc.plant, dt=jnp.asarray(sc.dt))
    rng = np.random.default_rng(4)
    q, qd = jnp.asarray(sc.q0), jnp.asarray(rng.normal(0.0, 0.3, 6))
    frame = sc.reference.orientation_frame
    ts0 = plant.observe((q, qd), frame).task
    taus = [ts0.bias + jnp.asarray(rng.normal(0.0, 5.0, 6))]
    dt = 1e-3
    zero = jnp.zeros(6)
    pred = predict_task_state(ts0, taus[:1], zero, lambda v: cholesky_solve(ts0.mass, v), dt)
    qd1 = qd + dt * cholesky_solve(ts0.mass, taus[0] - ts0.bias)       # the plant's step, by hand
    np.testing.assert_allclose(np.asarray(pred.qd), np.asarray(qd1), rtol=1e-12, atol=1e-14)
    ts1 = plant.observe((q + dt * qd1, qd1), frame).task
    np.testing.assert_allclose(np.asarray(pred.pose), np.asarray(ts1.pose), atol=1e-6)   # O(dt^2 qd^2)
    np.testing.assert_allclose(np.asarray(pred.velocity), np.asarray(ts1.velocity), atol=1e-3)
    same = predict_task_state(ts0, [], zero, None, dt)                  # no delay: the state itself
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(same, ts0))


@pytest.mark.parametrize("d", [2])
def test_the_ndob_told_a_joint_state_delay_stays_stable(d):
    """NDOB-FCSCC on the paper's experiment behind the FCI's timing (one sample late, libfranka's 100 Hz
    command low-pass, 1e-3 lost) with the joint state ``d`` samples old: told it (the controller predicts
    the state to now, its observer pairs the old state with the torque that acted then), finite, at or
    below F_max and pressing; not told, the same run diverged (the robust rows of docs/real_loop.md)."""
    from fccbf_jax.apps.loop_options import told_config

    sc = fj.paper_scenario("experiment")
    loop = LoopSpec(actuation_delay=1, command_filter_hz=100.0, drop_rate=1e-3, measurement_delay=d, name="md")
    cfg = told_config(fj.CONTROLLERS["fcscc_ndob"], loop)
    assert cfg.measurement_delay == d
    tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
        sc.robot, sc.params["fcscc_ndob"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg,
        steps=1500, loop=loop, loop_seed=1)
    f = np.asarray(tr.force_normal)
    assert not int(np.bitwise_or.reduce(np.asarray(tr.status))) & NONFINITE
    assert f.max() <= 10.0 * (1 + 1e-3) and f[-1] > 5.0


@pytest.mark.extended
def test_the_ndob_not_told_its_delay_diverges(sim):
    bad = _run_delayed(sim, 1, False, 1200)
    assert int(np.bitwise_or.reduce(np.asarray(bad.status))) & NONFINITE or not np.all(
        np.isfinite(np.asarray(bad.force_normal)))


# -- the robust barrier told its sensor's delay and filter ------------------------------------------------

@pytest.mark.parametrize("delay,order", [(0, 1), (3, 0), (2, 1), (4, 2)])
def test_the_sensor_lag_bound_is_never_below_the_true_lag(delay, order):
    """``sensor_lag_update`` against the delayed, filtered reading of random springs (stiffness up to the
    bound, anywhere along random tool paths): the bound is at least the force minus the reading at every
    sample, and not loose by more than the path's largest advance could explain."""
    from fccbf_jax.control.robust import sensor_lag_init, sensor_lag_update

    rng = np.random.default_rng(10 * delay + order)
    k_hi, a = 2000.0, float(np.exp(-2 * np.pi * 100.0 * DT))
    sc = fj.paper_scenario("experiment")
    belief = sc.interval_belief(100.0, k_hi)
    n = np.asarray(belief.normal)
    step = jax.jit(lambda ts, lag: sensor_lag_update(belief, ts, lag, k_hi, delay, a, order))
    for trial in range(4):
        depth = np.cumsum(rng.normal(0.0, 2e-4, 400)) + np.linspace(-0.01, 0.02, 400)
        k, surface = rng.uniform(100.0, k_hi), rng.uniform(-0.005, 0.01)
        force = k * np.maximum(depth - surface, 0.0)
        x = np.concatenate([np.zeros(delay), force])[:400]          # the delayed force
        y = np.zeros((max(order, 1), 400))
        for i in range(400):
            inp = x[i]
            for j in range(order):
                y[j, i] = a * (y[j, i - 1] if i else 0.0) + (1 - a) * inp
                inp = y[j, i]
        reading = y[order - 1] if order else x
        pos = np.asarray(belief.origin)[None, :] + depth[:, None] * n[None, :]
        lag = sensor_lag_init(jnp.asarray(pos[0]), delay, order)
        bounds = []
        for i in range(400):
            ts = TaskState(pose=jnp.concatenate([jnp.asarray(pos[i]), jnp.zeros(3)]), velocity=jnp.zeros(6),
                           jacobian=jnp.eye(6), jdot_qd=jnp.zeros(6), mass=jnp.eye(6), bias=jnp.zeros(6),
                           qd=jnp.zeros(6))
            e, lag = step(ts, lag)
            bounds.append(float(e))
        bounds = np.array(bounds)
        gap = force - reading
        assert np.all(bounds >= gap - 1e-9), (trial, float(np.min(bounds - gap)))
        assert gap.max() > 0.1 * bounds.max()          # the bound is exercised, not vacuous


@pytest.mark.slow
@pytest.mark.parametrize("reported", [pytest.param(False, marks=pytest.mark.extended), True])
def test_the_real_time_step_keeps_its_commands_and_sensor_lag_like_the_rollout(reported):
    """The compiled real-time step, told one sample of actuation delay and a force read 2 samples late
    through a 100 Hz filter (robust barrier, sensor), fed the rollout's measurements behind that loop,
    returns the rollout's torques (to rounding: the two programs are fused differently, a few 1e-15 N m in
    a sample here): its state carries the commands and the lag bound's history. ``reported``: the loop also
    low-passes the command at 100 Hz, limits its rate to 1000 N m/s, loses 2 % of commands and reports the
    torque it executes, which the step is given (``meas`` ends with it)."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.deploy.realtime import RealtimeController

    sc = fj.paper_scenario("experiment")
    loop = LoopSpec(actuation_delay=1, force_delay=2, force_filter_hz=100.0)
    if reported:
        loop = loop.replace(command_filter_hz=100.0, torque_rate_limit=1000.0, drop_rate=0.02, reports_torque=True)
    cfg = told_config(fj.CONTROLLERS["fcscc"].replace(barrier="robust", singular_damping=0.05), loop)
    assert cfg.actuation_delay == 1 and cfg.force_delay == 2 and cfg.reported_torque == reported
    belief = sc.interval_belief(100.0, 2000.0)
    p = sc.params["fcscc"]
    steps = 600
    tr = jax.jit(lambda: fj.rollout(sc.robot, p, belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg,
                                    steps=steps, loop=loop, engine="vmap"))()
    f = np.asarray(tr.force_normal)
    assert f.max() > 1.0 and f.max() <= float(p.barrier.force_max) + 1e-6
    ctrl = RealtimeController(p, belief, cfg, sc.reference, robot=sc.robot, dt=sc.dt)
    assert ctrl.state_size == 3 * 6 + 18 + 6 + (3 * 3 + 1)
    assert ctrl.meas_size == 2 * 6 + 3 + 6 * reported
    q, qd, fu = (np.asarray(x) for x in (tr.q, tr.qd, tr.force_used))
    applied = np.asarray(tr.applied) if reported else [None] * steps
    if reported:
        assert np.sum(np.asarray(tr.status) & COMMAND_DROPPED > 0) >= 5
        with pytest.raises(ValidationError, match="applied_torque"):
            ctrl.measurement(q[0], qd[0], fu[0])
    state, outs = ctrl.init(q[0], qd[0]), []
    for k in range(steps):
        out, state = ctrl(state, ctrl.measurement(q[k], qd[k], fu[k], applied_torque=applied[k]))
        outs.append(np.asarray(out[:6]))
    np.testing.assert_allclose(np.array(outs), np.asarray(tr.gamma), rtol=1e-12, atol=1e-10)


# -- the commands' options ---------------------------------------------------------------------------------

def test_the_loop_options_build_the_spec_and_refuse_bad_values():
    import argparse

    from fccbf_jax.apps.loop_options import add_loop_args, loop_from_args, told_config

    p = argparse.ArgumentParser()
    add_loop_args(p)
    arm = fj.paper_scenario("experiment").robot
    assert loop_from_args(p.parse_args([]), arm) is None
    with pytest.raises(ValidationError, match="the Panda's"):       # its torque limits on a 6-joint arm
        loop_from_args(p.parse_args(["--loop", "franka"]), arm)
    spec = loop_from_args(p.parse_args(["--loop", "franka", "--force-delay", "5", "--torque-limit", "300"]), arm)
    assert spec.force_delay == 5 and spec.actuation_delay == 1 and spec.name == "franka+"
    assert spec.torque_limit == 300.0 and spec.command_filter_hz == 100.0 and spec.torque_rate_limit == 1000.0
    spec = loop_from_args(p.parse_args(["--torque-limit", "50,50,50,10,10,10", "--friction", "0.1,0.2"]), arm)
    assert spec.torque_limit == (50.0,) * 3 + (10.0,) * 3 and spec.coulomb_friction == 0.2
    cfg = told_config(fj.CONTROLLERS["fcscc"].replace(barrier="robust"),
                      loop_from_args(p.parse_args(["--actuation-delay", "2", "--force-delay", "3"]), arm))
    assert (cfg.actuation_delay, cfg.force_delay) == (2, 3)
    assert told_config(fj.CONTROLLERS["fcscc"], LoopSpec(force_delay=3)).force_delay == 0   # the paper barrier
    for argv, match in [(["--torque-limit", "1,2"], "one per joint"), (["--torque-limit", "x"], "--torque-limit"),
                        (["--torque-limit", "urdf"], "urdf"), (["--friction", "-1"], "--friction"),
                        (["--actuation-delay", "-2"], "--actuation-delay"), (["--drop-rate", "1.5"], "--drop-rate"),
                        (["--untold-delay"], "--untold-delay"), (["--torque-rate-limit", "0"], "--torque-rate-limit")]:
        with pytest.raises(ValidationError, match=match):
            loop_from_args(p.parse_args(argv), arm)


def test_a_monte_carlo_behind_a_loop_counts_clipped_and_stopped_runs():
    """The Monte Carlo runs every draw behind the loop (the vmap engine, with the reason), one drop seed per
    run; the table counts the runs whose commands were clipped and the runs the robot stopped."""
    from fccbf_jax.apps.montecarlo import MonteCarloSpec, format_table, monte_carlo

    sc = fj.paper_scenario("experiment")
    loop = LoopSpec(torque_limit=20.0, drop_rate=0.5, max_drops=3, name="harsh")
    spec = MonteCarloSpec(n=4, steps=150, model_stiffness=450.0, loop=loop)
    assert MonteCarloSpec.from_dict(spec.to_dict()) == spec
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust", singular_damping=0.05)
    res = monte_carlo(sc, {"robust": (sc.params["fcscc"], cfg)}, spec, chunk=4, progress=None, engine="auto")
    assert res["engine"]["name"] == "vmap" and "ideal loop only" in res["engine"]["reason"]
    st = res["stats"]["robust"]
    per = res["measures"]["robust"]
    assert st["clipped"] == 4 and 0 < st["stopped"] <= 4 and st["stopped"] == int(per["stopped"].sum())
    table = format_table(res)
    assert "runs the robot stopped (LOOP_STOPPED)" in table and "the harsh loop" in table
    with pytest.raises(ValidationError, match="ideal loop"):
        monte_carlo(sc, {"robust": (sc.params["fcscc"], cfg)}, spec, chunk=4, progress=None, engine="fused")


def test_the_controllers_command_stage_is_what_the_loop_executes():
    """``command_stage`` (what the controller is told the interface does to a command) reproduces what the
    loop executes, filter, rate limit and torque limits together, sample for sample."""
    from fccbf_jax.control.controller import ControllerConfig, command_stage

    loop = LoopSpec(command_filter_hz=100.0, torque_rate_limit=1500.0, torque_limit=(10.0, 30.0, 1e3))
    cfg = ControllerConfig(command_filter_hz=100.0, torque_rate_limit=1500.0, torque_limit=(10.0, 30.0, 1e3))
    applied, *_ = drive(loop, COMMANDS)
    last, expect = jnp.full(N, 0.5), []
    for tau in COMMANDS:
        last = command_stage(cfg, jnp.asarray(tau), last, DT)
        expect.append(np.asarray(last))
    np.testing.assert_allclose(applied, np.array(expect), rtol=0, atol=1e-12)


@pytest.mark.parametrize("told", [True, pytest.param(False, marks=pytest.mark.extended)])
def test_the_ndob_behind_the_franka_loop(told):
    """NDOB-FCSCC (the robust barrier, told [100, 2000] N/m) on the paper's experiment (the Puma) behind the
    ``franka`` loop without the Panda's torque limits (one sample late, libfranka's 100 Hz command low-pass
    and 1000 N m/s rate limit, the first command zero, the executed torque reported), with 1 % of commands
    lost: told the loop (its delay, command stage and report), finite and below F_max, and the observer,
    comparing the model with what acted, never takes a lost command for a contact the belief cannot explain
    (no ``BELIEF_VIOLATED``); not told, it diverges (the extended run)."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.status import BELIEF_VIOLATED

    sc = fj.paper_scenario("experiment")
    loop = loop_preset("franka", sc.robot.n_joints).replace(torque_limit=None, joint_limits=False, drop_rate=0.01,
                                                            joint_velocity_limit=None, name="fci-timing")
    cfg = fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust")
    cfg = told_config(cfg, loop) if told else cfg
    run = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)
    tr = run(sc.robot, sc.params["fcscc_ndob"], sc.interval_belief(100.0, 2000.0), sc.plant, sc.reference, sc.q0,
             sc.qd0, config=cfg, steps=1500, loop=loop, loop_seed=3)
    f = np.asarray(tr.force_normal)
    status = np.asarray(tr.status)
    bits = int(np.bitwise_or.reduce(status))
    if told:
        assert cfg.reported_torque and np.sum(status & COMMAND_DROPPED > 0) >= 5
        assert not bits & (NONFINITE | BELIEF_VIOLATED), fj.describe_status(bits)
        assert f.max() <= float(sc.params["fcscc_ndob"].barrier.force_max) + 1e-3
        assert f[-1] > 5.0     # pressing
    else:
        assert bits & NONFINITE


@pytest.mark.parametrize("told", ["reported", pytest.param("drops", marks=pytest.mark.extended),
                                  pytest.param("neither", marks=pytest.mark.extended)])
def test_the_filter_holds_the_told_torque_and_rate_limits(told):
    """FCSCC on the paper's experiment behind libfranka's 100 Hz command low-pass and its 1000 N m/s rate
    limit, 2 % of commands lost (told): the filter's QP keeps every command inside what the interface
    passes unclipped, so the robot never clips one (no ``TORQUE_CLIPPED``; with ``limits_in_filter=False``
    it clips in 14.5 % of the samples of this run without drops, docs/real_loop.md), while the rate limit
    shapes the torque (``FILTER_LIMITED``), and the force stays below F_max. A lost command leaves the
    robot holding the one before. ``reported``: the robot reports the torque it executes (Franka's
    ``tau_J_d``, ``LoopSpec.reports_torque``), the rate box is around it and the low-pass starts from it, so
    a lost command costs nothing. Without the report (the extended runs): with ``command_drops`` the rate
    box holds around both of the last two commands, which halves the slew rate the filter can ask for while
    the torque moves at the rate limit: on the approach the barrier's half-space then gives way
    (``LIMIT_UNHELD``, the force still below F_max), as the filter's order says; with neither the robot's
    interface clips after some drops."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.status import FILTER_LIMITED, LIMIT_UNHELD

    sc = fj.paper_scenario("experiment")
    loop = LoopSpec(command_filter_hz=100.0, torque_rate_limit=1000.0, drop_rate=0.02,
                    reports_torque=told == "reported", name="rate-1000")
    cfg = told_config(fj.CONTROLLERS["fcscc"], loop)
    assert cfg.limits_in_filter and not cfg.command_drops     # opt-in: it costs slew rate (docstring)
    assert cfg.reported_torque == (told == "reported")
    cfg = cfg.replace(command_drops=told == "drops")
    tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
        sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=1000,
        loop=loop, loop_seed=0)
    status, f = np.asarray(tr.status), np.asarray(tr.force_normal)
    bits = int(np.bitwise_or.reduce(status))
    assert np.sum(status & COMMAND_DROPPED > 0) >= 10
    if told == "neither":
        assert bits & TORQUE_CLIPPED
        return
    assert not bits & (NONFINITE | TORQUE_CLIPPED), fj.describe_status(bits)
    assert np.sum(status & FILTER_LIMITED > 0) > 50
    first_contact = int(np.argmax(f > 0))
    assert not np.any(status[first_contact:] & LIMIT_UNHELD)   # in contact the half-space holds
    if told == "reported":     # nothing gives way at all, and what the robot executed is in the record
        assert not bits & LIMIT_UNHELD
        executed = np.asarray(tr.applied)
        assert np.max(np.abs(np.diff(executed, axis=0))) <= 1.0 + 1e-9     # 1000 N m/s at 1 kHz
    assert f.max() <= float(sc.params["fcscc"].barrier.force_max) * (1 + 1e-6) and f[-1] > 5.0


@needs_erd
@pytest.mark.parametrize("joint_rows", [True, pytest.param(False, marks=pytest.mark.extended)])
def test_the_panda_behind_the_franka_loop_with_its_joint_limits_in_the_filter(joint_rows):
    """The Panda's sec.-VI-like task on a 300 N/m surface (F_d 10 N, the robust barrier told [100, 2000] N/m,
    a sensor) behind ``--loop franka``, told the loop and the joint limits it names (the arm's position
    range, 2.175 / 2.61 rad/s): finite, below F_max, pressing, nothing clipped by the robot. Without the
    joint rows (the extended run) the robot's reflex stops the same run in its first 50 samples (joints 1
    and 3 pass 2.175 rad/s at sample 15, in free space), and with the reflex off it diverges
    (``LIMIT_UNHELD``, ``JOINT_LIMIT``, then ``NONFINITE``): the joint barriers also bound the joint
    acceleration the impedance law and the QP may ask for, and that is what holds this run
    (docs/real_loop.md)."""
    from fccbf_jax.apps.loop_options import JOINT_VELOCITY_MARGIN, told_config
    from fccbf_jax.scenarios import downward_reference
    from fccbf_jax.status import JOINT_LIMIT, JOINT_LIMIT_UNHELD, JOINT_REFLEX, LIMIT_UNHELD

    sc = fj.paper_scenario("experiment", robot="panda")
    loop = loop_preset("franka", 7)
    cfg = told_config(fj.CONTROLLERS["fcscc"].replace(barrier="robust"), loop, robot=sc.robot)
    assert cfg.joint_position_limits is not None and cfg.joint_velocity_limit is not None
    # the filter is told the robot's velocity limits less a margin (the reflex acts at the limits themselves)
    np.testing.assert_allclose(cfg.joint_velocity_limit,
                               np.asarray(loop.joint_velocity_limit) * (1 - JOINT_VELOCITY_MARGIN))
    if not joint_rows:
        cfg = cfg.replace(joint_position_limits=None, joint_velocity_limit=None)
    k = 300.0
    plant = dataclasses.replace(sc.plant, stiffness=jnp.asarray([0.0, 0.0, k]))
    o = np.asarray(sc.plant.origin)
    ref = downward_reference((o[0], o[1], o[2] - 10.0 / k), 10.0)
    tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
        sc.robot, sc.params["fcscc"], sc.interval_belief(100.0, 2000.0), plant, ref, sc.q0, sc.qd0, config=cfg,
        steps=2000, dt=sc.dt, loop=loop, loop_seed=0)
    bits = int(np.bitwise_or.reduce(np.asarray(tr.status)))
    f = np.asarray(tr.force_normal)
    if joint_rows:
        bad = NONFINITE | TORQUE_CLIPPED | LIMIT_UNHELD | JOINT_LIMIT | JOINT_LIMIT_UNHELD | JOINT_REFLEX
        assert not bits & bad, fj.describe_status(bits)
        assert f.max() <= 10.0 * (1 + 1e-5) and f[-1] > 9.0
        assert np.max(np.abs(np.asarray(tr.qd)) / np.asarray(loop.joint_velocity_limit)) < 1.0   # the reflex's
    else:
        from fccbf_jax.status import LOOP_STOPPED

        status = np.asarray(tr.status)
        assert bits & JOINT_REFLEX and not bits & NONFINITE, fj.describe_status(bits)
        assert np.argmax(status & JOINT_REFLEX != 0) < 50 and np.all(status[50:] & LOOP_STOPPED)
        free = dataclasses.replace(loop, joint_limits=False, joint_velocity_limit=None)   # no reflex
        tr = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)(
            sc.robot, sc.params["fcscc"], sc.interval_belief(100.0, 2000.0), plant, ref, sc.q0, sc.qd0,
            config=cfg, steps=2000, dt=sc.dt, loop=free, loop_seed=0)
        bits = int(np.bitwise_or.reduce(np.asarray(tr.status)))
        assert bits & NONFINITE and bits & LIMIT_UNHELD and bits & JOINT_LIMIT, fj.describe_status(bits)


@needs_erd
@pytest.mark.extended
def test_the_ndobs_joint_rows_hold_the_pandas_wrist_behind_a_late_joint_state():
    """The Panda's sec.-V-like task (F_max 50 N) with NDOB-FCSCC, the robust barrier told [100, 2000] N/m and
    one fixed belief of 450 N/m, behind ``--loop franka`` with the joint state 2 samples old, on a 182.6 N/m
    surface (run 772 of the 1000-surface row in docs/real_loop.md, without its sensor noise, which the NDOB
    does not read). The joint rows took the NDOB's estimate as the contact torque: it lagged the contact by
    about 3 N, joint 6 accelerated at 3.5 rad/s^2 where its velocity row allowed 0.2, passed the told 2.558
    rad/s without ``JOINT_LIMIT_UNHELD`` and the reflex stopped the arm at 2.61 rad/s (10 of the 1000 runs,
    all at 182-186 N/m). With the rows held for the estimate and its one-sample-late reconstruction the
    wrist stays below the told limit and nothing stops."""
    from fccbf_jax.apps.loop_options import told_config
    from fccbf_jax.sim.batch import contact_batch
    from fccbf_jax.status import JOINT_REFLEX, LOOP_STOPPED

    sc = fj.paper_scenario("simulation", robot="panda")
    loop = dataclasses.replace(loop_preset("franka", 7), measurement_delay=2)
    cfg = told_config(fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust"), loop, robot=sc.robot)
    batch = contact_batch(sc, jnp.asarray([182.6]), model_stiffness=jnp.asarray([450.0]),
                          belief_interval=(100.0, 2000.0))
    tr = fj.batch_rollout(sc.robot, sc.params["fcscc_ndob"], batch, sc.q0, sc.qd0, config=cfg, steps=1000,
                          dt=sc.dt, loop=loop, loop_seeds=jnp.asarray([12345 + 772], jnp.int32))
    bits = int(np.bitwise_or.reduce(np.asarray(tr.status[0])))
    assert not bits & (NONFINITE | LOOP_STOPPED | JOINT_REFLEX), fj.describe_status(bits)
    qd6 = np.abs(np.asarray(tr.qd[0, :, 5]))
    assert qd6.max() < cfg.joint_velocity_limit[5], qd6.max()
    assert np.asarray(tr.force_normal[0]).max() <= 50.0 * 1.02


def test_the_commands_refuse_bad_loop_options_before_writing(tmp_path, capsys):
    from fccbf_jax.apps.cli import main

    for argv, match in [(["montecarlo", "--torque-limit", "1,2"], "one per joint"),
                        (["montecarlo", "--force-delay", "5", "--engine", "fused"], "ideal loop"),
                        (["montecarlo", "--told-drops", "on"], "--told-drops on"),
                        (["reproduce", "--actuation-delay", "-1"], "--actuation-delay"),
                        (["reproduce", "--untold-delay"], "--untold-delay"),
                        (["mjx", "--loop", "franka"], "the Panda's"), (["mjx", "--torque-limit", "1,2"], "one per joint")]:
        out = tmp_path / "out"
        assert main([*argv, "--out", str(out)]) == 2, argv
        assert match in capsys.readouterr().err and not out.exists()
    from fccbf_tuning.cli import main as tune_main

    for argv, match in [(["--loop", "franka"], "the Panda's"), (["--actuation-delay", "1", "--fused"], "ideal loop"),
                        (["--untold-delay", "--actuation-delay", "1"], "--untold-delay")]:
        out = tmp_path / "tune"
        assert tune_main([*argv, "--out", str(out)]) == 2, argv
        assert match in capsys.readouterr().err and not out.exists()


def test_the_monte_carlo_figure_is_drawn_when_every_run_diverged(tmp_path):
    """Found by the loop's runs (NDOB behind a 2-sample joint-state delay it is not told: 256 of 256
    diverged): the figure's log axis had nothing to show and the command failed after its tables."""
    from fccbf_jax.apps.montecarlo import plot_monte_carlo

    m = {"diverged": np.ones(3, bool), "peak_force": np.full(3, np.nan), "plant_stiffness": np.array([1e2, 1e3, 2e3]),
         "tracking_abs": np.full(3, np.nan)}
    res = {"stats": {"robust": {}}, "measures": {"robust": m}, "traces": {"robust": np.full((2, 5), np.nan)},
           "dt": 1e-3, "force_max_N": 10.0}
    plot_monte_carlo(res, tmp_path / "mc.png")
    assert (tmp_path / "mc.png").stat().st_size > 0


@pytest.mark.extended
def test_the_tuners_gradient_flows_through_the_loop():
    """fccbf-tune behind a loop (one sample late, 100 Hz command low-pass; the controller told): the
    gradient of the loss against Richardson's central difference along a random direction of every group
    (measured here: 6e-5 relative)."""
    from fccbf_tuning import TuningProblem

    pb = TuningProblem(engine="vmap", scenario="simulation", controller="fcscc_ndob", horizon=300, batch_size=2,
                       loop=LoopSpec(actuation_delay=1, command_filter_hz=100.0))
    assert pb.config.actuation_delay == 1 and pb.to_dict()["loop"]["command_filter_hz"] == 100.0
    theta, batch = pb.initial_theta(), pb.training_batch()
    (loss, aux), g = pb.value_and_grad(theta, batch)
    assert np.isfinite(float(loss)) and int(aux["divergent"]) == 0
    rng = np.random.default_rng(1)
    v = {k: jnp.asarray(rng.normal(size=np.shape(x))) for k, x in theta.items()}
    f = lambda e: float(pb.value({k: theta[k] + e * v[k] for k in theta}, batch)[0])  # noqa: E731
    d = lambda h: (f(h) - f(-h)) / (2 * h)  # noqa: E731
    fd = (4 * d(1e-4) - d(2e-4)) / 3
    an = float(sum(jnp.vdot(g[k], v[k]) for k in g))
    assert abs(an - fd) <= 2e-4 * abs(fd), (an, fd)


# -- which delays the gains can take (DELAY_UNTOLERATED) -------------------------------------------------

def test_the_schur_cohn_test_agrees_with_the_roots():
    from fccbf_jax.control.delay import delayed_pd_polynomial, schur_stable

    rng = np.random.default_rng(11)
    for _ in range(500):
        c = rng.normal(size=int(rng.integers(2, 9)))
        want = bool(np.all(np.abs(np.roots(c[::-1])) < 1.0))
        assert bool(schur_stable([jnp.asarray(x) for x in c])) == want, c
    # the delayed PD loop: largest root 0.995 at 3 samples, 1.043 at 4 (M 1, D 300, K 4e4, 1 kHz)
    radius = [float(np.abs(np.roots(np.array([float(x) for x in delayed_pd_polynomial(4e4, 300.0, DT, d)])[::-1])).max())
              for d in (3, 4)]
    assert radius[0] == pytest.approx(0.99490, abs=1e-5) and radius[1] == pytest.approx(1.04308, abs=1e-5)


@pytest.mark.parametrize("scenario,longest", [("experiment", 13), ("simulation", 4)])
def test_the_papers_gains_take_the_delays_the_docs_say(scenario, longest):
    """docs/real_loop.md: told the robust barrier's K_hi = 2000 N/m, the paper's FCSCC gains (sensor and
    NDOB) take every actuation delay up to 13 samples in sec. VI and up to 4 in sec. V, and not one more."""
    from fccbf_jax.control.controller import _delay_status
    from fccbf_jax.status import DELAY_UNTOLERATED

    sc = fj.paper_scenario(scenario)
    belief = sc.interval_belief(100.0, 2000.0)
    for key in ("fcscc", "fcscc_ndob"):
        cfg = fj.CONTROLLERS[key].replace(barrier="robust")
        bits = [int(_delay_status(sc.params[key], belief, cfg.replace(actuation_delay=d), sc.dt))
                for d in (longest, longest + 1)]
        assert bits == [0, DELAY_UNTOLERATED], (key, bits)


@pytest.mark.parametrize("gains,tolerated,diverging", [pytest.param((1.0, 120.0, 1e4), 5, 7, marks=pytest.mark.extended),
                                                      ((1.0, 300.0, 4e4), 2, 3)])
def test_delay_untolerated_is_set_where_the_rollout_diverges(gains, tolerated, diverging):
    """The bit's linear model against closed-loop rollouts of the Puma (impedance law, experiment start, the
    command acting d samples late, told): no bit and a converging run at ``tolerated`` samples, the bit at
    ``diverging``, where the run diverges (measured for every d from 0 to 8 in docs/real_loop.md). The bit
    is conservative: it also counts the surface's 1000 N/m on the translational axes, so (1, 120, 1e4)
    is flagged from 6 samples, one before its run diverges (``python -m benchmarks.delay_stability``)."""
    from fccbf_jax.status import DELAY_UNTOLERATED

    sc = fj.paper_scenario("experiment")
    m, d_, k = gains
    p = sc.params["fcscc"]
    p = p.replace(impedance=p.impedance.replace(mass=jnp.full(6, m), damping=jnp.full(6, d_), stiffness=jnp.full(6, k)))
    run = jax.jit(functools.partial(fj.rollout, engine="vmap"), static_argnames=fj.STATIC_ARGNAMES)
    for d, expect in ((tolerated, False), (diverging, True)):
        cfg = fj.CONTROLLERS["impedance"].replace(actuation_delay=d)
        tr = run(sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=400,
                 loop=LoopSpec(actuation_delay=d))
        bits = np.asarray(tr.status)
        assert bool(bits[0] & DELAY_UNTOLERATED) == expect, (gains, d)
        assert bool(np.bitwise_or.reduce(bits) & NONFINITE) == expect, (gains, d)
