# PPO hyperparameters in rl-baselines3-zoo's format, keyed by env id:
#   python -m rl_zoo3.train --algo ppo --env ID --gym-packages mk3s_gym --conf-file configs/ppo.yml
# `mk3s train --algo ppo` reads this file too, with the project-only settings of configs/mk3s_train.yaml
# (held-out evaluation, observation normaliser, behaviour cloning, the per-corner policy, the poles' std).
# Keys left out take SB3's defaults, in zoo and in mk3s train alike; unknown keys are rejected by mk3s train.
# Steps are env steps: one step executes one whole trajectory (one-step episodes).
# n_envs: sub-envs; a rollout of PPO is n_envs * n_steps steps.
# env_wrapper ArcPriorWrapper: a residual policy on the arc-speed prior (each corner at its arc's kinematic
# speed limit; the agent learns the poles and a per-corner correction of v_t).
# policy_kwargs' net_arch is the actor's and the critic's hidden layers; log_std_init the initial log std
# of the actions (action units; of the v_t entries in mk3s train, whose pole entries take pole_log_std_init).
# Floats are written as 1.0e-3: PyYAML reads 1e-3 as a string.

mk3s_gym/ChapterPath-v0:
  # One fixed task: the policy learns a constant action.  A small initial std (0.03 in action
  # units) keeps the exploration inside the narrow feasible band of the poles; with -2.0 PPO
  # retreated from the constraints and ended 7.8 % below the analytical reward.
  n_timesteps: 15000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-3.5)"
  learning_rate: 1.0e-3
  n_steps: 128
  batch_size: 64
  n_epochs: 10

mk3s_gym/RandomPath-v0:
  # The shipped v0 policy (mk3s_gym/policies/randompath_v0.npz is mk3s train's best_policy.npz).
  # Residual on the arc prior: the v_t entries explore with a std of 0.011 (about 2.5 % of v_t:
  # the reward falls off a cliff just above the best v_t), the poles with 0.135 (mk3s_train.yaml).
  n_timesteps: 100000
  policy: MlpPolicy
  n_envs: 2
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-4.5)"
  env_wrapper:
    - mk3s_gym.agents.common.ArcPriorWrapper:
        accel_fraction: 0.8
  learning_rate: 3.0e-4
  n_steps: 512
  batch_size: 128
  n_epochs: 10

mk3s_gym/ChapterPath-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
  n_steps: 256

mk3s_gym/RandomPath-v1:
  # The shipped policy (mk3s_gym/policies/randompath_v1.npz is mk3s train's best_policy.npz): mk3s train
  # swaps MlpPolicy for the per-corner network, clones the analytical settings of training tasks and
  # fine-tunes them here with a small exploration (std ~0.007 action units; mk3s_train.yaml).  Under zoo,
  # which has neither, this entry trains an MLP from scratch and learns little at this learning rate.
  n_timesteps: 4000
  policy: MlpPolicy
  n_envs: 4
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-5.0)"
  env_wrapper:
    - mk3s_gym.agents.common.ArcPriorWrapper:
        accel_fraction: 0.8
  learning_rate: 3.0e-5
  n_steps: 128
  batch_size: 128
  n_epochs: 5

mk3s_gym/RobustPath-v0:
  # Untuned: what mk3s train took for an id without an entry before the zoo files.
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
  n_steps: 256
