"""Fine-tuning batches read from the LeRobot dataset as they are needed (``policy.loader=lerobot``).

``policy.loader=memory`` (the default) reads every frame once when the stage starts and
gathers batches in the training process: fastest for datasets that fit in memory. With
``policy.loader=lerobot`` only the numeric columns (state, action, task) are held; the
camera frames of each sampled row are read through lerobot's own ``LeRobotDataset``
item access (images or videos, decoded the way ``lerobot-train`` decodes them) by
``policy.num_workers`` DataLoader worker processes, which prefetch the next batches
while the model trains. The batches are the ones the memory loader would give: the
same rows (the weighted sampler's stream), the same values.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np
import torch


def downsample_chw(img: torch.Tensor, size: int) -> torch.Tensor:
    """A ``(3, S, S)`` frame in [0, 1] area-averaged to ``size`` exactly as
    :func:`pipeline.data.frames.downsample` does to uint8 frames (so both loaders agree)."""
    S = img.shape[-1]
    u8 = (img * 255.0).round()
    if S != size:
        if S % size:
            raise ValueError(f"cannot area-downsample {S}x{S} images to {size}x{size}; choose a divisor of {S}")
        u8 = torch.nn.functional.avg_pool2d(u8[None], S // size)[0].round().clamp(0, 255)
    return u8 / 255.0


class LeRobotRows(torch.utils.data.Dataset):
    """Row ``r`` of a LeRobot dataset as one sample of a fine-tuning batch.

    Args:
        root: the dataset (opened once per worker process).
        cameras: camera keys to read (float ``(3, H, W)`` in [0, 1], as lerobot returns them).
        state, action: the numeric columns, ``(N, Ds)`` / ``(N, Da)`` tensors (in memory).
        rows, pad: ``(N, chunk)``: each row's action-chunk rows and padding flags.
        task: ``(N,)`` task strings, or None.
        size: area-downsample square frames to this size (the embedded policy), or None.
    """

    def __init__(self, root, cameras: list[str], state: torch.Tensor, action: torch.Tensor, rows: np.ndarray,
                 pad: np.ndarray, task: np.ndarray | None = None, size: int | None = None):
        self.root, self.cameras, self.size = str(root), list(cameras), size
        self.state, self.action, self.rows, self.pad, self.task = state, action, rows, pad, task
        self._ds = None

    def __len__(self) -> int:
        return len(self.state)

    def _dataset(self):
        if self._ds is None:
            from pipeline.data.lerobot_io import open_dataset

            self._ds = open_dataset(self.root)
        return self._ds

    def __getitem__(self, r: int) -> dict:
        r = int(r)
        item = self._dataset()[r]
        out = {}
        for k in self.cameras:
            img = item[k].float()
            out[k] = downsample_chw(img, self.size) if self.size else img
        out["observation.state"] = self.state[r]
        out["action"] = self.action[self.rows[r]]
        out["action_is_pad"] = torch.from_numpy(self.pad[r])
        if self.task is not None:
            out["task"] = str(self.task[r])
        return out


def collate(samples: list[dict]) -> dict:
    out = {}
    for k in samples[0]:
        v = [s[k] for s in samples]
        out[k] = torch.stack(v) if torch.is_tensor(v[0]) else v
    return out


class _Lists(torch.utils.data.Sampler):
    """The row lists of the batches, in order (a DataLoader ``batch_sampler``)."""

    def __init__(self, lists: Iterable[np.ndarray], n: int):
        self.lists, self.n = lists, n

    def __iter__(self):
        for rows in self.lists:
            yield [int(r) for r in rows]

    def __len__(self) -> int:
        return self.n


def prefetch(dataset: LeRobotRows, lists: Iterable[np.ndarray], n: int, workers: int) -> Iterator[dict]:
    """Raw batches of the row lists ``lists`` (``n`` of them), read by ``workers`` processes
    ahead of the training loop (0: in this process)."""
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=_Lists(lists, n), num_workers=workers,
                                         collate_fn=collate, prefetch_factor=4 if workers else None)
    return iter(loader)
