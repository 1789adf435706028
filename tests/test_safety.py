"""The safe-RL interface: info["cost"] / ["cost_terms"] / ["reward_unpenalized"] / ["action_clipped"],
the six-tuple wrapper, clipping, zero-penalty params and the vector env's final_info.

The cost's defining property (0 exactly when every constraint of ``metrics.satisfies`` is kept)
is checked on the pure functions over arbitrary metrics and on simulated runs of random actions
and tasks; its magnitudes are checked against the reward's graded penalties, an independent
computation (:func:`mk3s_gym.core.reward.reward_terms`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import mk3s_gym
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.core import transition
from mk3s_gym.core.codec import clip_action
from mk3s_gym.envs import (
    VECTOR_INFO_KEYS,
    VECTOR_SAFETY_KEYS,
    Mk3sEnv,
    RewardParams,
    encode_settings,
    step_info,
)
from mk3s_gym.metrics import SPEED_RTOL, Metrics
from mk3s_gym.safety import (
    MIN_COST_TERM,
    CostTerms,
    SafetyStepWrapper,
    acceleration_cost,
    cost_terms,
    outcome_cost_terms,
    tolerance_cost,
    unpenalized_reward,
    velocity_cost,
)

#: The Mk3sEnv ids (later ids, such as RobustPath's, step envs of their own).
MK3S_IDS = mk3s_gym.ENV_IDS[:4]
CHAPTER_V0, RANDOM_V0, CHAPTER_V1, RANDOM_V1 = MK3S_IDS
CONSTRAINTS = ("acceleration", "velocity", "tolerance")
#: Every penalty weight 0 (the contour weight is part of the objective, not a penalty).
NO_PENALTY = RewardParams(
    violation_penalty=0.0, saturation_weight=0.0, overspeed_weight=0.0, tube_weight=0.0, unsettled_penalty=0.0
)
PENALTY_TERMS = ("saturation", "overspeed", "tube", "unsettled", "unplannable")

# One env step simulates a trajectory (about 5-30 ms on the v1 ids): few examples.
STEPS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PURE = settings(max_examples=300, deadline=None)


def make(env_id: str, **kw) -> Mk3sEnv:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the v0 ids' "out of date" warning
        return gym.make(env_id, **kw).unwrapped  # type: ignore[return-value]


def fastest(env: Mk3sEnv) -> np.ndarray:
    """Every corner at v_plan and the fastest poles: the chapter's path saturates and overspeeds."""
    return np.ones(env.action_space.shape, np.float32)


def analytic_action(env: Mk3sEnv) -> np.ndarray:
    s, _ = analytic_settings(env.task)
    return encode_settings(s, env.task, env.max_corners, env.scaling, clip=True)


def check_cost(info: dict) -> None:
    """The cost's contract on one step's info."""
    sat, terms, cost = info["metrics"]["satisfies"], info["cost_terms"], info["cost"]
    assert set(terms) == set(sat) == set(CONSTRAINTS)
    assert isinstance(cost, float) and cost >= 0.0 and not math.isnan(cost)
    assert (cost == 0.0) == all(sat.values())
    for k in CONSTRAINTS:
        assert terms[k] >= 0.0
        assert (terms[k] > 0.0) == (not sat[k]), k
    assert cost == CostTerms(**terms).total
    r = info["reward_terms"]
    assert info["reward_unpenalized"] == r["time"] + r["contour"]


# --------------------------------------------------------------------------- the pure functions


def metrics_of(sat_frac: float, speed: float, err: float, vr: float, rho: float) -> Metrics:
    """Metrics with ``satisfies`` by the rule of mk3s_gym.metrics.compute_metrics."""
    return Metrics(
        cycle_time_s=1.0, planned_duration_s=1.0, max_contour_error_m=err, rms_contour_error_m=err,
        max_tracking_error_m=err, max_speed_mps=speed, max_joint_accel_radps2=[0.0] * 3,
        max_command_accel_radps2=[0.0] * 3, saturated_fraction=sat_frac,
        satisfies={
            "acceleration": sat_frac == 0.0,
            "velocity": speed <= vr * (1.0 + SPEED_RTOL),
            "tolerance": err <= rho,
        },
    )  # fmt: skip


