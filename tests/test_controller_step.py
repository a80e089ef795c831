"""The controller used step by step from a user's own loop (NumPy in, NumPy out)."""

import jax
import numpy as np
import pytest

import fccbf_jax as fj


def test_step_by_step_loop_matches_rollout(sim):
    sc, trajs, _ = sim
    cfg = fj.CONTROLLERS["fcscc_ndob"]
    params = sc.params["fcscc_ndob"]
    robot, ref, dt, belief = sc.robot, sc.reference, sc.dt, sc.belief
    measure = jax.jit(lambda q, qd: fj.task_state(robot, q, qd, ref.orientation_frame))
    step = jax.jit(lambda st, ts, f: fj.controller_step(params, belief, cfg, st, ts, ref, f, dt))

    @jax.jit
    def plant(q, qd, tau):  # the user's own plant: semi-implicit Euler on the DH model
        d = fj.arm_dynamics(robot, q, qd)
        f = fj.contact_force(sc.plant, d.tool_pose[:3, 3])
        qdd = jax.numpy.linalg.solve(d.mass, tau - d.bias - d.jacobian[:3].T @ f)
        qd = qd + dt * qdd
        return q + dt * qd, qd, f

    q, qd = np.asarray(sc.q0), np.asarray(sc.qd0)
    state = fj.controller_init(params, cfg, measure(q, qd))
    forces = []
    f = np.zeros(3)
    for _ in range(200):
        ts = measure(q, qd)
        f = np.asarray(fj.contact_force(sc.plant, ts.pose[:3]))
        state, out = step(state, ts, f)
        tau = np.asarray(out.tau)
        forces.append(float(fj.normal_force(sc.plant, f)))
        q, qd, _ = (np.asarray(x) for x in plant(q, qd, tau))
    ref_f = np.asarray(trajs["fcscc_ndob"].force_normal)[:200]
    np.testing.assert_allclose(forces, ref_f, atol=1e-6)


def test_singular_damping_bounds_the_torque_near_the_wrist_singularity(sim):
    """q5 = 1e-7 (Puma wrist singularity): the exact J^-1 gives enormous
    torques, damped least squares does not; away from it both are identical."""
    sc, _, _ = sim
    params, ref, dt, belief = sc.params["fcscc_ndob"], sc.reference, sc.dt, sc.belief
    exact = fj.CONTROLLERS["fcscc_ndob"]
    damped = fj.ControllerConfig(force_source="observer", singular_damping=0.05)
    qd = np.full(6, 0.05)

    def tau(cfg, q):
        ts = fj.task_state(sc.robot, q, qd, ref.orientation_frame)
        st = fj.controller_init(params, cfg, ts)
        st = st._replace(observer=st.observer._replace(z=st.observer.z + 1.0))  # a non-zero estimate
        return np.asarray(jax.jit(lambda s, t: fj.controller_step(params, belief, cfg, s, t, ref, np.zeros(3), dt))(st, ts)[1].tau)

    q_sing = np.asarray(sc.q0).copy()
    q_sing[4] = 1e-7
    t_exact, t_damped = tau(exact, q_sing), tau(damped, q_sing)
    assert np.all(np.isfinite(t_damped))
    assert np.abs(t_damped).max() < 1e-3 * np.abs(t_exact).max()
    q_far = np.asarray(sc.q0).copy()
    q_far[4] = 0.8
    np.testing.assert_array_equal(tau(exact, q_far), tau(damped, q_far))
    with pytest.raises(ValueError, match="singular_damping"):
        fj.ControllerConfig(singular_damping=-1.0)


def test_the_observer_reconstruction_is_the_contact_torque_of_the_last_sample():
    """One explicit-Euler step of the plant ``M qdd = tau - bias - tau_e`` and of the NDOB on the same model:
    the reconstruction from the two estimates is the contact torque that acted, to rounding (random SPD mass
    matrix and gains; the robust barrier's second force bound and the NDOB's joint rows use it)."""
    from fccbf_jax.control.ndob import (ObserverParams, ObserverState, observer_estimate, observer_reconstruction,
                                        observer_update)

    rng = np.random.default_rng(3)
    dt = 1e-3
    for _ in range(20):
        a = rng.normal(size=(7, 7))
        m = a @ a.T + 0.1 * np.eye(7)
        p = ObserverParams(gain=rng.uniform(5.0, 80.0, 7))
        z, qd, bias, tau, tau_e = (rng.normal(size=7) for _ in range(5))
        s0 = ObserverState(z=z)
        e0 = observer_estimate(p, s0, qd)
        s1 = observer_update(p, s0, lambda v: np.linalg.solve(m, v), bias, qd, tau, dt)
        qd1 = qd + dt * np.linalg.solve(m, tau - bias - tau_e)
        e1 = observer_estimate(p, s1, qd1)
        got = observer_reconstruction(p, e1, e0, m, dt)
        np.testing.assert_allclose(got, tau_e, rtol=0, atol=1e-9 * (1 + np.abs(tau_e).max()))
        assert np.abs(e1 - tau_e).max() > 1e-3     # the estimate itself lags: the reconstruction is not it


