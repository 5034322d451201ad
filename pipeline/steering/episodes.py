"""Steering whole LeRobot episodes: where they come from (:func:`episode_source`), batches from
frames, result rows, videos and plots."""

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


class FrameEpisodes:
    """The episodes of a one-camera dataset, every frame read once through lerobot at the
    model's size (the embedded world model)."""

    def __init__(self, model, root, card, seed: int, fps: int):
        from pipeline.data.frames import load_frames

        self.model, self.seed, self.fps = model, int(seed), int(fps)
        self.frames = load_frames(root, image_key=next(iter(card.cameras)), state_key=card.state_keys[0],
                                  action_key=card.action_keys[0], size=model.spec.image_size)
        self.ids = self.frames.episode_index[self.frames.starts]  # the dataset's episode_index, in order
        self.num_episodes = self.frames.num_episodes

    def batch(self, eps: list[int]) -> Batch:
        return make_batch(self.model, self.frames, eps, self.seed, self.ids)

    def write_video(self, path: Path, e: int, res: SteerResult, i: int) -> None:
        write_side_by_side(path, self.model, self.frames, e, res, i, fps=self.fps)


def episode_source(model, info: dict, card, episodes: pd.DataFrame, seed: int):
    """The episodes to steer, as the world model takes them: a multi-view model (Ctrl-World)
    reads its cameras a chunk of episodes at a time (:class:`MultiViewEpisodes`, at the card's
    ``world_model_fps``), a one-view model the whole dataset once (:class:`FrameEpisodes`).
    Both give ``ids``, ``num_episodes``, ``batch(eps)`` and ``write_video(path, e, res, i)``."""
    fps = int(info.get("fps") or 20)
    if getattr(model, "views", 1) > 1:
        from pipeline.steering.multiview import MultiViewEpisodes

        return MultiViewEpisodes(model, info["root"], card, episodes, seed, fps=int(card.world_model_fps or fps))
    return FrameEpisodes(model, info["root"], card, seed, fps)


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


def steer_chunk(source, steerer, sampler, eps: list[int], threshold: float, tasks: dict, method: str,
                n_videos: int, video_dir: Path) -> pd.DataFrame:
    """Steer the episodes ``eps`` (positions in ``source``): one row per episode, the imagined
    failure probability from ``sampler`` (when given), and the side-by-side video of the first
    ``n_videos`` episodes into ``video_dir``."""
    batch = source.batch(eps)
    res = steerer(batch)
    rows = result_rows(res, threshold)
    fail_prob = nominal_fail_probability(sampler, batch, threshold) if sampler is not None else None
    for i, (e, row) in enumerate(zip(eps, rows)):
        eid = int(source.ids[e])
        row.update(episode_index=eid, task=tasks.get(eid, ""), length=int(res.lengths[i]), method=method,
                   video=None, nominal_fail_prob=None if fail_prob is None else float(fail_prob[i]))
        if e < n_videos:
            name = f"episode_{eid:06d}.mp4"
            source.write_video(video_dir / name, e, res, i)
            row["video"] = f"videos/{name}"
    return pd.DataFrame(rows)

#: the columns of ``steer/episodes.parquet``, in order: episode_index, task, length (imagined
#: frames), method, seed, windows, nominal_score, best_score, scores (critic score per iteration),
#: nominal_fails / steered_fails (score above the critic's threshold), the typicality of the
#: returned noise (norm_logprob: minimum over windows of the chi-square log-density of
#: ||eps||^2; norm, isotropy, spectral: mean |C_norm|, |C_iso|, |C_spec|), skipped_iterations
#: (steps skipped because the critic gradient or the noise held a NaN/inf: the noise stays, the
#: run goes on), wall_time_s, video, chunk, nominal_fail_prob (the failing share of
#: ``steering.fail_prob_samples`` nominal imaginations; simulator's dataset only)
EPISODE_COLUMNS = ["episode_index", "task", "length", "method", "seed", "windows", "nominal_score", "best_score",
                   "scores", "nominal_fails", "steered_fails", "norm_logprob", "norm", "isotropy", "spectral",
                   "skipped_iterations", "wall_time_s", "video", "chunk", "nominal_fail_prob"]


def episodes_table(merged: pd.DataFrame) -> pd.DataFrame:
    """The merged chunks as ``steer/episodes.parquet``: one row per episode, in episode order,
    each with its share of its chunk's wall time."""
    df = merged.copy()
    df["wall_time_s"] = df["chunk_wall_time_s"] / df.groupby("chunk")["chunk"].transform("size")
    df = df.drop(columns=["chunk_wall_time_s"]).sort_values("episode_index").reset_index(drop=True)
    return df[EPISODE_COLUMNS]


def steer_summary(df: pd.DataFrame, st, threshold: float, fail_prob_samples: int, generations: int,
                  processes: int, wall_time_s: float) -> dict:
    """``steer/summary.json``: fail fractions, mean scores and typicality over the episodes."""
    return {
        "episodes": len(df),
        "method": st.method,
        "preset": st.name,
        "threshold": threshold,
        "nominal_fail_fraction": float(df["nominal_fails"].mean()),
        "fail_prob_samples": fail_prob_samples,
        "steered_fail_fraction": float(df["steered_fails"].mean()),
        "mean_nominal_score": float(df["nominal_score"].mean()),
        "mean_best_score": float(df["best_score"].mean()),
        "mean_norm_logprob": float(df["norm_logprob"].mean()),
        "skipped_iterations": int(df["skipped_iterations"].sum()),  # NaN/inf gradient or noise: step skipped
        "generations_per_window": int(generations),
        "processes": int(processes),
        "wall_time_s": round(wall_time_s, 2),
    }
