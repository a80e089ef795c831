"""Batch-minor (lane-wise) evaluation and the one-kernel rollout, against jax.vmap of the same code."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.jaxc.lanes import LaneError, batch_minor
from fccbf_jax.linalg import cholesky_solve, mm, mv, solve
from fccbf_jax.jaxc.fused import fused_loop, fused_scan, monte_carlo_summary
from fccbf_jax.sim.plant import AnalyticPlant
from fccbf_jax.sim.rollout import loop_init, loop_step
from fccbf_jax.validation import ValidationError

B = 5


def _vmapped(f, *args, in_axes=-1):
    return jax.vmap(f, in_axes=in_axes, out_axes=-1)(*args)


def _close(got, want, tol=1e-12):
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        g, w = np.asarray(g), np.asarray(w)
        assert g.shape == w.shape and g.dtype == w.dtype
        if np.issubdtype(g.dtype, np.floating):
            np.testing.assert_allclose(g, w, rtol=tol, atol=tol)
        else:
            np.testing.assert_array_equal(g, w)


def _spd(key):
    a = jax.random.normal(key, (4, 4, B))
    return jnp.einsum("ikb,jkb->ijb", a, a) + 4 * jnp.eye(4)[:, :, None]


def test_linear_algebra_products_and_reductions_match_vmap():
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    a = jax.random.normal(k1, (4, 4, B))
    m = _spd(k2)
    x = jax.random.normal(k3, (4, B))

    def f(a, m, x):
        return (mm(a, a.T), mv(a, x), jnp.dot(a, x), jnp.einsum("ij,jk->ik", a, m), solve(a, x),
                cholesky_solve(m, x), jnp.sum(a, axis=0), jnp.max(a), jnp.argmax(x), jnp.argmin(a, axis=1),
                jnp.cumsum(x), jnp.where(x > 0, jnp.sin(x), jnp.exp(x)), jnp.linalg.norm(x), x[jnp.array([2, 0])],
                x.at[1].set(3.0), jnp.diagonal(a), jnp.concatenate([x, x[::-1]]), jnp.pad(x, (1, 2)))

    _close(jax.jit(batch_minor(f))(a, m, x), _vmapped(f, a, m, x))


def test_argmax_takes_the_first_nan_and_the_first_of_equal_values():
    x = jnp.array([[1.0, 3.0, 3.0, 0.0], [1.0, np.nan, 5.0, np.nan], [2.0, 2.0, 2.0, 2.0]]).T  # (4, 3)
    f = lambda v: (jnp.argmax(v), jnp.argmin(v))  # noqa: E731
    _close(jax.jit(batch_minor(f))(x), _vmapped(f, x))


def test_unbatched_arguments_cond_and_scan_match_vmap():
    k = jax.random.normal(jax.random.key(1), (3, B))
    gain = jnp.array([0.5, -1.0, 2.0])

    def f(k, gain):
        def body(c, t):
            c = jax.lax.cond(c[0] > 0, lambda c: c * gain, lambda c: c + gain * t, c)
            return c, jnp.sum(c)
        c, ys = jax.lax.scan(body, k, jnp.arange(200.0) / 200)
        c2, _ = jax.lax.scan(lambda c, _: (c * 0.9, None), c, length=4, reverse=True)
        return c2, ys, jnp.max(ys)   # ys has 200 samples: kept as one (200, B) array

    got = jax.jit(batch_minor(f, in_axes=(-1, None)))(k, gain)
    _close(got, _vmapped(f, k, gain, in_axes=(-1, None)))


def test_gradient_first_then_batch_matches_vmap_of_the_gradient():
    m = _spd(jax.random.key(2))
    x = jax.random.normal(jax.random.key(3), (4, B))
    w = jnp.arange(4.0)

    def loss(w, m, x):       # through the custom JVP rules of the unrolled solves
        return jnp.sum(solve(m, x * w) ** 2) + jnp.sum(cholesky_solve(m, x) * w)

    g = jax.value_and_grad(loss)
    _close(jax.jit(batch_minor(g, in_axes=(None, -1, -1)))(w, m, x), _vmapped(g, w, m, x, in_axes=(None, -1, -1)))


def test_differentiating_a_custom_jvp_inside_batch_minor_raises():
    m = _spd(jax.random.key(4))
    x = jax.random.normal(jax.random.key(5), (4, B))
    batched = batch_minor(lambda m, x: solve(m, x))
    with pytest.raises(LaneError, match="differentiate the per-example function first"):
        jax.grad(lambda x: jnp.sum(batched(m, x)))(x)


def test_batch_minor_rejects_mismatched_batches():
    with pytest.raises(LaneError, match="one size"):
        batch_minor(lambda a, b: a + b)(jnp.ones((2, 3)), jnp.ones((2, 4)))


# -- the closed loop in one kernel (Pallas' interpreter here; the GPU benchmark runs it compiled) --------

def _puma_loop():
    sc = fj.paper_scenario("simulation", dtype=jnp.float64)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]
    tool_z = sc.robot.forward_kinematics(sc.q0)[2, 3]

    def make_loop(args):
        k, depth = args   # the surface raised to ``depth`` above the tool: in contact from the first sample
        contact = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]),
                                   origin=sc.plant.origin.at[2].set(tool_z + depth))
        plant = AnalyticPlant(robot=sc.robot, contact=contact, dt=jnp.asarray(sc.dt, k.dtype))
        c0 = loop_init(plant, params, cfg, sc.reference, sc.q0, sc.qd0)
        return c0, lambda c, i: loop_step(plant, params, fj.exact_belief(contact), cfg, sc.reference, c, i)

    return make_loop


def test_one_kernel_closed_loop_matches_the_vmap_loop():
    make_loop = _puma_loop()
    n, steps = 6, 25                       # 6 examples in blocks of 4: the last block is padded
    args = (jnp.linspace(300.0, 1800.0, n), jnp.linspace(1e-3, 6e-3, n))

    def both(args):
        fused = monte_carlo_summary(make_loop, args, steps, fused=True, block=4, interpret=True)
        ref = monte_carlo_summary(make_loop, args, steps, fused=False)
        return fused, ref

    fused, ref = jax.jit(both)(args)
    assert np.all(np.asarray(ref.peak_force) > 0.5)          # in contact: the comparison means something
    _close(fused, ref, tol=1e-12)


def _pendulum(c):
    """A small body with what the closed loop has: trigonometry, a solve, a select, a flag, a counter."""
    q, qd, hit, k = c
    m = jnp.array([[2.0, 0.3], [0.3, 1.0]], q.dtype) + 0.1 * jnp.diag(jnp.cos(q))   # keeps float32 float32
    qdd = solve(m, -9.81 * jnp.sin(q) - 0.2 * qd)
    qd = qd + 1e-2 * qdd
    q = jnp.where(jnp.abs(q) > 2.5, q - 0.1 * jnp.sign(q), q + 1e-2 * qd)
    return q, qd, hit | (jnp.max(q) > 1.0), k + 1


@pytest.mark.parametrize("backend", ["c", "pallas"])
def test_fused_scan_of_a_small_body_matches_the_vmap_loop(backend):
    q0 = jnp.stack([jnp.linspace(-2.0, 2.0, 13), jnp.linspace(0.5, -0.5, 13)])
    carry = (q0, jnp.zeros_like(q0), jnp.zeros(13, bool), jnp.zeros(13, jnp.int32))
    got = fused_scan(_pendulum, carry, 300, block=4, backend=backend, interpret=backend == "pallas")
    want = jax.vmap(lambda c: jax.lax.fori_loop(0, 300, lambda _, x: _pendulum(x), c), in_axes=-1, out_axes=-1)(carry)
    assert np.any(np.asarray(got[2])) and not np.all(np.asarray(got[2]))
    _close(got, want, tol=1e-12)


def test_fused_scan_rejects_bad_input():
    carry = jnp.ones((3, 8))
    with pytest.raises(ValidationError, match="block must be a power of two"):
        fused_scan(lambda c: c, carry, 3, block=6, interpret=True)
    with pytest.raises(ValidationError, match="length"):
        fused_scan(lambda c: c, carry, 0, interpret=True)
    with pytest.raises(ValidationError, match="same structure"):
        fused_scan(lambda c: c[:2], carry, 3, interpret=True)
    with pytest.raises(ValidationError, match="last axis"):
        fused_scan(lambda c: c, (carry, jnp.ones(())), 3, interpret=True)

    @jax.jit
    def traced(g):
        return fused_scan(lambda c: c * g, carry, 3, interpret=True)

    with pytest.raises(ValidationError, match="traced value"):
        traced(2.0)


# -- fused_loop: lax.scan with xs and ys in generated C, and its reverse mode -----------------------------

def _driven(c, x):
    """A driven pendulum with a gain in the carry (passed through), a flag and a counter; per-step outputs."""
    q, qd, gain, hit, k = c
    m = jnp.array([[2.0, 0.3], [0.3, 1.0]]) + 0.1 * jnp.diag(jnp.cos(q))
    qdd = solve(m, -9.81 * jnp.sin(q) - gain * qd + x["u"])
    qd = qd + 1e-2 * qdd
    q = jnp.where(jnp.abs(q) > 2.5, q - 0.1 * jnp.sign(q), q + 1e-2 * qd)
    return (q, qd, gain, hit | (jnp.max(q) > 1.0), k + 1), {"tip": jnp.stack([jnp.cos(q[0]), jnp.sin(q[1])]),
                                                          "k": k}


def _driven_case(n=7, length=40):
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(rng.uniform(-1.5, 1.5, (2, n)))
    carry = (q0, jnp.zeros_like(q0), jnp.asarray(rng.uniform(0.1, 0.5, n)), jnp.zeros(n, bool),
             jnp.zeros(n, jnp.int32))
    xs = {"u": jnp.asarray(rng.normal(size=(length, 2, n)))}
    return carry, xs


def _scan_ref(carry, xs, reverse=False):
    return jax.vmap(lambda c, x: jax.lax.scan(_driven, c, x, reverse=reverse), in_axes=(-1, -1), out_axes=-1)(carry, xs)


def _loop_loss(run, carry, xs):
    c, ys = run(carry, xs)
    w = jnp.linspace(0.0, 1.0, ys["tip"].shape[0])[:, None, None]
    return jnp.sum(w * ys["tip"] ** 2) + jnp.sum(c[0] ** 2) + jnp.sum(c[1])


@pytest.mark.parametrize("reverse", [False, True])
def test_fused_loop_values_and_gradients_match_lax_scan(reverse):
    carry, xs = _driven_case()

    def fused(c, x):
        return fused_loop(_driven, c, x, reverse=reverse, block=4)  # 7 examples in blocks of 4: padded

    def ref(c, x):
        return _scan_ref(c, x, reverse)

    _close(jax.jit(fused)(carry, xs), jax.jit(ref)(carry, xs), tol=1e-12)

    def grads(run, floats, argnums):
        def loss(cf, x):
            c = list(carry)
            for i, v in zip(floats, cf):
                c[i] = v
            return _loop_loss(run, tuple(c), x)
        return jax.jit(jax.value_and_grad(loss, argnums=argnums))(tuple(carry[i] for i in floats), xs)

    # q, qd and the gain, and the inputs (the flag and the counter get none)
    got, want = grads(fused, (0, 1, 2), (0, 1)), grads(ref, (0, 1, 2), (0, 1))
    assert np.all(np.abs(np.asarray(want[1][0][2])) > 1e-6)     # the gain's gradient is not trivially zero
    _close(got, want, tol=1e-11)
    # only the start state: the unchanged gain is then left out of the reverse loop
    _close(grads(fused, (0,), 0), grads(ref, (0,), 0), tol=1e-11)


def test_fused_loop_through_pure_callback_equals_the_ffi_call():
    from fccbf_jax.jaxc import ffi as fused_c_ffi, fused

    if not fused_c_ffi.available():
        pytest.skip(f"the FFI handler does not build here: {fused_c_ffi.why_not()}")
    carry, xs = _driven_case(n=6, length=20)

    def value_and_grad(c, x, opts):
        def loss(q0, gain):
            return _loop_loss(lambda a, b: fused_loop(_driven, a, b, block=4, options=opts),
                              (q0, c[1], gain, c[3], c[4]), x)
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(c[0], c[2])

    got = {}
    for ffi in (True, False):
        got[ffi] = value_and_grad(carry, xs, fused.FusedOptions(ffi=ffi))
    for a, b in zip(jax.tree_util.tree_leaves(got[True]), jax.tree_util.tree_leaves(got[False]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_fused_loop_gradient_matches_finite_differences():
    carry, xs = _driven_case(n=3, length=25)

    def loss(gain):
        c = (carry[0], carry[1], gain, carry[3], carry[4])
        return _loop_loss(lambda a, b: fused_loop(_driven, a, b, block=4), c, xs)

    g = jax.jit(jax.grad(loss))(carry[2])
    f = jax.jit(loss)
    h = 1e-6
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd = (f(carry[2] + e) - f(carry[2] - e)) / (2 * h)
        np.testing.assert_allclose(g[i], fd, rtol=1e-6, atol=1e-9)


def test_fused_loop_rejects_bad_input():
    carry, xs = _driven_case(n=4, length=5)
    with pytest.raises(ValidationError, match="block must be a power of two"):
        fused_loop(_driven, carry, xs, block=3)
    with pytest.raises(ValidationError, match="batch 5 differs"):
        fused_loop(_driven, carry, {"u": jnp.ones((5, 2, 5))})
    with pytest.raises(ValidationError, match="same leading length"):
        fused_loop(_driven, carry, xs, length=7)
    with pytest.raises(ValidationError, match="length must be >= 1"):
        fused_loop(lambda c, x: (c, None), carry)
    with pytest.raises(ValidationError, match="same structure"):
        fused_loop(lambda c, x: (c[:2], None), carry, xs)
    with pytest.raises(ValidationError, match="keep the shapes and dtypes"):
        fused_loop(lambda c, x: ((c[0], c[1], c[2], c[3], c[4] * 1.0), None), carry, xs)

    @jax.jit
    def traced(g):
        return fused_loop(lambda c, x: ((c[0] * g,) + c[1:], None), carry, xs)

    with pytest.raises(ValidationError, match="traced value"):
        traced(2.0)


@pytest.mark.extended
def test_fused_batch_rollout_and_its_gradient_match_the_vmap_rollout():
    """The closed loop (Puma 560, NDOB-FCSCC, one fixed stiffness belief, sensor noise) through
    ``batch_rollout(fused=True)``: records and the gradient of a tuning loss w.r.t. every gain equal to
    the ``jax.vmap`` path's. Extended: the three C loops take minutes to build the first time."""
    sc = fj.paper_scenario("simulation", dtype=jnp.float64)
    # damped J^-1 as in tuning: the paper's exact J^-1 lets some runs diverge at the wrist singularity,
    # and a diverging run's record is chaotic (rounding differences grow without bound)
    cfg = fj.CONTROLLERS["fcscc_ndob"].replace(singular_damping=0.05)
    params = sc.params["fcscc_ndob"]
    params = params.replace(barrier=params.barrier.replace(smoothing=jnp.asarray(1e-2)))
    ks = jnp.array([150.0, 400.0, 900.0, 1500.0, 2000.0])
    batch = fj.contact_batch(sc, ks, model_stiffness=jnp.full_like(ks, 450.0))
    steps = 1500
    noise = 0.3 * jax.random.normal(jax.random.key(0), (ks.size, steps, 3))

    def run(p, fused):
        return fj.batch_rollout(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=steps, dt=sc.dt,
                                force_noise=noise, fused=fused, block=4)

    def loss(p, fused):
        f = run(p, fused).force_normal
        return jnp.mean(jnp.maximum(f - sc.force_max + 5.0, 0.0) ** 2) + jnp.mean((f - 10.0) ** 2)

    got, want = jax.jit(lambda p: run(p, True))(params), jax.jit(lambda p: run(p, False))(params)
    assert np.max(np.asarray(want.force_normal)) > 5.0          # in contact: the comparison means something
    _close(got, want, tol=1e-9)
    g_got = jax.jit(jax.value_and_grad(lambda p: loss(p, True)))(params)
    g_want = jax.jit(jax.value_and_grad(lambda p: loss(p, False)))(params)
    assert np.abs(np.asarray(g_want[1].barrier.b)) > 0
    _close(g_got, g_want, tol=1e-9)


