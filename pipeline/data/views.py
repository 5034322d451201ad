"""Multi-camera episodes at the world model's frame rate, read through lerobot (Ctrl-World).

A DROID-style data card names three cameras and the pose keys
(``observation.state.cartesian_position`` + ``observation.state.gripper_position``: the
7-dim absolute end-effector pose Ctrl-World is conditioned on); the dataset's 15 Hz is
subsampled every ``card.subsample``-th frame (5 Hz). Episodes are read a few at a time
(a whole DROID-scale dataset of three video cameras does not fit in memory).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.data.frames import column, read_images
from pipeline.data.lerobot_io import open_dataset


@dataclass
class EpisodeViews:
    """One episode: ``video uint8 (n, V, H, W, 3)`` and ``poses (n, A)`` at the world model's rate."""

    episode_index: int
    video: np.ndarray
    poses: np.ndarray


def _open(root):
    logging.disable(logging.ERROR)
    try:
        return open_dataset(root)
    finally:
        logging.disable(logging.NOTSET)


def _table(ds):
    hf = ds.hf_dataset
    return hf, (hf.data.table if hasattr(hf.data, "table") else hf.data)


def read_poses(root, keys: list[str]) -> np.ndarray:
    """Every frame's pose: the card's keys concatenated, ``(N, A)`` float32 (no images read)."""
    _, table = _table(_open(root))
    cols = [column(table, k).astype(np.float32).reshape(table.num_rows, -1) for k in keys]
    return np.concatenate(cols, axis=1)


def iter_episode_views(root, cameras: list[str], pose_keys: list[str], ranges, subsample: int = 1):
    """Episodes given as ``(episode_index, dataset_from_index, dataset_to_index)``, one
    :class:`EpisodeViews` at a time (the dataset opened once): every ``subsample``-th frame of
    each camera (in ``cameras`` order) and its pose."""
    ds = _open(root)
    hf, table = _table(ds)
    index = column(table, "index").astype(np.int64)
    row_of = {int(i): r for r, i in enumerate(index)}
    poses_all = np.concatenate([column(table, k).astype(np.float32).reshape(table.num_rows, -1)
                                for k in pose_keys], axis=1)
    for ep, a, b in ranges:
        sel = np.array([row_of[int(i)] for i in range(int(a), int(b), max(1, int(subsample)))], dtype=np.int64)
        views = [read_images(hf, table, cam, sel, None, 4096, ds) for cam in cameras]
        sizes = {v.shape[1:3] for v in views}
        if len(sizes) != 1:
            raise ValueError(f"episode {ep}: the cameras have different image sizes {sorted(sizes)}")
        yield EpisodeViews(int(ep), np.stack(views, axis=1), poses_all[sel])


def load_episode_views(root, cameras: list[str], pose_keys: list[str], ranges: list[tuple[int, int, int]],
                       subsample: int = 1) -> list[EpisodeViews]:
    """:func:`iter_episode_views` as a list (a few episodes: they are all in memory)."""
    return list(iter_episode_views(root, cameras, pose_keys, ranges, subsample))
