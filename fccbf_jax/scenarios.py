"""The paper's two scenarios, with the open choices settled as in docs/conventions.md.

* ``"simulation"`` (sec. V): Puma 560, horizontal surface at ``z = -0.2`` with
  ``K_env = 250`` N/m, ``F_d = F_max = 50`` N, reference fixed at the 50 N
  position ``z = -0.4``, ``M_d = 2, D_d = 10, K_d = 200``, ``a = 300, b = 35``,
  ``Lambda = 100 diag(1, 2.5, 3, 1, 1, 1)``.
* ``"experiment"`` (sec. VI, run in simulation): ``K_env = 1000`` N/m,
  ``F_d = F_max = 10`` N, reference 1 cm past the surface (the 10 N position),
  ``M_d = 1, D_d = 35, K_d = 30``, ``a = 300, b = 35`` with the sensor and
  ``a = 237, b = 85`` with the observer.

Both start at rest, tool pointing down, 0.1 m above the surface at
``(x, y) = (-0.43, -0.15)``, and run 3 s at 1 kHz.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .control.belief import EnvironmentBelief, exact_belief, interval_belief
from .control.controller import ControllerConfig, ControllerParams
from .control.fccbf import BarrierParams
from .control.impedance import ImpedanceGains, Reference, desired_normal_force
from .control.ndob import ObserverParams
from .environment import PlaneContact, horizontal_plane
from .robots.models import PUMA560_Q0, puma560

__all__ = ["Scenario", "paper_scenario", "SCENARIOS", "CONTROLLERS", "make_params", "downward_reference",
           "arm_placement", "ARM_TASKS", "simulate"]

SCENARIOS = ("simulation", "experiment")

#: The three controllers compared in the paper, by summary key.
CONTROLLERS = {
    "impedance": ControllerConfig(safety_filter=False),
    "fcscc": ControllerConfig(),
    "fcscc_ndob": ControllerConfig(force_source="observer"),
}

#: Tool pointing down: rotation by pi about the base x axis.
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    robot: object  # a robot model: SerialArm (DH) or KinematicTree (URDF)
    q0: jnp.ndarray
    qd0: jnp.ndarray
    plant: PlaneContact
    reference: Reference
    params: dict  # controller key -> ControllerParams
    steps: int = 3000
    dt: float = 1e-3

    @property
    def belief(self) -> EnvironmentBelief:
        """The controller told the truth: the plant's plane and stiffness."""
        return exact_belief(self.plant)

    def interval_belief(self, stiffness_low, stiffness_high, surface_offset=0.0, law_exponent=1.0,
                        stiffness=None) -> EnvironmentBelief:
        """The plant's plane, nominal stiffness ``stiffness`` (default the
        plant's) and the stated interval, offset bound and law exponent bound."""
        surface = self.plant if stiffness is None else self.plant.replace(
            stiffness=self.plant.stiffness.at[2].set(stiffness))
        return interval_belief(surface, stiffness_low, stiffness_high, surface_offset, law_exponent)

    @property
    def force_desired(self) -> float:
        """``F_d`` along the contact axis (N)."""
        return float(desired_normal_force(self.reference, self.plant.normal))

    @property
    def force_max(self) -> float:
        return float(self.params["fcscc"].barrier.force_max)


def make_params(*, mass, damping, stiffness, a, b, force_max, observer_gain, smoothing=0.0,
                force_margin=0.0, contact_force=0.0, dtype=None) -> ControllerParams:
    """:class:`ControllerParams` from scalars (impedance gains on all 6 axes)."""
    dtype = dtype or jnp.result_type(float)
    full = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (6,))  # noqa: E731
    s = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return ControllerParams(
        impedance=ImpedanceGains(mass=full(mass), damping=full(damping), stiffness=full(stiffness)),
        barrier=BarrierParams(a=s(a), b=s(b), force_max=s(force_max), smoothing=s(smoothing),
                              force_margin=s(force_margin), contact_force=s(contact_force)),
        observer=ObserverParams(gain=jnp.asarray(observer_gain, dtype)),
    )


def downward_reference(position, force_down, dtype=None) -> Reference:
    """Fixed reference at ``position`` with the tool down and ``F_d`` pushing down."""
    dtype = dtype or jnp.result_type(float)
    z6 = jnp.zeros(6, dtype)
    return Reference(
        pose=jnp.asarray([*position, 0.0, 0.0, 0.0], dtype),
        velocity=z6,
        acceleration=z6,
        force=jnp.asarray([0.0, 0.0, -force_down, 0.0, 0.0, 0.0], dtype),
        orientation_frame=jnp.asarray(TOOL_DOWN, dtype),
    )


