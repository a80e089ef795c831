"""Bad input gets a clear error naming the parameter and its accepted range."""

import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj


@pytest.fixture(scope="module")
def sc():
    return fj.paper_scenario("simulation")


def _go(sc, params=None, plant=None, q0=None, qd0=None, dt=1e-3, ref=None, belief=None):
    cfg = fj.CONTROLLERS["fcscc"]
    return fj.rollout(sc.robot, params or sc.params["fcscc"], belief or sc.belief, plant or sc.plant, ref or sc.reference,
                      sc.q0 if q0 is None else q0, sc.qd0 if qd0 is None else qd0, config=cfg, steps=1, dt=dt, engine="vmap")


def _with(p, **kw):
    parts = {"impedance": p.impedance, "barrier": p.barrier, "observer": p.observer}
    for key, val in kw.items():
        group, field = key.split("__")
        parts[group] = parts[group].replace(**{field: val})
    return p.replace(**parts)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(impedance__stiffness=-jnp.ones(6)), r"impedance.stiffness: accepted range is > 0"),
        (dict(impedance__mass=jnp.zeros(6)), r"impedance.mass: accepted range is > 0"),
        (dict(impedance__damping=jnp.ones(5)), r"impedance.damping: expected shape \(6,\)"),
        (dict(barrier__force_max=jnp.asarray(0.0)), r"force_max.*> 0"),
        (dict(barrier__a=jnp.asarray(400.0)), r"complex roots.*b >= 2 sqrt\(a\)"),
        (dict(barrier__b=jnp.asarray(-35.0)), r"a > 0 and b > 0"),
        (dict(observer__gain=-jnp.ones(6)), r"observer.gain.*> 0"),
        (dict(barrier__smoothing=jnp.asarray(-1.0)), r"barrier.smoothing.*>= 0"),
    ],
)
def test_bad_parameters(sc, change, match):
    with pytest.raises(fj.ValidationError, match=match):
        _go(sc, params=_with(sc.params["fcscc"], **change))


def test_bad_environment_and_state(sc):
    with pytest.raises(fj.ValidationError, match=r"plant.stiffness\[2\].*> 0"):
        _go(sc, plant=sc.plant.replace(stiffness=jnp.zeros(3)))
    with pytest.raises(fj.ValidationError, match="belief.surface.stiffness"):
        _go(sc, belief=sc.belief.replace(surface=sc.plant.replace(stiffness=-jnp.ones(3))))
    with pytest.raises(fj.ValidationError, match="rotation"):
        _go(sc, plant=sc.plant.replace(rotation=2 * jnp.eye(3)))
    with pytest.raises(fj.ValidationError, match=r"q0: expected shape \(6,\)"):
        _go(sc, q0=jnp.zeros(5))
    with pytest.raises(fj.ValidationError, match="q0: must be finite"):
        _go(sc, q0=sc.q0.at[0].set(jnp.nan))
    with pytest.raises(fj.ValidationError, match="qd0: must be finite"):
        _go(sc, qd0=jnp.full(6, jnp.inf))
    with pytest.raises(fj.ValidationError, match="dt"):
        _go(sc, dt=0.0)
    with pytest.raises(fj.ValidationError, match=r"reference.pose: expected shape"):
        _go(sc, ref=sc.reference.replace(pose=jnp.zeros(3)))


def test_singular_start_is_refused(sc):
    q_sing = np.asarray(sc.q0).copy()
    q_sing[4] = 0.0  # Puma wrist singularity: joints 4 and 6 aligned
    with pytest.raises(fj.ValidationError, match="Jacobian is singular"):
        _go(sc, q0=jnp.asarray(q_sing))


def test_static_options_are_checked():
    with pytest.raises(ValueError, match="force_source"):
        fj.ControllerConfig(force_source="camera")
    with pytest.raises(ValueError, match="metric"):
        fj.ControllerConfig(metric="l1")
    with pytest.raises(ValueError, match="scenario"):
        fj.paper_scenario("lab")
    for bad, match in [(dict(joint_position_limits=(1.0, 2.0)), "joint_position_limits"),
                       (dict(joint_position_limits=((0.0, 1.0), (0.0, 2.0))), "q_min < q_max"),
                       (dict(joint_position_limits="urdf"), "joint_position_limits"),
                       (dict(joint_velocity_limit=(1.0, -2.0)), "joint_velocity_limit"),
                       (dict(joint_barrier_rate=0.0), "joint_barrier_rate")]:
        with pytest.raises(ValueError, match=match):
            fj.ControllerConfig(**bad)
    ok = fj.ControllerConfig(joint_position_limits=([-1.0, -np.inf], [1.0, np.inf]), joint_velocity_limit=[2.0, 3.0])
    assert ok.joint_position_limits == ((-1.0, -np.inf), (1.0, np.inf)) and hash(ok)   # tuples: static, hashable


@pytest.mark.parametrize("fused", [False, True])
def test_batch_rollout_refuses_bad_integrator_options_on_both_paths(sc, fused):
    batch = fj.contact_batch(sc, jnp.array([300.0, 500.0]))
    p, cfg = sc.params["fcscc_ndob"], fj.CONTROLLERS["fcscc_ndob"]
    run = lambda **kw: fj.batch_rollout(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=3,  # noqa: E731
                                        dt=sc.dt, fused=fused, **kw)
    with pytest.raises(fj.ValidationError, match="integrator must be one of"):
        run(integrator="bogus")
    with pytest.raises(fj.ValidationError, match="substeps must be >= 1"):
        run(substeps=0)


def test_a_singular_start_is_refused_and_a_regular_one_is_not(sc):
    # the Puma 560's wrist at q5 = 0: joints 4 and 6 aligned (the check's Jacobian is one compiled program)
    with pytest.raises(fj.ValidationError, match="q0: the Jacobian is singular there"):
        fj.validation.check_state(sc.robot, np.zeros(6), np.zeros(6))
    fj.validation.check_state(sc.robot, sc.q0, sc.qd0)
