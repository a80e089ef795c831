"""Derivative-free baselines in the same log-parameters as the gradient run:

* :func:`random_search`: local random search, a (1 + P) evolution strategy
  with the 1/5 success rule for its step size;
* :func:`cma_es`: CMA-ES (Hansen's (mu/mu_w, lambda) covariance matrix
  adaptation with the default population and learning rates of his tutorial,
  arXiv:1604.00772), written here in NumPy around the problem's vmapped loss.

Each generation evaluates its population on the training batch in one
vmapped call. A budget is counted in rollouts (``budget_rollouts``) and/or
wall-clock seconds (``budget_s``: no generation starts after it). Both return
the best point evaluated, its training loss, a per-generation history and
``snapshots`` (time, loss, rollouts, theta at each improvement), as
:func:`tuning.optimize.tune` does.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from fccbf_jax import ValidationError

from .optimize import Progress

__all__ = ["random_search", "cma_es", "cma_es_population", "RANDOM_POPULATION"]

#: Candidates per generation of :func:`random_search` (its default).
RANDOM_POPULATION = 8


def cma_es_population(n: int) -> int:
    """CMA-ES's default population for ``n`` parameters, ``4 + floor(3 ln n)``."""
    return 4 + int(3 * np.log(n))


def _budget(budget_rollouts, budget_s):
    if budget_rollouts is None and budget_s is None:
        raise ValidationError("a search needs a budget: budget_rollouts and/or budget_s")
    if budget_s is not None and not budget_s > 0:
        raise ValidationError(f"budget_s: accepted range is > 0 seconds, got {budget_s}")
    if budget_rollouts is not None and int(budget_rollouts) < 0:
        raise ValidationError(f"budget_rollouts: accepted range is >= 0, got {budget_rollouts}")


def _draw(problem, generation):
    return problem.training_batch(generation), problem.sensor_error(problem.batch_size, generation)


def random_search(problem, budget_rollouts: int | None = None, *, budget_s: float | None = None, theta0=None,
                  population=RANDOM_POPULATION, sigma=0.2, seed=1, progress=True, log=print) -> dict:
    """Best ``theta`` found with at most ``budget_rollouts`` rollouts (the start
    counts) and/or ``budget_s`` seconds."""
    _budget(budget_rollouts, budget_s)
    if int(population) < 1 or not sigma > 0:
        raise ValidationError(f"population >= 1 and sigma > 0 required, got {population}, {sigma}")
    t0 = time.perf_counter()
    theta = problem.initial_theta() if theta0 is None else theta0
    B = problem.batch_size
    batch, noise = _draw(problem, 0)
    best = float(problem.value(theta, batch, noise=noise)[0])
    used = B
    history = [{"generation": 0, "rollouts": used, "best_loss": best, "sigma": sigma,
                "time_s": time.perf_counter() - t0}]
    snapshots = [{"time_s": history[0]["time_s"], "loss": best, "rollouts": used, "theta": theta}]
    gens = (max(0, (int(budget_rollouts) - used) // (population * B)) if budget_rollouts is not None
            else 10**9)
    key = jax.random.key(seed)
    bar = Progress(gens if budget_rollouts is not None else 0, enabled=progress and budget_rollouts is not None)
    g = 0
    while g < gens and (budget_s is None or time.perf_counter() - t0 < budget_s):
        if problem.resample:  # the incumbent is re-scored on the new draw
            batch, noise = _draw(problem, g + 1)
            best = float(problem.value(theta, batch, noise=noise)[0])
            used += B
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, len(theta))
        cand = {name: theta[name][None] + sigma * jax.random.normal(k, (population,) + theta[name].shape,
                                                                    theta[name].dtype)
                for k, name in zip(keys, sorted(theta))}
        costs = np.asarray(problem.population_value(cand, batch, noise=noise))
        costs = np.where(np.isfinite(costs), costs, np.inf)
        used += population * B
        i = int(np.argmin(costs))
        success = costs[i] < best
        if success:
            best = float(costs[i])
            theta = {name: cand[name][i] for name in cand}
            snapshots.append({"time_s": time.perf_counter() - t0, "loss": best, "rollouts": used, "theta": theta})
        sigma *= 1.5 if success else 0.9  # about the 1/5 success rule for a population of 8
        g += 1
        history.append({"generation": g, "rollouts": used, "best_loss": best, "sigma": float(sigma),
                        "time_s": time.perf_counter() - t0})
        bar.update(g, f"best loss {best:.4g}, sigma {sigma:.3f}")
    return {"theta": {k: jnp.asarray(v) for k, v in theta.items()}, "best_loss": best, "rollouts": used,
            "history": history, "snapshots": snapshots, "elapsed_s": time.perf_counter() - t0}


