"""The per-corner policy: the numpy export equals the SB3 policy, any corner count runs, and the
output does not depend on the padding K."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch as th
from hypothesis import example, given, settings
from hypothesis import strategies as st
from mk3s_gym.agents.common import VecArcPrior
from mk3s_gym.agents.corner_net import (
    CornerActorCriticPolicy,
    CornerExtractor,
    clone_corner_policy,
    corner_input_stats,
    export_corner_policy,
)
from mk3s_gym.agents.vec_env import make_native_vec_env
from stable_baselines3 import PPO

from mk3s_gym.config import experiment_task
from mk3s_gym.core.layout import ObservationLayout, observe
from mk3s_gym.corner_policy import CornerPolicy, random_corner_policy
from mk3s_gym.policy import load_policy, prior_action
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

K = 6
#: Up to 24 corners, other servos: per-joint gains and limits, sample times 0.5-2 ms.
MANY = dataclasses.replace(WIDE_TASK_PARAMS, max_corners=24)


def _model(seed: int = 0, hidden: int = 8) -> tuple[PPO, VecArcPrior]:
    env = VecArcPrior(make_native_vec_env("mk3s_gym/RandomPath-v0", 2, seed, {}), accel_fraction=0.8)
    obs = env.reset()
    stats = corner_input_stats(obs, K)
    kwargs = {
        "features_extractor_class": CornerExtractor,
        "features_extractor_kwargs": {"max_corners": K, "hidden": hidden, "n_conv": 2, **stats},
        "net_arch": {"pi": [], "vf": [16]},
        "pole_bias": (0.5, 0.5, 0.9),
    }
    model = PPO(CornerActorCriticPolicy, env, n_steps=8, batch_size=8, n_epochs=1, seed=seed, device="cpu",
                policy_kwargs=kwargs)  # fmt: skip
    # Weights far from their small initial values, so that every part of the network shows.
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        for p in model.policy.parameters():
            p.add_(0.5 * th.randn(p.shape, generator=gen))
    return model, env


@pytest.fixture(scope="module")
def model_env() -> tuple[PPO, VecArcPrior]:
    return _model()


def test_export_equals_the_sb3_policy(model_env: tuple[PPO, VecArcPrior]) -> None:
    model, env = model_env
    pol = export_corner_policy(model.policy, "mk3s_gym/RandomPath-v0")
    size = ObservationLayout(K).size
    for _ in range(3):
        obs = env.reset()
        residual, _ = model.predict(obs, deterministic=True)
        prior = np.stack([prior_action(r, K, 0.8, 0.01) for r in obs[:, :size].astype(np.float64)])
        sb3 = np.clip(residual + prior, -1.0, 1.0)  # what VecArcPrior hands the env
        np.testing.assert_allclose(pol.act(obs[:, :size], K), sb3, atol=2e-6)  # float32 torch vs float64
        env.step(residual)


def test_heads_are_shared_the_initial_action_is_the_prior_and_the_pole_bias() -> None:
    model, env = _model(seed=1)
    fresh = PPO(CornerActorCriticPolicy, env, seed=1, device="cpu", policy_kwargs=model.policy_kwargs)
    head = fresh.policy.action_net
    assert sum(p.numel() for p in head.vt.parameters()) == 8 + 1  # one Linear(H, 1) for every corner
    obs = env.reset()
    residual, _ = fresh.predict(obs, deterministic=True)
    assert np.abs(residual[:, :K]).max() < 0.05
    np.testing.assert_allclose(residual[:, K:], np.broadcast_to([0.5, 0.5, 0.9], (2, 3)), atol=0.05)


def test_sb3_model_file_loads_as_the_same_corner_policy(tmp_path, model_env: tuple[PPO, VecArcPrior]) -> None:
    model, env = model_env
    model.save(tmp_path / "model.zip")
    loaded = load_policy(tmp_path / "model.zip")
    assert isinstance(loaded, CornerPolicy)
    obs = observe(experiment_task(), K)
    np.testing.assert_array_equal(loaded.act(obs, K), export_corner_policy(model.policy, "x").act(obs, K))


def test_save_and_load_give_the_same_actions(tmp_path) -> None:
    pol = random_corner_policy(3, hidden=16, n_conv=3)
    pol.save(tmp_path / "p.npz")
    back = load_policy(tmp_path / "p.npz")
    assert isinstance(back, CornerPolicy) and back.n_parameters == pol.n_parameters
    obs = np.stack([observe(random_task(s, MANY), 24) for s in range(4)])
    np.testing.assert_array_equal(back.act(obs, 24), pol.act(obs, 24))


def _first_corners(n: int) -> object:
    """A task of the wide distribution cut to its first n corners (other servo, other limits)."""
    for seed in range(1000):
        task = random_task(seed, MANY)
        if len(task.waypoints) - 2 >= n:
            return dataclasses.replace(task, waypoints=task.waypoints[: n + 2].copy(),
                                       corner_velocity=task.corner_velocity[:n])  # fmt: skip
    raise AssertionError("no task with enough corners")


@settings(max_examples=12, deadline=None)
@given(st.integers(1, 24), st.integers(0, 2**16))
def test_any_corner_count_runs_and_padding_does_not_change_the_action(n: int, seed: int) -> None:
    task = _first_corners(n)
    pol = random_corner_policy(seed, hidden=16)
    st_ = pol.settings(task)  # type: ignore[arg-type]
    assert len(st_.corner_velocity) == n
    assert all(v > 0 for v in st_.corner_velocity) and all(p < 0 for p in st_.poles.as_tuple())
    tight = pol.act(observe(task, n), n)  # type: ignore[arg-type]
    padded = pol.act(observe(task, 30), 30)  # type: ignore[arg-type]
    np.testing.assert_allclose(padded[:n], tight[:n], rtol=0, atol=1e-6)
    np.testing.assert_allclose(padded[30:], tight[n:], rtol=0, atol=1e-6)


def test_more_corners_than_any_training_k_still_run() -> None:
    task = random_task(11, MANY)
    w = np.concatenate([task.waypoints, task.waypoints[-2::-1][1:]])  # there and back: twice the corners
    long = dataclasses.replace(task, waypoints=w, corner_velocity=(task.corner_velocity[0],) * (len(w) - 2))
    assert len(w) - 2 > 24 or len(task.waypoints) - 2 < 12
    st_ = random_corner_policy(0).settings(long)
    assert len(st_.corner_velocity) == len(w) - 2


def test_cloning_fits_a_target(model_env: tuple[PPO, VecArcPrior]) -> None:
    model, env = _model(seed=2)
    obs = np.concatenate([env.reset() for _ in range(4)])
    rng = np.random.default_rng(0)
    target = rng.uniform(-0.5, 0.5, (len(obs), K + 3))
    losses = clone_corner_policy(model.policy, obs, target, epochs=200, lr=3e-3, batch_size=8, seed=0)
    assert losses[-1] < 0.2 * losses[0]
    # padding corners carry no weight: a target there changes nothing
    target2 = target.copy()
    size = ObservationLayout(K).size
    mask = obs[:, : size - 13].reshape(len(obs), K, 14)[..., 13]
    target2[:, :K][mask < 0.5] = 0.9
    m1, _ = _model(seed=2)
    m2, _ = _model(seed=2)
    l1 = clone_corner_policy(m1.policy, obs, target, epochs=2, lr=1e-3, batch_size=8, seed=0)
    l2 = clone_corner_policy(m2.policy, obs, target2, epochs=2, lr=1e-3, batch_size=8, seed=0)
    assert l1 == l2


#: A residual scale and pole prior of a format-2 policy (action units), not the defaults.
SCALE, POLE_PRIOR = (0.1, 0.3), (1.0, 0.13, 0.9)


def test_export_with_a_residual_scale_and_pole_prior_equals_what_the_wrapper_hands_the_env() -> None:
    env = VecArcPrior(make_native_vec_env("mk3s_gym/RandomPath-v0", 2, 4, {}), accel_fraction=0.8,
                      residual_scale=SCALE, pole_prior=POLE_PRIOR)  # fmt: skip
    obs = env.reset()
    kwargs = {
        "features_extractor_class": CornerExtractor,
        "features_extractor_kwargs": {"max_corners": K, "hidden": 8, "n_conv": 1, **corner_input_stats(obs, K)},
        "net_arch": {"pi": [], "vf": [16]}, "residual_scale": SCALE, "pole_prior": POLE_PRIOR, "plannable": True,
    }  # fmt: skip
    model = PPO(CornerActorCriticPolicy, env, n_steps=8, batch_size=8, seed=4, device="cpu", policy_kwargs=kwargs)
    gen = th.Generator().manual_seed(4)
    with th.no_grad():
        for p in model.policy.parameters():
            p.add_(0.5 * th.randn(p.shape, generator=gen))
    pol = export_corner_policy(model.policy, "mk3s_gym/RandomPath-v0")
    assert pol.residual_scale == SCALE and pol.pole_prior == POLE_PRIOR and pol.plannable
    handed: list[np.ndarray] = []
    inner = env.venv.step_async
    env.venv.step_async = lambda a: (handed.append(np.array(a)), inner(a))[1]  # type: ignore[method-assign]
    size = ObservationLayout(K).size
    for _ in range(2):
        obs = env.reset()
        residual, _ = model.predict(obs, deterministic=True)
        env.step(residual)
        np.testing.assert_allclose(pol.act(obs[:, :size], K), handed[-1], atol=2e-6)  # float32 torch vs float64
        # the poles sit at their prior plus the scaled residual, not at the raw output
        np.testing.assert_allclose(handed[-1][:, K:], np.clip(np.asarray(POLE_PRIOR) + SCALE[1] * residual[:, K:],
                                                              -1, 1), atol=1e-6)  # fmt: skip


def test_format_1_files_load_with_the_plain_action(tmp_path) -> None:
    """A file without residual_scale, pole_prior and plannable (the first shipped corner policy's format)."""
    import json

    from mk3s_gym.corner_policy import corner_policy_from_npz

    pol = random_corner_policy(5, hidden=8)
    pol.save(tmp_path / "p.npz")
    with np.load(tmp_path / "p.npz") as z:
        header = json.loads(bytes(z["header"]).decode())
        for key in ("residual_scale", "pole_prior", "plannable"):
            del header[key]
        header["format"] = "mk3s-corner-policy-1"
        old = corner_policy_from_npz(z, header)
    assert old.residual_scale == (1.0, 1.0) and old.pole_prior == (0.0, 0.0, 0.0) and not old.plannable
    obs = np.stack([observe(random_task(s, MANY), 24) for s in range(3)])
    prior = np.stack([prior_action(r, 24, 0.8, 0.01, pol.scaling) for r in obs])
    raw = np.clip(pol.network_output(obs, prior[:, :24], 24), -1, 1)
    np.testing.assert_array_equal(old.act(obs, 24), np.clip(raw + prior, -1, 1).astype(np.float32))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16), st.integers(0, 10_000))
