"""mk3s evaluate (agents/evaluate.py, records.py, evaluation.py, report.py): held-out scoring of a
policy, as proposed and verified, against the analytical and search settings, on every env id."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import yaml
from mk3s_gym.agents import evaluate as cli
from mk3s_gym.agents import evaluation as ev
from mk3s_gym.agents import records
from mk3s_gym.agents import report as rp

from mk3s_gym import ENV_IDS
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.corner_policy import random_corner_policy
from mk3s_gym.envs import decode_action, encode_settings, execute
from mk3s_gym.fleet import TaskError
from mk3s_gym.policy import MlpPolicy
from mk3s_gym.search import SearchBudget
from mk3s_gym.tasks import TEST_TASK_SEED, V1_TASK_PARAMS, random_task
from mk3s_gym.verify import STEP_UP, verify_settings

ROOT = Path(__file__).resolve().parents[1]

RANDOM = "mk3s_gym/RandomPath-v0"
RANDOM_V1 = "mk3s_gym/RandomPath-v1"
CHAPTER, CHAPTER_V1 = "mk3s_gym/ChapterPath-v0", "mk3s_gym/ChapterPath-v1"
TINY = SearchBudget(maxiter=1, popsize=2, polish_evals=10)
N_TASKS = 3
K = 6
N_OBS, N_ACT = 14 * K + 13, K + 3


def random_policy(seed: int = 0) -> MlpPolicy:
    rng = np.random.default_rng(seed)
    return MlpPolicy(
        env_id=RANDOM,
        max_corners=K,
        obs_shift=np.zeros(N_OBS),
        obs_scale=np.ones(N_OBS),
        weights=(0.1 * rng.standard_normal((16, N_OBS)), 0.1 * rng.standard_normal((N_ACT, 16))),
        biases=(np.zeros(16), 0.1 * rng.standard_normal(N_ACT)),
        meta={"algorithm": "random", "seed": seed},
    )


def constant_policy(action: np.ndarray) -> MlpPolicy:
    """Outputs ``action`` for every observation: zero last-layer weights, the action as bias."""
    return MlpPolicy(
        env_id=RANDOM,
        max_corners=K,
        obs_shift=np.zeros(N_OBS),
        obs_scale=np.ones(N_OBS),
        weights=(np.zeros((4, N_OBS)), np.zeros((N_ACT, 4))),
        biases=(np.zeros(4), np.clip(np.asarray(action, dtype=float), -1.0, 1.0)),
        squash="clip",
    )


def strip(doc, drop=("timing",)):
    """``doc`` without the keys in ``drop`` at any depth (timings differ run to run)."""
    if isinstance(doc, dict):
        return {k: strip(v, drop) for k, v in doc.items() if k not in drop}
    if isinstance(doc, list):
        return [strip(v, drop) for v in doc]
    return doc


@pytest.fixture(scope="module")
def report() -> records.Report:
    return ev.evaluate(random_policy(), RANDOM, N_TASKS, TINY, workers=1)


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return random_policy().save(tmp_path_factory.mktemp("model") / "p.npz")


def test_tasks_are_the_held_out_seeds_in_order(report) -> None:
    assert [r.seed for r in report.tasks] == [TEST_TASK_SEED + i for i in range(N_TASKS)]
    for r in report.tasks:
        assert r.n_corners == len(random_task(r.seed).corner_velocity)
        for m in records.METHODS:
            assert len(r.method(m).corner_velocity_mps) == r.n_corners
            assert all(p < 0 for p in r.method(m).poles_per_s)


def test_search_never_worse_than_its_analytic_start(report) -> None:
    for r in report.tasks:
        assert r.search.reward >= r.analytic.reward
        assert r.regret_analytic >= 0.0


def test_regret_and_vt_ratio_follow_their_formulas(report) -> None:
    doc = report.to_dict()
    for r, d in zip(report.tasks, doc["tasks"]):
        rs = d["search"]["reward"]
        for m in ("learned", "verified", "analytic"):
            assert d["regret_vs_search"][m] == pytest.approx((rs - d[m]["reward"]) / abs(rs), rel=1e-12)
        ratio = np.array(d["learned"]["corner_velocity_mps"]) / np.array(d["analytic"]["corner_velocity_mps"])
        assert d["vt_ratio_learned_over_analytic"] == pytest.approx(list(ratio), rel=1e-12)
        # the record is the run of its settings: re-executing gives the same reward
        task = random_task(r.seed)
        assert execute(task, r.learned.settings).reward == pytest.approx(r.learned.reward, rel=1e-12)
        assert execute(task, analytic_settings(task)[0]).reward == pytest.approx(r.analytic.reward, rel=1e-12)
        assert execute(task, r.verified.settings).reward == pytest.approx(r.verified.reward, rel=1e-12)
    s = doc["summary"]
    assert s["tasks"] == N_TASKS
    regrets = [d["regret_vs_search"]["learned"] for d in doc["tasks"]]
    assert s["regret_vs_search"]["learned"]["median"] == pytest.approx(float(np.median(regrets)))
    assert s["regret_vs_search"]["learned"]["max"] == pytest.approx(max(regrets))
    verified = [d["regret_vs_search"]["verified"] for d in doc["tasks"]]
    assert s["regret_vs_search"]["verified"]["p90"] == pytest.approx(float(np.percentile(verified, 90)))


def test_verified_is_what_verify_settings_chooses(report) -> None:
    """The fourth method is verify_settings of the learned proposal: the same step, simulations and run."""
    for r in report.tasks:
        ver = verify_settings(random_task(r.seed), r.learned.settings, step_ups=STEP_UP)
        v = r.verification
        assert (v.step, v.simulations, v.verified, v.proposal_broken) == (
            ver.step, ver.simulations, ver.verified, ver.proposal_broken
        )  # fmt: skip
        assert r.verified.reward == ver.outcome.reward
        assert v.backed_off == bool(v.proposal_broken)
        if not v.backed_off:  # the proposal kept (5)-(7): it, or a step-up of it that scored higher
            assert r.verified.reward >= r.learned.reward
            assert (r.verified.reward == r.learned.reward) == (v.step == "proposed")
        assert v.ms > 0.0 and v.repeats in (1, ev.VERIFY_REPEATS)
        assert v.repeats == 1 or v.ms <= 10 * ev.VERIFY_REPEAT_BELOW_MS
    s = report.to_dict()["summary"]
    backed = sum(r.verification.backed_off for r in report.tasks)
    assert s["verification"]["backed_off_tasks"] == backed
    assert s["verification"]["backed_off_pct"] == pytest.approx(100.0 * backed / N_TASKS)
    assert s["verification"]["not_kept_tasks"] == sum(not r.verified.constraints_kept for r in report.tasks)
    assert s["constraints_kept_pct"]["verified"] == pytest.approx(
        100.0 * np.mean([r.verified.constraints_kept for r in report.tasks])
    )
    # the two times a user chooses between, in one report
    t = s["timing"]
    assert t["verified_ms_median"] == pytest.approx(float(np.median([r.verification.ms for r in report.tasks])))
    assert t["search_s_median"] > 0.0


def test_constraints_kept_is_the_four_violation_terms(report) -> None:
    keys = ("saturation", "overspeed", "tube", "unplannable")
    for r in report.tasks:
        for m in records.METHODS:
            res = r.method(m)
            assert res.constraints_kept == all(res.reward_terms[k] == 0.0 for k in keys)
    pct = 100.0 * np.mean([r.analytic.constraints_kept for r in report.tasks])
    assert report.summary.constraints_kept_pct["analytic"] == pytest.approx(pct)


def test_a_policy_that_outputs_the_analytic_action_matches_the_analytic_settings() -> None:
    task = random_task(TEST_TASK_SEED)
    action = encode_settings(analytic_settings(task)[0], task, K, dtype=np.float64)
    rep = ev.evaluate(constant_policy(action), RANDOM, 1, TINY, workers=1)
    (r,) = rep.tasks
    assert r.vt_ratio == pytest.approx([1.0] * r.n_corners, rel=1e-6)  # float32 action rounding
    assert r.learned.poles_per_s == pytest.approx(r.analytic.poles_per_s, rel=1e-6)
    assert r.learned.constraints_kept == r.analytic.constraints_kept
    # The float32 action moves v_t by ~6e-8 relative, which can shift the settling sample (the
    # cycle time is whole samples of ts): the regret agrees to that, not to the last digit...
    assert r.regret_learned == pytest.approx(r.regret_analytic, abs=1e-3)
    # ...and is exactly that of the settings the float32 action decodes to.
    exact = execute(task, decode_action(action.astype(np.float32), task)).reward
    assert r.learned.reward == exact
    assert r.regret_learned == (r.search.reward - exact) / abs(r.search.reward)


def test_workers_do_not_change_the_report(report) -> None:
    two = ev.evaluate(random_policy(), RANDOM, N_TASKS, TINY, workers=2)
    assert strip(two.to_dict()) == strip(report.to_dict())


def test_reference_is_reused_when_the_budget_matches_and_recomputed_otherwise(report, monkeypatch) -> None:
    ref = json.loads(json.dumps(report.to_dict()))["reference"]  # as loaded from report.json

    def no_search(*args, **kwargs):
        raise AssertionError("search_settings called for a cached task")

    monkeypatch.setattr(ev, "search_settings", no_search)
    cached = ev.evaluate(random_policy(), RANDOM, N_TASKS, TINY, workers=1, reference=ref)
    assert all(r.reference_cached for r in cached.tasks)
    drop = ("timing", "reference_cached", "cached_tasks")
    assert strip(cached.to_dict(), drop) == strip(report.to_dict(), drop)
    # a different budget (here only its seed) is not the same reference: recompute
    with pytest.raises(TaskError, match="cached task") as failed:  # run_map names the task that raised
        ev.evaluate(random_policy(), RANDOM, 1, SearchBudget(maxiter=1, popsize=2, polish_evals=10, seed=1),
                    workers=1, reference=ref)  # fmt: skip
    assert isinstance(failed.value.original, AssertionError)
    # a task not in the reference is computed
    monkeypatch.undo()
    more = ev.evaluate(random_policy(), RANDOM, N_TASKS + 1, TINY, workers=1, reference=ref)
    assert [r.reference_cached for r in more.tasks] == [True] * N_TASKS + [False]


@pytest.fixture(scope="module")
def report_v1() -> records.Report:
    """A random-weight corner policy (any corner count) on RandomPath-v1's first two test tasks."""
    return ev.evaluate(random_corner_policy(0), RANDOM_V1, 2, TINY, workers=1)


