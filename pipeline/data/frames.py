"""Whole LeRobot datasets as arrays, read through lerobot (for training the embedded models).

Reads the dataset's frames table (``LeRobotDataset.hf_dataset``) column by column instead
of item by item: 40k frames load in seconds instead of minutes.
"""

from __future__ import annotations

import io
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.data.lerobot_io import open_dataset


@dataclass
class Frames:
    """One dataset as arrays; frame ``i`` belongs to episode ``episode_index[i]``.

    ``images`` are ``uint8 (N, S, S, 3)`` (possibly area-downsampled to ``S``),
    ``state (N, Ds)``, ``action (N, Da)``, ``starts/lengths`` per episode (in frame rows).
    """

    images: np.ndarray
    state: np.ndarray
    action: np.ndarray
    episode_index: np.ndarray
    index: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    fps: int
    task: np.ndarray | None = None  # (N,) the task string of each frame

    @property
    def num_episodes(self) -> int:
        return int(len(self.starts))

    def episode(self, e: int) -> slice:
        return slice(int(self.starts[e]), int(self.starts[e] + self.lengths[e]))


def column(table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    arr = col.to_numpy(zero_copy_only=False)
    if arr.dtype == object:
        arr = np.stack(arr)
    return np.asarray(arr)


def downsample(images: np.ndarray, size: int) -> np.ndarray:
    """Area-average ``uint8 (N, S, S, 3)`` to ``size`` when S is a multiple of it."""
    S = images.shape[1]
    if S == size:
        return images
    if S % size:
        raise ValueError(f"cannot area-downsample {S}x{S} images to {size}x{size}; choose a divisor of {S}")
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    out = torch.nn.functional.avg_pool2d(x, S // size).round().clamp(0, 255).to(torch.uint8)
    return out.permute(0, 2, 3, 1).numpy()


def _video_images(ds, table, key: str, sel: np.ndarray, size: int | None) -> np.ndarray:
    """Decode a video camera's frames episode by episode with lerobot's own decoder (the
    frames ``LeRobotDataset`` items give: the episode's ``from_timestamp`` plus each frame's
    timestamp), uint8 ``(N, S, S, 3)``."""
    from lerobot.datasets.video_utils import decode_video_frames

    ep = column(table, "episode_index").astype(np.int64)[sel]
    ts = column(table, "timestamp").astype(np.float64)[sel]
    out = None
    backend = getattr(ds, "_video_backend", None)
    for e in np.unique(ep):
        at = np.flatnonzero(ep == e)
        meta = ds.meta.episodes[int(e)]
        path = Path(ds.root) / ds.meta.get_video_file_path(int(e), key)
        t0 = float(meta[f"videos/{key}/from_timestamp"])
        frames = decode_video_frames(path, [t0 + float(t) for t in ts[at]], ds.tolerance_s, backend,
                                     return_uint8=True)
        arr = frames.reshape(len(at), *frames.shape[-3:]).permute(0, 2, 3, 1).contiguous().numpy()
        arr = downsample(arr, size) if size else arr
        if out is None:
            out = np.zeros((len(sel), *arr.shape[1:]), np.uint8)
        out[at] = arr
    return out if out is not None else np.zeros((0, size or 1, size or 1, 3), np.uint8)


def read_images(hf, table, key: str, sel: np.ndarray, size: int | None, chunk: int, ds=None) -> np.ndarray:
    """Decode a camera: PNG bytes straight from the table, a video through lerobot's
    decoder, anything else through ``datasets``."""
    from PIL import Image

    if ds is not None and ds.meta.features.get(key, {}).get("dtype") == "video":
        return _video_images(ds, table, key, sel, size)
    col = table.column(key).combine_chunks()
    out = []
    if hasattr(col.type, "get_field_index") and col.type.get_field_index("bytes") >= 0:
        raw = col.field("bytes")
        for a in range(0, len(sel), chunk):
            part = []
            rows = sel[a:a + chunk]
            for r, b in zip(rows, raw.take(rows).to_pylist()):
                if b is None:  # stored by path: let datasets resolve and decode it
                    part.append(np.asarray(hf[int(r)][key].convert("RGB")))
                else:
                    part.append(np.asarray(Image.open(io.BytesIO(b)).convert("RGB")))
            part = np.stack(part)
            out.append(downsample(part, size) if size else part)
    else:  # video or other storage: decode through the dataset
        fmt = hf.select_columns([key]).with_format("numpy")
        for a in range(0, len(sel), chunk):
            part = np.asarray(fmt.select(sel[a:a + chunk])[key])
            out.append(downsample(part, size) if size else part)
    if not out:
        return np.zeros((0, size or 1, size or 1, 3), np.uint8)
    return np.concatenate(out)


def load_frames(
    root: Path | str,
    image_key: str = "observation.image",
    state_key: str = "observation.state",
    action_key: str = "action",
    size: int | None = None,
    rows: np.ndarray | None = None,
    chunk: int = 4096,
    images: bool = True,
) -> Frames:
    """Load a LeRobot dataset (all frames, or the frame ``rows`` given) into :class:`Frames`;
    ``images=False``: only the numeric columns (``images`` is then ``(N, 0, 0, 3)``)."""
    logging.disable(logging.ERROR)
    try:
        ds = open_dataset(root)
    finally:
        logging.disable(logging.NOTSET)
    hf = ds.hf_dataset
    table = hf.data.table if hasattr(hf.data, "table") else hf.data
    ep = column(table, "episode_index").astype(np.int64)
    idx = column(table, "index").astype(np.int64)
    state = column(table, state_key).astype(np.float32).reshape(len(ep), -1)
    action = column(table, action_key).astype(np.float32).reshape(len(ep), -1)
    sel = np.arange(len(ep)) if rows is None else np.asarray(rows, dtype=np.int64)
    pixels = read_images(hf, table, image_key, sel, size, chunk, ds) if images else np.zeros((len(sel), 0, 0, 3), np.uint8)
    ep, idx, state, action = ep[sel], idx[sel], state[sel], action[sel]
    task = None
    if "task_index" in table.column_names:
        names = {int(i): t for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])}
        task = np.array([names.get(int(i), "") for i in column(table, "task_index")[sel]], dtype=object)
    # episodes are contiguous runs of rows
    change = np.flatnonzero(np.diff(ep)) + 1
    starts = np.concatenate([[0], change]).astype(np.int64)
    lengths = np.diff(np.concatenate([starts, [len(ep)]])).astype(np.int64)
    return Frames(pixels, state, action, ep, idx, starts, lengths, int(ds.fps), task)
