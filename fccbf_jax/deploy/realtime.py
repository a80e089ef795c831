"""The controller for a real 1 kHz loop: flat arrays in and out, compiled ahead of time, exportable.

A robot's torque loop (or a simulator of the user's) calls one function per
millisecond. :class:`RealtimeController` builds that function once from the
gains, belief, configuration and reference, lowers and compiles it ahead of
time for fixed shapes and dtypes, and calls it with four flat arrays:

* ``gains`` ``(G,)``: every number of the parameters and the belief (and the
  reference's orientation frame), flattened; new gains without recompiling
  (:meth:`RealtimeController.set_gains`);
* ``state`` ``(3n + 18 + d n [+ L],)``: the controller's state (observer ``z``,
  the lag bounds, the last finite force and torque, the robust barrier's
  contact evidence, the observer's last estimate, and the ``d`` commands the
  controller keeps, ``d = command_buffer(config)``: those still on their way
  with an actuation delay, at least the last one with a told command stage; a stated
  sensor delay or filter adds ``L`` entries to the lag bounds:
  :func:`fccbf_jax.control.controller.lag_size`), returned by the previous call;
* ``setpoint`` ``(24,)``: reference pose, velocity, acceleration and force
  (:meth:`RealtimeController.set_setpoint` for a moving reference);
* ``meas`` (per call): ``[q, qd, force]`` ``(2n + 3,)`` with the library's
  model of the arm (``robot=...``), or the robot's dynamic quantities
  ``[pose, velocity, J (row-major), Jdot qd, M, bias, qd, force]``
  ``(6 + 6 + 6n + 6 + n^2 + n + n + 3,)`` for any other arm
  (:func:`flat_task_state`); with ``ControllerConfig(reported_torque=True)`` the torque the robot reports
  it executes (``(n,)`` N m, gravity included: Franka's ``tau_J_d`` plus its gravity torque) follows the
  force (:meth:`RealtimeController.measurement`'s ``applied_torque``).

It returns ``(out, state)`` with ``out = [tau (n), status, h, h_dot,
violation, force used (3)]`` (``status`` as a float holding the int bits of
:mod:`fccbf_jax.status`). ::

    ctrl = fj.RealtimeController(params, belief, cfg, reference, robot=robot, dt=1e-3)
    state = ctrl.init(q, qd)
    while running:                                  # 1 kHz
        out, state = ctrl(state, ctrl.measurement(q, qd, force))
        tau = out[:n]

:meth:`RealtimeController.export` writes the step and the init as
``jax.export`` artifacts (``step.jaxexport``, ``init.jaxexport``), the step's
bare StableHLO (``step.stablehlo.mlirbc``, and ``.mlir`` text), a JSON of
their signatures and of the gains' layout and values (``controller.json``),
a loader (``fccbf_exported.py``) that needs only ``jax``, and the step and
init generated as C (``fccbf_controller.c``/``.h``, :mod:`.codegen`) for a
C or C++ host (``examples/cpp_host/main.cpp``). :meth:`RealtimeController.compile_c`
compiles that C here and calls it through ``ctypes`` (:class:`CStep`): the
same step without XLA's per-kernel runtime cost; see ``docs/realtime.md``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..control.belief import EnvironmentBelief
from ..control.controller import (
    ControllerConfig,
    ControllerParams,
    ControllerState,
    command_buffer,
    controller_init,
    controller_step,
    lag_size,
)
from ..control.impedance import Reference
from ..control.ndob import ObserverState
from ..control.robust import CONTACT_FIELDS
from ..control.task import TaskState, task_state
from ..files import check_output_dir, write_bytes_atomic, write_text_atomic
from ..status import STATUS_BITS
from ..validation import ValidationError, check_belief, check_controller_params
from ..jaxc import CodegenError

__all__ = ["RealtimeController", "CStep", "check_flat", "flat_task_state", "load_exported", "paced_loop", "latency_stats", "EXPORT_FORMAT"]

#: The flags :meth:`RealtimeController.compile_c` builds the step with (and ``docs/realtime.md`` builds an
#: export with). ``-O3`` keeps IEEE arithmetic (no reassociation, no FMA contraction on x86-64's baseline):
#: on the 349 recorded states where the Panda's franka-loop step runs its QP, its outputs and next states
#: were ``-O2``'s bit for bit, in a median of 13.0 us against 24.6 (a C driver, 2-core AMD EPYC VM, 2026-12-21).
C_FLAGS = ("-O3",)

EXPORT_FORMAT = "fccbf-jax-exported-controller/1"
OUT_FIELDS = ("tau", "status", "h", "h_dot", "violation", "force")


def flat_task_state(ts: TaskState) -> np.ndarray:
    """``[pose, velocity, J (row-major), Jdot qd, M, bias, qd]`` of a task state, one vector
    (``ts.q`` is not part of it: the task mode serves arms of 6 joints)."""
    return np.concatenate([np.ravel(np.asarray(x)) for x in ts[:7]])


def check_flat(name: str, a, size: int, dtype) -> np.ndarray:
    """``a`` as the flat input ``name`` of a controller step: shape ``(size,)`` and ``dtype`` exactly.

    The compiled step and the generated C read exactly ``size`` numbers of ``dtype`` from each input
    (the sizes that ``controller.json`` records): a shorter array would be read past its end, a float32
    one reinterpreted. Every entry point (the XLA step, :class:`CStep`, the exported step) checks its
    inputs here; non-finite values are the controller's to handle (``NONFINITE_INPUT``), not an error."""
    dtype = np.dtype(dtype)
    arr = a if isinstance(a, (np.ndarray, jax.Array)) else np.asarray(a)
    if tuple(arr.shape) != (size,):
        raise ValidationError(f"{name}: expected a flat array of shape ({size},), got shape {tuple(arr.shape)}")
    if arr.dtype != dtype:
        raise ValidationError(f"{name}: expected dtype {dtype.name} (the controller's), got {arr.dtype}; "
                              f"convert with np.asarray(x, np.{dtype.name})")
    return arr


