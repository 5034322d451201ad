# @package _global_
# Seconds: for tests and a first look.
profile_name: smoke
simulate:
  wm_train_episodes: 6
  wm_train_horizon: 20
  demos_robust: 2
  demos_risky: 2
  detection_pairs: 4
  detection_horizon: 20
  mc_samples: 200
