# @package _global_
# The embedded default: minutes on a 2-core CPU.
profile_name: default
simulate:
  wm_train_episodes: 1000
  wm_train_horizon: 50
  demos_robust: 20
  demos_risky: 20
  # the demo design chosen from experiment=demo_design (docs/results.md, 2026-12-16): 20 + 20
  # demos, the robust expert's screened to p_collision <= 0.02 so that its demos are robust
  robust_max_p_collision: 0.02
  detection_pairs: 500
  detection_horizon: 50
  mc_samples: 2000