def test_the_joint_rows_with_two_contact_torques_hold_for_both():
    """``joint_rows`` given the NDOB's estimate and its reconstruction: each side the tighter of the two
    candidates' rows, a row whose sides cross is its upper side, and the rows of one candidate unchanged."""
    import jax.numpy as jnp

    from fccbf_jax.control.controller import joint_rows
    from fccbf_jax.control.task import TaskState

    rng = np.random.default_rng(5)
    a = rng.normal(size=(7, 7))
    m = a @ a.T + 0.1 * np.eye(7)
    solve = lambda v: jnp.linalg.solve(m, v)  # noqa: E731
    ts = TaskState(pose=jnp.zeros(6), velocity=jnp.zeros(6), jacobian=jnp.eye(6, 7), jdot_qd=jnp.zeros(6), mass=jnp.asarray(m),
                   bias=jnp.asarray(rng.normal(size=7)), qd=jnp.asarray(rng.uniform(-1, 1, 7)),
                   q=jnp.asarray(rng.uniform(-1, 1, 7)))
    cfg = fj.ControllerConfig(joint_position_limits=((-2.0,) * 7, (2.0,) * 7), joint_velocity_limit=2.0)
    t1, t2 = jnp.asarray(rng.normal(size=7)), jnp.asarray(rng.normal(size=7))
    lo1, hi1 = joint_rows(cfg, ts, solve, t1)
    lo2, hi2 = joint_rows(cfg, ts, solve, t2)
    lo, hi = joint_rows(cfg, ts, solve, (t1, t2))
    np.testing.assert_allclose(hi, np.minimum(hi1, hi2))
    np.testing.assert_allclose(lo, np.minimum(np.maximum(lo1, lo2), hi))
    assert np.all(np.asarray(lo) <= np.asarray(hi))
    big = 1e3 * (t1 - t2)      # candidates so far apart that some rows cross
    lo3, hi3 = joint_rows(cfg, ts, solve, (t1, t1 + big))
    assert np.any(np.maximum(*[joint_rows(cfg, ts, solve, t)[0] for t in (t1, t1 + big)]) > hi3)
    assert np.all(np.asarray(lo3) <= np.asarray(hi3))


def test_the_rate_box_covers_a_lost_command_where_the_report_is_late():
    """``command_drops`` with the executed torque reported: the report says whether the last command
    arrived only where it is the last command (Franka's loop: one sample late, the joint state fresh);
    with the joint state 2 samples old it is not, and the box also holds around the command before the
    last (found by the Panda's rows: 151 of 1000 runs clipped by the robot after a lost command)."""
    import jax.numpy as jnp

    from fccbf_jax.control.controller import command_box, command_buffer, drops_in_box

    base = fj.CONTROLLERS["fcscc"].replace(actuation_delay=1, torque_rate_limit=1000.0, command_drops=True)
    assert drops_in_box(base) and command_buffer(base) == 2
    fresh = base.replace(reported_torque=True)
    assert not drops_in_box(fresh) and command_buffer(fresh) == 1      # the report is the last command
    late = fresh.replace(measurement_delay=2)
    assert drops_in_box(late) and command_buffer(late) == 3
    assert not drops_in_box(late.replace(command_drops=False))
    # the box is the intersection around both candidates: 1 N m a sample at 1 kHz
    lo, hi = command_box(late, jnp.array([0.5, 0.0]), 1e-3, 2, jnp.float64, before=jnp.array([0.0, 0.0]))
    np.testing.assert_allclose(np.asarray(lo), [-0.5, -1.0])
    np.testing.assert_allclose(np.asarray(hi), [1.0, 1.0])
