"""Batches of contact conditions: environment stiffness drawn from a
distribution (and, optionally, the surface's position error and contact
law), the reference placed for each, and the controller's (possibly wrong)
belief about the surface.

A :class:`ContactBatch` is a pytree whose leaves carry a leading batch axis;
:func:`batch_rollout` vmaps the one :func:`~fccbf_jax.sim.rollout.rollout` over it
(the caller jits, as for ``rollout``)::

    dist = fj.StiffnessDistribution(100.0, 2000.0, "log-uniform")
    k = dist.sample(jax.random.key(0), 256)
    batch = fj.contact_batch(scenario, k)                    # belief = plant, reference at F_d
    fixed = fj.contact_batch(scenario, k, model_stiffness=jnp.full_like(k, 450.0),
                             belief_interval=(100.0, 2000.0))  # one belief for every surface
    run = jax.jit(fj.batch_rollout, static_argnames=fj.STATIC_ARGNAMES)
    traj = run(scenario.robot, params, batch, scenario.q0, scenario.qd0, config=cfg, steps=3000)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..control.belief import EnvironmentBelief, interval_belief
from ..control.controller import ControllerConfig, ControllerParams, limits_in_filter
from ..control.impedance import Reference, desired_normal_force
from ..environment import PlaneContact, contact_law
from ..struct import Struct
from ..validation import ValidationError, _concrete
from .rollout import Trajectory, rollout

__all__ = [
    "DISTRIBUTIONS",
    "REFERENCE_MODES",
    "StiffnessDistribution",
    "ContactBatch",
    "contact_batch",
    "batch_rollout",
    "batch_rollout_jit",
    "fused_rollout",
    "BATCH_STATIC_ARGNAMES",
    "mismatched_stiffness",
    "batch_measures",
    "batch_measures_on_the_fly",
]

DISTRIBUTIONS = ("log-uniform", "uniform")
#: ``"per_stiffness"``: reference ``F_d / K_model`` past the believed surface
#: (the F_d position the controller expects); ``"fixed"``: the scenario's
#: reference; ``"depth"``: ``reference_depth`` metres past the believed surface.
REFERENCE_MODES = ("per_stiffness", "fixed", "depth")


#: the stiffest surface a distribution may draw (N/m): far past any contact a 1 kHz loop can meet (steel on
#: steel at a tool is about 1e8), and small enough that products of it stay finite
MAX_STIFFNESS = 1e10


@dataclasses.dataclass(frozen=True)
class StiffnessDistribution(Struct):
    """Normal stiffness of the plant (N/m), uniform or log-uniform on ``[low, high]``."""

    low: float = 100.0
    high: float = 2000.0
    kind: str = "log-uniform"

    def __post_init__(self):
        if self.kind not in DISTRIBUTIONS:
            raise ValidationError(f"stiffness distribution kind: accepted values are {DISTRIBUTIONS}, got {self.kind!r}")
        if not (np.isfinite(self.low) and np.isfinite(self.high)) or self.low <= 0 or self.high < self.low \
                or self.high > MAX_STIFFNESS:
            raise ValidationError(
                f"stiffness range (N/m, --k-low/--k-high): accepted is 0 < low <= high <= {MAX_STIFFNESS:g}, got "
                f"low={self.low}, high={self.high}"
            )

    def sample(self, key, n: int, dtype=None) -> jax.Array:
        """``n`` independent draws."""
        dtype = dtype or jnp.result_type(float)
        u = jax.random.uniform(key, (int(n),), dtype)
        return self._from_unit(u)

    def stratified(self, key, n: int, dtype=None) -> jax.Array:
        """``n`` draws, one in each of ``n`` equal-probability strata (less
        variance than :meth:`sample` for small training batches)."""
        dtype = dtype or jnp.result_type(float)
        u = (jnp.arange(int(n), dtype=dtype) + jax.random.uniform(key, (int(n),), dtype)) / int(n)
        return self._from_unit(u)

    def _from_unit(self, u):
        if self.kind == "uniform":
            return self.low + (self.high - self.low) * u
        return jnp.exp(np.log(self.low) + (np.log(self.high) - np.log(self.low)) * u)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def mismatched_stiffness(key, plant_stiffness, relative: float) -> jax.Array:
    """The stiffness a controller assumes: ``K (1 + e)``, ``e ~ U(-relative, relative)``."""
    if not (0.0 <= relative < 1.0):
        raise ValidationError(f"stiffness mismatch (relative): accepted range is 0 <= m < 1, got {relative}")
    k = jnp.asarray(plant_stiffness)
    e = jax.random.uniform(key, k.shape, k.dtype, -relative, relative)
    return k * (1.0 + e)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactBatch(Struct):
    """Plant, controller belief and reference per sample (leading batch axis)."""

    plant: PlaneContact
    belief: EnvironmentBelief
    reference: Reference

    @property
    def size(self) -> int:
        return int(self.plant.stiffness.shape[0])

    @property
    def plant_stiffness(self) -> jax.Array:
        return self.plant.stiffness[:, 2]

    @property
    def model_stiffness(self) -> jax.Array:
        """The believed nominal stiffness (the paper's barrier's ``K``)."""
        return self.belief.surface.stiffness[:, 2]

    @property
    def force_desired(self) -> jax.Array:
        """``(B,)`` ``F_d`` along each sample's contact axis (N)."""
        return jax.vmap(lambda ref, plane: desired_normal_force(ref, plane.normal))(self.reference, self.plant)


