# @package _global_
# profile=default with the autoencoder's phase four times the frames: twice the steps
# (world_model.train.vae_steps=6000) at twice the batch (world_model.train.batch_size=64).
# Twice the steps alone made the autoencoder precise for every training seed tried (0, 1, 2)
# and the imagination keep rare failures rarer on average than the default's (docs/results.md,
# "The autoencoder's phase twice as long"); with the doubled batch on top (2026-12-25) seed 0,
# trained at two threads as a user runs it, meets every item of the faithful-imagination issue,
# item 6's detection on its 0.9 line (TPR 0.90, TNR 0.91; other trainings 0.89 / 0.90 and
# 0.94 / 0.89), and seed 1 items 3, 5 and 6's comparisons, not item 4's MAE (docs/results.md,
# "`profile=precise` as a user runs it"). The world model and critic took 11 min 44 s and the
# DAG 16 min 48 s alone on a 2-core CPU on 2026-12-25 (the default's there: 7 min 31 s and
# 11 min 39 s; on a slower CPU
# the profile's 6,000 steps at batch 32 already took 13 min 27 s), so it is a profile of its own.
# Its heading and position spread ratios are measured on 256 turning windows x 64 noises
# (default 32 x 32): over 32 windows the pooled heading ratio's 95% interval spans the whole
# 0.67-1.5 band (0.86 to 2.15 on an earlier seed 0; docs/results.md, "`profile=precise` on a
# second machine"). Everything else (data, critic, steering, labels, policy, the other metrics'
# sizes) is profile=default's, except that the steer stage imagines each simulated demo 64 times
# (steering.fail_prob_samples, default 16) for label/metrics.json's demo_fail_prob_mae and
# _spearman, the 64 imaginations per demo the issue's item 4 names: about a minute more on that
# CPU (steer 112 s against 50 s), the labels the same.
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
