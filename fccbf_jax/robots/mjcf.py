"""MJCF (MuJoCo XML) of a :class:`~fccbf_jax.robots.dh.SerialArm`, from the same numbers.

Body ``link{i}`` sits in DH frame ``i-1`` and turns about its z axis (joint
``i``); its inertial and the next body are placed by the constant part of
``A_i`` (``Tz(d) Tx(a) Rx(alpha)``). The joint armature is the reflected
rotor inertia ``G^2 Jm``; the tool site is DH frame ``n`` (times ``tool``).

MuJoCo refuses two of the Puma 560's published inertias, so
:func:`mujoco_compatible` changes them, and everything compared with MuJoCo
must use the changed arm:

* link 1: ``I = (0, 0.35, 0)`` with zero mass. Link 1 only ever turns about its
  own y axis (= joint 1's axis), so only ``Iyy = 0.35`` matters: ``Ixx = Izz =
  0.175`` (times 1 + 1e-9) satisfy the triangle inequality without changing the dynamics. Its
  mass becomes 1e-6 kg at its (on-axis) origin; that changes ``M`` by < 1e-6.
* link 3: ``I = (0.066, 0.086, 0.0125)`` breaks ``Ixx + Izz >= Iyy``; ``Iyy``
  becomes ``0.0785 (1 - 1e-9)`` (the largest admissible value). This does change the
  dynamics.
"""

from __future__ import annotations

import numpy as np

from .dh import SerialArm

__all__ = ["mujoco_compatible", "arm_to_mjcf"]


def mujoco_compatible(robot: SerialArm, min_mass: float = 1e-6) -> SerialArm:
    """The arm with its inertias made admissible for MuJoCo (see module doc)."""
    inertia = np.array(robot.inertia, dtype=float)
    mass = np.array(robot.mass, dtype=float)
    com = np.array(robot.com, dtype=float)
    for i in range(inertia.shape[0]):
        d = np.diag(inertia[i]).copy()
        if not np.allclose(inertia[i], np.diag(d)):
            continue  # full tensors are passed as they are
        if mass[i] <= 0:
            mass[i] = min_mass
            if np.count_nonzero(d) == 1:  # a single moment about the joint axis
                k = int(np.argmax(d))
                val = d[k]
                d = np.full(3, val / 2 * (1 + 1e-9))  # margin: MuJoCo's test is strict
                d[k] = val
        for k in range(3):
            others = d.sum() - d[k]
            if d[k] > others:
                d[k] = others * (1 - 1e-9)
        inertia[i] = np.diag(d)
    dt = robot.d.dtype
    return robot.replace(inertia=np.asarray(inertia, dt), mass=np.asarray(mass, dt), com=np.asarray(com, dt))


def _quat_from_matrix(r):
    r = np.asarray(r, float)
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


def _rx(alpha):
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _fmt(v):
    return " ".join(f"{float(x):.17g}" for x in np.ravel(v))


def arm_to_mjcf(robot: SerialArm, *, timestep: float = 1e-3, site: str = "tool", floor_z=None) -> str:
    """MJCF text of ``robot`` (call :func:`mujoco_compatible` first for the Puma)."""
    n = robot.n_joints
    d, a, alpha = (np.asarray(x, float) for x in (robot.d, robot.a, robot.alpha))
    off = np.asarray(robot.offset, float)
    g = np.asarray(robot.gravity, float)
    base = np.asarray(robot.base, float)
    tool = np.asarray(robot.tool, float)
    lines = [
        f'<mujoco model="{robot.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{timestep:.17g}" gravity="{_fmt(g)}" integrator="Euler">',
        '    <flag contact="disable"/>' if floor_z is None else "",
        "  </option>",
        "  <worldbody>",
    ]
    if floor_z is not None:
        lines.append(f'    <geom name="floor" type="plane" size="2 2 0.01" pos="0 0 {floor_z:.17g}"/>')
    indent = "    "
    pos, rot = base[:3, 3], base[:3, :3]
    for i in range(n):
        rot_i = rot @ np.array([[np.cos(off[i]), -np.sin(off[i]), 0], [np.sin(off[i]), np.cos(off[i]), 0], [0, 0, 1]])
        lines.append(f'{indent}<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(_quat_from_matrix(rot_i))}">')
        indent += "  "
        arm = float(robot.reflected_inertia[i])
        lo, hi = float(robot.q_min[i]), float(robot.q_max[i])
        lines.append(f'{indent}<joint name="j{i + 1}" type="hinge" axis="0 0 1" armature="{arm:.17g}" range="{lo:.17g} {hi:.17g}" limited="false"/>')
        r_c = _rx(alpha[i])
        p_c = np.array([a[i], 0.0, d[i]])
        com = p_c + r_c @ np.asarray(robot.com[i], float)
        inertia = r_c @ np.asarray(robot.inertia[i], float) @ r_c.T
        full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
        lines.append(f'{indent}<inertial pos="{_fmt(com)}" mass="{float(robot.mass[i]):.17g}" fullinertia="{_fmt(full)}"/>')
        pos, rot = p_c, r_c
    site_pos = pos + rot @ tool[:3, 3]
    site_rot = rot @ tool[:3, :3]
    lines.append(f'{indent}<site name="{site}" pos="{_fmt(site_pos)}" quat="{_fmt(_quat_from_matrix(site_rot))}"/>')
    for i in range(n):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines += ["  </worldbody>", "  <actuator>"]
    lines += [f'    <motor name="m{i + 1}" joint="j{i + 1}" gear="1"/>' for i in range(n)]
    lines += ["  </actuator>", "</mujoco>"]
    return "\n".join(x for x in lines if x) + "\n"