def test_random_path_v1_tasks_and_verified_results(report_v1, tmp_path) -> None:
    rep = report_v1
    assert [r.seed for r in rep.tasks] == [TEST_TASK_SEED, TEST_TASK_SEED + 1]
    for r in rep.tasks:
        task = random_task(r.seed, V1_TASK_PARAMS)
        assert r.reference.task_digest == records.task_digest(task)
        assert r.reference.env_id == RANDOM_V1
        assert r.n_corners == len(task.corner_velocity)
        for m in records.METHODS:
            assert len(r.method(m).corner_velocity_mps) == r.n_corners
    s = rep.summary
    # verification keeps the constraints, or the summary counts the tasks where it could not
    assert s.verification["not_kept_tasks"] == sum(not r.verified.constraints_kept for r in rep.tasks)
    assert s.constraints_kept_pct["verified"] == pytest.approx(100.0 * (1 - s.verification["not_kept_tasks"] / 2))
    assert set(s.regret["verified"]) == {"median", "p90", "max"}
    assert all(np.isfinite(v) for v in s.regret["verified"].values())
    # random weights break a constraint, and the back-off is what keeps it
    assert s.verification["backed_off_tasks"] >= 1
    assert rep.policy_max_corners is None
    doc = json.loads(json.dumps(rep.to_dict(), allow_nan=False))
    assert doc["format"] == records.REPORT_FORMAT and doc["policy"]["max_corners"] is None
    assert doc["summary"]["regret_vs_search"]["verified"]["max"] == pytest.approx(s.regret["verified"]["max"])
    written = rp.write_report(rep, tmp_path)
    assert [p.name for p in written] == list(rp.REPORT_FILES)
    md = (tmp_path / "report.md").read_text()
    assert "| regret vs search" in md and "verified" in md and "backed off" in md


