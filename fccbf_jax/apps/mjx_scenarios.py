"""The paper's scenario on MuJoCo MJX plants, and a second arm (UR5e).

* :func:`puma_mjx` builds the Puma 560 MJCF from the very table the analytic
  model uses (with the two inertia changes of :mod:`fccbf_jax.robots.mjcf`), either
  with contacts off (the paper's spring is applied as an external force) or
  with MuJoCo's own frictionless contact against the plane.
* :func:`calibrate_contact` chooses MuJoCo's ``solref`` so the contact's static
  stiffness matches ``K_env``. With a constant impedance ``d`` (``solimp = d d
  ...``), MuJoCo's soft-constraint force at rest is
  ``f = k_acc * depth * m_eff / (1 - d)`` (``k_acc``: solref's stiffness, an
  acceleration per metre; ``m_eff = 1 / (n^T J M^-1 J^T n)``, the arm's
  effective mass along the normal), so ``k_acc = K_env (1 - d) / m_eff`` at the
  pose where the force is meant to hold (the F_d position). ``m_eff`` changes
  with the configuration, so away from it the effective stiffness differs:
  that is part of what this plant tests. MuJoCo scales its regulariser by an
  approximate effective mass, so the calibration reads MuJoCo's own ``efc_D``
  at the F_d pose instead of using ``m_eff``. The reproduce-MJX command measures
  the stiffness it got (final force / final depth) and reports it.
* :func:`ur5e` is a UR5e-like arm: kinematics, masses and centres of mass from
  Universal Robots' published "DH parameters for calculations of kinematics
  and dynamics" (UR5e). UR publishes no inertias for it (it calls them
  negligible): here each link's inertia is that of a solid cylinder of radius
  0.06 m along its DH x axis (links 2, 3, length ``|a|``) or a solid sphere of
  radius 0.06 m (the others). No rotor inertia (armature 0).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..environment import horizontal_plane
from ..robots.mjcf import arm_to_mjcf, mujoco_compatible
from ..robots.models import serial_arm
from ..validation import ValidationError
from ..scenarios import Scenario, downward_reference, make_params, paper_scenario

#: The UR5e-like arm as shipped MJCF (generated from UR5E_TABLE; a test keeps them equal).
UR5E_MJCF = str(Path(__file__).parents[1] / "assets" / "ur5e.xml")

__all__ = ["UR5E_MJCF", "UR5E_TABLE", "UR5E_Q0", "ur5e", "ur5e_scenario", "calibrate_contact", "puma_mjx",
           "effective_mass"]

_PI_2 = np.pi / 2


def _ur_inertia(m, length=None, r=0.06):
    if length is None:
        return (0.4 * m * r * r,) * 3
    ixx = 0.5 * m * r * r
    iyy = m * (3 * r * r + length * length) / 12
    return (ixx, iyy, iyy)


# d, a, alpha, qmin, qmax (deg), m, com, inertia, Jm, G   (UR5e, Universal Robots)
UR5E_TABLE = (
    (0.1625, 0.0, _PI_2, -360, 360, 3.761, (0, -0.02561, 0.00193), _ur_inertia(3.761), 0.0, 1.0),
    (0.0, -0.425, 0.0, -360, 360, 8.058, (0.2125, 0, 0.11336), _ur_inertia(8.058, 0.425), 0.0, 1.0),
    (0.0, -0.3922, 0.0, -180, 180, 2.846, (0.15, 0.0, 0.0265), _ur_inertia(2.846, 0.3922), 0.0, 1.0),
    (0.1333, 0.0, _PI_2, -360, 360, 1.37, (0, -0.0018, 0.01634), _ur_inertia(1.37), 0.0, 1.0),
    (0.0997, 0.0, -_PI_2, -360, 360, 1.3, (0, 0.0018, 0.01634), _ur_inertia(1.3), 0.0, 1.0),
    (0.0996, 0.0, 0.0, -360, 360, 0.365, (0, 0, -0.001159), _ur_inertia(0.365), 0.0, 1.0),
)

#: Tool pointing down, elbow up, wrist well away from its singularities.
UR5E_Q0 = (0.0, -1.9, 1.9, -1.5708, -1.5708, 0.0)


def ur5e(dtype=None):
    return serial_arm(UR5E_TABLE, name="ur5e", dtype=dtype)


def effective_mass(mass, jac_linear, normal) -> float:
    """``1 / (n^T J_v M^-1 J_v^T n)`` (kg)."""
    jn = np.asarray(jac_linear).T @ np.asarray(normal)
    return float(1.0 / (jn @ np.linalg.solve(np.asarray(mass), jn)))


def calibrate_contact(xml_for, q_cal, stiffness, impedance=0.9, damping_ratio=0.05, m_eff=1.0):
    """``(k_acc, b_acc)`` for MuJoCo's ``solref = (-k_acc, -b_acc)`` so that the
    contact's static stiffness at ``q_cal`` is ``stiffness`` (N/m).

    MuJoCo's reference acceleration is ``aref = k_acc depth / d`` and its static
    soft-contact force ``f = aref * D`` with ``D = efc_D``, which it scales from an
    approximate (not the exact) effective mass. So ``D`` is read from MJX at
    ``q_cal`` (the F_d pose, in contact) and ``k_acc = K d / D``; the damping is
    ``damping_ratio`` of critical for ``m_eff``, on the same scale.
    ``xml_for(k_acc, b_acc)`` must return the MJCF with that contact.
    """
    import jax.numpy as jnp
    from mujoco import mjx

    from ..sim.mjx_plant import load_mjcf

    arm, _ = load_mjcf(xml_for(1.0, 0.0))
    d = mjx.forward(arm.model, mjx.make_data(arm.model).replace(qpos=jnp.asarray(q_cal)))
    impl = d._impl if hasattr(d, "_impl") else d
    if float(impl.efc_pos[0]) >= 0:
        raise ValidationError("q_cal: the tool is not in contact there; calibrate at the F_d position")
    d_const = float(impl.efc_D[0])
    k_acc = stiffness * impedance / d_const
    b_acc = damping_ratio * 2.0 * np.sqrt(stiffness * m_eff) * impedance / d_const
    return k_acc, b_acc


def puma_mjx(scenario: str = "simulation", contact: str = "spring", *, q_cal=None, impedance=0.9,
             damping_ratio=0.05, radius=0.005):
    """``(sc, arm, xml, info)`` for the Puma on MJX (``contact`` = spring | mujoco).

    ``sc`` is the paper scenario with the MuJoCo-compatible arm (use it for the
    analytic comparison), ``xml`` the generated MJCF.
    """
    from ..sim.mjx_plant import add_contact_plane

    sc = paper_scenario(scenario)
    arm = mujoco_compatible(sc.robot)
    sc = dataclasses.replace(sc, robot=arm)
    xml = arm_to_mjcf(arm, timestep=sc.dt)
    info = {}
    if contact == "mujoco":
        if q_cal is None:
            raise ValidationError("q_cal: the configuration at the F_d position is needed to calibrate the contact")
        from ..robots.dh import arm_dynamics

        k_env = float(sc.plant.normal_stiffness)
        dyn = arm_dynamics(arm, jnp.asarray(q_cal), jnp.zeros(6))
        m_eff = effective_mass(dyn.mass, dyn.jacobian[:3], np.asarray(sc.plant.normal))
        # the sphere's surface touches the plane when the site is `radius` above it
        height = float(sc.plant.origin[2]) - radius
        base = xml

        def xml_for(k_acc, b_acc):
            return add_contact_plane(base, height=height, stiffness_acc=k_acc, damping_acc=b_acc,
                                     impedance=impedance, radius=radius)

        k_acc, b_acc = calibrate_contact(xml_for, q_cal, k_env, impedance, damping_ratio, m_eff)
        xml = xml_for(k_acc, b_acc)
        info = {"solref": [-k_acc, -b_acc], "solimp_d": impedance, "m_eff_kg": m_eff,
                "target_stiffness_N_per_m": k_env, "damping_ratio": damping_ratio}
    return sc, arm, xml, info


def ur5e_scenario(dtype=None) -> Scenario:
    """FCSCC on the UR5e: plane 0.1 m below the tool, K_env = 500 N/m, F_d = F_max = 20 N."""
    dtype = dtype or jnp.result_type(float)
    from ..robots.dh import forward_kinematics

    robot = ur5e(dtype)
    q0 = jnp.asarray(UR5E_Q0, dtype)
    t0 = np.asarray(forward_kinematics(robot, q0))
    p0 = t0[:3, 3]
    surface = p0[2] - 0.1
    k_env, f_d = 500.0, 20.0
    plant = horizontal_plane(surface, k_env, (p0[0], p0[1]), dtype=dtype)
    ref = downward_reference((p0[0], p0[1], surface - f_d / k_env), f_d, dtype)
    # orientation coordinates relative to the start orientation (tool down, yawed)
    ref = ref.replace(orientation_frame=jnp.asarray(t0[:3, :3], dtype))
    lam = 20.0 * np.ones(6)
    params = {key: make_params(mass=1.0, damping=15.0, stiffness=100.0, a=300.0, b=35.0, force_max=f_d,
                               observer_gain=lam, dtype=dtype)
              for key in ("impedance", "fcscc", "fcscc_ndob")}
    return Scenario(name="ur5e", robot=robot, q0=q0, qd0=jnp.zeros(6, dtype), plant=plant, reference=ref,
                    params=params, steps=1500)
