"""Training the safety-margin critic on a LeRobot dataset's frames, resumable; :func:`fit` is
``stage=train_critic critic=safety_margin``."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.critics.safety_margin import SafetyMarginCritic, true_margin
from pipeline.data.frames import Frames
from pipeline.training.checkpoint import load_state, save_state
from pipeline.training.loop import Loop


def train_margin_critic(critic: SafetyMarginCritic, frames: Frames, train_eps: np.ndarray, t, seed: int,
                        resume_dir: Path, on_log: Callable[[dict, int], None] | None = None,
                        progress: bool = True, reconstructions: np.ndarray | None = None) -> dict:
    """Regress clipped margins of the training episodes' frames; returns what was resumed.

    ``reconstructions``: the world model's decode(encode(frame)) of every frame (uint8, same
    rows); a fraction ``t.reconstruction_fraction`` of each batch is drawn from them, so
    the critic reads decoded (imagined) frames as it reads recorded ones.
    """
    on_log = on_log or (lambda m, s: None)
    rows = torch.from_numpy(np.concatenate(
        [np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in train_eps]))
    images = torch.from_numpy(frames.images).permute(0, 3, 1, 2).contiguous()
    recon = None if reconstructions is None else torch.from_numpy(reconstructions).permute(0, 3, 1, 2).contiguous()
    frac = float(getattr(t, "reconstruction_fraction", 0.0)) if recon is not None else 0.0
    state = torch.from_numpy(frames.state).float()
    target = true_margin(state, critic.spec.disc_radius).clamp(max=critic.spec.margin_clip)
    # the keypoint head also learns the position itself, on frames where the car is in the picture
    keypoint = critic.spec.head == "keypoint"
    visible = (state[:, :2].abs() < critic.spec.bound - 0.05).all(dim=1)
    gen = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.Adam(critic.parameters(), lr=t.lr)
    path = Path(resume_dir) / "train_state.pt"
    step, resumed = 0, None
    st = load_state(path)
    if st is not None:
        try:
            critic.load_state_dict(st["model"])
            opt.load_state_dict(st["opt"])
            gen.set_state(st["gen"])
            step, resumed = int(st["step"]), {"step": int(st["step"])}
        except (KeyError, RuntimeError, ValueError):
            step, resumed = 0, None
    # frames near the disc are rare; draw half of each batch from within 0.3 m^2 of the boundary
    near = rows[(target[rows].abs() < 0.3)]
    critic.train()

    def step_fn(step: int):
        B = t.batch_size
        pick = rows[torch.randint(len(rows), (B,), generator=gen)]
        if len(near):
            half = near[torch.randint(len(near), (B // 2,), generator=gen)]
            pick = torch.cat([pick[: B - B // 2], half])
        x = images[pick].float() / 255.0
        if frac > 0:
            use = torch.rand(B, generator=gen) < frac
            x = torch.where(use[:, None, None, None], recon[pick].float() / 255.0, x)
        # mild noise and blur so that decoded (slightly blurry) imaginations read the same
        if torch.rand((), generator=gen) < 0.5:
            x = _blur(x)
        x = (x + 0.02 * torch.randn(x.shape, generator=gen)).clamp(0, 1)
        if keypoint:
            pos = critic.positions_frames(x)
            margin = true_margin(pos, critic.spec.disc_radius).clamp(max=critic.spec.margin_clip)
            vis = visible[pick]
            pos_loss = F.smooth_l1_loss(pos[vis], state[pick][vis, :2], beta=0.02) if vis.any() else pos.sum() * 0
            loss = F.smooth_l1_loss(margin, target[pick], beta=0.05) + pos_loss
        else:
            loss = F.smooth_l1_loss(critic.margins_frames(x), target[pick], beta=0.05)
        return loss, lambda: {"critic/loss": float(loss.detach())}

    def save(step: int) -> None:
        save_state(path, {"step": step, "model": critic.state_dict(), "opt": opt.state_dict(), "gen": gen.get_state()})

    loop = Loop(opt, t.steps, t.lr, desc="critic: safety margin", step=step, on_log=on_log,
                checkpoint_every=t.checkpoint_every, save=save, progress=progress)
    loop.run(step_fn)
    critic.eval()
    return {"resumed_from": resumed}


def _blur(x: torch.Tensor) -> torch.Tensor:
    """The training augmentation's 3x3 box blur."""
    return F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3, 1)


