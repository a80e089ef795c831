"""Read a URDF into a :class:`~fccbf_jax.robots.tree.KinematicTree`.

Only what the dynamics need is read: links' ``<inertial>``, joints'
``<origin>``, ``<axis>``, ``<limit>`` and type (``revolute``,
``continuous``, ``prismatic``, ``fixed``). Visual and collision geometry are
ignored, so no mesh file is needed.

Links joined by fixed joints are merged into one body (mass, centre of mass
and inertia combined). The movable joints that do not carry the tool frame
(a gripper's fingers, a second arm) are locked at ``lock`` (default: 0, or the
nearest limit when 0 is outside them) and merged the same way, so the model
has exactly the joints that move the tool; pass ``keep_all=True`` to keep
them as joints (they then have zero Jacobian columns).
"""

from __future__ import annotations

import os
import re
import xml.etree.ElementTree as ET

import numpy as np

from ..validation import ValidationError
from .tree import KinematicTree

__all__ = ["load_urdf", "parse_urdf_string", "urdf_for_mujoco", "mujoco_model"]

_MOVABLE = ("revolute", "continuous", "prismatic")


def _floats(text, default, name, size=3):
    if text is None:
        return np.asarray(default, float)
    try:
        vals = np.asarray([float(x) for x in text.split()], float)
    except ValueError:
        raise ValidationError(f"URDF: {name}={text!r} is not a list of numbers") from None
    if vals.shape != (size,) or not np.all(np.isfinite(vals)):
        raise ValidationError(f"URDF: {name}={text!r}: expected {size} finite numbers")
    return vals


def _number(el, key, default, name, *, low=None, allow_inf=False):
    """Attribute ``key`` of ``el`` as one number (``default`` if absent): finite (or +-inf where
    ``allow_inf``), ``>= low`` where given; anything else is a ValidationError naming the entry."""
    text = el.get(key) if el is not None else None
    if text is None:
        return float(default)
    try:
        v = float(text)
    except ValueError:
        raise ValidationError(f"URDF: {name} {key}={text!r} is not a number") from None
    if np.isnan(v) or (np.isinf(v) and not allow_inf):
        raise ValidationError(f"URDF: {name} {key}={text!r}: expected a finite number")
    if low is not None and v < low:
        raise ValidationError(f"URDF: {name} {key}={text!r}: accepted range is >= {low}")
    return v


def _child(el, tag, what):
    c = el.find(tag)
    if c is None:
        raise ValidationError(f"URDF: {what} has no <{tag}> element")
    return c


def _rpy(rpy):
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _origin(el, what):
    o = None if el is None else el.find("origin")
    t = np.eye(4)
    if o is not None:
        t[:3, :3] = _rpy(_floats(o.get("rpy"), [0, 0, 0], f"{what} origin rpy"))
        t[:3, 3] = _floats(o.get("xyz"), [0, 0, 0], f"{what} origin xyz")
    return t


def _axis_motion(axis, prismatic, value):
    t = np.eye(4)
    if prismatic:
        t[:3, 3] = axis * value
    else:
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        t[:3, :3] = np.eye(3) + np.sin(value) * k + (1 - np.cos(value)) * k @ k
    return t


class _Body:
    """Mass, first moment and inertia about the body frame's origin (accumulated)."""

    def __init__(self):
        self.m, self.h, self.i_o = 0.0, np.zeros(3), np.zeros((3, 3))

    def add(self, t, mass, com, inertia_com):
        """Add a rigid body at transform ``t`` (4x4 in this body's frame)."""
        c = t[:3, 3] + t[:3, :3] @ com
        i_c = t[:3, :3] @ inertia_com @ t[:3, :3].T
        self.m += mass
        self.h += mass * c
        self.i_o += i_c + mass * (c @ c * np.eye(3) - np.outer(c, c))

    def about_com(self):
        if self.m <= 0:
            return 0.0, np.zeros(3), np.zeros((3, 3))
        c = self.h / self.m
        return self.m, c, self.i_o - self.m * (c @ c * np.eye(3) - np.outer(c, c))