def cma_es(problem, budget_rollouts: int | None = None, *, budget_s: float | None = None, theta0=None,
           population: int | None = None, sigma=0.3, seed=1, progress=True, log=print) -> dict:
    """CMA-ES from ``theta0`` with step size ``sigma`` (log units) and
    ``population`` (default ``4 + floor(3 ln n)``) candidates per generation.

    Non-finite losses rank last. The returned ``theta`` is the best candidate
    evaluated (what the other methods return), not the distribution's mean.
    """
    _budget(budget_rollouts, budget_s)
    if not sigma > 0:
        raise ValidationError(f"sigma: accepted range is > 0 (log units), got {sigma}")
    t0 = time.perf_counter()
    theta = problem.initial_theta() if theta0 is None else theta0
    x0, unravel = ravel_pytree(theta)
    dtype = x0.dtype
    mean = np.asarray(x0, np.float64)
    n = mean.size
    lam = int(population) if population is not None else cma_es_population(n)
    if lam < 2:
        raise ValidationError(f"population: accepted range is >= 2, got {lam}")
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / np.sum(w**2)
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, np.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chi_n = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    C, B_, D = np.eye(n), np.eye(n), np.ones(n)
    ps, pc = np.zeros(n), np.zeros(n)
    rng = np.random.default_rng(seed)
    unravel_many = jax.jit(jax.vmap(unravel))

    B = problem.batch_size
    batch, noise = _draw(problem, 0)
    best = float(problem.value(theta, batch, noise=noise)[0])
    best_x, used = mean.copy(), B
    history = [{"generation": 0, "rollouts": used, "best_loss": best, "sigma": sigma,
                "time_s": time.perf_counter() - t0}]
    snapshots = [{"time_s": history[0]["time_s"], "loss": best, "rollouts": used, "theta": theta}]
    gens = (max(0, (int(budget_rollouts) - used) // (lam * B)) if budget_rollouts is not None else 10**9)
    bar = Progress(gens if budget_rollouts is not None else 0, enabled=progress and budget_rollouts is not None)
    g = 0
    while g < gens and (budget_s is None or time.perf_counter() - t0 < budget_s):
        if problem.resample:
            batch, noise = _draw(problem, g + 1)
            best = float(problem.value(unravel(jnp.asarray(best_x, dtype)), batch, noise=noise)[0])
            used += B
        z = rng.standard_normal((lam, n))
        y = z @ (B_ * D).T  # rows ~ N(0, C)
        x = mean + sigma * y
        costs = np.asarray(problem.population_value(unravel_many(jnp.asarray(x, dtype)), batch, noise=noise),
                           np.float64)
        costs = np.where(np.isfinite(costs), costs, np.inf)
        used += lam * B
        order = np.argsort(costs, kind="stable")
        if costs[order[0]] < best:
            best, best_x = float(costs[order[0]]), x[order[0]].copy()
            snapshots.append({"time_s": time.perf_counter() - t0, "loss": best, "rollouts": used,
                              "theta": unravel(jnp.asarray(best_x, dtype))})
        y_sel = y[order[:mu]]
        y_w = w @ y_sel
        mean = mean + sigma * y_w
        c_inv_sqrt_yw = B_ @ ((B_.T @ y_w) / D)
        ps = (1 - cs) * ps + np.sqrt(cs * (2 - cs) * mueff) * c_inv_sqrt_yw
        hsig = float(np.linalg.norm(ps) / np.sqrt(1 - (1 - cs) ** (2 * (g + 1))) / chi_n < 1.4 + 2 / (n + 1))
        pc = (1 - cc) * pc + hsig * np.sqrt(cc * (2 - cc) * mueff) * y_w
        C = ((1 - c1 - cmu) * C + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * C)
             + cmu * (y_sel.T * w) @ y_sel)
        sigma *= float(np.exp((cs / damps) * (np.linalg.norm(ps) / chi_n - 1)))
        C = 0.5 * (C + C.T)
        evals, B_ = np.linalg.eigh(C)
        D = np.sqrt(np.maximum(evals, 1e-20))
        g += 1
        history.append({"generation": g, "rollouts": used, "best_loss": best, "sigma": float(sigma),
                        "time_s": time.perf_counter() - t0})
        bar.update(g, f"best loss {best:.4g}, sigma {sigma:.3f}")
    return {"theta": unravel(jnp.asarray(best_x, dtype)), "best_loss": best, "rollouts": used,
            "history": history, "snapshots": snapshots, "elapsed_s": time.perf_counter() - t0}