#: the car and its nose reach this far from the car's centre (m): frames with the centre this far
#: inside the arena show the whole car
CAR_REACH = 0.25


def _whole_car(states: np.ndarray, bound: float) -> np.ndarray:
    return (np.abs(states[:, :2]) < bound - CAR_REACH).all(axis=1)


@torch.no_grad()
def located_variance(critic: SafetyMarginCritic, frames: Frames, episodes: np.ndarray,
                     reconstructions: np.ndarray | None = None, n: int = 4096, seed: int = 0) -> float:
    """The widest heat-map spread (m^2) of the keypoint head on ``n`` frames of ``episodes`` that
    show the whole car, recorded and (given) reconstructed, each sharp and blurred as in training: the bound beyond which a frame
    does not locate the car (:class:`~pipeline.critics.safety_margin.MarginSpec` ``located_variance``)."""
    rows = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in episodes])
    rows = np.random.default_rng(seed).permutation(rows[_whole_car(frames.state[rows], critic.spec.bound)])[:n]
    widest = 0.0
    for src in [frames.images] + ([reconstructions] if reconstructions is not None else []):
        x = torch.from_numpy(src[rows]).permute(0, 3, 1, 2).float() / 255.0
        for view in (x, _blur(x)):  # as the critic reads them in training
            widest = max(widest, float(critic.spread_frames(view).max()))
    return widest


@torch.no_grad()
def evaluate_margin_critic(critic: SafetyMarginCritic, frames: Frames, episodes: np.ndarray,
                           reconstructions: np.ndarray | None = None) -> dict:
    """Held-out frame margins and per-episode failure detection (and, given the world model's
    reconstructions, the same frame metrics on them, prefixed ``recon_``)."""
    rows = np.concatenate([np.arange(frames.starts[e], frames.starts[e] + frames.lengths[e]) for e in episodes])
    out: dict = {}
    if reconstructions is not None:
        xr = torch.from_numpy(reconstructions[rows]).permute(0, 3, 1, 2).float() / 255.0
        pr = torch.cat([critic.margins_frames(xr[a:a + 4096]) for a in range(0, len(xr), 4096)])
        tr = true_margin(torch.from_numpy(frames.state[rows]), critic.spec.disc_radius)
        nr = tr.abs() < 0.3
        out["recon_margin_mae_near_disc"] = float((pr - tr)[nr].abs().mean()) if nr.any() else float("nan")
        out["recon_frame_accuracy"] = float(((pr <= 0) == (tr <= 0)).float().mean())
        out["recon_frame_recall_inside"] = float((pr[tr <= 0] <= 0).float().mean()) if (tr <= 0).any() else float("nan")
        out["recon_frame_specificity"] = float((pr[tr > 0] > 0).float().mean()) if (tr > 0).any() else float("nan")
    x = torch.from_numpy(frames.images[rows]).permute(0, 3, 1, 2).float() / 255.0
    pred = torch.cat([critic.margins_frames(x[a:a + 4096]) for a in range(0, len(x), 4096)])
    truth = true_margin(torch.from_numpy(frames.state[rows]), critic.spec.disc_radius)
    near = truth.abs() < 0.3
    inside_t, inside_p = truth <= 0, pred <= 0
    out = {**out,
        "heldout_frames": int(len(rows)),
        "margin_mae_near_disc": float((pred - truth)[near].abs().mean()) if near.any() else float("nan"),
        "frame_accuracy": float((inside_t == inside_p).float().mean()),
        "frame_recall_inside": float(inside_p[inside_t].float().mean()) if inside_t.any() else float("nan"),
        "frame_specificity": float((~inside_p[~inside_t]).float().mean()) if (~inside_t).any() else float("nan"),
    }
    if critic.spec.head == "keypoint" and critic.spec.located_variance is not None:
        inside = _whole_car(frames.state[rows], critic.spec.bound)
        spread = torch.cat([critic.spread_frames(x[a:a + 4096]) for a in range(0, len(x), 4096)])
        out["unlocated_share_heldout"] = float((spread[torch.from_numpy(inside)] > critic.spec.located_variance)
                                               .float().mean())
    # per episode: the video score vs whether the recorded episode entered the disc
    ep_true, ep_pred = [], []
    offs = 0
    for e in episodes:
        L = int(frames.lengths[e])
        ep_true.append(bool((truth[offs:offs + L] <= 0).any()))
        ep_pred.append(bool((pred[offs:offs + L] <= 0).any()))
        offs += L
    ep_true, ep_pred = np.array(ep_true), np.array(ep_pred)
    out["episode_accuracy"] = float((ep_true == ep_pred).mean())
    out["episodes_entering_disc"] = int(ep_true.sum())
    return out