@pytest.mark.filterwarnings("ignore:.*out of date:DeprecationWarning")  # gymnasium on the v0 id
def test_chapter_path_tasks_are_the_envs() -> None:
    for env_id in (CHAPTER, CHAPTER_V1):
        assert ev.held_out_tasks(env_id, 5) == [(ev.CHAPTER_KEY, None)]
        env = gymnasium.make(env_id)
        try:
            assert ev.task_of(env_id, None).to_dict() == env.unwrapped.task.to_dict()
        finally:
            env.close()
    # v0 applies its fixed margins, v1 keeps the task's own (auto): different tasks, different digests
    v0, v1 = ev.task_of(CHAPTER, None), ev.task_of(CHAPTER_V1, None)
    assert v1.accel_margin is None and v0.accel_margin is not None
    assert records.task_digest(v0) != records.task_digest(v1)
    assert ev.held_out_tasks(RANDOM_V1, 2) == [(str(TEST_TASK_SEED + i), TEST_TASK_SEED + i) for i in range(2)]
    assert ev.task_of(RANDOM_V1, TEST_TASK_SEED).to_dict() == random_task(TEST_TASK_SEED, V1_TASK_PARAMS).to_dict()


def test_reference_is_matched_on_the_env_id_and_the_task() -> None:
    v0 = ev.evaluate(random_policy(), CHAPTER, 1, TINY, workers=1)
    ref = json.loads(json.dumps(v0.to_dict()))["reference"]
    assert list(ref) == [ev.CHAPTER_KEY]  # the same key as ChapterPath-v1's task...
    v1 = ev.evaluate(random_corner_policy(0), CHAPTER_V1, 1, TINY, workers=1, reference=ref)
    assert not v1.tasks[0].reference_cached  # ...but another env's task: recomputed
    assert v1.tasks[0].reference.env_id == CHAPTER_V1
    again = ev.evaluate(random_policy(), CHAPTER, 1, TINY, workers=1, reference=ref)
    assert again.tasks[0].reference_cached
    # an entry whose task changed since (its digest differs) is recomputed too
    changed = {ev.CHAPTER_KEY: {**ref[ev.CHAPTER_KEY], "task_digest": "0" * 16}}
    assert not ev.evaluate(random_policy(), CHAPTER, 1, TINY, workers=1, reference=changed).tasks[0].reference_cached


