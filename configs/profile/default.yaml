# @package _global_
# The embedded default: the whole DAG in under 20 minutes on a 2-core CPU, the world model and
# critic in under 12 (docs/results.md, "The default profile, lighter"). Its models train on fewer
# frames for fewer steps than profile=fidelity's, the settings of the README's measured tables:
# run that one to reproduce them.
profile_name: default
simulate:
  wm_train_episodes: 500
  wm_train_horizon: 50
  demos_robust: 20
  demos_risky: 20
  # the demo design chosen from experiment=demo_design (docs/results.md, 2026-12-16): 20 + 20
  # demos, the robust expert's screened to p_collision <= 0.02 so that its demos are robust
  robust_max_p_collision: 0.02
  # only the world model's metrics read these (and stage=detect, not part of `pipeline run`)
  detection_pairs: 200
  detection_horizon: 50
  mc_samples: 2000
world_model:
  train:
    vae_steps: 1500
    # the state reader only measures (learned_reader_error_real_frames): the metrics read frames
    # with the fitted renderer
    reader_steps: 100
    mean_steps: 4000
    denoiser_steps: 1500
  eval:
    coverage_samples: 32
critic:
  train:
    steps: 900
steering:
  # the demos' imagined failure probability (label/metrics.json) from 16 nominal imaginations
  # per demo, not 64: those imaginations are two thirds of steer's time at 64
  fail_prob_samples: 16