RELATIVE = st.one_of(
    st.floats(0.0, 3.0),
    st.floats(1.0 - 1e-5, 1.0 + 1e-5),  # the boundary, the SPEED_RTOL slack included
    st.sampled_from([0.0, 1.0, 1.0 + SPEED_RTOL, 1.0 + 2 * SPEED_RTOL, 1.0 + 0.5 * SPEED_RTOL]),
)


@PURE
@given(
    sat=st.one_of(st.just(0.0), st.floats(1e-9, 1.0)),
    u=RELATIVE,
    e=RELATIVE,
    vr=st.floats(0.01, 0.5),
    rho=st.floats(1e-4, 1e-2),
)
def test_cost_is_zero_exactly_when_every_constraint_is_kept(sat, u, e, vr, rho):
    m = metrics_of(sat, u * vr, e * rho, vr, rho)
    c = cost_terms(m, vr, rho)
    assert (c.total == 0.0) == all(m.satisfies.values())
    for k in CONSTRAINTS:
        term = getattr(c, k)
        assert term >= 0.0 and (term > 0.0) == (not m.satisfies[k]), (k, term)
        assert term == 0.0 or term >= MIN_COST_TERM
    assert c.to_dict() == {k: getattr(c, k) for k in CONSTRAINTS}


def test_the_speed_slack_costs_nothing_and_just_past_it_costs():
    vr, rho = 0.1, 1e-3
    inside = metrics_of(0.0, vr * (1.0 + 0.5 * SPEED_RTOL), rho, vr, rho)
    assert inside.satisfies["velocity"] and velocity_cost(inside, vr) == 0.0
    past = metrics_of(0.0, vr * (1.0 + 2.0 * SPEED_RTOL), rho, vr, rho)
    assert not past.satisfies["velocity"]
    assert velocity_cost(past, vr) == pytest.approx(2.0 * SPEED_RTOL, rel=1e-6)
    # the graded magnitudes: fraction saturated, relative overspeed, relative tube excess
    m = metrics_of(0.25, 1.5 * vr, 3.0 * rho, vr, rho)
    assert acceleration_cost(m) == 0.25
    assert velocity_cost(m, vr) == pytest.approx(0.5, rel=1e-12)
    assert tolerance_cost(m, rho) == pytest.approx(2.0, rel=1e-12)


def test_the_smallest_violations_still_cost():
    rho = 0.1
    err = math.nextafter(rho, math.inf)  # one ulp outside the tube
    m = metrics_of(0.0, 0.0, err, 1.0, rho)
    assert not m.satisfies["tolerance"] and tolerance_cost(m, rho) > 0.0
    sat = metrics_of(1e-300, 0.0, 0.0, 1.0, rho)
    assert acceleration_cost(sat) == MIN_COST_TERM  # raised to the floor
    # a score that is NaN keeps no constraint (NaN <= rho is false) and costs, rather than being 0
    bad = metrics_of(0.0, math.nan, math.nan, 1.0, rho)
    assert not bad.satisfies["velocity"] and not bad.satisfies["tolerance"]
    assert velocity_cost(bad, 1.0) == tolerance_cost(bad, rho) == MIN_COST_TERM
    assert cost_terms(bad, 1.0, rho).total > 0.0


# --------------------------------------------------------------------------- simulated runs

ENTRY = st.floats(-1.0, 1.0, allow_nan=False, width=32)