def _part(name: str, a, shape: tuple) -> np.ndarray:
    """One named part of a measurement or setpoint: real numbers of exactly ``shape``."""
    arr = np.asarray(a)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValidationError(f"{name}: expected real numbers, got dtype {arr.dtype}")
    if arr.shape != tuple(shape):
        raise ValidationError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    return arr


def _leaf_layout(tree) -> list[dict]:
    """Name, shape and offset of each leaf in ``ravel_pytree(tree)`` order."""
    layout, offset = [], 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        shape = tuple(np.shape(leaf))
        size = int(np.prod(shape))
        layout.append({"name": jax.tree_util.keystr(path), "shape": list(shape), "offset": offset, "size": size})
        offset += size
    return layout


class RealtimeController:
    """An ahead-of-time compiled controller step over flat arrays (see the module docstring).

    ``robot``: the library's model of the arm; then ``meas = [q, qd, force]``
    and the step computes the dynamics itself. Without it, ``n_joints`` is
    required and ``meas`` carries the robot's dynamic quantities.
    ``dtype``: float64 (default) or float32.
    """

    def __init__(self, params: ControllerParams, belief: EnvironmentBelief, config: ControllerConfig,
                 reference: Reference, *, robot=None, n_joints: int | None = None,
                 dt: float = 1e-3, dtype=jnp.float64):
        if robot is None and n_joints is None:
            raise ValidationError("RealtimeController: pass robot= (the library's model) or n_joints= (task mode)")
        if not (np.isfinite(dt) and dt > 0):
            raise ValidationError(f"dt (s): accepted range is > 0, got {dt}")
        self.n = int(robot.n_joints if robot is not None else n_joints)
        check_controller_params(params, self.n)
        check_belief(belief)
        self.config, self.robot, self.dt = config, robot, float(dt)
        self.dtype = jnp.dtype(dtype)
        self.mode = "joint" if robot is not None else "task"
        cast = self._cast
        self._frame = cast(reference.orientation_frame)
        gains_tree = (cast(params), cast(belief), self._frame)
        flat, self._unravel = ravel_pytree(gains_tree)
        self.gains_layout = _leaf_layout(gains_tree)
        self.gains = flat
        self.setpoint = self.pack_setpoint(reference)
        n = self.n
        self._lag = lag_size(config)
        self.state_size = 3 * n + 3 + self._lag + len(CONTACT_FIELDS) + command_buffer(config) * n
        self.meas_size = 2 * n + 3 if self.mode == "joint" else 6 + 6 + 6 * n + 6 + n * n + n + n + 3
        self._applied = n if config.reported_torque else 0     # the reported torque, after the force
        self.meas_size += self._applied
        self.out_size = n + 7
        spec = lambda size: jax.ShapeDtypeStruct((size,), self.dtype)  # noqa: E731
        self._specs = {"gains": spec(flat.size), "state": spec(self.state_size), "setpoint": spec(24),
                       "meas": spec(self.meas_size)}
        self._step_jit = jax.jit(self._flat_step)
        self._init_jit = jax.jit(self._flat_init)
        s = self._specs
        self._step = self._step_jit.lower(s["gains"], s["state"], s["setpoint"], s["meas"]).compile()
        self._init = self._init_jit.lower(s["gains"], s["meas"]).compile()

    # -- packing ----------------------------------------------------------------------------------------------
    def _cast(self, tree):
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, self.dtype), tree)

    def pack_setpoint(self, reference: Reference) -> jax.Array:
        """``setpoint`` ``(24,)`` from a :class:`Reference` (pose, velocity, acceleration and force, each
        ``(6,)``: checked, so that the step never reads a short setpoint)."""
        parts = [_part(f"reference.{k}", getattr(reference, k), (6,))
                 for k in ("pose", "velocity", "acceleration", "force")]
        return jnp.concatenate([jnp.asarray(x, self.dtype) for x in parts])

    def measurement(self, *parts, applied_torque=None) -> np.ndarray:
        """``meas`` from ``(q, qd, force)`` (joint mode) or ``(task_state, force)`` (task mode); each part
        is checked against its own shape (``q`` and ``qd`` ``(n,)``, ``force`` ``(3,)``; the task state's
        fields), so a short ``q`` cannot shift the others into its place. ``applied_torque`` ``(n,)``: the
        torque the robot reports it executes, required with ``ControllerConfig(reported_torque=True)``
        (N m, gravity included) and refused without it."""
        n = self.n
        if self._applied and applied_torque is None:
            raise ValidationError(f"applied_torque: this controller is told the robot reports the torque it "
                                  f"executes (reported_torque=True); pass it, ({n},) N m")
        if not self._applied and applied_torque is not None:
            raise ValidationError("applied_torque: this controller is not told the robot reports its torque "
                                  "(ControllerConfig(reported_torque=False)); leave it out")
        if self.mode == "joint":
            if len(parts) != 3:
                raise ValidationError(f"measurement: expected (q, qd, force), got {len(parts)} parts")
            q, qd, force = parts
            flat = [_part("q", q, (n,)), _part("qd", qd, (n,)), _part("force", force, (3,))]
        else:
            if len(parts) != 2:
                raise ValidationError(f"measurement: expected (task_state, force), got {len(parts)} parts")
            ts, force = parts
            shapes = {"pose": (6,), "velocity": (6,), "jacobian": (6, n), "jdot_qd": (6,), "mass": (n, n),
                      "bias": (n,), "qd": (n,)}
            flat = [_part(f"task_state.{k}", x, shape) for (k, shape), x in zip(shapes.items(), ts[:7])]
            flat.append(_part("force", force, (3,)))
        if self._applied:
            flat.append(_part("applied_torque", applied_torque, (n,)))
        return np.concatenate([np.ravel(x) for x in flat]).astype(self.dtype)

    def _unpack(self, gains, setpoint, meas):
        params, belief, frame = self._unravel(gains)
        ref = Reference(pose=setpoint[0:6], velocity=setpoint[6:12], acceleration=setpoint[12:18],
                        force=setpoint[18:24], orientation_frame=frame)
        n = self.n
        applied = meas[meas.shape[0] - n:] if self._applied else None
        meas = meas[:meas.shape[0] - self._applied]
        if self.mode == "joint":
            ts = task_state(self.robot, meas[:n], meas[n:2 * n], frame)
            force = meas[2 * n:]
        else:
            sizes = (6, 6, 6 * n, 6, n * n, n, n)
            parts, i = [], 0
            for size in sizes:
                parts.append(meas[i:i + size])
                i += size
            pose, vel, jac, jdq, mass, bias, qd = parts
            ts = TaskState(pose, vel, jac.reshape(6, n), jdq, mass.reshape(n, n), bias, qd)
            force = meas[i:]
        return params, belief, ref, ts, force, applied

    def _pack_state(self, s: ControllerState):
        return jnp.concatenate([s.observer.z, s.lag_bound, s.last_force, s.last_tau, s.contact, s.last_tau_ext,
                                jnp.ravel(s.commands)])

    def _unpack_state(self, v) -> ControllerState:
        n, m = self.n, self.n + self._lag
        c = m + 3 + n + len(CONTACT_FIELDS)
        return ControllerState(observer=ObserverState(z=v[:n]), lag_bound=v[n:m], last_force=v[m:m + 3],
                               last_tau=v[m + 3:m + 3 + n], contact=v[m + 3 + n:c], last_tau_ext=v[c:c + n],
                               commands=v[c + n:].reshape(command_buffer(self.config), n))

    def _flat_init(self, gains, meas):
        params, _, _, ts, _, _ = self._unpack(gains, jnp.zeros(24, self.dtype), meas)
        return self._pack_state(controller_init(params, self.config, ts))

    def _flat_step(self, gains, state, setpoint, meas):
        params, belief, ref, ts, force, applied = self._unpack(gains, setpoint, meas)
        new, out = controller_step(params, belief, self.config, self._unpack_state(state), ts, ref, force,
                                   jnp.asarray(self.dt, self.dtype), applied)
        info = jnp.stack([out.status.astype(self.dtype), out.h, out.h_dot, out.violation])
        return jnp.concatenate([out.tau, info, out.force]), self._pack_state(new)

    # -- calls --------------------------------------------------------------------------------------------------
    def init_measurement(self, *parts) -> np.ndarray:
        """``meas`` for :meth:`init`: ``(q, qd)`` (joint mode) or a task state (task mode), no force."""
        applied = np.zeros(self.n) if self._applied else None     # not read by the init
        if self.mode == "joint":
            return self.measurement(parts[0], parts[1], np.zeros(3), applied_torque=applied)
        return self.measurement(parts[0], np.zeros(3), applied_torque=applied)

    def init(self, *parts) -> jax.Array:
        """Initial state from ``(q, qd)`` (joint mode) or a task state (task mode)."""
        gains, _ = self.fixed_inputs()
        return self._init(gains, check_flat("meas", self.init_measurement(*parts), self.meas_size, self.dtype))

    def fixed_inputs(self):
        """``(gains, setpoint)``, checked against the step's layout when they change (:func:`check_flat`:
        someone may assign ``ctrl.gains`` directly)."""
        checked = getattr(self, "_checked", (None, None))
        if checked[0] is not self.gains or checked[1] is not self.setpoint:
            check_flat("gains", self.gains, self._specs["gains"].shape[0], self.dtype)
            check_flat("setpoint", self.setpoint, 24, self.dtype)
            self._checked = (self.gains, self.setpoint)
        return self.gains, self.setpoint

    def check_inputs(self, state, meas):
        """``state`` and ``meas`` checked against the step's layout (:func:`check_flat`)."""
        return (check_flat("state", state, self.state_size, self.dtype),
                check_flat("meas", meas, self.meas_size, self.dtype))

    def __call__(self, state, meas):
        """One sample: ``(out, state)``; ``meas`` from :meth:`measurement` (or built by hand)."""
        state, meas = self.check_inputs(state, meas)
        gains, setpoint = self.fixed_inputs()
        return self._step(gains, state, setpoint, meas)

    def set_gains(self, params: ControllerParams | None = None, belief: EnvironmentBelief | None = None):
        """New gains or belief for the next calls (same shapes; nothing recompiles)."""
        old_p, old_b, frame = self._unravel(self.gains)
        params = old_p if params is None else params
        belief = old_b if belief is None else belief
        check_controller_params(params, self.n)
        check_belief(belief)
        gains = ravel_pytree((self._cast(params), self._cast(belief), frame))[0]
        self.gains = check_flat("gains (params and belief)", gains, self._specs["gains"].shape[0], self.dtype)

    def set_setpoint(self, reference: Reference):
        """A new reference for the next calls (checked: :meth:`pack_setpoint`)."""
        self.setpoint = self.pack_setpoint(reference)

    @staticmethod
    def out_fields(n: int) -> dict:
        """Slices of ``out``: ``{"tau": slice(0, n), "status": n, ...}``."""
        return {"tau": slice(0, n), "status": n, "h": n + 1, "h_dot": n + 2, "violation": n + 3,
                "force": slice(n + 4, n + 7)}

    # -- C ------------------------------------------------------------------------------------------------------
    def _c_functions(self, prefix: str):
        s = self._specs
        step = jax.make_jaxpr(self._flat_step)(s["gains"], s["state"], s["setpoint"], s["meas"])
        init = jax.make_jaxpr(self._flat_init)(s["gains"], s["meas"])
        fns = [(step, f"{prefix}_step", ("gains", "state", "setpoint", "meas"), ("out", "state_out")),
               (init, f"{prefix}_init", ("gains", "meas"), ("state_out",))]
        if self.mode == "joint":   # the model's gravity torque, for an interface that adds its own (Franka's)
            grav = jax.make_jaxpr(self.gravity)(jax.ShapeDtypeStruct((self.n,), self.dtype))
            fns.append((grav, f"{prefix}_gravity", ("q",), ("g",)))
        return fns

    def gravity(self, q) -> jax.Array:
        """The arm model's gravity torque ``G(q)`` ``(n,)`` (joint mode): the controller's torque includes
        it; a torque interface that compensates gravity itself (Franka's FCI: the command is the torque
        *without* gravity) is sent ``tau - G(q)``. In the C export as ``fccbf_gravity(q, g)``."""
        if self.mode != "joint":
            raise ValidationError("gravity: only a joint-mode controller (robot=...) has the arm's model")
        q = jnp.asarray(q, self.dtype)
        return self.robot.bias_forces(q, jnp.zeros_like(q))

    def c_source(self, prefix: str = "fccbf", functions=None) -> str:
        """The step and the init as C99 source, generated from their jaxprs (:mod:`fccbf_jax.jaxc.codegen`).

        ``int fccbf_step(gains, state, setpoint, meas, out, state_out)`` and
        ``int fccbf_init(gains, meas, state_out)``: the same flat arrays as
        :meth:`__call__` and :meth:`init`, in :attr:`dtype`; the gains and the
        setpoint stay inputs (new gains without regenerating).
        """
        from ..jaxc import c_module

        note = (f"fccbf-jax {self.mode}-mode controller: {self.n} joints, dt {self.dt:g} s, "
                f"force source {self.config.force_source}, barrier {self.config.barrier}")
        return c_module(functions or self._c_functions(prefix), header_comment=note)

    def c_header(self, prefix: str = "fccbf", functions=None) -> str:
        """A C/C++ header for :meth:`c_source`: the prototypes, the array sizes and this object's gains and
        setpoint as constant arrays (``<PREFIX>_GAINS``, ``<PREFIX>_SETPOINT``)."""
        from ..jaxc import c_header, c_literal, c_type

        up = prefix.upper()
        ct = c_type(self.dtype)
        arr = lambda name, v: (f"static const {ct} {up}_{name}[{v.size}] = {{"  # noqa: E731
                               + ", ".join(c_literal(x, self.dtype) for x in np.asarray(v)) + "};")
        extra = "\n".join([
            f"#define {up}_N_JOINTS {self.n}", f"#define {up}_GAINS_SIZE {self.gains.size}",
            f"#define {up}_STATE_SIZE {self.state_size}", f"#define {up}_SETPOINT_SIZE 24",
            f"#define {up}_MEAS_SIZE {self.meas_size}", f"#define {up}_OUT_SIZE {self.out_size}",
            f"#define {up}_DT {self.dt!r}",
            *[f"#define {up}_STATUS_{name} {bit}" for name, bit in STATUS_BITS.items()],
            arr("GAINS", self.gains), arr("SETPOINT", self.setpoint)])
        return c_header(functions or self._c_functions(prefix), guard=f"{up}_CONTROLLER_H", extra=extra)

    def compile_c(self, build_dir=None) -> "CStep":
        """The step generated as C, compiled with the system's C compiler, called through ``ctypes``:
        ``(out, state) = c(state, meas)`` like this object, without XLA's runtime (see ``docs/realtime.md``)."""
        from ..jaxc import CFunction

        src = self.c_source()
        return CStep(self, CFunction(src, "fccbf_step", 4, 2, self.dtype, build_dir=build_dir, flags=C_FLAGS),
                     CFunction(src, "fccbf_init", 2, 1, self.dtype, build_dir=build_dir, flags=C_FLAGS))

    # -- export -------------------------------------------------------------------------------------------------
    def export(self, out, force: bool = False) -> Path:
        """Write the step and init as ``jax.export`` artifacts with a JSON and a jax-only loader (``out`` folder)."""
        from jax import export as jexport

        out = check_output_dir(out, force)
        s = self._specs
        step = jexport.export(self._step_jit)(s["gains"], s["state"], s["setpoint"], s["meas"])
        init = jexport.export(self._init_jit)(s["gains"], s["meas"])
        out.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out / "step.jaxexport", bytes(step.serialize()))
        write_bytes_atomic(out / "init.jaxexport", bytes(init.serialize()))
        # the bare StableHLO (portable versioned bytecode, and text to read) for a C++ / PJRT host
        write_bytes_atomic(out / "step.stablehlo.mlirbc", bytes(step.mlir_module_serialized))
        write_text_atomic(out / "step.stablehlo.mlir", step.mlir_module())
        dt_name = self.dtype.name
        n = self.n
        meta = {
            "format": EXPORT_FORMAT,
            "jax_version": jax.__version__,
            "platforms": list(step.platforms),
            "dtype": dt_name,
            "n_joints": n,
            "mode": self.mode,
            "dt": self.dt,
            "config": {k: getattr(self.config, k) for k in self.config.__dataclass_fields__},
            "step": {"inputs": [{"name": k, "shape": [int(s[k].shape[0])], "dtype": dt_name}
                                for k in ("gains", "state", "setpoint", "meas")],
                     "outputs": [{"name": "out", "shape": [self.out_size], "dtype": dt_name,
                                  "fields": {k: ([v.start, v.stop] if isinstance(v, slice) else v)
                                             for k, v in self.out_fields(n).items()}},
                                 {"name": "state", "shape": [self.state_size], "dtype": dt_name}]},
            "init": {"inputs": [{"name": "gains"}, {"name": "meas"}], "outputs": [{"name": "state"}]},
            "meas_layout": (["q", "qd", "force"] if self.mode == "joint" else
                            ["pose", "velocity", "jacobian", "jdot_qd", "mass", "bias", "qd", "force"])
                           + (["applied_torque"] if self._applied else []),
            "setpoint_layout": ["pose", "velocity", "acceleration", "force"],
            "state_layout": ["observer.z", "lag_bound", "last_force", "last_tau", "contact", "last_tau_ext",
                             "commands"],
            "contact_layout": list(CONTACT_FIELDS),
            "gains_layout": self.gains_layout,
            "gains": np.asarray(self.gains, np.float64).tolist(),
            "setpoint": np.asarray(self.setpoint, np.float64).tolist(),
            "status_bits": STATUS_BITS,
        }
        try:   # the same step and init as C (no JAX at all: a C/C++ host compiles them; docs/realtime.md)
            functions = self._c_functions("fccbf")      # traced once for the source and the header
            write_text_atomic(out / "fccbf_controller.c", self.c_source(functions=functions))
            write_text_atomic(out / "fccbf_controller.h", self.c_header(functions=functions))
            meta["c"] = {"source": "fccbf_controller.c", "header": "fccbf_controller.h",
                         "functions": ["fccbf_step(gains, state, setpoint, meas, out, state_out)",
                                       "fccbf_init(gains, meas, state_out)"]
                         + (["fccbf_gravity(q, g)"] if self.mode == "joint" else [])}
        except CodegenError as exc:   # a primitive without a C translation: the JAX artifacts still stand
            meta["c"] = {"error": str(exc)}
        write_text_atomic(out / "controller.json", json.dumps(meta, indent=1))
        shutil.copyfile(Path(__file__).with_name("exported_runtime.py"), out / "fccbf_exported.py")
        return out


