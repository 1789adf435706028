"""RobustPath-v0, the plant of the core, the mismatch draws and ``mk3s tune --robust``.

References: RandomPath-v1 (the same env without a mismatch), single transitions (for the
batch over plants), the time-invariance of the servo (for the transport delay) and
independent re-simulation of tune's verification plants.
"""

from __future__ import annotations

import json
import math
import struct
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mk3s_gym
from mk3s_gym.cli import main
from mk3s_gym.config import experiment_task
from mk3s_gym.core import NOMINAL_PLANT, Plant, prepare, transition, transition_batch
from mk3s_gym.core.codec import V1_ACTION_SCALING, decode_action
from mk3s_gym.mismatch import ROBUST_V0_MISMATCH, MismatchParams, box_corners, draw_plants
from mk3s_gym.robust import check_fraction, robust_tune, verification_plants
from mk3s_gym.robust_headroom import plan_robust, robust_task, step_stats
from mk3s_gym.tasks import TEST_TASK_SEED, V1_TASK_PARAMS, random_task
from mk3s_gym.verify import failed_checks

ROBUST, RANDOM_V1 = "mk3s_gym/RobustPath-v0", "mk3s_gym/RandomPath-v1"
#: No mismatch: every plant nominal (two draws, to keep the steps cheap).
NONE = MismatchParams(0.0, (0,), 2)
FEW = settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _bytes(r: float) -> bytes:
    return struct.pack("d", r)


def _v1_task(i: int):  # type: ignore[no-untyped-def]
    return random_task(TEST_TASK_SEED + i, V1_TASK_PARAMS)


def _action(task, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    return decode_action(rng.uniform(-0.3, 0.6, 27), task, V1_ACTION_SCALING)


# --------------------------------------------------------------------------- the env


def test_robust_id_is_registered_with_a_vector_entry_point() -> None:
    assert mk3s_gym.ENV_IDS[-1] == ROBUST
    spec = gym.registry[ROBUST]
    assert spec.entry_point == "mk3s_gym.robust_env:RobustPathEnv"
    assert spec.vector_entry_point == "mk3s_gym.robust_env:RobustPathVectorEnv"
    env = gym.make(ROBUST).unwrapped
    v1 = gym.make(RANDOM_V1).unwrapped
    assert env.action_space == v1.action_space and env.observation_space == v1.observation_space
    assert env.mismatch == ROBUST_V0_MISMATCH and len(env.plants) == 8


@pytest.mark.parametrize("seed", [0, 11])
def test_without_mismatch_the_robust_env_is_random_path_v1_bit_for_bit(seed: int) -> None:
    env = gym.make(ROBUST, mismatch=NONE).unwrapped
    v1 = gym.make(RANDOM_V1).unwrapped
    rng = np.random.default_rng(seed)
    o1, i1 = env.reset(seed=seed)
    o2, i2 = v1.reset(seed=seed)
    assert o1.tobytes() == o2.tobytes() and i1 == i2
    for _ in range(2):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        s1, s2 = env.step(a), v1.step(a)
        assert s1[0].tobytes() == s2[0].tobytes() and _bytes(s1[1]) == _bytes(s2[1])
        assert json.dumps(s1[4]["metrics"], sort_keys=True) == json.dumps(s2[4]["metrics"], sort_keys=True)
        assert s1[4]["draw_rewards"] == [s2[1]] * 2
        for key in ("cost", "cost_terms", "reward_unpenalized", "action_clipped", "reward_terms", "executed"):
            assert s1[4][key] == s2[4][key], key
        env.reset()
        v1.reset()


def test_robust_step_scores_the_worst_draw() -> None:
    env = gym.make(ROBUST).unwrapped
    env.reset(options={"task_seed": TEST_TASK_SEED + 5})
    assert env.plants == draw_plants(TEST_TASK_SEED + 5)
    _, r, term, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert term and not trunc
    assert r == min(info["draw_rewards"]) == info["draw_rewards"][info["worst_draw"]]
    assert len(info["draw_rewards"]) == len(info["draw_satisfies"]) == len(info["draw_plants"]) == 8
    assert info["metrics"]["satisfies"] == info["draw_satisfies"][info["worst_draw"]]
    assert info["cost"] == max(info["draw_costs"]) >= 0.0
    assert (info["cost"] == 0.0) == all(all(d.values()) for d in info["draw_satisfies"])
    assert info["reward_unpenalized"] >= r
    # The same task and action give the same reward: the draws are the task's.
    env.reset(seed=123, options={"task_seed": TEST_TASK_SEED + 5})
    assert _bytes(env.step(np.zeros(env.action_space.shape, np.float32))[1]) == _bytes(r)


def test_robust_vector_env_equals_single_envs() -> None:
    n = 2
    venv = gym.make_vec(ROBUST, num_envs=n, vectorization_mode="vector_entry_point")
    singles = [gym.make(ROBUST).unwrapped for _ in range(n)]
    obs, _ = venv.reset(seed=4)
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=4 + i)[0] for i, e in enumerate(singles)]))
    a = np.random.default_rng(2).uniform(-1, 1, venv.action_space.shape).astype(np.float32)
    _, r, term, _, info = venv.step(a)
    assert term.all()
    for i, e in enumerate(singles):
        _, r1, *_, i1 = e.step(a[i])
        assert _bytes(r[i]) == _bytes(r1)
        assert info["final_info"]["max_contour_error_m"][i] == i1["metrics"]["max_contour_error_m"]
        assert info["final_info"]["cost"][i] == i1["cost"]
        assert info["final_info"]["reward_unpenalized"][i] == i1["reward_unpenalized"]
    venv.close()


