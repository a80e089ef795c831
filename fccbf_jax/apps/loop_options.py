"""The robot-loop options the commands share (``--loop``, ``--actuation-delay``, ...; issue 28).

:func:`add_loop_args` adds them to a command's parser, :func:`loop_from_args` turns them into a
:class:`~fccbf_jax.sim.loop.LoopSpec` (a preset with the single options on top), checked once with errors
that name the option. ``--torque-limit urdf`` takes the arm's own limits (a URDF's ``effort``).
"""

from __future__ import annotations

import numpy as np

from ..sim.loop import LOOP_PRESETS, loop_preset
from ..validation import ValidationError

__all__ = ["add_loop_args", "loop_from_args", "loop_options_given", "told_config", "joint_limit_fields",
           "late_report_loses_commands",
           "loop_record", "loop_banner", "LOOP_OPTIONS"]

#: option -> LoopSpec field, for the options that map one to one
LOOP_OPTIONS = {"actuation_delay": "actuation_delay", "measurement_delay": "measurement_delay",
                "force_delay": "force_delay", "force_filter_hz": "force_filter_hz",
                "command_filter_hz": "command_filter_hz",
                "velocity_filter_hz": "velocity_filter_hz", "torque_rate_limit": "torque_rate_limit",
                "drop_rate": "drop_rate"}


def add_loop_args(p) -> None:
    g = p.add_argument_group("the robot's loop (default: the ideal loop; docs/real_loop.md)")
    g.add_argument("--loop", choices=tuple(LOOP_PRESETS), default=None,
                   help="a preset: ideal, or franka (Franka's FCI: 1 sample actuation delay, libfranka's 100 Hz "
                        "low-pass on the command, its torque and rate limits, 1e-3 of commands lost, the first "
                        "command zero); the options below change single values")
    g.add_argument("--actuation-delay", type=int, default=None, metavar="SAMPLES",
                   help="the command acts this many samples late (the controller is told, unless --untold-delay)")
    g.add_argument("--untold-delay", action="store_true",
                   help="tell the controller none of the loop's delays and filters (to see what that does)")
    g.add_argument("--measurement-delay", type=int, default=None, metavar="SAMPLES",
                   help="the joint state read is this many samples old (the controller is told and predicts it "
                        "to now, unless --untold-delay)")
    g.add_argument("--force-delay", type=int, default=None, metavar="SAMPLES", help="the force read is this many samples old")
    g.add_argument("--force-filter-hz", type=float, default=None, metavar="HZ",
                   help="first-order low-pass on the force reading (0: none)")
    g.add_argument("--command-filter-hz", type=float, default=None, metavar="HZ",
                   help="first-order low-pass on the command before it is sent (libfranka's cutoff_frequency)")
    g.add_argument("--velocity-filter-hz", type=float, default=None, metavar="HZ",
                   help="first-order low-pass on the joint velocity read (0: none)")
    g.add_argument("--torque-limit", default=None, metavar="NM[,NM...]|urdf",
                   help="N m: one value for every joint, one per joint (comma-separated), or urdf (the arm's own)")
    g.add_argument("--torque-rate-limit", type=float, default=None, metavar="NM_PER_S", help="N m/s, every joint")
    g.add_argument("--drop-rate", type=float, default=None, metavar="P",
                   help="probability that a command is lost (the last torque is held; 20 in a row stop the robot)")
    g.add_argument("--joint-limits", choices=("on", "off"), default=None,
                   help="tell the filter the arm's joint position range (its model's; default: the preset's, on "
                        "with --loop franka)")
    g.add_argument("--joint-velocity-limit", default=None, metavar="RAD_S[,RAD_S...]|off",
                   help="rad/s, one value or one per joint, told to the filter (--loop franka: 2.175 on joints "
                        "1-4, 2.61 on 5-7); off: none")
    g.add_argument("--reported-torque", choices=("on", "off"), default=None,
                   help="the robot reports the torque it executes with each state (Franka's tau_J_d) and the "
                        "controller uses it (default: the preset's, on with --loop franka)")
    g.add_argument("--friction", default=None, metavar="VISCOUS[,COULOMB]",
                   help="joint friction unknown to the controller: N m s/rad viscous and N m Coulomb, every joint")


