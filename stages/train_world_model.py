"""``stage=train_world_model``: train the embedded latent diffusion world model on ``wm_train``.

Reads ``<run_dir>/simulate/wm_train`` through lerobot, trains the VAE + state head and
the EDM denoiser (resumable: checkpoints in ``<run_dir>/.train_world_model.resume/``),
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

import time


def run(cfg, ctx) -> dict:
    import numpy as np
    import pandas as pd
    import torch

    from pipeline.data.frames import load_frames
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import save_state
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import CHECKPOINT
    from pipeline.world_models import metrics as M
    from pipeline.world_models.tiny import TinyLatentDiffusion, TinySpec
    from pipeline.world_models.train_tiny import Settings, TinyTrainer, make_train_data, split_episodes

    t0 = time.perf_counter()
    wm = cfg.world_model
    if wm.name == "ctrl_world":
        return _prepare_ctrl_world(cfg, ctx)
    if wm.name != "tiny_latent_diffusion":
        raise UserError(f"stage=train_world_model does not know world_model={wm.name}")
    if cfg.sim.image_size % wm.image_size:
        raise UserError(
            f"world_model.image_size={wm.image_size} must divide sim.image_size={cfg.sim.image_size}; "
            "choose a divisor (e.g. world_model.image_size=32)"
        )
    sim_dir = ctx.inputs["simulate"]
    frames = load_frames(sim_dir / "wm_train", size=wm.image_size)
    train_eps, held_eps = split_episodes(frames.num_episodes, wm.train.holdout_fraction, cfg.seed)
    data = make_train_data(frames, train_eps, wm.window)
    if len(data.window_starts) == 0:
        raise UserError(
            f"no wm_train episode is longer than world_model.window={wm.window} frames; lower the window "
            "or raise simulate.wm_train_horizon"
        )
    spec = TinySpec(
        image_size=wm.image_size, window=wm.window, action_dim=int(frames.action.shape[1]),
        action_scale=cfg.sim.max_omega, latent_channels=wm.latent_channels, vae_base_channels=wm.vae_base_channels,
        denoiser_arch=wm.denoiser_arch, denoiser_hidden=list(wm.denoiser_hidden), denoiser_width=wm.denoiser_width,
        denoiser_blocks=wm.denoiser_blocks, sampling_steps=wm.sampling_steps, sigma_min=wm.sigma_min,
        sigma_max=wm.sigma_max, rho=wm.rho, bound=cfg.sim.bound, mean_head=wm.mean_head,
        spread_correction=wm.spread_correction,
    )
    torch.manual_seed(cfg.seed)
    model = TinyLatentDiffusion(spec)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"world_model": wm, "seed": cfg.seed})
    curve: list[dict] = []

    def on_log(metrics: dict, step: int) -> None:
        tracker.log(metrics, step=step)
        curve.extend({"step": step, "name": k, "value": float(v)} for k, v in metrics.items())

    trainer = TinyTrainer(model, data, Settings.from_cfg(wm.train), cfg.seed, ctx.resume_dir, on_log=on_log)
    if trainer.try_resume():
        print(f"[train_world_model] resuming from {trainer.resumed_from['phase']} step {trainer.resumed_from['step']}")
        curve.extend(trainer.history)
    trainer.history = curve
    trainer.train()
    model.eval()
    save_state(ctx.out / CHECKPOINT, model.checkpoint())
    train_time = time.perf_counter() - t0

    ev = wm.eval
    metrics: dict = {"noise_dim": model.noise_dim(None), "window": wm.window, "image_size": wm.image_size,
                     "latent_frame_shape": list(model.latent_frame_shape), "train_episodes": len(train_eps),
                     "heldout_episodes": len(held_eps), "resumed_from": trainer.resumed_from}
    metrics.update(M.position_errors(model, frames, held_eps, cfg.sim, cfg.seed, open_loop=ev.open_loop))
    metrics.update(M.autoencoder_errors(model, frames, held_eps, cfg.sim, cfg.seed))
    metrics.update(M.coverage(model, frames, held_eps, cfg.sim, cfg.seed, pairs=ev.coverage_pairs,
                              samples=ev.coverage_samples))
    metrics["spread_gain"] = model.spread_gain()
    if model.spread_correction:  # the same windows and noises through the raw Euler sampler, beside it
        model.spread_correction = False
        raw = M.coverage(model, frames, held_eps, cfg.sim, cfg.seed, pairs=ev.coverage_pairs,
                         samples=ev.coverage_samples)
        model.spread_correction = True
        metrics.update({f"{k}_uncorrected": raw.get(k) for k in ("coverage_ratio", "heading_std_model",
                                                                  "position_std_model", "position_spread_ratio")})
    det = load_frames(sim_dir / "detection_eval", size=wm.image_size)
    gt = pd.read_parquet(sim_dir / "ground_truth" / "detection.parquet").sort_values("episode_index")
    metrics.update(M.failure_probability(model, det, gt["p_fail"].to_numpy(), cfg.sim, cfg.seed,
                                         pairs=ev.detection_pairs, samples=ev.detection_samples))
    M.sample_strip(model, frames, held_eps, ctx.out / "samples.png", cfg.seed, steps=min(20, ev.open_loop))
    metrics["train_time_s"] = round(train_time, 2)
    metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
    metrics = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in metrics.items()}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    write_parquet(pd.DataFrame(curve, columns=["step", "name", "value"]), ctx.out / "train_log.parquet")
    tracker.summary(metrics)
    tracker.finish()
    print(
        f"[train_world_model] noise_dim {metrics['noise_dim']}, window position error "
        f"{_f(metrics.get('window_position_error'))} m (copy-last-frame {_f(metrics.get('copy_last_frame_error'))} m), "
        f"coverage ratio {_f(metrics.get('coverage_ratio'))} (position {_f(metrics.get('position_spread_ratio'))}), "
        f"reader error {_f(metrics.get('readout_error_real_frames'))} m, fail-prob corr {_f(metrics.get('fail_prob_corr'))}"
    )
    keys = ("noise_dim", "window_position_error", "copy_last_frame_error", "coverage_ratio", "fail_prob_corr",
            "wall_time_s")
    return {k: metrics.get(k) for k in keys}


def _f(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"



def DISTRIBUTED(cfg) -> bool:  # noqa: N802 (the DAG's per-stage flag, here a function of the config)
    """Ctrl-World fine-tuning runs on every process (``accelerate launch``); the embedded model on rank 0."""
    return cfg.world_model.name == "ctrl_world" and cfg.world_model.finetune.steps > 0


def _prepare_ctrl_world(cfg, ctx) -> dict:
    """``world_model=ctrl_world``: check the SVD folder (``image_encoder/`` for a checkpoint that
    holds its weights, as the released one does), build Ctrl-World from the SVD and CLIP folders
    and load the checkpoint strictly (a bad path or a state dict that does not fit fails here,
    before any steering); take the pose normalisation (1st / 99th percentiles) from
    ``world_model.pose_stats``: DROID's (the released checkpoint's; always without fine-tuning)
    or the ingested dataset's; fine-tune on the dataset (``world_model.finetune``, unless
    ``steps=0``); write ``model.pt`` = ``{"format": "pipeline.ctrl_world/1", "spec", "checkpoint",
    "svd_model", "clip_model"}`` (the spec holds ``pose_stats`` and its percentiles, and
    ``history_index``; the checkpoint is where the weights are: the fine-tuned ``ctrl_world.pt``
    next to it, or the given checkpoint)."""
    import dataclasses
    import json
    from pathlib import Path

    import numpy as np
    import pandas as pd
    import torch

    from pipeline.data.cards import load_card
    from pipeline.data.views import read_poses
    from pipeline.distributed import device
    from pipeline.errors import UserError
    from pipeline.resources import local_or_hub
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import save_state
    from pipeline.training.tracking import Tracker
    from pipeline.world_models import CHECKPOINT
    from pipeline.world_models import train_ctrl_world as T
    from pipeline.world_models.ctrl_world import CtrlWorld, CtrlWorldSpec, missing_svd_subfolders
    from pipeline.world_models.pose_stats import POSE_STATS
    from pipeline.world_models.train_tiny import split_episodes

    t0 = time.perf_counter()
    wm, fc, dist = cfg.world_model, cfg.world_model.finetune, ctx.dist
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())

    ckpt = local_or_hub(wm.checkpoint)
    if ckpt is not None and not Path(ckpt).is_file():
        raise UserError(f"world_model.checkpoint={wm.checkpoint} is not a file; give the path of checkpoint-10000.pt")
    svd = local_or_hub(wm.svd_model)
    missing = missing_svd_subfolders(svd, ckpt)
    if missing:
        need = ("the checkpoint's image_encoder.* weights load into it" if missing[0] == "image_encoder"
                else "Ctrl-World is built from it")
        raise UserError(f"world_model.svd_model={svd} has no {missing[0]}/ subfolder ({need}); copy "
                        f"stabilityai/stable-video-diffusion-img2vid's {missing[0]}/ into it (e.g. hf download "
                        f"stabilityai/stable-video-diffusion-img2vid --include '{missing[0]}/*' --local-dir {svd})")
    poses = read_poses(info["root"], list(card.action_keys))
    stats = POSE_STATS[wm.pose_stats](poses)
    if stats.dim != poses.shape[1]:
        raise UserError(f"world_model.pose_stats={wm.pose_stats} has {stats.dim} dimensions, data card "
                        f"'{card.name}' gives {poses.shape[1]}-dim poses; use world_model.pose_stats=dataset "
                        "(with fine-tuning)")
    lo, hi = np.asarray(stats.q01), np.asarray(stats.q99)
    clipped = float(((poses < lo) | (poses > hi)).mean()) if len(poses) else 0.0
    # the config's fields of the same name (sizes, sampling, guidance, added-time ids), then the data's
    same = {f.name for f in dataclasses.fields(CtrlWorldSpec)} & {f.name for f in dataclasses.fields(wm)}
    spec = CtrlWorldSpec(**{k: getattr(wm, k) for k in same - {"history_index", "pose_stats"}}, views=len(card.cameras),
                         frames=wm.window, history_index=tuple(int(i) for i in wm.history_index),
                         action_dim=stats.dim, task=card.task, pose_stats=stats.name,
                         action_low=list(stats.q01), action_high=list(stats.q99))
    try:
        model = CtrlWorld.from_pretrained(spec, svd, local_or_hub(wm.clip_model), ckpt)
    except ValueError as e:
        raise UserError(f"world_model=ctrl_world: {str(e).splitlines()[0][:400]}; use the checkpoint that matches "
                        "the SVD folder (or world_model.checkpoint=null to start from SVD)") from None
    except OSError as e:
        raise UserError(f"world_model=ctrl_world could not load its components ({str(e).splitlines()[0][:200]}); "
                        "give local folders for world_model.svd_model and world_model.clip_model") from None
    dev = device()
    metrics = {"world_model": "ctrl_world", "noise_shape": list(model.noise_shape()),
               "noise_dim": int(model.noise_dim(None)), "views": list(card.cameras.values()),
               "frames_per_window": spec.frames, "new_frames_per_window": model.window,
               "pose_stats": stats.name, "pose_stats_source": stats.source,
               "pose_percentiles": {"q01": spec.action_low, "q99": spec.action_high},
               "pose_values_clipped": round(clipped, 6), "history_index": list(spec.history_index),
               "parameters": int(sum(p.numel() for p in model.parameters())), **model.sources}
    pointer = model.checkpoint()
    if fc.steps > 0:
        episodes = pd.read_parquet(ctx.inputs["ingest"] / "episodes.parquet")
        model.to(dev)
        eps, cache = T.cached_latents(model, info["root"], card, episodes, fc.latent_cache, dist)
        train_i, held_i = split_episodes(len(eps), fc.holdout_fraction, cfg.seed) if len(eps) > 1 else ([0], [])
        train_eps, held_eps = [eps[i] for i in train_i], [eps[i] for i in held_i]
        eval_eps = held_eps[:fc.eval_episodes]
        real = T.recorded_videos(model, info["root"], card, episodes, [e.episode_index for e in eval_eps]) \
            if dist.is_main else {}
        before_err = T.nominal_frame_errors(model, eval_eps, fc.eval_frames, cfg.seed, real_videos=real)[0] \
            if dist.is_main else []
        tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"world_model": wm, "seed": cfg.seed}) \
            if dist.is_main else None
        video_dir = ctx.out / "videos"
        if dist.is_main:
            video_dir.mkdir(parents=True, exist_ok=True)
        try:
            info_ft = T.finetune(model, train_eps, held_eps, fc, cfg.seed, dist=dist, resume_dir=ctx.resume_dir,
                                 device=dev, tracker=tracker, video_dir=video_dir,
                                 fps=int(card.world_model_fps or card.fps), real_videos=real)
        except ValueError as e:
            raise UserError(f"world_model=ctrl_world fine-tuning: {e}") from None
        if not dist.is_main:
            return {}
        after_err, vids = T.nominal_frame_errors(model, eval_eps, fc.eval_frames, cfg.seed, real_videos=real)
        if vids:
            T.write_video(video_dir / "final.mp4", *vids[0], fps=int(card.world_model_fps or card.fps))
        torch.save(T.merged_state_dict(model), ctx.out / "ctrl_world.pt")
        pointer["checkpoint"] = "ctrl_world.pt"  # next to model.pt (wherever the run directory is)
        write_parquet(pd.DataFrame(info_ft.pop("history"), columns=["step", "name", "value"]),
                      ctx.out / "train_log.parquet")
        metrics.update({**info_ft, "mode": fc.mode, "batch_size": int(fc.batch_size), "lr": float(fc.lr),
                        "processes": int(dist.world_size), "latent_cache": cache,
                        "train_episodes": len(train_eps), "heldout_episodes": len(held_eps),
                        "nominal_frame_mse_before": before_err, "nominal_frame_mse_after": after_err})
        tracker.summary({k: v for k, v in metrics.items() if isinstance(v, (int, float))})
        tracker.finish()
    elif not dist.is_main:
        return {}
    save_state(ctx.out / CHECKPOINT, pointer)
    metrics["wall_time_s"] = round(time.perf_counter() - t0, 2)
    atomic_write_json(ctx.out / "metrics.json", metrics)
    if fc.steps > 0:
        print(f"[train_world_model] Ctrl-World fine-tuned {metrics['steps']} steps ({fc.mode}, batch {fc.batch_size} "
              f"over {dist.world_size} process(es)): held-out denoising loss {metrics['heldout_loss_before']:.4f} -> "
              f"{metrics['heldout_loss_after']:.4f}; latents {'reused' if cache['reused'] else 'cached'} at {cache['path']}")
    else:
        print(f"[train_world_model] world_model=ctrl_world: loaded {ckpt or 'SVD weights (no checkpoint)'}; "
              f"noise per window {tuple(model.noise_shape())} (D = {metrics['noise_dim']:,}); not fine-tuned "
              "(world_model.finetune.steps=0)")
    print(f"[train_world_model] poses normalised by {stats.name}'s 1st/99th percentiles ({stats.source}); "
          f"{clipped:.1%} of the dataset's pose values fall outside them (clipped to [-1, 1])")
    return {"world_model": "ctrl_world", "noise_dim": metrics["noise_dim"],
            **({"heldout_loss_after": metrics["heldout_loss_after"]} if fc.steps > 0 else {})}
