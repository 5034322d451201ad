# Ctrl-World (SVD-based): 5 frames x 3 views per window, 50 Euler steps.
defaults:
  - ctrl_world_schema
name: ctrl_world
window: 5
# droid: DROID's 1st/99th pose percentiles (the released checkpoint's); dataset: the data's own (fine-tuning only)
pose_stats: droid
# history frames from the generated-frame buffer (the release's policy rollout; its replay: [0, 0, -8, -6, -4, -2])
history_index: [0, 0, -12, -9, -6, -3]
