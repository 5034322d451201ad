# Top-level config of `pipeline run`. Schema: pipeline/config.py (Config).
# Override anything on the command line: `pipeline run stage=simulate profile=smoke run_dir=R`.
defaults:
  - pipeline_schema
  - dataset: naughty_dubins
  - world_model: tiny_latent_diffusion
  - critic: safety_margin
  - steering: stressdream
  - policy: flow_matching
  - weighting: robust
  - _self_
  - profile: default
  - experiment: none

stage: null
run_dir: outputs/default
force: false
resume: false
device: auto
seed: 0
