"""The safety filter's small QP (fccbf_jax.control.qp) against a general QP solver (quadprog), its
derivative against finite differences, and the order in which rows give way."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fccbf_jax.control.qp import least_distance, project_box_halfspace, project_limits, solve_qp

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


# -- the filter's QP: the half-space and the torque box (project_box_halfspace) ------------------------------


def _box_instance(rng, kind):
    """A random metric, box and half-space of 7 joints: ``kind`` 0 a row the box can hold, the nominal
    torque near the box (some rows active, some none), 1 a row the box cannot hold."""
    a_w = rng.normal(size=(N, N))
    w = a_w @ a_w.T + 0.1 * np.eye(N)
    center, half = rng.normal(size=N) * 3.0, rng.uniform(0.05, 2.0, N)
    lo, hi = center - half, center + half
    g = rng.normal(size=N)
    u_d = center + rng.normal(size=N) * rng.choice([0.1, 1.0, 5.0])
    c = g @ u_d - rng.uniform(-1.0, 5.0)
    if kind == 1:
        c = np.sum(np.where(g > 0, g * lo, g * hi)) - 0.5
    return u_d, w, g, c, lo, hi


def _box_reference(u_d, w, g, c, lo, hi):
    """quadprog on the same rows; where the box cannot hold the half-space, the box's point nearest to
    the half-space's projection of ``u_d`` (the documented order: the box holds, then the torque the
    half-space asks for, as nearly as the box lets it come)."""
    a = np.concatenate([g[None], np.eye(N), -np.eye(N)])
    if c >= np.sum(np.where(g > 0, g * lo, g * hi)):
        return _quadprog(u_d, w, a, np.concatenate([[c], hi, -lo]))
    wg = np.linalg.solve(w, g)
    target = u_d - wg * max(g @ u_d - c, 0.0) / (g @ wg)
    return _quadprog(target, w, a[1:], np.concatenate([hi, -lo]))


_box = jax.jit(jax.vmap(project_box_halfspace))


def test_the_filters_box_qp_equals_a_general_solver():
    """1000 instances the box can hold (the half-space and 0 to 7 bounds active) and 200 it cannot, in one
    batch: quadprog's answer to 1e-9, the box always held, the unheld row said."""
    rng = np.random.default_rng(20)
    kinds = [0] * 1000 + [1] * 200
    inst = [_box_instance(rng, k) for k in kinds]
    sol = _box(*(jnp.asarray(np.stack(x)) for x in zip(*inst)))
    worst = 0.0
    for i, x in enumerate(inst):
        ref = _box_reference(*x)
        worst = max(worst, float(np.max(np.abs(np.asarray(sol.u[i]) - ref)) / (1.0 + np.max(np.abs(ref)))))
        u, lo, hi = np.asarray(sol.u[i]), x[4], x[5]
        assert np.all(u >= lo) and np.all(u <= hi)      # the box always holds, exactly (a robot checks it so)
    assert worst <= 1e-9, worst
    assert bool(np.all(sol.converged))
    kinds = np.asarray(kinds)
    n_box = np.asarray(sol.at_lower | sol.at_upper).sum(axis=1)[kinds == 0]
    held, half = np.asarray(sol.held), np.asarray(sol.half_active)
    assert held[kinds == 0].mean() > 0.5 and n_box.min() == 0 and n_box.max() >= 6   # inactive and many active
    assert not np.all(half[kinds == 0]) and np.any(half[kinds == 0])
    assert not np.any(held[kinds == 1])                                 # said: the row could not hold


def test_the_filters_box_qp_derivative_against_finite_differences():
    rng = np.random.default_rng(7)
    for _ in range(20):                      # an instance with the half-space and some bounds active
        u_d, w, g, c, lo, hi = _box_instance(rng, 0)
        s = project_box_halfspace(*(jnp.asarray(x) for x in (u_d, w, g, c, lo, hi)))
        n_b = int(np.sum(np.asarray(s.at_lower | s.at_upper)))
        if bool(s.half_active) and 1 <= n_b <= 5:
            break
    v = jnp.asarray(rng.normal(size=N))
    args = [jnp.asarray(x) for x in (u_d, w, g, c, lo, hi)]

    def loss(*a):
        return jnp.dot(v, project_box_halfspace(*a).u)

    _directional_derivatives(loss, args, (0, 2, 3, 4, 5), rng)


