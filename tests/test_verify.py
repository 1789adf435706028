"""Verified settings (mk3s_gym.verify): a proposal is simulated and backed off toward the analytical
settings until constraints (5)-(7) hold; ``mk3s tune --method policy`` writes only what was verified."""

from __future__ import annotations

import csv
import dataclasses
import json
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mk3s_gym.analytic import analytic_settings
from mk3s_gym.cli import SUMMARY_COLUMNS, TuneJob, main, tune_task
from mk3s_gym.compensator import Poles
from mk3s_gym.config import Task, experiment_task
from mk3s_gym.core import Settings, prepare, transition
from mk3s_gym.core.functional import corner_speeds_plan, transition_batch
from mk3s_gym.corner_policy import CornerPolicy, random_corner_policy
from mk3s_gym.io import taught_data_csv
from mk3s_gym.policy import SHIPPED_POLICY_V0, MlpPolicy, load_policy
from mk3s_gym.tasks import V1_TASK_PARAMS, WIDE_TASK_PARAMS, random_task
from mk3s_gym.verify import (
    MAX_SIMULATIONS,
    PLANNABLE,
    STEP_UP,
    backoff,
    backoff_weights,
    broken_constraints,
    failed_checks,
    step_up,
    verify_settings,
)

#: 9 waypoints, 7 corners: more than a v0 (6-corner) policy takes.
ZIGZAG = "waypoints: [" + ", ".join(
    f"[{0.30 + 0.01 * i:.2f}, {-0.12 + 0.03 * i:.2f}, {0.19 if i % 2 else 0.15:.2f}]" for i in range(9)
) + "]\nrated_velocity: 0.1\ntolerance: 1.0e-3\n"  # fmt: skip

SLOW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                      HealthCheck.filter_too_much])  # fmt: skip


@lru_cache(maxsize=1)
def shipped() -> MlpPolicy:
    policy = load_policy(SHIPPED_POLICY_V0)
    assert isinstance(policy, MlpPolicy)
    return policy


def random_policy(seed: int, scale: float) -> MlpPolicy | CornerPolicy:
    """Random weights ``N(0, scale^2 / fan_in)``: an odd seed gives a corner policy (any corner count), an
    even one the first shipped MLP's shapes (biases ``N(0, scale^2)``; at most 6 corners)."""
    if seed % 2:
        return random_corner_policy(seed, hidden=16, scale=scale)
    base = shipped()
    rng = np.random.default_rng(seed)
    ws = tuple(rng.normal(0.0, scale / np.sqrt(w.shape[1]), w.shape) for w in base.weights)
    bs = tuple(rng.normal(0.0, scale, b.shape) for b in base.biases)
    return dataclasses.replace(base, weights=ws, biases=bs, meta={"algo": "random"})


@lru_cache(maxsize=64)
def task_of(kind: str, seed: int) -> Task:
    if kind == "chapter":
        return experiment_task()
    if kind == "v0":
        return random_task(seed)
    if kind == "v1":
        return random_task(seed, V1_TASK_PARAMS)
    return random_task(seed, WIDE_TASK_PARAMS)  # per-joint gains and limits, other sample times


def fits(policy: MlpPolicy | CornerPolicy, task: Task) -> bool:
    """The policy takes the task's corner count (a corner policy takes any)."""
    return policy.max_corners is None or len(task.corner_velocity) <= policy.max_corners


def keeps(metrics_satisfies: dict[str, bool]) -> bool:
    return all(metrics_satisfies.values())


tasks = st.one_of(
    st.just(("chapter", 0)),
    st.tuples(st.sampled_from(["v0", "wide", "v1"]), st.integers(0, 10**6)),
)
policies = st.tuples(st.integers(0, 2**32 - 1), st.sampled_from([1.0, 3.0, 10.0]))


# ----------------------------------------------------------------------------- the rule, unit level


def test_backoff_weights_are_evenly_spaced_up_to_the_fallback() -> None:
    assert backoff_weights(1) == ()
    assert backoff_weights(2) == (1.0,)
    assert backoff_weights(MAX_SIMULATIONS) == (1 / 3, 2 / 3, 1.0)
    for n in range(2, 9):
        w = backoff_weights(n)
        assert len(w) == n - 1 and w[-1] == 1.0 and all(0 < a < b for a, b in zip(w, w[1:]))
    for bad in (0, -1, 2.0, True):
        with pytest.raises(ValueError, match="max_simulations"):
            backoff_weights(bad)  # type: ignore[arg-type]


