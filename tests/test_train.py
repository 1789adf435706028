"""agents/train.py (``mk3s train``): runs of PPO / SAC / TD3, export, cloning, config, resume after SIGINT."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import gymnasium as gym  # noqa: E402
from mk3s_gym.agents import train as tr  # noqa: E402
from mk3s_gym.agents.common import ALGOS, AffineExtractor, behaviour_clone, observation_stats  # noqa: E402
from mk3s_gym.agents.config import (  # noqa: E402
    keys,
    load_agents,
    load_zoo,
    parse_extras,
    parse_zoo,
    resolve,
    to_zoo,
)

import mk3s_gym  # noqa: E402,F401  (registers the env ids)
from mk3s_gym import cli  # noqa: E402
from mk3s_gym.config import ConfigError, experiment_task  # noqa: E402
from mk3s_gym.envs import observe  # noqa: E402
from mk3s_gym.policy import load_policy  # noqa: E402
from mk3s_gym.tasks import random_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CHAPTER, RANDOM = "mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0"
ALGO_NAMES = ("ppo", "sac", "td3")
TOTAL = 300
_OFF = {"learning_starts": 50, "batch_size": 32, "buffer_size": 5000, "net_arch": [16, 16], "eval_freq": 100,
        "checkpoint_freq": 100}  # fmt: skip
SMALL = {
    CHAPTER: {
        "ppo": {
            "n_steps": 32,
            "batch_size": 32,
            "n_epochs": 2,
            "net_arch": [16, 16],
            "eval_freq": 100,
            "checkpoint_freq": 100,
            "learning_rate": 1.0e-3,
        },  # fmt: skip
        "sac": dict(_OFF),
        "td3": dict(_OFF),
    }
}


def write_yaml(path: Path, doc: object) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def write_configs(directory: Path, doc: dict) -> Path:
    """``doc`` ({env: {algo: resolved keys}}) as zoo files and mk3s_train.yaml in ``directory``; the directory.

    Entries get ``total_timesteps`` 20000 and ``net_arch`` [64, 64] unless they set them (zoo needs both).
    """
    directory.mkdir(parents=True, exist_ok=True)
    zoo: dict = {algo: {} for algo in ALGO_NAMES}
    extras: dict = {}
    for env_id, algos in doc.items():
        for algo, hp in algos.items():
            z, e = to_zoo({"total_timesteps": 20_000, "net_arch": [64, 64], **hp}, algo)
            zoo[algo][env_id] = z
            if e:
                extras.setdefault(env_id, {})[algo] = e
    for algo in ALGO_NAMES:
        write_yaml(directory / f"{algo}.yml", zoo[algo])
    write_yaml(directory / "mk3s_train.yaml", extras)
    return directory


def conf_args(directory: Path, algo: str = "ppo") -> list[str]:
    """The CLI arguments of mk3s train for ``algo``'s files in ``directory``."""
    return ["--conf-file", str(directory / f"{algo}.yml"), "--mk3s-config", str(directory / "mk3s_train.yaml")]


def exit_code(argv: list[str]) -> int:
    """train.main's return value, or argparse's SystemExit code."""
    try:
        return tr.main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def one_line_error(err: str, prefix: str) -> None:
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith(prefix), err


@pytest.fixture(scope="module")
def small_config(tmp_path_factory) -> Path:
    return write_configs(tmp_path_factory.mktemp("cfg"), SMALL)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, small_config):
    """trained(algo) -> (run dir, exit code) of a 300-step run on ChapterPath (each algo trained once)."""
    cache: dict[str, tuple[Path, int]] = {}

    def get(algo: str) -> tuple[Path, int]:
        if algo not in cache:
            run = tmp_path_factory.mktemp(f"run-{algo}") / "run"
            rc = tr.main(["--algo", algo, "--env", CHAPTER, *conf_args(small_config, algo), "--out", str(run),
                          "--total-timesteps", str(TOTAL), "--no-progress"])  # fmt: skip
            cache[algo] = (run, rc)
        return cache[algo]

    return get


def test_packaged_config_loads() -> None:
    cfg = load_agents(ROOT / "configs")
    assert cfg == load_agents() == load_agents(tr.packaged_config())  # the built-in files
    assert set(cfg) == set(mk3s_gym.ENV_IDS)  # every id has hyperparameters (zoo needs an entry per id)
    for env_id in cfg:
        assert set(cfg[env_id]) == set(ALGO_NAMES)
        for algo in ALGO_NAMES:
            assert tuple(resolve(cfg, env_id, algo)) == keys(algo)
    assert not (ROOT / "configs" / "agents.yaml").exists()  # one source of each value


