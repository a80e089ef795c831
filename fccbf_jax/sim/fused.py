"""Deprecated: the fused loops moved to the compiler package, :mod:`fccbf_jax.jaxc` (2026-12-21). This
name is kept for one release; import from ``fccbf_jax.jaxc`` (or ``fj.fused_loop``) instead."""

import warnings

from ..jaxc import C_BLOCK, FusedOptions, RolloutSummary, default_backend, fused_loop, fused_scan, monte_carlo_summary

warnings.warn("fccbf_jax.sim.fused moved to fccbf_jax.jaxc (fused_loop, fused_scan, monte_carlo_summary, "
              "FusedOptions); this name goes in the next release", DeprecationWarning, stacklevel=2)

__all__ = ["C_BLOCK", "FusedOptions", "RolloutSummary", "default_backend", "fused_loop", "fused_scan",
           "monte_carlo_summary"]
