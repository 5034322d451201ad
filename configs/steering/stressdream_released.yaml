# The released StressDream code's variant (../shared/DESIGN.md): separate norm clips of the
# semantic (40) and regulariser (20) gradients, per-coordinate clamp 0.5, z-score
# re-standardisation instead of the shell projection, a spectral term on every DFT
# frequency plus temporal flatness. Dubins weights otherwise.
defaults:
  - steering_schema
name: stressdream_released
method: stressdream
iterations: 10
step_size: 1.0
beta: 10.0
lambda_norm: 1.0
lambda_iso: 0.5
lambda_spec: 5.0
iso_block: 16
iso_permutations: 100
spectral: every_bin
temporal_flatness: 1.0
clamp: 0.5
clip: null
clip_semantic: 40.0
clip_regularizer: 20.0
renormalize: zscore
gradient: approx
windows: sequential