def test_a_format_1_reference_is_still_read(report, tmp_path) -> None:
    doc = json.loads(json.dumps(report.to_dict()))
    doc["format"] = "mk3s-evaluate-1"
    for entry in doc["reference"].values():  # format 1 had neither
        del entry["env_id"], entry["task_digest"]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(doc))
    ref = records.load_reference(old)
    assert all(e["env_id"] == RANDOM for e in ref.values())
    cached = ev.evaluate(random_policy(), RANDOM, N_TASKS, TINY, workers=1, reference=ref)
    assert all(r.reference_cached for r in cached.tasks)
    assert [r.search.reward for r in cached.tasks] == [r.search.reward for r in report.tasks]
    # but not for another env id's tasks
    other = ev.evaluate(random_corner_policy(0), RANDOM_V1, 1, TINY, workers=1, reference=ref)
    assert not other.tasks[0].reference_cached


def test_a_fixed_k_policy_on_a_task_with_more_corners_is_a_value_error() -> None:
    n = len(random_task(TEST_TASK_SEED, V1_TASK_PARAMS).corner_velocity)
    assert n > K
    with pytest.raises(ValueError, match=rf"{n} corners, but the policy takes at most {K}"):
        ev.evaluate(random_policy(), RANDOM_V1, 1, TINY, workers=1)


def test_bad_arguments_raise_value_error() -> None:
    for kw in ({"env_id": "mk3s_gym/Nope-v0"}, {"episodes": 0}, {"workers": 0}):
        args = {"env_id": RANDOM, "episodes": 1, "budget": TINY, "workers": 1, **kw}
        with pytest.raises(ValueError):
            ev.evaluate(random_policy(), **args)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mk3s evaluate: error:"), err
    return err[0]


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--episodes", "0"], "--episodes"),
        (["--episodes", "x"], "--episodes"),
        (["--episodes", "1000001"], "--episodes"),  # past the test seeds, into the validation seeds
        (["--env", "mk3s_gym/Nope-v0"], "--env"),
        (["--workers", "0"], "--workers"),
        (["--search-polish", "-1"], "--search-polish"),
    ],
)
def test_cli_bad_options_exit_2_with_one_line(tmp_path, capsys, model, args, needle) -> None:
    out = tmp_path / "o"
    assert cli.main(["--model", str(model), "--out", str(out), *args]) == 2
    assert needle in _one_line_error(capsys)
    assert not out.exists()


def test_cli_missing_model_or_reference_exits_2(tmp_path, capsys, model) -> None:
    out = tmp_path / "o"
    assert cli.main(["--model", str(tmp_path / "nope.npz"), "--out", str(out)]) == 2
    assert "nope.npz" in _one_line_error(capsys)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert cli.main(["--model", str(model), "--reference", str(bad), "--out", str(out)]) == 2
    assert "bad.json" in _one_line_error(capsys)
    assert not out.exists()


