# @package _global_
# The paper's sizes (Sec. 5, 6.2, Appendix D).
profile_name: paper
sim:
  image_size: 128
simulate:
  wm_train_episodes: 4000
  wm_train_horizon: 100
  demos_robust: 20
  demos_risky: 20
  detection_pairs: 5000
  detection_horizon: 50
  mc_samples: 10000
world_model:
  # Appendix D's table: 128x128 frames, one-step prediction (H = 1), the UNet denoiser with
  # hidden widths [32, 64, 128]: 16x16x4 latents, a noise of 1,024 per step
  image_size: 128
  window: 1
  denoiser_arch: unet
  train:
    # paper: batch 128, 100 epochs, lr 1e-4 (a GPU job)
    batch_size: 128
    denoiser_batch_size: 128
    vae_steps: 30000
    denoiser_steps: 60000
    lr: 1.0e-4
  eval:
    detection_pairs: 5000
critic:
  train:
    steps: 20000