# --------------------------------------------------------------------------------------------
# 1. Smoke run per algorithm; 2. export equivalence


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_smoke_run_writes_every_output(trained, small_config, algo) -> None:
    run, rc = trained(algo)
    assert rc == 0
    for name in ("config.yaml", "model.zip", "policy.npz", "evaluations.csv", "summary.json", "training_curve.png"):
        assert (run / name).is_file(), name
    assert (run / "training_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any(p.is_file() for p in (run / "tb").rglob("*"))
    assert (run / "checkpoints" / "rl_model_100_steps.zip").is_file()
    if algo != "ppo":
        assert (run / "checkpoints" / "rl_model_replay_buffer_100_steps.pkl").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["algo"] == algo and summary["env"] == CHAPTER
    assert summary["timesteps"] >= TOTAL and summary["env_steps_per_s"] > 0
    assert len(summary["sessions"]) == 1 and not summary["sessions"][0]["interrupted"]
    assert summary["sessions"][0]["vec"] == "native"  # the env's own vector env by default
    with open(run / "evaluations.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    steps = [int(r["timesteps"]) for r in rows]
    assert steps[0] == 0 and steps[-1] == summary["timesteps"] and steps == sorted(steps) and len(steps) >= 4
    assert all(np.isfinite(float(r["mean_reward"])) for r in rows)

    spec = tr.RunSpec.from_yaml(run / "config.yaml")
    assert (spec.algo, spec.env, spec.seed, spec.total_timesteps) == (algo, CHAPTER, 0, TOTAL)
    overrides = SMALL[CHAPTER][algo]
    assert {k: spec.hyperparams[k] for k in overrides} == overrides
    assert spec.hyperparams == resolve(load_agents(small_config), CHAPTER, algo)


def test_summary_records_the_command_of_main_argv(trained) -> None:
    run, rc = trained("ppo")
    assert rc == 0
    command = json.loads((run / "summary.json").read_text())["sessions"][0]["command"]
    assert command.startswith("mk3s train ") and f"--total-timesteps {TOTAL}" in command


def observation_batch() -> np.ndarray:
    """RandomPath tasks, the chapter's path and small perturbations of it (where the actions are not saturated)."""
    chapter = observe(experiment_task())
    rng = np.random.default_rng(0)
    near = chapter + 0.01 * rng.standard_normal((6, chapter.size)).astype(np.float32)
    return np.concatenate([np.stack([observe(random_task(k)) for k in range(6)]), chapter[None], near]).astype(
        np.float32
    )


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_exported_policy_acts_as_the_model(trained, algo) -> None:
    run, rc = trained(algo)
    assert rc == 0
    obs = observation_batch()
    model = ALGOS[algo].load(run / "model.zip", device="cpu")
    expected = model.predict(obs, deterministic=True)[0]
    assert np.abs(expected).max() <= 1.0
    # the check is not trivial: some actions lie strictly inside (-1, 1) and they vary with the observation
    assert np.any(np.abs(expected) < 0.99) and np.ptp(expected, axis=0).max() > 1e-3
    npz = load_policy(run / "policy.npz")
    assert npz.env_id == CHAPTER and npz.squash == ("clip" if algo == "ppo" else "tanh")
    assert npz.meta["algo"] == algo and npz.meta["timesteps"] == model.num_timesteps
    np.testing.assert_allclose(npz.act(obs), expected, atol=1e-5)
    np.testing.assert_allclose(npz.act(obs[0]), expected[0], atol=1e-5)  # one observation
    zipped = load_policy(run / "model.zip")
    assert zipped.env_id == CHAPTER
    np.testing.assert_allclose(zipped.act(obs), expected, atol=1e-5)


# --------------------------------------------------------------------------------------------
# 3. Behaviour cloning


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_behaviour_clone_fits_targets(algo) -> None:
    import torch as th

    obs = np.stack([observe(random_task(k)) for k in range(20)])
    targets = np.random.default_rng(1).uniform(-0.7, 0.7, (20, 9)).astype(np.float32)
    shift, scale = observation_stats(obs)
    env = gym.make(RANDOM)
    kw = {} if algo == "ppo" else {"buffer_size": 100, "learning_starts": 10}
    th.manual_seed(0)
    model = ALGOS[algo]("MlpPolicy", env, seed=0, device="cpu", verbose=0, policy_kwargs={
        "features_extractor_class": AffineExtractor, "features_extractor_kwargs": {"shift": shift, "scale": scale},
        "net_arch": [32, 32]}, **kw)  # fmt: skip

    def mse() -> float:
        return float(np.mean((model.predict(obs, deterministic=True)[0] - targets) ** 2))

    before = mse()
    losses = behaviour_clone(model, obs, targets, epochs=150, lr=3e-3, batch_size=10, seed=0)
    after = mse()
    assert len(losses) == 150 and losses[-1] < 0.1 * losses[0]
    assert after < 0.1 * before, (before, after)
    assert after == pytest.approx(losses[-1], rel=0.5, abs=1e-3)  # the loss is the deterministic actor's error
    if algo == "td3":
        for a, b in zip(model.policy.actor.parameters(), model.policy.actor_target.parameters()):
            assert th.equal(a, b)


# --------------------------------------------------------------------------------------------
# 4. Config loader


MLP = {"n_timesteps": 100, "policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[16])"}


@pytest.mark.parametrize(
    "algo, entry, named",
    [
        ("ppo", {**MLP, "n_step": 32}, "n_step"),
        ("ppo", {**MLP, "learning_rate": "1e-3"}, "learning_rate"),
        ("ppo", {**MLP, "learning_rate": "lin_3e-4"}, "lin_"),
        ("sac", {**MLP, "gamma": "high"}, "gamma"),
        ("ppo", {**MLP, "n_steps": -1}, "n_steps"),
        ("ppo", {**MLP, "batch_size": 0}, "batch_size"),
        ("ppo", {**MLP, "n_epochs": 2.5}, "n_epochs"),
        ("ppo", {**MLP, "n_epochs": True}, "n_epochs"),
        ("sac", {**MLP, "learning_rate": True}, "learning_rate"),
        ("ppo", {**MLP, "n_timesteps": 0}, "n_timesteps"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=[])"}, "net_arch"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=[16, 0])"}, "net_arch"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=dict(pi=[8], vf=[8]))"}, "net_arch"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=[8], activation_fn=nn.GELU)"}, "activation_fn"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=[8], ortho_init=False)"}, "ortho_init"),
        ("ppo", {**MLP, "policy_kwargs": "dict(log_std_init=-1.0)"}, "net_arch"),
        ("ppo", {**MLP, "policy_kwargs": "[64, 64]"}, "dict"),
        ("ppo", {**MLP, "policy_kwargs": "dict(net_arch=[8]"}, "policy_kwargs"),
        ("td3", {**MLP, "policy_kwargs": "dict(net_arch=[8], log_std_init=-1.0)"}, "log_std_init"),
        ("ppo", {**MLP, "gamma": -0.5}, "gamma"),
        ("sac", {**MLP, "ent_coef": "manual"}, "ent_coef"),
        ("ppo", {**MLP, "policy": "CnnPolicy"}, "policy"),
        ("ppo", {k: v for k, v in MLP.items() if k != "policy"}, "policy"),
        ("ppo", {k: v for k, v in MLP.items() if k != "n_timesteps"}, "n_timesteps"),
        ("ppo", {k: v for k, v in MLP.items() if k != "policy_kwargs"}, "policy_kwargs"),
        ("ppo", {**MLP, "normalize": True}, "normalize"),
        ("ppo", {**MLP, "env_wrapper": "rl_zoo3.wrappers.TimeFeatureWrapper"}, "env_wrapper"),
        ("ppo", {**MLP, "env_wrapper": [{"mk3s_gym.agents.common.ArcPriorWrapper": {"velocity_margin": 0.1}}]},
         "accel_fraction"),
        ("ppo", {**MLP, "env_wrapper": [{"mk3s_gym.agents.common.ArcPriorWrapper": {"accel_fraction": 1.5}}]},
         "accel_fraction"),
        ("ppo", {**MLP, "eval_freq": 100}, "mk3s_train.yaml"),  # a project setting in the zoo file
        ("ppo", {**MLP, "prior": "arc"}, "env_wrapper"),  # the old key: the hint says where it went
        ("sac", {**MLP, "noise_type": "normal", "noise_std": 0.1}, "noise_type"),
        ("td3", {**MLP, "noise_type": "ornstein-uhlenbeck", "noise_std": 0.1}, "noise_type"),
        ("td3", {**MLP, "noise_type": "normal"}, "noise_std"),
        ("ppo", {"ppo": {}, "sac": {}}, "agents.yaml"),  # the old layout, env id -> algorithm
        ("ppo", [1, 2], "mapping"),
    ],
)  # fmt: skip
def test_bad_zoo_entry_names_the_key(algo, entry, named) -> None:
    with pytest.raises(ConfigError, match=named):
        parse_zoo({CHAPTER: entry}, algo, "cfg.yml")