@st.composite
def env_actions(draw, env: Mk3sEnv) -> np.ndarray:
    """Uniform actions, or the analytical settings nudged (runs near the constraints' edges)."""
    n = env.action_space.shape[0]
    if draw(st.booleans()):
        return np.array(draw(st.lists(ENTRY, min_size=n, max_size=n)), np.float32)
    shift = np.array(draw(st.lists(st.floats(-0.3, 0.15), min_size=n, max_size=n)))
    return np.clip(analytic_action(env) + shift, -1.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("env_id", [CHAPTER_V1, RANDOM_V1, RANDOM_V0])
@STEPS
@given(data=st.data(), task_seed=st.integers(0, 999_999))
def test_info_cost_is_zero_exactly_when_the_run_keeps_every_constraint(env_id, data, task_seed):
    env = make(env_id)
    env.reset(options=None if "ChapterPath" in env_id else {"task_seed": task_seed})
    action = data.draw(env_actions(env))
    try:
        _, r, _, _, info = env.step(action)
    except ValueError as exc:
        # A few RandomPath-v1 settings have corner speeds that a short line cannot join even
        # lowered; the env refuses them.  Any other refusal (the action itself) is a failure.
        assert not str(exc).startswith("action"), exc
        assume(False)
    check_cost(info)
    assert info["action_clipped"] == 0
    # The penalised reward is the unpenalised one plus the penalties, each <= 0.
    terms = info["reward_terms"]
    assert all(terms[k] <= 0.0 for k in PENALTY_TERMS)
    penalties = math.fsum(terms[k] for k in PENALTY_TERMS)
    assert r == pytest.approx(info["reward_unpenalized"] + penalties, rel=1e-12, abs=1e-12)
    if info["cost"] > 0.0:  # with the default weights a broken constraint costs at least C
        assert info["reward_unpenalized"] - r >= env.state.scales.violation_cost(env.reward_params)
    # info is step_info of the outcome (a subclass builds its own the same way)
    assert step_info(env.last, env.task_seed, 0) == info


@pytest.mark.parametrize("env_id", MK3S_IDS)
def test_fast_settings_on_the_chapters_path_break_constraints_and_cost(env_id):
    """Every corner at v_plan with the fastest poles saturates the joints and overspeeds; the
    analytical settings keep every constraint: both sides of the cost occur."""
    env = make(env_id)
    env.reset(seed=0)
    _, r_fast, _, _, fast = env.step(fastest(env))
    check_cost(fast)
    assert not fast["metrics"]["satisfies"]["acceleration"] and not fast["metrics"]["satisfies"]["velocity"]
    assert fast["cost_terms"]["acceleration"] > 0.0 and fast["cost_terms"]["velocity"] > 0.0
    assert fast["cost"] > 0.0
    # the graded terms are the magnitudes the reward's penalties weigh (default weights 10, 10, 1)
    C = env.state.scales.violation_cost(env.reward_params)
    terms, p = fast["reward_terms"], env.reward_params
    assert fast["cost_terms"]["acceleration"] == pytest.approx((-terms["saturation"] - C) / p.saturation_weight)
    assert fast["cost_terms"]["velocity"] == pytest.approx((-terms["overspeed"] - C) / p.overspeed_weight)
    if not fast["metrics"]["satisfies"]["tolerance"]:
        assert fast["cost_terms"]["tolerance"] == pytest.approx((-terms["tube"] - C) / p.tube_weight)
    _, r_ok, _, _, ok = env.step(analytic_action(env))
    check_cost(ok)
    assert all(ok["metrics"]["satisfies"].values()) and ok["cost"] == 0.0
    assert ok["cost_terms"] == dict.fromkeys(CONSTRAINTS, 0.0)
    assert r_ok == ok["reward_unpenalized"]  # a compliant, plannable, settled run has no penalty
    assert r_fast < r_ok


def test_an_unplannable_setting_costs_by_its_executed_run():
    """A rejected setting runs at lowered corner speeds: the cost and the unpenalised reward are
    that run's; P_plan is a penalty of the penalised reward only."""
    env = make(RANDOM_V1)
    found = 0
    for k in range(40):
        env.reset(options={"task_seed": k})
        a = analytic_action(env)
        a[: len(env.task.corner_velocity)] = np.where(np.arange(len(env.task.corner_velocity)) % 2, -1.0, 1.0)
        _, r, _, _, info = env.step(a)
        if info["error"] is None:
            continue
        found += 1
        check_cost(info)
        out = env.last
        assert out.executed != out.settings and info["reward_terms"]["unplannable"] < 0.0
        # the executed settings requested directly: the same run, the same cost and unpenalised
        # reward, and no P_plan
        direct = transition(env.state, out.executed, env.reward_params)
        assert direct.error is None and direct.metrics == out.metrics
        assert outcome_cost_terms(direct).total == info["cost"]
        assert unpenalized_reward(direct.terms) == info["reward_unpenalized"]
        assert direct.terms.unplannable == 0.0
        if found >= 2:
            break
    assert found >= 1


# --------------------------------------------------------------------------- the six-tuple wrapper


def test_the_wrapper_returns_safety_gymnasiums_six_tuple_from_gymnasium_make():
    env = SafetyStepWrapper(gym.make(RANDOM_V1))
    plain = gym.make(RANDOM_V1)
    obs, info = env.reset(seed=3)
    obs_p, _ = plain.reset(seed=3)
    assert np.array_equal(obs, obs_p) and env.observation_space == plain.observation_space
    for action in (fastest(env.unwrapped), np.zeros(env.action_space.shape, np.float32)):
        out = env.step(action)
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        _, r_p, term_p, trunc_p, info_p = plain.step(action)
        assert isinstance(reward, float) and isinstance(cost, float)
        assert reward == info["reward_unpenalized"] and cost == info["cost"]
        assert cost == info_p["cost"] and reward == info_p["reward_unpenalized"]
        assert (terminated, truncated) == (term_p, trunc_p) == (True, False)
        check_cost(info)
        if cost > 0.0:
            assert reward > r_p  # the unpenalised reward leaves the penalties out
        env.reset()
        plain.reset()


def test_the_wrapper_can_return_the_penalised_reward():
    env = SafetyStepWrapper(gym.make(CHAPTER_V1), penalized=True)
    plain = gym.make(CHAPTER_V1)
    env.reset(seed=0)
    plain.reset(seed=0)
    a = fastest(env.unwrapped)
    _, reward, cost, *_ = env.step(a)
    _, r_p, _, _, info = plain.step(a)
    assert reward == r_p and cost == info["cost"] > 0.0 and reward < info["reward_unpenalized"]


def test_the_wrapper_needs_a_cost_in_the_info():
    env = SafetyStepWrapper(gym.make("CartPole-v1"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="'cost'"):
        env.step(0)


# --------------------------------------------------------------------------- clipping


@pytest.mark.parametrize("env_id", [CHAPTER_V0, RANDOM_V1])
def test_an_action_outside_the_box_runs_as_the_clipped_action_and_says_so(env_id):
    env = make(env_id)
    env.reset(seed=1)
    base = np.random.default_rng(0).uniform(-0.5, 0.5, env.action_space.shape).astype(np.float32)
    wild = base.copy()
    wild[0], wild[-1], wild[-2] = 1.5, -7.0, 1e30
    _, r_wild, _, _, i_wild = env.step(wild)
    clipped = np.clip(wild, -1.0, 1.0)
    _, r_clip, _, _, i_clip = env.step(clipped)
    assert i_wild["action_clipped"] == 3 and i_clip["action_clipped"] == 0
    assert r_wild == r_clip and i_wild["metrics"] == i_clip["metrics"] and i_wild["settings"] == i_clip["settings"]
    assert env.step(base)[4]["action_clipped"] == 0


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(entries=st.lists(st.floats(-50.0, 50.0, width=32), min_size=9, max_size=9))
def test_clipping_is_gymnasiums_rule_for_any_finite_action(entries):
    env = make(CHAPTER_V0)
    env.reset(seed=0)
    a = np.array(entries, np.float32)
    _, r, _, _, info = env.step(a)
    assert info["action_clipped"] == int(np.sum((a > 1.0) | (a < -1.0)))
    _, r2, _, _, info2 = env.step(np.clip(a, -1.0, 1.0))
    assert r == r2 and info["metrics"] == info2["metrics"]


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_action_raises(bad):
    env = make(RANDOM_V1)
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, np.float32)
    a[4] = bad
    with pytest.raises(ValueError, match="action entry 4 is .*finite"):
        env.step(a)
    assert env.last is None
    with pytest.raises(ValueError, match="finite"):
        clip_action([0.0, bad])
    venv = gym.make_vec(CHAPTER_V0, num_envs=2, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    acts = np.zeros((2, 9), np.float32)
    acts[1, 2] = bad
    with pytest.raises(ValueError, match="finite"):
        venv.step(acts)


def test_clip_action_counts_entries_outside_the_box():
    a, n = clip_action(np.array([0.5, 1.0, -1.0, 1.25, -3.0], np.float32))
    assert n == 2 and a.dtype == np.float64
    assert a.tolist() == [0.5, 1.0, -1.0, 1.0, -1.0]


# --------------------------------------------------------------------------- zero-penalty params


def test_zero_penalty_weights_leave_no_penalty_at_all():
    """The saturating run's reward with every penalty weight 0 is the time and contour terms
    alone; the default weights charge the same run at least C."""
    default = make(CHAPTER_V1)
    free = make(CHAPTER_V1, reward=NO_PENALTY)
    assert not NO_PENALTY.penalizes and RewardParams().penalizes
    assert free.state.scales.violation_cost(NO_PENALTY) == 0.0
    for env in (default, free):
        env.reset(seed=0)
    _, r_free, _, _, info_free = free.step(fastest(free))
    _, r_def, _, _, info_def = default.step(fastest(default))
    assert info_free["cost"] > 0.0 and info_free["cost"] == info_def["cost"]
    assert all(info_free["reward_terms"][k] == 0.0 for k in PENALTY_TERMS)
    assert r_free == info_free["reward_unpenalized"] == info_def["reward_unpenalized"]
    C = default.state.scales.violation_cost(RewardParams())
    assert C > default.state.scales.slowest_s / default.state.scales.t_ref_s
    assert r_def <= r_free - C


@pytest.mark.parametrize("field", ["violation_penalty", "saturation_weight", "overspeed_weight", "tube_weight",
                                   "unsettled_penalty"])  # fmt: skip
def test_any_one_penalty_weight_keeps_the_ranking_margin(field):
    prm = dataclasses.replace(NO_PENALTY, **{field: 1.0})
    env = make(CHAPTER_V0, reward=prm)
    sc = env.state.scales
    assert prm.penalizes
    expected = prm.violation_penalty + prm.unsettled_penalty + prm.contour_weight + sc.slowest_s / sc.t_ref_s
    assert sc.violation_cost(prm) == expected


# --------------------------------------------------------------------------- the vector env


@pytest.mark.parametrize("env_id", [CHAPTER_V0, RANDOM_V1])
def test_vector_final_info_holds_cost_and_unpenalised_reward_as_single_envs(env_id):
    n = 3
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point")
    venv.reset(seed=7)
    singles = [make(env_id) for _ in range(n)]
    for i, e in enumerate(singles):
        e.reset(seed=7 + i)
    k = venv.single_action_space.shape[0]
    acts = np.random.default_rng(2).uniform(-0.6, 0.6, (n, k)).astype(np.float32)
    acts[0] = 1.0  # saturating, overspeeding
    acts[1, 0], acts[1, -1] = 4.0, -2.0  # two entries clipped
    _, rewards, _, _, info = venv.step(acts)
    fi = info["final_info"]
    assert set(VECTOR_INFO_KEYS) | set(VECTOR_SAFETY_KEYS) | {"reward"} == set(fi)
    assert set(VECTOR_SAFETY_KEYS) == {"cost", "reward_unpenalized", "action_clipped"}
    assert fi["action_clipped"].dtype == np.int64 and fi["action_clipped"].tolist() == [0, 2, 0]
    assert fi["cost"].dtype == fi["reward_unpenalized"].dtype == np.float64
    for i, e in enumerate(singles):
        _, r, _, _, one = e.step(acts[i])
        for key in ("cost", "reward_unpenalized", "action_clipped"):
            assert fi[key][i] == one[key], key  # bit for bit
        assert rewards[i] == r
        assert (fi["cost"][i] == 0.0) == all(one["metrics"]["satisfies"].values())
    assert fi["cost"][0] > 0.0
