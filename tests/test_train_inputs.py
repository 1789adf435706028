"""``mk3s train`` on bad input: exit 2, one stderr line naming the value and what is valid, nothing
written; the loaders' value ranges (hypothesis), ``--resume`` with conflicting flags, YAML errors.

The CLI cases that would allocate or train before the fix run in-process with ``train`` replaced by
a sentinel (``no_training``): a check that regresses fails the test instead of filling memory.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import example, given, settings
from hypothesis import strategies as st

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from clitools import one_line  # noqa: E402
from mk3s_gym.agents import train as tr  # noqa: E402
from mk3s_gym.agents.config import (  # noqa: E402
    LOG_STD_RANGE,
    MAX_ENVS,
    MAX_SAMPLES,
    check_resolved,
    load_extras,
    load_zoo,
    parse_extras,
    parse_yaml,
    parse_zoo_entry,
)

from mk3s_gym import cli  # noqa: E402
from mk3s_gym.config import ConfigError  # noqa: E402

CHAPTER, RANDOM = "mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0"
PREFIX = "mk3s train: error:"
# A tiny entry that the loader takes: every case below changes one thing in it.
BASE = {"n_timesteps": 8, "policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[8])", "n_steps": 8,
        "batch_size": 8, "n_epochs": 1}  # fmt: skip
OFF = {"n_timesteps": 8, "policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[8])"}
FAST = {CHAPTER: {"ppo": {"eval_freq": 0, "checkpoint_freq": 8}}}  # no held-out evaluation


def write(path: Path, doc: object) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def zoo_file(tmp_path: Path, name: str = "ppo.yml", base: dict | None = None, **over: object) -> Path:
    return write(tmp_path / name, {CHAPTER: {**(BASE if base is None else base), **over}})


def nothing_in(out: Path) -> bool:
    return not out.exists() or not any(out.iterdir())


def refused(err: str, *named: str) -> str:
    """The one error line of ``err``, asserted to name each of ``named``."""
    line = one_line(err)
    assert line.startswith(PREFIX), err
    for n in named:
        assert n in line, line
    return line


def mk3s_train(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "mk3s_gym.cli", "train", *args, "--no-progress"]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.fixture
def no_training(monkeypatch):
    """``train`` replaced by one that fails the test: the command must stop before it."""

    def reached(*args, **kwargs):
        raise AssertionError("mk3s train got to training: the input was not checked first")

    monkeypatch.setattr(tr, "train", reached)


def cli_exit(argv: list[str]) -> int:
    try:
        return cli.main(["train", *argv])
    except SystemExit as exc:  # argparse
        return int(exc.code or 0)


# --------------------------------------------------------------------------------------------
# The audit's cases through the real command (a subprocess)


@pytest.mark.parametrize(
    "over, named",
    [
        ({"batch_size": 1}, ("batch_size = 1", "must be in [2, ", "n_steps * n_envs")),  # SB3 asserted
        ({"policy_kwargs": "dict(net_arch=[8], log_std_init=1000.0)"}, ("log_std_init = 1000.0", "[-20, 2]")),
        ({"gamma": 2.0}, ("gamma = 2.0", "[0, 1]")),  # trained, exit 0
    ],
)
def test_a_bad_zoo_entry_exits_2_with_one_line_and_writes_nothing(tmp_path, over, named) -> None:
    conf = zoo_file(tmp_path, **over)
    out = tmp_path / "run"
    res = mk3s_train("--conf-file", str(conf), "--out", str(out), "--total-timesteps", "1", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    refused(res.stderr, str(conf), *named)
    assert nothing_in(out)


def test_resuming_a_run_with_a_corrupt_config_is_one_line(tmp_path) -> None:
    run = tmp_path / "R"
    run.mkdir()
    (run / "config.yaml").write_text("algo: [oops\n")
    res = mk3s_train("--resume", str(run), cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    refused(res.stderr, f"{run / 'config.yaml'}: not valid YAML at line 2, column 1", "line 1, column 7")
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml"]


def test_resume_with_another_algo_exits_2_through_the_command(tmp_path) -> None:
    run = fake_run(tmp_path)
    before = snapshot(run)
    res = mk3s_train("--resume", str(run), "--algo", "sac", cwd=tmp_path)
    assert res.returncode == 2, res.stderr
    refused(res.stderr, "--algo sac conflicts with the resumed run's ppo")
    assert snapshot(run) == before


# --------------------------------------------------------------------------------------------
# More bad values through cli.main (in-process; the sentinel stops a regression before any work)


@pytest.mark.parametrize(
    "algo, over, named",
    [
        ("ppo", {"n_envs": 100_000_000}, ("n_envs = 100000000", f"[1, {MAX_ENVS}]")),
        ("ppo", {"n_steps": 10_000_000_000_000}, ("n_steps = 10000000000000", f"[1, {MAX_SAMPLES}]")),
        ("ppo", {"n_steps": 2048, "n_envs": 1024, "batch_size": 64}, ("n_steps * n_envs", str(MAX_SAMPLES))),
        ("ppo", {"batch_size": 16}, ("batch_size = 16", "e.g. 8")),  # SB3 shrank it to the rollout
        ("ppo", {"n_steps": 50, "batch_size": None}, ("batch_size = 64 (the default)", "e.g. 50")),
        ("ppo", {"n_steps": 1, "batch_size": 2}, ("batch_size = 2", "at least 2")),
        ("ppo", {"gae_lambda": 1.5}, ("gae_lambda = 1.5", "[0, 1]")),
        ("ppo", {"gamma": -0.1}, ("gamma = -0.1", "[0, 1]")),
        ("ppo", {"policy_kwargs": "dict(net_arch=[8], log_std_init=-30.0)"}, ("log_std_init = -30.0",)),
        ("ppo", {"policy_kwargs": "dict(net_arch=[1000000000])"}, ("net_arch", "[1, 4096]")),
        ("sac", {"buffer_size": 2 * MAX_SAMPLES}, ("buffer_size", f"[1, {MAX_SAMPLES}]")),
        ("sac", {"tau": 1.5}, ("tau = 1.5", "(0, 1]")),
        ("sac", {"gamma": 2.0}, ("gamma = 2.0", "[0, 1]")),
        ("sac", {"ent_coef": "auto_-1"}, ("ent_coef = 'auto_-1'", "init > 0")),  # SB3 asserted
        ("sac", {"ent_coef": "auto_x"}, ("ent_coef = 'auto_x'",)),
        ("sac", {"policy_kwargs": "dict(net_arch=[8], log_std_init=1000.0)"}, ("log_std_init = 1000.0",)),
        ("td3", {"gamma": 1.01}, ("gamma = 1.01",)),
        ("td3", {"tau": 0.0}, ("tau = 0.0",)),
        ("td3", {"batch_size": 2 * MAX_SAMPLES}, ("batch_size",)),
    ],
)
def test_a_bad_zoo_value_is_one_line_before_any_work(tmp_path, capsys, no_training, algo, over, named) -> None:
    entry = {**(BASE if algo == "ppo" else OFF), **over}
    conf = write(tmp_path / f"{algo}.yml", {CHAPTER: {k: v for k, v in entry.items() if v is not None}})
    out = tmp_path / "run"
    assert cli_exit(["--algo", algo, "--conf-file", str(conf), "--out", str(out), "--total-timesteps", "1"]) == 2
    refused(capsys.readouterr().err, str(conf), *named)
    assert nothing_in(out)


@pytest.mark.parametrize(
    "algo, settings, named",
    [
        ("ppo", {"pole_log_std_init": 5.0}, ("pole_log_std_init = 5.0", "[-20, 2]")),
        ("ppo", {"obs_stats_tasks": 2_000_000}, ("obs_stats_tasks", "[1, 1000000]")),  # rng.choice refused it
        ("ppo", {"pretrain_tasks": 2_000_000}, ("pretrain_tasks", "[0, 1000000]")),
        ("ppo", {"pretrain_workers": 100_000}, ("pretrain_workers", "[1, 64]")),
        ("ppo", {"eval_tasks": 100_000_000}, ("eval_tasks", "[1, 10000]")),
        ("ppo", {"corner_hidden": 10**9}, ("corner_hidden", "[1, 4096]")),
    ],
)
def test_a_bad_project_setting_is_one_line_before_any_work(tmp_path, capsys, no_training, algo, settings,
                                                           named) -> None:  # fmt: skip
    conf = zoo_file(tmp_path)
    extras = write(tmp_path / "mk3s_train.yaml", {CHAPTER: {algo: settings}})
    out = tmp_path / "run"
    argv = ["--conf-file", str(conf), "--mk3s-config", str(extras), "--out", str(out), "--total-timesteps", "1"]
    assert cli_exit(argv) == 2
    refused(capsys.readouterr().err, str(extras), *named)
    assert nothing_in(out)


def test_a_seed_numpy_cannot_take_is_a_usage_error(tmp_path, capsys, no_training) -> None:
    out = tmp_path / "run"
    assert cli_exit(["--seed", str(2**32), "--out", str(out)]) == 2
    assert "--seed" in one_line(capsys.readouterr().err)
    assert nothing_in(out)


def test_a_diverging_run_ends_with_one_error_line_not_a_tensor(tmp_path, capsys) -> None:
    conf = zoo_file(tmp_path, learning_rate=1.0e8, policy_kwargs="dict(net_arch=[8], log_std_init=2.0)")
    extras = write(tmp_path / "mk3s_train.yaml", FAST)
    rc = tr.main(["--conf-file", str(conf), "--mk3s-config", str(extras), "--out", str(tmp_path / "run"),
                  "--total-timesteps", "64", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and "tensor(" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(PREFIX) and "diverged" in last and "learning_rate" in last


# --------------------------------------------------------------------------------------------
# --resume and the other flags


def fake_run(tmp_path: Path) -> Path:
    """A run directory as ``mk3s train`` leaves it (config.yaml and a checkpoint) from ``conf.yml``."""
    write(tmp_path / "conf.yml", {CHAPTER: BASE})
    write(tmp_path / "extras.yaml", FAST)
    hp = resolved(tmp_path / "conf.yml", tmp_path / "extras.yaml")
    run = tmp_path / "R"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_text(tr.RunSpec("ppo", CHAPTER, 0, 8, hp).to_yaml())
    (run / "checkpoints" / "rl_model_8_steps.zip").write_bytes(b"")
    return run


def resolved(conf: Path, extras: Path) -> dict:
    from mk3s_gym.agents.config import load_config, resolve

    return resolve(load_config("ppo", conf, extras), CHAPTER, "ppo")


def snapshot(run: Path) -> list[tuple[str, int, int]]:
    return sorted((str(p.relative_to(run)), p.stat().st_size, p.stat().st_mtime_ns) for p in run.rglob("*"))


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--algo", "sac"], "--algo sac conflicts with the resumed run's ppo"),
        (["--env", RANDOM], f"--env {RANDOM} conflicts with the resumed run's {CHAPTER}"),
        (["--seed", "1"], "--seed 1 conflicts with the resumed run's 0"),
        (["--total-timesteps", "9"], "--total-timesteps 9 conflicts with the resumed run's 8"),
        (["--out", "elsewhere"], "--out elsewhere conflicts with --resume"),
        (["--conf-file", "{other_conf}"], "conflicts with the resumed run's n_steps = 8 (the file gives 16)"),
        (["--conf-file", "{empty_conf}"], f"has no entry for the resumed run's {CHAPTER}"),
        (["--mk3s-config", "{other_extras}"], "conflicts with the resumed run's eval_freq = 0 (the file gives 100)"),
        (["--config", "old.yaml"], "--config old.yaml is gone"),
    ],
)
def test_resume_refuses_a_flag_that_differs_from_the_run(tmp_path, capsys, monkeypatch, no_training, flags,
                                                         named) -> None:  # fmt: skip
    run = fake_run(tmp_path)
    zoo_file(tmp_path, "other.yml", n_steps=16, batch_size=16)
    write(tmp_path / "empty.yml", {RANDOM: BASE})
    write(tmp_path / "other_extras.yaml", {CHAPTER: {"ppo": {"eval_freq": 100, "checkpoint_freq": 8}}})
    paths = {"other_conf": tmp_path / "other.yml", "empty_conf": tmp_path / "empty.yml",
             "other_extras": tmp_path / "other_extras.yaml"}  # fmt: skip
    flags = [f.format(**paths) for f in flags]
    monkeypatch.chdir(tmp_path)
    before = snapshot(run)
    assert cli_exit(["--resume", str(run), *flags]) == 2
    line = refused(capsys.readouterr().err, flags[0], named)
    assert "drop" in line or "gone" in line  # what to do instead
    assert snapshot(run) == before


def test_resume_takes_flags_that_agree_with_the_run(tmp_path, capsys, monkeypatch) -> None:
    run = fake_run(tmp_path)
    seen = {}

    def fake_train(spec, run_dir, **kwargs):
        seen.update(spec=spec, run=run_dir, **kwargs)
        raise KeyboardInterrupt  # stop before any work

    monkeypatch.setattr(tr, "train", fake_train)
    argv = ["--resume", str(run), "--algo", "ppo", "--env", CHAPTER, "--seed", "0", "--total-timesteps", "8",
            "--conf-file", str(tmp_path / "conf.yml"), "--mk3s-config", str(tmp_path / "extras.yaml"),
            "--out", str(run) + "/", "--vec", "dummy", "--no-progress"]  # fmt: skip
    assert cli_exit(argv) == tr.EXIT_INTERRUPTED
    assert seen["resume"] is True and seen["run"] == run and seen["vec"] == "dummy"  # --vec: per session
    assert seen["spec"] == tr.RunSpec.from_yaml(run / "config.yaml")


def test_resume_without_a_checkpoint_is_refused_before_the_env_is_built(tmp_path, capsys, no_training) -> None:
    run = fake_run(tmp_path)
    (run / "checkpoints" / "rl_model_8_steps.zip").unlink()
    assert cli_exit(["--resume", str(run), "--no-progress"]) == 2
    refused(capsys.readouterr().err, "no checkpoint")


@pytest.mark.parametrize(
    "edit, named",
    [
        (lambda doc: doc.update(seed=-1), "seed = -1"),
        (lambda doc: doc.update(seed="zero"), "seed = 'zero'"),
        (lambda doc: doc.update(total_timesteps=0), "total_timesteps = 0"),
        (lambda doc: doc["hyperparams"].update(gamma=3.0), "gamma = 3.0"),
        (lambda doc: doc["hyperparams"].update(batch_size=1), "batch_size = 1"),
        (lambda doc: doc["hyperparams"].update(log_std_init=9.0), "log_std_init = 9.0"),
    ],
)
def test_a_hand_edited_run_config_is_checked_on_resume(tmp_path, capsys, no_training, edit, named) -> None:
    run = fake_run(tmp_path)
    doc = yaml.safe_load((run / "config.yaml").read_text())
    edit(doc)
    write(run / "config.yaml", doc)
    assert cli_exit(["--resume", str(run), "--no-progress"]) == 2
    refused(capsys.readouterr().err, str(run / "config.yaml"), named)


# --------------------------------------------------------------------------------------------
# YAML errors: one line, every file the agents code reads


def test_every_yaml_file_of_mk3s_train_gives_a_one_line_error(tmp_path) -> None:
    bad = tmp_path / "bad.yml"
    bad.write_text(f"{CHAPTER}:\n  n_steps: [8\n")
    for load in (lambda: load_zoo(bad, "ppo"), lambda: load_extras(bad), lambda: tr.RunSpec.from_yaml(bad)):
        with pytest.raises(ConfigError) as exc:
            load()
        msg = str(exc.value)
        assert "\n" not in msg and msg.startswith(f"{bad}: not valid YAML at line 3, column 1"), msg
    bad.write_text(f"{CHAPTER}:\n  n_steps: 8\n  n_steps: 16\n")  # PyYAML alone keeps the last
    with pytest.raises(ConfigError, match="the key 'n_steps' is given twice"):
        load_zoo(bad, "ppo")


def test_a_corrupt_run_config_beside_a_model_is_one_line(tmp_path) -> None:
    import gymnasium as gym
    from mk3s_gym.agents.common import load_sb3_policy
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make(CHAPTER), n_steps=8, batch_size=8, device="cpu")
    model.save(tmp_path / "model.zip")
    (tmp_path / "config.yaml").write_text("hyperparams: {prior: arc\n")
    with pytest.raises(ConfigError) as exc:
        load_sb3_policy(tmp_path / "model.zip")
    assert "\n" not in str(exc.value) and "not valid YAML at line 2" in str(exc.value)


YAMLISH = st.text(alphabet=st.sampled_from(list("ab1:-[]{},'\"!&*#|>%@`? \t\n\x01")), max_size=40)


@settings(deadline=None)  # the nesting example takes seconds
@given(YAMLISH)
@example("a: !!int abc")
@example("a: !!map [1]")
@example("a: !!binary 1")
@example("a: !!timestamp x")
@example("[" * 3000)
def test_any_text_parses_or_is_one_config_error_line(text) -> None:
    try:
        parse_yaml(text, "F")
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(exc).startswith("F: not valid YAML")


# --------------------------------------------------------------------------------------------
# The loader's ranges (properties)

NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10))


@given(NUMBERS, st.sampled_from([("ppo", "gamma"), ("sac", "gamma"), ("td3", "gamma"), ("sac", "tau"),
                                 ("td3", "tau")]))  # fmt: skip
@example(2.0, ("ppo", "gamma"))
@example(0.0, ("sac", "tau"))
@example(1.0, ("td3", "gamma"))
@example(0.0, ("ppo", "gamma"))
def test_a_discount_or_tau_is_taken_exactly_in_0_1(value, algo_key) -> None:
    """gamma in [0, 1] (0: the one-step episodes' natural discount, as SB3 takes it); tau in (0, 1]."""
    algo, key = algo_key
    entry = {**(BASE if algo == "ppo" else OFF), key: value}
    low_ok = value >= 0 if key == "gamma" else value > 0
    if math.isfinite(value) and low_ok and value <= 1:
        assert parse_zoo_entry(entry, algo, "f")[key] == value
    else:
        with pytest.raises(ConfigError, match=key):
            parse_zoo_entry(entry, algo, "f")


@given(NUMBERS)
@example(0.0)
@example(1.0)
@example(1.0000001)
def test_gae_lambda_is_taken_exactly_in_0_1_closed(value) -> None:
    if math.isfinite(value) and 0 <= value <= 1:
        assert parse_zoo_entry({**BASE, "gae_lambda": value}, "ppo", "f")["gae_lambda"] == value
    else:
        with pytest.raises(ConfigError, match="gae_lambda"):
            parse_zoo_entry({**BASE, "gae_lambda": value}, "ppo", "f")


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-100, 100)),
       st.sampled_from(["ppo", "sac", "pole"]))  # fmt: skip
