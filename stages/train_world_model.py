"""``stage=train_world_model``: train the embedded latent diffusion world model on ``wm_train``
(:func:`pipeline.world_models.train_tiny.fit`), or prepare Ctrl-World from its release and
fine-tune it on the dataset (:func:`pipeline.world_models.train_ctrl_world.prepare`): the
``fit`` hook of ``world_model=<name>`` in :data:`pipeline.world_models.WORLD_MODELS`.

The embedded model reads ``<run_dir>/simulate/wm_train`` through lerobot, trains the VAE +
state head and the EDM denoiser (resumable: checkpoints in ``<run_dir>/.train_world_model.resume/``),
and writes:

- ``model.pt``: ``{"format": "pipeline.tiny_latent_diffusion/1", "spec": {...},
  "state_dict": {...}}``; load it with ``pipeline.world_models.load_world_model(path)``.
- ``metrics.json``: ``noise_dim``, ``window_position_error`` (with the copy-the-last-frame
  baseline and the 20-step open-loop error), ``coverage_ratio`` (and, with the spread
  correction, ``coverage_ratio_uncorrected`` of the raw Euler sampler and ``spread_gain``),
  ``fail_prob_corr``, ``wall_time_s`` and the details behind them.
- ``train_log.parquet``: the loss curves (step, name, value).
- ``samples.png``: held-out episodes, recorded frames (first row of each block) above
  three imaginations of the same actions from the same first frame, one column per window.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    from pipeline.world_models import WORLD_MODELS

    return WORLD_MODELS.get(cfg.world_model.name).load("fit")(cfg, ctx)
