"""Which actuation delays a set of gains can take (the ``DELAY_UNTOLERATED`` status bit).

With the model's dynamics compensated, each task axis of the impedance law and the barrier's law along
the contact normal is a double integrator driven by a PD law, ``s'' = -beta s' - alpha s``: the impedance
law with ``beta = D_d / M_d`` and ``alpha = (K_d + K) / M_d`` on the contact axis (``K`` the surface
stiffness that the force feedback adds, the stated ``K_hi`` for the robust barrier) and ``K_d / M_d`` on
the others; the barrier's law with ``beta = b`` and ``alpha = a``. Sampled with the plant's semi-implicit
Euler step (``v+ = v + dt u``, ``s+ = s + dt v+``) and the command acting ``d`` samples late, its
characteristic polynomial is

    z^d (z - 1)^2 + dt beta (z - 1) + dt^2 alpha z,

of degree ``d + 2``. The loop is stable when every root is inside the unit circle, decided here without
roots by the Schur-Cohn recursion (pure arithmetic: jittable and generatable as C), so the bit can be
computed every sample from traced gains. It is a linear model: saturation, friction and the observer's
own dynamics are outside it (``docs/real_loop.md`` compares it with closed-loop rollouts).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["delayed_pd_polynomial", "schur_stable", "delay_tolerated", "DELAY_GAIN_MARGIN"]

#: the loop counts as tolerating a delay when it stays stable with both gains ``alpha`` and ``beta`` raised by
#: this factor (a gain margin: the arm's inertia is not the model's, and the linear model leaves out its
#: nonlinearity). A margin on the roots' radius would not do: the paper's slow gains put a stable root
#: at 0.999. Chosen from closed-loop rollouts of the Puma (``docs/real_loop.md``)
DELAY_GAIN_MARGIN = 1.25


def delayed_pd_polynomial(alpha, beta, dt, delay: int):
    """Coefficients ``c_0 .. c_{d+2}`` (lowest power first) of the polynomial in the module docstring."""
    d = int(delay)
    dt = jnp.asarray(dt)
    alpha, beta = jnp.asarray(alpha), jnp.asarray(beta)
    shape = jnp.broadcast_shapes(jnp.shape(alpha), jnp.shape(beta), jnp.shape(dt))
    c = [jnp.zeros(shape, jnp.result_type(alpha, beta, dt)) for _ in range(d + 3)]
    c[d] = c[d] + 1.0            # z^d (z^2 - 2 z + 1)
    c[d + 1] = c[d + 1] - 2.0
    c[d + 2] = c[d + 2] + 1.0
    c[1] = c[1] + dt * beta + dt * dt * alpha      # dt beta (z - 1) + dt^2 alpha z
    c[0] = c[0] - dt * beta
    return c


def schur_stable(coeffs, margin: float = 0.0):
    """Whether every root of ``sum_i coeffs[i] z^i`` lies strictly inside the circle of radius
    ``1 - margin`` (the Schur-Cohn recursion: ``|c_0| < |c_N|``, then the reduced polynomial
    ``(c_N p(z) - c_0 p*(z)) / z`` of one degree less, down to degree 0). ``coeffs``: a list of arrays of
    one shape (a batch of polynomials); returns a bool array of that shape."""
    r = 1.0 - float(margin)
    c = [ci * r ** i for i, ci in enumerate(coeffs)]      # roots of p(r z) inside the unit circle
    ok = jnp.ones(jnp.shape(c[0]), bool)
    while len(c) > 1:
        lead, const = c[-1], c[0]
        ok = ok & (jnp.abs(const) < jnp.abs(lead))
        n = len(c) - 1
        # q(z) = (lead p(z) - const p*(z)) / z, p*(z) = z^n p(1/z): coefficients q_i = lead c_{i+1} - const c_{n-1-i}
        c = [lead * c[i + 1] - const * c[n - 1 - i] for i in range(n)]
    return ok


def delay_tolerated(alpha, beta, dt, delay: int, gain_margin: float = DELAY_GAIN_MARGIN):
    """Whether the delayed PD loop of the module docstring is stable with its gains raised by
    ``gain_margin`` (bool array of the gains' shape)."""
    g = float(gain_margin)
    return schur_stable(delayed_pd_polynomial(g * jnp.asarray(alpha), g * jnp.asarray(beta), dt, delay))
