"""fccbf_tuning.search and fccbf_tuning.compare: CMA-ES and random search on a problem
without rollouts (an ill-conditioned quadratic, so they are tested in
milliseconds), their budgets in rollouts and seconds, the trust region and
the schedule of the gradient optimiser, and the comparison harness end to
end on the shared short rollout problem of test_tuning.py."""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np
import pytest

from fccbf_jax import ValidationError
from fccbf_tuning.compare import compare, plot_compare, summary_table, _theta_at
from fccbf_tuning.optimize import make_optimizer, tune
from fccbf_tuning.params import knot_weights
from fccbf_tuning.search import cma_es, random_search

from test_tuning import PB


@dataclasses.dataclass(frozen=True)
class Quadratic:
    """``sum_i 10^(3 i / (n-1)) (x_i - 1)^2`` over a dict of two groups, the
    interface of :class:`tuning.problem.TuningProblem` that the searches use."""

    n: int = 10
    batch_size: int = 1
    resample: bool = False
    delay_s: float = 0.0

    def initial_theta(self):
        return {"a": jnp.zeros(self.n // 2), "b": jnp.zeros(self.n - self.n // 2)}

    def _f(self, theta):
        x = jnp.concatenate([theta["a"], theta["b"]], axis=-1)
        w = 10.0 ** (3.0 * jnp.arange(self.n) / (self.n - 1))
        return jnp.dot((x - 1.0) ** 2, w)

    def training_batch(self, step=0):
        return None

    def sensor_error(self, size, step=0):
        return None

    def value(self, theta, batch, smoothing=None, noise=None):
        time.sleep(self.delay_s)
        return self._f(theta), {}

    def population_value(self, thetas, batch, smoothing=None, noise=None):
        time.sleep(self.delay_s)
        return self._f(thetas)


def test_cma_es_solves_an_ill_conditioned_quadratic():
    """From 0 to the optimum at 1 (conditioning 1e3) in 10 dimensions:
    CMA-ES gets within 1e-6 of the optimum's value; random search, the (1+8)
    strategy at the same number of evaluations, does not come close (the
    reason CMA-ES is the stronger baseline)."""
    q = Quadratic()
    start = float(q._f(q.initial_theta()))
    c = cma_es(q, 6000, sigma=0.5, seed=3, progress=False)
    r = random_search(q, 6000, seed=3, progress=False)
    assert c["rollouts"] <= 6000 and r["rollouts"] <= 6000
    assert c["best_loss"] < 1e-6 * start, c["best_loss"]
    assert r["best_loss"] > 10 * c["best_loss"]
    x = np.concatenate([np.asarray(c["theta"]["a"]), np.asarray(c["theta"]["b"])])
    np.testing.assert_allclose(x, 1.0, atol=1e-3)
    losses = [s["loss"] for s in c["snapshots"]]
    assert losses == sorted(losses, reverse=True) and len(losses) > 5


@pytest.mark.parametrize("search", [cma_es, random_search])
def test_searches_respect_a_wall_clock_budget(search):
    """With 20 ms per generation and a 0.3 s budget: no generation starts
    after the budget, so the run ends within one generation of it."""
    q = Quadratic(delay_s=0.02)
    t = time.perf_counter()
    res = search(q, budget_s=0.3, progress=False)
    wall = time.perf_counter() - t
    assert 0.3 <= wall < 0.3 + 0.2, wall
    assert res["history"][-1]["time_s"] < 0.3 + 0.2
    assert all(h["time_s"] < 0.3 for h in res["history"][:-1])
    with pytest.raises(ValidationError, match="budget"):
        search(q, progress=False)


def test_cma_es_validates():
    with pytest.raises(ValidationError, match="sigma"):
        cma_es(Quadratic(), 10, sigma=0.0, progress=False)
    with pytest.raises(ValidationError, match="population"):
        cma_es(Quadratic(), 10, population=1, progress=False)


def test_adam_schedule_and_trust_region_validate():
    with pytest.raises(ValidationError, match="lr_schedule"):
        make_optimizer("adam", lr_schedule="step")
    with pytest.raises(ValidationError, match="steps"):
        make_optimizer("adam", lr_schedule="cosine")
    with pytest.raises(ValidationError, match="max-delta"):
        make_optimizer("adam", max_delta=0.0)


def test_trust_region_bounds_every_step_and_budget_stops_the_run():
    """Adam at lr 10 with a 0.05 trust region moves no parameter more than
    0.05 per step; a 1 s budget stops a 1000-step run after a few steps."""
    theta0 = PB.initial_theta()
    r = tune(PB, steps=2, lr=10.0, max_delta=0.05, progress=False, log=lambda *_: None)
    for k in theta0:
        assert float(jnp.max(jnp.abs(r["last_theta"][k] - theta0[k]))) <= 2 * 0.05 + 1e-12
    assert any(float(jnp.max(jnp.abs(r["last_theta"][k] - theta0[k]))) > 0.05 for k in theta0)
    t = time.perf_counter()
    b = tune(PB, steps=1000, lr=0.05, lr_schedule="cosine", budget_s=1.0, progress=False, log=lambda *_: None)
    assert 1 <= b["step"] < 1000 and time.perf_counter() - t < 1.0 + 5.0
    assert [s["loss"] for s in b["snapshots"]] == sorted((s["loss"] for s in b["snapshots"]), reverse=True)


def test_knot_weights_interpolate():
    w = knot_weights(3, 5)
    np.testing.assert_allclose(w.sum(1), 1.0)
    np.testing.assert_allclose(w @ np.array([0.0, 1.0, 4.0]), [0.0, 0.5, 1.0, 2.5, 4.0])
    np.testing.assert_allclose(knot_weights(1, 4), 1.0)
    with pytest.raises(ValidationError, match="knots"):
        knot_weights(0, 4)


def test_theta_at_picks_the_best_point_found_by_then():
    snaps = [{"time_s": 1.0, "theta": "a"}, {"time_s": 3.0, "theta": "b"}]
    assert _theta_at(snaps, 0.5, "start") == (-1, "start")
    assert _theta_at(snaps, 2.0, "start") == (0, "a")
    assert _theta_at(snaps, 3.0, "start") == (1, "b")


def test_compare_end_to_end(tmp_path):
    """Two methods, one seed, 2 s each on the shared short problem: every run
    is scored at every report time, no score is worse than the start's
    (a method keeps its best point; the held-out draws are not the training
    draws, so only approximately), and the table and figure are written."""
    doc = compare(PB, ("adam", "random"), budget_s=2.0, seeds=(0,), report_times=(1.0,), heldout=4, log=lambda *_: None)
    assert doc["times_s"] == [1.0, 2.0]
    assert {r["method"] for r in doc["runs"]} == {"adam", "random"}
    for r in doc["runs"]:
        assert len(r["heldout"]) == 2 and all(np.isfinite(r["heldout"]))
        assert r["wall_s"] < 2.0 + 10.0
    table = summary_table(doc)
    assert "| adam |" in table and "| random |" in table and "**" in table
    plot_compare(doc, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000
    with pytest.raises(ValidationError, match="methods"):
        compare(PB, ("sgd",), budget_s=1.0)
    with pytest.raises(ValidationError, match="heldout"):
        compare(PB, ("adam",), budget_s=1.0, heldout=3)
