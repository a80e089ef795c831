"""The robust barrier: the force limit on surfaces the controller does not
know (one fixed stiffness belief, 4x too soft), against the paper's barrier in
the same test; contact laws; gradients of its parameters; bad beliefs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from conftest import RUN
from fccbf_jax.sim.batch import contact_batch

# at 1 kHz the sampled robust barrier overshoots F_max by a few 1e-3 relative
# on the stiffest surfaces (docs/robust_overview.md: held-out Monte Carlo); asserted with margin
SAMPLING_TOL = 2e-3
HORIZON = 600  # the sec. V approach touches at ~0.18 s; the peak comes within 0.3 s


def _one(batch):
    return jax.tree_util.tree_map(lambda x: x[0], batch)


@pytest.fixture(scope="module")
def underestimated():
    """Sec. V scenario, true surface 1000 N/m, the controller told 250 N/m (4x
    too soft) and, for the robust barrier, only the interval [100, 2000] N/m."""
    sc = fj.paper_scenario("simulation")
    b = _one(contact_batch(sc, jnp.asarray([1000.0]), model_stiffness=jnp.asarray([250.0]),
                           belief_interval=(100.0, 2000.0), reference="fixed"))
    return sc, b


@pytest.mark.parametrize("key", ["fcscc", "fcscc_ndob"])
def test_robust_barrier_holds_where_the_paper_barrier_breaks(underestimated, key):
    sc, b = underestimated
    peaks = {}
    for barrier in ("paper", "robust"):
        # damped J^-1 at the Puma's wrist singularity (as in the Monte Carlo), so only the barrier differs
        cfg = fj.CONTROLLERS[key].replace(barrier=barrier, singular_damping=0.05)
        tr = RUN(sc.robot, sc.params[key], b.belief, b.plant, b.reference, sc.q0, sc.qd0, config=cfg, steps=HORIZON)
        assert not np.any(np.asarray(tr.status) & fj.NONFINITE), barrier
        peaks[barrier] = float(np.max(np.asarray(tr.force_normal)))
        if barrier == "robust":
            assert peaks[barrier] > 0.95 * sc.force_max  # it does push up to the limit, not stop short
            k_bar = np.asarray(tr.stiffness_bound)
            assert np.all(k_bar >= 100.0) and np.all(k_bar <= 2000.0)
            # once in contact the bound is valid: never below the true stiffness
            assert np.all(k_bar[np.asarray(tr.force_normal) > 0] >= 1000.0 * (1 - 1e-9))
    assert peaks["paper"] > 1.5 * sc.force_max, peaks  # 132 N (NDOB) with a 4x-wrong belief
    assert peaks["robust"] <= sc.force_max * (1 + SAMPLING_TOL), peaks


def test_robust_barrier_with_the_exact_stiffness_has_the_papers_poles():
    """Told the truth (K_lo = K_hi = K, no margin) the robust barrier's closed
    loop at the limit is h'' + b h' + a h = 0: it settles at F_max like the
    paper's barrier and its force bound equals K."""
    sc = fj.paper_scenario("experiment")
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust")
    tr = RUN(sc.robot, sc.params["fcscc"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=3000)
    f = np.asarray(tr.force_normal)
    assert f.max() <= sc.force_max * (1 + 1e-6)
    assert f[-1] == pytest.approx(sc.force_max, rel=1e-3)
    np.testing.assert_allclose(np.asarray(tr.stiffness_bound), 1000.0)


def test_fast_root():
    np.testing.assert_allclose(float(fj.fast_root(300.0, 35.0)), 20.0)
    np.testing.assert_allclose(float(fj.fast_root(100.0, 20.0)), 10.0)  # double root: finite
    g = jax.grad(lambda a: fj.fast_root(a, 20.0))(100.0)
    assert np.isfinite(float(g))


def test_stiffness_bound_is_an_upper_bound_of_the_truth():
    """K_bar >= K for any lower bound of the true penetration (the one measured from the point where the
    force established contact is short of the truth by the penetration there), and the interval's ends
    where the secant says nothing or too much; a proven stiffness raises the cap."""
    sc = fj.paper_scenario("experiment")
    bel = sc.interval_belief(100.0, 2000.0, surface_offset=0.01)
    rng = np.random.default_rng(0)
    for _ in range(50):
        k = rng.uniform(100, 2000)
        s_true = rng.uniform(0, 0.1)
        short = rng.uniform(0, 0.5) * s_true      # the penetration at the anchor
        kb = float(fj.stiffness_bound(bel, k * s_true, s_true - short))
        assert 100.0 <= kb <= 2000.0 and kb >= k * (1 - 1e-12)
    assert float(fj.stiffness_bound(bel, 5.0, 0.0)) == 2000.0  # no measured penetration yet: K_hi
    assert float(fj.stiffness_bound(bel, 5.0, 0.0, 8000.0)) == 8000.0  # an adapted cap


@pytest.mark.parametrize("law", ["hertz", "hunt-crossley"])
def test_contact_laws(law):
    sc = fj.paper_scenario("experiment")
    env = fj.contact_law(sc.plant, law, equivalent_stiffness=500.0, force_reference=10.0)
    p, alpha = fj.CONTACT_LAWS[law]
    n = np.asarray(env.normal)
    s_d = 10.0 / 500.0  # where the linear spring of 500 N/m gives 10 N
    pos = np.asarray(env.origin) + s_d * n
    assert float(fj.normal_force(env, fj.contact_force(env, pos))) == pytest.approx(10.0, rel=1e-9)
    f_half = float(fj.normal_force(env, fj.contact_force(env, np.asarray(env.origin) + 0.5 * s_d * n)))
    assert f_half == pytest.approx(10.0 * 0.5 ** p, rel=1e-9)
    v = 0.1 * n  # pressing at 0.1 m/s: Hunt-Crossley adds 1.5 alpha v of the elastic force
    f_v = float(fj.normal_force(env, fj.contact_force(env, pos, v)))
    assert f_v == pytest.approx(10.0 * (1 + 1.5 * alpha * 0.1), rel=1e-9)
    if alpha > 0:  # fast retraction: the damping would pull, the contact does not (no adhesion)
        assert float(fj.normal_force(env, fj.contact_force(env, pos, -100.0 * n))) == 0.0
    assert float(fj.normal_force(env, fj.contact_force(env, np.asarray(env.origin) - 0.01 * n, v))) == 0.0
    # the gradient at first touch is finite (the power's kink)
    g = jax.grad(lambda x: fj.normal_force(env, fj.contact_force(env, jnp.asarray(env.origin) + x * n)))(0.0)
    assert np.isfinite(float(g))


@pytest.mark.parametrize("law", ["hertz", "hunt-crossley"])
def test_robust_barrier_on_nonlinear_contact(law):
    """The plant's law is not the controller's linear model; the robust
    barrier, told p_max = 1.5 and the interval of local stiffness, keeps the limit."""
    sc = fj.paper_scenario("simulation")
    b = _one(contact_batch(sc, jnp.asarray([1000.0]), model_stiffness=jnp.asarray([250.0]), reference="fixed",
                           belief_interval=(100.0, 3000.0), law_exponent=1.5, law=law))
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust")
    tr = RUN(sc.robot, sc.params["fcscc"], b.belief, b.plant, b.reference, sc.q0, sc.qd0, config=cfg, steps=HORIZON)
    f = np.asarray(tr.force_normal)
    assert 0.95 * sc.force_max < f.max() <= sc.force_max * (1 + SAMPLING_TOL)


def test_gradients_of_the_robust_barrier_match_finite_differences():
    """d(cost)/d(force_margin, K_hi, delta, a) through 400 steps of the
    robust NDOB-FCSCC on a surface 2x stiffer than believed."""
    sc = fj.paper_scenario("simulation")
    b = _one(contact_batch(sc, jnp.asarray([500.0]), model_stiffness=jnp.asarray([250.0]), reference="fixed",
                           belief_interval=(100.0, 2000.0), belief_offset=0.002))
    cfg = fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust")
    p0 = sc.params["fcscc_ndob"]

    def cost(x):
        margin, k_hi, delta, a = x[0], x[1], x[2], x[3]
        p = p0.replace(barrier=p0.barrier.replace(force_margin=margin, a=a))
        bel = b.belief.replace(stiffness_high=k_hi, surface_offset=delta)
        tr = fj.rollout(sc.robot, p, bel, b.plant, b.reference, sc.q0, sc.qd0, config=cfg, steps=400, engine="vmap")
        return jnp.mean(tr.force_normal) + 0.1 * jnp.mean(tr.pose[:, 2])

    x0 = jnp.asarray([1.0, 2000.0, 0.002, 300.0])
    f = jax.jit(cost)
    g = np.asarray(jax.jit(jax.grad(cost))(x0))
    for i, eps in enumerate((1e-4, 1e-2, 1e-7, 1e-3)):
        e = jnp.zeros(4).at[i].set(eps)
        fd = float((f(x0 + e) - f(x0 - e)) / (2 * eps))
        assert g[i] != 0.0 and np.isfinite(g[i])
        assert abs(g[i] - fd) <= 1e-4 * abs(fd) + 1e-9, (i, g[i], fd)


def test_bad_beliefs_are_refused_and_nan_forces_flagged():
    sc = fj.paper_scenario("simulation")
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust")

    def go(belief, noise=None):
        return fj.rollout(sc.robot, sc.params["fcscc"], belief, sc.plant, sc.reference, sc.q0, sc.qd0,
                          config=cfg, steps=5, force_noise=noise, engine="vmap")

    with pytest.raises(fj.ValidationError, match=r"K_lo <= K_hi"):
        go(sc.interval_belief(2000.0, 100.0))
    with pytest.raises(fj.ValidationError, match=r"stiffness_low.*> 0"):
        go(sc.interval_belief(0.0, 100.0))
    with pytest.raises(fj.ValidationError, match=r"stiffness_high.*> 0"):
        go(sc.interval_belief(5.0, -1.0))
    with pytest.raises(fj.ValidationError, match=r"surface_offset.*>= 0"):
        go(sc.interval_belief(100.0, 2000.0, surface_offset=-0.01))
    with pytest.raises(fj.ValidationError, match=r"law_exponent.*>= 1"):
        go(sc.interval_belief(100.0, 2000.0, law_exponent=0.5))
    p = sc.params["fcscc"]
    with pytest.raises(fj.ValidationError, match=r"force_margin.*< F_max"):
        fj.rollout(sc.robot, p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(60.0))), sc.belief,
                   sc.plant, sc.reference, sc.q0, sc.qd0, config=cfg, steps=5, engine="vmap")
    with pytest.raises(fj.ValidationError, match="K_lo <= K_hi"):
        contact_batch(sc, jnp.asarray([500.0]), belief_interval=(900.0, 400.0))
    with pytest.raises(ValueError, match="barrier must be one of"):
        fj.ControllerConfig(barrier="magic")
    noise = jnp.zeros((5, 3)).at[2].set(jnp.nan)
    tr = go(sc.interval_belief(100.0, 2000.0), noise)
    status = np.asarray(tr.status)
    # flagged, never a silent NaN: the controller used the last finite reading for that sample and went on
    assert status[2] & fj.status.NONFINITE_INPUT and not np.any(status & fj.NONFINITE)
    assert not np.any(np.delete(status, 2) & fj.status.NONFINITE_INPUT)
    assert np.all(np.isfinite(np.asarray(tr.q))) and np.all(np.isfinite(np.asarray(tr.gamma)))