def _directional_derivatives(loss, args, arg_k, rng, symmetric=()):
    """``jax.grad`` of ``loss`` in each input of ``arg_k`` along a random direction (a symmetric one for
    those in ``symmetric``) against central differences."""
    grads = jax.jit(jax.grad(loss, argnums=arg_k))(*args)
    lossj, eps = jax.jit(loss), 1e-6
    for gi, k in zip(grads, arg_k):
        e = rng.normal(size=np.shape(args[k]))
        if k in symmetric:
            e = e + e.T
        up = [a + eps * e if j == k else a for j, a in enumerate(args)]
        dn = [a - eps * e if j == k else a for j, a in enumerate(args)]
        fd = (lossj(*up) - lossj(*dn)) / (2 * eps)
        np.testing.assert_allclose(np.sum(np.asarray(gi) * e), fd, rtol=1e-6, atol=1e-8)


def _kernel_against_xla_and_translation(f, shapes, names, inst, kernel, tmp_path, monkeypatch):
    """``f`` (a QP's answer ``(N,)``, then its flags) as generated C
    on ``inst``: its search is the hand-written ``kernel`` of fccbf_jax.jaxc.kernels; float64 gives XLA's
    answers to 1e-10 (and its flags but where rounding picks another path, in at most 1 %), float32 to 2e-3
    in 95 % of the instances; and in float64 the kernel is the generator's own translation of the JAX search,
    step for step (every flag equal, the answers to 1e-12)."""
    import shutil

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    from fccbf_jax.jaxc.codegen import CFunction, jaxpr_to_c

    def build(dtype, src):
        return CFunction(src, "qp", len(names), 1, dtype, build_dir=tmp_path)

    def run(fn, dtype, out_like):
        got = np.empty_like(out_like)
        for i, x in enumerate(inst):
            fn(*[np.ascontiguousarray(np.asarray(v, dtype).reshape(-1)) for v in x], got[i])
        return got

    for dtype, tol in ((np.float64, 1e-10), (np.float32, 2e-3)):
        spec = [jax.ShapeDtypeStruct(s, dtype) for s in shapes]
        src = jaxpr_to_c(jax.make_jaxpr(f)(*spec), "qp", names, ("out",))
        assert f"{kernel}_{'f64' if dtype == np.float64 else 'f32'}({N}," in src and "for (;;)" not in src
        want = np.asarray(jax.jit(jax.vmap(f))(*(jnp.asarray(np.stack(v), dtype) for v in zip(*inst))))
        got = run(build(dtype, src), dtype, want)
        scale = 1.0 + np.max(np.abs(want[:, :N]), axis=1, keepdims=True)
        close = np.max(np.abs(got[:, :N] - want[:, :N]) / scale, axis=1) <= tol
        assert np.all(close) if dtype == np.float64 else np.mean(close) >= 0.95
        # the flags and the step count: equal but where rounding picks another path (an instance whose
        # rows cannot all hold can drive the multipliers to 1e22 before the certificate shows)
        assert np.mean(np.all(got[:, N:] == want[:, N:], axis=1)) >= (0.99 if dtype == np.float64 else 0.9)
        if dtype == np.float64:
            loop_src = jaxpr_to_c(jax.make_jaxpr(f)(*spec), "qp", names, ("out",), kernels={})
            assert "for (;;)" in loop_src
            translated = run(build(dtype, loop_src), dtype, want)
            np.testing.assert_array_equal(got[:, N:], translated[:, N:])
            np.testing.assert_allclose(got[:, :N], translated[:, :N], rtol=1e-12, atol=1e-12)


