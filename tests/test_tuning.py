"""tuning/: gradients checked against central finite differences, forward vs
reverse mode, kinks, admissible parameters, costs, optimiser, checkpoints.

One short problem (sec. V scenario, 300 steps, 2 stiffnesses) is shared by
every test, so its loss and gradient compile once (the problem's compiled
functions are cached per equal problem).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax import ValidationError
from fccbf_tuning import CostWeights, TuningProblem, decode, encode, poles_from_coefficients
from fccbf_tuning.costs import cost_terms, total_cost
from fccbf_tuning.optimize import CHECKPOINT, make_optimizer, tune
from fccbf_tuning.search import random_search

# contact at ~0.06 s, the barrier active from ~0.1 s: both kinks inside 300 steps. The exact J^-1
# (singular_damping=0): this path passes the wrist singularity at ~0.13 s, where the damping's
# lambda would be held constant by the gradient (it is not differentiated), see tuning/problem.py.
PB = TuningProblem(scenario="simulation", horizon=300, batch_size=2, barrier_smoothing=0.05, singular_damping=0.0, engine="vmap")
RNG = np.random.default_rng(7)


def _dir_derivative_fd(theta, v, batch, smoothing=None, eps=1e-5):
    f = lambda e: float(PB.value({k: theta[k] + e * v[k] for k in theta}, batch, smoothing)[0])  # noqa: E731
    return (f(eps) - f(-eps)) / (2 * eps)


def _vdot(g, v):
    return float(sum(jnp.vdot(g[k], v[k]) for k in g))


@pytest.fixture(scope="module")
def start():
    theta = PB.initial_theta()
    batch = PB.training_batch()
    (loss, aux), grad = PB.value_and_grad(theta, batch)
    return theta, batch, loss, aux, grad


def test_training_batch_touches_the_surface(start):
    """Every run is in contact well inside the window (the barrier binds too:
    see the exact-projection test, whose d/d(a, b) is non-zero)."""
    theta, batch, loss, aux, grad = start
    assert float(aux["contact_time_max"]) < 0.2
    assert np.isfinite(float(loss)) and int(aux["divergent"]) == 0


@pytest.mark.parametrize("group", ["poles", "observer_gain", "mass", "damping", "stiffness"])
def test_gradient_matches_central_differences(start, group):
    """Directional derivative along a random direction of each group, float64."""
    theta, batch, _, _, grad = start
    v = {k: jnp.zeros_like(x) for k, x in theta.items()}
    v[group] = jnp.asarray(RNG.normal(size=theta[group].shape))
    an = _vdot(grad, v)
    fd = _dir_derivative_fd(theta, v, batch)
    assert an != 0.0 and np.isfinite(an)
    assert abs(an - fd) <= 1e-5 * abs(fd), (group, an, fd)


def test_forward_and_reverse_mode_agree(start):
    theta, batch, _, _, grad = start
    v = {k: jnp.asarray(RNG.normal(size=x.shape)) for k, x in theta.items()}
    s = jnp.asarray(PB.barrier_smoothing)
    _, jvp = jax.jvp(lambda th: PB.loss(th, batch, s)[0], (theta,), (v,))
    assert abs(float(jvp) - _vdot(grad, v)) <= 1e-9 * abs(float(jvp))


def test_no_nan_or_zero_gradient_with_the_exact_projection(start):
    """smoothing = 0: contact onset and the projection's max are kinks; the
    gradient stays finite, non-zero in every group, and matches differences."""
    theta, batch, _, _, _ = start
    (loss, _), g = PB.value_and_grad(theta, batch, 0.0)
    for k, x in g.items():
        assert np.all(np.isfinite(np.asarray(x))), k
        assert np.any(np.asarray(x) != 0), k
    v = {k: jnp.asarray(RNG.normal(size=x.shape)) for k, x in theta.items()}
    fd = _dir_derivative_fd(theta, v, batch, 0.0)
    assert abs(_vdot(g, v) - fd) <= 1e-4 * abs(fd)


def test_hard_max_kills_the_barrier_gradient_and_smoothing_restores_it(start):
    """The surface 25 cm below a reference asking for 1 N: the constraint never
    binds, so with the exact projection d loss / d(a, b) is exactly zero; a
    smoothing of the order of the margin (here 50 m/s^2) makes it non-zero. (The
    default 0.05 m/s^2 only acts near the boundary: softplus underflows far
    from it.)"""
    theta, batch, _, _, _ = start
    surf = batch.belief.surface
    far = batch.replace(
        plant=batch.plant.replace(origin=batch.plant.origin.at[:, 2].set(-0.5)),
        belief=batch.belief.replace(surface=surf.replace(origin=surf.origin.at[:, 2].set(-0.5))),
        reference=batch.reference.replace(pose=batch.reference.pose.at[:, 2].set(-0.25),
                                          force=batch.reference.force / 50.0),
    )
    (_, aux), g_exact = PB.value_and_grad(theta, far, 0.0)
    assert float(aux["peak_max"]) == 0.0  # never touches
    _, g_smooth = PB.value_and_grad(theta, far, 50.0)
    assert np.all(np.asarray(g_exact["poles"]) == 0.0)
    assert np.all(np.abs(np.asarray(g_smooth["poles"])) > 0.0)
    assert np.all(np.isfinite(np.asarray(g_smooth["poles"])))


def test_kinks_at_the_function_level():
    """Exactly at contact onset and exactly on the constraint boundary the
    derivatives are finite; with smoothing they match differences."""
    sc = fj.paper_scenario("simulation")
    p_on = sc.plant.origin  # penetration exactly 0

    def fz(p, s):
        return fj.contact_force(sc.plant.replace(smoothing=jnp.asarray(s)), p)[2]

    for s in (0.0, 1e-3):
        g = jax.grad(fz)(p_on, s)
        assert np.all(np.isfinite(np.asarray(g)))
        assert float(jnp.abs(g[2])) > 0
    e = 1e-7
    d = jnp.asarray([0.0, 0.0, e])
    fd = (fz(p_on + d, 1e-3) - fz(p_on - d, 1e-3)) / (2 * e)
    assert abs(float(jax.grad(fz)(p_on, 1e-3)[2]) - float(fd)) <= 1e-6 * abs(float(fd))

    u = jnp.asarray([1.0, 2.0, 0.5])
    n = jnp.asarray([0.3, -0.2, 1.0])
    off = jnp.dot(n, u)  # violation exactly 0
    proj = lambda uu, s: fj.project_halfspace(uu, n, off, n, jnp.asarray(s))[0].sum()  # noqa: E731
    for s in (0.0, 0.1):
        assert np.all(np.isfinite(np.asarray(jax.grad(proj)(u, s))))
    fd = (proj(u + 1e-6 * n, 0.1) - proj(u - 1e-6 * n, 0.1)) / 2e-6
    assert abs(float(jnp.dot(jax.grad(proj)(u, 0.1), n)) - float(fd)) <= 1e-6 * max(1.0, abs(float(fd)))


# -- admissible parameters -------------------------------------------------------------

def test_encode_decode_round_trip_and_poles():
    p = PB.initial_params
    theta = encode(p)
    q = decode(theta, p)
    for a, b in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(q)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12)
    l1, l2 = poles_from_coefficients(300.0, 35.0)
    assert (l1, l2) == pytest.approx((15.0, 20.0))
    # any theta gives real negative CBF roots and positive gains
    wild = {k: x + jnp.asarray(RNG.normal(scale=3.0, size=x.shape)) for k, x in theta.items()}
    w = decode(wild, p)
    a, b = float(w.barrier.a), float(w.barrier.b)
    assert a > 0 and b > 0 and b * b >= 4 * a * (1 - 1e-12)
    assert np.all(np.asarray(w.observer.gain) > 0) and np.all(np.asarray(w.impedance.damping) > 0)


@pytest.mark.parametrize("change, needle", [
    (lambda p: p.replace(barrier=p.barrier.replace(a=jnp.asarray(400.0), b=jnp.asarray(35.0))), "complex roots"),
    (lambda p: p.replace(barrier=p.barrier.replace(a=jnp.asarray(-1.0))), "barrier.a"),
    (lambda p: p.replace(impedance=p.impedance.replace(damping=p.impedance.damping.at[2].set(0.0))), "impedance.damping"),
    (lambda p: p.replace(observer=p.observer.replace(gain=-p.observer.gain)), "observer.gain"),
])
def test_inadmissible_start_is_refused_by_name(change, needle):
    with pytest.raises(ValidationError, match=needle):
        PB.initial_theta(change(PB.initial_params))


def test_problem_and_weights_validate():
    with pytest.raises(ValidationError, match="tune"):
        TuningProblem(tune=("poles", "nope"))
    with pytest.raises(ValidationError, match="excess"):
        CostWeights(excess=-1.0)
    with pytest.raises(ValidationError, match="unknown term"):
        CostWeights.parse("speed=3")
    with pytest.raises(ValidationError, match="fused.*devices=1 and knots=0"):
        TuningProblem(fused=True, knots=4)
    w = CostWeights.parse("tracking=2, tracking_norm=squared")
    assert w.tracking == 2.0 and w.tracking_norm == "squared" and w.excess == CostWeights().excess


def test_cost_terms_on_a_known_force_profile():
    """Force ramps 0 -> 12 N over 1 s then holds; F_d = F_max = 10 N, dt = 1 ms."""
    dt, steps = 1e-3, 2000
    t = np.arange(steps) * dt
    f = np.where(t < 0.2, 0.0, np.minimum((t - 0.2) / 0.8 * 12.0, 12.0))
    f = np.where(t < 0.2, -1.0, f)  # in the air before 0.2 s
    traj = fj.Trajectory(*[None] * len(fj.Trajectory._fields))._replace(
        force_normal=jnp.asarray(f), pose=jnp.zeros((steps, 6)), gamma=jnp.ones((steps, 6)),
        status=jnp.zeros(steps, jnp.int32))
    m = fj.rollout_measures(traj, 10.0, 10.0, jnp.zeros(3), jnp.asarray([0.0, 0.0, -1.0]), dt)
    assert float(m.peak_force) == pytest.approx(12.0)
    assert float(m.contact_time) == pytest.approx(0.201, abs=1e-9)  # first sample with F > 0
    window = t >= 0.201 - 1e-12
    assert float(m.tracking_abs) == pytest.approx(dt * np.abs(f - 10)[window].sum())
    assert float(m.excess) == pytest.approx(dt * (np.maximum(f - 10, 0) ** 2).sum())
    assert float(m.effort) == pytest.approx(6 * steps * dt)
    terms = cost_terms(m, 10.0, 10.0)
    assert float(terms["peak"]) == pytest.approx(0.04)
    c = total_cost(terms, CostWeights(), jnp.asarray(False))
    assert float(c) == pytest.approx(sum(getattr(CostWeights(), k) * float(v) for k, v in terms.items()))
    assert float(total_cost(terms, CostWeights(), jnp.asarray(True))) == 10.0


# -- optimiser, checkpoints, baseline --------------------------------------------------

def test_adam_lowers_the_loss_and_resume_continues_exactly(tmp_path, start):
    (tmp_path / "a").mkdir()
    a = tune(PB, steps=3, out=tmp_path / "a", progress=False, log=lambda *_: None)
    assert a["rollouts"] == 3 * PB.batch_size
    assert a["best_loss"] < a["history"][0]["loss"]
    assert all(h["accepted"] for h in a["history"])
    (tmp_path / "b").mkdir()
    tune(PB, steps=2, out=tmp_path / "b", checkpoint_every=1, progress=False, log=lambda *_: None)
    b = tune(PB, steps=3, out=tmp_path / "b", resume=True, progress=False, log=lambda *_: None)
    assert len(b["history"]) == 3
    for k in a["theta"]:
        np.testing.assert_allclose(np.asarray(a["last_theta"][k]), np.asarray(b["last_theta"][k]), rtol=1e-12)
    with pytest.raises(ValidationError, match="other settings"):
        tune(PB, steps=4, lr=0.5, out=tmp_path / "b", resume=True, progress=False, log=lambda *_: None)
    with pytest.raises(ValidationError, match="no checkpoint"):
        tune(PB, steps=1, out=tmp_path / "c", resume=True, progress=False)
    meta = json.loads(str(np.load(tmp_path / "b" / CHECKPOINT)["meta"]))
    assert meta["step"] == 3


def test_optimizer_options_validate():
    with pytest.raises(ValidationError, match="optimizer"):
        make_optimizer("sgd")
    with pytest.raises(ValidationError, match="learning rate"):
        make_optimizer("adam", lr=0.0)
    with pytest.raises(ValidationError, match="clip"):
        make_optimizer("adam", clip=-1.0)


def test_random_search_respects_the_budget(start):
    theta, batch, loss, _, _ = start
    r = random_search(PB, 2 + 2 * 2 * 2, population=2, progress=False)
    assert r["rollouts"] <= 2 + 2 * 2 * 2
    assert len(r["history"]) == 3
    assert r["history"][0]["best_loss"] == pytest.approx(float(loss), rel=1e-12)


@pytest.mark.extended  # 300 s on 2 cores: the jitted L-BFGS step compiles the gradient twice (zoom line search)
def test_lbfgs_lowers_the_loss(tmp_path):
    r = tune(PB, optimizer="lbfgs", steps=2, progress=False, log=lambda *_: None)
    assert all(h["accepted"] for h in r["history"])
    assert r["history"][1]["loss"] < r["history"][0]["loss"]


@pytest.mark.extended  # 190 s on 2 cores
def test_gradient_at_3000_steps_matches_central_differences():
    """The tuning horizon itself (sec. VI scenario, 3 s): reverse mode vs
    central differences per group. Measured (docs/tuning_montecarlo.md): 4e-8 to 9e-8 for four
    groups, 2.8e-5 for the observer gain; asserted 1e-4."""
    from fccbf_tuning.gradcheck import gradient_check

    pb = TuningProblem(scenario="experiment", horizon=3000, batch_size=1, engine="vmap")
    res = gradient_check(pb)
    assert res["max_rel_error"] <= 1e-4, res


def test_robust_objective_gradient_matches_finite_differences():
    """The robust problem: the barrier that is told only [100, 2000] N/m, one
    fixed belief of 250 N/m on surfaces of 100-2000 N/m, sensor noise and
    bias, the CVaR of the worse run of two, a cost limit 0.5 N below F_max,
    and two-knot gain schedules: its margin, poles and stiffness groups
    against central differences. A constant schedule costs what constant
    gains cost."""
    pb = TuningProblem(engine="vmap", scenario="simulation", controller="fcscc", barrier="robust", horizon=300, batch_size=2,
                       singular_damping=0.0, model_stiffness=250.0, noise_std=0.1, bias=0.05, force_margin=0.2,
                       tune=("poles", "margin", "stiffness"), risk="cvar", cvar_alpha=0.5, limit_margin=0.5,
                       knots=2)
    theta, batch = pb.initial_theta(), pb.training_batch()
    assert theta["poles"].shape == (2, 2) and theta["margin"].shape == (2,)
    assert np.allclose(np.asarray(batch.model_stiffness), 250.0)
    assert float(pb.params_of(theta).barrier.force_margin) == pytest.approx(0.2)
    (loss, aux), g = pb.value_and_grad(theta, batch)
    assert np.isfinite(float(loss)) and int(aux["divergent"]) == 0
    costs = np.asarray(aux["run_costs"])
    assert float(loss) == pytest.approx(costs.max(), rel=1e-12) and costs.min() < costs.max()
    rng = np.random.default_rng(263)    # its own directions: not the module's RNG, whose state depends on order
    for group in ("poles", "margin", "stiffness"):
        v = {k: jnp.zeros_like(x) for k, x in theta.items()}
        v[group] = jnp.asarray(rng.normal(size=np.shape(theta[group])))
        f = lambda e: float(pb.value({k: theta[k] + e * v[k] for k in theta}, batch)[0])  # noqa: E731
        # Richardson's central difference from steps 2e-4 and 1e-4: the plain difference at 1e-4 leaves a
        # truncation error of a few 1e-6 in the poles' direction (the barrier's curvature), rounding at
        # 1e-5 is a few 1e-7 in the stiffness direction; the extrapolation is good to about 1e-7 in all three
        d = lambda h: (f(h) - f(-h)) / (2 * h)  # noqa: E731
        fd = (4 * d(1e-4) - d(2e-4)) / 3
        an = _vdot(g, v)
        assert an != 0.0 and abs(an - fd) <= 1e-5 * abs(fd), (group, an, fd)
    # the schedule's knots are separate parameters: moving the last knot only changes the late samples
    assert float(jnp.max(jnp.abs(g["poles"][0] - g["poles"][1]))) > 0
    import dataclasses

    flat = dataclasses.replace(pb, knots=0)
    assert float(flat.value(flat.initial_theta(), batch)[0]) == pytest.approx(float(loss), rel=1e-12)
    with pytest.raises(ValidationError, match="risk"):
        TuningProblem(risk="var")
    with pytest.raises(ValidationError, match="limit_margin"):
        TuningProblem(limit_margin=10.0)
    with pytest.raises(ValidationError, match="knots"):
        TuningProblem(knots=-1)
    with pytest.raises(ValidationError, match="margin"):
        TuningProblem(tune=("margin",))  # the paper's barrier has no margin
    with pytest.raises(ValidationError, match="model_stiffness and mismatch"):
        TuningProblem(model_stiffness=450.0, mismatch=0.2)
    with pytest.raises(ValidationError, match="noise_std"):
        TuningProblem(noise_std=float("nan"))


def test_fccbf_tunes_defaults_are_the_honest_problem():
    """No options: the sensor FCSCC under the robust barrier told the interval, trained and checked with one
    fixed belief and sensor noise; ``--barrier paper`` is the paper's problem (NDOB, the true stiffness)."""
    from fccbf_tuning.cli import PAPER_DEFAULTS, build_parser, resolve_defaults, told_truth_line

    a = build_parser().parse_args([])
    resolve_defaults(a)
    assert (a.barrier, a.controller, a.noise, a.risk, a.holdout) == ("robust", "fcscc", 0.1, "cvar", 1000)
    assert a.model_stiffness == pytest.approx(np.sqrt(100.0 * 2000.0)) and told_truth_line(a) == ""
    assert a.budget > 0 and a.limit_margin > 0 and a.engine == "auto"
    a = build_parser().parse_args(["--barrier", "paper"])
    resolve_defaults(a)
    assert all(getattr(a, k) == v for k, v in PAPER_DEFAULTS.items()) and a.model_stiffness is None
    assert "TRUE stiffness" in told_truth_line(a)
    a = build_parser().parse_args(["--controller", "fcscc_ndob", "--fused"])
    resolve_defaults(a)
    assert a.noise == 0.0 and a.engine == "fused"      # the observer reads no sensor
    with pytest.raises(ValidationError, match="--fused and --engine vmap"):
        resolve_defaults(build_parser().parse_args(["--fused", "--engine", "vmap"]))


