"""fccbf-jax: differentiable force-constrained safe compliance control in JAX.

Pure, jittable building blocks (arm dynamics, contact, impedance law, FCCBF
projection, disturbance observer) and one ``lax.scan`` rollout. See README.md.
"""

from .robot import (
    ArmDynamics,
    Frames,
    SerialArm,
    arm_dynamics,
    bias_forces,
    forward_kinematics,
    geometric_jacobian,
    gravity_torques,
    inverse_dynamics,
    link_frames,
    mass_matrix,
)
from .models import PUMA560_Q0, PUMA560_TABLE, puma560, serial_arm
from .tree import KinematicTree, tree_dynamics, tree_frames, tree_from_dh
from .urdf import load_urdf, parse_urdf_string
from .robots import ROBOTS, load_robot
from .task import (
    TaskState,
    analytic_jacobian,
    analytic_jdot_qd,
    pose_coordinates,
    rotation_from_rpy,
    rpy_from_rotation,
    rpy_rate_matrix,
    task_state,
    task_state_from_geometric,
)
from .environment import (
    PlaneContact,
    compliance_coordinates,
    contact_force,
    horizontal_plane,
    normal_force,
    penetration,
    soft_relu,
    CONTACT_LAWS,
    contact_law,
)
from .belief import EnvironmentBelief, exact_belief, interval_belief
from .impedance import ImpedanceGains, NullSpaceGains, Reference, impedance_acceleration, impedance_torque, nullspace_torque
from .fccbf import (
    METRICS,
    BarrierParams,
    HalfSpace,
    cbf_coefficients_from_poles,
    cbf_poles,
    fccbf_constraint,
    project_halfspace,
    projection_direction,
)
from .robust import fast_root, robust_constraint, stiffness_bound
from .ndob import (
    ObserverParams,
    ObserverState,
    observer_estimate,
    observer_init,
    observer_stability_margin,
    observer_update,
)
from .controller import (
    FORCE_SOURCES,
    BARRIERS,
    ControlOutput,
    ControllerConfig,
    ControllerParams,
    ControllerState,
    controller_init,
    controller_step,
)
from . import status
from .status import STATUS_BITS, describe_status
from .rollout import INTEGRATORS, STATIC_ARGNAMES, JOINT_LIMIT, NONFINITE, SINGULAR_JACOBIAN, Trajectory, rollout
from .validation import ValidationError
from .scenarios import CONTROLLERS, SCENARIOS, Scenario, downward_reference, make_params, paper_scenario
from .metrics import Measures, rollout_measures, summarize
from .batch import ContactBatch, StiffnessDistribution, batch_rollout, contact_batch, mismatched_stiffness
from .params_io import load_params
from .realtime import RealtimeController, flat_task_state, paced_loop

__version__ = "0.1.0"
