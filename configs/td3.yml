# TD3 hyperparameters in rl-baselines3-zoo's format, keyed by env id:
#   python -m rl_zoo3.train --algo td3 --env ID --gym-packages mk3s_gym --conf-file configs/td3.yml
# `mk3s train --algo td3` reads this file too, with the project-only settings of configs/mk3s_train.yaml.
# Keys left out take SB3's defaults, in zoo and in mk3s train alike; unknown keys are rejected by mk3s train.
# Steps are env steps: one step executes one whole trajectory (one-step episodes).
# noise_type normal, noise_std: Gaussian exploration noise of that std on every action entry (action units).
# buffer_size 100000 transitions: more than any run here takes (SB3's default is 1e6).
# Floats are written as 1.0e-3: PyYAML reads 1e-3 as a string.

mk3s_gym/ChapterPath-v0:
  n_timesteps: 10000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
  buffer_size: 100000
  learning_starts: 200
  batch_size: 128
  noise_type: normal
  noise_std: 0.05

mk3s_gym/RandomPath-v0:
  n_timesteps: 50000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[128, 128])"
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 256
  noise_type: normal
  noise_std: 0.05

mk3s_gym/ChapterPath-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
  buffer_size: 100000
  learning_starts: 500
  noise_type: normal
  noise_std: 0.1

mk3s_gym/RandomPath-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
  buffer_size: 100000
  learning_starts: 500
  noise_type: normal
  noise_std: 0.1

mk3s_gym/RobustPath-v0:
  # Untuned: what mk3s train took for an id without an entry before the zoo files.
  n_timesteps: 20000
  policy: MlpPolicy
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64])"
  buffer_size: 100000
  learning_starts: 500
  noise_type: normal
  noise_std: 0.1