def _with_normal_stiffness(env: PlaneContact, k) -> PlaneContact:
    return env.replace(stiffness=env.stiffness.at[2].set(k))


def contact_batch(
    scenario,
    plant_stiffness,
    *,
    model_stiffness=None,
    reference: str = "per_stiffness",
    reference_depth=None,
    belief_interval=None,
    belief_offset=0.0,
    law_exponent=1.0,
    surface_offset=None,
    law: str = "spring",
    tilt=None,
    tilt_azimuth=None,
    slope: float = 0.0,
    slide_velocity=None,
) -> ContactBatch:
    """Batch of contact conditions built on ``scenario`` (its plane, its reference).

    ``plant_stiffness``: ``(B,)`` true normal stiffness (N/m; for a law other
    than the spring, the *equivalent* stiffness at ``F_d``, see
    :func:`~fccbf_jax.environment.contact_law`). ``law``: the plant's contact
    law. ``surface_offset``: ``(B,)`` true surface position error along the
    contact axis (m, > 0 = deeper than believed; default 0).

    The belief: ``model_stiffness`` ``(B,)``, the stiffness the controller
    assumes (default: the true one); ``belief_interval`` ``(K_lo, K_hi)``
    (default: ``(model, model)``), ``belief_offset`` (``delta``, m) and
    ``law_exponent`` (``p_max``), used by the robust barrier.

    ``reference``: one of :data:`REFERENCE_MODES`; with ``"per_stiffness"``
    the reference position is moved along the believed contact normal to
    ``F_d / K_model`` past the believed surface, with ``"depth"`` to
    ``reference_depth`` (m) past it, keeping its tangential part.

    A world that breaks the belief's statement beyond its stiffness and
    offset: ``tilt`` ``(B,)`` (rad), the true plane's normal turned by this
    angle about the in-plane axis at ``tilt_azimuth`` ``(B,)`` (rad, from the
    plane's first axis; default 0); ``slide_velocity`` ``(3,)`` (m/s, in the
    believed plane), the reference sliding at this velocity from its start
    (:meth:`~fccbf_jax.control.impedance.Reference.at`), and ``slope`` (rad),
    the true plane turned so that it rises towards the tool along the slide
    (or along the plane's first axis without one). The true planes pass
    through the believed origin (moved by ``surface_offset``); the belief
    keeps the flat, untilted plane.
    """
    if reference not in REFERENCE_MODES:
        raise ValidationError(f"reference: accepted values are {REFERENCE_MODES}, got {reference!r}")
    if (reference == "depth") != (reference_depth is not None):
        raise ValidationError("reference_depth: give it (m) exactly when reference='depth'")
    k = jnp.asarray(plant_stiffness)
    if k.ndim != 1 or k.shape[0] < 1:
        raise ValidationError(f"plant_stiffness: expected shape (B,) with B >= 1, got {tuple(k.shape)}")
    km = k if model_stiffness is None else jnp.asarray(model_stiffness, k.dtype)
    if km.shape != k.shape:
        raise ValidationError(f"model_stiffness: expected shape {tuple(k.shape)}, got {tuple(km.shape)}")
    kv, kmv = _concrete(k), _concrete(km)
    if kv is not None and kmv is not None and not (
        np.all(np.isfinite(kv)) and np.all(kv > 0) and np.all(np.isfinite(kmv)) and np.all(kmv > 0)
    ):
        raise ValidationError("plant_stiffness, model_stiffness (N/m): accepted range is > 0 and finite, every entry")
    off = jnp.zeros_like(k) if surface_offset is None else jnp.asarray(surface_offset, k.dtype)
    if off.shape != k.shape:
        raise ValidationError(f"surface_offset: expected shape {tuple(k.shape)}, got {tuple(off.shape)}")
    if reference == "depth" and not (np.isfinite(reference_depth) and reference_depth > 0):
        raise ValidationError(f"reference_depth (m): accepted range is > 0 and finite, got {reference_depth}")
    base = scenario.plant
    f_d = desired_normal_force(scenario.reference, base.normal)
    tilt = jnp.zeros_like(k) if tilt is None else jnp.asarray(tilt, k.dtype)
    az = jnp.zeros_like(k) if tilt_azimuth is None else jnp.asarray(tilt_azimuth, k.dtype)
    for name, arr in (("tilt", tilt), ("tilt_azimuth", az)):
        if arr.shape != k.shape:
            raise ValidationError(f"{name}: expected shape {tuple(k.shape)}, got {tuple(arr.shape)}")
    slide = None if slide_velocity is None else jnp.asarray(slide_velocity, k.dtype)
    if slide is not None and slide.shape != (3,):
        raise ValidationError(f"slide_velocity (m/s): expected shape (3,), got {tuple(slide.shape)}")
    tangent = base.rotation[:, 0] if slide is None else slide
    up_axis = jnp.cross(base.normal, tangent)
    up_axis = up_axis / jnp.maximum(jnp.linalg.norm(up_axis), jnp.finfo(k.dtype).tiny)

    def plant_of(kk, e, angle, azimuth):
        env = base.replace(origin=base.origin + e * base.normal)
        in_plane = jnp.cos(azimuth) * base.rotation[:, 0] + jnp.sin(azimuth) * base.rotation[:, 1]
        rot = _rotation(up_axis, jnp.asarray(slope, k.dtype)) @ _rotation(in_plane, angle) @ env.rotation
        env = env.replace(rotation=rot)
        return contact_law(_with_normal_stiffness(env, kk), law, equivalent_stiffness=kk, force_reference=f_d)

    plants = jax.vmap(plant_of)(k, off, tilt, az)

    def belief_of(kk):
        lo, hi = (kk, kk) if belief_interval is None else belief_interval
        return interval_belief(_with_normal_stiffness(base, kk), lo, hi, belief_offset, law_exponent)

    beliefs = jax.vmap(belief_of)(km)
    if belief_interval is not None:
        from ..validation import check_belief

        check_belief(jax.tree_util.tree_map(lambda x: x[0], beliefs))
    ref = scenario.reference
    if reference == "fixed":
        refs = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k.shape[0],) + x.shape), ref)
    else:
        n, p_e = base.normal, base.origin
        p0 = ref.pose[:3]
        on_surface = p0 - n * jnp.dot(n, p0 - p_e)

        def place(kk):
            depth = f_d / kk if reference == "per_stiffness" else jnp.asarray(reference_depth, kk.dtype)
            return ref.replace(pose=ref.pose.at[:3].set(on_surface + n * depth))

        refs = jax.vmap(place)(km)
    if slide is not None:
        refs = refs.replace(velocity=refs.velocity.at[:, :3].set(slide[None, :]))
    return ContactBatch(plant=plants, belief=beliefs, reference=refs)


