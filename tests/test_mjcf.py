"""The generated MJCF against MuJoCo's C engine (same inertia values)."""

import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.robots.mjcf import arm_to_mjcf, mujoco_compatible

mujoco = pytest.importorskip("mujoco")


def test_mujoco_matches_analytic_model():
    arm = mujoco_compatible(fj.puma560())
    # only the published values MuJoCo refuses were changed
    changed = np.abs(np.asarray(arm.inertia) - np.asarray(fj.puma560().inertia)).max(axis=(1, 2)) > 0
    assert list(np.nonzero(changed)[0]) == [0, 2]
    m = mujoco.MjModel.from_xml_string(arm_to_mjcf(arm))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    for _ in range(25):
        q, qd = rng.uniform(-np.pi, np.pi, 6), rng.normal(size=6)
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        mass = np.zeros((6, 6))
        mujoco.mj_fullM(m, d, mass)
        jp, jr = np.zeros((3, 6)), np.zeros((3, 6))
        mujoco.mj_jacSite(m, d, jp, jr, 0)
        dyn = fj.arm_dynamics(arm, q, qd)
        np.testing.assert_allclose(mass, dyn.mass, atol=1e-10, rtol=0)
        np.testing.assert_allclose(d.qfrc_bias, dyn.bias, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.vstack([jp, jr]), dyn.jacobian, atol=1e-10, rtol=0)
        np.testing.assert_allclose(d.site_xpos[0], dyn.tool_pose[:3, 3], atol=1e-10, rtol=0)
        np.testing.assert_allclose(d.site_xmat[0].reshape(3, 3), dyn.tool_pose[:3, :3], atol=1e-10, rtol=0)
