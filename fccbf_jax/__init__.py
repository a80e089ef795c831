"""fccbf-jax: differentiable force-constrained safe compliance control in JAX.

Pure, jittable building blocks and one ``lax.scan`` rollout, in four layers
(see docs/architecture.md):

* :mod:`fccbf_jax.control`: the controller side (task-space state, impedance
  law, FCCBF barrier and projection, disturbance observer, the controller's
  init/step). It takes the robot's dynamic quantities as inputs and imports
  no robot model.
* :mod:`fccbf_jax.robots`: robot models (DH chains, kinematic trees from
  URDF, the Puma 560, packaged arms, inverse kinematics, MJCF export).
* :mod:`fccbf_jax.sim`: plants and rollouts (analytic and MJX), batches,
  per-rollout measures.
* :mod:`fccbf_jax.apps` (commands, paper scenarios, Monte Carlo, plots) and
  :mod:`fccbf_jax.deploy` (the controller in a user's own 1 kHz loop).

Shared by all: :mod:`~fccbf_jax.linalg`, :mod:`~fccbf_jax.environment`
(surface models and contact laws), :mod:`~fccbf_jax.status`,
:mod:`~fccbf_jax.validation`.

The names below are imported on first use (PEP 562), so importing one layer
(``import fccbf_jax.control``) loads only that layer.
"""

from __future__ import annotations

import importlib

#: module (inside fccbf_jax) -> the public names it provides here
_EXPORTS = {
    "robots.dh": (
        "ArmDynamics", "Frames", "SerialArm", "arm_dynamics", "bias_forces", "forward_kinematics",
        "geometric_jacobian", "gravity_torques", "inverse_dynamics", "link_frames", "mass_matrix",
    ),
    "robots.models": (
        "PUMA560_Q0", "PUMA560_TABLE", "puma560", "serial_arm",
    ),
    "robots.tree": (
        "KinematicTree", "tree_dynamics", "tree_frames", "tree_from_dh",
    ),
    "robots.urdf": (
        "load_urdf", "parse_urdf_string",
    ),
    "robots.registry": (
        "ROBOTS", "load_robot",
    ),
    "control.task": (
        "TaskState", "analytic_jacobian", "analytic_jdot_qd", "pose_coordinates", "rotation_from_rpy",
        "rpy_from_rotation", "rpy_rate_matrix", "task_state", "task_state_from_geometric",
    ),
    "environment": (
        "PlaneContact", "compliance_coordinates", "contact_force", "horizontal_plane", "normal_force",
        "penetration", "soft_relu", "CONTACT_LAWS", "contact_law",
    ),
    "control.belief": (
        "EnvironmentBelief", "exact_belief", "interval_belief",
    ),
    "control.impedance": (
        "ImpedanceGains", "NullSpaceGains", "Reference", "impedance_acceleration", "impedance_torque",
        "nullspace_torque",
    ),
    "control.fccbf": (
        "METRICS", "BarrierParams", "HalfSpace", "cbf_coefficients_from_poles", "cbf_poles",
        "fccbf_constraint", "project_halfspace", "projection_direction",
    ),
    "control.robust": (
        "fast_root", "robust_constraint", "stiffness_bound",
    ),
    "control.ndob": (
        "ObserverParams", "ObserverState", "observer_estimate", "observer_init", "observer_update",
    ),
    "control.controller": (
        "FORCE_SOURCES", "BARRIERS", "ControlOutput", "ControllerConfig", "ControllerParams",
        "ControllerState", "controller_init", "controller_step",
    ),
    "status": (
        "STATUS_BITS", "describe_status",
    ),
    "validation": (
        "ValidationError",
    ),
    "sim.rollout": (
        "INTEGRATORS", "STATIC_ARGNAMES", "LOOP_STATIC_ARGNAMES", "JOINT_LIMIT", "NONFINITE",
        "SINGULAR_JACOBIAN", "Trajectory", "closed_loop", "rollout", "rollout_jit", "LoopCarry", "loop_init",
        "loop_step", "closed_loop_configs", "rollout_configs",
    ),
    "sim.engine": (
        "ENGINES", "choose_engine",
    ),
    "jaxc": (
        "RolloutSummary", "fused_loop", "fused_scan", "monte_carlo_summary", "batch_minor",
    ),
    "sim.plant": (
        "AnalyticPlant", "Observation", "Plant",
    ),
    "sim.metrics": (
        "Measures", "rollout_measures", "summarize",
    ),
    "sim.batch": (
        "ContactBatch", "StiffnessDistribution", "batch_rollout", "contact_batch", "mismatched_stiffness",
        "BATCH_STATIC_ARGNAMES", "batch_rollout_jit", "fused_rollout",
    ),
    "scenarios": (
        "CONTROLLERS", "SCENARIOS", "Scenario", "downward_reference", "make_params", "paper_scenario", "simulate",
    ),
    "apps.params_io": (
        "load_params",
    ),
    "deploy.realtime": (
        "RealtimeController", "flat_task_state", "paced_loop",
    ),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
_SUBMODULES = ("control", "robots", "sim", "apps", "deploy", "linalg", "environment", "status", "validation",
               "struct", "files", "jaxc", "scenarios")

__all__ = sorted(_WHERE) + list(_SUBMODULES)
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
