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
from ..scenarios import SCENARIOS

__all__ = ["FORMAT", "VERSION", "params_to_dict", "params_from_dict", "config_to_dict", "config_from_dict", "load_params"]

FORMAT = "fccbf-jax/params"
#: the params files' layout version this release reads and writes
VERSION = 1
BARRIER_KEYS = ("a", "b", "force_max", "smoothing", "force_margin", "contact_force")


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
    return jnp.asarray(_strict_numbers(section[key], f"params.{group}.{key}"), dtype)


def _strict_numbers(value, where: str) -> np.ndarray:
    """A JSON number or a (nested) list of them, as float64: a string (``"300"``), a boolean, ``null`` or a
    number too large for a float (an integer of 400 digits) is a ValidationError naming ``where``."""
    def ok(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    flat, stack = [], [value]
    while stack:
        v = stack.pop()
        if isinstance(v, list):
            stack.extend(v)
        elif ok(v):
            flat.append(v)
        else:
            raise ValidationError(f"{where}: expected numbers (JSON numbers, not strings or booleans), got {value!r}"
                                  [:300])
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ValidationError(f"{where}: expected finite numbers of one shape, got {str(value)[:200]}") from None
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{where}: expected finite numbers, got {str(value)[:200]}")
    return arr


def params_from_dict(d: dict, dtype=None) -> ControllerParams:
    """Inverse of :func:`params_to_dict` (files without ``force_margin`` or ``contact_force`` get 0).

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
                              force_margin=e(bar, "barrier", "force_margin", 0.0),
                              contact_force=e(bar, "barrier", "contact_force", 0.0)),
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
    fields = {f.name: f.type for f in dataclasses.fields(ControllerConfig)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValidationError(f"controller: unknown entries {sorted(unknown)}; accepted are {sorted(fields)}")
    for k, v in d.items():   # JSON types, strictly: a flag is true/false, a number a number, a choice a string
        t = str(fields[k])
        if t == "bool" and not isinstance(v, bool):
            raise ValidationError(f"controller.{k}: expected true or false, got {v!r}")
        if t in ("float", "int") and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValidationError(f"controller.{k}: expected a number, got {v!r}")
        if t.startswith("Literal") and not isinstance(v, str):
            raise ValidationError(f"controller.{k}: expected a string, got {v!r}")
    try:
        return ControllerConfig(**d)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"controller: {exc}") from None


def load_params(path, dtype=None):
    """Read a params file: ``(params, config, document)``."""
    if str(path).strip() == "":
        raise ValidationError("--params: empty path; name a params file (as written by fccbf-tune)")
    path = Path(path)
    try:
        if path.is_dir():
            raise ValidationError(f"--params {path}: is a folder, not a params file")
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValidationError(f"--params {path}: no such file") from None
    except UnicodeDecodeError:
        raise ValidationError(f"--params {path}: not a text file (not UTF-8 JSON)") from None
    except (json.JSONDecodeError, ValueError) as exc:   # ValueError: an integer too long to parse
        raise ValidationError(f"--params {path}: not valid JSON ({str(exc)[:200]})") from None
    except RecursionError:
        raise ValidationError(f"--params {path}: not a params file (JSON nested too deeply)") from None
    except OSError as exc:          # a symbolic link loop, no permission
        raise ValidationError(f"--params {path}: cannot be read ({exc.strerror})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValidationError(f"--params {path}: not a fccbf-jax params file (format {got!r}, expected {FORMAT!r})")
    version = doc.get("version", VERSION)
    if isinstance(version, bool) or version != VERSION:
        raise ValidationError(f"--params {path}: version {version!r} is not one this fccbf-jax reads (it reads "
                              f"version {VERSION}); was it written by a newer release?")
    if not isinstance(doc.get("robot", "puma560"), str):
        raise ValidationError(f"--params {path}: robot: expected a name, got {doc['robot']!r}")
    if doc.get("scenario", "experiment") not in SCENARIOS:
        raise ValidationError(f"--params {path}: scenario: accepted values are {SCENARIOS}, got {doc['scenario']!r}")
    params = params_from_dict(_section(doc, "params", f"--params {path}"), dtype)
    config = config_from_dict(_section(doc, "controller", f"--params {path}"))
    return params, config, doc
