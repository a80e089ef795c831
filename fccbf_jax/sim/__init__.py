"""The simulation side: plants and closed-loop rollouts.

:mod:`.plant` (the plant interface of the closed loop, and the analytic
plant: a robot model and a contact law), :mod:`.rollout` (one closed loop on
``lax.scan`` for every plant), :mod:`.batch` (vmapped batches over surfaces), :mod:`.metrics`
(per-rollout measures), :mod:`.loop` (a robot's loop around any plant) and
:mod:`.mjx_plant` (MuJoCo MJX as an independent plant; needs ``mujoco-mjx``).
A batched loop as one generated C loop or GPU kernel is the compiler package's,
:mod:`fccbf_jax.jaxc`.
"""

from .batch import BATCH_STATIC_ARGNAMES, ContactBatch, StiffnessDistribution, batch_rollout, contact_batch
from .metrics import rollout_measures, summarize
from .plant import AnalyticPlant, Observation, Plant
from .rollout import (LOOP_STATIC_ARGNAMES, STATIC_ARGNAMES, LoopCarry, Trajectory, closed_loop, loop_init, loop_step,
                      rollout)

__all__ = ["BATCH_STATIC_ARGNAMES", "ContactBatch", "StiffnessDistribution", "batch_rollout", "contact_batch", "rollout_measures",
           "summarize", "AnalyticPlant", "Observation", "Plant", "LOOP_STATIC_ARGNAMES", "STATIC_ARGNAMES",
           "Trajectory", "closed_loop", "rollout", "LoopCarry", "loop_init", "loop_step"]
