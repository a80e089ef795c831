"""The controller boundary: status bits and a defined torque for every input (fccbf_jax.status)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs

import fccbf_jax as fj
from fccbf_jax import status as st

from conftest import RUN


@functools.lru_cache(maxsize=None)
def _setup(key):
    sc = fj.paper_scenario("simulation")
    cfg = fj.CONTROLLERS[key]
    ts = jax.jit(lambda q, qd: fj.task_state(sc.robot, q, qd, sc.reference.orientation_frame))
    # parameters, belief and dt traced: one compile per controller serves every test below
    step = jax.jit(lambda p, b, s, t, f, dt: fj.controller_step(p, b, cfg, s, t, sc.reference, f, dt))
    return sc, cfg, ts, step


def _first_step(key, force=np.zeros(3), params=None, belief=None, dt=1e-3, ts=None):
    sc, cfg, task, step = _setup(key)
    params = sc.params[key] if params is None else params
    belief = sc.belief if belief is None else belief
    ts0 = task(sc.q0, sc.qd0)
    state = fj.controller_init(params, cfg, ts0)
    return step(params, belief, state, ts0 if ts is None else ts, jnp.asarray(force, jnp.float64), dt)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_nonfinite_measured_force_holds_the_last_finite_force(bad):
    sc, cfg, task, step = _setup("fcscc")
    p, ts = sc.params["fcscc"], task(sc.q0, sc.qd0)
    state = fj.controller_init(p, cfg, ts)
    good = np.array([0.0, 0.0, 12.0])
    state, out_good = step(p, sc.belief, state, ts, good, 1e-3)
    assert not np.asarray(out_good.status) & st.NONFINITE_INPUT
    _, out = step(p, sc.belief, state, ts, np.array([0.0, bad, 3.0]), 1e-3)
    assert np.asarray(out.status) & st.NONFINITE_INPUT
    np.testing.assert_array_equal(np.asarray(out.force), good)  # the last finite force
    np.testing.assert_allclose(np.asarray(out.tau), np.asarray(out_good.tau))  # same state, same force
    # outside jit too: the eager step gives the same defined answer
    _, eager = fj.controller_step(p, sc.belief, cfg, state, ts, sc.reference, jnp.array([bad, 0.0, 0.0]), 1e-3)
    assert np.all(np.isfinite(np.asarray(eager.tau))) and np.asarray(eager.status) & st.NONFINITE_INPUT


@pytest.mark.parametrize("key", ["fcscc", "fcscc_ndob"])
@pytest.mark.parametrize("field", ["pose", "velocity", "jacobian", "mass", "bias", "qd"])
def test_a_nonfinite_task_state_holds_the_last_torque(key, field):
    sc, cfg, task, step = _setup(key)
    p, ts = sc.params[key], task(sc.q0, sc.qd0)
    state = fj.controller_init(p, cfg, ts)
    state, first = step(p, sc.belief, state, ts, np.zeros(3), 1e-3)
    bad = getattr(ts, field)
    bad_ts = ts._replace(**{field: bad.at[(0,) * bad.ndim].set(jnp.nan)})
    new_state, out = step(p, sc.belief, state, bad_ts, np.zeros(3), 1e-3)
    status = int(out.status)
    assert status & st.NONFINITE_INPUT and status & st.HOLD, fj.describe_status(status)
    np.testing.assert_array_equal(np.asarray(out.tau), np.asarray(first.tau))
    # the observer is not fed the bad sample
    np.testing.assert_array_equal(np.asarray(new_state.observer.z), np.asarray(state.observer.z))


def test_the_first_held_torque_is_the_initial_bias_torque():
    sc, cfg, task, step = _setup("fcscc")
    ts = task(sc.q0, sc.qd0)
    state = fj.controller_init(sc.params["fcscc"], cfg, ts)
    _, out = step(sc.params["fcscc"], sc.belief, state, ts._replace(mass=ts.mass * jnp.nan), np.zeros(3), 1e-3)
    np.testing.assert_allclose(np.asarray(out.tau), np.asarray(ts.bias))  # gravity hold


def _barrier(p, **kw):
    return p.replace(barrier=p.barrier.replace(**kw))


@pytest.mark.parametrize("change", [
    dict(b=1.0),  # complex roots
    dict(a=-300.0),
    dict(force_max=0.0),
    dict(smoothing=-1.0),
    dict(force_margin=np.nan),
])
def test_inadmissible_barrier_gains_set_a_bit_inside_jit(change):
    sc = fj.paper_scenario("simulation")
    _, out = _first_step("fcscc", params=_barrier(sc.params["fcscc"], **change))
    assert int(out.status) & st.INADMISSIBLE_PARAMS
    _, ok = _first_step("fcscc")
    assert not int(ok.status) & st.WARNING_BITS


def test_inadmissible_impedance_observer_and_belief_set_the_bit():
    sc = fj.paper_scenario("simulation")
    p = sc.params["fcscc_ndob"]
    neg = p.replace(impedance=p.impedance.replace(damping=-p.impedance.damping))
    zero_obs = p.replace(observer=p.observer.replace(gain=p.observer.gain.at[0].set(0.0)))
    for params in (neg, zero_obs):
        assert int(_first_step("fcscc_ndob", params=params)[1].status) & st.INADMISSIBLE_PARAMS
    soft = sc.belief.replace(surface=sc.belief.surface.replace(stiffness=jnp.zeros(3)))
    assert int(_first_step("fcscc", belief=soft)[1].status) & st.INADMISSIBLE_PARAMS


@pytest.mark.parametrize("dt", [0.0, -1e-3, np.nan])
def test_a_bad_sample_time_sets_a_bit(dt):
    _, out = _first_step("fcscc_ndob", dt=dt)
    assert int(out.status) & st.BAD_SAMPLE_TIME
    assert np.all(np.isfinite(np.asarray(out.tau)))


def test_the_observer_stability_bit_is_the_eigenvalue_test():
    """``dt max eig(Lambda M^-1) >= 2`` as a Cholesky of ``M - dt/2 Lambda``: checked against numpy's eigvalsh."""
    from fccbf_jax.linalg import is_positive_definite

    rng = np.random.default_rng(3)
    n = 2000
    a = rng.normal(size=(n, 6, 6))
    mass = a @ np.swapaxes(a, 1, 2) + 0.05 * np.eye(6)
    lam = rng.uniform(1.0, 500.0, size=(n, 6))
    root = np.sqrt(lam)
    fastest = np.array([np.linalg.eigvalsh(r[:, None] * np.linalg.inv(m) * r[None, :])[-1]
                        for r, m in zip(root, mass)])
    dt = rng.uniform(1.0, 3.0, size=n) / fastest  # dt * fastest spread over [1, 3] around the threshold 2
    pd = np.asarray(jax.jit(jax.vmap(is_positive_definite))(mass - 0.5 * dt[:, None, None] * jax.vmap(jnp.diag)(lam)))
    clear = np.abs(dt * fastest - 2) > 1e-9
    assert clear.sum() > 1900 and 0.3 < pd.mean() < 0.7
    np.testing.assert_array_equal(pd[clear], (dt * fastest < 2)[clear])