def test_the_filters_box_qp_as_generated_c(tmp_path, monkeypatch):
    """project_box_halfspace as C (its search the kernel fccbf_box_search), 300 instances, 1 in 5 where the
    half-space cannot hold inside the box."""

    def f(u_d, w, g, c, lo, hi):
        s = project_box_halfspace(u_d, w, g, c, lo, hi)
        flags = jnp.stack([s.held, s.converged, s.half_active]).astype(u_d.dtype)
        return jnp.concatenate([s.u, flags, s.at_lower.astype(u_d.dtype), s.at_upper.astype(u_d.dtype)])

    rng = np.random.default_rng(9)
    inst = [_box_instance(rng, trial % 5 == 4) for trial in range(300)]
    _kernel_against_xla_and_translation(f, ((N,), (N, N), (N,), (), (N,), (N,)), ("u_d", "w", "g", "c", "lo", "hi"),
                                        inst, "fccbf_box_search", tmp_path, monkeypatch)


# -- the filter's QP with joint rows (project_limits) ---------------------------------------------------------


def _limits_instance(rng, kind):
    """A random metric, torque box, 7 two-sided rows shaped like joint-acceleration barriers (``M^-1`` of
    a random SPD ``M``, some sides unlimited) and a half-space, all holding at a point ``u0`` inside the
    box: ``kind`` 0 everything can hold, 1 the half-space cannot, 2 one row cannot hold inside the box."""
    a_w = rng.normal(size=(N, N))
    w = a_w @ a_w.T + 0.1 * np.eye(N)
    u0 = rng.normal(size=N) * 3.0
    lo, hi = u0 - rng.uniform(0.05, 2.0, N), u0 + rng.uniform(0.05, 2.0, N)
    b_m = rng.normal(size=(N, N))
    a = np.linalg.inv(b_m @ b_m.T + np.eye(N))
    a_lo, a_hi = a @ u0 - rng.uniform(0.01, 1.0, N), a @ u0 + rng.uniform(0.01, 1.0, N)
    a_lo[rng.random(N) < 0.2] = -np.inf
    g = rng.normal(size=N)
    c = g @ u0 + rng.uniform(0.0, 1.0)
    u_d = u0 + rng.normal(size=N) * rng.choice([0.1, 1.0, 5.0])
    if kind == 1:
        c = g @ u0 - 50.0
    if kind == 2:
        i = rng.integers(N)
        a_lo[i] = np.sum(np.where(a[i] > 0, a[i] * hi, a[i] * lo)) + 0.5      # above the box's largest a_i u
        a_hi[i] = a_lo[i] + 1.0
    return u_d, w, g, c, lo, hi, a, a_lo, a_hi


def _limits_reference(u_d, w, g, c, lo, hi, a, a_lo, a_hi, rows_held, held):
    """quadprog with the box, the rows that held and the half-space if it held (else aimed at its
    projection of u_d): what the documented order leaves."""
    eye = np.eye(N)
    keep = np.asarray(rows_held)
    rows = np.concatenate([eye, -eye, a[keep], -a[keep]])
    bounds = np.concatenate([hi, -lo, a_hi[keep], -a_lo[keep]])
    target = u_d
    if held:
        rows, bounds = np.concatenate([rows, g[None]]), np.concatenate([bounds, [c]])
    else:
        wg = np.linalg.solve(w, g)
        target = u_d - wg * max(g @ u_d - c, 0.0) / (g @ wg)
    fin = np.isfinite(bounds)
    return _quadprog(target, w, rows[fin], bounds[fin])


_limits = jax.jit(jax.vmap(project_limits))

#: project_limits's arguments, in order: the names of the recorded QPs' arrays in tests/data
_LIMITS_ARGS = ("u_d", "w", "g", "c", "lo", "hi", "a", "a_lo", "a_hi")


def _recorded_qps(name):
    """The QPs recorded from a closed-loop run, ``tests/data/<name>`` (arrays named as :data:`_LIMITS_ARGS`)."""
    import pathlib

    return np.load(pathlib.Path(__file__).parent / "data" / name)


