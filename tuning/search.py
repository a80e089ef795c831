"""A derivative-free baseline at equal budget: local random search, a (1 + P)
evolution strategy in the same log-parameters, with the 1/5 success rule for
its step size. Each generation evaluates ``population`` perturbations of the
best point on the training batch in one vmapped call; the budget is counted
in rollouts, like the gradient run's.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from .optimize import Progress

__all__ = ["random_search"]


def random_search(problem, budget_rollouts: int, *, theta0=None, population=8, sigma=0.2, seed=1,
                  progress=True, log=print) -> dict:
    """Best ``theta`` found with at most ``budget_rollouts`` rollouts (the start counts)."""
    theta = problem.initial_theta() if theta0 is None else theta0
    batch = problem.training_batch(0)
    B = problem.batch_size
    best = float(problem.value(theta, batch)[0])
    used = B
    history = [{"generation": 0, "rollouts": used, "best_loss": best, "sigma": sigma}]
    gens = max(0, (int(budget_rollouts) - used) // (population * B))
    key = jax.random.key(seed)
    bar = Progress(gens, enabled=progress)
    t0 = time.perf_counter()
    for g in range(gens):
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, len(theta))
        cand = {name: theta[name][None, :] + sigma * jax.random.normal(k, (population,) + theta[name].shape,
                                                                         theta[name].dtype)
                for k, name in zip(keys, sorted(theta))}
        costs = np.asarray(problem.population_value(cand, batch))
        costs = np.where(np.isfinite(costs), costs, np.inf)
        used += population * B
        i = int(np.argmin(costs))
        success = costs[i] < best
        if success:
            best = float(costs[i])
            theta = {name: cand[name][i] for name in cand}
        sigma *= 1.5 if success else 0.9  # about the 1/5 success rule for a population of 8
        history.append({"generation": g + 1, "rollouts": used, "best_loss": best, "sigma": float(sigma),
                        "time_s": time.perf_counter() - t0})
        bar.update(g + 1, f"best loss {best:.4g}, sigma {sigma:.3f}")
    return {"theta": {k: jnp.asarray(v) for k, v in theta.items()}, "best_loss": best, "rollouts": used,
            "history": history}