def test_backoff_is_geometric_in_log_space_and_exact_at_its_ends() -> None:
    p = Settings((0.04, 0.001), Poles(-10.0, -1000.0, -30.0))
    a = Settings((0.01, 0.004), Poles(-200.0, -10.0, -30.0))
    assert backoff(p, a, 0.0) is p and backoff(p, a, 1.0) is a
    mid = backoff(p, a, 0.5)
    assert mid.corner_velocity == pytest.approx((0.02, 0.002), rel=1e-12)
    assert mid.poles.as_tuple() == pytest.approx((-np.sqrt(2000.0), -100.0, -30.0), rel=1e-12)
    for w in (1e-9, 0.25, 0.75, 1 - 1e-9):
        s = backoff(p, a, w)
        for x, lo, hi in zip(s.corner_velocity + s.poles.as_tuple(), p.corner_velocity + p.poles.as_tuple(),
                             a.corner_velocity + a.poles.as_tuple()):  # fmt: skip
            assert min(lo, hi) <= x <= max(lo, hi)
    with pytest.raises(ValueError, match="corner velocities"):
        backoff(p, Settings((0.01,), a.poles), 0.5)


# ----------------------------------------------------------------------------- verify_settings


def test_a_proposal_that_keeps_the_constraints_is_returned_after_one_simulation() -> None:
    task = experiment_task()
    proposed = shipped().settings(task)

    def never() -> Settings:
        raise AssertionError("the fallback is computed only when the proposal breaks a constraint")

    v = verify_settings(task, proposed, fallback=never)
    assert v.verified and v.simulations == 1 and v.step == "proposed" and v.weight == 0.0
    assert v.settings == proposed and v.outcome.settings == proposed and v.proposal_broken == ()
    assert keeps(v.outcome.metrics.satisfies) and v.seconds > 0


def test_a_broken_proposal_backs_off_to_settings_that_keep_the_constraints() -> None:
    task = experiment_task()
    fast = Settings((task.planning_rated_velocity,) * 2, Poles(-1000.0, -1000.0, -1000.0))
    calls = []

    def analytic() -> Settings:
        calls.append(1)
        return analytic_settings(task)[0]

    v = verify_settings(task, fast, fallback=analytic)
    assert v.proposal_broken and set(v.proposal_broken) <= {"acceleration", "velocity", "tolerance"}
    assert calls == [1] and v.simulations == MAX_SIMULATIONS
    assert v.verified and keeps(v.outcome.metrics.satisfies)
    assert v.step in ("fallback", "back-off w=0.33", "back-off w=0.67")
    # Only the proposal: checked, never changed.
    one = verify_settings(task, fast, max_simulations=1)
    assert one.simulations == 1 and not one.verified and one.settings == fast and one.step == "proposed"
    # A last resort that breaks a constraint too: it is what is returned, not verified.
    slow_poles = Settings((task.planning_rated_velocity * 0.9,) * 2, Poles(-1.0, -1.0, -1.0))
    last = verify_settings(task, fast, fallback=lambda: slow_poles)
    assert not last.verified and last.step == "fallback" and last.settings == slow_poles
    assert broken_constraints(last.outcome) and last.simulations == MAX_SIMULATIONS
    # The default fallback is the analytical settings.
    assert verify_settings(task, fast, max_simulations=2).settings == analytic_settings(task)[0]


def test_a_back_off_step_that_beats_the_analytical_settings_wins() -> None:
    """The proposal is built so that w = 1/3 lands on the search tuner's settings on the chapter's path
    (they keep the constraints with a higher reward than the analytical ones); the proposal breaks them."""
    task = experiment_task()
    a = analytic_settings(task)[0]
    target = Settings((0.01567, 0.01618), Poles(-506.3, -74.2, -27.2))
    k = 1.5  # S_w = P^(1-w) A^w = target at w = 1/3
    proposed = Settings(
        tuple(t**k / x ** (k - 1) for t, x in zip(target.corner_velocity, a.corner_velocity)),
        Poles(*(-(abs(t) ** k) / abs(x) ** (k - 1) for t, x in zip(target.poles.as_tuple(), a.poles.as_tuple()))),
    )
    v = verify_settings(task, proposed)
    assert v.proposal_broken and v.verified and v.simulations == MAX_SIMULATIONS
    assert v.step == "back-off w=0.33" and v.weight == 1 / 3 and v.settings == backoff(proposed, a, 1 / 3)
    assert v.settings.corner_velocity == pytest.approx(target.corner_velocity, rel=1e-12)
    assert v.outcome.reward > transition(prepare(task), a).reward


