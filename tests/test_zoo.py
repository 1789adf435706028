"""rl-baselines3-zoo and Optuna on the configs that mk3s train reads (configs/{ppo,sac,td3}.yml, mk3s_train.yaml).

The zoo files are zoo's own format: zoo trains and sweeps on them (subprocesses of
``python -m rl_zoo3.train``), zoo builds from them the SB3 models whose hyperparameters
mk3s train resolves, and mk3s train resolves them to what the old ``configs/agents.yaml``
gave (frozen below), so the shipped policy's training command still gives the same bytes.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
pytest.importorskip("rl_zoo3")
optuna = pytest.importorskip("optuna")

import gymnasium as gym  # noqa: E402
from mk3s_gym.agents import train as tr  # noqa: E402
from mk3s_gym.agents.common import ALGOS, ArcPriorWrapper  # noqa: E402
from mk3s_gym.agents.config import ALGO_NAMES, SB3_KEYS, keys, load_agents, load_config, resolve  # noqa: E402

import mk3s_gym  # noqa: E402,F401  (registers the env ids)
from mk3s_gym import cli  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
# The cheapest id to train on (one fixed task, ~6 ms a step); RandomPath-v1 takes ~100 ms a step.
CHAPTER_V1 = "mk3s_gym/ChapterPath-v1"
RANDOM_V1 = "mk3s_gym/RandomPath-v1"
ROBUST = "mk3s_gym/RobustPath-v0"

# What `resolve(load_agents(configs/agents.yaml), env, algo)` gave before the hyperparameters moved to
# zoo's files (computed by the old loader on the old file, for every env id and algorithm then), with
# the corner policy's keys added since: pretrain_labels, residual_log_range, pole_prior and plannable
# (their defaults; RandomPath-v1's PPO entry is the second corner policy's, family labels on two priors).
# fmt: off
FROZEN: dict[str, dict[str, dict[str, object]]] = {
    "mk3s_gym/ChapterPath-v0": {
        "ppo": {
            "n_envs": 1, "total_timesteps": 15000, "net_arch": [64, 64], "activation": "tanh", "eval_freq": 1000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.001, "n_steps": 128, "batch_size": 64, "n_epochs": 10,
            "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5,
            "max_grad_norm": 0.5, "log_std_init": -3.5, "pole_log_std_init": -3.5, "policy": "mlp",
            "corner_hidden": 64, "corner_convs": 2, "pretrain_vt_scale": 1.0, "pretrain_pole_scale": 1.0,
            "pretrain_labels": "analytic", "residual_log_range": None, "pole_prior": None, "plannable": False,
        },
        "sac": {
            "n_envs": 1, "total_timesteps": 10000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 1000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "buffer_size": 100000, "learning_starts": 200,
            "batch_size": 128, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "ent_coef": "auto", "log_std_init": -3.0,
        },
        "td3": {
            "n_envs": 1, "total_timesteps": 10000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 1000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.001, "buffer_size": 100000, "learning_starts": 200,
            "batch_size": 128, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5, "action_noise_sigma": 0.05,
        },
    },
    "mk3s_gym/RandomPath-v0": {
        "ppo": {
            "n_envs": 2, "total_timesteps": 100000, "net_arch": [64, 64], "activation": "tanh", "eval_freq": 5000,
            "eval_tasks": 200, "checkpoint_freq": 10000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "arc",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "n_steps": 512, "batch_size": 128,
            "n_epochs": 10, "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5,
            "max_grad_norm": 0.5, "log_std_init": -4.5, "pole_log_std_init": -2.0, "policy": "mlp",
            "corner_hidden": 64, "corner_convs": 2, "pretrain_vt_scale": 1.0, "pretrain_pole_scale": 1.0,
            "pretrain_labels": "analytic", "residual_log_range": None, "pole_prior": None, "plannable": False,
        },
        "sac": {
            "n_envs": 1, "total_timesteps": 50000, "net_arch": [128, 128], "activation": "relu", "eval_freq": 5000,
            "eval_tasks": 50, "checkpoint_freq": 10000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "buffer_size": 100000, "learning_starts": 1000,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "ent_coef": "auto", "log_std_init": -3.0,
        },
        "td3": {
            "n_envs": 1, "total_timesteps": 50000, "net_arch": [128, 128], "activation": "relu", "eval_freq": 5000,
            "eval_tasks": 50, "checkpoint_freq": 10000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.001, "buffer_size": 100000, "learning_starts": 1000,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5, "action_noise_sigma": 0.05,
        },
    },
    "mk3s_gym/ChapterPath-v1": {
        "ppo": {
            "n_envs": 1, "total_timesteps": 20000, "net_arch": [64, 64], "activation": "tanh", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "n_steps": 256, "batch_size": 64, "n_epochs": 10,
            "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5,
            "max_grad_norm": 0.5, "log_std_init": -1.0, "pole_log_std_init": -1.0, "policy": "mlp",
            "corner_hidden": 64, "corner_convs": 2, "pretrain_vt_scale": 1.0, "pretrain_pole_scale": 1.0,
            "pretrain_labels": "analytic", "residual_log_range": None, "pole_prior": None, "plannable": False,
        },
        "sac": {
            "n_envs": 1, "total_timesteps": 20000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "buffer_size": 100000, "learning_starts": 500,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "ent_coef": "auto", "log_std_init": -3.0,
        },
        "td3": {
            "n_envs": 1, "total_timesteps": 20000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.001, "buffer_size": 100000, "learning_starts": 500,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5, "action_noise_sigma": 0.1,
        },
    },
    "mk3s_gym/RandomPath-v1": {
        "ppo": {
            "n_envs": 4, "total_timesteps": 4000, "net_arch": [64, 64], "activation": "tanh", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 4000, "obs_stats_tasks": 2000, "pretrain_tasks": 1500,
            "pretrain_epochs": 200, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "arc",
            "prior_accel_fraction": 0.8, "learning_rate": 3e-05, "n_steps": 128, "batch_size": 128, "n_epochs": 5,
            "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0, "vf_coef": 0.5,
            "max_grad_norm": 0.5, "log_std_init": -5.0, "pole_log_std_init": -5.0, "policy": "corner",
            "corner_hidden": 64, "corner_convs": 2, "pretrain_vt_scale": 1.0, "pretrain_pole_scale": 1.0,
            "pretrain_labels": "family", "residual_log_range": [0.3, 1.0], "pole_prior": [1000.0, 50.0, 1000.0],
            "plannable": True,
        },
        "sac": {
            "n_envs": 1, "total_timesteps": 20000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.0003, "buffer_size": 100000, "learning_starts": 500,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "ent_coef": "auto", "log_std_init": -3.0,
        },
        "td3": {
            "n_envs": 1, "total_timesteps": 20000, "net_arch": [64, 64], "activation": "relu", "eval_freq": 2000,
            "eval_tasks": 50, "checkpoint_freq": 5000, "obs_stats_tasks": 2000, "pretrain_tasks": 0,
            "pretrain_epochs": 100, "pretrain_lr": 0.001, "pretrain_workers": 2, "prior": "none",
            "prior_accel_fraction": 0.8, "learning_rate": 0.001, "buffer_size": 100000, "learning_starts": 500,
            "batch_size": 256, "tau": 0.005, "gamma": 0.99, "train_freq": 1, "gradient_steps": 1,
            "policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5, "action_noise_sigma": 0.1,
        },
    },
}
# fmt: on


def zoo(*args: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``python -m rl_zoo3.train ARGS`` in ``cwd`` (one torch thread: the nets are small)."""
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--gym-packages", "mk3s_gym", "--num-threads", "1", *args]
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


