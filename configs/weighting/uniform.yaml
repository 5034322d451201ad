# The paper's Nominal fine-tuning: every demo weight 1.0.
defaults:
  - weighting_schema
name: uniform
robust_weight: 1.0
risky_weight: 1.0
loss: false
sampling: false
