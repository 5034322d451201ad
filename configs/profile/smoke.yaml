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
world_model:
  train:
    vae_steps: 20
    reader_steps: 20
    mean_steps: 20
    denoiser_steps: 20
    batch_size: 32
    denoiser_batch_size: 32
    checkpoint_every: 10
    spread_windows: 32
  eval:
    coverage_pairs: 4
    coverage_samples: 8
    detection_pairs: 4
    detection_samples: 4
    open_loop: 10
    latent_probe_steps: 100
critic:
  train:
    steps: 100  # the keypoint critic reads positions after ~100 steps (at 20 every frame reads as inside the disc)
    batch_size: 32
    checkpoint_every: 10
steering:
  iterations: 4  # the preset's 10 cost about 2 s each per 4 demos on a 2-core CPU
  fail_prob_samples: 8
policy:
  steps: 20
  batch_size: 16
  checkpoint_every: 10
