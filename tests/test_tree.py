"""Kinematic trees from URDF (fccbf_jax.robots.tree, fccbf_jax.robots.urdf) against the DH model, Pinocchio and MuJoCo C,
and the operational-space controller of redundant arms."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.robots.tree import tree_from_dh
from fccbf_jax.robots.urdf import parse_urdf_string, urdf_for_mujoco
from conftest import installed, needs_erd

needs_pin = pytest.mark.skipif(not installed("pin"), reason="Pinocchio (pin, the [robots] extra) is not installed")

N_STATES = 25


@functools.lru_cache(maxsize=None)
def _dyn(structure_key):
    """One jitted dynamics per tree structure (shared by the tests)."""
    return jax.jit(lambda robot, q, qd: robot.dynamics(q, qd))


def _dynamics(robot, q, qd):
    return _dyn(jax.tree_util.tree_structure(robot))(robot, jnp.asarray(q), jnp.asarray(qd))


def _states(n, seed):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-2.0, 2.0, n), rng.uniform(-1.5, 1.5, n)) for _ in range(N_STATES)]


def test_tree_from_dh_is_the_dh_model(puma):
    """The Puma 560 converted to a tree: every quantity equal to the DH code's (itself checked against RTB)."""
    tree = tree_from_dh(puma)
    inverse = jax.jit(lambda robot, q, qd, qdd: robot.inverse_dynamics(q, qd, qdd))
    for q, qd in _states(6, 0):
        a, b = _dynamics(puma, q, qd), _dynamics(tree, q, qd)
        for name in a._fields:
            np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-12, err_msg=name)
        qdd = np.sin(q)
        np.testing.assert_allclose(inverse(tree, q, qd, qdd), inverse(puma, q, qd, qdd), rtol=0, atol=1e-11)


# a branching tree with a prismatic joint, a locked finger and a tool on a fixed link
BRANCHED_URDF = """
<robot name="branched">
  <link name="base"/>
  <link name="a"><inertial><origin xyz="0.1 0 0.2" rpy="0.3 0 0"/><mass value="2.0"/>
    <inertia ixx="0.05" ixy="0.001" ixz="0" iyy="0.04" iyz="0.002" izz="0.03"/></inertial></link>
  <link name="b"><inertial><origin xyz="0 0.1 0.15"/><mass value="1.5"/>
    <inertia ixx="0.02" ixy="0" ixz="0.001" iyy="0.03" iyz="0" izz="0.01"/></inertial></link>
  <link name="c"><inertial><origin xyz="0.05 0 0"/><mass value="0.8"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.005"/></inertial></link>
  <link name="side"><inertial><origin xyz="0 0 0.1"/><mass value="0.7"/>
    <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.002"/></inertial></link>
  <link name="flange"><inertial><mass value="0.3"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial></link>
  <link name="finger"><inertial><mass value="0.1"/>
    <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial></link>
  <link name="tcp"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.3"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="50" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0.1" rpy="0 0.4 0"/><axis xyz="1 0 1"/><limit lower="-0.5" upper="0.5" effort="50" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="b"/><child link="c"/>
    <origin xyz="0 0.3 0" rpy="1.2 0 0.5"/><axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="9" velocity="1"/></joint>
  <joint name="j_side" type="revolute"><parent link="a"/><child link="side"/>
    <origin xyz="0 -0.2 0.1"/><axis xyz="1 0 0"/><limit lower="-2" upper="2" effort="10" velocity="1"/></joint>
  <joint name="fix" type="fixed"><parent link="c"/><child link="flange"/><origin xyz="0.1 0 0.05" rpy="0 0 0.7"/></joint>
  <joint name="finger_joint" type="prismatic"><parent link="flange"/><child link="finger"/>
    <origin xyz="0 0.02 0.05"/><axis xyz="0 1 0"/><limit lower="0" upper="0.04" effort="5" velocity="1"/></joint>
  <joint name="tcp_joint" type="fixed"><parent link="flange"/><child link="tcp"/><origin xyz="0 0 0.1"/></joint>
</robot>
"""


def _pin_check(model, tree, states, frame):
    import pinocchio as pin

    data = model.createData()
    fid = model.getFrameId(frame)
    for q, qd in states:
        dyn = _dynamics(tree, q, qd)
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        np.testing.assert_allclose(dyn.mass, mass, rtol=0, atol=1e-9, err_msg="M")
        np.testing.assert_allclose(dyn.bias, pin.nonLinearEffects(model, data, q, qd), rtol=0, atol=1e-9,
                                   err_msg="C qd + G")
        pin.forwardKinematics(model, data, q, qd, np.zeros_like(q))
        pin.updateFramePlacements(model, data)
        np.testing.assert_allclose(dyn.tool_pose, data.oMf[fid].homogeneous, rtol=0, atol=1e-9, err_msg="FK")
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).vector
        np.testing.assert_allclose(dyn.jdot_qd, acc, rtol=0, atol=1e-9, err_msg="Jdot qd")
        jac = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(dyn.jacobian, jac, rtol=0, atol=1e-9, err_msg="J")


