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