def test_the_push_bound_engages_only_where_the_belief_is_proven_wrong():
    """The push bound (docs/robust_barrier.md, "The push bound"): once BELIEF_VIOLATED is set and contact is
    established, no torque the half-space admits pushes harder than ``min(F_max - m, F_ub + PUSH_RATE h+,
    max(P(tau_last), 0) + (h - m)+)``, ``P(tau) = m_eff a0_n(tau)`` computed here from the arm's own mass
    matrix, whether the last torque pushed or pulled; while the belief stands the half-space is the one
    without it (the runs inside the statement are unchanged)."""
    from fccbf_jax.control.robust import CONTACT_FIELDS, PUSH_RATE, contact_init, robust_constraint
    from fccbf_jax.control.task import task_state

    sc = fj.paper_scenario("simulation")
    bp = sc.params["fcscc"].barrier.replace(force_margin=jnp.asarray(0.5))
    q = jnp.asarray(sc.q0)
    ts = task_state(sc.robot, q, 0.01 * jnp.ones_like(q), jnp.diag(jnp.asarray([1.0, -1.0, -1.0])))
    bel = sc.interval_belief(100.0, 2000.0)
    bel = bel.replace(surface=bel.surface.replace(origin=ts.pose[:3] - 0.005 * bel.normal))  # the tool 5 mm in
    mass_solve = lambda v: jnp.linalg.solve(ts.mass, v)  # noqa: E731
    n, jv = bel.normal, ts.jacobian[:3]
    m_eff = 1.0 / (n @ jv @ jnp.linalg.solve(ts.mass, jv.T @ n))

    def push(tau):
        return float(m_eff * (n @ (jv @ jnp.linalg.solve(ts.mass, tau - ts.bias)) + n @ ts.jdot_qd[:3]))

    force = 30.0
    tau_ext = jv.T @ (force * n)
    # contact established at the tool, with or without the belief proven wrong
    ev = contact_init(q.dtype).at[0].set(1.0)
    for i in (1, 4, 10):          # the anchor, the free point and the last position: here
        ev = ev.at[i:i + 3].set(ts.pose[:3])
    violated = ev.at[CONTACT_FIELDS.index("belief_violated")].set(1.0)

    def push_torque(p):   # a torque whose push is p (the push is affine in the torque)
        t = jv.T @ n
        return ts.bias + t * ((p - push(ts.bias)) / (push(ts.bias + t) - push(ts.bias)))

    def halfspace(evidence, last_tau):
        hs, *_ = robust_constraint(bp, bel, ts, jnp.asarray(force), jnp.zeros(()), tau_ext, mass_solve, evidence,
                                   sc.dt, last_tau=last_tau)
        return hs

    rng = np.random.default_rng(0)
    for last_push in (15.0, -20.0):   # the last torque pushed (the rate term binds), or it pulled (from zero)
        last = push_torque(last_push)
        np.testing.assert_allclose(push(last), last_push, rtol=1e-9)
        free = halfspace(ev, last)
        hs = halfspace(violated, last)
        assert float(hs.offset) < float(free.offset)
        h, m = float(hs.h), float(bp.force_margin)
        bound = min(float(bp.force_max) - m, float(bp.force_max) - h + PUSH_RATE * max(h, 0.0),
                    max(last_push, 0.0) + max(h - m, 0.0))
        admitted = 0
        for _ in range(200):
            tau = last + jnp.asarray(rng.normal(0.0, 30.0, q.shape))
            if float(hs.normal @ tau) <= float(hs.offset):
                admitted += 1
                assert push(tau) <= bound + 1e-9
        assert admitted > 10
        # the half-space's boundary is the bound: the torque on it along g pushes exactly that hard
        g = hs.normal
        tau_b = last + g * (hs.offset - g @ last) / (g @ g)
        np.testing.assert_allclose(push(tau_b), bound, rtol=1e-9)
    # while the belief stands the push bound is not there
    plain, *_ = robust_constraint(bp, bel, ts, jnp.asarray(force), jnp.zeros(()), tau_ext, mass_solve, ev, sc.dt)
    np.testing.assert_array_equal(halfspace(ev, push_torque(35.0)).offset, plain.offset)