def test_gymnasium_env_checker_passes_on_robust_path() -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ROBUST).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []


def test_robust_env_rejects_a_task_and_a_bad_mismatch() -> None:
    from mk3s_gym.robust_env import RobustPathEnv

    with pytest.raises(ValueError, match="task="):
        RobustPathEnv(task=experiment_task())
    with pytest.raises(ValueError, match="MismatchParams"):
        RobustPathEnv(mismatch=0.2)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- the plant in the core


def test_batch_over_plants_equals_single_calls() -> None:
    task = _v1_task(3)
    state = prepare(task)
    s = _action(task, np.random.default_rng(0))
    plants = draw_plants(TEST_TASK_SEED + 3)
    batch = transition_batch(state, [s] * len(plants), plants=plants)
    for b, p in zip(batch, plants):
        one = transition(state, s, plant=p)
        assert b.metrics == one.metrics and _bytes(b.reward) == _bytes(one.reward) and b.plant == p
    # The nominal plant is the plain transition.
    plain = transition(state, s)
    assert transition(state, s, plant=NOMINAL_PLANT).metrics == plain.metrics
    assert transition(state, s, plant=Plant((1.0,) * 3, (1.0,) * 3, 0)).metrics == plain.metrics


def test_a_gain_mismatch_changes_the_run_and_a_delay_only_shifts_it() -> None:
    task = experiment_task()
    state = prepare(task)
    from mk3s_gym.analytic import analytic_settings

    s = analytic_settings(task)[0]
    plain = transition(state, s)
    slow = transition(state, s, plant=Plant((0.8, 1.0, 1.0), (1.0, 1.0, 1.0), 0))
    assert slow.metrics.max_contour_error_m != plain.metrics.max_contour_error_m
    assert slow.reward != plain.reward
    late = transition(state, s, plant=Plant(delay_samples=2))
    assert math.isfinite(plain.metrics.cycle_time_s)
    assert late.metrics.cycle_time_s == pytest.approx(plain.metrics.cycle_time_s + 2 * task.servo.ts, rel=1e-12)
    assert late.metrics.max_contour_error_m == pytest.approx(plain.metrics.max_contour_error_m, rel=1e-9)
    assert late.metrics.saturated_fraction == plain.metrics.saturated_fraction
    # A run's arrays on a plant: the taught data is the compensator's, whatever the plant.
    np.testing.assert_array_equal(slow.run.u, plain.run.u)
    assert slow.run.metrics is slow.metrics


