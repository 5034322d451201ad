"""Training utilities shared by the stages: checkpoints with resume, tracking (wandb)."""
