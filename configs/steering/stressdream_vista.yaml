# StressDream, the paper's Vista (driving) preset (Appendix E): approximate gradient.
defaults:
  - steering_schema
name: stressdream_vista
method: stressdream
iterations: 20
step_size: 1.0
beta: 300.0
lambda_norm: 0.5
lambda_iso: 10.0
lambda_spec: 100.0
iso_block: 192
iso_permutations: 1000
gradient: approx
windows: sequential
batch_size: 1
videos: 8
