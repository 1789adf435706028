# Hyperparameters of `mk3s train`, keyed by env id, then algorithm (rl-baselines3-zoo style).
# Missing keys take the defaults of agents/config.py; unknown keys are rejected.
# Steps are env steps: one step executes one whole trajectory (one-step episodes).
# n_envs: sub-envs of the env's native vector env, stepped by one batched call (mk3s train --vec dummy:
# a DummyVecEnv of as many single envs; the same rollouts).  A rollout of PPO is n_envs * n_steps steps.
# Floats are written as 1.0e-3: PyYAML reads 1e-3 as a string.

mk3s_gym/ChapterPath-v0:
  ppo:
    # One fixed task: the policy learns a constant action.  A small initial std (0.03 in
    # action units) keeps the exploration inside the narrow feasible band of the poles;
    # with -2.0 PPO retreated from the constraints and ended 7.8 % below the analytical reward.
    n_envs: 1
    total_timesteps: 15000
    net_arch: [64, 64]
    learning_rate: 1.0e-3
    n_steps: 128
    batch_size: 64
    n_epochs: 10
    log_std_init: -3.5
    pole_log_std_init: -3.5
    eval_freq: 1000
    checkpoint_freq: 5000
  sac:
    total_timesteps: 10000
    net_arch: [64, 64]
    learning_starts: 200
    batch_size: 128
    log_std_init: -3.0
    eval_freq: 1000
    checkpoint_freq: 5000
  td3:
    total_timesteps: 10000
    net_arch: [64, 64]
    learning_starts: 200
    batch_size: 128
    action_noise_sigma: 0.05
    eval_freq: 1000
    checkpoint_freq: 5000

mk3s_gym/RandomPath-v0:
  ppo:
    # The shipped policy (mk3s_gym/policies/randompath_v0.npz is this run's best_policy.npz).
    # A residual policy on the arc-speed prior: the prior puts each corner at its kinematic
    # arc limit, the network learns the poles and a per-corner correction of v_t.  The v_t
    # entries explore with a std of 0.011 (about 2.5 % of v_t: the reward falls off a cliff
    # just above the best v_t), the poles with 0.135 (about 60 %).
    n_envs: 2
    total_timesteps: 100000
    net_arch: [64, 64]
    learning_rate: 3.0e-4
    n_steps: 512
    batch_size: 128
    n_epochs: 10
    log_std_init: -4.5
    pole_log_std_init: -2.0
    eval_freq: 5000
    eval_tasks: 200
    checkpoint_freq: 10000
    prior: arc
  sac:
    total_timesteps: 50000
    net_arch: [128, 128]
    learning_starts: 1000
    batch_size: 256
    log_std_init: -3.0
    eval_freq: 5000
    checkpoint_freq: 10000
  td3:
    total_timesteps: 50000
    net_arch: [128, 128]
    learning_starts: 1000
    batch_size: 256
    action_noise_sigma: 0.05
    eval_freq: 5000
    checkpoint_freq: 10000

mk3s_gym/RandomPath-v1:
  ppo:
    # The shipped policy (mk3s_gym/policies/randompath_v1.npz is this run's best_policy.npz): the
    # per-corner network (mk3s_gym.corner_policy; any corner count).  It clones the analytical
    # settings of pretrain_tasks training tasks, scaled to 0.95 v_t and 0.875 of the pole magnitudes
    # (the analytical ones sit on a constraint's boundary; docs/training.md), as a residual on the
    # arc prior; then PPO runs a short fine-tuning with a small exploration (std ~0.007 action units),
    # and the best held-out evaluation is kept.
    n_envs: 4
    total_timesteps: 4000
    policy: corner
    prior: arc
    corner_hidden: 64
    corner_convs: 2
    net_arch: [64, 64]
    learning_rate: 3.0e-5
    n_steps: 128
    batch_size: 128
    n_epochs: 5
    log_std_init: -5.0
    pole_log_std_init: -5.0
    pretrain_tasks: 1500
    pretrain_epochs: 200
    pretrain_lr: 1.0e-3
    pretrain_workers: 2
    pretrain_vt_scale: 0.95
    pretrain_pole_scale: 0.875
    eval_freq: 2000
    eval_tasks: 50
    checkpoint_freq: 4000
