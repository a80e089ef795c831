"""Check reverse-mode gradients of a tuning loss against central finite
differences (and forward mode), one random direction per parameter group.

    python -m fccbf_tuning.gradcheck --horizon 3000 --scenario experiment --batch 1
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def gradient_check(problem, theta=None, batch=None, *, eps=1e-5, seed=0, smoothing=None, forward_mode=False):
    """Per group: reverse-mode directional derivative, central difference, relative error.

    ``forward_mode=True`` also reports ``jax.jvp`` (one more compile).
    """
    import jax
    import jax.numpy as jnp

    theta = problem.initial_theta() if theta is None else theta
    batch = problem.training_batch() if batch is None else batch
    (loss, _), grad = problem.value_and_grad(theta, batch, smoothing)
    rng = np.random.default_rng(seed)
    out = {"loss": float(loss), "groups": {}}
    for group in theta:
        v = {k: jnp.zeros_like(x) for k, x in theta.items()}
        v[group] = jnp.asarray(rng.normal(size=theta[group].shape), theta[group].dtype)
        rev = float(sum(jnp.vdot(grad[k], v[k]) for k in theta))
        f = lambda e: float(problem.value({k: theta[k] + e * v[k] for k in theta}, batch, smoothing)[0])  # noqa: E731
        fd = (f(eps) - f(-eps)) / (2 * eps)
        row = {"reverse": rev, "central_difference": fd, "rel_error": abs(rev - fd) / max(abs(fd), 1e-300)}
        if forward_mode:
            s = problem._smoothing(smoothing)
            _, jv = jax.jvp(lambda th: problem.loss(th, batch, s)[0], (theta,), (v,))
            row["forward"] = float(jv)
            row["fwd_rev_rel"] = abs(float(jv) - rev) / max(abs(rev), 1e-300)
        out["groups"][group] = row
    out["max_rel_error"] = max(r["rel_error"] for r in out["groups"].values())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fccbf_tuning.gradcheck", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", choices=("experiment", "simulation"), default="experiment")
    ap.add_argument("--horizon", type=int, default=3000)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--eps", type=float, default=1e-5, help="central-difference step in log-parameters")
    ap.add_argument("--smoothing", type=float, default=0.05, help="projection smoothing (0 = exact)")
    ap.add_argument("--forward", action="store_true", help="also compare forward mode")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    from .problem import TuningProblem

    pb = TuningProblem(scenario=args.scenario, horizon=args.horizon, batch_size=args.batch,
                       barrier_smoothing=args.smoothing)
    res = gradient_check(pb, eps=args.eps, forward_mode=args.forward)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