# --------------------------------------------------------------------------------------------
# The same hyperparameters as before, in zoo's files


@pytest.mark.parametrize("algo", ALGO_NAMES)
@pytest.mark.parametrize("env_id", list(FROZEN))
def test_resolved_hyperparameters_are_those_of_the_old_agents_yaml(env_id, algo) -> None:
    want = FROZEN[env_id][algo]
    for cfg in (load_agents(), load_config(algo)):  # all files at once, and what mk3s train loads for algo
        hp = resolve(cfg, env_id, algo)
        assert hp == want
        assert list(hp) == list(want)  # the same config.yaml, key for key
        assert [type(v) for v in hp.values()] == [type(v) for v in want.values()]


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_an_id_added_since_resolves_to_the_old_defaults(algo) -> None:
    """RobustPath-v0 had no entry in agents.yaml, so it took the defaults, as ChapterPath-v1 did."""
    assert resolve(load_config(algo), ROBUST, algo) == FROZEN[CHAPTER_V1][algo]


def test_the_shipped_policys_command_resolves_to_its_old_spec(tmp_path, monkeypatch) -> None:
    """``mk3s train --algo ppo --env mk3s_gym/RandomPath-v1 --seed 0 --out runs/randompath-v1`` gets the old spec."""
    seen = {}

    def fake_train(spec, run, **kwargs):
        seen["spec"], seen["run"] = spec, run
        raise KeyboardInterrupt  # stop before any work

    monkeypatch.setattr(tr, "train", fake_train)
    out = tmp_path / "randompath-v1"
    assert tr.main(["--algo", "ppo", "--env", RANDOM_V1, "--seed", "0", "--out", str(out)]) == tr.EXIT_INTERRUPTED
    want = FROZEN[RANDOM_V1]["ppo"]
    assert seen["spec"] == tr.RunSpec("ppo", RANDOM_V1, 0, want["total_timesteps"], want)
    assert seen["run"] == out


