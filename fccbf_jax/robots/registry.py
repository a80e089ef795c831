"""Shipped and packaged robot models, by name.

``puma560`` is built in (a DH table, :mod:`fccbf_jax.robots.models`). ``panda``,
``ur3``, ``ur5``, ``ur10``, ``kinova`` and ``xarm7`` are read from the URDFs
of the ``example-robot-data`` package, an optional extra
(``pip install "fccbf-jax[robots]"``); a path ending in ``.urdf`` is read as
it is. Every model offers ``dynamics(q, qd)``, the quantities the controllers
take (:class:`~fccbf_jax.robots.dh.ArmDynamics`).
"""

from __future__ import annotations

import functools
import os

from ..validation import ValidationError

__all__ = ["ROBOTS", "load_robot", "example_robot_data_dir", "urdf_path"]

#: name -> (URDF path inside example-robot-data's robots/ folder, default tool frame, lock)
_URDFS = {
    "panda": ("panda_description/urdf/panda.urdf", "panda_hand_tcp"),
    "ur3": ("ur_description/urdf/ur3_robot.urdf", "tool0"),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", "tool0"),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", "tool0"),
    "kinova": ("kinova_description/robots/kinova.urdf", "j2s6s200_end_effector"),
    "xarm7": ("xarm_description/urdf/xarm7.urdf", "link_eef"),
}
ROBOTS = ("puma560",) + tuple(_URDFS)


@functools.lru_cache(maxsize=1)
def example_robot_data_dir() -> str:
    """The ``robots/`` folder of the installed ``example-robot-data`` package."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise ValidationError(
            "robot: the URDF arms need the optional package example-robot-data; install it with "
            "pip install 'fccbf-jax[robots]' (or pass a .urdf file)") from None
    for f in dist.files or ():
        s = str(f).replace(os.sep, "/")
        if s.endswith("panda_description/urdf/panda.urdf"):
            return os.path.dirname(os.path.dirname(os.path.dirname(str(dist.locate_file(f)))))
    raise ValidationError("robot: example-robot-data is installed but its robots/ folder was not found")


def urdf_path(name: str) -> str:
    """Path of the named arm's URDF in example-robot-data."""
    if name not in _URDFS:
        raise ValidationError(f"robot: accepted names are {ROBOTS} or a .urdf file, got {name!r}")
    return os.path.join(example_robot_data_dir(), _URDFS[name][0])


def load_robot(name: str, tool: str | None = None, **kwargs):
    """The named arm (``ROBOTS``) or the URDF file ``name`` with tool frame ``tool``.

    URDF options (``lock``, ``base``, ``armature``, ``gravity``) go to
    :func:`fccbf_jax.robots.urdf.load_urdf`.
    """
    from .urdf import load_urdf

    if name == "puma560":
        if tool is not None:
            raise ValidationError("tool: the Puma 560's tool frame is fixed (its DH tool transform)")
        from .models import puma560

        return puma560()
    if str(name).endswith(".urdf"):
        if not os.path.exists(name):
            raise ValidationError(f"URDF file not found: {name}")
        if tool is None:
            raise ValidationError("tool: a URDF file needs the name of its tool link (--tool FRAME)")
        return load_urdf(name, tool, **kwargs)
    path = urdf_path(name)
    return load_urdf(path, tool or _URDFS[name][1], name=name, **kwargs)
