# StressDream, the paper's Ctrl-World preset (Appendix E): approximate gradient.
defaults:
  - steering_schema
name: stressdream_ctrl_world
method: stressdream
iterations: 10
step_size: 1.0
beta: 100.0
lambda_norm: 0.2
lambda_iso: 0.1
lambda_spec: 100.0
iso_block: 240
iso_permutations: 1000
gradient: approx
windows: sequential
batch_size: 1
videos: 8
