"""Nonlinear disturbance observer, eqs. (17)-(18).

With ``p = Lambda qd`` and ``L = Lambda M^{-1}``::

    z_dot = L (C qd + G - tau - p) - L z,     d_hat = z + p

estimates ``d`` in ``M qdd + C qd + G = tau + d`` with error dynamics
``d_hat_dot = Lambda M^{-1} (d - d_hat)``. Since the plant is
``M qdd + C qd + G = tau - tau_e`` (eq. 5), ``d = -tau_e``: the contact torque
estimate is ``tau_e_hat = -(z + p)`` (the paper writes ``tau_e_hat = z + p``;
the sign is fixed here so the estimate converges to the true contact torque)
and the force estimate is ``F_e_hat = J^{-T} tau_e_hat`` (18).

The observer runs at the controller's sample time ``dt``, integrated by
explicit Euler with ``tau`` held over the sample; it is stable while ``dt``
times the largest eigenvalue of ``Lambda M^{-1}`` stays below 2 (checked
eagerly by :func:`fccbf_jax.validation.check_observer_stability`, and in
``jit`` by the controller's ``OBSERVER_UNSTABLE`` status bit).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

from ..linalg import mv
from ..struct import Struct

__all__ = [
    "ObserverParams",
    "ObserverState",
    "observer_init",
    "observer_estimate",
    "observer_update",
    "observer_reconstruction",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ObserverParams(Struct):
    """Diagonal of ``Lambda``, ``(n,)``, positive (1/s times inertia units)."""

    gain: jax.Array



class ObserverState(NamedTuple):
    z: jax.Array


def observer_init(params: ObserverParams, qd: jax.Array) -> ObserverState:
    """Start with a zero estimate: ``z0 = -Lambda qd0`` (the paper's ``z0 = 0`` at rest)."""
    return ObserverState(z=-params.gain * qd)


def observer_estimate(params: ObserverParams, state: ObserverState, qd: jax.Array) -> jax.Array:
    """``tau_e_hat`` (joint torque of the contact force), ``(n,)``."""
    return -(state.z + params.gain * qd)


def observer_update(
    params: ObserverParams,
    state: ObserverState,
    mass_solve,
    bias: jax.Array,
    qd: jax.Array,
    tau: jax.Array,
    dt,
) -> ObserverState:
    """One explicit-Euler step of (17); ``mass_solve(v) = M^{-1} v``."""
    p = params.gain * qd
    z_dot = params.gain * mass_solve(bias - tau - p - state.z)
    return ObserverState(z=state.z + dt * z_dot)


def observer_reconstruction(params: ObserverParams, estimate: jax.Array, last_estimate: jax.Array, mass: jax.Array,
                            dt) -> jax.Array:
    """The contact torque of the last sample, ``(n,)``, that the observer's one-sample update has learnt:
    with the plant and the observer on the same model the update is exactly
    ``tau_e_hat(k) = tau_e_hat(k-1) + dt Lambda M^-1 (tau_e(k-1) - tau_e_hat(k-1))``, so
    ``tau_e(k-1) = tau_e_hat(k-1) + M Lambda^-1 (tau_e_hat(k) - tau_e_hat(k-1)) / dt`` (``estimate``:
    ``tau_e_hat(k)``, ``last_estimate``: ``tau_e_hat(k-1)``, ``mass``: ``M``). One sample late and
    unfiltered: what the arm's acceleration said, without the observer's lag ``1 / L``."""
    return last_estimate + mv(mass, (estimate - last_estimate) / params.gain) / dt
