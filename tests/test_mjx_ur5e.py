"""The UR5e in MuJoCo MJX (needs mujoco + mujoco-mjx 3.17.0): its own file so that the MJX compiles of
this and ``test_mjx.py`` go to different pytest-xdist workers (``--dist loadfile``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

import fccbf_jax as fj  # noqa: E402
from fccbf_jax.sim.mjx_plant import load_mjcf  # noqa: E402
from fccbf_jax.apps.mjx_scenarios import ur5e_scenario  # noqa: E402
from fccbf_jax.apps.reproduce_mjx import _mjx_run  # noqa: E402


@pytest.fixture(autouse=True)
def _mjx_rank_promotion():
    """MuJoCo's MJX code broadcasts across ranks; the strict setting is for our code."""
    with jax.numpy_rank_promotion("allow"):
        yield


@pytest.mark.extended     # 275 s of a CI worker for its own MJX compile; docs/mjx.md keeps its figures
def test_fcscc_holds_the_limit_on_the_ur5e_in_mjx():
    """FCSCC on the UR5e in MJX; the unfiltered impedance controller is the same compiled loop with a
    limit far above any force (the barrier never binds), so one MJX program serves both."""
    from fccbf_jax.apps.mjx_scenarios import UR5E_MJCF

    ur = ur5e_scenario()
    marm, _ = load_mjcf(UR5E_MJCF, "tool")  # any MJCF file and site name
    steps = 800
    p = ur.params["fcscc"]
    unfiltered = p.replace(barrier=p.barrier.replace(force_max=jnp.asarray(1e6)))
    peak = {}
    for key, gains in (("impedance", unfiltered), ("fcscc", p)):
        tr = _mjx_run(marm, gains, ur.belief, ur.reference, ur.q0, ur.qd0, config=fj.CONTROLLERS["fcscc"],
                      steps=steps, contact="spring", spring=ur.plant)
        peak[key] = float(np.max(tr.force_normal))
        assert np.all(np.isfinite(np.asarray(tr.pose)))
        assert not np.any(np.asarray(tr.status) & fj.NONFINITE)
    assert peak["impedance"] > 1.05 * ur.force_max
    assert peak["fcscc"] <= ur.force_max + 1e-4
    assert peak["fcscc"] > 0.9 * ur.force_max
