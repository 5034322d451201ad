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
  state files); load it with ``import pipeline.policies`` then lerobot's
  ``PreTrainedConfig.from_pretrained`` and ``get_policy_class(cfg.type).from_pretrained``;
- ``checkpoints/<step>/{pretrained_model,training_state}`` every ``policy.checkpoint_every``
  steps and ``checkpoints/last`` (LeRobot's layout); ``resume=true`` continues from it;
- ``train_log.parquet`` (step, name, value) and ``metrics.json``.

A killed run resumes from its last checkpoint (kept in ``<run_dir>/.finetune.resume/`` until
the stage completes).
"""

from __future__ import annotations

import time

DISTRIBUTED = True


def run(cfg, ctx) -> dict:
    import json
    import os
    import shutil

    import numpy as np
    import pandas as pd

    from pipeline.data.cards import load_card
    from pipeline.distributed import device as compute_device
    from pipeline.errors import UserError
    from pipeline.policies import trainees
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.finetune import resume_source, train
    from pipeline.training.tracking import Tracker
    from pipeline.weighting import load_weights

    if getattr(cfg.policy, "trainer", "pipeline") == "lerobot":
        from pipeline.training import lerobot_finetune

        return lerobot_finetune.run(cfg, ctx)
    t0 = time.perf_counter()
    pc, w, dist = cfg.policy, cfg.weighting, ctx.dist
    seed = cfg.seed if pc.seed is None else int(pc.seed)
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())
    dev = compute_device()
    try:
        table = load_weights(ctx.inputs["label"])
    except ValueError as e:
        raise UserError(f"{e}; rerun stage=label with force=true") from None
    build = trainees.tiny_flow if pc.name == "flow_matching" else trainees.lerobot_vla
    try:
        trainee, index = build(pc, card, info["root"], seed, str(dev))
    except (ValueError, OSError) as e:
        raise UserError(f"policy={pc.name}: {str(e).splitlines()[0]}") from None
    by_index = dict(zip(table["index"].astype(np.int64), table["weight"].astype(np.float64)))
    missing = [int(i) for i in index if int(i) not in by_index]
    if missing:
        raise UserError(f"label/weights.parquet has no weight for frames {missing[:5]}; rerun stage=label force=true")
    weight = np.array([by_index[int(i)] for i in index])

    ckpt_root = ctx.resume_dir / "checkpoints"
    resume_from = resume_source(ctx, ckpt_root) if cfg.resume else None
    tags = [f"weighting={w.name}", f"loss_weights={'on' if w.loss else 'off'}",
            f"sampling_weights={'on' if w.sampling else 'off'}"]
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name,
                      {"policy": pc, "weighting": w, "seed": seed, "processes": dist.world_size},
                      tags=tags) if dist.is_main else None  # only rank 0 logs
    try:
        out = train(trainee, weight, pc, w, seed, ckpt_root=ckpt_root, dist=dist, tracker=tracker, device=dev,
                    resume_from=resume_from, desc=f"finetune {pc.name} ({w.name})")
    except ValueError as e:
        raise UserError(str(e).splitlines()[0]) from None
    if not dist.is_main:
        return {}
    trainee.save(ctx.out / "policy")
    if ckpt_root.is_dir():  # hard links: the resume folder goes when the stage is committed
        shutil.copytree(ckpt_root, ctx.out / "checkpoints", symlinks=True, copy_function=os.link,
                        ignore=shutil.ignore_patterns(".*"))
    log = pd.DataFrame(out["history"], columns=["step", "name", "value"])
    write_parquet(log, ctx.out / "train_log.parquet")
    last = log.groupby("name")["value"].last().to_dict() if len(log) else {}
    metrics = {"policy": pc.name, "steps": int(pc.steps), "seed": seed, "resumed_from": out["resumed_from"],
               "weighting": w.name, "loss_weighted": bool(w.loss), "sampling_weighted": bool(w.sampling),
               "loss_normalization": pc.loss_normalization, "batch_size": int(pc.batch_size),
               "processes": dist.world_size, "grad_accumulation": int(pc.grad_accumulation),
               "precision": pc.precision, "device": str(dev), "frames": len(weight), "final": last,
               "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    tracker.summary({f"final/{k}": v for k, v in last.items()})
    tracker.finish()
    print(f"[finetune] {pc.name}: {pc.steps} steps on {dist.world_size} process(es) ({w.name}: loss weights "
          f"{'on' if w.loss else 'off'}, sampling weights {'on' if w.sampling else 'off'}), "
          f"final loss {last.get('loss', float('nan')):.4f}")
    return {"steps": int(pc.steps), "final_loss": last.get("loss"), "wall_time_s": metrics["wall_time_s"]}