def _rotation(axis, angle):
    """Rodrigues: the rotation by ``angle`` (rad) about the unit ``axis``."""
    kx = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], axis.dtype)
    eye = jnp.eye(3, dtype=axis.dtype)
    return eye + jnp.sin(angle) * kx + (1.0 - jnp.cos(angle)) * (kx @ kx)


def batch_rollout(
    robot,
    params: ControllerParams,
    batch: ContactBatch,
    q0,
    qd0,
    *,
    config: ControllerConfig,
    steps: int,
    force_noise=None,
    engine: str = "auto",
    fused: bool | None = None,
    block: int | None = None,
    fields: tuple | None = None,
    loop=None,
    loop_seeds=None,
    fused_options=None,
    **kwargs,
) -> Trajectory:
    """:func:`~fccbf_jax.sim.rollout.rollout` vmapped over a :class:`ContactBatch`
    (each sample's plant, belief and reference). ``force_noise``: optional
    ``(B, steps, 3)``. Other keywords go to ``rollout`` (a ``schedule`` of
    gains is shared by every run).

    ``engine`` (:mod:`fccbf_jax.sim.engine`): ``"auto"`` (default) runs the
    whole batch as one generated C loop where that runs (the CPU with a C
    compiler, the ideal loop, no ``schedule``, no limits' QP), else as
    ``jax.vmap`` of the XLA loop; ``"fused"`` asks for the C loop (an error
    says why where it cannot run), ``"vmap"`` for XLA's. The C loop
    (:func:`fccbf_jax.jaxc.fused.fused_loop`, ``block`` examples per vector;
    the same numbers to rounding) has its reverse mode as two more: the
    gradient of a tuning loss costs a fraction of the ``jax.vmap`` one's. Its
    three C loops are built once per controller, arm and dtype (the first
    call takes seconds to minutes) and cached. ``remat`` has no effect on it
    (its reverse pass always recomputes one sample at a time). ``fused``
    (``True``/``False``): the older spelling of ``engine="fused"``/``"vmap"``.
    ``fused_options``: a :class:`fccbf_jax.jaxc.FusedOptions` (the C loop's
    vector width, vector math, FFI; static).

    ``fields``: the :class:`Trajectory` fields to record (default all); the
    others come back ``None``. The fused loop computes only what they need
    (a C loop's outputs are not pruned by XLA the way an unused ``jax.vmap``
    output is): :data:`~fccbf_jax.sim.metrics.MEASURE_FIELDS` for the measures
    of tuning and Monte Carlo. With ``jax.jit``, name ``fused``, ``block``,
    ``fields``, ``loop`` and ``fused_options`` static (:data:`BATCH_STATIC_ARGNAMES`).

    ``loop``: the robot's loop (a :class:`~fccbf_jax.sim.loop.LoopSpec`) around every run's plant, and
    ``loop_seeds`` ``(B,)`` int the seed of each run's dropped commands (default the run's index). The
    fused C loop runs the ideal loop only.
    """
    ideal = loop is None or loop.is_ideal
    if fields is not None:
        fields = tuple(fields)
        unknown = sorted(set(fields) - set(Trajectory._fields))
        if unknown or not fields:
            raise ValidationError(f"fields: a non-empty subset of {Trajectory._fields}, got {fields!r}")
    if fused is not None:                 # the older spelling
        engine = "fused" if fused else "vmap"
    if engine == "fused" and not ideal:
        raise ValidationError(f"batch_rollout(engine='fused') runs the ideal loop; the loop {loop.name!r} runs with "
                              "engine='vmap' (the jax.vmap loop; fccbf-jax montecarlo --engine vmap)")
    if engine == "fused" and limits_in_filter(config):
        raise ValidationError("config: batch_rollout(engine='fused') runs no filter QP (told torque, rate or joint "
                              "limits with limits_in_filter: a while loop the fused lanes do not evaluate); use "
                              "engine='vmap' (the jax.vmap loop) or limits_in_filter=False")
    from .engine import choose_engine, log_choice

    name, why = choose_engine(engine, loop=loop, schedule=kwargs.get("schedule"), config=config)
    log_choice(name, why, "batch_rollout")
    if name == "fused":
        return _fused_batch_rollout(robot, params, batch, q0, qd0, config=config, steps=steps,
                                    force_noise=force_noise, block=block, fields=fields, options=fused_options,
                                    **kwargs)

    if ideal:
        loop, loop_seeds = None, jnp.zeros(batch.size, jnp.int32)
    elif loop_seeds is None:
        loop_seeds = jnp.arange(batch.size, dtype=jnp.int32)

    def one(plant, belief, ref, noise, seed):
        tr = rollout(robot, params, belief, plant, ref, q0, qd0, config=config, steps=steps, force_noise=noise,
                     loop=loop, loop_seed=seed, engine="vmap", **kwargs)
        return tr if fields is None else _only(tr, fields)

    return jax.vmap(one)(batch.plant, batch.belief, batch.reference, force_noise, jnp.asarray(loop_seeds, jnp.int32))


