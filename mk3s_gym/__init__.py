"""mk3s-gym: realizable trajectories, feed-forward compensation and a saturating
servo for the Performer MK-3s arm (Munasinghe & Nakamura, 2006).

Units are SI throughout: m, s, rad.
"""

# First, before any compiled module: importing it stamps their cached kernels with all of them.
from . import numba_cache  # noqa: F401, I001
from .arm import ArmParams, fk, ik, jacobian, jdot_qd
from .compensator import Poles, closed_loop_tf, compensator_tf, design
from .config import ConfigError, Task, experiment_task, load_task
from .planner import PlannerInput, RealizableTrajectory, corner_speed_limit, plan
from .servo import ServoParams, ServoResponse, simulate

__version__ = "0.7.0"

import gymnasium as _gym  # noqa: E402

from .core.codec import V1_ACTION_SCALING as _V1_ACTION_SCALING  # noqa: E402
from .tasks import V1_TASK_PARAMS as _V1_TASK_PARAMS  # noqa: E402

#: Registered environment ids (one-step tuning episodes; see mk3s_gym.envs.Mk3sEnv): the v0 ids
#: first (their order is kept), then the v1 ids, then RobustPath-v0 (mk3s_gym.robust_env: RandomPath-v1's
#: tasks scored on the worst of 8 servos with mismatched gains).
ENV_IDS: tuple[str, ...] = (
    "mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0", "mk3s_gym/ChapterPath-v1", "mk3s_gym/RandomPath-v1",
    "mk3s_gym/RobustPath-v0",
)  # fmt: skip

# v1: each task's own margins, K sized to the tasks (24, or a ChapterPath task's corner count if more),
# v_t down to 0.2 % of v_plan.
_V1 = {"legacy_margins": False, "max_corners": None, "scaling": _V1_ACTION_SCALING}
# RobustPath-v0: its class fixes RandomPath-v1's arguments and the mismatch model.
_ENV_KWARGS: tuple[dict[str, object], ...] = (
    {}, {"random_tasks": True}, dict(_V1), {**_V1, "random_tasks": True, "task_params": _V1_TASK_PARAMS}, {},
)  # fmt: skip
#: Per id: the module of its env and vector env classes.
_ENTRY_POINTS: tuple[tuple[str, str], ...] = (
    *(("mk3s_gym.envs:Mk3sEnv", "mk3s_gym.envs:Mk3sVectorEnv"),) * 4,
    ("mk3s_gym.robust_env:RobustPathEnv", "mk3s_gym.robust_env:RobustPathVectorEnv"),
)  # fmt: skip

from .reference import normalized_score, reference_scores  # noqa: E402
from .reference import reward_threshold as _reward_threshold  # noqa: E402
from .safety import SafetyStepWrapper, cost_terms  # noqa: E402

# reward_threshold: the analytical settings' mean reward on the id's packaged test tasks
# (mk3s_gym.reference); None for an id without packaged scores.
for _env_id, _kwargs, (_entry, _vector_entry) in zip(ENV_IDS, _ENV_KWARGS, _ENTRY_POINTS, strict=True):
    if _env_id not in _gym.registry:
        _gym.register(id=_env_id, entry_point=_entry, vector_entry_point=_vector_entry, kwargs=_kwargs,
                      reward_threshold=_reward_threshold(_env_id, required=False))  # fmt: skip

__all__ = [
    "ENV_IDS", "ArmParams", "ConfigError", "PlannerInput", "Poles", "RealizableTrajectory", "SafetyStepWrapper",
    "ServoParams", "ServoResponse", "Task", "closed_loop_tf", "compensator_tf", "corner_speed_limit", "cost_terms",
    "design", "experiment_task", "fk", "ik", "jacobian", "jdot_qd", "load_task", "normalized_score", "plan",
    "reference_scores", "simulate",
]  # fmt: skip