def _numbers(flag, text):
    try:
        vals = [float(x) for x in str(text).split(",") if x.strip() != ""]
    except ValueError:
        raise ValidationError(f"{flag}: expected numbers separated by commas, got {text!r}") from None
    if not vals:
        raise ValidationError(f"{flag}: expected at least one number, got {text!r}")
    return vals


def loop_options_given(args) -> bool:
    """Whether any of the loop's options (``--loop`` or a single value) is on the command line."""
    names = (*LOOP_OPTIONS, "loop", "torque_limit", "friction", "joint_limits", "joint_velocity_limit",
             "reported_torque")
    return any(getattr(args, k, None) is not None for k in names)


def loop_from_args(args, robot=None):
    """The :class:`~fccbf_jax.sim.loop.LoopSpec` of a command's options, or ``None`` for the ideal loop.
    ``robot``: the arm (its joint count for per-joint values, its URDF effort limits for ``urdf``)."""
    n = None if robot is None or isinstance(robot, str) else int(robot.n_joints)
    given = {k: getattr(args, k) for k in LOOP_OPTIONS if getattr(args, k, None) is not None}
    if not loop_options_given(args):
        if getattr(args, "untold_delay", False):
            raise ValidationError("--untold-delay: there is no delay or filter to keep from the controller "
                                  "(add --actuation-delay, --force-delay or --loop franka)")
        return None
    if args.loop == "franka" and n is not None and n != 7 and args.torque_limit is None:
        raise ValidationError(f"--loop franka: its torque limits are the Panda's (87 N m on joints 1-4, 12 N m on 5-7); "
                              f"this arm has {n} joints: give its own with --torque-limit (N m, one value or one per "
                              "joint, or urdf)")
    spec = loop_preset(args.loop or "ideal", n)
    changes = {LOOP_OPTIONS[k]: v for k, v in given.items()}
    if args.torque_limit is not None:
        if str(args.torque_limit).strip().lower() == "urdf":
            effort = None if n is None else np.asarray(getattr(robot, "effort", np.full(n, np.inf)), float)
            if effort is None or not np.all(np.isfinite(effort)):
                raise ValidationError("--torque-limit urdf: this arm's model gives no torque limit for every joint "
                                      "(a URDF's <limit effort=...>); give the limits in N m")
            changes["torque_limit"] = tuple(float(x) for x in effort)
        else:
            vals = _numbers("--torque-limit (N m)", args.torque_limit)
            if n is not None and len(vals) not in (1, n):
                raise ValidationError(f"--torque-limit (N m): expected one value or one per joint ({n}), got {len(vals)}")
            changes["torque_limit"] = vals[0] if len(vals) == 1 else tuple(vals)
    if getattr(args, "joint_limits", None) is not None:
        changes["joint_limits"] = args.joint_limits == "on"
    if getattr(args, "reported_torque", None) is not None:
        changes["reports_torque"] = args.reported_torque == "on"
    if getattr(args, "joint_velocity_limit", None) is not None:
        if str(args.joint_velocity_limit).strip().lower() == "off":
            changes["joint_velocity_limit"] = None
        else:
            vals = _numbers("--joint-velocity-limit (rad/s)", args.joint_velocity_limit)
            if n is not None and len(vals) not in (1, n):
                raise ValidationError(f"--joint-velocity-limit (rad/s): expected one value or one per joint ({n}), "
                                      f"got {len(vals)}")
            changes["joint_velocity_limit"] = vals[0] if len(vals) == 1 else tuple(vals)
    if args.friction is not None:
        vals = _numbers("--friction", args.friction)
        if len(vals) > 2 or min(vals) < 0:
            raise ValidationError(f"--friction: expected VISCOUS[,COULOMB], each >= 0, got {args.friction!r}")
        changes["viscous_friction"] = vals[0]
        changes["coulomb_friction"] = vals[1] if len(vals) > 1 else 0.0
    name = args.loop or "custom"
    if changes and args.loop:
        name = f"{args.loop}+"     # a preset with changes
    spec = spec.replace(**changes, name=name) if changes else spec
    if getattr(args, "untold_delay", False) and not (spec.actuation_delay or spec.force_delay or spec.force_filter_hz):
        raise ValidationError("--untold-delay: this loop has no delay or filter to keep from the controller")
    return None if spec.is_ideal else spec


