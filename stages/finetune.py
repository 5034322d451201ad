"""``stage=finetune``: fine-tune a policy on the demos with the labels' weights.

``policy=flow_matching`` (default) is the embedded ``tiny_flow``; ``policy=pi05``, ``pi0``
and ``smolvla`` are LeRobot's, built and pre-processed the way ``lerobot-train`` does
(pipeline/policies/lerobot_vla.py), from ``policy.pretrained_path`` when given.

Weights (``label/weights.parquet``) act twice, each switchable: in the loss
(``weighting.loss``: per-sample flow-matching loss times weight, normalised by the batch's
weight sum or by the batch size, ``policy.loss_normalization``) and in the sampling
(``weighting.sampling``: a frame is drawn with probability proportional to its episode's
weight, :class:`pipeline.weighting.sampler.WeightedFrameSampler`, seeded and resumable).
``weighting=uniform`` is the paper's Nominal. ``policy.trainer=lerobot`` (VLAs) runs LeRobot's
own ``lerobot-train`` instead of this loop (pipeline/training/lerobot_finetune.py).

Several processes: ``accelerate launch --multi_gpu --num_processes N -m pipeline run
stage=finetune`` (or ``torchrun``); ``policy.batch_size`` is the global batch, each process
takes ``1/N`` of it, gradients are summed; only rank 0 logs and saves. Writes:

- ``policy/``: the final checkpoint in LeRobot's format (``config.json``,
  ``model.safetensors``, ``policy_preprocessor.json`` / ``policy_postprocessor.json`` and their
  state files); load it with ``import pipeline.policies.tiny_flow`` then lerobot's
  ``PreTrainedConfig.from_pretrained`` and ``get_policy_class(cfg.type).from_pretrained``;
- ``checkpoints/<step>/{pretrained_model,training_state}`` every ``policy.checkpoint_every``
  steps and ``checkpoints/last`` (LeRobot's layout); ``resume=true`` continues from it;
- ``train_log.parquet`` (step, name, value) and ``metrics.json``.

A killed run resumes from its last checkpoint (kept in ``<run_dir>/.finetune.resume/`` until
the stage completes).
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    if getattr(cfg.policy, "trainer", "pipeline") == "lerobot":
        from pipeline.training import lerobot_finetune

        return lerobot_finetune.fit(cfg, ctx)
    from pipeline.training.finetune import fit

    return fit(cfg, ctx)
