# @package _global_
# profile=default with the autoencoder's phase four times the frames: twice the steps
# (world_model.train.vae_steps=6000) at twice the batch (world_model.train.batch_size=64), for an
# imagination that keeps rare failures rare; its spread ratios measured on 256 turning windows x
# 64 noises (default 32 x 32: over 32 windows the heading ratio's 95% interval spans the whole
# 0.67-1.5 band); and 64 imaginations per simulated demo in the steer stage (default 16), the
# faithful-imagination issue's item 4, for label/metrics.json's demo_fail_prob_mae (the labels
# the same). About 5 min more than the default on a 2-core CPU, its world model and critic
# within a minute of the default's 12-minute budget, so a profile of its own. What it meets,
# and its times: docs/results.md, "`profile=precise` as a user runs it". Everything else (data,
# critic, the steering's optimiser, labels, policy) is profile=default's.
defaults:
  - default
  - _self_
profile_name: precise
world_model:
  train:
    vae_steps: 6000
    batch_size: 64
  eval:
    coverage_pairs: 256
    coverage_samples: 64
steering:
  fail_prob_samples: 64