def test_a_zoo_file_of_an_unknown_env_id_is_rejected() -> None:
    with pytest.raises(ConfigError, match="Foo-v0"):
        parse_zoo({"Foo-v0": MLP}, "ppo", "cfg.yml")


@pytest.mark.parametrize(
    "doc, named",
    [
        ({"Foo-v0": {"ppo": {}}}, "Foo-v0"),
        ({CHAPTER: {"a2c": {}}}, "a2c"),
        ({CHAPTER: {"td3": {"checkpoint_freq": 0}}}, "checkpoint_freq"),
        ({CHAPTER: {"ppo": {"eval_tasks": 2.0}}}, "eval_tasks"),
        ({CHAPTER: {"ppo": {"policy": "lstm"}}}, "policy"),
        ({CHAPTER: {"sac": {"policy": "corner"}}}, "policy"),  # the corner policy is PPO's
        ({CHAPTER: {"ppo": {"pretrain_vt_scale": 1.5}}}, "pretrain_vt_scale"),
        ({CHAPTER: {"ppo": {"pretrain_labels": "search"}}}, "pretrain_labels"),
        ({CHAPTER: {"ppo": {"pole_prior": [1000.0, 50.0]}}}, "pole_prior"),
        ({CHAPTER: {"ppo": {"pole_prior": [1000.0, 0.5, 1000.0]}}}, "pole_prior"),
        ({CHAPTER: {"ppo": {"residual_log_range": [0.0, 1.0]}}}, "residual_log_range"),
        ({CHAPTER: {"ppo": {"plannable": 1}}}, "plannable"),
        ({CHAPTER: {"ppo": {"learning_rate": 1.0e-3}}}, "configs/ppo.yml"),  # a zoo key: the hint says so
        ({CHAPTER: {"ppo": {"net_arch": [8]}}}, "policy_kwargs"),
        ({CHAPTER: {"ppo": [1, 2]}}, "ppo"),
    ],
)
def test_bad_project_settings_name_the_key(doc, named) -> None:
    with pytest.raises(ConfigError, match=named):
        parse_extras(doc, "mk3s_train.yaml")


