"""The force limit when the surface is not what the controller was told (issue 27): the rows of the issue's
table as short-horizon runs of one batch per controller (sensor and NDOB, sec. VI gains, the robust barrier
told [100, 2000] N/m and one fixed belief of 450 N/m, sensor noise 0.1 N), and the BELIEF_VIOLATED flag's
true and false positives on the same batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.sim.batch import batch_rollout, contact_batch

STEPS = 1500          # first contact at about 0.4-0.5 s; 1.5 s covers the impact and the settling to a plateau
NOISE = 0.1
# (name, plant stiffness, surface offset (m, > 0 deeper), tilt (deg), slope (deg), slide (m/s), deep reference,
#  outside the statement?)
ROWS = [
    ("inside, soft", 150.0, 0.0, 0.0, 0.0, 0.0, False, False),
    ("inside, stiff", 1900.0, 0.0, 0.0, 0.0, 0.0, False, False),
    ("stiffer than stated 5x", 10000.0, 0.0, 0.0, 0.0, 0.0, False, True),
    ("10 mm higher than believed, delta 0, deep reference", 1000.0, -0.010, 0.0, 0.0, 0.0, True, True),
    ("tilted 10 deg", 800.0, 0.0, 10.0, 0.0, 0.0, False, True),
    ("5 deg slope, sliding at 5 cm/s", 800.0, 0.0, 0.0, 5.0, 0.05, False, True),
]


def _batch(sc):
    parts = []
    for _, k, off, tilt, slope, slide, deep, _ in ROWS:
        ks = jnp.asarray([k])
        kw = dict(reference="depth", reference_depth=0.02) if deep else {}
        parts.append(contact_batch(
            sc, ks, model_stiffness=jnp.asarray([450.0]), belief_interval=(100.0, 2000.0), belief_offset=0.0,
            surface_offset=jnp.asarray([off]), tilt=jnp.asarray([np.deg2rad(tilt)]), slope=np.deg2rad(slope),
            slide_velocity=None if slide == 0 else jnp.asarray([0.0, slide, 0.0]), **kw))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *parts)


@pytest.fixture(scope="module", params=["fcscc", "fcscc_ndob"])
def world_runs(request):
    key = request.param
    sc = fj.paper_scenario("experiment")
    cfg = fj.CONTROLLERS[key].replace(barrier="robust", singular_damping=0.05)
    p = sc.params[key]
    if key == "fcscc":   # the commands' defaults for a sensor of 0.1 N noise
        p = p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(0.5 * NOISE),
                                                contact_force=jnp.asarray(5 * NOISE)))
    b = _batch(sc)
    noise = None
    if key == "fcscc":
        noise = NOISE * jax.random.normal(jax.random.key(3), (len(ROWS), STEPS, 3))
    tr = jax.jit(lambda b, nz: batch_rollout(sc.robot, p, b, sc.q0, sc.qd0, config=cfg, steps=STEPS, force_noise=nz,
                                             fields=("force_normal", "status"), engine="vmap"))(b, noise)
    return key, sc, np.asarray(tr.force_normal), np.asarray(tr.status)


@pytest.mark.parametrize("row", range(len(ROWS)), ids=[r[0] for r in ROWS])
def test_the_limit_holds_when_the_world_breaks_the_statement(world_runs, row):
    key, sc, f, status = world_runs
    bits = int(np.bitwise_or.reduce(status[row]))
    peak = f[row].max() / sc.force_max
    assert not bits & fj.NONFINITE, fj.describe_status(bits)
    assert peak <= 1.02, (ROWS[row][0], key, peak)
    # no steady state above the limit, and the force does press (a barrier that switched off would sit high,
    # one that lost the surface would sit at 0)
    late = f[row, -200:]
    assert late.max() <= 1.005 * sc.force_max and late.mean() > 0.5 * sc.force_max, (ROWS[row][0], late.mean())


@pytest.mark.parametrize("row", range(len(ROWS)), ids=[r[0] for r in ROWS])
def test_the_flag_says_when_the_truth_left_the_statement(world_runs, row):
    """BELIEF_VIOLATED in every run outside the statement (stiffer than K_hi, a surface earlier than the
    offset bound allows, a slope that raises it) and in none inside it; a tilt of the normal alone is
    followed from the force direction and breaks nothing the barrier was told (it is not flagged)."""
    key, sc, f, status = world_runs
    name, outside = ROWS[row][0], ROWS[row][-1]
    flagged = bool(np.bitwise_or.reduce(status[row]) & fj.status.BELIEF_VIOLATED)
    expected = outside and not name.startswith("tilted")
    assert flagged == expected, (name, key, flagged)


def test_the_real_time_step_gives_the_rollouts_torques_and_bits_on_a_surface_outside_the_statement(tmp_path):
    """The compiled XLA step and the generated C step, fed the rollout's measurements and states on a
    surface 5x stiffer than K_hi (sensor with noise), return the rollout's torques (XLA bit for bit, C to
    1e-12) and its status bits, BELIEF_VIOLATED included."""
    import shutil

    from fccbf_jax.deploy.realtime import RealtimeController

    sc = fj.paper_scenario("experiment")
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust", singular_damping=0.05)
    p = sc.params["fcscc"]
    p = p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(0.05), contact_force=jnp.asarray(0.5)))
    b = contact_batch(sc, jnp.asarray([10000.0]), model_stiffness=jnp.asarray([450.0]), belief_interval=(100.0, 2000.0))
    one = jax.tree_util.tree_map(lambda x: x[0], b)
    steps = 700
    noise = NOISE * jax.random.normal(jax.random.key(5), (steps, 3))
    tr = jax.jit(lambda n: fj.rollout(sc.robot, p, one.belief, one.plant, one.reference, sc.q0, sc.qd0, config=cfg,
                                      steps=steps, force_noise=n, engine="vmap"))(noise)
    bits = np.asarray(tr.status)
    assert np.any(bits & fj.status.BELIEF_VIOLATED) and not np.all(bits & fj.status.BELIEF_VIOLATED)
    ctrl = RealtimeController(p, one.belief, cfg, one.reference, robot=sc.robot, dt=sc.dt)
    q, qd, f = (np.asarray(x) for x in (tr.q, tr.qd, tr.force_used))
    steppers = [ctrl] + ([ctrl.compile_c(build_dir=tmp_path)] if shutil.which("cc") else [])
    for step in steppers:
        state = np.asarray(step.init(q[0], qd[0]) if step is not ctrl else ctrl.init(q[0], qd[0]))
        outs = []
        for k in range(steps):
            out, state = step(state, ctrl.measurement(q[k], qd[k], f[k]))
            outs.append(np.asarray(out))
        outs = np.array(outs)
        if step is ctrl:
            np.testing.assert_array_equal(outs[:, :6], np.asarray(tr.gamma))
        else:
            np.testing.assert_allclose(outs[:, :6], np.asarray(tr.gamma), rtol=1e-12, atol=1e-9)
        rollout_bits = bits & ~(fj.NONFINITE | fj.JOINT_LIMIT)
        np.testing.assert_array_equal(outs[:, 6].astype(np.int64), rollout_bits)