def _traced_arm(robot, dt, dtype, n):
    """``None`` where the arm and ``dt`` are constants (closed over: the C code folds the arm's fixed
    geometry), else ``(robot, dt)`` with every leaf repeated for each of the ``n`` runs (batch-minor): a
    fused loop's body may close over constants only, so traced ones (``jax.jit`` over the arm) ride in
    its carry."""
    from ..validation import _concrete

    if all(_concrete(x) is not None for x in jax.tree_util.tree_leaves((robot, dt))):
        return None
    arm = (robot, jnp.asarray(dt, dtype))
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x)[..., None], jnp.shape(x) + (n,)), arm)


def fused_rollout(robot, params, belief, plant, reference, q0, qd0, *, config, steps, dt=1e-3,
                  integrator="euler", substeps=1, force_noise=None, fused_options=None) -> Trajectory:
    """One rollout as the fused C loop (a batch of one, scalar C): what
    :func:`~fccbf_jax.sim.rollout.rollout` runs with ``engine="fused"``."""
    one = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], tree)  # noqa: E731
    batch = ContactBatch(plant=one(plant), belief=one(belief), reference=one(reference))
    noise = None if force_noise is None else jnp.asarray(force_noise)[None]
    tr = _fused_batch_rollout(robot, params, batch, q0, qd0, config=config, steps=steps, force_noise=noise,
                              block=None, fields=None, dt=dt, integrator=integrator, substeps=substeps,
                              options=fused_options)
    return jax.tree_util.tree_map(lambda x: x[0], tr)