def test_batch_rollout_fields_keep_the_measures_and_bad_options_are_refused():
    sc = fj.paper_scenario("simulation", dtype=jnp.float64)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]
    batch = fj.contact_batch(sc, jnp.array([300.0, 1200.0]))
    from fccbf_jax.sim.batch import batch_measures
    from fccbf_jax.sim.metrics import MEASURE_FIELDS

    def both(p):
        full = fj.batch_rollout(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=40, dt=sc.dt, engine="vmap")
        some = fj.batch_rollout(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=40, dt=sc.dt,
                                fields=MEASURE_FIELDS, engine="vmap")
        return full, some, batch_measures(full, batch, 50.0, sc.dt), batch_measures(some, batch, 50.0, sc.dt)

    full, some, m_full, m_some = jax.jit(both)(params)
    assert some.gamma_cartesian is None and some.force is None
    _close([getattr(some, f) for f in MEASURE_FIELDS], [getattr(full, f) for f in MEASURE_FIELDS], tol=0)
    _close(m_some, m_full, tol=0)
    run = lambda **kw: fj.batch_rollout(sc.robot, params, batch, sc.q0, sc.qd0, config=cfg, steps=40, **kw)  # noqa: E731
    with pytest.raises(ValidationError, match="runs no filter QP"):       # told joint limits: the vmap loop's
        fj.batch_rollout(sc.robot, params, batch, sc.q0, sc.qd0, steps=10, fused=True,
                         config=cfg.replace(joint_velocity_limit=2.0))
    with pytest.raises(ValidationError, match="fields: a non-empty subset"):
        run(fields=("force_normal", "torque"))
    with pytest.raises(ValidationError, match="takes no schedule"):
        run(fused=True, schedule=jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (40,) + jnp.shape(x)), params))


