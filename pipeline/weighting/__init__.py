"""Labels -> weights: per-episode labels, per-frame weights, and a LeRobot ``SampleWeighter``.

``<run_dir>/label/weights.parquet`` has one row per frame of the dataset: ``index`` (the
dataset's global frame index, LeRobot's ``index`` column), ``episode_index``, ``weight``:
the schema of LeRobot's static per-frame sample weights. :class:`EpisodeWeighter` serves
those weights to a LeRobot training loop (``compute_batch_weights(batch)`` looks up
``batch["index"]``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch
from lerobot.utils.sample_weighting import SampleWeighter

WEIGHTS = "weights.parquet"
LABELS = "labels.parquet"


def frame_weights(episodes: pd.DataFrame, labels: pd.DataFrame) -> pd.DataFrame:
    """Per-frame weights from the ingested episode table (dataset_from_index, dataset_to_index)
    and the per-episode labels (episode_index, weight)."""
    w = dict(zip(labels["episode_index"].astype(int), labels["weight"].astype(float)))
    missing = sorted(set(episodes["episode_index"].astype(int)) - set(w))
    if missing:
        raise ValueError(f"episodes {missing[:5]} have no label")
    idx, ep, wt = [], [], []
    for _, r in episodes.iterrows():
        a, b = int(r["dataset_from_index"]), int(r["dataset_to_index"])
        idx.append(np.arange(a, b, dtype=np.int64))
        ep.append(np.full(b - a, int(r["episode_index"]), dtype=np.int64))
        wt.append(np.full(b - a, w[int(r["episode_index"])], dtype=np.float64))
    return pd.DataFrame({"index": np.concatenate(idx), "episode_index": np.concatenate(ep),
                         "weight": np.concatenate(wt)})


def check_weights(weights: pd.Series | np.ndarray, where: str) -> None:
    """Raise ``ValueError`` with one line when weights cannot be used."""
    w = np.asarray(weights, dtype=np.float64)
    if w.size == 0:
        raise ValueError(f"{where}: no weights")
    if not np.isfinite(w).all():
        raise ValueError(f"{where}: weights must be finite numbers ({int((~np.isfinite(w)).sum())} are not)")
    if (w < 0).any():
        raise ValueError(f"{where}: weights must be >= 0 ({int((w < 0).sum())} are negative)")
    if not (w > 0).any():
        raise ValueError(f"{where}: every weight is 0, nothing would be trained on; give robust or risky demos a "
                         "weight > 0 (weighting.robust_weight / weighting.risky_weight)")


def load_weights(path: Path | str) -> pd.DataFrame:
    """Read and check a ``weights.parquet`` (a file or the ``label`` folder holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / WEIGHTS
    df = pd.read_parquet(p)
    for col in ("index", "episode_index", "weight"):
        if col not in df.columns:
            raise ValueError(f"{p} has no '{col}' column (expected index, episode_index, weight)")
    check_weights(df["weight"], str(p))
    if df["index"].duplicated().any():
        raise ValueError(f"{p}: frame index {int(df['index'][df['index'].duplicated()].iloc[0])} appears twice")
    return df


class EpisodeWeighter(SampleWeighter):
    """LeRobot ``SampleWeighter`` serving the static per-frame weights of ``weights.parquet``.

    >>> w = EpisodeWeighter.from_file("outputs/default/label/weights.parquet")
    >>> weights, stats = w.compute_batch_weights(batch)  # batch["index"]: global frame indices
    """

    def __init__(self, weights: pd.DataFrame, device: torch.device | str = "cpu"):
        check_weights(weights["weight"], "weights")
        idx = weights["index"].to_numpy(np.int64)
        self.offset = int(idx.min())
        table = np.full(int(idx.max()) - self.offset + 1, np.nan, dtype=np.float32)
        table[idx - self.offset] = weights["weight"].to_numpy(np.float32)
        self.device = torch.device(device)
        self.table = torch.from_numpy(table).to(self.device)
        w = weights["weight"].to_numpy(np.float64)
        self._stats = {"frames": int(len(w)), "mean_weight": float(w.mean()),
                       "episodes": int(weights["episode_index"].nunique()),
                       "zero_weight_frames": int((w == 0).sum())}

    @classmethod
    def from_file(cls, path: Path | str, device: torch.device | str = "cpu") -> "EpisodeWeighter":
        return cls(load_weights(path), device)

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        if "index" not in batch:
            raise KeyError("EpisodeWeighter needs batch['index'] (the dataset's global frame index)")
        i = torch.as_tensor(batch["index"], device=self.device).long().reshape(-1) - self.offset
        if (i < 0).any() or (i >= len(self.table)).any():
            raise KeyError("batch['index'] holds frames outside the weights file")
        w = self.table[i]
        if torch.isnan(w).any():
            raise KeyError("batch['index'] holds frames the weights file does not cover")
        return w, {"mean_weight": float(w.mean()), "type": "episode_labels"}

    def get_stats(self) -> dict:
        return dict(self._stats)