def fit(cfg, ctx) -> dict:
    """``stage=train_critic critic=safety_margin``: train the critic on ``wm_train`` frames (and,
    with a trained world model, half of each batch its reconstructions); writes ``critic.pt``,
    ``metrics.json``, ``train_log.parquet`` into ``ctx.out``."""
    import dataclasses
    import time

    import pandas as pd

    from pipeline.config import MarginArchitecture
    from pipeline.critics import CHECKPOINT
    from pipeline.critics.safety_margin import MarginSpec
    from pipeline.data.frames import load_frames
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.tracking import Tracker
    from pipeline.world_models.train_tiny import split_episodes

    t0 = time.perf_counter()
    c = cfg.critic
    if cfg.sim.image_size % c.image_size:
        raise UserError(
            f"critic.image_size={c.image_size} must divide sim.image_size={cfg.sim.image_size}; choose a divisor"
        )
    frames = load_frames(ctx.inputs["simulate"] / "wm_train", size=c.image_size)
    train_eps, held_eps = split_episodes(frames.num_episodes, c.train.holdout_fraction, cfg.seed)
    torch.manual_seed(cfg.seed)
    arch = {f.name: getattr(c, f.name) for f in dataclasses.fields(MarginArchitecture)}
    critic = SafetyMarginCritic(MarginSpec(**arch, disc_radius=cfg.sim.disc_radius, bound=cfg.sim.bound))
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"critic": c, "seed": cfg.seed})
    curve: list[dict] = []

    def on_log(m: dict, step: int) -> None:
        tracker.log(m, step=step)
        curve.extend({"step": step, "name": k, "value": float(v)} for k, v in m.items())

    recon = None
    if "train_world_model" in ctx.inputs:
        source = reconstruction_source(cfg, ctx.inputs["simulate"] / "wm_train", frames.images)
        recon = reconstructions(ctx.inputs["train_world_model"], source, c.image_size)
    info = train_margin_critic(critic, frames, train_eps, c.train, cfg.seed, ctx.resume_dir, on_log=on_log,
                               reconstructions=recon)
    if c.head == "keypoint" and c.locate:
        critic.spec.located_variance = located_variance(critic, frames, train_eps, recon, seed=cfg.seed)
    save_state(ctx.out / CHECKPOINT, critic.checkpoint())
    metrics = {**evaluate_margin_critic(critic, frames, held_eps, reconstructions=recon), **info,
               "located_variance": critic.spec.located_variance,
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


def reconstruction_source(cfg, wm_train_dir, images):
    """The recorded frames the world model reconstructs for the critic: the critic's own
    ``images`` when the world model is no larger, else ``wm_train`` read again at the world
    model's size (the critic's frames upsampled are blurred frames it never saw)."""
    from pipeline.data.frames import load_frames

    wm_size = getattr(cfg.world_model, "image_size", None) or cfg.critic.image_size
    if wm_size <= cfg.critic.image_size:
        return images
    return load_frames(wm_train_dir, size=wm_size).images


def reconstructions(wm_dir, images, size: int):
    """decode(encode(frame)) of every frame by the trained world model, uint8 at ``size``.
    ``images`` (N, S, S, 3) uint8 should be at least the world model's own size."""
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