def parse_urdf_string(text: str, tool: str, *, lock: dict | None = None, keep_all: bool = False,
                      gravity=(0.0, 0.0, -9.81), base=None, name: str | None = None,
                      armature=None) -> KinematicTree:
    """Tree of the URDF ``text`` whose tool frame is the link ``tool``.

    ``lock``: ``{joint name: value}`` for joints to hold fixed (movable
    joints off the tool's chain are locked by default). ``base``: the root
    link's pose in the world ``(4, 4)`` (default identity). ``armature``:
    rotor inertia per kept joint (default 0; URDFs do not carry it).
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValidationError(f"URDF: not valid XML ({exc})") from None
    if root.tag != "robot":
        raise ValidationError(f"URDF: the root element must be <robot>, got <{root.tag}>")
    links = {}
    for el in root.findall("link"):
        lname = el.get("name")
        if not lname:
            raise ValidationError("URDF: a <link> has no name")
        inertial = el.find("inertial")
        if inertial is None:
            links[lname] = (0.0, np.zeros(3), np.zeros((3, 3)), np.eye(4))
            continue
        mass_el, inertia_el = inertial.find("mass"), inertial.find("inertia")
        mass = _number(mass_el, "value", 0.0, f"link {lname!r} mass", low=0.0)
        ii = np.zeros((3, 3))
        if inertia_el is not None:
            g = lambda k: _number(inertia_el, k, 0.0, f"link {lname!r} inertia")  # noqa: E731
            ii = np.array([[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")],
                           [g("ixz"), g("iyz"), g("izz")]])
            if np.linalg.eigvalsh(ii).min() < -1e-12 * max(1.0, np.abs(ii).max()):
                raise ValidationError(f"URDF: link {lname!r} inertia is not positive semi-definite "
                                      f"(eigenvalues {np.linalg.eigvalsh(ii).round(9).tolist()})")
        links[lname] = (mass, np.zeros(3), ii, _origin(inertial, f"link {lname} inertial"))
    joints = {}
    children = {}
    for el in root.findall("joint"):
        jname, jtype = el.get("name"), el.get("type")
        parent = _child(el, "parent", f"joint {jname!r}").get("link")
        child = _child(el, "child", f"joint {jname!r}").get("link")
        if parent not in links or child not in links:
            raise ValidationError(f"URDF: joint {jname!r} joins {parent!r} and {child!r}, not both links of the "
                                  "file")
        if jtype not in _MOVABLE + ("fixed",):
            raise ValidationError(f"URDF joint {jname!r}: type {jtype!r} is not supported "
                                  f"(accepted: {_MOVABLE + ('fixed',)})")
        axis = _floats(el.find("axis").get("xyz") if el.find("axis") is not None else None, [1, 0, 0],
                       f"joint {jname} axis")
        if jtype != "fixed":
            norm = np.linalg.norm(axis)
            if not norm > 0:
                raise ValidationError(f"URDF joint {jname!r}: axis must be non-zero, got {axis}")
            axis = axis / norm
        lim = el.find("limit")
        lo, hi, effort = -np.inf, np.inf, np.inf
        if lim is not None:
            effort = _number(lim, "effort", np.inf, f"joint {jname!r} limit", low=0.0, allow_inf=True)
            if jtype != "continuous":
                lo = _number(lim, "lower", -np.inf, f"joint {jname!r} limit", allow_inf=True)
                hi = _number(lim, "upper", np.inf, f"joint {jname!r} limit", allow_inf=True)
                if lo > hi:
                    raise ValidationError(f"URDF: joint {jname!r} limit lower={lo} > upper={hi}")
        joints[jname] = dict(type=jtype, parent=parent, child=child, origin=_origin(el, f"joint {jname}"),
                             axis=axis, lower=lo, upper=hi, effort=effort)
        children.setdefault(parent, []).append(jname)
    child_links = {j["child"] for j in joints.values()}
    roots = [ln for ln in links if ln not in child_links]
    if len(roots) != 1:
        raise ValidationError(f"URDF: expected one root link, found {roots}")
    if tool not in links:
        raise ValidationError(f"tool: no link named {tool!r} in the URDF (links: {sorted(links)})")
    lock = dict(lock or {})
    for jn in lock:
        if jn not in joints:
            raise ValidationError(f"lock: no joint named {jn!r} in the URDF")

    # which joints carry the tool
    parent_joint = {j["child"]: jn for jn, j in joints.items()}
    on_chain, ln = set(), tool
    while ln in parent_joint:
        on_chain.add(parent_joint[ln])
        ln = joints[parent_joint[ln]]["parent"]

    def locked_value(jn):
        j = joints[jn]
        if jn in lock:
            return float(lock[jn])
        return float(np.clip(0.0, j["lower"], j["upper"]))

    def kept(jn):
        j = joints[jn]
        if j["type"] == "fixed" or jn in lock:
            return False
        return keep_all or jn in on_chain

    # walk the tree: each kept joint opens a body; fixed and locked joints merge into the current one
    rows = []  # per kept joint: dict
    tool_body, tool_t = -1, None

    def walk(link, body_index, t_in_body):
        nonlocal tool_body, tool_t
        mass, _, ii, t_inertial = links[link]
        if body_index >= 0 and mass > 0:
            rows[body_index]["body"].add(t_in_body @ t_inertial, mass, np.zeros(3), ii)
        if link == tool:
            tool_body, tool_t = body_index, t_in_body
        for jn in children.get(link, []):
            j = joints[jn]
            t_joint = t_in_body @ j["origin"]
            if kept(jn):
                rows.append(dict(name=jn, parent=body_index, origin=t_joint, axis=j["axis"],
                                 prismatic=j["type"] == "prismatic", lower=j["lower"], upper=j["upper"],
                                 effort=j["effort"], body=_Body()))
                walk(j["child"], len(rows) - 1, np.eye(4))
            else:
                motion = np.eye(4) if j["type"] == "fixed" else _axis_motion(j["axis"], j["type"] == "prismatic",
                                                                             locked_value(jn))
                walk(j["child"], body_index, t_joint @ motion)

    walk(roots[0], -1, np.eye(4))
    n = len(rows)
    if n == 0:
        raise ValidationError(f"URDF: no movable joint carries the tool link {tool!r}")
    inert = [r["body"].about_com() for r in rows]
    arm = np.zeros(n) if armature is None else np.broadcast_to(np.asarray(armature, float), (n,)).copy()
    return KinematicTree(
        origin_rotation=np.stack([r["origin"][:3, :3] for r in rows]),
        origin_position=np.stack([r["origin"][:3, 3] for r in rows]),
        axis=np.stack([r["axis"] for r in rows]),
        mass=np.array([x[0] for x in inert]), com=np.stack([x[1] for x in inert]),
        inertia=np.stack([x[2] for x in inert]), armature=arm,
        q_min=np.array([r["lower"] for r in rows]), q_max=np.array([r["upper"] for r in rows]),
        effort=np.array([r["effort"] for r in rows]), gravity=np.asarray(gravity, float),
        base=np.eye(4) if base is None else np.asarray(base, float), tool=tool_t,
        parents=tuple(r["parent"] for r in rows), prismatic=tuple(r["prismatic"] for r in rows),
        tool_body=tool_body, joint_names=tuple(r["name"] for r in rows), tool_name=tool,
        name=name or root.get("name", "urdf"),
        locked=tuple((jn, locked_value(jn)) for jn, j in joints.items()
                     if j["type"] != "fixed" and jn not in {r["name"] for r in rows}),
    )


def load_urdf(path, tool: str, **kwargs) -> KinematicTree:
    """:func:`parse_urdf_string` of the file ``path``."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise ValidationError(f"URDF {path}: is a folder, not a file")
    if not os.path.isfile(path):
        raise ValidationError(f"URDF file not found: {path}")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError:
        raise ValidationError(f"URDF {path}: not a text file (not UTF-8)") from None
    except OSError as exc:
        raise ValidationError(f"URDF {path}: cannot be read ({exc.strerror})") from None
    return parse_urdf_string(text, tool, **kwargs)