#: The filter is told the loop's joint velocity limits less this fraction. The robot's reflex acts at the
#: limit itself; a barrier told exactly that value rides it, and the state it sees is late and predicted:
#: the Panda's sec.-V-like task with the NDOB behind the franka loop and the joint state 2 samples old
#: passed 2.61 rad/s on joint 6 by 1e-3 rad/s, and the reflex stopped 34 runs of 1000 (docs/real_loop.md).
JOINT_VELOCITY_MARGIN = 0.02


def joint_limit_fields(loop, robot) -> dict:
    """The :class:`~fccbf_jax.control.controller.ControllerConfig` fields of the joint limits ``loop``
    names (``robot``: the arm, for its position range; the velocity limits less
    :data:`JOINT_VELOCITY_MARGIN`)."""
    fields = {}
    if loop.joint_limits:
        if robot is None or isinstance(robot, str):
            raise ValidationError("--joint-limits on: the joint position range comes from the arm's model; "
                                  "no arm was given (told_config(..., robot=...))")
        q_min, q_max = np.asarray(robot.q_min, float), np.asarray(robot.q_max, float)
        if np.all(np.isinf(q_min)) and np.all(np.isinf(q_max)):
            fields["joint_position_limits"] = None      # an arm without position limits: nothing to tell
        else:
            fields["joint_position_limits"] = (tuple(q_min), tuple(q_max))
    if loop.joint_velocity_limit is not None:
        v = np.asarray(loop.joint_velocity_limit, float) * (1.0 - JOINT_VELOCITY_MARGIN)
        fields["joint_velocity_limit"] = float(v) if v.ndim == 0 else tuple(float(x) for x in v)
    return fields


def loop_record(loop, untold=False):
    """What a command's results file says of the robot's loop: None for the ideal loop, else the spec's
    fields, whether the controllers were told it and its one-line description."""
    return None if loop is None else {**loop.to_dict(), "told": not untold, "describe": loop.describe()}


def loop_banner(loop, untold=False) -> str:
    """The line a command prints about a non-ideal loop, for several controllers."""
    return f"  {loop.describe()} (the controllers are {'not ' if untold else ''}told its delays and filters)"


def told_config(config, loop, untold=False, robot=None):
    """``config`` told what ``loop`` does that it can use: the actuation delay, the joint state's delay (the
    controller predicts the state to now) and the command stage (its
    low-pass, rate and torque limits; the torque the robot reports, ``LoopSpec.reports_torque``), for the robust barrier with a sensor the force's delay and filter,
    and the joint limits the loop names (``LoopSpec.joint_limits``: ``robot``'s position range, which it
    then needs; ``LoopSpec.joint_velocity_limit``). ``untold``: none of them."""
    if loop is None or untold:
        return config
    if loop.joint_limits or loop.joint_velocity_limit is not None:
        config = config.replace(**joint_limit_fields(loop, robot))
    limit = loop.torque_limit
    config = config.replace(actuation_delay=int(loop.actuation_delay), measurement_delay=int(loop.measurement_delay),
                            command_filter_hz=float(loop.command_filter_hz), reported_torque=bool(loop.reports_torque),
                            torque_rate_limit=float(loop.torque_rate_limit) if np.isfinite(loop.torque_rate_limit)
                            else 0.0, torque_limit=limit)
    if config.barrier == "robust" and config.force_source == "sensor":
        config = config.replace(force_delay=int(loop.force_delay), force_filter_hz=float(loop.force_filter_hz),
                                force_filter_order=int(loop.force_filter_order))
    if late_report_loses_commands(loop):
        config = config.replace(command_drops=True)
    return config


def late_report_loses_commands(loop) -> bool:
    """Whether ``loop`` loses commands under a rate limit and reports the executed torque late (a joint state
    ``measurement_delay`` samples old, or more than one sample of actuation delay): then :func:`told_config`
    tells the filter that a command may be lost (``ControllerConfig.command_drops``), since the report
    cannot say whether the last one arrived. Measured on the Panda behind ``--loop franka`` with the joint
    state 2 samples old (1000 surfaces, docs/real_loop.md): the robot's rate limiter clipped a command in
    1 (sensor, two commands lost in a row) and 0 (NDOB) runs instead of 151 and 134, with peaks of 1.0007
    and 1.0041 F_max against 1.0003 and 1.0081. Without a report it stays opt-in (it halves the slew rate
    the filter can ask for)."""
    return bool(loop is not None and loop.drop_rate > 0 and np.isfinite(loop.torque_rate_limit)
                and loop.reports_torque and int(loop.measurement_delay) + max(int(loop.actuation_delay), 1) > 1)
