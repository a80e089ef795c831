"""The simulation side: plants and closed-loop rollouts.

:mod:`.rollout` (the analytic plant: a robot model and a contact law, on
``lax.scan``), :mod:`.batch` (vmapped batches over surfaces), :mod:`.metrics`
(per-rollout measures) and :mod:`.mjx_plant` (MuJoCo MJX as an independent
plant; needs ``mujoco-mjx``).
"""

from .batch import ContactBatch, StiffnessDistribution, batch_rollout, contact_batch
from .metrics import rollout_measures, summarize
from .rollout import STATIC_ARGNAMES, Trajectory, rollout

__all__ = ["ContactBatch", "StiffnessDistribution", "batch_rollout", "contact_batch", "rollout_measures",
           "summarize", "STATIC_ARGNAMES", "Trajectory", "rollout"]