def _pin_reduced(full, tree):
    import pinocchio as pin

    lock = [full.getJointId(j) for j in full.names[1:] if j not in tree.joint_names]
    return pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full


@needs_pin
def test_branched_tree_against_pinocchio():
    """Branches, a prismatic joint, merged fixed links, a locked finger: as Pinocchio has them."""
    import pinocchio as pin

    full = pin.buildModelFromXML(BRANCHED_URDF)
    for keep_all in (False, True):
        tree = parse_urdf_string(BRANCHED_URDF, "tcp", keep_all=keep_all)
        if keep_all:
            assert set(tree.joint_names) == {"j1", "j2", "j3", "j_side", "finger_joint"}
        else:
            assert tree.joint_names == ("j1", "j2", "j3")
        model = _pin_reduced(full, tree)
        assert tuple(model.names[1:]) == tree.joint_names  # same joint order (depth first)
        _pin_check(model, tree, _states(tree.n_joints, 1)[:8], "tcp")


@needs_erd
@needs_pin
@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_urdf_arm_against_pinocchio(name):
    import pinocchio as pin

    from fccbf_jax.robots.registry import load_robot, urdf_path

    tree = load_robot(name)
    assert tree.n_joints == {"panda": 7, "ur5": 6}[name]
    model = _pin_reduced(pin.buildModelFromUrdf(urdf_path(name)), tree)
    _pin_check(model, tree, _states(tree.n_joints, 2), tree.tool_name)


@needs_erd
@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_urdf_arm_against_mujoco(name):
    """MuJoCo C compiling the same URDF (its fingers free but at rest): M, C qd + G, J and FK agree."""
    mujoco = pytest.importorskip("mujoco")
    from fccbf_jax.robots.registry import load_robot, urdf_path

    tree = load_robot(name)
    with open(urdf_path(name)) as fh:
        m = mujoco.MjModel.from_xml_string(urdf_for_mujoco(fh.read()))
    d = mujoco.MjData(m)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)]
    dof = [int(m.jnt_dofadr[names.index(j)]) for j in tree.joint_names]
    adr = [int(m.jnt_qposadr[names.index(j)]) for j in tree.joint_names]
    body = int(m.jnt_bodyid[names.index(tree.joint_names[tree.tool_body])])
    jp, jr, mass = np.zeros((3, m.nv)), np.zeros((3, m.nv)), np.zeros((m.nv, m.nv))
    for q, qd in _states(tree.n_joints, 3):
        d.qpos[:], d.qvel[:] = 0.0, 0.0
        d.qpos[adr], d.qvel[dof] = q, qd
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, mass)
        dyn = _dynamics(tree, q, qd)
        np.testing.assert_allclose(dyn.mass, mass[np.ix_(dof, dof)], rtol=0, atol=1e-9, err_msg="M")
        np.testing.assert_allclose(dyn.bias, d.qfrc_bias[dof], rtol=0, atol=1e-9, err_msg="C qd + G")
        tool = np.asarray(dyn.tool_pose)
        mujoco.mj_jac(m, d, jp, jr, tool[:3, 3], body)
        np.testing.assert_allclose(dyn.jacobian, np.vstack([jp, jr])[:, dof], rtol=0, atol=1e-9, err_msg="J")
        link = tool @ np.linalg.inv(np.asarray(tree.tool))  # the tool body's frame
        np.testing.assert_allclose(link[:3, 3], d.xpos[body], rtol=0, atol=1e-9, err_msg="FK")
        np.testing.assert_allclose(link[:3, :3], d.xmat[body].reshape(3, 3), rtol=0, atol=1e-9, err_msg="FK")


