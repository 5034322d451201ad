# @package _global_
# profile=default with the autoencoder's phase twice as long (world_model.train.vae_steps=6000):
# on three trainings (train seeds 0, 1, 2) its autoencoder is precise for every seed and the
# imagination keeps rare failures rarer on average than the default's (docs/results.md, "The
# autoencoder's phase twice as long"); the default's at 3,000 steps depends more on the seed.
# The world model and critic take about 2 min 40 s more (13 min 27 s on an idle 2-core CPU on
# 2026-12-24, against the default's 10 min 49 s): past the 12 minutes the default keeps to, so
# it is a profile of its own. Everything else (data, critic, steering, labels, policy, the
# metrics' sizes) is profile=default's.
defaults:
  - default
  - _self_
profile_name: precise
world_model:
  train:
    vae_steps: 6000
