"""The numpy policy: the arc-speed prior against the planner's exact limit, save/load, residual export."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym.config import experiment_task
from mk3s_gym.envs import chapter_task_v0, decode_action, observe
from mk3s_gym.pipeline import kinematic_corner_limits
from mk3s_gym.policy import MlpPolicy, arc_speed_limit, load_policy, prior_action
from mk3s_gym.tasks import K_MAX, random_task

ARM = experiment_task().arm


def _check_prior_against_exact(task) -> None:
    frac = 1.0 - task.accel_margin
    approx = arc_speed_limit(observe(task), K_MAX, frac, ARM)
    exact = kinematic_corner_limits(task)  # 257-point grid + refinement, at the planning limit
    n = len(exact)
    assert np.all(np.isinf(approx[n:])), "padding corners must have no limit"
    for i, (a, e) in enumerate(zip(approx[:n], exact)):
        if math.isinf(e):
            assert math.isinf(a)
        else:
            # 9 arc points and J at the waypoint instead of along the arc: on 1402 corners of
            # 400 random tasks it ranged from -1.6 % to +3.3 % of the exact limit.
            assert a == pytest.approx(e, rel=0.04), f"corner {i}: prior {a} vs exact {e}"


def test_prior_is_within_1_percent_of_the_exact_limit_on_most_corners() -> None:
    ratios = []
    for k in range(60):
        task = random_task(500_000 + k)
        approx = arc_speed_limit(observe(task), K_MAX, 1.0 - task.accel_margin, ARM)
        ratios += [a / e for a, e in zip(approx, kinematic_corner_limits(task)) if math.isfinite(e)]
    dev = np.abs(np.asarray(ratios) - 1.0)
    assert len(ratios) > 100
    assert np.mean(dev < 0.01) >= 0.95 and np.median(dev) < 0.005, np.percentile(dev, [50, 95, 100])


def test_prior_matches_the_exact_kinematic_limit_on_the_chapter_path() -> None:
    _check_prior_against_exact(chapter_task_v0())


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10**6))
def test_prior_matches_the_exact_kinematic_limit_on_random_tasks(seed: int) -> None:
    _check_prior_against_exact(random_task(seed))


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10**6))
def test_prior_action_decodes_to_the_capped_limit(seed: int) -> None:
    task = random_task(seed)
    frac = 1.0 - task.accel_margin
    a = prior_action(observe(task), K_MAX, frac, task.velocity_margin)
    assert np.all(a[K_MAX:] == 0.0) and np.all(np.abs(a) <= 1.0)
    vt = decode_action(a, task).corner_velocity
    lim = arc_speed_limit(observe(task), K_MAX, frac, ARM)
    v_plan = task.planning_rated_velocity
    for v, lm in zip(vt, lim):
        # float32 observation of v_r: 1e-6 relative
        assert v == pytest.approx(min(max(lm, 0.01 * v_plan), v_plan), rel=1e-5)


def _random_policy(prior: str, seed: int = 0) -> MlpPolicy:
    rng = np.random.default_rng(seed)
    n_in = 14 * K_MAX + 13 + (K_MAX if prior == "arc" else 0)
    w = (rng.normal(0, 0.1, (16, n_in)), rng.normal(0, 0.1, (K_MAX + 3, 16)))
    b = (rng.normal(0, 0.1, 16), rng.normal(0, 0.1, K_MAX + 3))
    return MlpPolicy("mk3s_gym/RandomPath-v0", K_MAX, np.zeros(n_in), np.ones(n_in), w, b, "tanh", "clip", prior)


@pytest.mark.parametrize("prior", ["none", "arc"])
def test_save_load_round_trip_gives_the_same_actions(tmp_path, prior: str) -> None:
    pol = _random_policy(prior)
    obs = np.stack([observe(random_task(k)) for k in range(5)])
    pol.save(tmp_path / "p.npz")
    back = load_policy(tmp_path / "p.npz")
    assert back.prior == prior and back.n_parameters == pol.n_parameters
    np.testing.assert_array_equal(back.act(obs), pol.act(obs))
    assert not list(tmp_path.glob(".p.npz.*")), "temporary file left behind"


def test_residual_policy_adds_its_output_to_the_prior() -> None:
    pol = _random_policy("arc", seed=3)
    obs = observe(random_task(7))
    prior = prior_action(obs, K_MAX, pol.prior_accel_fraction, pol.prior_velocity_margin)
    net = pol.network_output(np.concatenate([obs, prior[:K_MAX]]))
    np.testing.assert_allclose(pol.act(obs), np.clip(prior + net, -1, 1), atol=1e-6)
    # a zero network is the prior itself
    zero = MlpPolicy(pol.env_id, K_MAX, pol.obs_shift, pol.obs_scale,
                     tuple(np.zeros_like(w) for w in pol.weights), tuple(np.zeros_like(b) for b in pol.biases),
                     prior="arc")  # fmt: skip
    np.testing.assert_allclose(zero.act(obs), prior, atol=1e-6)


def test_wrong_layer_shapes_and_bad_files_are_rejected(tmp_path) -> None:
    pol = _random_policy("none")
    with pytest.raises(ValueError, match="do not map"):
        MlpPolicy(pol.env_id, K_MAX, pol.obs_shift, pol.obs_scale, pol.weights, pol.biases, prior="arc")
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="x.npz"):
        load_policy(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "missing.npz")


def test_residual_export_equals_the_wrapped_sb3_model(tmp_path) -> None:
    """ArcPriorWrapper (training) and MlpPolicy(prior='arc') (inference) give the same env action."""
    from mk3s_gym.agents.common import AffineExtractor, ArcPriorWrapper, augment_observations, export_policy
    from stable_baselines3 import PPO

    import mk3s_gym  # noqa: F401
    from mk3s_gym.envs import Mk3sEnv

    env = ArcPriorWrapper(Mk3sEnv(random_tasks=True), 0.8)
    obs = np.stack([observe(random_task(k)) for k in range(6)])
    aug = augment_observations(obs, K_MAX, 0.8)
    sh, sc = aug.mean(axis=0), np.maximum(aug.std(axis=0), 1e-2)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [16], "features_extractor_class": AffineExtractor,
                               "features_extractor_kwargs": {"shift": sh.tolist(), "scale": sc.tolist()}})  # fmt: skip
    model.learn(64)
    pol = export_policy(model, "mk3s_gym/RandomPath-v0", K_MAX, prior="arc", prior_accel_fraction=0.8)
    raw, _ = model.predict(aug, deterministic=True)
    prior = np.stack([prior_action(o, K_MAX, 0.8, 0.01) for o in obs])
    np.testing.assert_allclose(pol.act(obs), np.clip(raw + prior, -1, 1), atol=1e-5)
    # and the wrapper sends exactly that to the env
    o, _ = env.reset(options={"task_seed": 3})
    a, _ = model.predict(o, deterministic=True)
    sent = np.clip(a + env._prior, -1, 1)
    np.testing.assert_allclose(sent, pol.act(observe(random_task(3))), atol=1e-5)