@pytest.mark.parametrize("algo", ALGO_NAMES)
def test_zoo_builds_the_models_that_mk3s_train_resolves(tmp_path, capsys, algo) -> None:
    """zoo's ExperimentManager on each entry: it takes every key, and its SB3 model has mk3s train's values."""
    from rl_zoo3.exp_manager import ExperimentManager

    cfg = load_config(algo)
    assert set(cfg) <= set(mk3s_gym.ENV_IDS)
    for env_id in cfg:
        hp = resolve(cfg, env_id, algo)
        em = ExperimentManager(argparse.Namespace(), algo, env_id, str(tmp_path / "logs"), eval_freq=-1,
                               config=str(CONFIGS / f"{algo}.yml"), seed=0, verbose=0, device="cpu")  # fmt: skip
        model, _ = em.setup_experiment()
        assert isinstance(model, ALGOS[algo]) and em.n_timesteps == hp["total_timesteps"]
        assert model.n_envs == hp["n_envs"]
        for key in SB3_KEYS[algo]:
            got = getattr(model, "lr_schedule" if key == "learning_rate" else key)
            got = got(1.0) if callable(got) else getattr(got, "frequency", got)  # schedules; train_freq
            assert got == hp[key], (env_id, key)
        pk = model.policy_kwargs
        assert list(pk["net_arch"]) == hp["net_arch"]
        assert model.policy.activation_fn.__name__.lower() == hp["activation"]
        if "log_std_init" in hp:
            assert pk["log_std_init"] == hp["log_std_init"]
        if algo == "ppo":
            assert np.allclose(model.policy.log_std.detach().numpy(), hp["log_std_init"])
        if algo == "td3":
            assert np.allclose(model.action_noise._sigma, hp["action_noise_sigma"])  # SB3 keeps no public sigma
        wrapped = model.env.env_is_wrapped(ArcPriorWrapper)
        assert all(wrapped) if hp["prior"] == "arc" else not any(wrapped)
        if hp["prior"] == "arc":
            assert model.env.get_attr("accel_fraction") == [hp["prior_accel_fraction"]] * hp["n_envs"]
        model.env.close()
    capsys.readouterr()


@pytest.mark.parametrize("env_id", [CHAPTER_V1, RANDOM_V1])
def test_sb3s_env_checker_passes_on_the_envs_zoo_builds(env_id) -> None:
    """As configs/ppo.yml has zoo build them: RandomPath-v1 in the arc prior's wrapper, ChapterPath-v1 bare."""
    from stable_baselines3.common.env_checker import check_env

    env = gym.make(env_id)
    if resolve(load_config("ppo"), env_id, "ppo")["prior"] == "arc":
        env = ArcPriorWrapper(env, accel_fraction=0.8)
    check_env(env, warn=True)


