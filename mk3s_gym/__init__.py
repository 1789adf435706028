"""mk3s-gym: realizable trajectories, feed-forward compensation and a saturating
servo for the Performer MK-3s arm (Munasinghe & Nakamura, 2006).

Units are SI throughout: m, s, rad.
"""

from .arm import ArmParams, fk, ik, jacobian, jdot_qd
from .compensator import Poles, closed_loop_tf, compensator_tf, design
from .config import ConfigError, Task, experiment_task, load_task
from .planner import PlannerInput, RealizableTrajectory, corner_speed_limit, plan
from .servo import ServoParams, ServoResponse, simulate

__version__ = "0.1.0"

__all__ = [
    "ArmParams", "ConfigError", "PlannerInput", "Poles", "RealizableTrajectory", "ServoParams",
    "ServoResponse", "Task", "closed_loop_tf", "compensator_tf", "corner_speed_limit", "design",
    "experiment_task", "fk", "ik", "jacobian", "jdot_qd", "load_task", "plan", "simulate",
]  # fmt: skip
