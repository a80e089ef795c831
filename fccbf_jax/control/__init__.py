"""The controller side: what runs on the robot, for any arm.

Task-space state (:mod:`.task`), the impedance law (:mod:`.impedance`), the
FCCBF barrier and its closed-form projection (:mod:`.fccbf`, the robust
barrier in :mod:`.robust`; the exact solver of the filter's QP with more
rows than one, :mod:`.qp`), the disturbance observer (:mod:`.ndob`), what
the controller believes about the surface (:mod:`.belief`) and the
controller's init/step (:mod:`.controller`). Everything takes the robot's
dynamic quantities (:class:`TaskState`) as inputs: no module here imports a
robot model (a test checks it).
"""

from .belief import EnvironmentBelief, exact_belief, interval_belief
from .controller import (
                         BARRIERS,
                         FORCE_SOURCES,
                         ControllerConfig,
                         ControllerParams,
                         ControllerState,
                         ControlOutput,
                         controller_init,
                         controller_step,
)
from .fccbf import (
                         BarrierParams,
                         fccbf_constraint,
                         project_halfspace,
                         projection_direction,
)
from .impedance import (
                         ImpedanceGains,
                         NullSpaceGains,
                         Reference,
                         impedance_torque,
                         nullspace_torque,
)
from .ndob import ObserverParams, ObserverState
from .task import TaskState, task_state, task_state_from_geometric

__all__ = ["EnvironmentBelief", "exact_belief", "interval_belief", "BARRIERS", "FORCE_SOURCES", "ControlOutput",
           "ControllerConfig", "ControllerParams", "ControllerState", "controller_init", "controller_step",
           "BarrierParams", "fccbf_constraint", "project_halfspace", "projection_direction", "ImpedanceGains",
           "NullSpaceGains", "Reference", "impedance_torque", "nullspace_torque", "ObserverParams", "ObserverState",
           "TaskState", "task_state", "task_state_from_geometric"]