@example(1000.0, "ppo")
@example(2.0, "pole")
@example(-20.0, "sac")
@example(-20.5, "pole")
def test_log_std_init_is_taken_exactly_in_its_documented_range(value, which) -> None:
    lo, hi = LOG_STD_RANGE
    ok = math.isfinite(value) and lo <= value <= hi
    if which == "pole":

        def parse() -> float:
            return parse_extras({CHAPTER: {"ppo": {"pole_log_std_init": value}}}, "x")[CHAPTER]["ppo"][
                "pole_log_std_init"]  # fmt: skip
    else:

        def parse() -> float:
            entry = {**(BASE if which == "ppo" else OFF), "policy_kwargs": {"net_arch": [8], "log_std_init": value}}
            return parse_zoo_entry(entry, which, "f")["log_std_init"]

    if ok:
        assert parse() == value
    else:
        with pytest.raises(ConfigError, match="log_std_init"):
            parse()


@given(st.integers(1, 64), st.integers(1, 8), st.integers(1, 600))
@example(8, 1, 1)
@example(1, 1, 1)
@example(8, 2, 16)
@example(8, 1, 16)
def test_ppo_batch_size_is_taken_from_2_to_the_rollout(n_steps, n_envs, batch_size) -> None:
    """SB3 asserts on 1 and shrinks a batch larger than the rollout; a non-divisor trains (a shorter
    last mini-batch, as in rl-zoo)."""
    entry = {**BASE, "n_steps": n_steps, "n_envs": n_envs, "batch_size": batch_size}
    if 2 <= batch_size <= n_steps * n_envs:
        assert parse_zoo_entry(entry, "ppo", "f")["batch_size"] == batch_size
    else:
        with pytest.raises(ConfigError, match="batch_size"):
            parse_zoo_entry(entry, "ppo", "f")


