"""The tuning problem: one scenario, one controller, a batch of contact
conditions, and a cost; its loss and gradient are built once and shared.

The loss is a risk measure (``risk``: the mean, the CVaR of the worst
``cvar_alpha`` fraction, or the worst run) over the batch of
:func:`tuning.costs.total_cost` of :func:`fccbf_jax.sim.rollout` (through
:func:`fccbf_jax.batch_rollout`, vmapped over stiffness: one compiled call
for the whole batch), with the force limit of the cost ``limit_margin`` N
below ``F_max`` if the user asks for a margin. Gradients are taken
with the *smooth* projection (``barrier_smoothing > 0`` m/s^2) so that they
flow while the constraint is inactive; :meth:`TuningProblem.exact` gives the
same gains with the exact projection, on which results are reported.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

import fccbf_jax as fj
from fccbf_jax import ValidationError
from fccbf_jax.sim.batch import StiffnessDistribution, batch_measures, batch_rollout, contact_batch, mismatched_stiffness
from fccbf_jax.sim.metrics import MEASURE_FIELDS
from fccbf_jax.control.controller import ControllerConfig

from .costs import TERMS, CostWeights, cost_terms, total_cost
from .params import DEFAULT_GROUPS, GROUPS, decode, decode_schedule, encode

__all__ = ["TuningProblem", "RISKS", "resolve_tune_engine"]

RISKS = ("mean", "cvar", "max")


def resolve_tune_engine(engine: str = "auto", loop=None, devices: int = 1, knots: int = 0,
                        what: str = "--engine") -> tuple:
    """``(engine, reason)`` for a tuning run (``fccbf-tune --engine``): as the Monte Carlo's
    (:func:`fccbf_jax.apps.montecarlo.resolve_engine`: the fused C loop on a CPU with a C compiler and the
    ideal loop), and the fused loop also needs one device and constant gains (no ``knots``)."""
    from fccbf_jax import ValidationError
    from fccbf_jax.apps.montecarlo import resolve_engine

    import jax

    name, why = resolve_engine(engine, loop, what=what)
    if name == "fused" and jax.default_backend() != "cpu":
        why = "the fused gradient is generated C for the CPU (the CUDA kernel has no reverse mode)"
        if engine == "fused":
            raise ValidationError(f"{what}=fused cannot run here: {why}; use {what}=vmap (or auto)")
        return "vmap", f"fused not available: {why}"
    if name == "fused" and (int(devices) != 1 or int(knots) != 0):
        why = f"the fused C loop runs one device and constant gains; this run has devices={devices}, knots={knots}"
        if engine == "fused":
            raise ValidationError(f"{what}=fused cannot run here: {why}; use {what}=vmap (or auto)")
        return "vmap", f"fused not available: {why}"
    if name == "fused":
        why = "a C compiler is found: each training batch and its gradient run as generated C loops"
    return name, why


@dataclasses.dataclass(frozen=True)
class TuningProblem:
    """Everything that defines the loss (hashable: jitted functions are cached per problem).

    ``scenario``: a paper scenario name (gains start from its values);
    ``robot``: the arm (a name of :data:`fccbf_jax.ROBOTS` or a URDF file),
    default the paper's Puma 560; ``tool``: its tool link (required with a
    URDF file; default: a packaged arm's flange or TCP).
    ``controller``: ``"fcscc_ndob"`` (observer) or ``"fcscc"`` (force sensor).
    ``batch_size`` stiffnesses are drawn stratified from ``distribution``
    with ``seed`` (fixed across steps unless ``resample``). ``mismatch``: the
    controller assumes ``K (1 + U(-m, m))``. ``horizon``: steps at 1 kHz.
    ``barrier_smoothing`` (m/s^2) and ``contact_smoothing`` (m) are used for
    the gradient only. ``remat``: ``jax.checkpoint`` the scan body (less
    memory, a little more time). ``engine`` (:mod:`fccbf_jax.sim.engine`):
    ``"auto"`` (default) runs each batch and its gradient as generated C
    loops on the CPU where they run (``batch_rollout(engine="fused")``: a C
    compiler, the ideal loop, no ``knots``, one device), else ``jax.vmap``;
    ``"fused"`` or ``"vmap"`` ask for one. ``fused`` (``True``/``False``) is
    the older spelling; after construction it holds the choice made. ``singular_damping``, ``singular_rcond``:
    damped least squares near singularities (see
    :class:`fccbf_jax.ControllerConfig`; 0 = the paper's exact ``J^-1``). The
    paper's start pose passes the Puma's wrist singularity; without damping
    some low-stiffness runs diverge there, whatever the gains. The damping
    factor is not differentiated (it comes from the LU pivots, which carry no
    gradient): in the samples where it is engaged the gradient treats it as a
    constant, so gradients are exact only where damping is off (the
    finite-difference tests run with ``singular_damping=0``).

    What the controller is told (:mod:`fccbf_jax.control.belief`): ``barrier``
    (``"paper"`` or ``"robust"``); ``model_stiffness`` (one fixed belief for
    every training surface, N/m; ``None``: the true one, or ``mismatch``);
    ``belief_interval`` (the robust barrier's ``[K_lo, K_hi]``; ``None``: the
    distribution's range); ``surface_offset_std`` (m, the training surfaces'
    position error) with ``belief_offset`` (the robust barrier's bound;
    ``None``: 3 std); ``noise_std`` and ``bias`` (N, the force sensor's,
    drawn once per training run); ``force_margin`` (N, the robust barrier's
    starting margin; tune it with the ``"margin"`` group).

    The objective: ``risk`` over the batch's run costs (``"mean"``;
    ``"cvar"``: the mean of the worst ``ceil(cvar_alpha B)`` runs;
    ``"max"``); ``limit_margin`` (N): the cost's force terms (``excess``,
    ``peak``) count force above ``F_max - limit_margin``, so tuned gains keep
    that margin. ``knots > 0``: tune gain schedules (every tuned group gets
    ``knots`` values over the horizon, :func:`tuning.params.decode_schedule`).
    ``resample``: a fresh batch of surfaces (and sensor noise) every step.
    The compiled loss is shared by problems that differ only in ``seed`` or
    ``resample`` (the training draws are inputs).
    """

    scenario: str = "experiment"
    robot: str = "puma560"
    tool: str | None = None
    controller: str = "fcscc_ndob"
    metric: str = "task"
    distribution: StiffnessDistribution = StiffnessDistribution()
    batch_size: int = 16
    reference: str = "per_stiffness"
    mismatch: float = 0.0
    horizon: int = 3000
    barrier_smoothing: float = 0.05
    contact_smoothing: float = 0.0
    weights: CostWeights = CostWeights()
    tune: tuple = DEFAULT_GROUPS
    seed: int = 0
    resample: bool = False
    remat: bool = True
    singular_damping: float = 0.05
    singular_rcond: float = 0.01
    barrier: str = "paper"
    model_stiffness: float | None = None
    belief_interval: tuple | None = None
    surface_offset_std: float = 0.0
    belief_offset: float | None = None
    tilt_std: float = 0.0
    slope: float = 0.0
    slide_speed: float = 0.0
    noise_std: float = 0.0
    bias: float = 0.0
    force_margin: float = 0.0
    risk: str = "mean"
    cvar_alpha: float = 0.25
    limit_margin: float = 0.0
    knots: int = 0
    devices: int = 1
    fused: bool | None = None   # the older spelling of engine="fused" / "vmap"; set to the choice made
    loop: object = None     # the robot's loop around every run (fccbf_jax.sim.loop.LoopSpec; None: ideal), told
    engine: str = "auto"

    def __post_init__(self):
        if self.scenario not in fj.SCENARIOS:
            raise ValidationError(f"scenario: accepted values are {fj.SCENARIOS}, got {self.scenario!r}")
        if self.controller not in ("fcscc", "fcscc_ndob"):
            raise ValidationError(f"controller: accepted values are 'fcscc', 'fcscc_ndob', got {self.controller!r}")
        if int(self.batch_size) < 1 or int(self.horizon) < 1:
            raise ValidationError(f"batch_size and horizon: accepted range is >= 1, got {self.batch_size}, {self.horizon}")
        if not self.tune or set(self.tune) - set(GROUPS):
            raise ValidationError(f"tune: a non-empty subset of {GROUPS}, got {self.tune!r}")
        object.__setattr__(self, "tune", tuple(g for g in GROUPS if g in self.tune))
        if self.barrier not in fj.BARRIERS:
            raise ValidationError(f"barrier: accepted values are {fj.BARRIERS}, got {self.barrier!r}")
        if "margin" in self.tune and self.barrier != "robust":
            raise ValidationError("tune: the 'margin' group is the robust barrier's; use barrier='robust'")
        if self.belief_interval is None:
            object.__setattr__(self, "belief_interval", (self.distribution.low, self.distribution.high))
        object.__setattr__(self, "belief_interval", tuple(float(x) for x in self.belief_interval))
        if self.belief_offset is None:
            object.__setattr__(self, "belief_offset", 3.0 * float(self.surface_offset_std))
        from fccbf_jax.apps.montecarlo import check_draws

        check_draws(self.batch_size, self.noise_std, self.mismatch, model_stiffness=self.model_stiffness,
                    surface_offset_std=self.surface_offset_std, bias=self.bias, belief_interval=self.belief_interval,
                    belief_offset=self.belief_offset, steps=self.horizon)
        from fccbf_jax.sim.sharding import batch_mesh

        batch_mesh(int(self.devices))  # refuses a count outside 1..len(jax.devices())
        if int(self.batch_size) % int(self.devices):
            raise ValidationError(f"batch_size {self.batch_size}: must be a multiple of devices={self.devices} "
                                  "(each device runs an equal share of the batch)")
        from fccbf_jax.sim.loop import as_loop

        object.__setattr__(self, "loop", as_loop(self.loop))
        if self.fused is not None:     # the older spelling wins where given
            object.__setattr__(self, "engine", "fused" if self.fused else "vmap")
        if self.engine == "fused" and self.loop is not None:
            raise ValidationError(f"engine='fused' (--engine fused): the fused C loop runs the ideal loop only; the "
                                  f"loop {self.loop.name!r} runs with the jax.vmap loop (--engine vmap)")
        if self.engine == "fused" and (int(self.devices) != 1 or int(self.knots) != 0):
            raise ValidationError(f"engine='fused': runs the batch as one C loop on this host; it takes devices=1 "
                                  f"and knots=0, got devices={self.devices}, knots={self.knots}")
        name, _ = resolve_tune_engine(self.engine, self.loop, self.devices, self.knots, what="engine")
        object.__setattr__(self, "fused", name == "fused")
        if self.risk not in RISKS:
            raise ValidationError(f"risk: accepted values are {RISKS}, got {self.risk!r}")
        if not 0 < float(self.cvar_alpha) <= 1:
            raise ValidationError(f"cvar_alpha: accepted range is (0, 1], got {self.cvar_alpha}")
        f_max = float(self.scene.params[self.controller].barrier.force_max)
        if not 0 <= float(self.limit_margin) < f_max:
            raise ValidationError(f"limit_margin (N): accepted range is [0, F_max = {f_max:g}), got {self.limit_margin}")
        if int(self.knots) < 0 or int(self.knots) > self.horizon:
            raise ValidationError(f"knots: accepted range is 0 (constant gains) to horizon = {self.horizon}, "
                                  f"got {self.knots}")
        for name in ("barrier_smoothing", "contact_smoothing", "singular_damping", "force_margin"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"{name}: accepted range is >= 0 and finite, got {v}")
        from fccbf_jax.validation import check_number

        for flag, v, lo, hi in (("--tilt-std (deg)", self.tilt_std, 0.0, 30.0), ("--slope (deg)", self.slope, -30.0, 30.0),
                                ("--slide-speed (m/s)", self.slide_speed, 0.0, 1.0)):
            check_number(flag, v, lo, hi)      # the Monte Carlo's ranges (MonteCarloSpec)

    # -- what the problem is built from -------------------------------------------------
    @functools.cached_property
    def scene(self) -> fj.Scenario:
        if self.tool is None and not self.robot.endswith(".urdf"):
            return fj.paper_scenario(self.scenario, robot=self.robot)
        from fccbf_jax.robots.registry import load_robot

        return fj.paper_scenario(self.scenario, robot=load_robot(self.robot, self.tool))

    @property
    def config(self) -> ControllerConfig:
        # the observer's status bits are not part of any cost: not computed while tuning
        from fccbf_jax.apps.loop_options import told_config

        cfg = fj.CONTROLLERS[self.controller].replace(metric=self.metric, singular_damping=self.singular_damping,
                                                      singular_rcond=self.singular_rcond, barrier=self.barrier,
                                                      observer_checks=False)
        return told_config(cfg, self.loop, robot=self.scene.robot)    # told the loop it is tuned behind

    @property
    def initial_params(self) -> fj.ControllerParams:
        """The paper's gains for this scenario and controller (exact projection),
        with the problem's starting force margin."""
        from fccbf_jax.control.robust import default_contact_force

        p = self.scene.params[self.controller]
        f_c = default_contact_force(self.config.force_source, self.noise_std, self.bias)
        dt = p.barrier.a.dtype
        return p.replace(barrier=p.barrier.replace(force_margin=jnp.asarray(self.force_margin, dt),
                                                   contact_force=jnp.asarray(f_c, dt)))

    @staticmethod
    def exact(params: fj.ControllerParams) -> fj.ControllerParams:
        return params.replace(barrier=params.barrier.replace(smoothing=jnp.zeros_like(params.barrier.smoothing)))

    def initial_theta(self, params: fj.ControllerParams | None = None) -> dict:
        return encode(params if params is not None else self.initial_params, self.tune, self.knots)

    def params_of(self, theta) -> fj.ControllerParams:
        """Exact-projection gains for ``theta`` (a schedule's: its first knot;
        see :meth:`schedule_of`)."""
        if self.knots:
            theta = {g: v[0] for g, v in theta.items()}
        return self.exact(decode(theta, self.initial_params))

    def schedule_of(self, theta, smoothing=0.0) -> fj.ControllerParams:
        """Per-sample gains of a schedule ``theta`` (``knots > 0``), exact projection by default."""
        if not self.knots:
            raise ValidationError("schedule_of: this problem tunes constant gains (knots = 0)")
        p = self.initial_params
        p = p.replace(barrier=p.barrier.replace(smoothing=self._smoothing(smoothing)))
        return decode_schedule(theta, p, self.horizon)

    @functools.cached_property
    def key(self) -> "TuningProblem":
        """The problem without its draws' seed: what the compiled loss depends on."""
        return dataclasses.replace(self, seed=0, resample=False, devices=1)

    def _place(self, tree):
        """``tree``'s batch axis split over :attr:`devices` devices (as it is for one)."""
        if int(self.devices) == 1:
            return tree
        from fccbf_jax.sim.sharding import batch_mesh, shard_batch

        return shard_batch(tree, batch_mesh(int(self.devices)))

    def training_batch(self, step: int = 0):
        """The contact conditions of optimiser step ``step`` (the same every step unless ``resample``)."""
        key = jax.random.fold_in(jax.random.key(self.seed), step if self.resample else 0)
        k1, k2, k3 = jax.random.split(key, 3)
        dtype = self.scene.q0.dtype
        k = self.distribution.stratified(k1, self.batch_size, dtype)
        if self.model_stiffness is not None:
            km = jnp.full_like(k, self.model_stiffness)
        else:
            km = mismatched_stiffness(k2, k, self.mismatch) if self.mismatch > 0 else k
        off = self.surface_offset_std * jax.random.normal(k3, k.shape, dtype) if self.surface_offset_std > 0 else None
        tilt = az = None
        if self.tilt_std > 0:      # a key of its own: the other draws stay those of the same seed
            kt1, kt2 = jax.random.split(jax.random.fold_in(key, 7))
            tilt = jnp.deg2rad(self.tilt_std) * jax.random.normal(kt1, k.shape, dtype)
            az = jax.random.uniform(kt2, k.shape, dtype, 0.0, 2.0 * jnp.pi)
        slide = None if self.slide_speed == 0 else self.slide_speed * self.scene.plant.rotation[:, 0]
        batch = contact_batch(self.scene, k, model_stiffness=km, reference=self.reference,
                              belief_interval=self.belief_interval, belief_offset=self.belief_offset,
                              surface_offset=off, tilt=tilt, tilt_azimuth=az, slope=np.deg2rad(self.slope),
                              slide_velocity=slide)
        if self.contact_smoothing > 0:
            s = jnp.asarray(self.contact_smoothing, dtype)
            sm = lambda env: env.replace(smoothing=jnp.broadcast_to(s, env.smoothing.shape))  # noqa: E731
            batch = batch.replace(plant=sm(batch.plant), belief=batch.belief.replace(surface=sm(batch.belief.surface)))
        return self._place(batch)

    def sensor_error(self, size: int, step: int = 0):
        """``(size, horizon, 3)`` force-sensor noise plus bias of the training runs
        (``None`` without noise and bias); the same realisation every step unless ``resample``."""
        if self.noise_std <= 0 and self.bias <= 0:
            return None
        dtype = self.scene.q0.dtype
        key = jax.random.fold_in(jax.random.key(self.seed), 1_000_003)
        k1, k2 = jax.random.split(jax.random.fold_in(key, step) if self.resample else key)
        noise = self.noise_std * jax.random.normal(k1, (size, self.horizon, 3), dtype)
        bias = jax.random.uniform(k2, (size, 1, 3), dtype, -self.bias, self.bias)
        return self._place(noise + bias)

    # -- the loss ---------------------------------------------------------------------
    def _smoothing(self, smoothing):
        dtype = self.scene.q0.dtype
        return jnp.asarray(self.barrier_smoothing if smoothing is None else smoothing, dtype)

    def per_run(self, theta, batch, smoothing=None, noise=None):
        """Cost, normalised terms and measures of each run of ``batch`` for ``theta``.

        ``smoothing``: projection smoothing (m/s^2; traced, so one compiled
        function serves the smooth and the exact projection); default: the problem's.
        ``noise``: the runs' ``(B, horizon, 3)`` sensor error; default
        :meth:`sensor_error` of step 0.
        """
        s = self.scene
        template = self.initial_params
        template = template.replace(barrier=template.barrier.replace(smoothing=self._smoothing(smoothing)))
        schedule = None
        if self.knots:
            schedule = decode_schedule(theta, template, self.horizon)
            p = jax.tree_util.tree_map(lambda x: x[0], schedule)
        else:
            p = decode(theta, template)
        noise = self.sensor_error(batch.size) if noise is None else noise
        traj = batch_rollout(s.robot, p, batch, s.q0, s.qd0, config=self.config, steps=self.horizon,
                             dt=s.dt, remat=self.remat, force_noise=noise, schedule=schedule, fused=self.fused,
                             fields=MEASURE_FIELDS, loop=self.loop)
        f_lim = p.barrier.force_max - self.limit_margin
        meas = batch_measures(traj, batch, f_lim, s.dt)

        def one(m, fd):
            terms = cost_terms(m, fd, f_lim, self.weights.tracking_norm)
            return total_cost(terms, self.weights, m.diverged), terms, m

        return jax.vmap(one)(meas, batch.force_desired)

    def aggregate(self, costs):
        """The risk measure over run costs (last axis)."""
        if self.risk == "mean":
            return jnp.mean(costs, axis=-1)
        if self.risk == "max":
            return jnp.max(costs, axis=-1)
        m = max(1, int(np.ceil(self.cvar_alpha * costs.shape[-1])))
        return jnp.mean(jax.lax.top_k(costs, m)[0], axis=-1)

    def loss(self, theta, batch, smoothing=None, noise=None):
        """``(risk over the runs' costs, aux)``; aux: mean terms, divergent runs, worst peak force,
        and each run's cost (``run_costs``, what the risk measure reduces)."""
        cost, terms, m = self.per_run(theta, batch, smoothing, noise)
        aux = {t: jnp.mean(terms[t]) for t in TERMS}
        aux["run_costs"] = cost
        aux["divergent"] = jnp.sum(m.diverged)
        aux["peak_max"] = jnp.max(jnp.where(m.diverged, -jnp.inf, m.peak_force))
        aux["contact_time_max"] = jnp.max(m.contact_time)
        return self.aggregate(cost), aux

    def _noise(self, batch, noise):
        return self.sensor_error(batch.size) if noise is None else noise

    def value_and_grad(self, theta, batch, smoothing=None, noise=None):
        """``((loss, aux), grad)`` by reverse mode; compiled once per distinct :attr:`key`."""
        return _compiled(self.key)["value_and_grad"](theta, batch, self._smoothing(smoothing), self._noise(batch, noise))

    def value(self, theta, batch, smoothing=None, noise=None):
        """``(loss, aux)``; ``smoothing=0`` for the exact projection."""
        return _compiled(self.key)["value"](theta, batch, self._smoothing(smoothing), self._noise(batch, noise))

    def run_costs(self, theta, batch, smoothing=None, noise=None):
        """``(B,)`` cost of each run (before the risk measure)."""
        return _compiled(self.key)["run_costs"](theta, batch, self._smoothing(smoothing), self._noise(batch, noise))

    def population_value(self, thetas, batch, smoothing=None, noise=None):
        """Loss of each of a stacked population of ``theta`` (leading axis), one vmapped call."""
        return _compiled(self.key)["population"](thetas, batch, self._smoothing(smoothing), self._noise(batch, noise))

    def to_dict(self) -> dict:
        # where and how it runs (devices, fused) is not part of what it computes
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("devices", "fused")}
        d["distribution"] = self.distribution.to_dict()
        d["weights"] = self.weights.to_dict()
        d["tune"] = list(self.tune)
        d["belief_interval"] = list(self.belief_interval)
        d["loop"] = None if self.loop is None else self.loop.to_dict()
        for name, default in (("tool", None), ("tilt_std", 0.0), ("slope", 0.0), ("slide_speed", 0.0),
                              ("loop", None)):
            if d[name] == default:   # as before the field existed: older checkpoints still resume
                del d[name]
        return d


@functools.lru_cache(maxsize=16)
def _compiled(problem: TuningProblem) -> dict:
    """Jitted loss functions, shared by every equal problem (tests, CLI, baselines)."""
    return {
        "value_and_grad": jax.jit(jax.value_and_grad(problem.loss, has_aux=True)),
        "value": jax.jit(problem.loss),
        "run_costs": jax.jit(lambda th, b, s, e: problem.per_run(th, b, s, e)[0]),
        "population": jax.jit(jax.vmap(lambda th, b, s, e: problem.loss(th, b, s, e)[0], in_axes=(0, None, None, None))),
    }