def test_fused_options_are_checked_and_read_the_environment_only_as_defaults(monkeypatch):
    from fccbf_jax.jaxc import FusedOptions
    from fccbf_jax.validation import ValidationError

    monkeypatch.setenv("FCCBF_C_LANES", "0")
    monkeypatch.setenv("FCCBF_C_FFI", "0")
    opts = FusedOptions()
    assert opts.lanes == 0 and not opts.ffi and opts == FusedOptions(lanes=0, ffi=False)
    assert hash(opts) == hash(FusedOptions(lanes=0, ffi=False))      # static: part of a compiled program
    monkeypatch.setenv("FCCBF_C_LANES", "4")
    assert opts.lanes == 0 and FusedOptions().lanes == 4             # read when an object is made, not later
    for bad, name in ((dict(lanes=-1), "lanes"), (dict(block=6), "block"), (dict(backend="tpu"), "backend"),
                      (dict(ffi="no"), "ffi")):
        with pytest.raises(ValidationError, match=name):
            FusedOptions(**bad)
    monkeypatch.setenv("FCCBF_C_LANES", "four")
    with pytest.raises(ValidationError, match="FCCBF_C_LANES"):
        FusedOptions()


def test_scan_counts_reads_the_operands_groups_of_this_jax():
    """The lane-wise evaluator's one reading of a ``scan`` equation's layout (JAX 0.10 names the counts,
    JAX 0.11 groups the operands): 2 closed-over constants, a carry of 3 arrays, 2 scanned inputs."""
    from jax import lax

    from fccbf_jax.jaxc.lanes import scan_counts

    def f(a, b, c0, c1, c2, x0, x1):
        def body(c, x):
            return (c[0] + a * x[0], c[1] + b, c[2] * x[1]), c[0]
        return lax.scan(body, (c0, c1, c2), (x0, x1))

    z = np.zeros(())
    closed = jax.make_jaxpr(f)(1.0, 2.0, z, z, z, np.ones(4), np.ones(4))
    (eqn,) = [e for e in closed.jaxpr.eqns if e.primitive.name == "scan"]
    assert scan_counts(eqn) == (2, 3)


