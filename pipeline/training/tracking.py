"""Experiment tracking with wandb: offline by default, run files under the run directory.

``log.wandb=offline`` (default) writes ``<run_dir>/wandb/offline-run-*``; sync them later
with ``wandb sync <run_dir>/wandb/offline-run-*``. ``log.wandb=online`` streams to the
wandb server, ``log.wandb=disabled`` turns tracking off.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any


class Tracker:
    def __init__(self, log_cfg, run_dir: Path, stage: str, config: dict[str, Any], tags: list[str] | None = None):
        """``config``: the run's settings for wandb; dataclass values (config sections) are expanded.
        ``tags`` are added to ``log.tags`` (fine-tuning tags its run with the weighting)."""
        from dataclasses import asdict, is_dataclass

        config = {k: asdict(v) if is_dataclass(v) else v for k, v in config.items()}
        self.run = None
        mode = log_cfg.wandb
        if mode == "disabled":
            return
        os.environ.setdefault("WANDB_SILENT", "true")
        import wandb

        logging.getLogger("wandb").setLevel(logging.ERROR)
        folder = Path(run_dir)
        folder.mkdir(parents=True, exist_ok=True)
        self.run = wandb.init(
            project=log_cfg.project,
            entity=log_cfg.entity,
            group=log_cfg.group or folder.name,
            job_type=stage,
            name=f"{log_cfg.name or folder.name}/{stage}",
            tags=list(dict.fromkeys([*log_cfg.tags, *(tags or [])])) or None,
            dir=str(folder),
            mode=mode,
            config=config,
            reinit="create_new",
            settings=wandb.Settings(console="off", silent=True, x_disable_stats=True),
        )

    def log(self, metrics: dict[str, float], step: int | None = None) -> None:
        if self.run is not None:
            self.run.log(metrics, step=step)

    def table(self, name: str, frame) -> None:
        """Log a pandas DataFrame as a wandb Table (e.g. the labels, one row per episode)."""
        if self.run is not None:
            import wandb

            self.run.log({name: wandb.Table(dataframe=frame.reset_index(drop=True))})

    def summary(self, metrics: dict[str, Any]) -> None:
        if self.run is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float, str, bool)):
                    self.run.summary[k] = v

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None

    @property
    def files_dir(self) -> str | None:
        return None if self.run is None else str(Path(self.run.dir).parent)
