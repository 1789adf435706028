# SAC hyperparameters in rl-baselines3-zoo's format, keyed by env id:
#   python -m rl_zoo3.train --algo sac --env ID --gym-packages mk3s_gym --conf-file configs/sac.yml
# `mk3s train --algo sac` reads this file too, with the project-only settings of configs/mk3s_train.yaml.
# Keys left out take SB3's defaults, in zoo and in mk3s train alike; unknown keys are rejected by mk3s train.
# Steps are env steps: one step executes one whole trajectory (one-step episodes).
# buffer_size 100000 transitions: more than any run here takes (SB3's default is 1e6).
# Floats are written as 1.0e-3: PyYAML reads 1e-3 as a string.

mk3s_gym/ChapterPath-v0:
  n_timesteps: 10000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-3.0)"
  buffer_size: 100000
  learning_starts: 200
  batch_size: 128

mk3s_gym/RandomPath-v0:
  n_timesteps: 50000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[128, 128], log_std_init=-3.0)"
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256

mk3s_gym/ChapterPath-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-3.0)"
  buffer_size: 100000
  learning_starts: 500

mk3s_gym/RandomPath-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-3.0)"
  buffer_size: 100000
  learning_starts: 500

mk3s_gym/RobustPath-v0:
  # Untuned: what mk3s train took for an id without an entry before the zoo files.
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-3.0)"
  buffer_size: 100000
  learning_starts: 500