@given(st.integers(1, 2**40), st.integers(1, 2**30))
@example(2**20, 1)
@example(2**20, 2)
@example(1024, 1024)
@example(1024, 1025)
def test_ppo_rollout_and_sub_envs_have_an_upper_bound(n_steps, n_envs) -> None:
    entry = {**BASE, "n_steps": n_steps, "n_envs": n_envs, "batch_size": n_steps}
    if n_envs <= MAX_ENVS and n_steps * n_envs <= MAX_SAMPLES and n_steps >= 2:
        parse_zoo_entry(entry, "ppo", "f")
    else:
        with pytest.raises(ConfigError, match="n_envs|n_steps|batch_size"):
            parse_zoo_entry(entry, "ppo", "f")


def test_the_resolved_check_sees_the_same_bounds() -> None:
    """A run's config.yaml (check_resolved) is held to the loader's ranges."""
    good = {"total_timesteps": 8, "net_arch": [8], "n_steps": 8, "batch_size": 8}
    check_resolved(good, "ppo", "c")
    for bad in ({"gamma": 1.5}, {"gae_lambda": -0.1}, {"batch_size": 9}, {"n_envs": MAX_ENVS + 1},
                {"log_std_init": 2.5}, {"pole_log_std_init": -21.0}):  # fmt: skip
        with pytest.raises(ConfigError, match=next(iter(bad))):
            check_resolved({**good, **bad}, "ppo", "c")
