"""Run an exported fccbf-jax controller with only ``jax`` installed.

This file is copied beside the artifacts by ``RealtimeController.export`` (as
``fccbf_exported.py``) and imports nothing from fccbf-jax::

    import fccbf_exported
    ctrl = fccbf_exported.ExportedController("my_export")   # folder with controller.json
    state = ctrl.init(np.concatenate([q, qd, np.zeros(3)]))  # joint mode: meas = [q, qd, force]
    out, state = ctrl.step(state, np.concatenate([q, qd, force]))
    tau = out[:ctrl.n_joints]

Gains and setpoint start at the exported values; replace them with arrays of
the same shape (``ctrl.gains = ...``, ``ctrl.setpoint = ...``; the layouts
are in ``controller.json``). The step is compiled once, on the first call,
for this process's CPU.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
from jax import export

FORMAT = "fccbf-jax-exported-controller/1"


class ExportedController:
    def __init__(self, folder):
        folder = Path(folder)
        self.meta = json.loads((folder / "controller.json").read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{folder}: not an exported fccbf-jax controller (format {self.meta.get('format')!r})")
        if self.meta["dtype"] == "float64":
            jax.config.update("jax_enable_x64", True)
        self.dtype = np.dtype(self.meta["dtype"])
        self.n_joints = int(self.meta["n_joints"])
        self._step_exp = export.deserialize(bytearray((folder / "step.jaxexport").read_bytes()))
        self._init_exp = export.deserialize(bytearray((folder / "init.jaxexport").read_bytes()))
        self.gains = jax.numpy.asarray(np.asarray(self.meta["gains"], self.dtype))
        self.setpoint = jax.numpy.asarray(np.asarray(self.meta["setpoint"], self.dtype))
        # compile once for fixed shapes: later calls go straight to the executable
        spec = lambda name: jax.ShapeDtypeStruct(  # noqa: E731
            tuple(next(i["shape"] for i in self.meta["step"]["inputs"] if i["name"] == name)), self.dtype)
        self._step = jax.jit(self._step_exp.call).lower(spec("gains"), spec("state"), spec("setpoint"),
                                                       spec("meas")).compile()
        self._init = jax.jit(self._init_exp.call).lower(spec("gains"), spec("meas")).compile()

        self._sizes = {i["name"]: int(i["shape"][0]) for i in self.meta["step"]["inputs"]}

    def _check(self, name, a):
        """``a`` as input ``name``: exactly the shape and dtype of ``controller.json`` (never converted:
        a float64 array for a float32 step, or a short one, is refused)."""
        arr = a if isinstance(a, (np.ndarray, jax.Array)) else np.asarray(a)
        size = self._sizes[name]
        if tuple(arr.shape) != (size,):
            raise ValueError(f"{name}: expected a flat array of shape ({size},), got shape {tuple(arr.shape)}")
        if arr.dtype != self.dtype:
            raise ValueError(f"{name}: expected dtype {self.dtype.name} (the exported controller's), got "
                             f"{arr.dtype}")
        return arr

    def init(self, meas):
        return self._init(self._check("gains", self.gains), self._check("meas", meas))

    def step(self, state, meas):
        """``(out, state)``: ``out = [tau (n), status, h, h_dot, violation, force (3)]``."""
        return self._step(self._check("gains", self.gains), self._check("state", state),
                          self._check("setpoint", self.setpoint), self._check("meas", meas))
