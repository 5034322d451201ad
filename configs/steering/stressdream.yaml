# StressDream, the paper's Dubins preset (Appendix D, Table "Dubins Car Steering hyperparameters").
defaults:
  - steering_schema
name: stressdream
iterations: 10
step_size: 1.0
beta: 10.0
lambda_norm: 1.0
lambda_iso: 0.5
lambda_spec: 5.0
iso_block: 16
iso_permutations: 100