@SLOW
@given(task=tasks, seed=st.integers(0, 2**16), ups=st.lists(st.floats(1.001, 1.3), min_size=1, max_size=3))
def test_step_ups_win_only_when_they_keep_the_checks_and_score_higher(task, seed, ups) -> None:
    """Beside a proposal that keeps the checks, the step-ups that plan are simulated; the result is the
    best-scoring run of those that keep (5)-(7) and plan as requested, and it is that run bit for bit."""
    t = task_of(*task)
    pol = dataclasses.replace(random_corner_policy(seed, hidden=8, scale=0.3), plannable=True)
    p = pol.settings(t)
    v = verify_settings(t, p, step_ups=ups)
    base = transition(prepare(t), p)
    plain = verify_settings(t, p)
    if failed_checks(base):  # the step-ups are dropped: the plain rule's result
        assert v.settings == plain.settings and v.step == plain.step
        return
    vp = t.planning_rated_velocity
    planned: list[float] = []  # the step-ups that plan, that v_plan does not cap to an earlier candidate
    for f in ups:
        c = step_up(p, f, vp)
        if c not in [p] + [step_up(p, g, vp) for g in planned] and corner_speeds_plan(t, c.corner_velocity):
            planned.append(f)
    assert v.simulations == 1 + len(planned)
    runs = transition_batch(prepare(t), [p] + [step_up(p, f, vp) for f in planned])
    kept = [r for r in runs if not failed_checks(r)]
    assert v.outcome.reward == max(r.reward for r in kept) >= base.reward
    assert not failed_checks(v.outcome) and v.weight == 0.0
    if v.step == "proposed":
        assert v.settings == p
    else:
        f = planned[[f"step-up x{f:.3f}" for f in planned].index(v.step)]
        assert v.settings == step_up(p, f, vp)
        assert all(0 < x <= vp for x in v.settings.corner_velocity)
    assert v.verified == t.headroom.feasible


def test_step_ups_default_and_bad_factors() -> None:
    task = experiment_task()
    a = analytic_settings(task)[0]
    assert STEP_UP and all(f > 1 for f in STEP_UP)
    assert verify_settings(task, a).simulations == 1  # no step-up unless asked
    for bad in (1.0, 0.9, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="step-up factor"):
            verify_settings(task, a, step_ups=(bad,))


@SLOW
@given(task=tasks, policy=policies, n=st.integers(1, 6))
def test_simulations_never_exceed_the_bound(task, policy, n) -> None:
    t = task_of(*task)
    assume(fits(random_policy(*policy), t))
    calls = []

    def analytic() -> Settings:
        calls.append(1)
        return analytic_settings(t)[0]

    v = verify_settings(t, random_policy(*policy).settings(t), fallback=analytic, max_simulations=n)
    assert v.simulations == (1 if not v.proposal_broken else n) <= n
    assert len(calls) == (1 if v.proposal_broken and n > 1 else 0)


@SLOW
@given(task=tasks, policy=policies)
def test_random_weights_are_verified_or_the_last_resort_breaks_a_constraint(task, policy) -> None:
    t = task_of(*task)
    assume(fits(random_policy(*policy), t))
    proposed = random_policy(*policy).settings(t)
    v = verify_settings(t, proposed)
    assert 1 <= v.simulations <= MAX_SIMULATIONS
    kept = keeps(v.outcome.metrics.satisfies) and v.outcome.error is None  # (5)-(7), and planned as requested
    assert v.verified == (kept and t.headroom.feasible)
    assert v.proposal_broken == failed_checks(transition(prepare(t), proposed))
    if not kept:  # nothing kept the constraints: the analytical settings, the last resort
        assert v.step == "analytical" and v.outcome.settings == analytic_settings(t)[0]
    # The result is exactly what was simulated: a fresh run of the returned settings is the same run.
    fresh = transition(prepare(t), v.settings)
    assert fresh.metrics == v.outcome.metrics and fresh.executed == v.settings == v.outcome.executed
    if v.outcome.error is None:
        assert fresh.reward == v.outcome.reward


# ----------------------------------------------------------------------------- mk3s tune --method policy


def _job(task: Task, policy: object) -> TuneJob:
    return TuneJob(task, "a test task", "policy", None, 1, 1, 0, policy)


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(task=tasks, policy=policies)
def test_tune_writes_verified_settings_or_exits_3(task, policy) -> None:
    t = task_of(*task)
    assume(fits(random_policy(*policy), t))
    res = tune_task(_job(t, random_policy(*policy)))
    doc = json.loads(res.files["settings.json"])
    assert isinstance(doc["verified"], bool) and isinstance(doc["simulations"], int)
    assert isinstance(doc["seconds"], float) and doc["seconds"] >= doc["verification"]["seconds"] > 0
    assert 1 <= doc["simulations"] <= MAX_SIMULATIONS + len(STEP_UP) and res.simulations == doc["simulations"]
    assert doc["verified"] == res.verdict.ok == res.verified  # exit 0 iff verified
    assert doc["verdict"]["exit_code"] == (0 if doc["verified"] else 3)
    if doc["verified"]:
        assert keeps(doc["metrics"]["satisfies"])
    # The taught data written is the verified run's.
    run = transition(prepare(t), Settings(tuple(doc["corner_velocity"]), Poles(**doc["poles"])))
    assert res.files["taught_data.csv"].decode() == taught_data_csv(run.run)


