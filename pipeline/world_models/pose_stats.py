"""Ctrl-World's pose normalisation: one function for training, rollout, steering and the GPU bench.

The released Ctrl-World maps each dimension of the 7-dim pose (xyz, euler xyz, gripper) as
``2 (x - q01) / (q99 - q01 + 1e-8) - 1``, clipped to [-1, 1] (its ``normalize_bound``), with
``q01`` / ``q99`` the 1st / 99th percentiles of the poses. Which percentiles
(``world_model.pose_stats``):

- ``droid``: DROID's, the statistics the released checkpoint was trained with (shipped as
  ``data/droid_pose_stats.json``, the numbers of the release's ``dataset_meta_info/droid/stat.json``);
- ``dataset``: the ingested dataset's own, for a model fine-tuned on it.

A pose outside ``[q01, q99]`` is clipped to the edge: with DROID's statistics roll spans
``[-3.137, 3.137]``, so the dataset's own percentiles would move every normalised pose the
released weights see.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import torch

EPS = 1e-8
DROID_STATS_FILE = Path(__file__).with_name("data") / "droid_pose_stats.json"


@dataclass(frozen=True)
class PoseStats:
    """Per-dimension 1st / 99th percentiles and where they come from."""

    name: str
    q01: tuple[float, ...]
    q99: tuple[float, ...]
    source: str

    def __post_init__(self) -> None:
        if len(self.q01) != len(self.q99):
            raise ValueError(f"pose statistics '{self.name}': {len(self.q01)} q01 values but {len(self.q99)} q99")

    @property
    def dim(self) -> int:
        return len(self.q01)


def normalize_poses(poses: torch.Tensor, q01: torch.Tensor, q99: torch.Tensor) -> torch.Tensor:
    """Raw poses ``(..., A)`` -> ``(..., A)`` in [-1, 1] (float32), as the release maps them."""
    q01, q99 = q01.to(poses.device, torch.float32), q99.to(poses.device, torch.float32)
    return (2 * (poses.float() - q01) / (q99 - q01 + EPS) - 1).clamp(-1, 1)


@functools.cache
def droid_pose_stats() -> PoseStats:
    d = json.loads(DROID_STATS_FILE.read_text())
    src = d["source"]
    return PoseStats("droid", tuple(float(v) for v in d["q01"]), tuple(float(v) for v in d["q99"]),
                     f"{src['repo']}@{src['commit'][:7]}:{src['path']}")


def dataset_pose_stats(poses) -> PoseStats:
    """The 1st / 99th percentiles of a dataset's poses ``(N, A)`` (``pipeline.data.views.read_poses``)."""
    import numpy as np

    poses = np.asarray(poses, dtype=np.float64)
    lo, hi = np.percentile(poses, 1.0, axis=0), np.percentile(poses, 99.0, axis=0)
    return PoseStats("dataset", tuple(float(v) for v in lo), tuple(float(v) for v in hi), "the ingested dataset")


#: ``world_model.pose_stats`` -> statistics, given the dataset's poses ``(N, A)``
POSE_STATS = {"droid": lambda poses: droid_pose_stats(), "dataset": dataset_pose_stats}
