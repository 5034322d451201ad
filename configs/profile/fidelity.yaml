# @package _global_
# The embedded model at the settings of the README's measured tables (docs/results.md): the
# default profile of every section dated before 2026-12-22. The whole DAG took 20 min 39 s to
# 35 min 51 s on an idle 2-core CPU (2026-12-21 and -22, by the hour), 12 min 40 s to 21 min 41 s
# of it the world model and critic. profile=default trains the same models (but the learned
# state reader) and measures less (docs/results.md).
# The world model's, critic's and steering's own sizes are their schema defaults (pipeline/config.py).
profile_name: fidelity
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
