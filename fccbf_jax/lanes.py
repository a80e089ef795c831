"""Deprecated: the lane-wise evaluation moved to the compiler package, :mod:`fccbf_jax.jaxc` (2026-12-21).
This name is kept for one release; import ``batch_minor`` from ``fccbf_jax.jaxc`` (or ``fj.batch_minor``)."""

import warnings

from .jaxc import LaneError, batch_minor

warnings.warn("fccbf_jax.lanes moved to fccbf_jax.jaxc (batch_minor, LaneError); this name goes in the next "
              "release", DeprecationWarning, stacklevel=2)

__all__ = ["LaneError", "batch_minor"]
