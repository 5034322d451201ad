"""LeRobot datasets: data cards, ingestion, frames and views."""

from __future__ import annotations


def is_simulated_dataset(cfg) -> bool:
    """Whether the run's dataset is the embedded simulator's demos (``stage=simulate`` writes
    them into the run directory): neither ``dataset.root`` nor ``dataset.repo_id`` is set.
    Only then does the simulator's ground truth describe the dataset's episodes; a
    ``dataset.repo_id`` alone is a user dataset (downloaded by ``stage=ingest``)."""
    return cfg.dataset.root is None and cfg.dataset.repo_id is None