def test_measures_summed_on_the_fly_equal_those_of_the_trajectory():
    """:func:`measures_step` over a record, one sample at a time, gives :func:`rollout_measures` of the whole
    record (random records, one that never touches, a sliding reference), and the closed loop reduced on the
    fly (``batch_measures_on_the_fly``, the ``jax.vmap`` reference; the fused kernel is checked against it on
    a GPU in tests/test_fused_cuda.py) gives the measures of its trajectory."""
    from types import SimpleNamespace

    from fccbf_jax.sim.batch import batch_measures, batch_measures_on_the_fly
    from fccbf_jax.sim.metrics import measure_sums_init, measures_of_sums, measures_step, rollout_measures
    from fccbf_jax.status import BELIEF_VIOLATED

    rng = np.random.default_rng(5)
    dt, steps = 1e-3, 50
    ref, vel, nrm = jnp.asarray([0.1, 0.2, 0.3]), jnp.asarray([0.05, 0.0, 0.0]), jnp.asarray([0.0, 0.0, 1.0])
    for touch in (True, False):
        f = rng.uniform(-1.0, 12.0, steps) if touch else -rng.uniform(0.0, 1.0, steps)
        if touch:
            f[:7] = -0.5          # the first contact at sample 7
        tr = SimpleNamespace(force_normal=jnp.asarray(f), pose=jnp.asarray(rng.normal(size=(steps, 6))),
                             gamma=jnp.asarray(rng.normal(size=(steps, 6))),
                             status=jnp.asarray(np.where(np.arange(steps) == 20, BELIEF_VIOLATED, 0), jnp.int32))
        want = rollout_measures(tr, 10.0, 11.0, ref, nrm, dt, vel)
        acc = measure_sums_init(jnp.float64)
        for k in range(steps):
            acc = measures_step(acc, k, tr.force_normal[k], tr.pose[k], tr.gamma[k], tr.status[k], 10.0, 11.0,
                                ref, nrm, dt, vel)
        _close(measures_of_sums(acc, dt), want, tol=1e-12)
    sc = fj.paper_scenario("simulation", dtype=jnp.float64)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]
    batch = fj.contact_batch(sc, jnp.array([300.0, 1200.0, 1900.0]))
    steps = 300

    def both(p):
        tr = fj.batch_rollout(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=steps, dt=sc.dt, engine="vmap")
        return (batch_measures(tr, batch, p.barrier.force_max, sc.dt),
                batch_measures_on_the_fly(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=steps, dt=sc.dt,
                                          fused=False))

    want, got = jax.jit(both)(params)
    assert np.all(np.isfinite(np.asarray(want.contact_time)))       # the horizon reaches the contact
    _close(got, want, tol=1e-10)      # sums in sample order against XLA's pairwise reductions