@example(1, 869)  # three reach passes left six corners in a row that the planner rejected
def test_a_plannable_policy_runs_its_corner_speeds_as_requested(seed: int, task_seed: int) -> None:
    """Whatever the weights: with ``plannable`` no line is too short to join the proposed corner speeds."""
    from mk3s_gym.core import prepare, transition
    from mk3s_gym.tasks import V1_TASK_PARAMS

    task = random_task(task_seed, V1_TASK_PARAMS)
    pol = dataclasses.replace(random_corner_policy(seed, hidden=8, scale=3.0), plannable=True)
    raw = dataclasses.replace(pol, plannable=False)
    st_, st_raw = pol.settings(task), raw.settings(task)
    assert st_.poles == st_raw.poles
    assert all(0 < v <= r * (1 + 1e-12) for v, r in zip(st_.corner_velocity, st_raw.corner_velocity))
    assert transition(prepare(task), st_).error is None


@pytest.mark.parametrize(("scale", "prior"), [((0.0, 1.0), (0, 0, 0)), ((1.0, float("nan")), (0, 0, 0)),
                                              ((1.0, 1.0), (0, 1.5, 0)), ((1.0,), (0, 0, 0))])  # fmt: skip
def test_a_bad_residual_scale_or_pole_prior_is_refused(scale, prior) -> None:
    with pytest.raises(ValueError, match="residual_scale|pole_prior"):
        dataclasses.replace(random_corner_policy(0, hidden=8), residual_scale=scale, pole_prior=prior)