def test_urdf_errors_name_the_problem():
    with pytest.raises(fj.ValidationError, match="tool: no link named 'nope'"):
        parse_urdf_string(BRANCHED_URDF, "nope")
    with pytest.raises(fj.ValidationError, match="type 'floating'"):
        parse_urdf_string(BRANCHED_URDF.replace('name="j3" type="revolute"', 'name="j3" type="floating"'), "tcp")
    cont = parse_urdf_string(BRANCHED_URDF.replace('name="j3" type="revolute"', 'name="j3" type="continuous"'), "tcp")
    assert np.isinf(cont.q_min[2]) and np.isinf(cont.q_max[2]) and cont.q_min[0] == -3
    with pytest.raises(fj.ValidationError, match="not valid XML"):
        parse_urdf_string("<robot>", "tcp")
    with pytest.raises(fj.ValidationError, match="lock: no joint named 'j9'"):
        parse_urdf_string(BRANCHED_URDF, "tcp", lock={"j9": 0.0})
    with pytest.raises(fj.ValidationError, match="URDF file not found"):
        fj.load_urdf("/nonexistent/arm.urdf", "tcp")
    with pytest.raises(fj.ValidationError, match="accepted names"):
        fj.load_robot("puma600")
    # a 3-joint arm cannot do a 6-D task
    tree = parse_urdf_string(BRANCHED_URDF, "tcp")
    with pytest.raises(fj.ValidationError, match="at least 6 joints"):
        fj.validation.check_state(tree, np.zeros(3), np.zeros(3))


def seven_joint_urdf() -> str:
    """A 7-joint arm of alternating z/y axes (iiwa-like proportions), written here so no extra is needed."""
    links, joints = ['<link name="base"/>'], []
    lengths = [0.34, 0.0, 0.4, 0.0, 0.4, 0.0, 0.126]
    for i in range(7):
        m = 4.0 - 0.45 * i
        links.append(f'<link name="l{i + 1}"><inertial><origin xyz="0.01 {0.005 * i} {lengths[i] / 2 + 0.02}"/>'
                     f'<mass value="{m}"/><inertia ixx="{0.02 * m}" ixy="0.001" ixz="0" iyy="{0.018 * m}" '
                     f'iyz="0.0005" izz="{0.008 * m}"/></inertial></link>')
        parent = "base" if i == 0 else f"l{i}"
        z = 0.0 if i == 0 else lengths[i - 1] or 0.02
        axis = "0 0 1" if i % 2 == 0 else "0 1 0"
        joints.append(f'<joint name="j{i + 1}" type="revolute"><parent link="{parent}"/><child link="l{i + 1}"/>'
                      f'<origin xyz="0 0 {z}"/><axis xyz="{axis}"/>'
                      f'<limit lower="-2.9" upper="2.9" effort="100" velocity="2"/></joint>')
    links.append('<link name="tcp"/>')
    joints.append('<joint name="tcp_joint" type="fixed"><parent link="l7"/><child link="tcp"/>'
                  '<origin xyz="0 0 0.15"/></joint>')
    return '<robot name="seven">' + "".join(links + joints) + "</robot>"


@functools.lru_cache(maxsize=None)
def _step(config):
    return jax.jit(lambda *a: fj.controller_step(*a[:2], config, *a[2:]))


def test_operational_space_control_of_a_redundant_arm():
    """n = 7: the commanded task acceleration is met exactly, the null-space torque leaves it unchanged, and
    the FCCBF projection changes it only along the contact normal, with the constraint met."""
    tree = parse_urdf_string(seven_joint_urdf(), "tcp")
    q = np.array([0.3, 0.7, -0.4, -1.2, 0.5, 0.9, 0.2])
    qd = np.array([0.2, 0.5, -0.3, 0.4, 0.1, -0.2, 0.3])
    pose = np.asarray(tree.forward_kinematics(q))
    frame = jnp.asarray(pose[:3, :3])
    ts = fj.task_state(tree, jnp.asarray(q), jnp.asarray(qd), frame)
    # the surface 1 mm below the tool, which moves down: the barrier cuts the nominal torque
    plane = fj.horizontal_plane(pose[2, 3] - 1e-3, 250.0, tuple(pose[:2, 3]))
    belief = fj.exact_belief(plane)
    ref = fj.Reference(pose=ts.pose - jnp.array([0, 0, 0.05, 0, 0, 0]), velocity=jnp.zeros(6),
                       acceleration=jnp.zeros(6), force=jnp.array([0, 0, -20.0, 0, 0, 0]), orientation_frame=frame)
    ns = fj.NullSpaceGains(stiffness=jnp.full(7, 10.0), damping=jnp.full(7, 2.0), posture=jnp.zeros(7))
    params = fj.make_params(mass=2.0, damping=10.0, stiffness=200.0, a=300.0, b=35.0, force_max=5.0,
                            observer_gain=jnp.full(7, 50.0))
    params = params.replace(nullspace=ns)
    force = jnp.zeros(3)
    dyn = tree.dynamics(q, qd)
    mass, bias = np.asarray(dyn.mass), np.asarray(dyn.bias)

    def task_acc(tau):
        qdd = np.linalg.solve(mass, np.asarray(tau) - bias)
        return np.asarray(ts.jacobian) @ qdd + np.asarray(ts.jdot_qd)

    cfg = fj.ControllerConfig()
    state = fj.controller_init(params, cfg, ts)
    _, out = _step(cfg)(params, belief, state, ts, ref, force, 1e-3)
    want = fj.impedance_acceleration(params.impedance, ref, ts, jnp.zeros(6))
    np.testing.assert_allclose(task_acc(out.tau_nominal), want, rtol=0, atol=1e-9)
    # another posture changes the torque, not the task acceleration
    other = params.replace(nullspace=ns.replace(posture=jnp.full(7, 0.5)))
    _, out2 = _step(cfg)(other, belief, state, ts, ref, force, 1e-3)
    assert np.abs(np.asarray(out2.tau_nominal - out.tau_nominal)).max() > 0.1
    np.testing.assert_allclose(task_acc(out2.tau_nominal), want, rtol=0, atol=1e-9)
    # the filter cut the torque; the task acceleration changed along [n; 0] only, by the barrier's amount
    assert bool(out.active) and float(out.violation) > 0
    delta = task_acc(out.tau) - task_acc(out.tau_nominal)
    n = np.asarray(plane.normal)
    np.testing.assert_allclose(delta[3:], 0, atol=1e-9)
    np.testing.assert_allclose(delta[:3] - n * (n @ delta[:3]), 0, atol=1e-9)
    g = np.linalg.solve(mass, np.asarray(ts.jacobian)[:3].T @ n)
    s, s_dot = n @ (np.asarray(ts.pose[:3]) - np.asarray(plane.origin)), n @ np.asarray(ts.velocity[:3])
    beta = 300.0 * (5.0 / 250.0 - s) - 35.0 * s_dot - n @ np.asarray(ts.jdot_qd[:3]) + g @ bias
    assert abs(g @ np.asarray(out.tau) - beta) < 1e-9 * (1 + abs(beta))  # on the constraint's boundary
    # a redundant arm without posture gains: a clear error
    with pytest.raises(fj.ValidationError, match="params.nullspace"):
        fj.controller_step(params.replace(nullspace=None), belief, cfg, state, ts, ref, force, 1e-3)