def _rpy_of(rot):
    """``(roll, pitch, yaw)`` with ``rot = Rz(yaw) Ry(pitch) Rx(roll)`` (URDF's convention)."""
    return np.array([np.arctan2(rot[2, 1], rot[2, 2]), np.arctan2(-rot[2, 0], np.hypot(rot[0, 0], rot[1, 0])),
                     np.arctan2(rot[1, 0], rot[0, 0])])


def urdf_for_mujoco(text: str, fixed: dict | None = None) -> str:
    """The URDF ``text`` as MuJoCo C / MJX compile it, with the same dynamics as :func:`parse_urdf_string`.

    Visual and collision elements (and their meshes), transmissions and Gazebo
    tags are dropped; links joined by fixed joints are fused (MuJoCo's
    ``fusestatic``), inertias are kept as written (``balanceinertia`` off).
    ``fixed``: ``{joint: value}`` turned into fixed joints at that value (pass
    a tree's ``dict(tree.locked)`` for exactly its joints); other joints stay
    joints (held at rest, the kept joints' rows of ``M`` and ``C qd + G``
    are still those of the locked model).
    """
    if fixed:
        root = ET.fromstring(text)
        for el in root.findall("joint"):
            jn = el.get("name")
            if jn not in fixed:
                continue
            axis_el = el.find("axis")
            axis = _floats(axis_el.get("xyz") if axis_el is not None else None, [1, 0, 0], f"joint {jn} axis")
            t = _origin(el, f"joint {jn}") @ _axis_motion(axis / np.linalg.norm(axis), el.get("type") == "prismatic",
                                                          float(fixed[jn]))
            for child in list(el):
                if child.tag in ("origin", "axis", "limit", "dynamics", "mimic", "safety_controller", "calibration"):
                    el.remove(child)
            el.set("type", "fixed")
            ET.SubElement(el, "origin", xyz=" ".join(f"{v:.17g}" for v in t[:3, 3]),
                          rpy=" ".join(f"{v:.17g}" for v in _rpy_of(t[:3, :3])))
        text = ET.tostring(root, encoding="unicode")
    for tag in ("visual", "collision", "transmission", "gazebo"):
        text = re.sub(rf"<{tag}(\s[^>]*)?>.*?</{tag}>|<{tag}(\s[^>]*)?/>", "", text, flags=re.S)
    extra = '<mujoco><compiler fusestatic="true" balanceinertia="false" discardvisual="true"/></mujoco>'
    return re.sub(r"</robot>\s*$", extra + "</robot>", text.rstrip())


