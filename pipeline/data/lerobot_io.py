"""Writing and reading LeRobot v3.0 datasets with lerobot's own API."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")

log = logging.getLogger(__name__)


def dubins_features(image_size: int, image_key: str = "observation.image") -> dict:
    """LeRobot feature spec of the simulated datasets."""
    return {
        image_key: {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channel"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["px", "py", "theta"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["omega"]},
    }


def write_episodes(
    root: Path,
    repo_id: str,
    fps: int,
    features: dict,
    episodes: Iterable[dict[str, np.ndarray]],
    tasks: Sequence[str] | str,
    progress: str | None = None,
    total: int | None = None,
) -> int:
    """Write episodes with ``LeRobotDataset.create / add_frame / save_episode / finalize``.

    Each episode is a dict of per-frame arrays keyed by feature name, all with the same
    leading length T. ``tasks`` is one string for all episodes or one per episode.
    Returns the number of frames written. ``root`` must not exist yet.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    quiet_datasets()
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=fps, features=features, root=root, use_videos=False, video_backend=video_backend()
    )
    n_frames = 0
    try:
        for i, ep in enumerate(tqdm(episodes, desc=progress, total=total, disable=progress is None, leave=False)):
            task = tasks if isinstance(tasks, str) else tasks[i]
            T = len(next(iter(ep.values())))
            for t in range(T):
                ds.add_frame({k: v[t] for k, v in ep.items()} | {"task": task})
            ds.save_episode()
            n_frames += T
    finally:
        ds.finalize()
    return n_frames


def open_dataset(root: Path | str, repo_id: str | None = None, **kwargs):
    """Open a local LeRobot dataset offline. ``repo_id`` defaults to the folder name."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    kwargs.setdefault("video_backend", video_backend())
    quiet_datasets()
    return LeRobotDataset(repo_id or f"local/{root.name}", root=root, **kwargs)


_BACKEND: str | None = None


def video_backend() -> str:
    """``torchcodec`` when it loads, else ``pyav``, decided once and quietly.

    lerobot makes the same choice but logs torchcodec's whole loading error (several
    screens of FFmpeg tracebacks when no system FFmpeg is installed) on every open.
    """
    global _BACKEND
    if _BACKEND is None:
        import importlib

        try:
            importlib.import_module("torchcodec.decoders")
            _BACKEND = "torchcodec"
        except Exception:  # ImportError, OSError, RuntimeError: any failure to load
            _BACKEND = "pyav"
            log.debug("torchcodec cannot be loaded; decoding videos with pyav")
    return _BACKEND


def quiet_datasets() -> None:
    """No per-episode "Map" progress bars from ``datasets`` inside our own progress bar."""
    import datasets

    datasets.disable_progress_bars()
