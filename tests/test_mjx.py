"""MuJoCo MJX as an independent plant (needs mujoco + mujoco-mjx 3.17.0).

MJX on a CPU compiles in ~30 s a configuration and runs ~200 steps/s, so the
horizons here are short; `fccbf-jax mjx` runs the full 3 s scenarios.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco.mjx")

import fccbf_jax as fj  # noqa: E402
from fccbf_jax.robots.mjcf import arm_to_mjcf  # noqa: E402
from fccbf_jax.sim.mjx_plant import load_mjcf, mjx_rollout, mjx_task_state  # noqa: E402
from fccbf_jax.apps.mjx_scenarios import puma_mjx  # noqa: E402
from fccbf_jax.apps.reproduce_mjx import _mjx_run  # noqa: E402
from conftest import RUN  # noqa: E402


@pytest.fixture(autouse=True)
def _mjx_rank_promotion():
    """MuJoCo's MJX code broadcasts across ranks; the strict setting is for our code."""
    with jax.numpy_rank_promotion("allow"):
        yield


@pytest.fixture(scope="module")
def puma_spring():
    sc, arm, xml, _ = puma_mjx("simulation", "spring")
    marm, _ = load_mjcf(xml)
    return sc, arm, marm


def test_mjx_inputs_equal_the_analytic_model(puma_spring):
    from mujoco import mjx

    sc, arm, marm = puma_spring
    frame = sc.reference.orientation_frame
    d0 = mjx.make_data(marm.model)
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.uniform(-np.pi, np.pi, (16, 6)))
    qd = jnp.asarray(rng.normal(size=(16, 6)))
    got = jax.jit(jax.vmap(lambda a, b: mjx_task_state(marm, mjx.forward(marm.model, d0.replace(qpos=a, qvel=b)),
                                                       frame)))(q, qd)
    # the DH model with the same inertia values; FK and geometric Jacobian too
    want = jax.vmap(lambda a, b: fj.task_state(arm, a, b, frame))(q, qd)
    dyn = jax.vmap(lambda a, b: fj.arm_dynamics(arm, a, b))(q, qd)
    for field in ("mass", "bias", "jacobian", "jdot_qd", "velocity"):
        np.testing.assert_allclose(getattr(got, field), getattr(want, field), atol=1e-10, rtol=0, err_msg=field)
    # pose: compare positions and rotations (the rpy coordinates wrap far from the task)
    np.testing.assert_allclose(got.pose[:, :3], dyn.tool_pose[:, :3, 3], atol=1e-10)


def test_closed_loop_with_spring_matches_analytic_plant(puma_spring):
    sc, arm, marm = puma_spring
    steps = 350  # covers the impedance controller's first peak at 0.22 s
    for key in ("impedance", "fcscc_ndob"):
        cfg = fj.CONTROLLERS[key]
        tm = _mjx_run(marm, sc.params[key], sc.belief, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                      contact="spring", spring=sc.plant)
        ta = RUN(arm, sc.params[key], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps)
        fm, fa = np.asarray(tm.force_normal), np.asarray(ta.force_normal)
        np.testing.assert_allclose(fm.max(), fa.max(), rtol=5e-3)
        np.testing.assert_allclose(fm[-1], fa[-1], rtol=5e-3)
        # one loop for both plants: the same record, status bits included
        assert set(tm._fields) == set(ta._fields) and tm.status.dtype == np.int32
        assert not np.any(np.asarray(tm.status) & fj.NONFINITE)
    assert fa.max() <= sc.force_max + 1e-4
    # the loop's NaN guard serves MJX too (same compiled loop, a surface of 1e9 N/m: explicit Euler
    # diverges after contact): the bit is set from the first non-finite sample on, the state stays finite
    stiff = sc.plant.replace(stiffness=jnp.asarray([0.0, 0.0, 1e9]))
    tm = _mjx_run(marm, sc.params[key], sc.belief, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                  contact="spring", spring=stiff)
    bad = (np.asarray(tm.status) & fj.NONFINITE) != 0
    assert bad.any() and not bad[0] and np.all(bad[np.argmax(bad):])
    assert np.all(np.isfinite(np.asarray(tm.q)))


def test_shipped_ur5e_mjcf_is_generated_from_its_table():
    from fccbf_jax.apps.mjx_scenarios import UR5E_MJCF, ur5e

    text = open(UR5E_MJCF).read()
    assert text.split("-->\n", 1)[1] == arm_to_mjcf(ur5e(), timestep=1e-3)


def test_vmapped_batch_and_gradient_through_mjx(puma_spring):
    sc, arm, marm = puma_spring
    cfg = fj.CONTROLLERS["impedance"]
    steps = 120

    def cost(k_d, k_env):
        p = sc.params["impedance"]
        p = p.replace(impedance=p.impedance.replace(stiffness=jnp.full(6, k_d)))
        plant = sc.plant.replace(stiffness=jnp.stack([0 * k_env, 0 * k_env, k_env]))
        tr = mjx_rollout(marm, p, sc.belief, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps, contact="spring",
                         spring=plant)
        return jnp.mean(tr.force_normal) + jnp.mean(tr.pose[:, 2])

    ks = jnp.asarray([200.0, 400.0])
    batch = jax.jit(jax.vmap(lambda k: cost(200.0, k)))(ks)
    assert batch.shape == (2,) and batch[1] > batch[0]  # a stiffer surface pushes back harder
    f = jax.jit(lambda x: cost(x, 250.0))
    fwd = jax.jit(lambda x: jax.jvp(lambda y: cost(y, 250.0), (x,), (1.0,))[1])(200.0)
    eps = 1e-3
    fd = (f(200.0 + eps) - f(200.0 - eps)) / (2 * eps)
    np.testing.assert_allclose(fwd, fd, rtol=1e-5)
    assert abs(float(fwd)) > 0