def test_good_config_values_are_accepted() -> None:
    zoo = parse_zoo({CHAPTER: {**MLP, "learning_rate": 1, "policy_kwargs": "dict(net_arch=[8], log_std_init=-2)"}},
                    "ppo", "cfg.yml")  # fmt: skip
    assert zoo[CHAPTER] == {"total_timesteps": 100, "learning_rate": 1.0, "net_arch": [8], "log_std_init": -2.0}
    assert isinstance(zoo[CHAPTER]["learning_rate"], float)
    sac = parse_zoo({CHAPTER: {**MLP, "ent_coef": "auto_0.1", "policy_kwargs": {"net_arch": [8]}}}, "sac", "c")
    assert sac[CHAPTER]["ent_coef"] == "auto_0.1" and sac[CHAPTER]["net_arch"] == [8]
    wrapped = parse_zoo({CHAPTER: {**MLP, "env_wrapper": "mk3s_gym.agents.common.ArcPriorWrapper"}}, "ppo", "c")
    assert wrapped[CHAPTER]["prior"] == "arc" and "prior_accel_fraction" not in wrapped[CHAPTER]
    extras = parse_extras({CHAPTER: {"ppo": {"eval_freq": 0}, "td3": None}}, "mk3s_train.yaml")
    assert extras[CHAPTER] == {"ppo": {"eval_freq": 0}, "td3": {}}


def test_ppo_ent_coef_must_be_a_number() -> None:
    with pytest.raises(ConfigError, match="ent_coef"):
        parse_zoo({CHAPTER: {**MLP, "ent_coef": "auto"}}, "ppo", "cfg.yml")


def test_to_zoo_is_the_inverse_of_the_loader() -> None:
    cfg = load_agents()
    for env_id in cfg:
        for algo in ALGO_NAMES:
            hp = resolve(cfg, env_id, algo)
            zoo, extras = to_zoo(hp, algo)
            back = {**parse_zoo({env_id: zoo}, algo, "z")[env_id], **parse_extras({env_id: {algo: extras}}, "e")[
                env_id][algo]}  # fmt: skip
            assert resolve({env_id: {algo: back}}, env_id, algo) == hp


