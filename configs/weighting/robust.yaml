# The paper's Robust fine-tuning: risky demos weight 0.1 in both the loss and the sampling.
defaults:
  - weighting_schema
name: robust
robust_weight: 1.0
risky_weight: 0.1
loss: true
sampling: true
