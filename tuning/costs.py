"""Tuning costs: weighted, dimensionless terms of one rollout's
:class:`fccbf_jax.sim.metrics.Measures` (the figures the Monte Carlo reports).

Each term is normalised so that the weights compare (all in seconds unless
said)::

    excess     int (relu(F - F_max) / F_max)^2 dt           force above F_max
    peak       (relu(max F - F_max) / F_max)^2              (dimensionless) worst excess
    overshoot  int (relu(F - F_d) / F_d)^2 dt               force above F_d
    tracking   int |F - F_d| / F_d dt  from first contact   ("absolute", default)
               int ((F - F_d) / F_d)^2 dt                   ("squared")
    settling   int (t - t_c) |F - F_d| / F_d dt             (s^2) ITAE: late error costs more
    tangential int |P_t (p - p_ref)|^2 / (1 cm)^2 dt        drift along the surface
    effort     int |tau|^2 / (100 N m)^2 dt                 control effort

A run that diverges (``NONFINITE``) costs :data:`DIVERGENCE_COST` with no
gradient, whatever its terms.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from fccbf_jax import ValidationError

__all__ = ["TERMS", "CostWeights", "cost_terms", "total_cost", "DIVERGENCE_COST"]

TERMS = ("excess", "peak", "overshoot", "tracking", "settling", "tangential", "effort")
DIVERGENCE_COST = 10.0
TANGENTIAL_SCALE_M = 1e-2
EFFORT_SCALE_NM = 100.0


@dataclasses.dataclass(frozen=True)
class CostWeights:
    """Weights of :data:`TERMS`; ``tracking_norm`` is ``"absolute"`` or ``"squared"``."""

    excess: float = 1e4
    peak: float = 1e3
    overshoot: float = 10.0
    tracking: float = 1.0
    settling: float = 0.1
    tangential: float = 0.01
    effort: float = 0.0
    tracking_norm: str = "absolute"

    def __post_init__(self):
        for t in TERMS:
            w = getattr(self, t)
            if not (w >= 0 and w < float("inf")):
                raise ValidationError(f"cost weight {t!r}: accepted range is >= 0 and finite, got {w}")
        if self.tracking_norm not in ("absolute", "squared"):
            raise ValidationError(f"tracking_norm: accepted values are 'absolute', 'squared', got {self.tracking_norm!r}")

    @classmethod
    def parse(cls, text: str) -> "CostWeights":
        """``"tracking=1,excess=1e4,tracking_norm=squared"`` on top of the defaults."""
        kw = {}
        for item in filter(None, (s.strip() for s in text.split(","))):
            if "=" not in item:
                raise ValidationError(f"--weights: expected name=value items, got {item!r}")
            k, v = (s.strip() for s in item.split("=", 1))
            if k == "tracking_norm":
                kw[k] = v
            elif k in TERMS:
                try:
                    kw[k] = float(v)
                except ValueError:
                    raise ValidationError(f"--weights: {k} must be a number, got {v!r}") from None
            else:
                raise ValidationError(f"--weights: unknown term {k!r}; accepted are {TERMS} and tracking_norm")
        return cls(**kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def cost_terms(m, force_desired, force_max, tracking_norm="absolute") -> dict:
    """Normalised terms of one rollout's measures (see the module docstring)."""
    f_d, f_max = force_desired, force_max
    tracking = m.tracking_abs / f_d if tracking_norm == "absolute" else m.tracking_sq / (f_d * f_d)
    return {
        "excess": m.excess / (f_max * f_max),
        "peak": jnp.maximum(m.peak_force - f_max, 0.0) ** 2 / (f_max * f_max),
        "overshoot": m.overshoot / (f_d * f_d),
        "tracking": tracking,
        "settling": m.itae / f_d,
        "tangential": m.tangential / TANGENTIAL_SCALE_M**2,
        "effort": m.effort / EFFORT_SCALE_NM**2,
    }


def total_cost(terms: dict, weights: CostWeights, diverged) -> jax.Array:
    c = sum(getattr(weights, t) * terms[t] for t in TERMS)
    return jnp.where(diverged, jax.lax.stop_gradient(jnp.asarray(DIVERGENCE_COST, c.dtype)), c)
