"""``stage=finetune``: fine-tune the embedded ``tiny_flow`` policy on the demos with the labels' weights.

Weights (``label/weights.parquet``) act twice, each switchable: in the loss
(``weighting.loss``: per-sample flow-matching loss times weight, normalised by the batch's
weight sum or by the batch size, ``policy.loss_normalization``) and in the sampling
(``weighting.sampling``: a frame is drawn with probability proportional to its episode's
weight, :class:`pipeline.weighting.sampler.WeightedFrameSampler`, seeded and resumable).
``weighting=uniform`` is the paper's Nominal. Writes:

- ``policy/``: the checkpoint in LeRobot's format (``config.json``, ``model.safetensors``,
  ``policy_preprocessor.json`` / ``policy_postprocessor.json`` and their state files); load it
  with ``import pipeline.policies`` then lerobot's ``PreTrainedConfig.from_pretrained`` and
  ``get_policy_class("tiny_flow").from_pretrained``;
- ``train_log.parquet`` (step, name, value) and ``metrics.json``.

Resumable: a checkpoint every ``policy.checkpoint_every`` steps (weights, optimiser,
sampler position) in ``<run_dir>/.finetune.resume/``.
"""

from __future__ import annotations

import time


def run(cfg, ctx) -> dict:
    import json

    import numpy as np
    import pandas as pd
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from tqdm.auto import tqdm

    from pipeline.data.cards import load_card
    from pipeline.data.frames import load_frames
    from pipeline.errors import UserError
    from pipeline.policies import TinyFlowConfig, TinyFlowPolicy
    from pipeline.policies.tiny_flow import make_tiny_flow_pre_post_processors
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.checkpoint import load_state, save_state
    from pipeline.training.tracking import Tracker
    from pipeline.weighting import load_weights
    from pipeline.weighting.sampler import WeightedFrameSampler
    from pipeline.world_models.train_tiny import _lr

    t0 = time.perf_counter()
    pc, w = cfg.policy, cfg.weighting
    seed = cfg.seed if pc.seed is None else int(pc.seed)
    if pc.name != "flow_matching":
        raise UserError(f"stage=finetune trains policy=flow_matching (tiny_flow); policy={pc.name} is not built yet")
    card = load_card(cfg.dataset.card)
    info = json.loads((ctx.inputs["ingest"] / "dataset.json").read_text())
    image_key = next(iter(card.cameras))
    frames = load_frames(info["root"], image_key=image_key, state_key=card.state_keys[0],
                         action_key=card.action_keys[0], size=pc.image_size)
    try:
        table = load_weights(ctx.inputs["label"])
    except ValueError as e:
        raise UserError(f"{e}; rerun stage=label with force=true") from None
    by_index = dict(zip(table["index"].astype(np.int64), table["weight"].astype(np.float64)))
    missing = [int(i) for i in frames.index if int(i) not in by_index]
    if missing:
        raise UserError(f"label/weights.parquet has no weight for frames {missing[:5]}; rerun stage=label force=true")
    weight = np.array([by_index[int(i)] for i in frames.index])
    N, H = len(weight), pc.chunk
    # action chunk rows and padding: frame i's chunk is i .. i+H-1 within its episode
    ends = np.zeros(N, dtype=np.int64)
    for e in range(frames.num_episodes):
        sl = frames.episode(e)
        ends[sl] = sl.stop
    rows = np.arange(N)[:, None] + np.arange(H)[None]
    pad = rows >= ends[:, None]
    rows = np.minimum(rows, ends[:, None] - 1)

    state = torch.from_numpy(frames.state).float()
    action = torch.from_numpy(frames.action).float()
    images = torch.from_numpy(frames.images).permute(0, 3, 1, 2).contiguous()
    S = frames.images.shape[1]
    pcfg = TinyFlowConfig(
        input_features={image_key: PolicyFeature(FeatureType.VISUAL, (3, S, S)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (state.shape[1],))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action.shape[1],))},
        chunk_size=H, n_action_steps=pc.execute, image_size=pc.image_size, width=pc.width, blocks=pc.blocks,
        optimizer_lr=pc.lr, device="cpu")
    stats = {"observation.state": {"mean": state.mean(0), "std": state.std(0).clamp_min(1e-6)},
             "action": {"mean": action.mean(0), "std": action.std(0).clamp_min(1e-6)}}
    torch.manual_seed(seed)
    policy = TinyFlowPolicy(pcfg)
    pre, post = make_tiny_flow_pre_post_processors(pcfg, stats)
    opt = torch.optim.Adam(policy.parameters(), lr=pc.lr)
    sampler = WeightedFrameSampler(weight if w.sampling else np.ones(N), pc.batch_size, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    step, history, resumed = 0, [], None
    path = ctx.resume_dir / "train_state.pt"
    st = load_state(path)
    if st is not None:
        policy.load_state_dict(st["policy"])
        opt.load_state_dict(st["opt"])
        sampler.load_state_dict(st["sampler"])
        gen.set_state(st["gen"])
        step, history, resumed = int(st["step"]), st["history"], int(st["step"])
        print(f"[finetune] resuming from step {step}")
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name,
                      {"policy": pc, "weighting": w, "seed": seed})
    robust_w = float(w.robust_weight)
    policy.train()
    with tqdm(total=pc.steps, initial=step, desc=f"finetune ({w.name})", leave=False) as bar:
        while step < pc.steps:
            for g in opt.param_groups:
                g["lr"] = _lr(step, pc.steps, pc.lr)
            idx = sampler.batch(step).numpy()
            sampler.batches_done = step + 1
            # the whole batch's noise and times first: micro-batching does not change the draws
            noise = torch.randn((len(idx), H, action.shape[1]), generator=gen)
            tau = torch.rand(len(idx), generator=gen)
            wb = torch.from_numpy(weight[idx]).float()
            lw = wb if w.loss else torch.ones_like(wb)
            denom = lw.sum().clamp_min(1e-12) if pc.loss_normalization == "weight_sum" else float(len(idx))
            opt.zero_grad(set_to_none=True)
            per_parts, loss = [], 0.0
            for part in np.array_split(np.arange(len(idx)), pc.grad_accumulation):
                mi = idx[part]
                batch = pre({
                    image_key: images[mi].float() / 255.0,
                    "observation.state": state[mi],
                    "action": action[rows[mi]],
                    "action_is_pad": torch.from_numpy(pad[mi]),
                })
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=pc.precision == "bf16"):
                    per_m, _ = policy(batch, reduction="none", noise=noise[part], time=tau[part])
                part_loss = (per_m.float() * lw[part]).sum() / denom
                part_loss.backward()
                per_parts.append(per_m.detach().float())
                loss = loss + part_loss.detach()
            per = torch.cat(per_parts)
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            opt.step()
            step += 1
            bar.update(1)
            if step % 25 == 0 or step == pc.steps:
                ess = float(wb.sum() ** 2 / (wb**2).sum().clamp_min(1e-12)) / len(idx)
                m = {"loss": float(per.detach().mean()), "weighted_loss": float(loss.detach()),
                     "mean_weight": float(wb.mean()), "effective_sample_size": ess,
                     "risky_fraction": float((wb < robust_w).float().mean()), "lr": opt.param_groups[0]["lr"]}
                tracker.log({f"finetune/{k}": v for k, v in m.items()}, step=step)
                history += [{"step": step, "name": k, "value": v} for k, v in m.items()]
                bar.set_postfix(loss=f"{m['loss']:.3f}")
            if step % pc.checkpoint_every == 0 and step < pc.steps:
                save_state(path, {"step": step, "policy": policy.state_dict(), "opt": opt.state_dict(),
                                  "sampler": sampler.state_dict(), "gen": gen.get_state(), "history": history})
    policy.eval()
    out = ctx.out / "policy"
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    log = pd.DataFrame(history, columns=["step", "name", "value"])
    write_parquet(log, ctx.out / "train_log.parquet")
    last = log.groupby("name")["value"].last().to_dict() if len(log) else {}
    metrics = {"steps": int(pc.steps), "seed": seed, "resumed_from": resumed, "weighting": w.name, "loss_weighted": bool(w.loss),
               "sampling_weighted": bool(w.sampling), "loss_normalization": pc.loss_normalization,
               "grad_accumulation": int(pc.grad_accumulation), "precision": pc.precision,
               "frames": int(N), "final": last, "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    tracker.summary({f"final/{k}": v for k, v in last.items()})
    tracker.finish()
    print(f"[finetune] {pc.steps} steps ({w.name}: loss weights {'on' if w.loss else 'off'}, "
          f"sampling weights {'on' if w.sampling else 'off'}), final loss {last.get('loss', float('nan')):.4f}")
    return {"steps": int(pc.steps), "final_loss": last.get("loss"), "wall_time_s": metrics["wall_time_s"]}

