"""``stage=finetune policy.trainer=lerobot``: pi05 / pi0 / smolvla fine-tuned by LeRobot's own
``lerobot-train`` (``pipeline-lerobot-train``'s path, :mod:`pipeline.lerobot_train`) instead of
the pipeline's loop.

What is lerobot-train's: the dataset (``LeRobotDataset`` with the policy's delta timestamps),
the optimiser and scheduler presets of the policy type, the accelerate step (autocast, DDP
gradient all-reduce), the checkpoint layout and its resume, wandb logging. What the stage adds:
the labels' weights as ``sample_weighting.type=static`` (``weighting.loss``,
``weighting.sampling``), ``policy.batch_size`` as the global batch (each of N processes takes
``1/N``), the killed-run resume and ``resume=true`` of every stage, and the stage's outputs:

- ``policy/``: the last checkpoint's ``pretrained_model`` (with ``model_sizes.json`` for tiny
  pi0 / pi05), what ``stage=evaluate`` loads;
- ``checkpoints/<step>/{pretrained_model,training_state}`` and ``last``, as lerobot-train
  writes them (all of them: ``policy.keep_checkpoints`` is the pipeline loop's);
- ``train_log.parquet`` (step, name, value: ``loss``, the mean over the processes, ``grad_norm``, ``lr``) and
  ``metrics.json``; wandb run files under ``checkpoints/../wandb`` when ``log.wandb`` is on.
"""

from __future__ import annotations

import json
import os
import shutil
import time

from pipeline.errors import UserError


def _last(ckpt_root):
    """The checkpoint ``last`` points to: lerobot-train moves it once a checkpoint is whole (a
    kill can leave a later folder half written), None before the first."""
    last = ckpt_root / "last"
    if not last.exists():
        return None
    return ckpt_root / last.resolve().name


def _history_until(step: int, log_file, finished) -> list:
    """The ``(step, name, value)`` rows of steps ``<= step``: from this attempt's log file (a
    killed run), else from the finished run's ``train_log.parquet`` (``resume=true``)."""
    import pandas as pd

    if step == 0:
        return []
    if log_file.is_file():
        rows = [tuple(json.loads(line)) for line in log_file.read_text().splitlines() if line.strip()]
    elif finished.is_file():
        rows = list(pd.read_parquet(finished).itertuples(index=False, name=None))
    else:
        rows = []
    return [(int(s), str(n), float(v)) for s, n, v in rows if int(s) <= step]


def fit(cfg, ctx) -> dict:
    import pandas as pd

    from pipeline.data.lerobot_io import open_dataset
    from pipeline.distributed import device as compute_device
    from pipeline.policies.lerobot_vla import saved_extras
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.finetune import resume_source
    from pipeline.weighting import load_weights

    t0 = time.perf_counter()
    try:
        from pipeline import lerobot_train
    except SystemExit as e:  # a lerobot version the adapter is not tested with
        raise UserError(f"policy.trainer=lerobot: {e}") from None
    pc, w, dist = cfg.policy, cfg.weighting, ctx.dist
    seed = cfg.seed if pc.seed is None else int(pc.seed)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())
    try:
        load_weights(ctx.inputs["label"])
    except ValueError as e:
        raise UserError(f"{e}; rerun stage=label with force=true") from None
    try:
        batch = dist.local_batch(pc.batch_size, "policy.batch_size")
    except ValueError as e:
        raise UserError(str(e)) from None
    work = ctx.resume_dir / "lerobot"
    ckpt_root = work / "checkpoints"
    resume_from = resume_source(ctx, ckpt_root) if cfg.resume else None
    if resume_from is not None:
        resume_from = ckpt_root / resume_from.name
    else:  # a killed attempt of this config: continue from its last checkpoint (None: start)
        resume_from = _last(ckpt_root)
    # rank 0 writes the run; the others get a scratch folder (lerobot refuses an existing one)
    out_dir = work if dist.is_main else ctx.resume_dir / f"lerobot-rank{dist.rank}"
    if resume_from is None or not dist.is_main:
        shutil.rmtree(out_dir, ignore_errors=True)
    dist.barrier()
    log_file = ctx.resume_dir / "train_log.jsonl" if dist.is_main else None
    if log_file is not None:  # the steps up to the checkpoint it continues from, then this attempt's
        kept = _history_until(0 if resume_from is None else int(resume_from.name), log_file,
                              ctx.run_dir.stage_dir("finetune") / "train_log.parquet")
        log_file.write_text("".join(json.dumps(r) + "\n" for r in kept))
    repo_id = info.get("repo_id") or open_dataset(info["root"]).meta.repo_id
    try:
        lcfg = lerobot_train.stage_config(
            pc, w, cfg.log, dataset_root=info["root"], repo_id=repo_id,
            weights_path=ctx.inputs["label"] / "weights.parquet", output_dir=out_dir, seed=seed, batch_size=batch,
            device=str(compute_device()), job_name=f"{ctx.name}_{pc.type}")
        lerobot_train.run_stage(lcfg, pc, resume_from, history_file=log_file)
    except (lerobot_train.WeightingError, ValueError, OSError) as e:
        raise UserError(f"policy={pc.name} policy.trainer=lerobot: {str(e).splitlines()[0]}") from None
    if not dist.is_main:
        return {}
    last = _last(ckpt_root)
    shutil.copytree(last / "pretrained_model", ctx.out / "policy", copy_function=os.link)
    for name, obj in saved_extras(pc).items():
        (ctx.out / "policy" / name).write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    shutil.copytree(ckpt_root, ctx.out / "checkpoints", symlinks=True, copy_function=os.link,
                    ignore=shutil.ignore_patterns(".*"))
    if (work / "wandb").is_dir():
        shutil.copytree(work / "wandb", ctx.out / "wandb", symlinks=True, copy_function=os.link)
    log = pd.DataFrame([json.loads(line) for line in log_file.read_text().splitlines()],
                       columns=["step", "name", "value"])
    write_parquet(log, ctx.out / "train_log.parquet")
    final = log.groupby("name")["value"].last().to_dict() if len(log) else {}
    metrics = {"policy": pc.name, "trainer": "lerobot", "steps": int(pc.steps), "seed": seed,
               "resumed_from": None if resume_from is None else int(resume_from.name),
               "weighting": w.name, "loss_weighted": bool(w.loss), "sampling_weighted": bool(w.sampling),
               "loss_normalization": "weight_sum", "batch_size": int(pc.batch_size), "processes": dist.world_size,
               "precision": pc.precision, "device": lcfg.policy.device, "final": final,
               "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    print(f"[finetune] {pc.name}: {pc.steps} steps with lerobot-train on {dist.world_size} process(es) "
          f"({w.name}: loss weights {'on' if w.loss else 'off'}, sampling weights {'on' if w.sampling else 'off'}), "
          f"final loss {final.get('loss', float('nan')):.4f}")
    return {"steps": int(pc.steps), "final_loss": final.get("loss"), "wall_time_s": metrics["wall_time_s"]}