@needs_erd
def test_panda_ndob_fcscc_holds_the_limit_with_a_bounded_posture():
    """The sec. V-like task on the 7-joint Panda (start pose by inverse kinematics, operational-space NDOB-FCSCC
    told the true stiffness): the force stays within 1.001 F_max, the null-space posture holds, no joint limit."""
    from conftest import RUN

    sc = fj.paper_scenario("simulation", robot="panda")
    assert sc.robot.n_joints == 7
    pose = np.asarray(sc.robot.forward_kinematics(sc.q0))
    np.testing.assert_allclose(pose[2, 3], float(sc.plant.origin[2]) + 0.1, atol=1e-8)  # 0.1 m above the surface
    tr = RUN(sc.robot, sc.params["fcscc_ndob"], sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0,
             config=fj.CONTROLLERS["fcscc_ndob"], steps=sc.steps, dt=sc.dt)
    f = np.asarray(tr.force_normal)
    bits = int(np.bitwise_or.reduce(np.asarray(tr.status)))
    assert f.max() <= 1.001 * sc.force_max, f.max()
    assert abs(f[-1] - sc.force_desired) < 0.01 * sc.force_desired
    assert not bits & (fj.JOINT_LIMIT | fj.NONFINITE), fj.describe_status(bits)
    # the joints the task does not need (1, 3, 5, 7 of this posture) stay at the posture
    drift = np.abs(np.asarray(tr.q) - np.asarray(sc.q0)).max(axis=0)
    assert drift[[0, 2, 4, 6]].max() < 0.02, drift


def test_commands_name_a_bad_robot(tmp_path, capsys):
    from fccbf_jax.apps.cli import main
    from fccbf_tuning.cli import main as tune_main

    for argv in (["reproduce", "--robot", "nope", "--out", str(tmp_path / "r")],
                 ["montecarlo", "--robot", "nope", "--out", str(tmp_path / "m")]):
        assert main(argv) == 2
        assert "robot: accepted names are" in capsys.readouterr().err
    assert main(["reproduce", "--robot", str(tmp_path / "arm.urdf"), "--out", str(tmp_path / "u")]) == 2
    assert "URDF file not found" in capsys.readouterr().err
    (tmp_path / "arm.urdf").write_text("<robot name='r'/>")
    assert main(["reproduce", "--robot", str(tmp_path / "arm.urdf"), "--out", str(tmp_path / "u")]) == 2
    assert "--tool FRAME" in capsys.readouterr().err
    (tmp_path / "arm.urdf").unlink()
    assert tune_main(["--robot", "nope", "--out", str(tmp_path / "t")]) == 2
    assert "robot: accepted names are" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written
