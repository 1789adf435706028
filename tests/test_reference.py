"""mk3s_gym.reference: the packaged reference scores, the normalized score, the reward threshold and
the generator (its settings sources and its command line).

The shipped files are checked against the code as it is now: a few entries are recomputed through
the env (the ChapterPath ids' analytical, search and random rewards, two RandomPath-v0 tasks'
analytical settings and rewards, a RandomPath-v1 task's search reward), so a file made by other
code fails here.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from dataclasses import asdict
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from mk3s_gym.agents import records

import mk3s_gym
from mk3s_gym import ENV_IDS
from mk3s_gym import reference as ref
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.compensator import Poles
from mk3s_gym.core import Settings
from mk3s_gym.core.codec import plannable_action
from mk3s_gym.search import SearchBudget
from mk3s_gym.tasks import TEST_TASK_SEED

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mk3s_gym" / "references"
CHAPTERS = ("mk3s_gym/ChapterPath-v0", "mk3s_gym/ChapterPath-v1")
RANDOM_V0, RANDOM_V1 = "mk3s_gym/RandomPath-v0", "mk3s_gym/RandomPath-v1"
#: The ids whose scores are packaged (other registered ids may have none yet).
SHIPPED = ("mk3s_gym/ChapterPath-v0", RANDOM_V0, "mk3s_gym/ChapterPath-v1", RANDOM_V1)
#: Recomputed rewards must match the files to this (relative): the same code gives the same bytes.
RTOL = 1e-9


def document(env_id: str) -> dict:
    return json.loads((PACKAGE / ref.reference_file(env_id)).read_text())


def settings_of(d: dict) -> Settings:
    return Settings(tuple(d["corner_velocity"]), Poles(**d["poles"]))


def make(env_id: str) -> gymnasium.Env:
    with warnings.catch_warnings():  # gymnasium's "out of date" warning for the v0 ids
        warnings.simplefilter("ignore", DeprecationWarning)
        return gymnasium.make(env_id)


def reset(env: gymnasium.Env, seed: int | None) -> None:
    env.reset(options=None if seed is None else {"task_seed": seed})


def env_reward(env: gymnasium.Env, seed: int | None, action: np.ndarray) -> float:
    """The reward of one step on a fresh episode of task ``seed`` (None: the env's one task)."""
    reset(env, seed)
    return float(env.step(action)[1])


def settings_reward(env: gymnasium.Env, seed: int | None, settings: Settings) -> float:
    reset(env, seed)
    u = env.unwrapped
    k = env.action_space.shape[0] - 3
    return env_reward(env, seed, plannable_action(settings, u.task, k, u.scaling, u.state.geometry)[0])


def close(a: float, b: float) -> bool:
    return abs(a - b) <= RTOL * abs(b)


# --------------------------------------------------------------------------- the shipped files


@pytest.mark.parametrize("env_id", SHIPPED)
def test_every_registered_id_has_its_scores(env_id) -> None:
    s = ref.reference_scores(env_id)
    assert s is ref.reference_scores(env_id)  # read once
    assert s.env_id == env_id and env_id in ref.packaged_ids()
    if "ChapterPath" in env_id:
        assert s.task_seeds == (None,)
    else:
        assert s.task_seeds == tuple(TEST_TASK_SEED + i for i in range(s.tasks))
        assert s.tasks >= (20 if env_id == RANDOM_V1 else 50)
    assert len(s.random) == len(s.analytic) == len(s.search) == s.tasks
    assert dict(s.search_budget) == asdict(SearchBudget())  # mk3s evaluate's budget
    assert s.random_actions == ref.RANDOM_ACTIONS and s.random_seed == ref.RANDOM_SEED
    assert s.version == mk3s_gym.__version__
    assert len(s.commit) == 40 and s.dirty == ()  # made from a clean checkout of that commit
    assert s.date.endswith("Z")
    # the random policy is far below both tuners: the normalization is well defined
    assert s.random_mean < s.analytic_mean and s.random_mean < s.search_mean
    doc = document(env_id)
    assert doc["tasks"] == s.tasks and doc["means"]["search"] == s.search_mean


@pytest.mark.parametrize("env_id", SHIPPED)
def test_normalized_score_is_0_for_random_and_100_for_search(env_id) -> None:
    s = ref.reference_scores(env_id)
    assert ref.normalized_score(env_id, s.search) == pytest.approx(100.0, abs=1e-9)
    assert ref.normalized_score(env_id, s.random) == pytest.approx(0.0, abs=1e-9)
    expected = 100.0 * (s.analytic_mean - s.random_mean) / (s.search_mean - s.random_mean)
    assert ref.normalized_score(env_id, s.analytic) == pytest.approx(expected, rel=1e-12)
    # a scalar, a list and any array shape: the mean of what is given
    assert ref.normalized_score(env_id, s.search_mean) == pytest.approx(100.0, abs=1e-9)
    assert ref.normalized_score(env_id, np.array([s.random_mean, s.search_mean])[None, :]) == pytest.approx(50.0)


def test_reward_threshold_is_the_analytical_mean() -> None:
    for env_id in SHIPPED:
        s = ref.reference_scores(env_id)
        assert ref.reward_threshold(env_id) == s.analytic_mean
        assert math.isfinite(s.analytic_mean)
    assert set(SHIPPED) <= set(ENV_IDS) and set(ref.packaged_ids()) == set(SHIPPED)
    for env_id in ENV_IDS:  # what the registration calls: a float, or None for an id without scores
        t = ref.reward_threshold(env_id, required=False)
        assert (t is None) == (env_id not in SHIPPED)
    assert ref.reward_threshold("mk3s_gym/Nope-v0", required=False) is None
    with pytest.raises(ValueError, match="no packaged reference scores"):
        ref.reward_threshold("mk3s_gym/Nope-v0")


@pytest.mark.parametrize(
    "returns, match",
    [(float("nan"), "finite"), ([1.0, float("inf")], "finite"), ([], "no returns"), ("abc", "not numbers")],
)
def test_normalized_score_rejects_bad_returns(returns, match) -> None:
    with pytest.raises(ValueError, match=match):
        ref.normalized_score(RANDOM_V1, returns)


@pytest.mark.parametrize("env_id", ["mk3s_gym/Nope-v0", "Nope", 7, None])
def test_unknown_ids_are_a_value_error(env_id) -> None:
    for f in (ref.reference_scores, ref.packaged_reference, lambda e: ref.normalized_score(e, 1.0)):
        with pytest.raises(ValueError):
            f(env_id)


def test_a_document_whose_means_were_edited_is_refused() -> None:
    doc = document(CHAPTERS[0])
    doc["means"]["search"] += 1e-6
    with pytest.raises(ValueError, match="search mean"):
        ref.ReferenceScores.from_dict(doc)
    with pytest.raises(ValueError, match="format"):
        ref.ReferenceScores.from_dict({**doc, "format": "mk3s-evaluate-2"})


# --------------------------------------------------------------------------- recomputed through the env


@pytest.mark.parametrize("env_id", CHAPTERS)
def test_chapter_entries_are_what_the_env_gives_now(env_id) -> None:
    (entry,) = document(env_id)["entries"]
    s = ref.reference_scores(env_id)
    env = make(env_id)
    try:
        reset(env, None)
        task = env.unwrapped.task
        analytic = analytic_settings(task)[0]
        assert analytic == settings_of(entry["analytic"]["settings"])  # derived now: the same
        assert close(settings_reward(env, None, analytic), s.analytic[0])
        assert close(settings_reward(env, None, settings_of(entry["search"]["settings"])), s.search[0])
        # the random policy, drawn as the module documents it
        dim = env.action_space.shape[0]
        rng = np.random.default_rng([ref.RANDOM_SEED, 0])
        actions = rng.uniform(-1.0, 1.0, (s.random_actions, dim)).astype(np.float32)
        rewards = []
        for a in actions:
            try:
                rewards.append(env_reward(env, None, a))
            except ValueError:  # refused by the env: not scored
                pass
        assert len(actions) - len(rewards) == entry["random"]["refused"]
        assert close(math.fsum(rewards) / len(rewards), s.random[0])
    finally:
        env.close()


def test_two_random_path_v0_tasks_analytical_rewards_are_what_the_env_gives_now() -> None:
    entries = document(RANDOM_V0)["entries"]
    env = make(RANDOM_V0)
    try:
        for entry in entries[:2]:
            seed = entry["task_seed"]
            reset(env, seed)
            analytic = analytic_settings(env.unwrapped.task)[0]
            assert analytic == settings_of(entry["analytic"]["settings"])
            assert close(settings_reward(env, seed, analytic), entry["analytic"]["reward"])
    finally:
        env.close()


def test_random_path_v1_search_settings_are_the_reports_and_score_as_shipped() -> None:
    report = json.loads((ROOT / "docs" / "policy_eval_v1" / "report.json").read_text())["reference"]
    doc = document(RANDOM_V1)
    assert doc["search"]["origins"] == {"report": doc["tasks"]}  # all reused, none searched again
    entries = doc["entries"]
    for entry in entries:
        cached = records.Reference.from_dict(report[entry["key"]])
        assert settings_of(entry["search"]["settings"]) == cached.search.settings
    env = make(RANDOM_V1)
    try:
        for entry in entries[:2]:
            got = settings_reward(env, entry["task_seed"], settings_of(entry["search"]["settings"]))
            assert close(got, entry["search"]["reward"])
    finally:
        env.close()


@pytest.mark.parametrize("env_id", SHIPPED)
def test_the_packaged_evaluate_records_are_those_of_the_entries(env_id) -> None:
    doc = document(env_id)
    section = ref.packaged_reference(env_id)
    assert section == records.load_reference("packaged", env_id)
    assert list(section) == [e["key"] for e in doc["entries"]]
    for e in doc["entries"]:
        r = records.Reference.from_dict(section[e["key"]])
        assert r.env_id == env_id and r.task_digest == e["task_digest"]
        assert asdict(r.budget) == doc["search"]["budget"]
        assert r.search.settings == settings_of(e["search"]["settings"])
        assert r.analytic.settings == settings_of(e["analytic"]["settings"])
    section.clear()  # a copy: the packaged data stay as they are
    assert ref.packaged_reference(env_id)
    # the reference file itself is a valid --reference too
    assert records.load_reference(PACKAGE / ref.reference_file(env_id)) == ref.packaged_reference(env_id)


# --------------------------------------------------------------------------- the generator


class AnalyticOnly:
    """A settings source (picklable, module level): the analytical settings as the 'search' too."""

    description = "analytical settings for both (test)"

    @property
    def budget(self) -> SearchBudget:
        return SearchBudget(maxiter=1, popsize=1, polish_evals=0)

    def __call__(self, env_id, key, task):
        a = analytic_settings(task)[0]
        return ref.SourcedSettings(a, a, "analytic-only")


class Refuses:
    """A source that must not be called (its budget: the default one)."""

    description = "refuses"
    budget = SearchBudget()

    def __call__(self, env_id, key, task):
        raise AssertionError("the fallback ran")


def test_generate_with_a_plugged_source_scores_with_the_env(tmp_path) -> None:
    env_id = CHAPTERS[1]
    doc = ref.generate(env_id, 3, AnalyticOnly(), random_actions=2)
    assert doc["notes"] and "one task" in doc["notes"][0]
    assert doc["search"] == {
        "source": AnalyticOnly.description,
        "budget": asdict(AnalyticOnly().budget),
        "origins": {"analytic-only": 1},
    }
    assert doc["reference"] == {}  # the source has no mk3s evaluate records
    path = ref.write_reference(doc, tmp_path / "sub" / "x.json")
    assert [p.name for p in path.parent.iterdir()] == ["x.json"]  # no temporary file left
    s = ref.ReferenceScores.from_dict(json.loads(path.read_text()))
    shipped = ref.reference_scores(env_id)
    assert s.analytic == s.search == shipped.analytic  # the same settings, the same env reward
    assert s.random_actions == 2 and s.random[0] != shipped.random[0]


@pytest.mark.parametrize("env_id", sorted(set(ENV_IDS) - set(SHIPPED)))
def test_generate_works_for_the_other_registered_ids(env_id) -> None:
    """An id without packaged scores (RobustPath-v0) is scored by its own env's reward."""
    doc = ref.generate(env_id, 1, AnalyticOnly(), random_actions=1)
    s = ref.ReferenceScores.from_dict(doc)
    assert s.env_id == env_id and s.tasks == 1 and s.analytic == s.search
    (entry,) = doc["entries"]
    env = make(env_id)
    try:
        got = settings_reward(env, entry["task_seed"], settings_of(entry["analytic"]["settings"]))
        assert close(got, s.analytic[0])
    finally:
        env.close()


def test_report_settings_reuse_a_valid_entry_and_fall_back_otherwise() -> None:
    env_id = CHAPTERS[0]
    entries = ref.packaged_reference(env_id)
    env = make(env_id)
    try:
        task = env.unwrapped.task
    finally:
        env.close()
    got = ref.ReportSettings(entries, "packaged", fallback=Refuses())(env_id, "chapter", task)
    assert got.origin == "report" and got.record == entries["chapter"]
    assert got.search == records.Reference.from_dict(entries["chapter"]).search.settings
    # an entry whose search reward this code does not reproduce is not reused
    stale = json.loads(json.dumps(entries))
    stale["chapter"]["search"]["reward"] *= 1.001
    with pytest.raises(AssertionError, match="fallback ran"):
        ref.ReportSettings(stale, "stale", fallback=Refuses())(env_id, "chapter", task)


def _cli(args: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mk3s_gym.references", *args], capture_output=True, text=True)


def test_cli_help() -> None:
    res = _cli(["--help"])
    assert res.returncode == 0, res.stderr
    for opt in ("--env", "--tasks", "--workers", "--from-report", "--random-actions", "--out"):
        assert opt in res.stdout


def test_cli_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "out" / "x.json"
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    cases = [
        (["--env", "mk3s_gym/Nope-v0"], "not a registered env id"),
        (["--env", CHAPTERS[0], "--tasks", "0"], "--tasks"),
        (["--env", CHAPTERS[0], "--workers", "x"], "--workers"),
        (["--env", CHAPTERS[0], "--from-report", str(tmp_path / "missing.json")], "missing.json"),
        (["--env", CHAPTERS[0], "--from-report", str(bad)], "bad.json"),
        ([], "--env"),
    ]
    for args, needle in cases:
        assert ref.main([*args, "--out", str(out)]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("python -m mk3s_gym.references: error:"), err
        assert needle in err[0]
    assert ref.main(["--env", CHAPTERS[0], "--out", str(tmp_path)]) == 2  # a directory
    assert "not a file path" in capsys.readouterr().err
    assert not out.parent.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad.json"]
