# Embedded latent diffusion world model (paper Appendix D table).
defaults:
  - tiny_latent_diffusion_schema
name: tiny_latent_diffusion
window: 5
