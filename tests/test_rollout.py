"""Closed-loop behaviour of the paper's scenarios, batching and retracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from conftest import RUN

# At 1 kHz the sampled barrier overshoots F_max by at most 4e-8 N in these
# scenarios (measured; see docs/reproduce.md). Asserted with margin:
DISCRETISATION_TOL_N = 1e-4


def test_impedance_overshoots_well_above_fmax(sim):
    sc, trajs, summ = sim
    assert summ["impedance"]["peak_force_N"] > 1.5 * sc.force_max  # 92.6 N measured
    assert not summ["impedance"]["diverged"]


@pytest.mark.parametrize("key", ["fcscc", "fcscc_ndob"])
def test_fcscc_respects_fmax_and_converges_to_fd(sim, key):
    sc, trajs, summ = sim
    f = np.asarray(trajs[key].force_normal)
    assert f.max() <= sc.force_max + DISCRETISATION_TOL_N
    np.testing.assert_allclose(f[-1], sc.force_desired, rtol=1e-3)
    assert summ[key]["settling_time_s"] is not None and summ[key]["settling_time_s"] < 1.0
    assert summ[key]["max_tangential_drift_m"] < 0.005


@pytest.mark.parametrize("key", ["fcscc", "fcscc_ndob"])
def test_experiment_limit_of_10N_holds(experiment, key):
    sc, trajs, summ = experiment
    assert sc.force_max == 10.0
    f = np.asarray(trajs[key].force_normal)
    assert f.max() <= 10.0 + DISCRETISATION_TOL_N
    assert f[-1] > 9.9  # converges towards F_d = F_max (slow pole -2.9/s with the NDOB gains)
    assert summ["impedance"]["peak_force_N"] > 12.0


def test_simulate_takes_a_scenario_whole(experiment):
    """fj.simulate(scenario, controller): the reproduce job's rollout (the same compiled program, the same
    trajectory), without a static-argument tuple; bad input named."""
    sc, trajs, _ = experiment
    tr = fj.simulate(sc, "fcscc_ndob", engine="vmap")
    np.testing.assert_array_equal(np.asarray(tr.force_normal), np.asarray(trajs["fcscc_ndob"].force_normal))
    with pytest.raises(fj.ValidationError, match="controller: accepted values"):
        fj.simulate(sc, "fcscc_robust")
    with pytest.raises(fj.ValidationError, match="scenario: expected a Scenario"):
        fj.simulate("experiment")


def test_ndob_estimate_converges_to_true_force(sim, experiment):
    for sc, trajs, _ in (sim, experiment):
        tr = trajs["fcscc_ndob"]
        t = np.asarray(tr.time)
        err = np.abs(np.asarray(tr.force_used_normal) - np.asarray(tr.force_normal))
        late = t > 2.5
        assert err[late].max() < 0.01 * sc.force_max
        # the full 3-D estimate too (frictionless plane: no tangential force)
        np.testing.assert_allclose(tr.force_used[-1], tr.force[-1], atol=0.01 * sc.force_max)


def test_literal_torque_metric_fails_on_the_puma(sim):
    """The paper's Euclidean torque metric drives the arm away and loses it (docs/reproduce.md: QP metric)."""
    _, _, summ = sim
    s = summ["fcscc_torque_metric"]
    assert s["diverged"] and s["max_tangential_drift_m"] > 0.1, s
    assert summ["fcscc"]["max_tangential_drift_m"] < 0.01


def test_wrist_singularity_on_the_paper_path_is_flagged(sim):
    sc, trajs, _ = sim
    st = np.asarray(trajs["fcscc"].status)
    flagged = (st & fj.SINGULAR_JACOBIAN) > 0
    assert 0 < flagged.sum() < 50
    t = np.nonzero(flagged)[0] * float(sc.dt)      # q5 crosses 0 near t = 0.13 s (docs/conventions.md)
    assert 0.12 < t.min() and t.max() < 0.14, t
    q5 = np.asarray(trajs["fcscc"].q)[:, 4]
    assert np.abs(q5[flagged]).max() < 0.01