def test_plant_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="kp_scale"):
        Plant((1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="delay_samples"):
        Plant(delay_samples=-1)
    with pytest.raises(ValueError, match="plants for"):
        transition_batch(prepare(experiment_task()), [], plants=[NOMINAL_PLANT])


# --------------------------------------------------------------------------- the draws


@given(k=st.integers(0, 10**7), f=st.floats(0.0, 0.9))
@settings(max_examples=30, deadline=None)
def test_draws_are_a_function_of_the_seed_within_the_box(k: int, f: float) -> None:
    mm = MismatchParams(f, (0, 1, 2), 8)
    a, b = draw_plants(k, mm), draw_plants(k, mm)
    assert a == b and len(a) == 8
    for p in a:
        assert all(1 - f <= x <= 1 + f for x in (*p.kp_scale, *p.kv_scale))
        assert p.delay_samples in (0, 1, 2)
    if f > 0:
        assert draw_plants(k + 1, mm) != a
    assert all(p.nominal for p in draw_plants(k, MismatchParams(0.0, (0,), 8)))


def test_box_corners_are_sixteen_fixed_plants() -> None:
    c = box_corners(0.2, 2)
    assert len(set(c)) == 16 and all(p.delay_samples == 2 for p in c)
    assert {x for p in c for x in (*p.kp_scale, *p.kv_scale)} == {0.8, 1.2}
    assert verification_plants(0.2) == c
    with pytest.raises(ValueError):
        MismatchParams(fraction=1.0)
    for bad in (-0.1, 1.0, math.nan, True):
        with pytest.raises(ValueError):
            check_fraction(bad)


# --------------------------------------------------------------------------- robust margins


def test_step_stats_of_t_alone_is_the_nominal_transient_gain() -> None:
    from mk3s_gym.compensator import Poles
    from mk3s_gym.headroom import step_characteristics
    from mk3s_gym.robust_headroom import compensated_servo_polys

    for kv in (5.0, 20.0, 40.0):
        poles = Poles()
        tv, area, last = step_stats(*compensated_servo_polys(kv, poles))
        g, p = step_characteristics(kv, poles)
        assert tv == pytest.approx(g, rel=1e-3) and area == pytest.approx(p, rel=1e-2, abs=1e-6)
        assert last == pytest.approx(1.0, abs=1e-6)


def test_zero_fraction_leaves_the_task_alone() -> None:
    task = _v1_task(3)
    planned, margins = plan_robust(task, 0.0)
    assert planned is task and margins is None


@pytest.mark.parametrize("i", [0, 2, 5])
def test_robust_margins_bound_the_box_corners(i: int) -> None:
    """On the 16 box corners (no delay: it only shifts the run) the planned task does not saturate,
    and the contour error exceeds the nominal run's by at most the bound v_plan S + E_k."""
    from mk3s_gym.analytic import analytic_settings

    task, m = plan_robust(_v1_task(i), 0.2)
    assert m is not None and 0.0 < m.velocity_margin < 1.0 and 0.0 < m.accel_margin < 1.0
    bound = task.planning_rated_velocity * m.lag_sensitivity + m.transient_error
    assert bound <= 0.5 * task.tolerance * (1.0 + 1e-9) or not m.feasible
    state = prepare(task)
    s = analytic_settings(task)[0]
    nominal = transition(state, s)
    runs = transition_batch(state, [s] * 16, plants=box_corners(0.2, 0))
    assert all(o.metrics.satisfies["acceleration"] for o in [nominal, *runs])
    worst = max(o.metrics.max_contour_error_m for o in runs)
    assert worst - nominal.metrics.max_contour_error_m <= bound


def test_robust_env_plans_its_tasks_with_the_robust_margins_if_asked() -> None:
    nominal = gym.make(ROBUST).unwrapped
    nominal.reset(options={"task_seed": TEST_TASK_SEED + 4})
    env = gym.make(ROBUST, robust_margins=True).unwrapped
    v1 = gym.make(RANDOM_V1).unwrapped
    env.reset(options={"task_seed": TEST_TASK_SEED + 4})
    v1.reset(options={"task_seed": TEST_TASK_SEED + 4})
    planned = robust_task(v1.task, 0.2)
    assert env.task.to_dict() == planned.to_dict()
    assert (env.task.accel_margin, env.task.velocity_margin) == (planned.accel_margin, planned.velocity_margin)
    assert env.task.planning_rated_velocity < v1.task.planning_rated_velocity
    assert nominal.task.to_dict() == v1.task.to_dict()  # the default: RandomPath-v1's own plan


# --------------------------------------------------------------------------- tune --robust


@FEW
@given(i=st.integers(0, 400), f=st.sampled_from([0.0, 0.02, 0.2]))
def test_robust_settings_are_verified_on_their_plants_or_not_claimed(i: int, f: float) -> None:
    task = _v1_task(i)
    plants = verification_plants(f)
    sel, ver = robust_tune(task, f)
    assert ver.simulations in (16, 80) and ver.plants == plants
    if ver.simulations == 16:  # the proposal held on every plant: nothing was backed off
        assert ver.step == "proposed" and ver.verified == task.headroom.feasible and not ver.proposal_broken
    # Re-simulated one plant at a time: the claim holds exactly when every run keeps (5)-(7).
    state = prepare(task)
    again = [transition(state, ver.settings, plant=p) for p in plants]
    kept = all(not failed_checks(o) for o in again)
    assert ver.verified == (kept and task.headroom.feasible)
    assert [o.metrics for o in again] == [o.metrics for o in ver.outcomes] or ver.step != "proposed"


def test_tune_robust_writes_the_fraction_and_its_plants(tmp_path, capsys) -> None:
    code = main(["tune", "--robust", "0.02", "--out", str(tmp_path)])
    doc = json.loads((tmp_path / "settings.json").read_text())
    assert code == (0 if doc["verified"] else 3)
    rob = doc["robust"]
    assert doc["method"] == "analytic" and rob["fraction"] == 0.02
    assert len(rob["verification_plants"]) == 16 and rob["verified"] == doc["verified"]
    assert doc["simulations"] == rob["simulations"] and doc["seconds"] > 0
    # The task was planned with the robust margins, which settings.json records.
    task = robust_task(experiment_task(), 0.02)
    assert (
        rob["margins"]["accel_margin"] == task.accel_margin
        and rob["margins"]["velocity_margin"] == task.velocity_margin
    )
    assert rob["planning_rated_velocity_mps"] == task.planning_rated_velocity
    assert rob["planning_rated_velocity_mps"] <= rob["nominal_planning_rated_velocity_mps"]
    # The written settings keep (5)-(7) on every verification plant when tune says so.
    state = prepare(task)
    from mk3s_gym.compensator import Poles
    from mk3s_gym.core import Settings

    s = Settings(tuple(doc["corner_velocity"]), Poles(**doc["poles"]))
    runs = transition_batch(state, [s] * 16, plants=verification_plants(0.02))
    assert all(not failed_checks(o) for o in runs) == doc["verified"]


def test_tune_robust_that_cannot_hold_exits_3_with_one_line(tmp_path, capsys, monkeypatch) -> None:
    # Planned at the nominal margins (the lines at the nominal v_plan), the chapter's path cannot hold
    # on every +-20 % plant; with the robust margins it does.
    import mk3s_gym.robust_headroom

    monkeypatch.setattr(mk3s_gym.robust_headroom, "plan_robust", lambda task, fraction: (task, None))
    code = main(["tune", "--robust", "0.2", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3
    assert err[-1].startswith("mk3s: on ") and "verification plants" in err[-1]
    assert json.loads((tmp_path / "settings.json").read_text())["verified"] is False


@pytest.mark.parametrize(
    "args",
    [["--robust", "-0.1"], ["--robust", "1"], ["--robust", "nan"], ["--robust", "abc"], ["--robust", "inf"]],
)
def test_tune_robust_bad_fraction_exits_2_and_writes_nothing(tmp_path, capsys, args) -> None:
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exc:
        main(["tune", *args, "--out", str(out)])
    assert exc.value.code == 2
    assert "--robust" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("method", ["policy", "search"])
def test_tune_robust_with_another_method_exits_2_with_one_line(tmp_path, capsys, method) -> None:
    out = tmp_path / "out"
    assert main(["tune", "--robust", "0.1", "--method", method, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mk3s: error: --robust") and not out.exists()