def _only(traj, fields):
    return traj._replace(**{f: None for f in Trajectory._fields if f not in fields})


def _fused_batch_setup(robot, params, batch, q0, qd0, config, steps, dt, integrator="euler", substeps=1):
    """What a fused loop over ``batch`` starts from (batch-minor): ``(n, dtype, plant_of, minor, carry0,
    gains)``, the inputs checked first. The gains ride in the carry, one copy per run: their cotangents
    accumulate there (and sum over the runs through the broadcast). ``plant_of(contact, arm)``: the plant of
    one run, ``arm`` the ``(robot, dt)`` of :func:`_traced_arm` (``None``: the constants closed over)."""
    from .plant import AnalyticPlant
    from .rollout import joint_arrays, loop_init
    from ..validation import check_rollout_inputs

    if int(steps) < 1:
        raise ValidationError(f"steps must be >= 1, got steps={steps}")
    n = batch.size
    q0, qd0 = joint_arrays(q0, qd0)
    first = jax.tree_util.tree_map(lambda x: x[0], batch)
    check_rollout_inputs(robot, params, first.belief, first.plant, first.reference, q0, qd0, dt, config)
    dtype = jnp.result_type(q0, qd0, params.barrier.a, float)
    q0, qd0 = jnp.asarray(q0, dtype), jnp.asarray(qd0, dtype)

    def plant_of(contact, arm=None):
        r, h = (robot, dt) if arm is None else arm
        return AnalyticPlant(robot=r, contact=contact, dt=jnp.asarray(h, dtype), integrator=integrator,
                             substeps=int(substeps))

    def minor(tree):  # batch-major to batch-minor
        return jax.tree_util.tree_map(lambda x: jnp.moveaxis(jnp.asarray(x), 0, -1), tree)

    carry0 = jax.vmap(lambda plane, ref: loop_init(plant_of(plane), params, config, ref, q0, qd0),
                      out_axes=-1)(batch.plant, batch.reference)
    gains = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x)[..., None], jnp.shape(x) + (n,)), params)
    return n, dtype, plant_of, minor, carry0, gains


def _fused_batch_rollout(robot, params, batch, q0, qd0, *, config, steps, force_noise, block, fields, dt=1e-3,
                         integrator="euler", substeps=1, remat=False, schedule=None, options=None):
    from ..jaxc import fused_loop
    from .rollout import check_integration, loop_step

    del remat  # the fused reverse pass recomputes each sample from its carry anyway
    if schedule is not None:
        raise ValidationError("batch_rollout(fused=True) takes no schedule; use fused=False for scheduled gains")
    check_integration(integrator, substeps)
    n, dtype, plant_of, minor, carry0, gains = _fused_batch_setup(robot, params, batch, q0, qd0, config, steps, dt,
                                                                  integrator, substeps)
    if force_noise is not None and tuple(jnp.shape(force_noise)) != (n, int(steps), 3):
        raise ValidationError(f"force_noise: expected shape {(n, int(steps), 3)}, got {tuple(jnp.shape(force_noise))}")
    xs = (jnp.broadcast_to(jnp.arange(int(steps), dtype=jnp.int32)[:, None], (int(steps), n)),
          None if force_noise is None else jnp.moveaxis(jnp.asarray(force_noise, dtype), 0, -1))

    arm = _traced_arm(robot, dt, dtype, n)

    def body(c, x):
        (p, plane, belief, ref, a), lc = c
        k, noise = x
        lc, rec = loop_step(plant_of(plane, a), p, belief, config, ref, lc, k, noise)
        return (c[0], lc), rec if fields is None else _only(rec, fields)

    carry = ((gains, minor(batch.plant), minor(batch.belief), minor(batch.reference), arm), carry0)
    _, recs = fused_loop(body, carry, xs, block=block, options=options)
    return jax.tree_util.tree_map(lambda y: jnp.moveaxis(y, -1, 0), recs)


