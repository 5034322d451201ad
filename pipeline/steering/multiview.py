"""Steering multi-camera episodes with Ctrl-World: batches and side-by-side videos.

An episode of ``n`` frames at the world model's rate (three views resized to the model's
size, the 7-dim pose of each frame) becomes a :class:`~pipeline.steering.steerer.Batch`
whose first latents are the Ctrl-World history of its first frame and whose actions are the
poses of frames ``1 .. n-1`` (action t moves the arm to the pose of frame t + 1, so frame t
of the imagination is frame t + 1 of the record).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from pipeline.data.views import EpisodeViews, load_episode_views
from pipeline.steering.episodes import episode_seed
from pipeline.steering.steerer import Batch, SteerResult
from pipeline.video import to_uint8_frames, write_mp4
from pipeline.world_models.ctrl_world import resize_views


class MultiViewEpisodes:
    def __init__(self, model, root, card, episodes: pd.DataFrame, seed: int, fps: int = 5):
        self.model, self.root, self.card, self.seed, self.fps = model, root, card, int(seed), int(fps)
        self.episodes = episodes.sort_values("episode_index").reset_index(drop=True)
        self.ids = self.episodes["episode_index"].to_numpy(np.int64)
        self._cache: dict[int, EpisodeViews] = {}

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def load(self, eps: list[int]) -> list[EpisodeViews]:
        need = [e for e in eps if e not in self._cache]
        if need:  # keep only this request's episodes (a chunk at a time); a request within it reads nothing
            self._cache = {e: self._cache[e] for e in eps if e in self._cache}
            rows = self.episodes.iloc[need]
            got = load_episode_views(self.root, list(self.card.cameras), list(self.card.action_keys),
                                     list(zip(rows["episode_index"], rows["dataset_from_index"],
                                              rows["dataset_to_index"])), self.card.subsample)
            self._cache.update(dict(zip(need, got)))
        return [self._cache[e] for e in eps]

    def video(self, ev: EpisodeViews, device) -> torch.Tensor:
        """``(V, n, 3, H, W)`` in [0, 1] at the model's size."""
        x = torch.from_numpy(np.ascontiguousarray(ev.video)).to(device).permute(1, 0, 4, 2, 3).float() / 255.0
        return resize_views(x, self.model.spec.height, self.model.spec.width)

    @torch.no_grad()
    def batch(self, eps: list[int]) -> Batch:
        m = self.model
        dev = next(m.parameters()).device
        items = self.load(eps)
        n = np.array([max(len(ev.poses) - 1, 1) for ev in items])
        T = int(n.max())
        first = torch.stack([self.video(ev, dev)[:, 0] for ev in items])[:, :, None]  # (B, V, 1, 3, H, W)
        z0 = m.encode(first)[:, 0]
        pose0 = torch.stack([torch.from_numpy(ev.poses[0]) for ev in items]).to(dev)
        acts = torch.stack([torch.from_numpy(ev.poses[1 + np.minimum(np.arange(T), k - 1)])
                            for ev, k in zip(items, n)]).to(dev).float()
        seeds = [episode_seed(self.seed, self.ids[e]) for e in eps]
        return Batch(m.first_history(z0, pose0), acts, torch.from_numpy(n).to(dev), seeds)

    @torch.no_grad()
    def write_video(self, path: Path, e: int, res: SteerResult, i: int) -> None:
        self.write_side_by_side(path, e, res, i, fps=self.fps)

    def write_side_by_side(self, path: Path, e: int, res: SteerResult, i: int, fps: int) -> None:
        """mp4: recorded | nominal | worst case, the views stacked vertically, the first frame shared."""
        ev = self.load([e])[0]
        n = int(res.lengths[i])
        dev = res.latents.device
        real = self.video(ev, dev)[:, :n + 1]
        real = torch.cat([real, real[:, -1:].expand(-1, n + 1 - real.shape[1], -1, -1, -1)], dim=1)
        nom = torch.cat([real[:, :1], self.model.decode(res.nominal_latents[i:i + 1, :n])[0]], dim=1)
        worst = torch.cat([real[:, :1], self.model.decode(res.latents[i:i + 1, :n])[0]], dim=1)

        def tall(v):  # (V, T, 3, H, W) -> (T, 3, V H, W)
            return torch.cat(list(v.unbind(0)), dim=2)

        gap = torch.ones(n + 1, 3, tall(real).shape[2], 2, device=dev)
        strip = torch.cat([tall(real), gap, tall(nom), gap, tall(worst)], dim=3)
        u8 = to_uint8_frames(strip, 1)
        h, w = u8.shape[1] - u8.shape[1] % 2, u8.shape[2] - u8.shape[2] % 2
        write_mp4(path, u8[:, :h, :w], fps)