def test_integrators_agree(sim):
    sc, trajs, _ = sim
    steps = 400
    cfg = fj.CONTROLLERS["fcscc"]
    p = sc.params["fcscc"]
    rk4 = RUN(sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=steps, integrator="rk4")
    eul = np.asarray(trajs["fcscc"].force_normal)[:steps]
    np.testing.assert_allclose(rk4.force_normal, eul, atol=0.5)  # within 1 % of F_max


def test_new_gain_values_do_not_recompile(sim):
    sc, _, _ = sim
    traces = []

    def counted(params, k):
        traces.append(1)
        return fj.rollout(sc.robot, params, sc.belief, sc.plant.replace(stiffness=k), sc.reference, sc.q0, sc.qd0,
                          config=fj.CONTROLLERS["fcscc_ndob"], steps=50, engine="vmap")

    f = jax.jit(counted)
    p = sc.params["fcscc_ndob"]
    k = sc.plant.stiffness
    f(p, k)
    p2 = p.replace(
        impedance=p.impedance.replace(damping=p.impedance.damping * 1.5),
        barrier=p.barrier.replace(a=p.barrier.a * 0.5, force_max=p.barrier.force_max + 1.0),
        observer=p.observer.replace(gain=p.observer.gain * 2.0),
    )
    out = f(p2, k * 2.0)
    assert len(traces) == 1
    assert np.all(np.isfinite(out.force_normal))


def test_vmapped_batch_over_stiffness(sim):
    sc, trajs, _ = sim
    ks = jnp.array([150.0, 250.0, 400.0])
    cfg = fj.CONTROLLERS["fcscc"]
    steps = 300

    def one(k):
        stiff = jnp.stack([0.0 * k, 0.0 * k, k])
        return RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant.replace(stiffness=stiff), sc.reference,
                   sc.q0, sc.qd0, config=cfg, steps=steps)

    batch = jax.jit(jax.vmap(one))(ks)
    assert batch.force_normal.shape == (3, steps)
    # the 250 N/m member equals the single run
    np.testing.assert_allclose(batch.force_normal[1], np.asarray(trajs["fcscc"].force_normal)[:steps], atol=1e-9)
    # a stiffer true surface than the model (250) breaks the position barrier's limit: the known fragility
    assert float(batch.force_normal[2].max()) > sc.force_max


def test_nonfinite_state_is_flagged_inside_jit(sim):
    sc, _, _ = sim
    cfg = fj.CONTROLLERS["fcscc"]

    @jax.jit
    def go(q0):  # q0 is a tracer: validation cannot see the NaN
        return fj.rollout(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, q0, sc.qd0, config=cfg, steps=20, engine="vmap")

    tr = go(sc.q0.at[2].set(jnp.nan))
    assert np.all(np.asarray(tr.status) & fj.NONFINITE)
    # the state is frozen where it failed (here: the bad start), not integrated on
    np.testing.assert_array_equal(np.asarray(tr.q), np.broadcast_to(np.asarray(tr.q)[0], tr.q.shape))


def test_divergence_is_flagged_not_silent(sim):
    sc, _, _ = sim
    cfg = fj.CONTROLLERS["fcscc_ndob"]
    # dt = 5 ms makes the explicit-Euler observer unstable on this arm
    p = sc.params["fcscc_ndob"]
    with pytest.raises(fj.ValidationError, match="observer.gain"):
        fj.rollout(sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=10, dt=0.02, engine="vmap")
    tr = jax.jit(lambda dt: fj.rollout(sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg,
                                       steps=600, dt=dt, engine="vmap"))(0.005)
    st = np.bitwise_or.reduce(np.asarray(tr.status))
    assert st & fj.NONFINITE
    assert np.all(np.isfinite(np.asarray(tr.q)))


def test_float32_rollout_runs(sim):
    sc64, trajs, _ = sim
    sc = fj.paper_scenario("simulation", dtype=jnp.float32)
    cfg = fj.CONTROLLERS["fcscc"]
    tr = RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=600)
    assert tr.force_normal.dtype == jnp.float32
    ref = np.asarray(trajs["fcscc"].force_normal)[:600]
    np.testing.assert_allclose(tr.force_normal, ref, atol=0.05 * sc64.force_max)
    assert float(tr.force_normal.max()) <= sc64.force_max + 0.05
