# Ctrl-World (SVD-based): 5 frames x 3 views per window, 50 Euler steps.
defaults:
  - ctrl_world_schema
name: ctrl_world
window: 5
