"""Controller gains as JSON: what ``fccbf-tune`` writes and ``fccbf-jax
montecarlo --params`` reads.

The file holds the gains (impedance, barrier, observer), the controller
configuration (which barrier included) and the scenario name; the
controller's belief about the environment is not stored (it belongs to each
contact condition, :mod:`fccbf_jax.belief`)::

    {"format": "fccbf-jax/params", "version": 1, "scenario": "experiment",
     "controller": {"safety_filter": true, "force_source": "observer", "metric": "task",
                    "barrier": "robust", ...},
     "params": {"impedance": {"mass": [...6], "damping": [...6], "stiffness": [...6]},
                "barrier": {"a": 237.0, "b": 85.0, "force_max": 10.0, "smoothing": 0.0,
                            "force_margin": 0.0},
                "observer": {"gain": [...n]}},
     ...}  # any other keys (history, initial gains) are kept by writers, ignored here
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .controller import ControllerConfig, ControllerParams
from .fccbf import BarrierParams
from .impedance import ImpedanceGains
from .ndob import ObserverParams
from .validation import ValidationError, check_cbf_coefficients

__all__ = ["FORMAT", "params_to_dict", "params_from_dict", "config_to_dict", "config_from_dict", "load_params"]

FORMAT = "fccbf-jax/params"
BARRIER_KEYS = ("a", "b", "force_max", "smoothing", "force_margin")


def params_to_dict(params: ControllerParams) -> dict:
    f = lambda x: np.asarray(x, dtype=float).tolist()  # noqa: E731
    return {
        "impedance": {k: f(getattr(params.impedance, k)) for k in ("mass", "damping", "stiffness")},
        "barrier": {k: float(getattr(params.barrier, k)) for k in BARRIER_KEYS},
        "observer": {"gain": f(params.observer.gain)},
    }


def params_from_dict(d: dict, dtype=None) -> ControllerParams:
    """Inverse of :func:`params_to_dict` (files without ``force_margin`` get 0)."""
    dtype = dtype or jnp.result_type(float)
    try:
        imp, bar, obs = d["impedance"], d["barrier"], d["observer"]
        a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        params = ControllerParams(
            impedance=ImpedanceGains(mass=a(imp["mass"]), damping=a(imp["damping"]), stiffness=a(imp["stiffness"])),
            barrier=BarrierParams(a=a(bar["a"]), b=a(bar["b"]), force_max=a(bar["force_max"]),
                                  smoothing=a(bar.get("smoothing", 0.0)),
                                  force_margin=a(bar.get("force_margin", 0.0))),
            observer=ObserverParams(gain=a(obs["gain"])),
        )
    except (KeyError, TypeError) as exc:
        raise ValidationError(f"params: missing or malformed entry {exc}; expected the layout of params_to_dict") from exc
    check_cbf_coefficients(params.barrier.a, params.barrier.b)
    return params


def config_to_dict(config: ControllerConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(d: dict) -> ControllerConfig:
    fields = {f.name for f in dataclasses.fields(ControllerConfig)}
    unknown = set(d) - fields
    if unknown:
        raise ValidationError(f"controller: unknown entries {sorted(unknown)}; accepted are {sorted(fields)}")
    try:
        return ControllerConfig(**d)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"controller: {exc}") from None


def load_params(path, dtype=None):
    """Read a params file: ``(params, config, document)``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValidationError(f"--params {path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValidationError(f"--params {path}: not valid JSON ({exc})") from None
    if doc.get("format") != FORMAT:
        raise ValidationError(f"--params {path}: not a fccbf-jax params file (format {doc.get('format')!r}, expected {FORMAT!r})")
    return params_from_dict(doc["params"], dtype), config_from_dict(doc["controller"]), doc