def test_observer_bits():
    sc = fj.paper_scenario("simulation")
    p = sc.params["fcscc_ndob"]
    assert not int(_first_step("fcscc_ndob")[1].status) & (st.OBSERVER_UNSTABLE | st.OBSERVER_SLOW)
    # max eig(Lambda M^-1) is 583.6 1/s at q0: dt = 3 ms gives 1.75 (stable), with 1.2 Lambda 2.10 (not)
    assert not int(_first_step("fcscc_ndob", dt=3e-3)[1].status) & st.OBSERVER_UNSTABLE
    fast = p.replace(observer=p.observer.replace(gain=1.2 * p.observer.gain))
    assert int(_first_step("fcscc_ndob", params=fast, dt=3e-3)[1].status) & st.OBSERVER_UNSTABLE
    # the eager check refuses what the bit flags
    with pytest.raises(fj.ValidationError, match="observer.gain"):
        fj.rollout(sc.robot, fast, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,
                   config=fj.CONTROLLERS["fcscc_ndob"], steps=2, dt=3e-3, engine="vmap")
    stiff = sc.belief.replace(surface=sc.belief.surface.replace(stiffness=sc.plant.stiffness.at[2].set(1e6)))
    assert int(_first_step("fcscc_ndob", belief=stiff)[1].status) & st.OBSERVER_SLOW


