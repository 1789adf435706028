# Project-only settings of `mk3s train`, keyed by env id, then algorithm: what rl-baselines3-zoo's files
# (configs/ppo.yml, sac.yml, td3.yml, which mk3s train reads too) cannot hold, since zoo hands every key it
# does not know to the algorithm's constructor.  Missing keys take the defaults of agents/config.py;
# unknown keys are rejected.  Steps are env steps (one trajectory each).
#   eval_freq, eval_tasks: held-out evaluation every eval_freq steps on eval_tasks validation tasks, whose
#     best is kept as best_policy.npz (zoo's nearest: --eval-freq, --eval-episodes on training tasks);
#   checkpoint_freq: steps between checkpoints (zoo: --save-freq);
#   obs_stats_tasks: training tasks that fix the observation normaliser (exported with the policy);
#   pole_log_std_init: initial log std of the three pole entries (policy_kwargs' log_std_init is the v_t's);
#   policy: corner, corner_hidden, corner_convs: the per-corner network (mk3s_gym.corner_policy) in place of
#     the zoo file's MlpPolicy, whose net_arch is then the critic's;
#   pretrain_*: behaviour cloning of the analytical settings of pretrain_tasks training tasks first.

mk3s_gym/ChapterPath-v0:
  ppo:
    pole_log_std_init: -3.5
    eval_freq: 1000
    checkpoint_freq: 5000
  sac:
    eval_freq: 1000
    checkpoint_freq: 5000
  td3:
    eval_freq: 1000
    checkpoint_freq: 5000

mk3s_gym/RandomPath-v0:
  ppo:
    # The poles explore with a std of 0.135 (about 60 %), the v_t entries with configs/ppo.yml's 0.011.
    pole_log_std_init: -2.0
    eval_freq: 5000
    eval_tasks: 200
    checkpoint_freq: 10000
  sac:
    eval_freq: 5000
    checkpoint_freq: 10000
  td3:
    eval_freq: 5000
    checkpoint_freq: 10000

mk3s_gym/RandomPath-v1:
  ppo:
    # The shipped policy: the per-corner network (any corner count) on two priors, the arc prior's v_t and
    # the poles (-1000, -50, -1000) 1/s, which keep the constraints on nearly every task; its output
    # spans v_t x exp(+-0.3) and each pole x exp(+-1).  It clones the family labels of pretrain_tasks
    # training tasks (agents/dataset.py), its v_t are lowered where a line cannot join them (plannable),
    # then PPO fine-tunes it (configs/ppo.yml) and the best held-out evaluation is kept (docs/training.md).
    policy: corner
    corner_hidden: 64
    corner_convs: 2
    pole_log_std_init: -5.0
    pretrain_tasks: 1500
    pretrain_epochs: 200
    pretrain_lr: 1.0e-3
    pretrain_workers: 2
    pretrain_labels: family
    residual_log_range: [0.3, 1.0]
    pole_prior: [1000.0, 50.0, 1000.0]
    plannable: true
    eval_freq: 2000
    eval_tasks: 50
    checkpoint_freq: 4000