def test_the_observers_first_late_reading_is_taken_where_the_tool_starts():
    """The NDOB's reconstructed reading of the last sample is read at the last sample's tool position; at the
    first sample that is where the tool starts (``controller_init``), not the base frame's origin: an arm
    whose base is beyond the believed plane (the Panda's set-up) was flagged ``BELIEF_VIOLATED`` at its
    first sample, the evidence saying "no force at a stated penetration" (the bug behind every NDOB run on
    the Panda being flagged, docs/real_loop.md)."""
    from fccbf_jax.control.controller import controller_init
    from fccbf_jax.control.robust import CONTACT_VIOLATED, contact_init, contact_update
    from fccbf_jax.control.task import task_state

    sc = fj.paper_scenario("simulation")
    q = jnp.asarray(sc.q0)
    ts = task_state(sc.robot, q, jnp.zeros_like(q), jnp.diag(jnp.asarray([1.0, -1.0, -1.0])))
    bel = sc.interval_belief(100.0, 2000.0)
    # a plane facing down 5 cm above the tool (the Puma's tool is below its base): the base origin, above
    # the plane, lies beyond it
    up = jnp.asarray([0.0, 0.0, 1.0])
    bel = bel.replace(surface=bel.surface.replace(rotation=jnp.eye(3), origin=ts.pose[:3] + 0.05 * up))
    n = bel.normal
    assert float(n @ (jnp.zeros(3) - bel.origin)) > 0.0 > float(n @ (ts.pose[:3] - bel.origin))
    bp = sc.params["fcscc_ndob"].barrier
    cfg = fj.CONTROLLERS["fcscc_ndob"].replace(barrier="robust")
    start = controller_init(sc.params["fcscc_ndob"], cfg, ts).contact
    np.testing.assert_array_equal(np.asarray(start[10:13]), np.asarray(ts.pose[:3]))
    zero = jnp.zeros(())
    new, _ = contact_update(bp, bel, ts, zero, zero, start, late=True)
    assert float(new[CONTACT_VIOLATED]) == 0.0
    wrong, _ = contact_update(bp, bel, ts, zero, zero, contact_init(q.dtype), late=True)   # the old start
    assert float(wrong[CONTACT_VIOLATED]) == 1.0


