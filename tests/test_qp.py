"""The safety filter's small QP (fccbf_jax.control.qp) against a general QP solver (quadprog), its
derivative against finite differences, and the order in which rows give way."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fccbf_jax.control.qp import least_distance, solve_qp

quadprog = pytest.importorskip("quadprog")

N, M_EXTRA = 7, 3        # a 7-joint arm: its torque box (14 rows) and 3 general rows (force, joint barriers)


def _instance(rng, active):
    """A feasible instance with a known interior point ``u0``: the box around it and general rows with
    positive slack at it; ``u_d`` far outside (many rows active) or at ``u0`` (none)."""
    a_w = rng.normal(size=(N, N))
    w = a_w @ a_w.T + 0.3 * np.eye(N)
    u0 = rng.normal(size=N)
    lo, hi = u0 - rng.uniform(0.1, 2.0, N), u0 + rng.uniform(0.1, 2.0, N)
    g = rng.normal(size=(M_EXTRA, N))
    c = g @ u0 + rng.uniform(0.05, 1.0, M_EXTRA)
    a = np.concatenate([g, np.eye(N), -np.eye(N)])
    b = np.concatenate([c, hi, -lo])
    u_d = u0 + (rng.normal(0.0, 3.0, N) if active else 0.0)
    return u_d, w, a, b


def _quadprog(u_d, w, a, b):
    return quadprog.solve_qp(w, w @ u_d, -a.T, -b, 0)[0]


_solve = jax.jit(solve_qp)


@pytest.mark.parametrize("active", [True, False])
def test_equals_a_general_qp_solver_on_random_instances(active):
    rng = np.random.default_rng(11 if active else 12)
    worst, n_active = 0.0, []
    inst = [_instance(rng, active) for _ in range(500)]
    sols = jax.vmap(solve_qp)(*(jnp.asarray(np.stack(x)) for x in zip(*inst)))
    for i, (u_d, w, a, b) in enumerate(inst):
        ref = _quadprog(u_d, w, a, b)
        worst = max(worst, float(np.max(np.abs(np.asarray(sols.u[i]) - ref)) / (1.0 + np.max(np.abs(ref)))))
        assert bool(sols.feasible[i]) and not np.any(np.asarray(sols.dropped[i]))
        assert np.all(a @ np.asarray(sols.u[i]) <= b + 1e-9)
        n_active.append(int(np.sum(np.asarray(sols.active[i]))))
    assert worst <= 1e-9, worst
    if active:
        assert max(n_active) >= 4 and min(n_active) >= 1       # instances with many rows active
    else:
        assert max(n_active) == 0


def test_the_multipliers_satisfy_the_kkt_conditions():
    rng = np.random.default_rng(3)
    u_d, w, a, b = _instance(rng, True)
    s = _solve(*(jnp.asarray(x) for x in (u_d, w, a, b)))
    lam, u = np.asarray(s.multipliers), np.asarray(s.u)
    assert np.all(lam >= -1e-12) and np.any(lam > 0)
    np.testing.assert_allclose(w @ (u - u_d) + a.T @ lam, 0.0, atol=1e-9)
    np.testing.assert_allclose(lam * (a @ u - b), 0.0, atol=1e-9)


def test_derivative_against_finite_differences():
    rng = np.random.default_rng(5)
    u_d, w, a, b = (jnp.asarray(x) for x in _instance(rng, True))
    v = jnp.asarray(rng.normal(size=N))

    @jax.jit
    def loss(u_d, b):
        return jnp.dot(v, solve_qp(u_d, w, a, b).u)

    gu, gb = jax.jit(jax.grad(loss, argnums=(0, 1)))(u_d, b)
    eps = 1e-6
    for k in range(N):
        e = jnp.zeros(N).at[k].set(eps)
        fd = (loss(u_d + e, b) - loss(u_d - e, b)) / (2 * eps)
        np.testing.assert_allclose(gu[k], fd, rtol=1e-6, atol=1e-8)
    for k in range(b.shape[0]):
        e = jnp.zeros(b.shape[0]).at[k].set(eps)
        fd = (loss(u_d, b + e) - loss(u_d, b - e)) / (2 * eps)
        np.testing.assert_allclose(gb[k], fd, rtol=1e-6, atol=1e-8)


def test_rows_give_way_in_the_order_of_their_priority():
    """A torque box that cannot meet the force row: the force row (level 0) holds and the box (level 1)
    gives way; with one level nothing is dropped, feasible is false and the nominal torque is returned."""
    w = jnp.eye(2)
    a = jnp.asarray([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    b = jnp.asarray([-3.0, 1.0, 1.0, 1.0, 1.0])      # u1 + u2 <= -3 against |u_i| <= 1
    u_d = jnp.asarray([0.5, 0.0])
    prio = jax.jit(lambda u_d, b: solve_qp(u_d, w, a, b, priority=(0, 1, 1, 1, 1)))
    s = prio(u_d, b)
    assert not bool(s.feasible) and list(np.asarray(s.dropped)) == [False, True, True, True, True]
    np.testing.assert_allclose(s.u, [-1.25, -1.75], atol=1e-12)      # the projection on the force row alone
    s1 = jax.jit(lambda u_d, b: solve_qp(u_d, w, a, b))(u_d, b)
    assert not bool(s1.feasible) and not np.any(np.asarray(s1.dropped))
    np.testing.assert_allclose(s1.u, u_d)
    # feasible with the box widened: nothing dropped, the box active
    s2 = prio(u_d, b.at[1:].set(2.0))
    assert bool(s2.feasible) and not np.any(np.asarray(s2.dropped))
    np.testing.assert_allclose(s2.u, _quadprog(np.asarray(u_d), np.eye(2), np.asarray(a),
                                               np.asarray(b.at[1:].set(2.0))), atol=1e-12)


def test_least_distance_says_when_no_point_exists():
    g = jnp.asarray([[1.0, 0.0], [-1.0, 0.0]])
    ldp = jax.jit(least_distance)
    x, ok, _ = ldp(g, jnp.asarray([1.0, 1.0]))          # x1 >= 1 and x1 <= -1
    assert not bool(ok)
    x, ok, act = ldp(g, jnp.asarray([1.0, -3.0]))       # x1 >= 1 and x1 <= 3
    assert bool(ok) and list(np.asarray(act)) == [True, False]
    np.testing.assert_allclose(x, [1.0, 0.0], atol=1e-14)