def test_rollout_bits_inside_jit(sim):
    """Run (jitted, nothing validated): complex roots exceed F_max with the bit set; dt = 0 freezes, flagged;
    NDOB on a 1e6 N/m surface stalls short of F_d, flagged OBSERVER_SLOW."""
    sc, trajs, _ = sim
    cfg = fj.CONTROLLERS["fcscc"]
    tr = RUN(sc.robot, _barrier(sc.params["fcscc"], b=1.0), sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,
             config=cfg, steps=sc.steps, dt=sc.dt)
    assert np.max(np.asarray(tr.force_normal)) > 1.5 * sc.force_max
    assert np.all(np.asarray(tr.status) & st.INADMISSIBLE_PARAMS)
    ok = np.bitwise_or.reduce(np.asarray(trajs["fcscc"].status))
    assert not ok & (st.INADMISSIBLE_PARAMS | st.BAD_SAMPLE_TIME | st.NONFINITE_INPUT | st.HOLD)

    frozen = RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,
                 config=cfg, steps=sc.steps, dt=0.0)
    assert np.all(np.asarray(frozen.status) & st.BAD_SAMPLE_TIME)
    np.testing.assert_array_equal(np.asarray(frozen.q)[-1], np.asarray(sc.q0))

    ndob = fj.CONTROLLERS["fcscc_ndob"]
    plant = sc.plant.replace(stiffness=sc.plant.stiffness.at[2].set(1e6))
    tr = RUN(sc.robot, sc.params["fcscc_ndob"], fj.exact_belief(plant), plant, sc.reference, sc.q0, sc.qd0,
             config=ndob, steps=sc.steps, dt=sc.dt)
    assert np.max(np.asarray(tr.force_normal)) < 0.9 * sc.force_desired  # the stall documented in status.py
    assert np.all(np.asarray(tr.status) & st.OBSERVER_SLOW)
    assert not np.any(np.asarray(trajs["fcscc_ndob"].status) & st.OBSERVER_SLOW)  # 250 N/m: not slow


def test_describe_status():
    assert fj.describe_status(st.HOLD | st.NONFINITE_INPUT) == ["NONFINITE_INPUT", "HOLD"]
    assert fj.describe_status(np.array([st.FILTER_ACTIVE, 0, st.NONFINITE])) == ["NONFINITE", "FILTER_ACTIVE"]
    assert fj.describe_status(0) == []


# -- property: whatever comes in, the torque is finite, and a non-finite input is flagged ------------------------

_reals = hs.one_of(hs.floats(-1e3, 1e3), hs.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e12, -1e12]))
_gains = hs.one_of(hs.floats(-10.0, 1e4), hs.sampled_from([np.nan, np.inf, 0.0, 1e12]))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(key=hs.sampled_from(["fcscc", "fcscc_ndob"]),
       q=hs.lists(_reals, min_size=6, max_size=6), qd=hs.lists(_reals, min_size=6, max_size=6),
       force=hs.lists(_reals, min_size=3, max_size=3),
       a=_gains, b=_gains, f_max=_gains, kd=_gains, lam=_gains, dt=hs.sampled_from([1e-3, 0.0, np.nan, 0.05]))
def test_property_finite_torque_or_a_status_bit(key, q, qd, force, a, b, f_max, kd, lam, dt):
    sc, cfg, task, step = _setup(key)
    p = sc.params[key]
    p = p.replace(barrier=p.barrier.replace(a=jnp.float64(a), b=jnp.float64(b), force_max=jnp.float64(f_max)),
                  impedance=p.impedance.replace(stiffness=p.impedance.stiffness.at[2].set(kd)),
                  observer=p.observer.replace(gain=p.observer.gain.at[0].set(lam)))
    ts = task(jnp.asarray(q, jnp.float64), jnp.asarray(qd, jnp.float64))
    state = fj.controller_init(p, cfg, task(sc.q0, sc.qd0))
    _, out = step(p, sc.belief, state, ts, jnp.asarray(force, jnp.float64), dt)
    tau, status = np.asarray(out.tau), int(out.status)
    assert np.all(np.isfinite(tau)), fj.describe_status(status)  # a defined torque, always
    inputs = np.concatenate([q, qd, force if cfg.force_source == "sensor" else []])
    if not np.all(np.isfinite(inputs)) or not np.all(np.isfinite(np.asarray(out.tau_nominal))):
        assert status & (st.NONFINITE_INPUT | st.HOLD | st.INADMISSIBLE_PARAMS), fj.describe_status(status)
    # XLA on a CPU flushes subnormal numbers to zero: a gain below the smallest normal float is not > 0 there
    tiny = np.finfo(np.float64).tiny
    params_ok = (np.isfinite([a, b, f_max, kd]).all() and a >= tiny and b >= tiny and b * b >= 4 * a
                 and f_max >= tiny and kd >= tiny)
    if cfg.force_source == "observer":
        params_ok = params_ok and np.isfinite(lam) and lam >= tiny
    assert bool(status & st.INADMISSIBLE_PARAMS) == (not params_ok)
    assert bool(status & st.BAD_SAMPLE_TIME) == (not (np.isfinite(dt) and dt > 0))
