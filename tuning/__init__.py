"""Gain tuning on top of fccbf_jax: gradients of rollout costs w.r.t. a, b,
Lambda and the impedance gains over vmapped stiffness batches, optimisers,
a search baseline at equal budget, and the ``fccbf-tune`` command.

fccbf_jax never imports this package.
"""

from .costs import TERMS, CostWeights, cost_terms, total_cost
from .params import GROUPS, decode, describe, encode, poles_from_coefficients
from .problem import TuningProblem

__all__ = ["TERMS", "CostWeights", "cost_terms", "total_cost", "GROUPS", "decode", "describe", "encode",
           "poles_from_coefficients", "TuningProblem"]