def mujoco_model(text: str, tree: KinematicTree, *, timestep: float = 1e-3, site: str = "tool"):
    """A ``mujoco.MjModel`` of the URDF ``text`` with exactly ``tree``'s joints and a site ``site`` at its tool.

    The tree's locked joints become fixed ones; the site is placed in the body
    of the tool's joint at the tree's tool transform. Compiled in memory from
    MuJoCo's spec (no XML round trip, which would round the inertias).
    """
    import mujoco

    spec = mujoco.MjSpec.from_string(urdf_for_mujoco(text, dict(tree.locked)))
    if tree.tool_body < 0:
        raise ValidationError("tool: the tool is fixed to the base; there is nothing to simulate")
    child = None
    for el in ET.fromstring(text).findall("joint"):
        if el.get("name") == tree.joint_names[tree.tool_body]:
            child = el.find("child").get("link")
    body = spec.body(child)
    t = np.asarray(tree.tool, float)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, t[:3, :3].reshape(-1))
    body.add_site(name=site, pos=t[:3, 3], quat=quat)
    spec.option.timestep = float(timestep)
    model = spec.compile()
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(model.njnt)]
    if tuple(names) != tree.joint_names:
        raise ValidationError(f"URDF: MuJoCo's joints {names} differ from the tree's {list(tree.joint_names)}")
    return model
