"""``stage=train_critic``: train the embedded safety-margin critic on ``wm_train``, or prepare
a pretrained one (``critic=xclip`` / ``critic=qwen_vl``: the model is loaded once to check it,
and ``critic.pt`` records where it is and its prompts; nothing is trained).

Writes ``critic.pt`` (``{"format": "pipeline.safety_margin_critic/1", "spec", "state_dict"}``;
load with ``pipeline.critics.load_critic``), ``metrics.json`` (held-out margin error near
the disc, frame and episode failure accuracy) and ``train_log.parquet``.
"""

from __future__ import annotations

import time


def run(cfg, ctx) -> dict:
    import pandas as pd
    import torch

    from pipeline.critics import CHECKPOINT
    from pipeline.critics.safety_margin import MarginSpec, SafetyMarginCritic
    from pipeline.critics.train_margin import evaluate_margin_critic, train_margin_critic
    from pipeline.data.frames import load_frames
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import save_state
    from pipeline.training.tracking import Tracker
    from pipeline.world_models.train_tiny import split_episodes

    t0 = time.perf_counter()
    c = cfg.critic
    if c.name == "xclip":
        return _prepare_xclip(c, ctx)
    if c.name == "qwen_vl":
        return _prepare_qwen_vl(cfg, ctx)
    if c.name != "safety_margin":
        raise UserError(f"stage=train_critic trains critic=safety_margin; critic={c.name} is pretrained (nothing to train)")
    if cfg.sim.image_size % c.image_size:
        raise UserError(
            f"critic.image_size={c.image_size} must divide sim.image_size={cfg.sim.image_size}; choose a divisor"
        )
    frames = load_frames(ctx.inputs["simulate"] / "wm_train", size=c.image_size)
    train_eps, held_eps = split_episodes(frames.num_episodes, c.train.holdout_fraction, cfg.seed)
    torch.manual_seed(cfg.seed)
    critic = SafetyMarginCritic(MarginSpec(image_size=c.image_size, channels=c.channels,
                                           disc_radius=cfg.sim.disc_radius, margin_scale=c.margin_scale,
                                           margin_clip=c.margin_clip, threshold=c.threshold, head=c.head,
                                           bound=cfg.sim.bound))
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"critic": c, "seed": cfg.seed})
    curve: list[dict] = []

    def on_log(m: dict, step: int) -> None:
        tracker.log(m, step=step)
        curve.extend({"step": step, "name": k, "value": float(v)} for k, v in m.items())

    recon = None
    if "train_world_model" in ctx.inputs:
        recon = _reconstructions(ctx.inputs["train_world_model"], frames.images, c.image_size)
    info = train_margin_critic(critic, frames, train_eps, c.train, cfg.seed, ctx.resume_dir, on_log=on_log,
                               reconstructions=recon)
    save_state(ctx.out / CHECKPOINT, critic.checkpoint())
    metrics = {**evaluate_margin_critic(critic, frames, held_eps, reconstructions=recon), **info,
               "reconstruction_fraction": float(c.train.reconstruction_fraction if recon is not None else 0.0),
               "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    write_parquet(pd.DataFrame(curve, columns=["step", "name", "value"]), ctx.out / "train_log.parquet")
    tracker.summary(metrics)
    tracker.finish()
    msg = (f"[train_critic] held-out margin error near the disc {metrics['margin_mae_near_disc']:.4f} m^2, "
           f"frame accuracy {metrics['frame_accuracy']:.3f}, episode accuracy {metrics['episode_accuracy']:.3f}")
    if "recon_margin_mae_near_disc" in metrics:
        msg += (f"; on the world model's reconstructions: {metrics['recon_margin_mae_near_disc']:.4f} m^2, "
                f"recall inside the disc {metrics['recon_frame_recall_inside']:.3f}")
    print(msg)
    return {k: metrics[k] for k in ("margin_mae_near_disc", "frame_accuracy", "episode_accuracy", "wall_time_s")}


def _reconstructions(wm_dir, images, size: int):
    """decode(encode(frame)) of every frame by the trained world model, uint8 at ``size``."""
    import numpy as np
    import torch

    from pipeline.video import resize_frames
    from pipeline.world_models import load_world_model

    model = load_world_model(wm_dir)
    out = []
    with torch.no_grad():
        for a in range(0, len(images), 2048):
            x = torch.from_numpy(np.ascontiguousarray(images[a:a + 2048])).permute(0, 3, 1, 2).float() / 255.0
            z = model.encode_frames(x)
            rec = resize_frames(model.decode(z[:, None])[:, 0, 0], size)
            out.append((rec.clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy())
    return np.concatenate(out)


def _prepare_xclip(c, ctx) -> dict:
    """``critic=xclip``: load the model once (a bad path fails here, before any steering) and
    write ``critic.pt`` = ``{"format": "pipeline.xclip_critic/1", "model", "positive", "negatives", "scale"}``."""

    from pipeline.critics import CHECKPOINT
    from pipeline.critics.xclip import FORMAT, XClipCritic
    from pipeline.resources import local_or_hub
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json
    from pipeline.training.checkpoint import save_state

    model = local_or_hub(c.model)
    try:
        critic = XClipCritic.from_pretrained(model, c.positive, list(c.negatives), scale=c.scale)
    except (OSError, ValueError) as e:
        raise UserError(f"critic.model={c.model} could not be loaded as an X-CLIP model and processor "
                        f"({str(e).splitlines()[0][:160]}); give a local folder holding both (or a reachable hub id)") from None
    save_state(ctx.out / CHECKPOINT, {"format": FORMAT, "model": model, "positive": c.positive,
                                      "negatives": list(c.negatives), "scale": float(c.scale)})
    metrics = {"critic": "xclip", "model": model, "prompts": critic.prompts, "frames": critic.frames,
               "parameters": int(sum(p.numel() for p in critic.model.parameters()))}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    print(f"[train_critic] critic=xclip from {model}: nothing to train; positive {c.positive!r}, "
          f"{len(c.negatives)} negative(s)")
    return {"critic": "xclip", "model": model}


def _prepare_qwen_vl(cfg, ctx) -> dict:
    """``critic=qwen_vl``: load the model once (a bad path, a card without a question or an
    answer word that is not one token fails here, before any steering) and write ``critic.pt``
    = ``{"format": "pipeline.qwen_vl_critic/1", "model", "prompt", "failure_answer", "views", ...}``."""

    from pipeline.critics import CHECKPOINT
    from pipeline.critics.qwen_vl import QwenVLCritic
    from pipeline.resources import local_or_hub
    from pipeline.data.cards import load_card
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json
    from pipeline.training.checkpoint import save_state

    c = cfg.critic
    card = load_card(cfg.dataset.card)
    f = card.failure
    if not f.prompt:
        raise UserError(f"data card '{card.name}' has no failure.prompt; critic=qwen_vl asks the model that question "
                        "(add a Yes/No question to the card, or choose another critic)")
    if str(f.failure_answer or "").lower() not in ("yes", "no"):
        raise UserError(f"data card '{card.name}': failure.failure_answer must be yes or no (the answer that means "
                        f"the task failed), got {f.failure_answer!r}")
    views = list(c.views) or list(card.cameras.values())
    if len(views) != len(card.cameras):
        raise UserError(f"critic.views has {len(views)} names, data card '{card.name}' has {len(card.cameras)} cameras; "
                        "give one name per camera (or none, for the card's own)")
    model = local_or_hub(c.model)
    try:
        critic = QwenVLCritic.from_pretrained(model, f.prompt, f.failure_answer, views, dtype=c.dtype, frames=c.frames,
                                              yes_token=c.yes_token, no_token=c.no_token, scale=c.scale,
                                              threshold=float(f.threshold),
                                              gradient_checkpointing=c.gradient_checkpointing)
    except ValueError as e:
        raise UserError(f"critic=qwen_vl: {str(e).splitlines()[0][:300]}") from None
    except OSError as e:
        raise UserError(f"critic.model={c.model} could not be loaded as a Qwen-VL model and processor "
                        f"({str(e).splitlines()[0][:160]}); give a local folder holding both (or a reachable hub id)") from None
    save_state(ctx.out / CHECKPOINT, {**critic.checkpoint(), "dtype": c.dtype})
    metrics = {"critic": "qwen_vl", "model": model, "model_type": critic.model.config.model_type,
               "prompt": f.prompt, "failure_answer": critic.failure_answer, "views": views, "frames": critic.frames,
               "answer_tokens": {c.yes_token: critic.yes_id, c.no_token: critic.no_id},
               "parameters": int(sum(p.numel() for p in critic.model.parameters()))}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    print(f"[train_critic] critic=qwen_vl from {model} ({metrics['model_type']}): nothing to train; asks {f.prompt!r}, "
          f"failure answer {critic.failure_answer!r}, {len(views)} view(s) x {critic.frames} frame(s)")
    return {"critic": "qwen_vl", "model": model}
