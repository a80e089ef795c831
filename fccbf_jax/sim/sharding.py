"""Batches spread over every device: a one-axis mesh and leading-axis sharding.

A batch of rollouts (a Monte Carlo chunk, a tuning batch) is one vmapped,
jitted call; placing its inputs with a :class:`jax.sharding.NamedSharding`
over a mesh of all devices makes XLA run each device's share of the batch
there (the rollouts are independent; a loss's mean becomes one all-reduce). No
device loops: the same jitted function serves one device and many.

* :func:`batch_mesh` -- the mesh (axis ``"batch"``) of the local devices, or
  of every process's devices after ``jax.distributed.initialize()``;
* :func:`shard_batch` -- every leaf's leading axis split over the mesh
  (the batch size must be a multiple of the device count:
  :func:`padded_size`);
* :func:`replicate` -- a copy on every device (gains, the robot model).

Several hosts: call ``jax.distributed.initialize(...)`` in every process
(same program, same seed), then ``batch_mesh()`` spans all of them; each
process passes the whole (identical) batch and keeps only its devices' rows
(:func:`shard_batch` builds the global array from each process's share).
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..validation import ValidationError

__all__ = ["BATCH_AXIS", "batch_mesh", "shard_batch", "replicate", "padded_size"]

BATCH_AXIS = "batch"


def batch_mesh(devices: int | list | None = None) -> Mesh:
    """A mesh with one axis, ``"batch"``, over ``devices``: a list of devices,
    a count (the first ``devices`` of ``jax.devices()``) or ``None`` (all)."""
    every = jax.devices()
    if devices is None:
        chosen = every
    elif isinstance(devices, int):
        if not 1 <= devices <= len(every):
            raise ValidationError(f"devices: accepted range is 1..{len(every)} (the devices JAX sees), got {devices}")
        chosen = every[:devices]
    else:
        chosen = list(devices)
        if not chosen:
            raise ValidationError("devices: an empty list")
    return Mesh(np.asarray(chosen), (BATCH_AXIS,))


def padded_size(n: int, mesh: Mesh) -> int:
    """The smallest multiple of the mesh's device count that holds ``n`` runs."""
    d = mesh.devices.size
    return int(math.ceil(int(n) / d) * d)


def _put(x, sharding):
    x = np.asarray(x) if not isinstance(x, jax.Array) else x
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    host = np.asarray(x)  # every process holds the whole batch; each fills its own devices' shards
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def shard_batch(tree, mesh: Mesh):
    """``tree`` with every leaf's leading (batch) axis split over ``mesh``'s devices.

    Every leaf must have the same leading size, a multiple of the device count.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    sizes = {int(np.shape(leaf)[0]) for leaf in leaves if np.ndim(leaf) > 0}
    if any(np.ndim(leaf) == 0 for leaf in leaves) or len(sizes) != 1:
        raise ValidationError(f"batch: every leaf needs the same leading (batch) axis, got sizes {sorted(sizes)}"
                              + (" and scalars" if any(np.ndim(leaf) == 0 for leaf in leaves) else ""))
    (size,) = sizes
    d = mesh.devices.size
    if size % d:
        raise ValidationError(f"batch size {size}: must be a multiple of the {d} devices of the mesh "
                              f"(pad it to {padded_size(size, mesh)})")
    spec = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return jax.tree_util.tree_map(lambda x: _put(x, spec), tree)


def replicate(tree, mesh: Mesh):
    """``tree`` with a copy of every leaf on each of ``mesh``'s devices."""
    spec = NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(lambda x: _put(x, spec), tree)
