"""Steering whole LeRobot episodes: batches from frames, result rows, videos and plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.data.frames import Frames
from pipeline.steering.steerer import Batch, SteerResult
from pipeline.video import to_uint8_frames, write_mp4


def episode_seed(seed: int, episode_index: int) -> int:
    """The seed of one episode's initial noise: a function of the run seed and the episode only."""
    return int(seed) * 1_000_003 + int(episode_index)


def frames_u8(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0


@torch.no_grad()
def make_batch(model, frames: Frames, episodes: list[int], seed: int, episode_ids: np.ndarray | None = None,
               max_actions: int | None = None) -> Batch:
    """Episodes (rows of ``frames``) -> a :class:`Batch`: the first frame and every action of
    the episode (frame t is the observation before action t, so L frames give L actions and
    L imagined frames; the outcome of the last action is imagined beyond the record, as the
    simulator's ground truth also rolls it out). At most ``max_actions``."""
    ids = episode_ids if episode_ids is not None else np.arange(frames.num_episodes)
    starts = np.array([frames.starts[e] for e in episodes])
    n = np.array([frames.lengths[e] for e in episodes])
    if max_actions is not None:
        n = np.minimum(n, max_actions)
    n = np.maximum(n, 1)
    T = int(n.max())
    idx = starts[:, None] + np.minimum(np.arange(T)[None], n[:, None] - 1)
    dev = next(model.parameters()).device
    acts = torch.from_numpy(frames.action[idx]).float().to(dev)
    first = model.encode_frames(frames_u8(frames.images[starts]).to(dev))[:, None]
    return Batch(first, acts, torch.from_numpy(n).to(dev), [episode_seed(seed, ids[e]) for e in episodes])


@torch.no_grad()
def nominal_fail_probability(sampler, batch: Batch, threshold: float) -> np.ndarray:
    """Per episode of ``batch``: the share of the best-of-N ``sampler``'s independent nominal
    imaginations (its ``scores``, one per generation) whose critic score exceeds ``threshold``."""
    scores = sampler(batch).scores.detach().cpu()
    return (scores > threshold).float().mean(1).numpy()


def result_rows(res: SteerResult, threshold: float) -> list[dict]:
    res = SteerResult(**{k: (v.detach().cpu() if torch.is_tensor(v) else
                             {a: b.detach().cpu() for a, b in v.items()} if isinstance(v, dict) else v)
                         for k, v in vars(res).items()})
    rows = []
    for i in range(len(res.seeds)):
        rows.append({
            "seed": int(res.seeds[i]),
            "windows": int(res.windows[i]),
            "nominal_score": float(res.nominal_score[i]),
            "best_score": float(res.best_score[i]),
            "scores": [float(v) for v in res.scores[i]],
            "nominal_fails": bool(res.nominal_score[i] > threshold),
            "steered_fails": bool(res.best_score[i] > threshold),
            **{k: float(v[i]) for k, v in res.typicality.items()},
            "skipped_iterations": int(res.skipped[i]) if res.skipped is not None else 0,
        })
    return rows


@torch.no_grad()
def write_side_by_side(path: Path, model, frames: Frames, episode: int, res: SteerResult, i: int, fps: int,
                       scale: int = 4) -> None:
    """mp4: recorded | nominal imagination | worst-case imagination, the first frame shared."""
    a = int(frames.starts[episode])
    n = int(res.lengths[i])
    L = int(frames.lengths[episode])
    real = frames_u8(frames.images[a + np.minimum(np.arange(n + 1), L - 1)]).to(res.latents.device)
    nom = model.decode(res.nominal_latents[i:i + 1, :n])[0, 0]
    worst = model.decode(res.latents[i:i + 1, :n])[0, 0]
    nom = torch.cat([real[:1], nom])
    worst = torch.cat([real[:1], worst])
    gap = torch.ones(n + 1, 3, real.shape[2], 1, device=real.device)
    strip = torch.cat([real, gap, nom, gap, worst], dim=3)
    u8 = to_uint8_frames(strip, scale)
    h, w = u8.shape[1] - u8.shape[1] % 2, u8.shape[2] - u8.shape[2] % 2
    write_mp4(path, u8[:, :h, :w], fps)


def score_plot(df: pd.DataFrame, path: Path, title: str) -> None:
    """Critic score per iteration (each episode thin, the mean thick) and the score histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    S = np.array([np.asarray(s, dtype=float) for s in df["scores"]])
    it = np.arange(S.shape[1])
    for row in S:
        ax[0].plot(it, row, color="0.7", lw=0.6)
    ax[0].plot(it, S.mean(0), color="C3", lw=2, label="mean")
    ax[0].axhline(0, color="k", lw=0.8, ls="--")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("critic score (> 0: failure)")
    ax[0].legend()
    bins = 30
    ax[1].hist(df["nominal_score"], bins=bins, alpha=0.6, label="nominal")
    ax[1].hist(df["best_score"], bins=bins, alpha=0.6, label="steered")
    ax[1].axvline(0, color="k", lw=0.8, ls="--")
    ax[1].set_xlabel("critic score")
    ax[1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