def test_the_filters_qp_with_joint_rows_equals_a_general_solver():
    """1000 instances where everything can hold, 200 where the half-space cannot and 200 where one joint
    row cannot hold inside the box: quadprog's answer on the rows the documented order keeps, to 1e-9;
    the box always holds, a row that cannot hold gives way and is said, nothing gives way needlessly."""
    rng = np.random.default_rng(30)
    kinds = np.asarray([0] * 1000 + [1] * 200 + [2] * 200)
    inst = [_limits_instance(rng, k) for k in kinds]
    sol = _limits(*(jnp.asarray(np.stack(x)) for x in zip(*inst)))
    assert bool(np.all(sol.converged))
    held, rows_held = np.asarray(sol.held), np.asarray(sol.rows_held)
    worst = 0.0
    for i, x in enumerate(inst):
        ref = _limits_reference(*x, rows_held[i], held[i])
        u = np.asarray(sol.u[i])
        worst = max(worst, float(np.max(np.abs(u - ref)) / (1.0 + np.max(np.abs(ref)))))
        assert np.all(u >= x[4]) and np.all(u <= x[5])          # exactly, not to rounding
    assert worst <= 1e-9, worst
    assert np.all(held[kinds == 0]) and np.all(rows_held[kinds == 0])      # nothing gives way needlessly
    assert not np.any(held[kinds == 1]) and np.all(rows_held[kinds == 1])
    assert np.all(np.sum(~rows_held[kinds == 2], axis=1) == 1)      # that row alone gives way
    n_rows = np.asarray(sol.rows_lower | sol.rows_upper).sum(axis=1)[kinds == 0]
    n_box = np.asarray(sol.at_lower | sol.at_upper).sum(axis=1)[kinds == 0]
    assert n_rows.min() == 0 and n_rows.max() >= 3 and n_box.max() >= 6     # inactive and many active
    assert np.any(np.asarray(sol.half_active)[kinds == 0])


def test_a_joint_row_that_cannot_hold_inside_the_box_gives_way_alone():
    """The Panda's QPs behind the franka loop (24 of the 360 its sec.-V-like run with the robot clipping
    asked for, ``tests/data/panda_franka_qp.npz``; a joint already past what its torques can stop, the
    metric's condition number about 5e8): the rows that no torque of the box meets (by the range of each
    row over the box, computed here) give way, the answer is quadprog's on the rows kept to 1e-8, and
    no row gives way that could hold (with it put back, quadprog still finds a point: before the rows
    were given way ahead of the search, 29 of the run's 350 converged QPs gave one such row away)."""
    d = _recorded_qps("panda_franka_qp.npz")
    sol = _limits(*(jnp.asarray(d[k]) for k in _LIMITS_ARGS))
    assert bool(np.all(sol.converged))
    rows_held, held = np.asarray(sol.rows_held), np.asarray(sol.held)
    for i in range(len(d["index"])):
        x = [d[k][i] for k in _LIMITS_ARGS]
        a, lo, hi, a_lo, a_hi = x[6], x[4], x[5], x[7], x[8]
        top = np.sum(np.maximum(a * lo, a * hi), axis=1)
        bottom = np.sum(np.minimum(a * lo, a * hi), axis=1)
        alone = (top < a_lo) | (bottom > a_hi)
        assert np.any(alone) and not np.any(rows_held[i][alone])
        ref = _limits_reference(*x, rows_held[i], held[i])
        u = np.asarray(sol.u[i])
        assert np.max(np.abs(u - ref)) <= 1e-8 * (1.0 + np.max(np.abs(ref)))
        assert np.all(u >= lo) and np.all(u <= hi)
        for j in np.flatnonzero(~rows_held[i]):
            back = rows_held[i].copy()
            back[j] = True
            with pytest.raises(ValueError):             # quadprog: the constraints are inconsistent
                _limits_reference(*x, back, held[i])


def _full_working_set_qps():
    d = _recorded_qps("panda_franka_qp_full_working_set.npz")
    return [tuple(d[k][i] for k in _LIMITS_ARGS) for i in range(len(d["run"]))]


