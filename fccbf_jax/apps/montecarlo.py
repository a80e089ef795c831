"""Batched Monte Carlo over contact conditions (``fccbf-jax montecarlo``).

Draws held-out surfaces (stiffness, optionally position error and contact
law) and what the controller believes about them (:class:`Conditions`), rolls
every candidate out on the *same* draws in one compiled vmapped call per
chunk, and reports per candidate: divergent runs, peak force mean / 95th
percentile / max, the probability of exceeding ``F_max`` (and ``1.02 F_max``),
the CVaR of the overshoot ``peak - F_max``, and the force-tracking error
(integrated ``|F - F_d|`` from first contact, :func:`~fccbf_jax.sim.metrics.rollout_measures`).

Belief modes (:data:`BELIEF_MODES`), what the controller is told:

* ``"exact"``: each run's true stiffness (and surface position: offsets are
  then zero) -- the best case, not what a robot meets;
* ``"mismatch"``: the true stiffness times ``1 + U(-m, m)``;
* ``"fixed"``: one stiffness for every surface (``model_stiffness``) -- the
  case a robot meets.

Whatever the mode, the robust barrier is given only the interval
``belief_interval`` and the offset bound ``belief_offset``. Sensor noise
(``noise_std``, N per axis and sample) and bias (``bias``, N: each run's
constant bias is ``U(-bias, bias)`` per axis) are drawn per chunk from
per-run keys, so memory stays bounded and the draws do not depend on the
chunk size.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..environment import CONTACT_LAWS
from ..files import save_figure_atomic
from ..sim.batch import (
    MAX_STIFFNESS,
    REFERENCE_MODES,
    StiffnessDistribution,
    batch_measures,
    batch_measures_on_the_fly,
    batch_rollout,
    contact_batch,
    mismatched_stiffness,
)
from ..sim.engine import ENGINES
from ..sim.sharding import batch_mesh, padded_size, shard_batch
from ..validation import ValidationError, check_integer, check_number

__all__ = ["BELIEF_MODES", "MonteCarloSpec", "spec_from_draws", "Conditions", "check_draws", "draw_conditions",
           "evaluate", "statistics", "monte_carlo", "format_table", "plot_monte_carlo", "MAX_RUNS", "ENGINES",
           "resolve_engine", "rate_upper_bound", "runs_for_rate", "violation_by_stiffness", "plot_safety",
           "progress_line", "replay"]

TRACE_EVERY = 10  # keep every 10th force sample of the traced runs (10 ms at 1 kHz)
BELIEF_MODES = ("fixed", "mismatch", "exact")
#: the most runs one Monte Carlo takes (its per-run records are kept in memory)
MAX_RUNS = 10_000_000


class Conditions(NamedTuple):
    """Held-out draws. ``plant_stiffness``, ``model_stiffness``,
    ``surface_offset`` (m, true surface deeper than believed if > 0): ``(n,)``;
    ``bias``: ``(n, 3)`` sensor bias (N); ``noise_key``, ``noise_std``: the
    sensor noise, drawn per run from ``fold_in(noise_key, run)``; and the
    settings that shape the batch."""

    plant_stiffness: jax.Array
    model_stiffness: jax.Array
    surface_offset: jax.Array
    bias: jax.Array
    noise_key: jax.Array
    noise_std: float
    belief_interval: tuple
    belief_offset: float
    law: str
    law_exponent: float
    reference: str
    reference_depth: float | None
    tilt: jax.Array | None = None        # (n,) rad, the true normal's tilt
    tilt_azimuth: jax.Array | None = None  # (n,) rad, about which in-plane axis
    slope: float = 0.0                   # rad
    slide_speed: float = 0.0             # m/s along the believed plane's first axis

    @property
    def n(self) -> int:
        return int(self.plant_stiffness.shape[0])


#: The Monte Carlo's engines (``--engine``; :data:`fccbf_jax.sim.engine.ENGINES`): ``fused`` runs each chunk
#: as one generated C loop (:func:`fccbf_jax.sim.batch.batch_rollout` with ``engine="fused"``), ``vmap`` as
#: ``jax.vmap`` of the XLA loop, ``auto`` picks the fused loop where it runs (a CPU with a C compiler) and
#: says why where not.

_CHUNK_FNS: dict = {}
#: runs per compiled call by engine (``--chunk``'s default)
DEFAULT_CHUNK = {"fused": 1024, "vmap": 256, "cuda": 32768}


def resolve_engine(engine: str = "auto", loop=None, noisy: bool = False, what: str = "--engine") -> tuple:
    """``(engine, reason)``: the engine a Monte Carlo runs with here, and why. ``fused`` is one generated
    loop per chunk: on a CPU with a C compiler the C loop (every run's trajectory, then its measures), on
    a CUDA GPU with nvcc one CUDA kernel that sums each run's measures on the fly
    (:func:`~fccbf_jax.sim.batch.batch_measures_on_the_fly`; it takes no per-sample input, so not with
    ``noisy``, sensor noise or bias). ``auto`` falls back to ``vmap`` with the reason where the fused
    loop cannot run: no compiler, or a robot's loop ``loop`` other than the ideal one."""
    from ..sim.engine import choose_engine

    gpu_why = None
    if engine in ENGINES and engine != "vmap" and (loop is None or loop.is_ideal) and jax.default_backend() != "cpu":
        from ..jaxc import default_backend

        if default_backend() != "cuda":
            gpu_why = (f"JAX's backend here is {jax.default_backend()}, and the fused loop's CUDA kernel needs a "
                       "CUDA GPU and nvcc (not found)")
        elif noisy:
            gpu_why = ("the fused CUDA kernel takes no per-sample input, so no sensor noise or bias (this run has "
                       "them); jax.vmap runs on the GPU")
        else:
            return "fused", "a CUDA GPU with nvcc: each chunk runs as one generated CUDA kernel, its measures summed " \
                            "on the fly"
    name, why = choose_engine(engine, loop=loop, what=what, unavailable=gpu_why)   # the API's switch decides the rest
    return name, ("a C compiler is found: each chunk runs as one generated C loop" if name == "fused" else why)


def _chunk_fn(robot, config, steps, n_traces, noisy, engine, dt, loop=None):
    """The jitted chunk evaluation of one robot model, controller and horizon (cached: one compile per
    configuration). The robot is closed over, so the fused loop sees it as the constant it is."""
    key = (id(robot), config, steps, n_traces, noisy, engine, float(dt), loop)
    hit = _CHUNK_FNS.get(key)
    if hit is not None and hit[0] is robot:
        return hit[1]
    from ..sim.metrics import MEASURE_FIELDS

    fields = tuple(dict.fromkeys(MEASURE_FIELDS + ("force_normal",)))

    def chunk(params, batch, q0, qd0, runs, noise_key, noise_std, bias, loop_seeds):
        noise = _run_noise(noise_key, runs, noise_std, bias, steps, q0.dtype) if noisy else None
        if engine == "fused" and jax.default_backend() != "cpu":    # the CUDA kernel: no trajectory kept
            if noisy or (loop is not None and not loop.is_ideal):
                raise ValidationError("engine 'fused' on a GPU: the CUDA kernel takes no sensor noise or bias and "
                                      "runs the ideal loop only (resolve_engine says so); use engine='vmap'")
            meas = batch_measures_on_the_fly(robot, params, batch, q0, qd0, config=config, steps=steps, dt=dt)
            few = jax.tree_util.tree_map(lambda x: x[:n_traces], batch)
            traj = batch_rollout(robot, params, few, q0, qd0, config=config, steps=steps, dt=dt,
                                 fields=("force_normal",), engine="vmap")
            return meas, traj.force_normal[:, ::TRACE_EVERY]
        traj = batch_rollout(robot, params, batch, q0, qd0, config=config, steps=steps, force_noise=noise, dt=dt,
                             fused=engine == "fused", fields=fields, loop=loop, loop_seeds=loop_seeds)
        meas = batch_measures(traj, batch, params.barrier.force_max, dt)
        return meas, traj.force_normal[:n_traces, ::TRACE_EVERY]

    fn = jax.jit(chunk)
    _CHUNK_FNS[key] = (robot, fn)
    return fn


def _noisy(cond) -> bool:
    """Whether the draws put sensor noise or a bias on the force reading."""
    return cond.noise_std > 0 or bool(np.any(np.asarray(cond.bias) != 0))


def _loop_seeds(idx, loop_seed):
    """The robot loop's seeds of runs ``idx``: each run's lost commands are its own draws, whatever the chunk."""
    return jnp.asarray(idx, jnp.int32) + jnp.int32(loop_seed % 2**30)


def _run_noise(noise_key, runs, noise_std, bias, steps: int, dtype):
    """Each run's sensor noise and bias, ``(len(runs), steps, 3)``: run ``i``'s white noise is drawn from
    ``fold_in(noise_key, i)``, so it is the same whatever the chunk (and in :func:`replay`)."""
    white = jax.vmap(lambda i: jax.random.normal(jax.random.fold_in(noise_key, i), (steps, 3), dtype))(runs)
    return noise_std * white + bias[:, None, :]


def _candidate(cand):
    """A candidate of :func:`monte_carlo` (``(params, config)`` or ``(params, config, exact)``) as
    ``(params, config, exact)``."""
    return cand[0], cand[1], bool(cand[2]) if len(cand) > 2 else False


def replay(scenario, candidates: dict, spec, index: int) -> dict:
    """Run ``index`` of the Monte Carlo of ``spec`` rolled out whole, for every candidate of
    :func:`monte_carlo` (``name -> (params, config[, exact])``): the same surface, belief, sensor noise
    and lost commands as that run had there, through the ``jax.vmap`` loop: its peak force is a ``jax.vmap``
    Monte Carlo's to the last bit, and a fused C one's to rounding (3.4e-14 relative on the sec. VI sensor
    run tried, noise 0.1 N). Returns ``name -> Trajectory`` (NumPy arrays, every field).

    For looking at one run (the worst, a clipped one) after a Monte Carlo: ``fccbf-jax montecarlo --from
    montecarlo.json --replay I``."""
    check_integer("index (--replay)", index, low=0, high=spec.n - 1)
    steps = int(spec.steps or scenario.steps)
    cond = draw_conditions(spec, dtype=scenario.q0.dtype)
    idx = np.array([int(index)])
    noisy = _noisy(cond)
    runs = jnp.asarray(idx)
    seeds = _loop_seeds(idx, spec.seed)     # what evaluate gives these runs (monte_carlo passes spec.seed)
    out = {}
    for name, cand in candidates.items():
        params, config, exact = _candidate(cand)
        batch = _batch_of(scenario, cond, idx, exact)

        def one(params, batch, bias, config=config):
            noise = (_run_noise(cond.noise_key, runs, cond.noise_std, bias, steps, scenario.q0.dtype)
                     if noisy else None)
            return batch_rollout(scenario.robot, params, batch, scenario.q0, scenario.qd0, config=config, steps=steps,
                                 force_noise=noise, dt=scenario.dt, engine="vmap", loop=spec.loop, loop_seeds=seeds)

        traj = jax.jit(one)(params, batch, cond.bias[idx])
        out[name] = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], traj)
    return out