#: Where each packaged arm does the task: surface point ``xy`` and height (base frame, m) and an IK seed
#: (a tool-down posture of the arm; for the Panda its usual "ready" pose). The start pose, 0.1 m above
#: the surface with the tool down, is computed from it by inverse kinematics.
ARM_TASKS = {
    "panda": dict(xy=(0.5, 0.0), surface=0.25, seed=(0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785)),
    "ur3": dict(xy=(0.3, 0.1), surface=0.05, seed=(0.0, -1.57, 1.57, -1.57, -1.57, 0.0)),
    "ur5": dict(xy=(0.45, 0.15), surface=0.1, seed=(0.0, -1.57, 1.57, -1.57, -1.57, 0.0)),
    "ur10": dict(xy=(0.6, 0.2), surface=0.1, seed=(0.0, -1.57, 1.57, -1.57, -1.57, 0.0)),
}
#: NDOB gain of a URDF arm: ``Lambda_i = OBSERVER_BANDWIDTH / (M(q0)^-1)_ii`` (1/s), so that every
#: diagonal entry of ``Lambda M^-1`` (the observer's rates) is this bandwidth; its eigenvalues then spread
#: around it (Panda at its start: 0.02-2.1 times). The Puma keeps the paper's Lambda.
OBSERVER_BANDWIDTH = 200.0
#: Null-space posture gains of a redundant arm: stiffness (N m/rad); damping ``2 sqrt(K_n M_ii(q0))``.
NULLSPACE_STIFFNESS = 10.0


def arm_placement(robot, name: str | None = None) -> tuple:
    """``(xy, surface_z, q0)``: the task's place for ``robot`` and a tool-down start 0.1 m above the surface.

    ``robot`` is a packaged arm (:data:`ARM_TASKS`) or any model whose name is
    not listed: then the surface is put 0.1 m below the tool at the seed
    ``q = 0`` clipped to the limits, under the tool, which must point down.
    """
    from .robots.ik import inverse_kinematics
    from .validation import ValidationError

    if robot.n_joints < 6:
        raise ValidationError(f"robot: the controllers need at least 6 joints for a 6-D task (position and "
                              f"orientation); {robot.name} with tool {getattr(robot, 'tool_name', None)!r} has "
                              f"{robot.n_joints} (is the tool link on the arm's last link?)")
    task = ARM_TASKS.get(name or robot.name)
    if task is not None and len(task["seed"]) != robot.n_joints:   # the packaged arm with joints locked
        task = dict(task, seed=_seed_like(task["seed"], robot))
    if task is None:
        seed = np.clip(np.zeros(robot.n_joints), np.asarray(robot.q_min), np.asarray(robot.q_max))
        pose = np.asarray(robot.forward_kinematics(seed))
        task = dict(xy=tuple(pose[:2, 3]), surface=float(pose[2, 3]) - 0.1, seed=seed)
    xy, surface = task["xy"], task["surface"]
    q0 = inverse_kinematics(robot, [xy[0], xy[1], surface + 0.1], TOOL_DOWN, np.asarray(task["seed"], float))
    return xy, surface, q0


def _seed_like(seed, robot):
    """A packaged arm's seed for a model of it with other joints (some locked): its first joints' values,
    zeros past its end, clipped to the model's limits (the inverse kinematics says if it finds no pose)."""
    vals = list(seed[:robot.n_joints]) + [0.0] * max(robot.n_joints - len(seed), 0)
    return np.clip(np.asarray(vals, float), np.asarray(robot.q_min), np.asarray(robot.q_max))


def paper_scenario(name: str = "simulation", dtype=None, robot: str | object = "puma560") -> Scenario:
    """The paper's sec. V simulation or sec. VI experiment (in simulation).

    ``robot``: ``"puma560"`` (the paper's arm and start pose), a packaged arm's
    name (:data:`fccbf_jax.robots.ROBOTS`) or a robot model. Other arms do the
    same task (surface, stiffness, forces, impedance and barrier gains) where
    :func:`arm_placement` puts it, with an observer gain scaled to their
    inertia and, for ``n > 6`` joints, a null-space posture at the start pose.
    """
    if name not in SCENARIOS:
        from .validation import ValidationError

        raise ValidationError(f"scenario: accepted values are {SCENARIOS}, got {name!r}")
    dtype = dtype or jnp.result_type(float)
    if not (isinstance(robot, str) and robot == "puma560"):
        return _arm_scenario(name, dtype, robot)
    robot = puma560(dtype)
    xy, surface = (-0.43, -0.15), -0.2
    lam = 100.0 * np.array([1.0, 2.5, 3.0, 1.0, 1.0, 1.0])
    k_env, f_d, imp, cbf = _task_numbers(name)
    plant = horizontal_plane(surface, k_env, xy, dtype=dtype)
    # reference at the F_d position: F_d / K past the surface
    ref = downward_reference((xy[0], xy[1], surface - f_d / k_env), f_d, dtype)
    params = _controller_params(imp, cbf, f_d, lam, dtype)
    return Scenario(
        name=name,
        robot=robot,
        q0=jnp.asarray(PUMA560_Q0, dtype),
        qd0=jnp.zeros(6, dtype),
        plant=plant,
        reference=ref,
        params=params,
    )


