"""Batch-minor (lane-wise) evaluation and the one-kernel rollout, against jax.vmap of the same code."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.lanes import LaneError, batch_minor
from fccbf_jax.linalg import cholesky_solve, mm, mv, solve
from fccbf_jax.sim.fused import fused_scan, monte_carlo_summary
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
    m = jnp.array([[2.0, 0.3], [0.3, 1.0]]) + 0.1 * jnp.diag(jnp.cos(q))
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
