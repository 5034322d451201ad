# @package _global_
# The weighting ablations, as rows of the policy-improvement experiment:
#
#   pipeline run experiment=weighting_ablation run_dir=R
#
# Same base run R, job folders (R/experiments/policy_improvement/<row>/seed<S>), wandb group
# (policy_improvement) and report as `experiment=policy_improvement`; rows that experiment has
# already run (nominal, robust, filtering) are reused, not rerun. Every row but nominal labels
# the demos with StressDream (robust's labels) and changes one thing from robust (risky weight
# 0.1 in loss and sampling, threshold the data card's):
#   filtering       risky weight 0              risky_w03       risky weight 0.3
#   risky_w1        risky weight 1              loss_only       the weights in the loss only
#   sampling_only   the weights in the sampler only
#   threshold_low   risky when the steered score > -0.5   threshold_high   risky when > +0.5
# (rows defined in policy_improvement.yaml).
defaults:
  - policy_improvement
  - _self_
experiment:
  rows: [nominal, robust, filtering, risky_w03, risky_w1, loss_only, sampling_only, threshold_low, threshold_high]
