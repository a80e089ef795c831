"""The robot side: models that produce the quantities the controllers take.

A robot model offers ``dynamics(q, qd)`` (an :class:`ArmDynamics`: tool pose,
geometric Jacobian, ``Jdot qd``, mass matrix, ``C qd + G``),
``forward_kinematics``, ``jacobian``, ``mass_matrix``, ``inverse_dynamics``,
``q_min``/``q_max`` and ``n_joints``. Two kinds: DH chains (:mod:`.dh`; the
Puma 560 in :mod:`.models`) and kinematic trees (:mod:`.tree`) read from URDF
(:mod:`.urdf`); packaged arms by name in :mod:`.registry`; start poses by
inverse kinematics (:mod:`.ik`); MJCF export for MuJoCo (:mod:`.mjcf`).
"""

from .dh import ArmDynamics, SerialArm, arm_dynamics
from .ik import inverse_kinematics
from .models import PUMA560_Q0, puma560
from .registry import ROBOTS, load_robot
from .tree import KinematicTree, tree_from_dh
from .urdf import load_urdf, parse_urdf_string

__all__ = ["ArmDynamics", "SerialArm", "arm_dynamics", "inverse_kinematics", "PUMA560_Q0", "puma560", "ROBOTS",
           "load_robot", "KinematicTree", "tree_from_dh", "load_urdf", "parse_urdf_string"]