TINY_ARGS = ["--search-generations", "1", "--search-popsize", "2", "--search-polish", "10"]
PNGS = ("vt_learned_vs_analytic.png", "regret.png", "speed_profile.png")


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory, model) -> tuple[list[str], Path, str]:
    """``mk3s evaluate`` on N_TASKS tiny tasks with ``--workers 1``: (arguments but --out and
    --workers, output directory, stdout)."""
    base = ["--model", str(model), "--env", "mk3s_gym/RandomPath-v0", "--episodes", str(N_TASKS), *TINY_ARGS]
    out = tmp_path_factory.mktemp("cli") / "w1"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main([*base, "--workers", "1", "--out", str(out)]) == 0
    return base, out, printed.getvalue()


def test_cli_writes_the_report_deterministically(tmp_path, cli_run) -> None:
    base, a, printed = cli_run
    assert "regret vs search" in printed and "constraints kept" in printed
    for name in rp.REPORT_FILES:
        assert (a / name).stat().st_size > 0
    for png in PNGS:
        assert (a / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((a / "report.json").read_text())
    assert len(doc["tasks"]) == N_TASKS and doc["summary"]["tasks"] == N_TASKS
    assert doc["budget"] == {"maxiter": 1, "popsize": 2, "seed": 0, "polish_evals": 10}
    assert doc["policy"]["meta"] == {"algorithm": "random", "seed": 0}
    assert set(doc["reference"]) == {str(TEST_TASK_SEED + i) for i in range(N_TASKS)}
    assert "| constraints kept (%)" in (a / "report.md").read_text()
    assert not [p for p in a.iterdir() if p.name.startswith(".")]  # no temporary files left
    config = yaml.safe_load((a / "evaluate.yaml").read_text())  # the resolved options, defaults filled in
    assert config == {
        "model": str(base[1]), "env": "mk3s_gym/RandomPath-v0", "episodes": N_TASKS, "out": str(a), "workers": 1,
        "ray": None, "reference": None, "search": {"generations": 1, "popsize": 2, "polish_evals": 10, "seed": 0},
    }  # fmt: skip
    # a cached reference changes nothing but the caching marks and timings
    c = tmp_path / "c"
    assert cli.main([*base, "--out", str(c), "--reference", str(a / "report.json")]) == 0
    drop = ("timing", "reference_cached", "cached_tasks")
    cached = json.loads((c / "report.json").read_text())
    assert all(t["reference_cached"] for t in cached["tasks"])
    assert strip(cached, drop) == strip(doc, drop)


def test_cli_report_is_the_same_for_one_and_two_workers(tmp_path, cli_run) -> None:
    base, one, _ = cli_run
    two = tmp_path / "w2"
    assert cli.main([*base, "--workers", "2", "--out", str(two)]) == 0
    doc1, doc2 = (json.loads((d / "report.json").read_text()) for d in (one, two))
    assert strip(doc2) == strip(doc1)  # timings aside
    for png in PNGS:  # the figures hold no timings: the same bytes
        assert (two / png).read_bytes() == (one / png).read_bytes(), png

    def md(d: Path) -> list[str]:
        return [ln for ln in (d / "report.md").read_text().splitlines() if not ln.startswith("| time per task")]

    assert md(two) == md(one)


def test_cli_ray_without_ray_exits_2_before_any_work(tmp_path, capsys, model, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed

    def no_inference(*args, **kwargs):
        raise AssertionError("a task was evaluated")

    monkeypatch.setattr(ev, "task_of", no_inference)
    out = tmp_path / "o"
    assert cli.main(["--model", str(model), "--out", str(out), "--ray", "auto", *TINY_ARGS]) == 2
    err = _one_line_error(capsys)
    assert "--ray auto" in err and "pip install" in err
    assert not out.exists()


def test_script_help() -> None:
    res = subprocess.run([sys.executable, str(ROOT / "agents" / "evaluate.py"), "--help"],
                         capture_output=True, text=True)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "--search-generations" in res.stdout and "--reference" in res.stdout
    flat = "".join(res.stdout.split())  # argparse wraps the help text anywhere between words
    assert all(env_id in flat for env_id in ENV_IDS)


def test_cli_accepts_every_env_id(tmp_path, capsys) -> None:
    """ChapterPath-v1 (two corners: cheap) through the command line, with a corner policy file."""
    model = random_corner_policy(0).save(tmp_path / "corner.npz")
    out = tmp_path / "o"
    assert cli.main(["--model", str(model), "--env", CHAPTER_V1, "--workers", "1", "--out", str(out), *TINY_ARGS]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert doc["env_id"] == CHAPTER_V1 and doc["task_seeds"] == [None]
    assert set(doc["tasks"][0]) >= set(records.METHODS) | {"verification"}
    assert "verified" in capsys.readouterr().out
    parser = cli.build_parser()
    assert [parser.parse_args(["--env", e]).env for e in ENV_IDS] == list(ENV_IDS)
    assert parser.parse_args([]).model is None  # the shipped policy


def test_evaluate_modules_import_no_private_names() -> None:
    """The split modules use each other's (and the package's) public names only."""
    import ast

    for name in ("evaluate", "records", "evaluation", "report"):
        tree = ast.parse((ROOT / "agents" / f"{name}.py").read_text())
        private = [
            f"{node.module}.{a.name}"
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
            for a in node.names
            if a.name.startswith("_")
        ]
        assert not private, (name, private)


def test_the_packaged_reference_is_reused_without_a_search(monkeypatch) -> None:
    """``--reference packaged``: the records shipped with mk3s_gym (mk3s_gym.reference), for the default budget."""

    def no_search(*args, **kwargs):
        raise AssertionError("search_settings called for a packaged task")

    monkeypatch.setattr(ev, "search_settings", no_search)
    ref = records.load_reference(records.PACKAGED_REFERENCE, CHAPTER)
    rep = ev.evaluate(random_policy(), CHAPTER, 1, SearchBudget(), workers=1, reference=ref)
    assert rep.tasks[0].reference_cached and not [n for n in rep.notes if n.startswith("reference:")]
    assert rep.tasks[0].reference.to_dict() == ref[ev.CHAPTER_KEY]
    # another budget does not match: computed, and a note says how many were reused
    monkeypatch.undo()
    other = ev.evaluate(random_policy(), CHAPTER, 1, TINY, workers=1, reference=ref)
    assert not other.tasks[0].reference_cached
    assert any("reused 0 of 1" in n for n in other.notes)
    with pytest.raises(ValueError, match="needs the env id"):
        records.load_reference(records.PACKAGED_REFERENCE)
    with pytest.raises(ValueError, match="no packaged reference"):
        records.load_reference(records.PACKAGED_REFERENCE, "mk3s_gym/Nope-v0")


def test_cli_reference_packaged(tmp_path, model, monkeypatch) -> None:
    def no_search(*args, **kwargs):
        raise AssertionError("search_settings called for a packaged task")

    monkeypatch.setattr(ev, "search_settings", no_search)
    out = tmp_path / "o"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert cli.main(["--model", str(model), "--env", CHAPTER, "--reference", "packaged", "--out", str(out)]) == 0
    doc = json.loads((out / "report.json").read_text())
    assert doc["summary"]["cached_tasks"] == 1
    assert doc["reference"] == records.load_reference("packaged", CHAPTER)


def test_a_full_disk_while_writing_the_report_is_one_line_and_leaves_no_output(tmp_path, capsys, monkeypatch) -> None:
    import errno
    import os

    import mk3s_gym.io

    real = mk3s_gym.io.atomic_write_bytes
    calls = []

    def full(path, data) -> None:
        calls.append(path.name)
        if len(calls) > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, data)

    monkeypatch.setattr(mk3s_gym.io, "atomic_write_bytes", full)
    out = tmp_path / "o"
    args = ["--env", CHAPTER_V1, "--workers", "1", "--out", str(out), *TINY_ARGS]
    assert cli.main(args) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]  # the progress bar aside
    assert len(err) == 1 and err[0].startswith("mk3s evaluate: error: could not write") and calls[-1] in err[0]
    assert not out.exists()


def test_evaluating_into_a_training_run_keeps_its_config(tmp_path, capsys) -> None:
    """``--out`` the run directory of the model scored: the run's config.yaml (what --resume reads)
    is left as it is; the evaluation's options go to evaluate.yaml."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("algo: ppo\n")
    assert cli.main(["--env", CHAPTER_V1, "--workers", "1", "--out", str(run), *TINY_ARGS]) == 0
    assert (run / "config.yaml").read_text() == "algo: ppo\n"
    assert yaml.safe_load((run / "evaluate.yaml").read_text())["env"] == CHAPTER_V1
