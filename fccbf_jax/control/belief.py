"""What the controller believes about its environment: beliefs are not gains.

A :class:`EnvironmentBelief` is the controller's knowledge of the contact
surface, kept apart from the gains (:class:`~fccbf_jax.control.controller.ControllerParams`)
so that one gain set serves any surface and a Monte Carlo changes only this:

* ``surface``: the believed plane (contact axis ``n`` into the surface, rest
  position ``p_e``) and its nominal normal stiffness ``K``. The paper's
  barrier (``ControllerConfig(barrier="paper")``) uses exactly this ``K`` and
  this ``p_e``: its force limit holds only when both are true.
* ``stiffness_low``, ``stiffness_high``: the interval ``[K_lo, K_hi]`` (N/m)
  the true normal stiffness is stated to lie in. The robust barrier
  (``barrier="robust"``, :mod:`fccbf_jax.control.robust`) needs only this.
* ``surface_offset``: ``delta`` (m), a bound on how far the true surface may
  lie from ``p_e`` along ``n`` (either side). The robust barrier brakes the
  approach so that an impact anywhere in ``[-delta, delta]`` is admissible.
* ``law_exponent``: ``p_max >= 1``, an upper bound on ``d log F / d log s``
  of the true contact law (1: linear spring; 1.5 covers Hertz and
  Hunt-Crossley's static part). The robust barrier bounds the local stiffness
  by ``p_max`` times the secant ``F / s``.

All fields are traced leaves: a batch of beliefs is a vmapped pytree, and new
values never recompile. The online estimator state (the NDOB lag bound) is
part of :class:`~fccbf_jax.control.controller.ControllerState`, not of the belief.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..environment import PlaneContact
from ..struct import Struct

__all__ = ["EnvironmentBelief", "exact_belief", "interval_belief"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvironmentBelief(Struct):
    """The controller's knowledge of the surface (module docstring)."""

    surface: PlaneContact
    stiffness_low: jax.Array
    stiffness_high: jax.Array
    surface_offset: jax.Array
    law_exponent: jax.Array

    @property
    def normal(self) -> jax.Array:
        return self.surface.normal

    @property
    def origin(self) -> jax.Array:
        return self.surface.origin

    @property
    def stiffness(self) -> jax.Array:
        """Nominal normal stiffness (N/m): the paper's barrier's ``K``."""
        return self.surface.normal_stiffness



def interval_belief(surface: PlaneContact, stiffness_low, stiffness_high, surface_offset=0.0,
                    law_exponent=1.0) -> EnvironmentBelief:
    """A belief with the plane (and nominal stiffness) of ``surface`` and the
    stated interval ``[stiffness_low, stiffness_high]`` (N/m), surface position
    error bound ``surface_offset`` (m) and contact-law exponent bound."""
    dtype = surface.stiffness.dtype
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    # the belief is a linear model: the plane's geometry and stiffness only
    linear = surface.replace(exponent=a(1.0), damping=a(0.0))
    return EnvironmentBelief(surface=linear, stiffness_low=a(stiffness_low), stiffness_high=a(stiffness_high),
                             surface_offset=a(surface_offset), law_exponent=a(law_exponent))


def exact_belief(surface: PlaneContact) -> EnvironmentBelief:
    """The controller is told the truth: ``K_lo = K_hi = K`` of ``surface``, no offset."""
    k = surface.normal_stiffness
    return interval_belief(surface, k, k, 0.0, 1.0)