def test_the_robust_half_space_has_a_finite_gradient_where_no_room_is_left():
    """Above the limit (``h <= 0``: no penetration room left) the brake is the stop within a sample. Its
    division by the room was taken anyway and its derivative, about ``1 / room^2``, overflowed: the
    gradient through the half-space came out NaN (a zero cotangent times infinity), and from the first
    training run to reach ``h <= 0`` fccbf-tune's robust problem had a NaN gradient in every group
    (found by its default run, 2026-12-22). The gradient is now finite, in and out of the brake."""
    from fccbf_jax.control.robust import contact_init, robust_constraint
    from fccbf_jax.control.task import task_state

    sc = fj.paper_scenario("simulation")
    q = jnp.asarray(sc.q0)
    bel = sc.interval_belief(100.0, 2000.0)
    for qd_scale, force in ((0.05, 60.0), (-0.05, 60.0), (0.05, 49.0)):
        ts = task_state(sc.robot, q, qd_scale * jnp.ones_like(q), jnp.diag(jnp.asarray([1.0, -1.0, -1.0])))
        b = bel.replace(surface=bel.surface.replace(origin=ts.pose[:3] - 0.005 * bel.normal))
        mass_solve = lambda v, ts=ts: jnp.linalg.solve(ts.mass, v)  # noqa: E731
        ev = contact_init(q.dtype).at[0].set(1.0)
        for i in (1, 4, 10):
            ev = ev.at[i:i + 3].set(ts.pose[:3])
        tau_ext = ts.jacobian[:3].T @ (force * b.normal)

        def offset(x, ts=ts, b=b, ev=ev, tau_ext=tau_ext, mass_solve=mass_solve, force=force):
            bp = sc.params["fcscc"].barrier.replace(a=x[0], b=x[1], force_margin=x[2])
            hs, *_ = robust_constraint(bp, b, ts, jnp.asarray(force), jnp.zeros(()), tau_ext, mass_solve, ev, sc.dt)
            return hs.offset

        x = jnp.asarray([float(sc.params["fcscc"].barrier.a), float(sc.params["fcscc"].barrier.b), 0.5])
        g = jax.grad(offset)(x)
        assert np.all(np.isfinite(np.asarray(g))), (qd_scale, force, g)