# --------------------------------------------------------------------------------------------
# mk3s train on zoo files: errors


@pytest.mark.parametrize(
    "line, named",
    [
        ("  learning_rat: 1.0e-3", "unknown key 'learning_rat'"),
        ("  n_epochs: 2.5", "n_epochs = 2.5 must be an integer"),
        ("  normalize: true", "normalize: not supported by mk3s train"),
    ],
)
def test_a_bad_zoo_file_through_mk3s_train_exits_2_with_one_line(tmp_path, capsys, line, named) -> None:
    p = tmp_path / "ppo.yml"
    p.write_text(
        (CONFIGS / "ppo.yml").read_text().replace("mk3s_gym/ChapterPath-v1:\n", f"mk3s_gym/ChapterPath-v1:\n{line}\n")
    )
    out = tmp_path / "run"
    assert line.split(":")[0].strip() not in load_config("ppo")[CHAPTER_V1]  # a new key, not a duplicate
    args = ["--env", CHAPTER_V1, "--conf-file", str(p), "--out", str(out), "--total-timesteps", "1", "--no-progress"]
    assert cli.main(["train", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mk3s train: error:") and named in err[0], err
    assert str(p) in err[0] and CHAPTER_V1 in err[0]
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# zoo trains and sweeps


def test_zoo_trains_ppo_with_the_shipped_config(tmp_path) -> None:
    t0 = time.perf_counter()
    zoo("--algo", "ppo", "--env", CHAPTER_V1, "--conf-file", str(CONFIGS / "ppo.yml"), "-n", "2048",
        "--eval-freq", "1024", "--eval-episodes", "2", "--seed", "0", "-f", str(tmp_path / "logs"),
        cwd=tmp_path)  # fmt: skip
    print(f"zoo ppo, 2048 steps: {time.perf_counter() - t0:.1f} s")
    # zoo's layout: LOG/ALGO/<env id with / as ->_<run>/<env id with / as ->.zip
    run = tmp_path / "logs" / "ppo" / "mk3s_gym-ChapterPath-v1_1"
    path = run / "mk3s_gym-ChapterPath-v1.zip"
    assert path.is_file() and (run / "best_model.zip").is_file() and (run / "evaluations.npz").is_file()
    model = ALGOS["ppo"].load(path, device="cpu")
    assert model.num_timesteps >= 2048
    env = gym.make(CHAPTER_V1)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1.0)
    _, reward, terminated, _, _ = env.step(action)
    assert terminated and np.isfinite(reward)


def test_zoo_optimizes_on_a_sqlite_study(tmp_path) -> None:
    """Three trials of zoo's Optuna search (TPE after 2 random ones) into one SQLite database.

    SAC: a trial costs its -n env steps and about as many gradient steps whatever Optuna samples
    (PPO's sampled n_steps would make a trial take up to 4096 steps).
    """
    pytest.importorskip("pandas", reason="zoo's -optimize writes its report with pandas (the zoo extra)")
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    t0 = time.perf_counter()
    zoo("--algo", "sac", "--env", CHAPTER_V1, "--conf-file", str(CONFIGS / "sac.yml"), "-n", "600",
        "-optimize", "--n-trials", "3", "--n-jobs", "1", "--sampler", "tpe", "--n-startup-trials", "2",
        "--pruner", "none", "--n-evaluations", "1", "--eval-episodes", "2", "--storage", storage,
        "--study-name", "mk3s-test", "--no-optim-plots", "--seed", "0", "-f", str(tmp_path / "logs"),
        cwd=tmp_path)  # fmt: skip
    print(f"zoo sac -optimize, 3 trials of 600 steps: {time.perf_counter() - t0:.1f} s")
    study = optuna.load_study(study_name="mk3s-test", storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 3 and all(np.isfinite(t.value) for t in done)
    assert "learning_rate" in study.best_trial.params
    assert list((tmp_path / "logs" / "sac").glob("report_mk3s_gym-ChapterPath-v1_3-trials-600-tpe-none_*.csv"))


def test_keys_are_complete() -> None:
    for algo in ALGO_NAMES:
        assert set(keys(algo)) == set(FROZEN[CHAPTER_V1][algo])