def test_an_entry_missing_from_the_zoo_file_is_an_error(tmp_path, capsys) -> None:
    d = write_configs(tmp_path / "cfg", {RANDOM: {"ppo": {}}})
    with pytest.raises(ConfigError, match="no ppo hyperparameters"):
        resolve(load_agents(d), CHAPTER, "ppo")
    assert tr.main([*conf_args(d), "--env", CHAPTER, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and CHAPTER in err and "ppo.yml" in err


def test_yaml_1e_minus_3_is_a_string_and_the_error_says_so(tmp_path) -> None:
    p = tmp_path / "ppo.yml"
    p.write_text(f"{CHAPTER}:\n  n_timesteps: 10\n  policy: MlpPolicy\n  learning_rate: 1e-3\n")
    with pytest.raises(ConfigError, match=r"learning_rate.*1\.0e-3"):
        load_zoo(p, "ppo")
    p.write_text(f"{CHAPTER}:\n  ppo: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_zoo(p, "ppo")


def test_bad_config_through_the_cli_exits_2_and_writes_nothing(tmp_path, capsys) -> None:
    p = tmp_path / "ppo.yml"
    p.write_text(f"{CHAPTER}:\n  n_timesteps: 10\n  policy: MlpPolicy\n  learning_rate: 1e-3\n")
    out = tmp_path / "run"
    rc = tr.main(["--conf-file", str(p), "--out", str(out), "--total-timesteps", "10", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("mk3s train: error:") and "learning_rate" in err
    assert not out.exists() or not any(out.iterdir())
    # the same through `mk3s train`
    assert cli.main(["train", "--conf-file", str(tmp_path / "missing.yml"), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mk3s train: error:") and "missing.yml" in err
    assert not out.exists() or not any(out.iterdir())
    # the old option: renamed, with the new ones in its error
    assert cli.main(["train", "--config", str(p), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--conf-file" in err and "--mk3s-config" in err
    assert not out.exists() or not any(out.iterdir())


# --------------------------------------------------------------------------------------------
# 5. Resume after SIGINT; refusals


def test_latest_checkpoint_takes_the_most_steps(tmp_path) -> None:
    assert tr.latest_checkpoint(tmp_path) is None
    ck = tmp_path / "checkpoints"
    ck.mkdir()
    for name in ("rl_model_100_steps.zip", "interrupted_250_steps.zip", "rl_model_200_steps.zip", "other.zip",
                 "rl_model_replay_buffer_300_steps.pkl"):  # fmt: skip
        (ck / name).write_bytes(b"")
    assert tr.latest_checkpoint(tmp_path) == (ck / "interrupted_250_steps.zip", 250)
    (ck / "rl_model_1000_steps.zip").write_bytes(b"")
    assert tr.latest_checkpoint(tmp_path) == (ck / "rl_model_1000_steps.zip", 1000)


def _start(args: list[str], cwd: Path, log: Path) -> subprocess.Popen:
    # SIGINT back to its default, so that Python installs its KeyboardInterrupt handler even when this
    # test runs in a background job (where the shell ignores SIGINT and children inherit that).
    with open(log, "wb") as fh:  # the child holds its own copy of the descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "mk3s_gym.agents.train", *args],
            cwd=cwd,
            stdout=subprocess.DEVNULL,
            stderr=fh,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def interrupt_after_first_checkpoint(algo: str, tmp_path: Path, total: int, hp: dict) -> Path:
    """Start a run in a subprocess, SIGINT it once the first periodic checkpoint is written; return its dir."""
    cfg = write_configs(tmp_path / "cfg", {CHAPTER: {algo: hp}})
    run = tmp_path / "run"
    log = tmp_path / "stderr.txt"
    proc = _start(["--algo", algo, "--env", CHAPTER, *conf_args(cfg, algo), "--out", str(run),
                   "--total-timesteps", str(total), "--no-progress"], tmp_path, log)  # fmt: skip
    first = run / "checkpoints" / f"rl_model_{hp['checkpoint_freq']}_steps.zip"
    try:
        deadline = time.monotonic() + 60
        while not first.is_file():
            assert proc.poll() is None, f"exited {proc.returncode} before a checkpoint:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"no checkpoint after 60 s:\n{log.read_text()}"
            time.sleep(0.05)
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == tr.EXIT_INTERRUPTED, log.read_text()
    assert "Traceback" not in log.read_text()
    return run


def interrupted_steps(run: Path) -> int:
    found = sorted((run / "checkpoints").glob("interrupted_*_steps.zip"))
    assert len(found) == 1, found
    return int(found[0].name.split("_")[1])


def check_sessions(run: Path, final_steps: int, interrupted_at: int) -> None:
    summary = json.loads((run / "summary.json").read_text())
    assert summary["timesteps"] == final_steps
    s = summary["sessions"]
    assert [x["interrupted"] for x in s] == [True, False]
    assert s[0]["steps"] == interrupted_at and s[0]["steps"] + s[1]["steps"] == final_steps


def test_ppo_run_killed_with_sigint_resumes_and_finishes(tmp_path, capsys) -> None:
    total, n_steps = 3000, 32
    hp = {"n_steps": n_steps, "batch_size": 32, "n_epochs": 1, "net_arch": [16, 16], "eval_freq": 1000,
          "checkpoint_freq": 200}  # fmt: skip
    run = interrupt_after_first_checkpoint("ppo", tmp_path, total, hp)
    n = interrupted_steps(run)
    assert 200 <= n < total
    assert not (run / "model.zip").exists() and not (run / "summary.json").exists()
    config = (run / "config.yaml").read_text()

    # a new run into the interrupted run's directory is refused, and leaves it as it was
    assert tr.main([*conf_args(tmp_path / "cfg"), "--out", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mk3s train: error:") and "--resume" in err and len(err.strip().splitlines()) == 1
    assert (run / "config.yaml").read_text() == config

    assert tr.main(["--resume", str(run), "--no-progress"]) == 0
    model = ALGOS["ppo"].load(run / "model.zip", device="cpu")
    assert total <= model.num_timesteps < total + n_steps * 1  # whole rollouts of n_steps x n_envs
    check_sessions(run, model.num_timesteps, n)
    first = json.loads((run / "summary.json").read_text())["sessions"][0]["command"]
    assert first.startswith("mk3s train --algo ppo") and f"--total-timesteps {total}" in first
    assert load_policy(run / "policy.npz").meta["timesteps"] == model.num_timesteps
    assert (run / "config.yaml").read_text() == config


def test_sac_run_killed_with_sigint_resumes_with_its_replay_buffer(tmp_path, monkeypatch) -> None:
    total = 800
    hp = {**_OFF, "eval_freq": 1000, "checkpoint_freq": 200}
    run = interrupt_after_first_checkpoint("sac", tmp_path, total, hp)
    n = interrupted_steps(run)
    assert 200 <= n < total
    buffer = run / "checkpoints" / f"interrupted_replay_buffer_{n}_steps.pkl"
    assert buffer.is_file()
    assert not (run / "model.zip").exists()

    sac = ALGOS["sac"]
    loaded: list[tuple[str, int]] = []
    original = sac.load_replay_buffer

    def spy(self, path, *args, **kwargs):
        original(self, path, *args, **kwargs)
        loaded.append((str(path), self.replay_buffer.size()))

    monkeypatch.setattr(sac, "load_replay_buffer", spy)
    assert tr.main(["--resume", str(run), "--no-progress"]) == 0
    # Ctrl-C stops through a callback: SB3 counts the step on which the callback says stop but
    # does not store its transition, so the buffer holds one fewer (the run loses one sample).
    assert loaded == [(str(buffer), n - 1)]
    model = sac.load(run / "model.zip", device="cpu")
    assert model.num_timesteps == total
    check_sessions(run, total, n)


def test_resume_needs_a_run_directory(tmp_path, capsys) -> None:
    assert tr.main(["--resume", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mk3s train: error:") and "config.yaml" in err
    assert list(tmp_path.iterdir()) == []


def test_new_run_into_a_finished_run_is_refused(trained, small_config, capsys) -> None:
    run, rc = trained("ppo")
    assert rc == 0
    capsys.readouterr()  # the training's own output, where this test is the first to need the run
    before = {p.name: p.stat().st_mtime_ns for p in run.iterdir()}
    rc = tr.main([*conf_args(small_config), "--out", str(run), "--total-timesteps", "10", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("mk3s train: error:") and "already holds a run" in err
    assert {p.name: p.stat().st_mtime_ns for p in run.iterdir()} == before


# --------------------------------------------------------------------------------------------
# 6. Bad CLI input


@pytest.mark.parametrize(
    "args, named",
    [
        (["--algo", "a2c"], "a2c"),
        (["--env", "Foo-v0"], "Foo-v0"),
        (["--total-timesteps", "0"], "--total-timesteps"),
        (["--total-timesteps", "many"], "--total-timesteps"),
        (["--seed", "-1"], "--seed"),
        (["--vec", "subproc"], "--vec"),
    ],
)
def test_bad_cli_input_exits_2_with_one_error_line(tmp_path, capsys, args, named) -> None:
    out = tmp_path / "run"
    assert exit_code([*args, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    one_line_error(err, "mk3s train: error:")
    assert named in err.strip().splitlines()[-1]
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# 7. mk3s tune --method policy


def test_tune_with_a_trained_policy(trained, tmp_path) -> None:
    run, rc = trained("ppo")
    assert rc == 0
    path = run / "policy.npz"
    out = tmp_path / "tune"
    assert cli.main(["tune", "--method", "policy", "--model", str(path), "--out", str(out)]) == 0
    doc = json.loads((out / "settings.json").read_text())
    want = load_policy(path).settings(experiment_task()).to_dict()
    assert doc["method"] == "policy"
    assert doc["verification"]["policy"] == want  # the policy's own proposal, as verified
    if doc["verification"]["step"] == "proposed":
        np.testing.assert_allclose(doc["corner_velocity"], want["corner_velocity"], rtol=1e-9)
        assert doc["poles"] == pytest.approx(want["poles"], rel=1e-9)
    assert str(path) in doc["note"]
    with open(out / "taught_data.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert len(rows) > 10 and all(len(r) == len(rows[0]) for r in rows)


def test_tune_with_a_missing_model_exits_2(tmp_path, capsys) -> None:
    out = tmp_path / "tune"
    missing = tmp_path / "nope.npz"
    assert cli.main(["tune", "--method", "policy", "--model", str(missing), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    one_line_error(err, "mk3s: error:")  # after the command's progress line
    assert err.count("error:") == 1 and "nope.npz" in err.strip().splitlines()[-1]
    assert not out.exists()


def test_tune_with_the_shipped_policy(tmp_path) -> None:
    out = tmp_path / "tune"
    assert cli.main(["tune", "--method", "policy", "--out", str(out)]) == 0
    doc = json.loads((out / "settings.json").read_text())
    assert doc["method"] == "policy" and "shipped policy" in doc["note"] and doc["verified"] is True
    want = load_policy().settings(experiment_task()).to_dict()  # the proposal, before verification
    assert doc["verification"]["policy"]["poles"] == pytest.approx(want["poles"], rel=1e-9)
    if doc["verification"]["step"] == "proposed":
        assert doc["poles"] == pytest.approx(want["poles"], rel=1e-9)


def test_shipped_policies_are_randompath_corner_and_mlp_policies() -> None:
    from mk3s_gym.corner_policy import CornerPolicy
    from mk3s_gym.policy import SHIPPED_POLICY_V0, MlpPolicy
    from mk3s_gym.tasks import V1_TASK_PARAMS, random_task
    from mk3s_gym.verify import verify_settings

    pol = load_policy()
    assert isinstance(pol, CornerPolicy) and pol.env_id == "mk3s_gym/RandomPath-v1" and pol.max_corners is None
    assert pol.meta["algo"] == "ppo" and pol.vt_fraction == (0.002, 1.0)
    for task in (experiment_task(), random_task(3, V1_TASK_PARAMS)):  # any corner count, any servo
        v = verify_settings(task, pol.settings(task))
        assert v.verified and all(v.outcome.metrics.satisfies.values())
    v0 = load_policy(SHIPPED_POLICY_V0)
    assert isinstance(v0, MlpPolicy) and v0.env_id == RANDOM and v0.n_parameters < 20_000


def test_best_policy_is_the_best_evaluation(trained) -> None:
    run, rc = trained("ppo")
    assert rc == 0
    with open(run / "evaluations.csv") as f:
        rows = list(csv.DictReader(f))
    best = json.loads((run / "best.json").read_text())
    assert best["mean_reward"] == pytest.approx(max(float(r["mean_reward"]) for r in rows))
    assert load_policy(run / "best_policy.npz").meta["timesteps"] == best["timesteps"]


def test_same_seed_gives_byte_identical_policies_on_either_vector_env(tmp_path) -> None:
    """RandomPath, residual PPO on 2 envs: two native runs and a DummyVecEnv run of the same command."""
    import zipfile

    hp = {"n_envs": 2, "n_steps": 16, "batch_size": 16, "n_epochs": 2, "net_arch": [16, 16], "eval_freq": 32,
          "eval_tasks": 5, "checkpoint_freq": 32, "obs_stats_tasks": 20, "prior": "arc"}  # fmt: skip
    cfg = write_configs(tmp_path / "cfg", {RANDOM: {"ppo": hp}})
    spec = tr.RunSpec("ppo", RANDOM, 3, 64, resolve(load_agents(cfg), RANDOM, "ppo"))
    runs = {}
    for name, vec in (("a", "native"), ("b", "native"), ("c", "dummy")):
        runs[name] = tmp_path / name
        summary = tr.train(spec, runs[name], progress=False, command="mk3s train (test)", vec=vec)
        assert summary["timesteps"] == 64 and summary["sessions"][0]["vec"] == vec
    for name in ("policy.npz", "best_policy.npz", "best.json", "evaluations.csv"):
        first = (runs["a"] / name).read_bytes()
        assert (runs["b"] / name).read_bytes() == first, name
        assert (runs["c"] / name).read_bytes() == first, name
    # model.zip: SB3 stamps its members with the time and pickles its classes, but the weights are the same
    pth = [zipfile.ZipFile(runs[n] / "model.zip").read("policy.pth") for n in "abc"]
    assert pth[0] == pth[1] == pth[2]
    assert load_policy(runs["a"] / "policy.npz").prior == "arc"


def test_pole_log_std_init_sets_the_pole_entries_only(tmp_path) -> None:
    cfg = write_configs(tmp_path / "cfg", {CHAPTER: {"ppo": {"log_std_init": -4.0, "pole_log_std_init": -1.5,
                                                              "net_arch": [8], "eval_freq": 0}}})  # fmt: skip
    spec = tr.RunSpec("ppo", CHAPTER, 0, 64, resolve(load_agents(cfg), CHAPTER, "ppo"))
    model = tr.build_model(spec, tr.make_env(spec), tmp_path, lambda m: None)
    ls = model.policy.log_std.detach().numpy()
    np.testing.assert_allclose(ls[:-3], -4.0)
    np.testing.assert_allclose(ls[-3:], -1.5)


CORNER_V1 = {
    "mk3s_gym/RandomPath-v1": {
        "ppo": {
            "n_envs": 2,
            "policy": "corner",
            "prior": "arc",
            "corner_hidden": 8,
            "corner_convs": 1,
            "net_arch": [16],
            "n_steps": 16,
            "batch_size": 16,
            "n_epochs": 1,
            "eval_freq": 32,
            "eval_tasks": 2,
            "checkpoint_freq": 64,
            "pretrain_tasks": 3,
            "pretrain_epochs": 2,
            "pretrain_workers": 1,
            "pretrain_vt_scale": 0.95,
            "pretrain_pole_scale": 0.875,
            "log_std_init": -5.0,
        },  # fmt: skip
    }
}


#: The shipped kind of run: family labels, a residual scale, a pole prior and the plannable projection.
FAMILY_V1 = {"mk3s_gym/RandomPath-v1": {"ppo": {
    **{k: v for k, v in CORNER_V1["mk3s_gym/RandomPath-v1"]["ppo"].items() if not k.startswith("pretrain_")},
    "pretrain_tasks": 3, "pretrain_epochs": 2, "pretrain_workers": 1, "pretrain_labels": "family",
    "residual_log_range": [0.3, 1.0], "pole_prior": [1000.0, 50.0, 1000.0], "plannable": True,
}}}  # fmt: skip


@pytest.mark.parametrize("config", [CORNER_V1, FAMILY_V1], ids=["analytic-labels", "family-labels"])
def test_a_corner_policy_run_on_random_path_v1_is_deterministic_and_exports_a_corner_policy(tmp_path, config) -> None:
    from mk3s_gym.corner_policy import CornerPolicy

    cfg = write_configs(tmp_path / "cfg", config)
    runs = []
    out = tmp_path / "run"  # the same command twice (the policy's meta holds the command)
    for name in ("a", "b"):
        argv = ["--env", "mk3s_gym/RandomPath-v1", *conf_args(cfg), "--total-timesteps", "64", "--out", str(out),
                "--no-progress"]  # fmt: skip
        assert exit_code(argv) == 0
        runs.append(out.rename(tmp_path / name))
    for f in ("policy.npz", "best_policy.npz", "evaluations.csv"):
        assert (runs[0] / f).read_bytes() == (runs[1] / f).read_bytes(), f
    pol = load_policy(runs[0] / "policy.npz")
    assert isinstance(pol, CornerPolicy) and pol.env_id == "mk3s_gym/RandomPath-v1" and len(pol.conv_w) == 1
    assert pol.vt_fraction == (0.002, 1.0)  # the v1 codec, carried by the policy
    task = random_task(5, __import__("mk3s_gym.tasks", fromlist=["V1_TASK_PARAMS"]).V1_TASK_PARAMS)
    assert len(pol.settings(task).corner_velocity) == len(task.corner_velocity)
    # model.zip alone loads as the same corner policy
    z = load_policy(runs[0] / "model.zip")
    assert isinstance(z, CornerPolicy) and z.settings(task) == pol.settings(task)
    family = config is FAMILY_V1
    assert pol.plannable == family and (pol.pole_prior[1] > 0) == family  # 50 1/s: action 0.13
    if family:  # the poles start at their prior: (-1000, -50, -1000) 1/s but for the cloned residual
        np.testing.assert_allclose(pol.pole_prior, [1.0, 0.1326, 1.0], atol=1e-4)
