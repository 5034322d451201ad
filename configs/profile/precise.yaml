# @package _global_
# profile=default with the autoencoder's phase twice as long (world_model.train.vae_steps=6000):
# on three trainings (train seeds 0, 1, 2) its autoencoder is precise for every seed and the
# imagination keeps rare failures rarer on average than the default's (docs/results.md, "The
# autoencoder's phase twice as long"); the default's at 3,000 steps depends more on the seed.
# The world model and critic take about 2 min 40 s more (13 min 27 s on an idle 2-core CPU on
# 2026-12-24, against the default's 10 min 49 s): past the 12 minutes the default keeps to, so
# it is a profile of its own. Its heading and position spread ratios (item 5 of the
# faithful-imagination issue) are measured on 256 turning windows x 64 noises (default 32 x 32):
# over 32 windows the pooled heading ratio's 95% interval spans the whole 0.67-1.5 band (0.86 to
# 2.15 on seed 0; docs/results.md, "`profile=precise` on a second machine"), about 40 s more
# (the world model's stage 462 s against 424 s, on one machine). Everything
# else (data, critic, steering, labels, policy, the other metrics' sizes) is profile=default's.
defaults:
  - default
  - _self_
profile_name: precise
world_model:
  train:
    vae_steps: 6000
  eval:
    coverage_pairs: 256
    coverage_samples: 64