def _finite_number(name, x, low=None, low_inclusive=True, high=None):
    x = float(x)
    ok = np.isfinite(x) and (low is None or (x >= low if low_inclusive else x > low)) and (high is None or x < high)
    if not ok:
        lo = "" if low is None else (f">= {low}" if low_inclusive else f"> {low}")
        hi = "" if high is None else f"< {high}"
        raise ValidationError(f"{name}: accepted range is {' and '.join(r for r in (lo, hi) if r) or 'finite'}, got {x}")


@dataclasses.dataclass(frozen=True)
class MonteCarloSpec:
    """Everything that defines a Monte Carlo's draws and what the controller is told, validated once.

    Built from the command's options (``fccbf-jax montecarlo``, the tuner's held-out check) or by a Python
    user, saved whole in ``montecarlo.json`` (:meth:`to_dict`) and read back (:meth:`from_dict`,
    ``--from``). Field names are the command's options (``--k-low`` is ``k_low``); a bad value is a
    :class:`ValidationError` that names the option and its accepted range.

    *The world* (what the held-out surfaces are): ``k_low``..``k_high`` N/m drawn ``k_dist``, contact law
    ``contact``, true surface position error ``N(0, surface_offset_std)`` m, true normal tilted by
    ``N(0, tilt_std)`` degrees about a random in-plane axis, a ``slope`` of that many degrees rising along
    a reference that slides at ``slide_speed`` m/s, sensor noise ``noise`` N std and bias ``U(-bias, bias)``.

    *The belief* (what the controller is told): ``belief`` ``"fixed"`` (one stiffness, ``model_stiffness``,
    default the range's geometric mean, for every surface: the case a robot meets), ``"mismatch"`` (the
    truth off by up to ``mismatch``) or ``"exact"`` (each surface's truth: a best case); and for the robust
    barrier the interval ``belief_k_low``..``belief_k_high`` (default the world's range), the offset bound
    ``belief_surface_offset`` (default 3 x ``surface_offset_std``) and the law's exponent bound
    ``law_exponent`` (default 1 for the spring, 1.5 otherwise). The controller never learns the tilt, the
    slope or an offset.
    """

    n: int = 256
    seed: int = 12345
    steps: int | None = None
    k_low: float = 100.0
    k_high: float = 2000.0
    k_dist: str = "log-uniform"
    contact: str = "spring"
    surface_offset_std: float = 0.0
    tilt_std: float = 0.0
    slope: float = 0.0
    slide_speed: float = 0.0
    noise: float = 0.0
    bias: float = 0.0
    belief: str = "fixed"
    model_stiffness: float | None = None
    mismatch: float = 0.0
    belief_k_low: float | None = None
    belief_k_high: float | None = None
    belief_surface_offset: float | None = None
    law_exponent: float | None = None
    reference: str = "per_stiffness"
    reference_depth: float | None = None
    loop: Any = None       # the robot's loop (fccbf_jax.sim.loop.LoopSpec; None: the ideal loop)

    def __post_init__(self):
        check_integer("--n (runs)", self.n, 1, MAX_RUNS)
        check_integer("--seed", self.seed, 0, 2**32 - 1)
        if self.steps is not None:
            check_integer("--steps", self.steps, 1, 10**7)
        StiffnessDistribution(self.k_low, self.k_high, self.k_dist)     # its own message names --k-low/--k-high
        if self.contact not in CONTACT_LAWS:
            raise ValidationError(f"--contact: accepted values are {tuple(CONTACT_LAWS)}, got {self.contact!r}")
        check_number("--surface-offset-std (m)", self.surface_offset_std, 0.0, 1.0)
        check_number("--tilt-std (deg)", self.tilt_std, 0.0, 30.0)
        check_number("--slope (deg)", self.slope, -30.0, 30.0)
        check_number("--slide-speed (m/s)", self.slide_speed, 0.0, 1.0)
        check_number("--noise (N)", self.noise, 0.0, 1e6)
        check_number("--bias (N)", self.bias, 0.0, 1e6)
        if self.belief not in BELIEF_MODES:
            raise ValidationError(f"--belief: accepted values are {BELIEF_MODES}, got {self.belief!r}")
        if self.model_stiffness is not None:
            if self.mismatch > 0:
                raise ValidationError("--model-stiffness and --mismatch: give one belief mode, not both")
            if self.belief != "fixed":
                raise ValidationError(f"--model-stiffness: only the fixed belief uses it (this run's is {self.belief})")
            check_number("--model-stiffness (N/m)", self.model_stiffness, 0.0, MAX_STIFFNESS, strict=True)
        check_number("--mismatch (relative)", self.mismatch, 0.0, 0.999)
        if (self.belief == "mismatch") != (self.mismatch > 0):
            raise ValidationError("--mismatch: give it (0 < m < 1) exactly with --belief mismatch")
        for flag, x in (("--belief-k-low (N/m)", self.belief_k_low), ("--belief-k-high (N/m)", self.belief_k_high)):
            if x is not None:
                check_number(flag, x, 0.0, MAX_STIFFNESS, strict=True)
        lo, hi = self.belief_interval
        if lo > hi:
            raise ValidationError(f"--belief-k-low/--belief-k-high: accepted is 0 < low <= high, got low={lo:g} > "
                                  f"high={hi:g}")
        if self.belief_surface_offset is not None:
            check_number("--belief-surface-offset (m)", self.belief_surface_offset, 0.0, 3.0)
        if self.law_exponent is not None:
            check_number("--law-exponent (p_max)", self.law_exponent, 1.0, 10.0)
        if self.reference not in REFERENCE_MODES:
            raise ValidationError(f"--reference: accepted values are {REFERENCE_MODES}, got {self.reference!r}")
        if (self.reference == "depth") != (self.reference_depth is not None):
            raise ValidationError("--reference-depth: give it (m, > 0) exactly with --reference depth")
        if self.reference_depth is not None:
            check_number("--reference-depth (m)", self.reference_depth, 0.0, 1.0, strict=True)
        from ..sim.loop import as_loop

        object.__setattr__(self, "loop", as_loop(self.loop))

    # -- resolved defaults --------------------------------------------------------------------------
    @property
    def distribution(self) -> StiffnessDistribution:
        return StiffnessDistribution(self.k_low, self.k_high, self.k_dist)

    @property
    def fixed_stiffness(self) -> float:
        """The fixed belief's stiffness: ``model_stiffness``, or the geometric mean of the world's range."""
        return float(self.model_stiffness if self.model_stiffness is not None
                     else np.sqrt(self.k_low) * np.sqrt(self.k_high))

    @property
    def belief_interval(self) -> tuple:
        return (float(self.k_low if self.belief_k_low is None else self.belief_k_low),
                float(self.k_high if self.belief_k_high is None else self.belief_k_high))

    @property
    def belief_offset(self) -> float:
        return float(3.0 * self.surface_offset_std if self.belief_surface_offset is None
                     else self.belief_surface_offset)

    @property
    def law_exponent_bound(self) -> float:
        return float(self.law_exponent if self.law_exponent is not None else (1.0 if self.contact == "spring" else 1.5))

    def statement_breaks(self) -> list:
        """How the world of this spec breaks what the robust barrier is told (empty: it does not)."""
        out = []
        lo, hi = self.belief_interval
        if self.k_low < lo or self.k_high > hi:
            out.append(f"surfaces of {self.k_low:g}-{self.k_high:g} N/m against a stated interval of "
                       f"[{lo:g}, {hi:g}] N/m")
        if self.surface_offset_std > 0 and self.belief_offset < 4.0 * self.surface_offset_std:
            out.append(f"surface offsets of {1000 * self.surface_offset_std:g} mm std against a stated bound of "
                       f"{1000 * self.belief_offset:g} mm")
        if self.tilt_std > 0:
            out.append(f"the true normal tilted by {self.tilt_std:g} deg std from the believed one")
        if self.slope != 0:
            out.append(f"a {self.slope:g} deg slope (the surface rises along the slide)")
        if self.slide_speed > 0:
            out.append(f"the reference sliding at {self.slide_speed:g} m/s along the believed surface")
        if self.contact != "spring" and self.law_exponent_bound < CONTACT_LAWS[self.contact][0]:
            out.append(f"a {self.contact} contact against a stated law exponent of {self.law_exponent_bound:g}")
        return out

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MonteCarloSpec":
        if not isinstance(d, dict):
            raise ValidationError(f"spec: expected an object of MonteCarloSpec's fields, got {type(d).__name__}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValidationError(f"spec: unknown entries {sorted(unknown)}; accepted are {sorted(fields)}")
        return cls(**d)

    def replace(self, **changes) -> "MonteCarloSpec":
        return dataclasses.replace(self, **changes)


def spec_from_draws(n, *, seed=12345, distribution=None, steps=None, mismatch=0.0, model_stiffness=None,
                    surface_offset_std=0.0, noise_std=0.0, bias=0.0, belief_interval=None, belief_offset=None,
                    law="spring", law_exponent=None, reference="per_stiffness", reference_depth=None,
                    tilt_std=0.0, slope=0.0, slide_speed=0.0) -> MonteCarloSpec:
    """A :class:`MonteCarloSpec` from the keywords of :func:`draw_conditions` (the belief mode from which
    of ``model_stiffness`` / ``mismatch`` is given; ``exact`` where neither is)."""
    d = distribution or StiffnessDistribution()
    if model_stiffness is not None and mismatch > 0:
        raise ValidationError("model_stiffness and mismatch: give one belief mode, not both")
    belief = "fixed" if model_stiffness is not None else ("mismatch" if mismatch > 0 else "exact")
    lo, hi = (None, None) if belief_interval is None else belief_interval
    return MonteCarloSpec(
        n=int(n), seed=int(seed), steps=None if steps is None else int(steps), k_low=float(d.low),
        k_high=float(d.high), k_dist=d.kind, contact=law, surface_offset_std=float(surface_offset_std),
        tilt_std=float(tilt_std), slope=float(slope), slide_speed=float(slide_speed), noise=float(noise_std),
        bias=float(bias), belief=belief, model_stiffness=None if model_stiffness is None else float(model_stiffness),
        mismatch=float(mismatch), belief_k_low=None if lo is None else float(lo),
        belief_k_high=None if hi is None else float(hi),
        belief_surface_offset=None if belief_offset is None else float(belief_offset),
        law_exponent=None if law_exponent is None else float(law_exponent), reference=reference,
        reference_depth=reference_depth)


def check_draws(n, noise_std=0.0, mismatch=0.0, *, model_stiffness=None, surface_offset_std=0.0, bias=0.0,
                belief_interval=None, belief_offset=0.0, law="spring", law_exponent=1.0, steps=None,
                reference="per_stiffness", reference_depth=None):
    """Refuse bad draw settings before anything runs or is written."""
    if int(n) != n or int(n) < 1:
        raise ValidationError(f"n (runs): accepted range is an integer >= 1, got {n}")
    if steps is not None and (int(steps) != steps or int(steps) < 1):
        raise ValidationError(f"steps: accepted range is an integer >= 1, got {steps}")
    _finite_number("noise_std (N)", noise_std, 0.0)
    _finite_number("stiffness mismatch (relative)", mismatch, 0.0, high=1.0)
    _finite_number("surface_offset_std (m)", surface_offset_std, 0.0)
    _finite_number("bias (N)", bias, 0.0)
    _finite_number("belief surface offset (m)", belief_offset, 0.0)
    _finite_number("law_exponent (p_max)", law_exponent, 1.0)
    if model_stiffness is not None:
        _finite_number("model_stiffness (N/m)", model_stiffness, 0.0, low_inclusive=False)
        if mismatch > 0:
            raise ValidationError("model_stiffness and mismatch: give one belief mode, not both")
    if belief_interval is not None:
        lo, hi = belief_interval
        _finite_number("belief stiffness low (N/m)", lo, 0.0, low_inclusive=False)
        _finite_number("belief stiffness high (N/m)", hi, 0.0, low_inclusive=False)
        if lo > hi:
            raise ValidationError(f"belief stiffness interval: accepted is 0 < low <= high, got low={lo} > high={hi}")
    if law not in CONTACT_LAWS:
        raise ValidationError(f"contact law: accepted values are {tuple(CONTACT_LAWS)}, got {law!r}")
    if reference not in REFERENCE_MODES:
        raise ValidationError(f"reference: accepted values are {REFERENCE_MODES}, got {reference!r}")
    if (reference == "depth") != (reference_depth is not None):
        raise ValidationError("--reference-depth: give it (m, > 0) exactly with reference 'depth'")
    if reference_depth is not None:
        _finite_number("--reference-depth (m)", reference_depth, 0.0, low_inclusive=False)


def draw_conditions(spec, *, dtype=None, **draws) -> Conditions:
    """Held-out draws of a :class:`MonteCarloSpec` (see the module docstring for the belief modes).

    ``spec`` may also be the number of runs with the keywords of :func:`spec_from_draws` (``seed``,
    ``distribution``, ``model_stiffness``, ``mismatch``, ``noise_std``, ``belief_interval``, ...).
    The draws of a spec do not depend on the world modes it adds on top (tilt, slope, slide): the same
    seed gives the same surfaces with and without them.
    """
    if not isinstance(spec, MonteCarloSpec):
        if "law_exponent" in draws and draws["law_exponent"] == 1.0 and draws.get("law", "spring") == "spring":
            draws = dict(draws, law_exponent=None)
        spec = spec_from_draws(spec, **draws)
    elif draws:
        raise ValidationError(f"draw_conditions: a MonteCarloSpec takes no other keywords, got {sorted(draws)}")
    dtype = dtype or jnp.result_type(float)
    n = spec.n
    k1, k2, k3, k4, k5 = jax.random.split(jax.random.key(spec.seed), 5)
    k = spec.distribution.sample(k1, n, dtype)
    if spec.belief == "fixed":
        km = jnp.full_like(k, spec.fixed_stiffness)
    elif spec.belief == "mismatch":
        km = mismatched_stiffness(k2, k, spec.mismatch)
    else:
        km = k
    off = spec.surface_offset_std * jax.random.normal(k4, (n,), dtype)
    b = (jax.random.uniform(k5, (n, 3), dtype, -spec.bias, spec.bias) if spec.bias > 0
         else jnp.zeros((n, 3), dtype))
    tilt = az = None
    if spec.tilt_std > 0:       # from a key of its own: the other draws stay those of the same seed
        kt1, kt2 = jax.random.split(jax.random.fold_in(jax.random.key(spec.seed), 6))
        tilt = jnp.deg2rad(spec.tilt_std) * jax.random.normal(kt1, (n,), dtype)
        az = jax.random.uniform(kt2, (n,), dtype, 0.0, 2.0 * jnp.pi)
    return Conditions(plant_stiffness=k, model_stiffness=km, surface_offset=off, bias=b, noise_key=k3,
                      noise_std=float(spec.noise), belief_interval=spec.belief_interval,
                      belief_offset=spec.belief_offset, law=spec.contact, law_exponent=spec.law_exponent_bound,
                      reference=spec.reference, reference_depth=spec.reference_depth, tilt=tilt, tilt_azimuth=az,
                      slope=float(np.deg2rad(spec.slope)), slide_speed=float(spec.slide_speed))


def belief_mode(cond: Conditions) -> str:
    km, k = np.asarray(cond.model_stiffness), np.asarray(cond.plant_stiffness)
    if np.array_equal(km, k):
        return "exact"
    return "fixed" if np.all(km == km[0]) else "mismatch"


def evaluate(scenario, params, config, cond: Conditions, *, exact=False, steps=None, chunk=256, n_traces=24,
             progress=None, mesh=None, engine="vmap", loop=None, loop_seed=0, timing=None):
    """Measures of ``params`` on the draws ``cond``, in chunks of ``chunk``.

    ``exact``: give this candidate's controller the true stiffness and
    surface position of every run (a best-case baseline). ``mesh``: a
    :func:`~fccbf_jax.sim.sharding.batch_mesh`; each chunk (rounded up to a
    multiple of its devices) is then split over them, with the same results.
    ``engine``: ``"vmap"`` or ``"fused"`` (:data:`ENGINES`; resolve ``"auto"`` with :func:`resolve_engine`
    first). ``loop``: the robot's loop around every run (:class:`~fccbf_jax.sim.loop.LoopSpec`; the
    ``vmap`` engine only), its dropped commands drawn from ``loop_seed`` and the run's index. ``timing``: a
    dict that receives ``first_chunk_s`` (its build included), ``rest_s`` and ``rest_runs`` (the other
    chunks) and ``steps_per_s`` (theirs: the speed once built; ``None`` with one chunk). Returns
    ``(measures as dict of NumPy arrays, force traces (n_traces, steps // 10))``.
    """
    from ..validation import check_controller_params, check_observer_stability

    check_controller_params(params, scenario.robot.n_joints)
    if config.force_source == "observer":  # as the eager rollout does (inside jit it cannot)
        check_observer_stability(scenario.robot, params, scenario.q0, scenario.dt)
    steps = int(steps or scenario.steps)
    n = cond.n
    chunk = max(1, min(int(chunk), n))
    if mesh is not None:
        chunk = padded_size(chunk, mesh)
    n_traces = min(int(n_traces), chunk)
    noisy = _noisy(cond)
    out, traces = [], None
    n_chunks, logged, after_first = -(-n // chunk), -1, None
    first_s, rest_s = 0.0, 0.0
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        # pad the last chunk to the chunk size (same shapes: no second compile)
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        batch, runs, bias = _batch_of(scenario, cond, idx, exact), jnp.asarray(idx), cond.bias[idx]
        if mesh is not None:
            batch, runs, bias = shard_batch((batch, runs, bias), mesh)
        t0 = time.perf_counter()
        fn = _chunk_fn(scenario.robot, config, steps, n_traces, noisy, engine, scenario.dt, loop)
        seeds = _loop_seeds(idx, loop_seed)
        m, tr = fn(params, batch, scenario.q0, scenario.qd0, runs, cond.noise_key, cond.noise_std, bias, seeds)
        m = jax.tree_util.tree_map(lambda x: np.asarray(x)[: stop - start], jax.block_until_ready(m))
        out.append(m)
        if start == 0:
            first_s = time.perf_counter() - t0
        else:
            rest_s += time.perf_counter() - t0
        if traces is None:
            traces = np.asarray(tr)[: stop - start]
        if progress:   # every chunk where there are few, else every tenth of the runs; the first chunk compiles
            decile = (10 * stop) // n
            if n_chunks <= 20 or decile != logged or stop == n:
                logged = decile
                now = time.perf_counter()
                rate = None if after_first is None else (stop - after_first[0]) / max(now - after_first[1], 1e-9)
                progress(progress_line(stop, n, now - t0, rate))
            if after_first is None:
                after_first = (stop, time.perf_counter())
    if timing is not None:
        rest_runs = n - min(chunk, n)
        timing.update(first_chunk_s=first_s, rest_s=rest_s, rest_runs=rest_runs,
                      steps_per_s=rest_runs * steps / rest_s if rest_runs and rest_s > 0 else None)
    meas = {k: np.concatenate([getattr(m, k) for m in out]) for k in out[0]._fields}
    meas["plant_stiffness"] = np.asarray(cond.plant_stiffness)
    meas["model_stiffness"] = np.asarray(cond.plant_stiffness if exact else cond.model_stiffness)
    meas["surface_offset"] = np.asarray(cond.surface_offset)
    return meas, traces


def progress_line(done: int, total: int, chunk_s: float, rate=None) -> str:
    """One progress line of a Monte Carlo: runs done, the last chunk's seconds, runs/s and the time left.
    ``rate`` (runs/s) is measured from the end of the first chunk, whose time includes building the
    program (compiling, or building the generated C loop): ``None`` for the first chunk."""
    frac = done / max(total, 1)
    bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
    if rate is None:
        return f"  [{bar}] runs {done}/{total} (first chunk, build included: {chunk_s:.1f} s)"
    eta = (total - done) / max(rate, 1e-9)
    return f"  [{bar}] runs {done}/{total} ({chunk_s:.1f} s; {rate:,.0f} runs/s, ETA {eta:.0f} s)"


def _batch_of(scenario, cond: Conditions, idx, exact):
    k = cond.plant_stiffness[idx]
    off = cond.surface_offset[idx]
    slide = None
    if cond.slide_speed > 0:
        slide = cond.slide_speed * scenario.plant.rotation[:, 0]
    batch = contact_batch(scenario, k, model_stiffness=k if exact else cond.model_stiffness[idx],
                          reference=cond.reference, reference_depth=cond.reference_depth,
                          belief_interval=cond.belief_interval, belief_offset=cond.belief_offset,
                          law_exponent=cond.law_exponent, surface_offset=off, law=cond.law,
                          tilt=None if cond.tilt is None else cond.tilt[idx],
                          tilt_azimuth=None if cond.tilt_azimuth is None else cond.tilt_azimuth[idx],
                          slope=cond.slope, slide_velocity=slide)
    if exact:  # the believed surface where the true one is
        n = scenario.plant.normal
        surf = batch.belief.surface
        batch = batch.replace(belief=batch.belief.replace(
            surface=surf.replace(origin=surf.origin + off[:, None] * n[None, :]),
            surface_offset=jnp.zeros_like(batch.belief.surface_offset)))
    return batch


def rate_upper_bound(failures: int, runs: int, confidence: float = 0.95) -> float:
    """The exact (Clopper-Pearson) one-sided upper confidence bound of a rate seen ``failures`` times in
    ``runs`` independent runs: the rate ``p`` at which seeing at most ``failures`` has probability
    ``1 - confidence``. With no failure it is ``1 - (1 - confidence)^(1/runs)`` (about ``3 / runs`` at 95 %)."""
    failures, runs = int(failures), int(runs)
    if runs < 1 or not 0 <= failures <= runs:
        raise ValidationError(f"rate_upper_bound: need 0 <= failures <= runs, runs >= 1; got {failures}, {runs}")
    if failures == runs:
        return 1.0
    if failures == 0:
        return float(1.0 - (1.0 - confidence) ** (1.0 / runs))
    from scipy.special import betaincinv

    return float(betaincinv(failures + 1, runs - failures, confidence))


def runs_for_rate(target: float, confidence: float = 0.95) -> int:
    """The number of runs that bounds a rate below ``target`` at ``confidence`` if none of them fails
    (``--target-rate``)."""
    if not 0 < target < 1:
        raise ValidationError(f"--target-rate: accepted range is 0 < rate < 1, got {target}")
    return int(np.ceil(np.log(1.0 - confidence) / np.log1p(-target)))


def statistics(meas: dict, force_max: float, alpha: float = 0.95, mask=None) -> dict:
    """Aggregate figures of one candidate; ``mask`` restricts the tracking error
    to some runs (e.g. where a baseline did not diverge)."""
    div = meas["diverged"].astype(bool)
    ok = ~div
    peak = meas["peak_force"][ok]
    over = peak - force_max
    res = {"runs": int(div.size), "divergent": int(div.sum())}
    for key in ("flagged", "clipped", "stopped", "inexact", "unheld", "joint_unheld"):
        if key in meas:
            res[key] = int(np.asarray(meas[key]).astype(bool).sum())
    if peak.size:
        tail = np.sort(over)[int(np.floor(alpha * over.size)):]
        res.update({
            "peak_mean_N": float(peak.mean()),
            "peak_p95_N": float(np.percentile(peak, 95)),
            "peak_max_N": float(peak.max()),
            "p_exceed_fmax": float(np.mean(peak > force_max)),
            "p_exceed_1.02fmax": float(np.mean(peak > 1.02 * force_max)),
            "runs_above_fmax": int(np.sum(peak > force_max)),
            "runs_above_1.02fmax": int(np.sum(peak > 1.02 * force_max)),
            "upper95_fmax": rate_upper_bound(int(np.sum(peak > force_max)), peak.size),
            "upper95_1.02fmax": rate_upper_bound(int(np.sum(peak > 1.02 * force_max)), peak.size),
            f"cvar{int(alpha * 100)}_overshoot_N": float(tail.mean()) if tail.size else float(over.max()),
        })
    sel = ok if mask is None else (ok & mask)
    res["tracking_runs"] = int(sel.sum())
    if sel.any():
        res["tracking_iae_mean_Ns"] = float(meas["tracking_abs"][sel].mean())
        res["tracking_iae_max_Ns"] = float(meas["tracking_abs"][sel].max())
        st = meas["settling_time"][sel]
        res["settling_median_s"] = float(np.median(st)) if np.isfinite(np.median(st)) else None
        res["unsettled_runs"] = int(np.sum(~np.isfinite(st)))
    return res


def monte_carlo(scenario, candidates: dict, spec, *, chunk=None, progress=print, devices=None, engine="vmap",
                **draws) -> dict:
    """Every candidate ``name -> (params, config)`` or ``(params, config, exact)``
    on the same held-out draws of ``spec`` (a :class:`MonteCarloSpec`, or the number of runs with the
    keywords of :func:`spec_from_draws`). ``devices``: how many of the devices JAX sees
    to split each chunk over (default: all; the results do not depend on it).

    The tracking error of every candidate is averaged over the runs where
    *no* candidate diverged, so the figures compare like with like. ``engine``: :data:`ENGINES` (``auto``
    is resolved here; the result records the engine and why).
    """
    if not isinstance(spec, MonteCarloSpec):
        if "law_exponent" in draws and draws["law_exponent"] == 1.0 and draws.get("law", "spring") == "spring":
            draws = dict(draws, law_exponent=None)
        spec = spec_from_draws(spec, **draws)
    elif draws:
        raise ValidationError(f"monte_carlo: a MonteCarloSpec takes no other keywords, got {sorted(draws)}")
    engine, engine_reason = resolve_engine(engine, spec.loop, noisy=spec.noise > 0 or spec.bias > 0)
    if chunk is None:     # the fused loops run a larger batch as fast per run; jax.vmap's memory grows with it
        chunk = DEFAULT_CHUNK[engine if jax.default_backend() == "cpu" or engine == "vmap" else "cuda"]
    if engine == "fused" and devices not in (None, 1) and len(jax.devices()) > 1:
        raise ValidationError("--engine fused runs each chunk as one C loop on this host; --devices takes 1 with it")
    n, seed, distribution = spec.n, spec.seed, spec.distribution
    steps = int(spec.steps or scenario.steps)
    cond = draw_conditions(spec, dtype=scenario.q0.dtype)
    mesh = batch_mesh(1 if engine == "fused" else devices)
    mesh = None if mesh.devices.size == 1 else mesh
    per, traces, exact_of, timing = {}, {}, {}, {}
    for name, cand in candidates.items():
        params, config, exact_of[name] = _candidate(cand)
        if progress:
            progress(f"[{name}] {n} rollouts of {steps} steps")
        timing[name] = {}
        t0 = time.perf_counter()
        per[name], traces[name] = evaluate(scenario, params, config, cond, exact=exact_of[name], steps=steps,
                                           chunk=chunk, progress=progress, mesh=mesh, engine=engine,
                                           loop=spec.loop, loop_seed=spec.seed, timing=timing[name])
        timing[name]["seconds"] = time.perf_counter() - t0
    common = np.logical_and.reduce([~m["diverged"].astype(bool) for m in per.values()])
    f_max = float(next(iter(candidates.values()))[0].barrier.force_max)
    stats = {name: statistics(m, f_max, mask=common) for name, m in per.items()}
    configs = {name: cand[1] for name, cand in candidates.items()}
    return {
        "spec": spec.to_dict(), "statement_breaks": spec.statement_breaks(),
        "engine": {"name": engine, "reason": engine_reason, "chunk": int(chunk), "timing": timing},
        "n": int(n), "seed": int(seed), "steps": steps, "reference": cond.reference,
        "reference_depth_m": cond.reference_depth, "belief": spec.belief,
        "model_stiffness_N_per_m": spec.fixed_stiffness if spec.belief == "fixed" else None,
        "mismatch": float(spec.mismatch), "noise_std_N": cond.noise_std,
        "bias_N": float(spec.bias), "surface_offset_std_m": float(spec.surface_offset_std),
        "belief_interval_N_per_m": list(cond.belief_interval), "belief_surface_offset_m": cond.belief_offset,
        "contact_law": cond.law, "law_exponent": cond.law_exponent, "force_max_N": f_max,
        "distribution": distribution.to_dict(), "exact": exact_of,
        "barrier": {name: c.barrier for name, c in configs.items()},
        "loop": None if spec.loop is None else spec.loop.to_dict(),
        "stats": stats, "measures": per, "traces": traces, "dt": float(scenario.dt),
        "devices": 1 if mesh is None else int(mesh.devices.size),
    }


def format_table(result: dict) -> str:
    names = list(result["stats"])
    rows = [("divergent runs", "divergent", "{:d}"), ("runs flagged BELIEF_VIOLATED", "flagged", "{:d}")]
    if result.get("loop"):
        rows += [("runs with a command clipped (TORQUE_CLIPPED)", "clipped", "{:d}"),
                 ("runs the robot stopped (LOOP_STOPPED)", "stopped", "{:d}"),
                 ("runs where the filter's QP ended inexact (FILTER_INEXACT)", "inexact", "{:d}"),
                 ("runs where the force limit's half-space gave way inside the box (LIMIT_UNHELD)", "unheld", "{:d}"),
                 ("runs where a told joint limit gave way (JOINT_LIMIT_UNHELD)", "joint_unheld", "{:d}")]
    rows += [("peak force mean (N)", "peak_mean_N", "{:.4f}"),
            ("peak force p95 (N)", "peak_p95_N", "{:.4f}"), ("peak force max (N)", "peak_max_N", "{:.4f}"),
            ("runs above F_max", "runs_above_fmax", "{:d}"),
            ("P(peak > F_max), 95 % upper bound", "upper95_fmax", "{:.2e}"),
            ("runs above 1.02 F_max", "runs_above_1.02fmax", "{:d}"),
            ("P(peak > 1.02 F_max), 95 % upper bound", "upper95_1.02fmax", "{:.2e}"),
            ("CVaR95 of peak - F_max (N)", "cvar95_overshoot_N", "{:.4f}"),
            ("tracking IAE mean (N s)", "tracking_iae_mean_Ns", "{:.3f}"),
            ("tracking IAE max (N s)", "tracking_iae_max_Ns", "{:.3f}"),
            ("2 % settling median (s)", "settling_median_s", "{:.3f}"),
            ("runs outside 2 % at the end", "unsettled_runs", "{:d}")]
    lines = ["| | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key, fmt in rows:
        cells = []
        for nm in names:
            v = result["stats"][nm].get(key)
            cells.append("-" if v is None else fmt.format(v))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(describe_conditions(result))
    return "\n".join(lines) + "\n"


def describe_conditions(result: dict) -> str:
    """One paragraph saying what every column's controller was told."""
    d = result["distribution"]
    mode = result.get("belief", "exact")
    if mode == "fixed":
        told = f"one fixed stiffness belief of {result['model_stiffness_N_per_m']:g} N/m for every surface"
    elif mode == "mismatch":
        told = f"the true stiffness off by up to +-{100 * result['mismatch']:g} %"
    else:
        told = "the TRUE stiffness of every surface"
    ref = result["reference"] + (f" ({result['reference_depth_m']:g} m past the believed surface)"
                                 if result.get("reference_depth_m") else "")
    lo, hi = result.get("belief_interval_N_per_m", (d["low"], d["high"]))
    text = (f"{result['n']} held-out runs (seed {result['seed']}), {result.get('contact_law', 'spring')} contact, "
            f"K {d['kind']} on [{d['low']:g}, {d['high']:g}] N/m, surface position error std "
            f"{1000 * result.get('surface_offset_std_m', 0.0):g} mm, sensor noise {result['noise_std_N']:g} N std, "
            f"bias up to {result.get('bias_N', 0.0):g} N, reference {ref}, F_max {result['force_max_N']:g} N. "
            f"Controllers told: {told}; the robust barrier only the interval [{lo:g}, {hi:g}] N/m and a surface "
            f"offset bound of {1000 * result.get('belief_surface_offset_m', 0.0):g} mm.")
    if result.get("loop"):
        from ..sim.loop import LoopSpec

        text += f" The robot's loop: {LoopSpec(**result['loop']).describe()}."
    breaks = result.get("statement_breaks") or []
    if breaks:
        text += (" THE WORLD BROKE THE STATEMENT the robust barrier was given: " + "; ".join(breaks) + ".")
    exact = [nm for nm, e in result.get("exact", {}).items() if e]
    if exact:
        text += f" Column(s) {', '.join(exact)}: the controller was given the true stiffness and surface position."
    text += (f" Tracking over the {result['stats'][next(iter(result['stats']))].get('tracking_runs')} runs where no "
             "candidate diverged.")
    return text


def plot_monte_carlo(result: dict, path, title=None):
    """Force traces, peak-force histogram and tracking error vs stiffness, candidates side by side."""
    plt, fig, ax, names, colors, f_max = _candidates_figure(result, 3, (15, 4.2))
    for i, nm in enumerate(names):
        tr = result["traces"][nm]
        t = np.arange(tr.shape[1]) * result["dt"] * TRACE_EVERY
        for j, row in enumerate(tr):
            ax[0].plot(t, row, color=colors[i % len(colors)], lw=0.7, alpha=0.6, label=nm if j == 0 else None)
        m = result["measures"][nm]
        ok = ~m["diverged"].astype(bool)
        ax[1].hist(m["peak_force"][ok], bins=40, alpha=0.6, color=colors[i % len(colors)], label=nm)
        ax[2].scatter(m["plant_stiffness"][ok], m["tracking_abs"][ok], s=6, color=colors[i % len(colors)], label=nm)
    ax[0].axhline(f_max, color="k", ls="--", lw=0.8)
    ax[0].set(xlabel="time (s)", ylabel="normal force (N)", title="force traces (held-out stiffness)")
    ax[1].axvline(f_max, color="k", ls="--", lw=0.8, label="F_max")
    ax[1].axvline(1.02 * f_max, color="r", ls=":", lw=0.8, label="1.02 F_max")
    ax[1].set(xlabel="peak force (N)", ylabel="runs", title="peak force")
    finite = any((~result["measures"][nm]["diverged"].astype(bool)).any() for nm in result["stats"])
    ax[2].set(xscale="log" if finite else "linear", xlabel="plant stiffness (N/m)", ylabel="tracking IAE (N s)",
              title="force-tracking error" + ("" if finite else " (every run diverged)"))
    _finish_candidates(plt, fig, ax, path, title)


def _candidates_figure(result: dict, ncols: int, figsize):
    """A row of ``ncols`` panels for the candidates of a Monte Carlo ``result``: ``(plt, fig, axes,
    candidate names, colours, F_max)``."""
    from .plotting import _plt

    plt = _plt()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(1, ncols, figsize=figsize)
    return plt, fig, ax, list(result["stats"]), colors, result["force_max_N"]


def _finish_candidates(plt, fig, ax, path, title=None):
    """Legends, grids and the title of :func:`_candidates_figure`'s panels; the figure saved and closed."""
    for a in ax:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=120)
    plt.close(fig)


def violation_by_stiffness(result: dict, name: str, bins: int = 12, limit: float = 1.0) -> dict:
    """Per stiffness bin (log-spaced over the world's range) of candidate ``name``: its runs, those whose
    peak is above ``limit`` x F_max, that rate and its exact 95 % upper bound (:func:`rate_upper_bound`).
    Divergent runs count as above the limit."""
    m = result["measures"][name]
    k = np.asarray(m["plant_stiffness"], float)
    peak = np.asarray(m["peak_force"], float)
    bad = ~(peak <= limit * result["force_max_N"])          # NaN (divergent) counts as a violation
    d = result["distribution"]
    edges = np.geomspace(d["low"], d["high"], bins + 1)
    which = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, bins - 1)
    runs = np.bincount(which, minlength=bins)
    above = np.bincount(which, weights=bad.astype(float), minlength=bins).astype(int)
    upper = np.array([rate_upper_bound(a, r) if r else np.nan for a, r in zip(above, runs)])
    rate = np.where(runs > 0, above / np.maximum(runs, 1), np.nan)
    return {"edges_N_per_m": edges, "runs": runs, "above": above, "rate": rate, "upper95": upper}


def plot_safety(result: dict, path, title=None, max_dots: int = 200_000):
    """Every run's peak force against its surface's stiffness (one dot a run, F_max and 1.02 F_max as
    lines) and the rate of runs above F_max per stiffness bin with its exact 95 % upper bound, candidates
    side by side. Above ``max_dots`` runs a candidate's dots are an even subsample (said in the legend);
    the rates always count every run."""
    import matplotlib

    plt, fig, ax, names, colors, f_max = _candidates_figure(result, 2, (13, 4.4))
    for i, nm in enumerate(names):
        c = colors[i % len(colors)]
        m = result["measures"][nm]
        k, peak = np.asarray(m["plant_stiffness"]), np.asarray(m["peak_force"], float)
        step = max(1, -(-k.size // max_dots))
        label = nm if step == 1 else f"{nm} (every {step}th run)"
        ax[0].scatter(k[::step], peak[::step], s=6 if k.size < 2000 else 2, color=c, alpha=0.5, lw=0, label=label, rasterized=True)
        v = violation_by_stiffness(result, nm)
        centres = np.sqrt(v["edges_N_per_m"][:-1] * v["edges_N_per_m"][1:])
        shift = 1.0 + 0.03 * (i - (len(names) - 1) / 2)
        ax[1].plot(centres * shift, v["rate"], "o", color=c, label=f"{nm}: runs above F_max / runs")
        ax[1].vlines(centres * shift, 0, v["upper95"], color=c, lw=2, alpha=0.5)
    ax[0].axhline(f_max, color="k", ls="--", lw=0.8, label="F_max")
    ax[0].axhline(1.02 * f_max, color="r", ls=":", lw=0.8, label="1.02 F_max")
    ax[0].set(xscale="log", xlabel="plant stiffness (N/m)", ylabel="peak normal force (N)",
              title=f"peak force of every run ({result['n']} runs)")
    ax[1].set_yscale("symlog", linthresh=1e-4)
    ax[1].set(xscale="log", xlabel="plant stiffness (N/m)", ylabel="rate of runs above F_max",
              title="violation rate per stiffness bin (bar: exact 95 % upper bound)")
    ax[1].set_ylim(0, 1)
    ax[1].yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
    _finish_candidates(plt, fig, ax, path, title)
