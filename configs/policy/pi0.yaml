# LeRobot's pi0, fine-tuned with the labels' weights (pipeline/policies/lerobot_vla.py).
# Start from a released checkpoint: policy.pretrained_path=<hub id or folder>.
defaults:
  - pi0_schema
name: pi0
type: pi0
chunk: 50
execute: 50
steps: 3000
batch_size: 32
lr: 2.5e-5
checkpoint_every: 500
precision: bf16
