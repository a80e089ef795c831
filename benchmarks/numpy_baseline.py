"""What a user would write without fccbf-jax: MuJoCo's C engine stepped from
Python, the same controller and observer in NumPy, and the QP (16) handed to
a general solver (quadprog) at every step."""

from __future__ import annotations

import time

import numpy as np


def _rpy(r):
    return np.array([np.arctan2(r[2, 1], r[2, 2]), np.arctan2(-r[2, 0], np.hypot(r[0, 0], r[1, 0])),
                     np.arctan2(r[1, 0], r[0, 0])])


def _e(rpy):
    cp, sp, cy, sy = np.cos(rpy[1]), np.sin(rpy[1]), np.cos(rpy[2]), np.sin(rpy[2])
    return np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])


def _e_dot(rpy, rate):
    cp, sp, cy, sy = np.cos(rpy[1]), np.sin(rpy[1]), np.cos(rpy[2]), np.sin(rpy[2])
    dp, dy = rate[1], rate[2]
    return np.array([[-sy * cp * dy - cy * sp * dp, -cy * dy, 0.0],
                     [cy * cp * dy - sy * sp * dp, -sy * dy, 0.0],
                     [-cp * dp, 0.0, 0.0]])


def run_numpy_mujoco(sc, key="fcscc_ndob", steps=3000):
    """NDOB-FCSCC on the MuJoCo C plant; returns (steps/s, peak force N)."""
    import mujoco
    import quadprog

    from fccbf_jax.robots.mjcf import arm_to_mjcf, mujoco_compatible

    arm = mujoco_compatible(sc.robot)
    m = mujoco.MjModel.from_xml_string(arm_to_mjcf(arm, timestep=sc.dt))
    d = mujoco.MjData(m)
    p = sc.params[key]
    md, dd, kd = (np.asarray(x) for x in (p.impedance.mass, p.impedance.damping, p.impedance.stiffness))
    a, b, fmax = float(p.barrier.a), float(p.barrier.b), float(p.barrier.force_max)
    lam = np.asarray(p.observer.gain)
    n_c = np.asarray(sc.plant.normal)
    p_e = np.asarray(sc.plant.origin)
    k_env = float(sc.plant.normal_stiffness)
    ref = np.asarray(sc.reference.pose)
    f_d = np.asarray(sc.reference.force)
    r_ref = np.asarray(sc.reference.orientation_frame)
    d.qpos[:] = np.asarray(sc.q0)
    d.qvel[:] = np.asarray(sc.qd0)
    z = -lam * d.qvel
    mass = np.zeros((6, 6))
    jp, jr, jdp, jdr = (np.zeros((3, 6)) for _ in range(4))
    peak = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_forward(m, d)
        qd = d.qvel.copy()
        mujoco.mj_fullM(m, d, mass)
        bias = d.qfrc_bias.copy()
        mujoco.mj_jacSite(m, d, jp, jr, 0)
        mujoco.mj_jacDot(m, d, jdp, jdr, d.site_xpos[0], m.site_bodyid[0])
        pos, rot = d.site_xpos[0].copy(), d.site_xmat[0].reshape(3, 3)
        rpy = _rpy(r_ref.T @ rot)
        e = _e(rpy)
        jac = np.vstack([jp, np.linalg.solve(e, r_ref.T @ jr)])
        vel = jac @ qd
        acc0 = np.concatenate([jdp @ qd, np.linalg.solve(e, r_ref.T @ (jdr @ qd) - _e_dot(rpy, vel[3:]) @ vel[3:])])
        zeta = np.concatenate([pos, rpy])
        tau_ext = -(z + lam * qd)  # NDOB estimate
        f_ext = np.linalg.solve(jac.T, tau_ext)
        cmd = (f_d - f_ext - dd * vel - kd * (zeta - ref)) / md
        tau_d = mass @ np.linalg.solve(jac, cmd - acc0) + bias + tau_ext
        # FCCBF half-space g^T tau <= beta, QP with the task metric by a general solver
        s = n_c @ (pos - p_e)
        g = np.linalg.solve(mass, jp.T @ n_c)
        beta = a * (fmax / k_env - s) - b * (n_c @ vel[:3]) - n_c @ acc0[:3] + g @ (bias + tau_ext)
        minv_jt = np.linalg.solve(mass, jac.T)
        w = minv_jt @ minv_jt.T + 1e-12 * np.eye(6)
        tau = quadprog.solve_qp(w, w @ tau_d, -g[:, None], np.array([-beta]), 0)[0]
        # observer update and plant step with the contact spring
        z = z + sc.dt * lam * np.linalg.solve(mass, bias - tau - lam * qd - z)
        force = k_env * max(s, 0.0) * n_c
        peak = max(peak, k_env * max(s, 0.0))
        d.qfrc_applied[:] = tau - jp.T @ force
        mujoco.mj_step(m, d)
    elapsed = time.perf_counter() - t0
    return steps / elapsed, peak