class CStep:
    """The generated C step of a :class:`RealtimeController` (:meth:`RealtimeController.compile_c`).

    ``out, state = c(state, meas)`` with NumPy arrays (fresh ones each call);
    the controller's current gains and setpoint are used, so
    ``ctrl.set_gains`` / ``ctrl.set_setpoint`` apply without rebuilding.

    A call copies ``state`` and ``meas`` into buffers of its own whose
    addresses it keeps (asking NumPy for an array's address costs about
    1.4 us here, six of them were most of a call's overhead), so one
    ``CStep`` serves one thread at a time.
    """

    def __init__(self, ctrl: RealtimeController, fn, init_fn):
        self.ctrl, self.fn, self.init_fn = ctrl, fn, init_fn
        self.dtype = np.dtype(ctrl.dtype)
        self._cache = (None, None, None, None, 0, 0)
        self._raw = fn.raw
        self._state_in = np.empty(ctrl.state_size, self.dtype)
        self._meas_in = np.empty(ctrl.meas_size, self.dtype)
        self._out = np.empty(ctrl.out_size, self.dtype)
        self._state_out = np.empty(ctrl.state_size, self.dtype)
        self._addr = tuple(a.ctypes.data for a in (self._state_in, self._meas_in, self._out, self._state_out))

    def _fixed(self):
        g, sp, g_np, sp_np, g_addr, sp_addr = self._cache
        if g is not self.ctrl.gains or sp is not self.ctrl.setpoint:   # new arrays: checked before C reads them
            g_np, sp_np = (np.ascontiguousarray(x) for x in self.ctrl.fixed_inputs())
            g_addr, sp_addr = g_np.ctypes.data, sp_np.ctypes.data
            self._cache = (self.ctrl.gains, self.ctrl.setpoint, g_np, sp_np, g_addr, sp_addr)
        return g_np, sp_np, g_addr, sp_addr

    def measurement(self, *parts, applied_torque=None) -> np.ndarray:
        """``meas`` as :meth:`RealtimeController.measurement`."""
        return np.ascontiguousarray(self.ctrl.measurement(*parts, applied_torque=applied_torque), self.dtype)

    def init(self, *parts):
        """Initial state from ``(q, qd)`` (joint mode) or a task state (task mode), by the C init."""
        g, _, _, _ = self._fixed()
        meas = np.ascontiguousarray(check_flat("meas", self.ctrl.init_measurement(*parts), self.ctrl.meas_size,
                                               self.dtype))
        state = np.empty(self.ctrl.state_size, self.dtype)
        self.init_fn(g, meas, state)
        return state

    def __call__(self, state, meas):
        _, _, g_addr, sp_addr = self._fixed()
        state, meas = self.ctrl.check_inputs(state, meas)
        self._state_in[:] = state
        self._meas_in[:] = meas
        s_addr, m_addr, o_addr, n_addr = self._addr
        self._raw(g_addr, s_addr, sp_addr, m_addr, o_addr, n_addr)
        return self._out.copy(), self._state_out.copy()


