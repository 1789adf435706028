"""mk3s-gym: realizable trajectories, feed-forward compensation and a saturating
servo for the Performer MK-3s arm (Munasinghe & Nakamura, 2006).

Units are SI throughout: m, s, rad.
"""

from .arm import ArmParams, fk, ik, jacobian, jdot_qd
from .compensator import Poles, closed_loop_tf, compensator_tf, design
from .config import ConfigError, Task, experiment_task, load_task
from .planner import PlannerInput, RealizableTrajectory, corner_speed_limit, plan
from .servo import ServoParams, ServoResponse, simulate

__version__ = "0.5.0"

import gymnasium as _gym  # noqa: E402

#: Registered environment ids (one-step tuning episodes; see mk3s_gym.envs.Mk3sEnv).
ENV_IDS: tuple[str, ...] = ("mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0")

for _env_id, _kwargs in zip(ENV_IDS, ({}, {"random_tasks": True})):
    if _env_id not in _gym.registry:
        _gym.register(
            id=_env_id,
            entry_point="mk3s_gym.envs:Mk3sEnv",
            vector_entry_point="mk3s_gym.envs:Mk3sVectorEnv",
            kwargs=_kwargs,
        )

__all__ = [
    "ENV_IDS", "ArmParams", "ConfigError", "PlannerInput", "Poles", "RealizableTrajectory", "ServoParams",
    "ServoResponse", "Task", "closed_loop_tf", "compensator_tf", "corner_speed_limit", "design",
    "experiment_task", "fk", "ik", "jacobian", "jdot_qd", "load_task", "plan", "simulate",
]  # fmt: skip
