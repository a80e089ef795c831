"""Batches of contact conditions: environment stiffness drawn from a
distribution, the reference placed for each, and the controller's (possibly
wrong) belief about the stiffness.

A :class:`ContactBatch` is a pytree whose leaves carry a leading batch axis;
:func:`batch_rollout` vmaps the one :func:`~fccbf_jax.rollout.rollout` over it
(the caller jits, as for ``rollout``)::

    dist = fj.StiffnessDistribution(100.0, 2000.0, "log-uniform")
    k = dist.sample(jax.random.key(0), 256)
    batch = fj.contact_batch(scenario, k)                    # model = plant, reference at F_d
    run = jax.jit(fj.batch_rollout, static_argnames=fj.STATIC_ARGNAMES)
    traj = run(scenario.robot, params, batch, scenario.q0, scenario.qd0, config=cfg, steps=3000)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .controller import ControllerConfig, ControllerParams
from .environment import PlaneContact
from .impedance import Reference
from .rollout import Trajectory, rollout
from .validation import ValidationError, _concrete

__all__ = [
    "DISTRIBUTIONS",
    "REFERENCE_MODES",
    "StiffnessDistribution",
    "ContactBatch",
    "contact_batch",
    "batch_rollout",
    "mismatched_stiffness",
    "batch_measures",
]

DISTRIBUTIONS = ("log-uniform", "uniform")
#: ``"per_stiffness"``: reference ``F_d / K_model`` past the surface (the
#: F_d position the controller expects); ``"fixed"``: the scenario's reference.
REFERENCE_MODES = ("per_stiffness", "fixed")


@dataclasses.dataclass(frozen=True)
class StiffnessDistribution:
    """Normal stiffness of the plant (N/m), uniform or log-uniform on ``[low, high]``."""

    low: float = 100.0
    high: float = 2000.0
    kind: str = "log-uniform"

    def __post_init__(self):
        if self.kind not in DISTRIBUTIONS:
            raise ValidationError(f"stiffness distribution kind: accepted values are {DISTRIBUTIONS}, got {self.kind!r}")
        if not (np.isfinite(self.low) and np.isfinite(self.high)) or self.low <= 0 or self.high < self.low:
            raise ValidationError(
                f"stiffness range (N/m): accepted is 0 < low <= high < inf, got low={self.low}, high={self.high}"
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
class ContactBatch:
    """Plant, controller model and reference per sample (leading batch axis)."""

    plant: PlaneContact
    model: PlaneContact
    reference: Reference

    @property
    def size(self) -> int:
        return int(self.plant.stiffness.shape[0])

    @property
    def plant_stiffness(self) -> jax.Array:
        return self.plant.stiffness[:, 2]

    @property
    def model_stiffness(self) -> jax.Array:
        return self.model.stiffness[:, 2]

    @property
    def force_desired(self) -> jax.Array:
        """``(B,)`` ``F_d`` along each sample's contact axis (N)."""
        return jnp.einsum("bi,bi->b", self.plant.rotation[:, :, 2], self.reference.force[:, :3])


def _with_normal_stiffness(env: PlaneContact, k) -> PlaneContact:
    return env.replace(stiffness=env.stiffness.at[2].set(k))


def contact_batch(
    scenario,
    plant_stiffness,
    *,
    model_stiffness=None,
    reference: str = "per_stiffness",
) -> ContactBatch:
    """Batch of contact conditions built on ``scenario`` (its plane, its reference).

    ``plant_stiffness``: ``(B,)`` true normal stiffness (N/m).
    ``model_stiffness``: ``(B,)`` what the controller assumes (default: the
    true one). ``reference``: one of :data:`REFERENCE_MODES`; with
    ``"per_stiffness"`` the reference position is moved along the contact
    normal to ``F_d / K_model`` past the surface, keeping its tangential part.
    """
    if reference not in REFERENCE_MODES:
        raise ValidationError(f"reference: accepted values are {REFERENCE_MODES}, got {reference!r}")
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
    base = scenario.plant
    plants = jax.vmap(lambda kk: _with_normal_stiffness(base, kk))(k)
    models = jax.vmap(lambda kk: _with_normal_stiffness(base, kk))(km)
    ref = scenario.reference
    if reference == "fixed":
        refs = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k.shape[0],) + x.shape), ref)
    else:
        n, p_e = base.normal, base.origin
        p0 = ref.pose[:3]
        f_d = jnp.dot(n, ref.force[:3])  # F_d along the contact axis (N)
        on_surface = p0 - n * jnp.dot(n, p0 - p_e)

        def place(kk):
            return ref.replace(pose=ref.pose.at[:3].set(on_surface + n * (f_d / kk)))

        refs = jax.vmap(place)(km)
    return ContactBatch(plant=plants, model=models, reference=refs)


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
    **kwargs,
) -> Trajectory:
    """:func:`~fccbf_jax.rollout.rollout` vmapped over a :class:`ContactBatch`
    (``params.env_model`` is replaced by each sample's model). ``force_noise``:
    optional ``(B, steps, 3)``. Other keywords go to ``rollout``."""

    def one(plant, model, ref, noise):
        return rollout(robot, params.replace(env_model=model), plant, ref, q0, qd0,
                       config=config, steps=steps, force_noise=noise, **kwargs)

    return jax.vmap(one)(batch.plant, batch.model, batch.reference, force_noise)


def batch_measures(traj: Trajectory, batch: ContactBatch, force_max, dt):
    """:func:`~fccbf_jax.metrics.rollout_measures` of each run of a batch
    rollout, with each sample's contact axis, ``F_d`` and reference position."""
    from .metrics import rollout_measures

    def one(tr, plant, ref, f_d):
        return rollout_measures(tr, f_d, force_max, ref.pose[:3], plant.normal, dt)

    return jax.vmap(one)(traj, batch.plant, batch.reference, batch.force_desired)