def load_exported(folder):
    """The ``ExportedController`` of an export folder, through the folder's own ``fccbf_exported.py``
    (what a process without fccbf-jax runs)."""
    import importlib.util

    folder = Path(folder)
    spec = importlib.util.spec_from_file_location(f"fccbf_exported_{abs(hash(str(folder)))}",
                                                  folder / "fccbf_exported.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.ExportedController(folder)


def latency_stats(us) -> dict:
    """Median, p99, p99.9 and max of a sample of latencies (microseconds)."""
    us = np.asarray(us, np.float64)
    return {"n": int(us.size), "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "p999_us": float(np.percentile(us, 99.9)), "max_us": float(np.max(us))}


def paced_loop(work, *, ticks: int, period: float = 1e-3, spin: float = 3e-4, samples: bool = False) -> dict:
    """Call ``work(k)`` at tick ``k`` of a wall-clock clock of ``period`` seconds, for ``ticks`` ticks.

    Tick ``k`` is due at ``t0 + k period``: the loop sleeps until ``spin``
    seconds before it and busy-waits the rest (``time.sleep`` alone wakes up
    50-100 us late on Linux). A call is a *missed deadline* when it ends after
    the next tick is due; the loop then goes on at the next tick still ahead,
    so ``work`` sees ``k`` jump (a simulated plant should advance over the
    skipped ticks with the held torque; ``skipped`` counts them). Returns the
    counts, the wake-up jitter (start minus due time) and the work time (us);
    with ``samples`` also every call's (``jitter_us``, ``work_us`` arrays).
    A missed deadline whose call started more than half a period late is
    also counted in ``late_wakeups`` (the loop was not running: the OS or the
    hypervisor), the others in ``overruns`` (the call itself ran past).
    """
    jitter, busy = [], []
    missed = skipped = late = 0
    clock = time.perf_counter
    t0 = clock() + 10 * period
    k = 0
    while k < ticks:
        due = t0 + k * period
        rest = due - clock()
        if rest > spin:
            time.sleep(rest - spin)
        while clock() < due:
            pass
        start = clock()
        work(k)
        end = clock()
        jitter.append((start - due) * 1e6)
        busy.append((end - start) * 1e6)
        k += 1
        if end > t0 + k * period:
            missed += 1
            late += start - due > 0.5 * period
            behind = min(int((end - (t0 + k * period)) // period) + 1, ticks - k)
            skipped += behind
            k += behind
    out = {"ticks": ticks, "calls": len(busy), "period_us": period * 1e6, "missed": missed, "skipped": skipped,
           "late_wakeups": late, "overruns": missed - late, "jitter": latency_stats(jitter),
           "work": latency_stats(busy)}
    if samples:
        out["jitter_us"], out["work_us"] = np.asarray(jitter), np.asarray(busy)
    return out
