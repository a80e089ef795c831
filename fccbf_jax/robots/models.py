"""Built-in arm models.

``puma560()`` is the Puma 560 of the paper's Table I with the exact values of
the Robotics Toolbox (Corke), standard DH, and ``d1 = 0`` as in Table I and the
MATLAB toolbox (the Python toolbox sets ``d1 = 0.67183``). Friction is left
out, as the paper's model (5) has none. The table's ``g_e`` column is the gear
ratio ``G``; the reflected rotor inertia ``G^2 Jm`` enters the mass matrix.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..validation import ValidationError
from .dh import SerialArm

__all__ = ["puma560", "PUMA560_TABLE", "serial_arm", "PUMA560_Q0"]

_PI_2 = np.pi / 2

# d, a, alpha, qmin (deg), qmax (deg), m, r (COM in link frame), I diag (at COM), Jm, G
PUMA560_TABLE = (
    (0.0, 0.0, _PI_2, -160, 160, 0.0, (0, 0, 0), (0, 0.35, 0), 200e-6, -62.6111),
    (0.0, 0.4318, 0.0, -45, 225, 17.4, (-0.3638, 0.006, 0.2275), (0.13, 0.524, 0.539), 200e-6, 107.815),
    (0.15005, 0.0203, -_PI_2, -225, 45, 4.8, (-0.0203, -0.0141, 0.070), (0.066, 0.086, 0.0125), 200e-6, -53.7063),
    (0.4318, 0.0, _PI_2, -110, 170, 0.82, (0, 0.019, 0), (1.8e-3, 1.3e-3, 1.8e-3), 33e-6, 76.0364),
    (0.0, 0.0, -_PI_2, -100, 100, 0.34, (0, 0, 0), (0.3e-3, 0.4e-3, 0.3e-3), 33e-6, 71.923),
    (0.0, 0.0, 0.0, -266, 266, 0.09, (0, 0, 0.032), (0.15e-3, 0.15e-3, 0.04e-3), 33e-6, 76.686),
)

#: Start configuration of the paper's scenario (see shared NOTES): at rest, tool
#: pointing down, 0.1 m above the surface at (x, y) = (-0.43, -0.15).
PUMA560_Q0 = (-0.00012, 2.33461, 0.54531, 0.0, 0.26168, -3.14171)


def serial_arm(
    table,
    *,
    name: str = "arm",
    gravity=(0.0, 0.0, -9.81),
    base=None,
    tool=None,
    offset=None,
    dtype=None,
) -> SerialArm:
    """Build a :class:`SerialArm` from rows ``(d, a, alpha, qmin_deg, qmax_deg,
    m, com(3), inertia_diag(3) or inertia(3x3), Jm, G)``."""
    dtype = dtype or jnp.result_type(float)
    rows = list(table)
    n = len(rows)
    if n == 0:
        raise ValidationError("table: needs at least one joint row")

    def inertia(row):
        i = np.asarray(row, dtype=float)
        if i.shape == (3,):
            return np.diag(i)
        if i.shape == (3, 3):
            return i
        raise ValidationError(f"table: inertia must be 3 diagonal values or a 3x3 matrix, got shape {i.shape}")

    col = lambda k: np.array([r[k] for r in rows], dtype=float)  # noqa: E731
    arr = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return SerialArm(
        d=arr(col(0)),
        a=arr(col(1)),
        alpha=arr(col(2)),
        offset=arr(np.zeros(n) if offset is None else offset),
        mass=arr(col(5)),
        com=arr(np.array([r[6] for r in rows], dtype=float)),
        inertia=arr(np.stack([inertia(r[7]) for r in rows])),
        motor_inertia=arr(col(8)),
        gear_ratio=arr(col(9)),
        q_min=arr(np.deg2rad(col(3))),
        q_max=arr(np.deg2rad(col(4))),
        gravity=arr(gravity),
        base=arr(np.eye(4) if base is None else base),
        tool=arr(np.eye(4) if tool is None else tool),
        name=name,
    )


def puma560(dtype=None) -> SerialArm:
    """The Puma 560 of Table I (Robotics Toolbox values, ``d1 = 0``)."""
    return serial_arm(PUMA560_TABLE, name="puma560", dtype=dtype)
