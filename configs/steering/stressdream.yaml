# StressDream, the paper's Dubins preset (Appendix D, "Dubins Car Steering hyperparameters").
# The paper uses the full gradient through the sampler for Dubins (small enough);
# steering.gradient=approx gives the score-distillation approximation (beta).
defaults:
  - steering_schema
name: stressdream
method: stressdream
iterations: 10
step_size: 1.0
beta: 10.0
lambda_norm: 1.0
lambda_iso: 0.5
lambda_spec: 5.0
iso_block: 16
iso_permutations: 100
clamp: 0.3
clip: 1.0
shell_tolerance: 3.0
renormalize: project
spectral: binned
gradient: exact
windows: sequential
