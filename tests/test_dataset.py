"""agents/dataset.py: the family labels keep the constraints, sit below the best candidate, and
decode through the policy's own path."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from mk3s_gym.agents.dataset import (  # noqa: E402
    FAMILY_MARGIN_STEPS,
    FAMILY_MU2,
    FAMILY_VT_FACTORS,
    FamilyPrior,
    family_dataset,
    family_label,
)

from mk3s_gym.analytic import plannable_corner_velocity  # noqa: E402
from mk3s_gym.core import Settings, prepare, transition  # noqa: E402
from mk3s_gym.core.codec import V1_ACTION_SCALING, decode_action, unlerp_log  # noqa: E402
from mk3s_gym.tasks import V1_TASK_PARAMS, env_task_params, random_task  # noqa: E402
from mk3s_gym.verify import failed_checks  # noqa: E402

HALF_LOG = 0.5 * np.log(V1_ACTION_SCALING.vt_fraction[1] / V1_ACTION_SCALING.vt_fraction[0])
POLE_PRIOR = tuple(float(unlerp_log(m, 1.0, 1000.0)) for m in (1000.0, 50.0, 1000.0))
K_MAX = env_task_params("mk3s_gym/RandomPath-v1")[0]
PRIOR = FamilyPrior(0.8, 0.01, POLE_PRIOR, (0.3 / HALF_LOG, 2.0 / np.log(1000.0)))  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", [7, 123])
def test_the_label_keeps_the_constraints_and_sits_below_the_best_candidate(seed: int) -> None:
    task = random_task(seed, V1_TASK_PARAMS)
    obs, label, info = family_label(task, PRIOR, K_MAX, V1_ACTION_SCALING)
    assert obs.shape == (14 * K_MAX + 13,) and label.shape == (K_MAX + 3,)
    assert np.all(np.abs(label) <= 1.0)
    assert info["kept"] > 0 and info["c"] in FAMILY_VT_FACTORS and info["mu2"] in FAMILY_MU2
    best = FAMILY_VT_FACTORS.index(info["best_c"])
    assert FAMILY_VT_FACTORS.index(info["c"]) <= max(0, best - FAMILY_MARGIN_STEPS) or info["c"] == info["best_c"]
    # The label, decoded and projected as the policy does, is a run that keeps (5)-(7) and plans.
    st = decode_action(label, task, V1_ACTION_SCALING)
    assert st.poles.mu1 == pytest.approx(-1000.0) and st.poles.mu2 == pytest.approx(-info["mu2"], rel=1e-6)
    run = transition(prepare(task), Settings(plannable_corner_velocity(task, st.corner_velocity), st.poles))
    assert failed_checks(run) == ()


def test_the_dataset_is_the_same_for_any_worker_count() -> None:
    one = family_dataset([3, 4], PRIOR, V1_TASK_PARAMS, K_MAX, V1_ACTION_SCALING, workers=1)
    two = family_dataset([3, 4], PRIOR, V1_TASK_PARAMS, K_MAX, V1_ACTION_SCALING, workers=2)
    np.testing.assert_array_equal(one.actions, two.actions)
    np.testing.assert_array_equal(one.obs, two.obs)
