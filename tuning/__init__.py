"""Gain tuning on top of fccbf_jax: gradients of rollout costs w.r.t. a, b,
Lambda and the impedance gains over vmapped stiffness batches, optimisers,
derivative-free baselines (random search, CMA-ES), the comparison of all of
them at equal wall-clock (``python -m fccbf_tuning.compare``) and the
``fccbf-tune`` command.

fccbf_jax never imports this package. It installs as ``fccbf_tuning`` (the folder is ``tuning/``); the old
name ``tuning`` still imports, with a ``DeprecationWarning``, for one release.
"""

if __name__ == "tuning":
    import warnings

    warnings.warn("the tuning package is now imported as fccbf_tuning (python -m fccbf_tuning.compare); the name "
                  "tuning goes in the next release", DeprecationWarning, stacklevel=2)

from .costs import TERMS, CostWeights, cost_terms, total_cost
from .params import GROUPS, decode, decode_schedule, describe, encode, knot_weights, poles_from_coefficients
from .problem import RISKS, TuningProblem

__all__ = ["TERMS", "CostWeights", "cost_terms", "total_cost", "GROUPS", "decode", "decode_schedule", "describe",
           "encode", "knot_weights", "poles_from_coefficients", "RISKS", "TuningProblem"]
