# @package _global_
# The paper's sizes (Sec. 5, 6.2, Appendix D).
profile_name: paper
sim:
  image_size: 128
simulate:
  wm_train_episodes: 4000
  wm_train_horizon: 100
  demos_robust: 20
  demos_risky: 20
  detection_pairs: 5000
  detection_horizon: 50
  mc_samples: 10000