@pytest.mark.extended     # 460 s of a CI worker (the suite's longest test); docs/mjx.md keeps its figures
def test_the_robust_barrier_holds_the_limit_on_mujocos_own_contact(puma_spring):
    """Issue 27's last row, on the one plant none of us wrote: MuJoCo's soft contact passes a jump of the push
    to the force within the step (docs/robust_barrier.md, "The push bound"). Told only [100, 1000] N/m,
    sensor and NDOB: at most 1.02 F_max, and the force still presses. 1100 steps cover the impact (0.3 s)
    and the NDOB's pull-push-overshoot cycle that reached 51.6 N at 0.99 s without the push bound's rate
    term (778.7 N with the sensor and 107 N with the NDOB before the push bound)."""
    sc, arm, _ = puma_spring
    cfgs = {k: fj.CONTROLLERS[k].replace(barrier="robust") for k in ("fcscc", "fcscc_ndob")}
    told = sc.interval_belief(100.0, 1000.0)
    ta = RUN(arm, sc.params["fcscc"], told, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfgs["fcscc"], steps=3000)
    sc_b, _, xml_b, _ = puma_mjx("simulation", "mujoco", q_cal=np.asarray(ta.q)[-1])
    marm_b, _ = load_mjcf(xml_b)
    for key, cfg in cfgs.items():
        tm = _mjx_run(marm_b, sc_b.params[key], sc_b.interval_belief(100.0, 1000.0), sc_b.reference, sc_b.q0,
                      sc_b.qd0, config=cfg, steps=1100, contact="mujoco")
        f, status = np.asarray(tm.force_normal), np.asarray(tm.status)
        assert not np.any(status & fj.NONFINITE)
        assert f.max() <= 1.02 * sc_b.force_max, (key, f.max())
        assert np.bitwise_or.reduce(status) & fj.status.BELIEF_VIOLATED, key
        assert f[-200:].mean() > 0.5 * sc_b.force_max, (key, f[-200:].mean())


def test_mjx_runs_behind_the_robots_loop_like_the_analytic_plant(puma_spring):
    """The robot's loop (issue 28) wraps the MJX plant as it wraps the analytic one: one sample of
    actuation delay (told) and a torque-rate limit, the sensor FCSCC, the same record on both plants to the
    tolerance of the ideal loop's comparison, the rate limit binding on both: the controller told it holds
    it in its filter (FILTER_LIMITED), so the robot clips nothing (no TORQUE_CLIPPED)."""
    from fccbf_jax.sim.loop import LoopSpec

    sc, arm, marm = puma_spring
    loop = LoopSpec(name="custom", actuation_delay=1, torque_rate_limit=2000.0)
    cfg = fj.CONTROLLERS["fcscc"].replace(actuation_delay=1, torque_rate_limit=2000.0)
    steps = 350
    tm = _mjx_run(marm, sc.params["fcscc"], sc.belief, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
                  contact="spring", spring=sc.plant, loop=loop)
    ta = RUN(arm, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps,
             loop=loop)
    fm, fa = np.asarray(tm.force_normal), np.asarray(ta.force_normal)
    assert fa.max() > 10.0                                   # the contact is reached within the horizon
    np.testing.assert_allclose(fm.max(), fa.max(), rtol=5e-3)
    np.testing.assert_allclose(fm[-1], fa[-1], rtol=5e-3)
    sm, sa = np.asarray(tm.status), np.asarray(ta.status)
    assert np.any(sm & fj.status.FILTER_LIMITED) and np.any(sa & fj.status.FILTER_LIMITED)
    assert not np.any((sm | sa) & fj.status.TORQUE_CLIPPED)
    assert not np.any(sm & fj.NONFINITE)


def test_the_summary_says_when_a_run_diverged():
    """``fccbf-jax mjx``'s summary of a run: a run the loop held after a non-finite step (the NONFINITE bit,
    the pose still finite) counts as diverged, from that sample, with its peak before; a calm run does not."""
    from types import SimpleNamespace

    from fccbf_jax.apps.reproduce_mjx import _peaks
    from fccbf_jax.status import NONFINITE

    t = np.arange(5) * 1e-3
    status = np.array([0, 0, NONFINITE, NONFINITE, NONFINITE], np.int32)
    run = SimpleNamespace(time=t, pose=np.zeros((5, 6)), force_normal=np.array([1.0, 7.0, 3.0, 0.0, 0.0]),
                          status=status)
    p = _peaks(run)
    assert p["finite"] and p["diverged"] and p["diverged_at_s"] == pytest.approx(2e-3)
    assert p["peak_before_divergence_N"] == 7.0 and p["final_force_N"] == 0.0
    calm = _peaks(SimpleNamespace(time=t, pose=np.zeros((5, 6)), force_normal=np.ones(5), status=np.zeros(5, np.int32)))
    assert not calm["diverged"] and "diverged_at_s" not in calm