def test_tune_through_the_cli_with_a_random_policy_file(tmp_path, capsys) -> None:
    model = random_policy(7, 10.0).save(tmp_path / "random.npz")
    out = tmp_path / "out"
    code = main(["tune", "--method", "policy", "--model", str(model), "--out", str(out)])
    cap = capsys.readouterr()
    doc = json.loads((out / "settings.json").read_text())
    assert code == (0 if doc["verified"] else 3) and "Traceback" not in cap.err
    assert doc["verdict"]["exit_code"] == code
    assert type(doc["simulations"]) is int and 1 <= doc["simulations"] <= MAX_SIMULATIONS + len(STEP_UP)
    assert type(doc["seconds"]) is float and doc["seconds"] > 0 and doc["units"]["seconds"] == "s"
    ver = doc["verification"]
    assert set(ver) == {"step", "weight", "proposal_broken", "policy", "seconds"}
    if ver["proposal_broken"]:  # backed off: the note says so, and from what
        assert ver["proposal_broken"] and "backed off" in doc["note"] and "backed off" in cap.out
    else:
        assert ver["step"] == "proposed" or ver["step"].startswith("step-up")
        assert "kept the constraints" in doc["note"]
    assert f"{doc['simulations']} simulation" in cap.out


class _AnyCorners:
    """A policy with no corner limit (no ``max_corners``): only ``settings(task)``, and too fast."""

    def settings(self, task: Task) -> Settings:
        return Settings((task.planning_rated_velocity,) * len(task.corner_velocity), Poles(-900.0, -900.0, -900.0))


def test_a_policy_without_a_corner_limit_takes_any_path_and_is_backed_off(tmp_path, capsys, monkeypatch) -> None:
    import mk3s_gym.policy

    monkeypatch.setattr(mk3s_gym.policy, "load_policy", lambda path=None: _AnyCorners())
    task = tmp_path / "zigzag.yaml"
    task.write_text(ZIGZAG)
    out = tmp_path / "out"
    code = main(["tune", str(task), "--method", "policy", "--out", str(out)])
    doc = json.loads((out / "settings.json").read_text())
    assert len(doc["corner_velocity"]) == 7 and doc["verdict"]["exit_code"] == code == (0 if doc["verified"] else 3)
    assert doc["simulations"] == MAX_SIMULATIONS and doc["verification"]["proposal_broken"]
    assert doc["note"].startswith("the shipped policy; proposed settings broke")
    assert "Traceback" not in capsys.readouterr().err


def test_a_fleet_summary_reports_verified_and_simulations(tmp_path, capsys) -> None:
    files = []
    for name, body in (("kept", "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"),
                       ("line", "waypoints: [[0.35, 0.0, 0.10], [0.40, 0.05, 0.20]]\n")):  # fmt: skip
        p = tmp_path / f"{name}.yaml"
        p.write_text(body)
        files.append(str(p))
    out = tmp_path / "fleet"
    code = main(["tune", *files, "--method", "policy", "--workers", "1", "--out", str(out)])
    with open(out / "summary.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames or ()) == SUMMARY_COLUMNS
        rows = list(reader)
    for r, name in zip(rows, ("kept", "line")):
        doc = json.loads((out / name / "settings.json").read_text())
        assert r["verified"] == ("yes" if doc["verified"] else "no") == r["constraints_kept"]
        assert int(r["simulations"]) == doc["simulations"] and r["exit_code"] == str(doc["verdict"]["exit_code"])
    assert code == (0 if all(r["verified"] == "yes" for r in rows) else 3)
    assert "verified" in capsys.readouterr().out and "| verified | simulations |" in (out / "summary.md").read_text()


def test_corner_speeds_the_planner_must_lower_are_backed_off_too() -> None:
    # Every corner at v_plan: the first line is too short to reach that speed from rest, so the
    # planner would run the corners lowered (and the reward charge P_plan), though (5)-(7) may hold.
    task = random_task(0, V1_TASK_PARAMS)
    a = analytic_settings(task)[0]
    fast = Settings((task.planning_rated_velocity,) * len(task.corner_velocity), a.poles)
    first = transition(prepare(task), fast)
    assert first.error is not None and PLANNABLE in failed_checks(first)
    v = verify_settings(task, fast)
    assert PLANNABLE in v.proposal_broken and v.simulations == MAX_SIMULATIONS
    assert v.outcome.error is None and v.verified and v.settings == v.outcome.settings
