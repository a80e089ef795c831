"""MuJoCo MJX as an independent plant, and the controllers' inputs for any arm.

``load_mjcf(xml_or_path, site)`` turns any MJCF arm with a tool site into an
:class:`MjxArm`; :func:`mjx_task_state` reads the controller's inputs
(:class:`~fccbf_jax.control.task.TaskState`: pose, velocity, analytic Jacobian,
``Jdot qd``, ``M``, ``C qd + G``) from MJX, with no use of the DH model.
:class:`MjxPlant` is MJX as a plant of the library's one closed loop
(:func:`fccbf_jax.sim.rollout.closed_loop`: the same controller, status bits
and NaN guard as the analytic plant), and :func:`mjx_rollout` runs it, with
one of two contact models:

* ``contact="spring"``: the paper's eq. (8) spring, applied as an external
  joint force ``-J_v^T F`` (MuJoCo's own contacts disabled);
* ``contact="mujoco"``: MuJoCo's soft contact between a sphere at the tool
  and a plane (built by :func:`add_contact_plane`); the controller's sensor
  reads MuJoCo's constraint force (one sample late, as a real sensor).

Needs ``mujoco`` and ``mujoco-mjx`` (``pip install -e ".[mjx]"``; tested with
the pair 3.17.0 / 3.17.0). ``jax.jvp``/``jacfwd`` through :func:`mjx_rollout`
work in both contact modes; reverse mode works with ``contact="spring"``
(the constraint solver is skipped there) and, with MuJoCo's contacts, needs
``opt.iterations = 1`` (the solver's while loop has no reverse rule).
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np

from ..control.belief import EnvironmentBelief
from ..control.controller import ControllerConfig, ControllerParams
from ..control.impedance import Reference
from ..control.task import TaskState, task_state_from_geometric
from ..environment import PlaneContact, contact_force
from ..linalg import mtv
from ..struct import Struct
from ..validation import ValidationError, check_loop_inputs, check_plane
from .plant import Observation
from .rollout import Trajectory, closed_loop, joint_arrays, with_loop

__all__ = ["MjxArm", "MjxPlant", "load_mjcf", "mjx_arm", "mjx_task_state", "mjx_rollout", "add_contact_plane",
           "CONTACTS"]

CONTACTS = ("spring", "mujoco")


def _mj():
    try:
        import mujoco
        from mujoco import mjx
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise ImportError("fccbf_jax.sim.mjx_plant needs mujoco and mujoco-mjx: pip install -e '.[mjx]'") from exc
    return mujoco, mjx


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MjxArm:
    """An MJX model with the ids of its tool site (static) and its joint limits
    (``-inf``/``inf`` for a joint MuJoCo does not limit)."""

    model: object
    q_min: jax.Array
    q_max: jax.Array
    site_id: int = dataclasses.field(metadata=dict(static=True))
    body_id: int = dataclasses.field(metadata=dict(static=True))
    n_joints: int = dataclasses.field(metadata=dict(static=True))


def load_mjcf(xml_or_path: str, site: str = "tool", *, iterations=None, dtype=None) -> tuple[MjxArm, object]:
    """``(MjxArm, mujoco.MjModel)`` from MJCF text or a file path."""
    mujoco, mjx = _mj()
    if "<mujoco" in xml_or_path:
        mj = mujoco.MjModel.from_xml_string(xml_or_path)
    else:
        mj = mujoco.MjModel.from_xml_path(xml_or_path)
    return mjx_arm(mj, site, iterations=iterations, dtype=dtype)


def mjx_arm(mj, site: str = "tool", *, iterations=None, dtype=None) -> tuple[MjxArm, object]:
    """``(MjxArm, mj)`` of a compiled ``mujoco.MjModel`` (e.g.
    :func:`fccbf_jax.robots.urdf.mujoco_model` of a URDF) with a tool site."""
    mujoco, mjx = _mj()
    if iterations is not None:
        mj.opt.iterations = int(iterations)
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise ValidationError(f"site: no site named {site!r} in the model")
    if mj.nq != mj.nv or np.any(mj.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        raise ValidationError("model: only arms of hinge joints are supported (nq == nv)")
    model = mjx.put_model(mj)
    if dtype is not None:
        model = jax.tree_util.tree_map(
            lambda x: x.astype(dtype) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) else x, model
        )
    limited = np.asarray(mj.jnt_limited, bool)
    ftype = np.float32 if dtype is not None and np.dtype(dtype) == np.float32 else float
    q_min = jnp.asarray(np.where(limited, mj.jnt_range[:, 0], -np.inf), ftype)
    q_max = jnp.asarray(np.where(limited, mj.jnt_range[:, 1], np.inf), ftype)
    return MjxArm(model=model, q_min=q_min, q_max=q_max, site_id=int(sid), body_id=int(mj.site_bodyid[sid]),
                  n_joints=int(mj.nv)), mj


def _site_velocity(arm: MjxArm, data, q, qd):
    _, mjx = _mj()
    d = mjx.com_pos(arm.model, mjx.kinematics(arm.model, data.replace(qpos=q)))
    jp, jr = mjx.jac(arm.model, d, d.site_xpos[arm.site_id], arm.body_id)
    return jnp.concatenate([jp.T @ qd, jr.T @ qd])


def mjx_task_state(arm: MjxArm, data, orientation_ref: jax.Array) -> TaskState:
    """Controller inputs from MJX data on which ``mjx.forward`` has run."""
    _, mjx = _mj()
    m = arm.model
    mass = mjx.full_m(m, data)
    pos = data.site_xpos[arm.site_id]
    rot = data.site_xmat[arm.site_id].reshape(3, 3)
    jp, jr = mjx.jac(m, data, pos, arm.body_id)
    jac = jnp.concatenate([jp.T, jr.T])
    qd = data.qvel
    # classical acceleration of the site at qdd = 0: d/dt (J(q) qd) along qd
    jdot_qd = jax.jvp(lambda q: _site_velocity(arm, data, q, qd), (data.qpos,), (qd,))[1]
    pose = jnp.eye(4, dtype=pos.dtype).at[:3, :3].set(rot).at[:3, 3].set(pos)
    return task_state_from_geometric(pose, jac, jdot_qd, mass, data.qfrc_bias, qd, orientation_ref, data.qpos)


def add_contact_plane(xml: str, *, height: float, site: str = "tool", radius: float = 0.005,
                      stiffness_acc: float, damping_acc: float, impedance: float = 0.9) -> str:
    """Add a frictionless MuJoCo contact (plane at ``z = height``, sphere at the
    tool site) to MJCF text from :func:`fccbf_jax.robots.mjcf.arm_to_mjcf`.

    ``solref = (-stiffness_acc, -damping_acc)`` is MuJoCo's direct form, in
    acceleration units (1/s^2, 1/s), not N/m; with a constant impedance ``d``
    (``solimp = d d ...``) the static contact stiffness is about
    ``stiffness_acc * m_eff * d / (1 - d)`` with ``m_eff`` the arm's effective
    mass along the normal, so it must be calibrated (see
    :func:`fccbf_jax.apps.mjx_scenarios.calibrate_contact`).
    """
    solref = f"{-stiffness_acc:.17g} {-damping_acc:.17g}"
    solimp = f"{impedance} {impedance} 0.001 0.5 2"
    xml = xml.replace('    <flag contact="disable"/>\n', "")
    plane = (f'    <geom name="surface" type="plane" size="2 2 0.01" pos="0 0 {height:.17g}" condim="1" '
             f'solref="{solref}" solimp="{solimp}" contype="1" conaffinity="1"/>\n')
    xml = xml.replace("  <worldbody>\n", "  <worldbody>\n" + plane, 1)
    marker = f'<site name="{site}"'
    i = xml.index(marker)
    line_start = xml.rfind("\n", 0, i) + 1
    indent = xml[line_start:i]
    site_line = xml[line_start: xml.index("\n", i)]
    pos = site_line.split('pos="')[1].split('"')[0]
    sphere = (f'{indent}<geom name="tip" type="sphere" size="{radius}" pos="{pos}" mass="0" condim="1" '
              f'contype="1" conaffinity="1" solref="{solref}" solimp="{solimp}"/>\n')
    return xml[:line_start] + sphere + xml[line_start:]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MjxPlant(Struct):
    """MJX as a plant of :func:`fccbf_jax.sim.rollout.closed_loop` (``dt`` =
    the model's timestep; the state is ``mjx.Data``).

    ``contact="spring"`` needs ``spring`` (the true environment, eq. 8: the
    force is applied as the joint force ``-J_v^T F``); ``contact="mujoco"``
    uses the model's own contacts (``axis`` = the plane's contact axis into
    the surface), and the sensor reads MuJoCo's constraint force.
    """

    arm: MjxArm
    spring: PlaneContact | None
    axis: jax.Array
    contact: str = dataclasses.field(default="spring", metadata=dict(static=True))

    @property
    def dt(self):
        return self.arm.model.opt.timestep

    @property
    def normal(self):
        return self.axis if self.spring is None else self.spring.normal

    @property
    def q_min(self):
        return self.arm.q_min

    @property
    def q_max(self):
        return self.arm.q_max

    def init(self, q0, qd0):
        _, mjx = _mj()
        return mjx.make_data(self.arm.model).replace(qpos=jnp.asarray(q0), qvel=jnp.asarray(qd0))

    def joints(self, state):
        return state.qpos, state.qvel

    def hold(self, state):
        return state.replace(qvel=state.qvel * 0.0)

    def observe(self, state, orientation_frame) -> Observation:
        mujoco, mjx = _mj()
        d = mjx.forward(self.arm.model, state)
        ts = mjx_task_state(self.arm, d, orientation_frame)
        if self.contact == "spring":
            force = contact_force(self.spring, ts.pose[:3], ts.velocity[:3])
        else:  # the frictionless contact's normal force (>= 0), along the surface normal
            impl = d._impl if hasattr(d, "_impl") else d
            fn = jnp.sum(jnp.where(impl.efc_type == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
                                   impl.efc_force, 0.0))
            force = fn * self.normal
        return Observation(task=ts, force=force, context=d)

    def step(self, state, observation: Observation, tau):
        _, mjx = _mj()
        m, d = self.arm.model, observation.context
        applied = tau - (mtv(observation.task.jacobian[:3], observation.force) if self.contact == "spring" else 0.0)
        # positions and velocities are unchanged since mjx.forward: only the
        # acceleration with the new applied force, the constraint solve and
        # the (semi-implicit) Euler step remain
        d_next = mjx.fwd_acceleration(m, d.replace(qfrc_applied=applied))
        if self.contact == "spring":  # no constraints: skip the solver (keeps reverse mode usable)
            d_next = d_next.replace(qacc=d_next.qacc_smooth)
        else:
            d_next = mjx.solve(m, d_next)
        return mjx.euler(m, d_next)


def mjx_rollout(
    arm: MjxArm,
    params: ControllerParams,
    belief: EnvironmentBelief,
    reference: Reference,
    q0: jax.Array,
    qd0: jax.Array,
    *,
    config: ControllerConfig,
    steps: int,
    contact: str = "spring",
    spring: PlaneContact | None = None,
    normal=(0.0, 0.0, -1.0),
    force_noise: jax.Array | None = None,
    schedule: ControllerParams | None = None,
    remat: bool = False,
    loop=None,
    loop_seed=0,
) -> Trajectory:
    """Closed loop with MJX as the plant (``dt`` = the model's timestep): the
    library's one loop (:func:`~fccbf_jax.sim.rollout.closed_loop`, with its
    status bits and NaN guard) on an :class:`MjxPlant`, behind the robot's loop
    ``loop`` (a :class:`~fccbf_jax.sim.loop.LoopSpec`, static; None: the ideal
    loop) as in :func:`~fccbf_jax.sim.rollout.rollout`.

    ``contact="spring"`` needs ``spring`` (the true environment, eq. 8);
    ``contact="mujoco"`` uses the model's own contacts (``normal`` = the
    plane's contact axis, into the surface). ``force_noise``, ``schedule``,
    ``remat`` as in :func:`~fccbf_jax.sim.rollout.rollout`.
    """
    if contact not in CONTACTS:
        raise ValidationError(f"contact must be one of {CONTACTS}, got {contact!r}")
    if contact == "spring" and spring is None:
        raise ValidationError("spring: contact='spring' needs the PlaneContact of the true surface")
    q0, qd0 = joint_arrays(q0, qd0)
    check_loop_inputs(arm.n_joints, params, belief, reference, q0, qd0)
    if spring is not None:
        check_plane("spring", spring)
    dtype = jnp.result_type(q0, float)
    plant = MjxPlant(arm=arm, spring=spring, axis=jnp.asarray(normal, dtype), contact=contact)
    return closed_loop(with_loop(plant, loop, loop_seed, reference), params, belief, reference, q0, qd0,
                       config=config, steps=steps, remat=remat, force_noise=force_noise, schedule=schedule)