def _task_numbers(name):
    """``(K_env, F_d = F_max, impedance gains, {controller: (a, b)})`` of the paper's scenario ``name``."""
    if name == "simulation":
        return 250.0, 50.0, dict(mass=2.0, damping=10.0, stiffness=200.0), {"fcscc": (300.0, 35.0),
                                                                            "fcscc_ndob": (300.0, 35.0)}
    return 1000.0, 10.0, dict(mass=1.0, damping=35.0, stiffness=30.0), {"fcscc": (300.0, 35.0),
                                                                       "fcscc_ndob": (237.0, 85.0)}


def _controller_params(imp, cbf, f_d, lam, dtype, nullspace=None) -> dict:
    """Every controller's :class:`ControllerParams` of a scenario (``a, b`` per controller, else FCSCC's)."""
    params = {}
    for key in CONTROLLERS:
        a, b = cbf.get(key, cbf["fcscc"])
        p = make_params(**imp, a=a, b=b, force_max=f_d, observer_gain=lam, dtype=dtype)
        params[key] = p if nullspace is None else dataclasses.replace(p, nullspace=nullspace)
    return params


def _arm_scenario(name, dtype, robot) -> Scenario:
    import jax

    from .control.impedance import NullSpaceGains

    if isinstance(robot, str):
        from .robots.registry import load_robot

        robot = load_robot(robot)
    xy, surface, q0 = arm_placement(robot)
    robot = robot.astype(dtype)
    k_env, f_d, imp, cbf = _task_numbers(name)
    plant = horizontal_plane(surface, k_env, xy, dtype=dtype)
    ref = downward_reference((xy[0], xy[1], surface - f_d / k_env), f_d, dtype)
    with jax.ensure_compile_time_eval():
        mass = np.asarray(robot.mass_matrix(jnp.asarray(q0, dtype)), float)
    if not (np.all(np.isfinite(mass)) and np.linalg.eigvalsh(0.5 * (mass + mass.T)).min() > 0):
        from .validation import ValidationError

        raise ValidationError(f"robot: {robot.name}'s joint-space inertia is singular at its start pose (links "
                              "without mass or inertia on the tool's chain?); the controllers need M(q) invertible")
    mass_diag = np.diag(mass)
    lam = OBSERVER_BANDWIDTH / np.diag(np.linalg.inv(mass))
    nullspace = None
    if robot.n_joints > 6:
        k_n = np.full(robot.n_joints, NULLSPACE_STIFFNESS)
        nullspace = NullSpaceGains(stiffness=jnp.asarray(k_n, dtype), damping=jnp.asarray(2 * np.sqrt(k_n * mass_diag),
                                                                                           dtype),
                                   posture=jnp.asarray(q0, dtype))
    params = _controller_params(imp, cbf, f_d, lam, dtype, nullspace)
    return Scenario(name=name, robot=robot, q0=jnp.asarray(q0, dtype), qd0=jnp.zeros(robot.n_joints, dtype),
                    plant=plant, reference=ref, params=params)


def simulate(scenario: Scenario, controller: str = "fcscc", *, params: ControllerParams | None = None,
             config: ControllerConfig | None = None, belief: EnvironmentBelief | None = None,
             plant: PlaneContact | None = None, steps: int | None = None, **options):
    """One closed-loop rollout of ``scenario``, compiled (:data:`fccbf_jax.sim.rollout.rollout_jit`: no
    static-argument tuple to pick): the scenario's arm, start, surface and reference, with ``controller``
    (a key of :data:`CONTROLLERS`: its config and the scenario's gains for it), told the true surface.
    ``params``, ``config``, ``belief`` (what the controller is told; e.g. ``scenario.interval_belief(100,
    2000)``), ``plant`` (the true surface) and ``steps`` replace the scenario's; ``options`` go to
    :func:`~fccbf_jax.sim.rollout.rollout` (``loop``, ``force_noise``, ``integrator``, ...). Returns its
    :class:`~fccbf_jax.sim.rollout.Trajectory`.

        import fccbf_jax as fj
        sc = fj.paper_scenario("experiment")
        tr = fj.simulate(sc, "fcscc_ndob", steps=1500)
        print(float(tr.force_normal.max()))
    """
    from .sim.rollout import rollout_jit
    from .validation import ValidationError

    if not isinstance(scenario, Scenario):
        raise ValidationError(f"scenario: expected a Scenario (fccbf_jax.paper_scenario(...)), got "
                              f"{type(scenario).__name__}")
    if controller not in CONTROLLERS:
        raise ValidationError(f"controller: accepted values are {tuple(CONTROLLERS)}, got {controller!r}")
    return rollout_jit(scenario.robot, scenario.params[controller] if params is None else params,
                       scenario.belief if belief is None else belief, scenario.plant if plant is None else plant,
                       scenario.reference, scenario.q0, scenario.qd0,
                       config=CONTROLLERS[controller] if config is None else config,
                       steps=scenario.steps if steps is None else int(steps), dt=scenario.dt,
                       loop=options.pop("loop", None), **options)