def test_a_full_working_set_takes_no_step_along_rounding():
    """Three QPs of the Panda behind the franka loop (the joint state 2 samples old, lost commands told;
    runs 11, 26 and 38 of the 1000-surface row, 2026-12-25, at the sample where the search ran to its step
    cap): with seven rows in the working set, the part of a new row's normal off them is rounding, and
    taken as a direction (the jitted search did, the op-by-op one did not) its full step overwrote a
    working row and let a box bound give way. Now the search converges in 17 steps, every joint row
    holds, the half-space gives way, and the answer is quadprog's on what the order keeps, to 1e-8,
    inside the box."""
    inst = _full_working_set_qps()
    sol = _limits(*(jnp.asarray(np.stack(x)) for x in zip(*inst)))
    assert bool(np.all(sol.converged)) and bool(np.all(sol.rows_held)) and not bool(np.any(sol.held))
    assert int(np.max(sol.steps)) < 4 * (4 * N + 1)
    for i, x in enumerate(inst):
        ref = _limits_reference(*x, np.asarray(sol.rows_held[i]), bool(sol.held[i]))
        u = np.asarray(sol.u[i])
        assert np.max(np.abs(u - ref)) <= 1e-8 * (1.0 + np.max(np.abs(ref)))
        assert np.all(u >= x[4]) and np.all(u <= x[5])


def test_the_filters_qp_with_joint_rows_without_them_is_the_box_qp():
    """With the rows unlimited, project_limits is project_box_halfspace (two methods, one answer)."""
    rng = np.random.default_rng(31)
    inst = [_box_instance(rng, int(k)) for k in [0] * 150 + [1] * 50]
    args = [jnp.asarray(np.stack(x)) for x in zip(*inst)]
    inf = jnp.full((len(inst), N), jnp.inf)
    lim = _limits(*args, jnp.broadcast_to(jnp.eye(N), (len(inst), N, N)), -inf, inf)
    box = _box(*args)
    np.testing.assert_allclose(np.asarray(lim.u), np.asarray(box.u), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(lim.held), np.asarray(box.held))


def test_the_filters_qp_with_joint_rows_derivative_against_finite_differences():
    rng = np.random.default_rng(32)
    inst = [_limits_instance(rng, 0) for _ in range(200)]
    s = _limits(*(jnp.asarray(np.stack(x)) for x in zip(*inst)))
    n_b = np.asarray(s.at_lower | s.at_upper).sum(axis=1)
    n_r = np.asarray(s.rows_lower | s.rows_upper).sum(axis=1)
    ok = np.asarray(s.half_active) & (n_b >= 1) & (n_r >= 1) & (n_b + n_r <= 5)
    assert np.any(ok), "no instance with every kind of row active"   # the half-space, bounds and rows
    x = inst[int(np.argmax(ok))]
    args = [jnp.asarray(np.where(np.isinf(v), -1e3, v)) for v in x]     # finite bounds for the differences
    v = jnp.asarray(rng.normal(size=N))

    def loss(*a):
        return jnp.dot(v, project_limits(*a).u)

    _directional_derivatives(loss, args, tuple(range(9)), rng, symmetric=(1,))    # the metric stays symmetric


def test_the_filters_qp_with_joint_rows_as_generated_c(tmp_path, monkeypatch):
    """project_limits as C (its search the kernel fccbf_limits_search, the step count compared too), 300
    instances of every kind and the three of the Panda whose working set fills."""

    def f(u_d, w, g, c, lo, hi, a, a_lo, a_hi):
        s = project_limits(u_d, w, g, c, lo, hi, a, a_lo, a_hi)
        flags = jnp.stack([s.steps, s.held, s.converged, s.half_active]).astype(u_d.dtype)
        return jnp.concatenate([s.u, flags, s.rows_held.astype(u_d.dtype), s.at_lower.astype(u_d.dtype),
                                s.rows_upper.astype(u_d.dtype)])

    rng = np.random.default_rng(33)
    inst = [_limits_instance(rng, trial % 3) for trial in range(300)] + _full_working_set_qps()
    _kernel_against_xla_and_translation(f, ((N,), (N, N), (N,), (), (N,), (N,), (N, N), (N,), (N,)),
                                        ("u_d", "w", "g", "c", "lo", "hi", "a", "a_lo", "a_hi"), inst,
                                        "fccbf_limits_search", tmp_path, monkeypatch)
