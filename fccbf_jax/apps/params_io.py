"""Controller gains as JSON: what ``fccbf-tune`` writes and ``fccbf-jax
montecarlo --params`` reads.

The file holds the gains (impedance, barrier, observer), the controller
configuration (which barrier included) and the scenario name; the
controller's belief about the environment is not stored (it belongs to each
contact condition, :mod:`fccbf_jax.control.belief`)::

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

from ..control.controller import ControllerConfig, ControllerParams
from ..control.fccbf import BarrierParams
from ..control.impedance import ImpedanceGains, NullSpaceGains
from ..control.ndob import ObserverParams
from ..validation import ValidationError, check_controller_params
from .scenarios import SCENARIOS

__all__ = ["FORMAT", "params_to_dict", "params_from_dict", "config_to_dict", "config_from_dict", "load_params"]

FORMAT = "fccbf-jax/params"
BARRIER_KEYS = ("a", "b", "force_max", "smoothing", "force_margin")


def params_to_dict(params: ControllerParams) -> dict:
    f = lambda x: np.asarray(x, dtype=float).tolist()  # noqa: E731
    return {
        "impedance": {k: f(getattr(params.impedance, k)) for k in ("mass", "damping", "stiffness")},
        "barrier": {k: float(getattr(params.barrier, k)) for k in BARRIER_KEYS},
        "observer": {"gain": f(params.observer.gain)},
        **({} if params.nullspace is None else
           {"nullspace": {k: f(getattr(params.nullspace, k)) for k in ("stiffness", "damping", "posture")}}),
    }


def _section(d, name, where):
    if not isinstance(d, dict) or name not in d or not isinstance(d[name], dict):
        raise ValidationError(f"{where}: missing or malformed section {name!r} (an object), expected the layout of "
                              "params_to_dict")
    return d[name]


def _entry(section: dict, group: str, key: str, dtype, default=None):
    if key not in section:
        if default is None:
            raise ValidationError(f"params.{group}.{key}: missing")
        return jnp.asarray(default, dtype)
    value = section[key]
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValidationError(f"params.{group}.{key}: expected numbers, got {value!r}") from None
    return jnp.asarray(arr, dtype)


def params_from_dict(d: dict, dtype=None) -> ControllerParams:
    """Inverse of :func:`params_to_dict` (files without ``force_margin`` get 0).

    Every entry is checked: a missing section or value, a non-number, a
    non-positive gain or complex CBF roots raise :class:`ValidationError`
    naming the entry."""
    dtype = dtype or jnp.result_type(float)
    imp, bar, obs = (_section(d, name, "params") for name in ("impedance", "barrier", "observer"))
    e = lambda sec, group, key, default=None: _entry(sec, group, key, dtype, default)  # noqa: E731
    params = ControllerParams(
        impedance=ImpedanceGains(**{k: e(imp, "impedance", k) for k in ("mass", "damping", "stiffness")}),
        barrier=BarrierParams(a=e(bar, "barrier", "a"), b=e(bar, "barrier", "b"),
                              force_max=e(bar, "barrier", "force_max"),
                              smoothing=e(bar, "barrier", "smoothing", 0.0),
                              force_margin=e(bar, "barrier", "force_margin", 0.0)),
        observer=ObserverParams(gain=e(obs, "observer", "gain")),
    )
    if "nullspace" in d:  # a redundant arm's posture gains
        ns = _section(d, "nullspace", "params")
        params = params.replace(nullspace=NullSpaceGains(**{k: e(ns, "nullspace", k)
                                                            for k in ("stiffness", "damping", "posture")}))
    check_controller_params(params, int(np.size(params.observer.gain)))
    return params


def config_to_dict(config: ControllerConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(d: dict) -> ControllerConfig:
    if not isinstance(d, dict):
        raise ValidationError(f"controller: expected an object of ControllerConfig's fields, got {d!r}")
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
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValidationError(f"--params {path}: not a fccbf-jax params file (format {got!r}, expected {FORMAT!r})")
    if doc.get("scenario", "experiment") not in SCENARIOS:
        raise ValidationError(f"--params {path}: scenario: accepted values are {SCENARIOS}, got {doc['scenario']!r}")
    params = params_from_dict(_section(doc, "params", f"--params {path}"), dtype)
    config = config_from_dict(_section(doc, "controller", f"--params {path}"))
    return params, config, doc
