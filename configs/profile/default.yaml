# @package _global_
# The embedded default: minutes on a 2-core CPU.
profile_name: default
simulate:
  wm_train_episodes: 1000
  wm_train_horizon: 50
  demos_robust: 20
  demos_risky: 20
  detection_pairs: 500
  detection_horizon: 50
  mc_samples: 2000