# -- the commands, end to end ------------------------------------------------------------
# fccbf-tune on this file's problem (its compiled loss and gradient are shared), then fccbf-jax
# montecarlo on the params file it wrote

def test_fccbf_tune_then_montecarlo_commands(tmp_path, capsys):
    from fccbf_jax.apps.cli import main as fccbf_main
    from fccbf_jax.apps.params_io import FORMAT
    from fccbf_tuning.cli import main as tune_main

    out = tmp_path / "tune"
    args = ["--out", str(out), "--scenario", "simulation", "--horizon", "300", "--batch", "2", "--steps", "2",
            "--holdout", "3", "--quiet", "--singular-damping", "0", "--optimizer", "adam",
            "--barrier", "paper", "--engine", "vmap"]  # = test_tuning.py's problem
    assert tune_main(args) == 0
    doc = json.loads((out / "tuned_params.json").read_text())
    assert doc["format"] == FORMAT and len(doc["history"]) == 2
    # the paper's problem tells the controller the truth, and every output says so first
    assert doc["told_truth"].startswith("NOTE: training tells the controller the TRUE stiffness")
    assert list(doc)[0] == "told_truth" and capsys.readouterr().out.startswith("NOTE: training tells")
    assert (out / "heldout.md").read_text().startswith("NOTE: training told the controller the TRUE stiffness")
    assert doc["engine"]["name"] == "vmap"
    assert set(doc["heldout"]["stats"]) == {"paper", "tuned", "random_search"}
    assert doc["initial"]["barrier"]["a"] == 300.0 and doc["params"] != doc["initial"]
    for name in ("loss.png", "heldout.png", "forces_before_after.png", "heldout.md", "checkpoint.npz"):
        assert (out / name).stat().st_size > 100, name
    # never overwrites without asking; resume continues from the checkpoint
    before = (out / "tuned_params.json").stat().st_mtime_ns
    assert tune_main(args) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "tuned_params.json").stat().st_mtime_ns == before
    more = list(args)
    more[more.index("--steps") + 1] = "3"
    assert tune_main(more + ["--resume"]) == 0
    assert len(json.loads((out / "tuned_params.json").read_text())["history"]) == 3

    mc = tmp_path / "mc"
    assert fccbf_main(["montecarlo", "--params", str(out / "tuned_params.json"), "--n", "3", "--steps", "300",
                       "--out", str(mc)]) == 0
    res = json.loads((mc / "montecarlo.json").read_text())
    assert set(res["stats"]) == {"paper", "tuned"}
    assert res["stats"]["paper"]["runs"] == 3 and "tracking_iae_mean_Ns" in res["stats"]["tuned"]
    assert len(res["per_run"]["tuned"]["peak_force"]) == 3
    assert (mc / "montecarlo.png").stat().st_size > 10_000
    assert "| divergent runs |" in (mc / "montecarlo.md").read_text()
    assert fccbf_main(["montecarlo", "--params", str(tmp_path / "nope.json"), "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