#: :data:`~fccbf_jax.sim.rollout.STATIC_ARGNAMES` with :func:`batch_rollout`'s own static arguments
BATCH_STATIC_ARGNAMES = ("config", "steps", "integrator", "substeps", "remat", "engine", "fused", "block", "fields", "loop",
                         "fused_options")

#: :func:`batch_rollout` compiled, its static arguments (:data:`BATCH_STATIC_ARGNAMES`) already chosen: call it
#: as ``batch_rollout``; the arm, the batch and the gains are traced arguments (new values never recompile).
batch_rollout_jit = jax.jit(batch_rollout, static_argnames=BATCH_STATIC_ARGNAMES)


def batch_measures_on_the_fly(robot, params, batch: ContactBatch, q0, qd0, *, config, steps: int, dt=1e-3,
                              fused: bool = True, backend=None, block=None):
    """:func:`batch_measures` of the closed loop of every run of ``batch`` without its trajectory: each
    run's :class:`~fccbf_jax.sim.metrics.MeasureSums` ride in the loop's carry
    (:func:`~fccbf_jax.sim.metrics.measures_step` after every sample), so memory does not grow with
    ``steps``. ``fused=True`` runs the batch as one fused loop (:func:`fccbf_jax.jaxc.fused_scan`: one
    generated CUDA kernel on a GPU with nvcc, C on a CPU; ``backend``/``block`` as there), ``False``
    as ``jax.vmap`` of ``lax.fori_loop`` (the reference). The ideal loop, no sensor noise, no schedule:
    a fused scan takes no per-sample input. Returns batch-major :class:`~fccbf_jax.sim.metrics.Measures`."""
    from ..jaxc import fused_scan
    from .metrics import measure_sums_init, measures_of_sums, measures_step
    from .rollout import loop_step

    n, dtype, plant_of, minor, loop0, gains = _fused_batch_setup(robot, params, batch, q0, qd0, config, steps, dt)
    sums0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,)), measure_sums_init(dtype))
    args = (gains, minor(batch.plant), minor(batch.belief), minor(batch.reference),
            jnp.asarray(batch.force_desired, dtype))
    c0 = (args, loop0, sums0, jnp.zeros((n,), jnp.int32))

    def body(c):
        (p, plane, belief, ref, f_d), lc, sums, k = c
        lc, rec = loop_step(plant_of(plane), p, belief, config, ref, lc, k)
        sums = measures_step(sums, k, rec.force_normal, rec.pose, rec.gamma, rec.status, f_d, p.barrier.force_max,
                             ref.pose[:3], plane.normal, dt, ref.velocity[:3])
        return (c[0], lc, sums, k + 1)

    if fused:
        c = fused_scan(body, c0, int(steps), backend=backend, block=block)
    else:
        c = jax.vmap(lambda c: jax.lax.fori_loop(0, int(steps), lambda _, x: body(x), c),
                     in_axes=-1, out_axes=-1)(c0)
    return jax.vmap(lambda s: measures_of_sums(s, dt))(jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), c[2]))


def batch_measures(traj: Trajectory, batch: ContactBatch, force_max, dt):
    """:func:`~fccbf_jax.sim.metrics.rollout_measures` of each run of a batch
    rollout, with each sample's contact axis, ``F_d`` and reference position."""
    from .metrics import rollout_measures

    def one(tr, plant, ref, f_d):
        return rollout_measures(tr, f_d, force_max, ref.pose[:3], plant.normal, dt, ref.velocity[:3])

    return jax.vmap(one)(traj, batch.plant, batch.reference, batch.force_desired)
