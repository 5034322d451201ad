# Learned safety-margin head (paper's Dubins setup); failure when the margin <= threshold.
defaults:
  - safety_margin_schema
name: safety_margin
threshold: 0.0
