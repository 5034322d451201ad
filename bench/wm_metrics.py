"""Recompute a trained run's world-model metrics with the current instrument.

    python bench/wm_metrics.py --run-dir R [--json OUT.json] [--seed 0] [--coverage-pairs N] [--coverage-samples N] [--detection-pairs N]

``stage=train_world_model`` writes these figures once, when it trains; this script measures a
saved ``R/train_world_model/model.pt`` again with today's code (for instance a run trained
before the metrics read frames by analysis-by-synthesis, ``pipeline.sim.fit``), on the same
held-out ``wm_train`` episodes and ``detection_eval`` pairs and with the stage's default sizes:
position errors, heading coverage and position spread (corrected and raw Euler), and the
imagined failure probability against the Monte Carlo one; and the autoencoder link alone
(``ae_*``: encode-decode round trips read by the same instrument). ``seconds_<part>`` is each
part's time (``--coverage-samples 32 --detection-pairs 50`` are ``profile=default``'s sizes).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from common import write_json


@torch.no_grad()
def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--coverage-pairs", type=int, default=None, help="default: WorldModelEvalConfig's")
    ap.add_argument("--coverage-samples", type=int, default=None, help="default: WorldModelEvalConfig's")
    ap.add_argument("--detection-pairs", type=int, default=None, help="default: WorldModelEvalConfig's")
    args = ap.parse_args()
    import pandas as pd

    from pipeline.config import SimConfig, WorldModelEvalConfig
    from pipeline.data.frames import load_frames
    from pipeline.world_models import load_world_model
    from pipeline.world_models import metrics as M
    from pipeline.world_models.train_tiny import split_episodes

    t0 = time.perf_counter()
    R = Path(args.run_dir)
    model = load_world_model(R / "train_world_model")
    sim, ev = SimConfig(), WorldModelEvalConfig()
    if args.coverage_pairs is not None:
        ev.coverage_pairs = args.coverage_pairs
    if args.coverage_samples is not None:
        ev.coverage_samples = args.coverage_samples
    if args.detection_pairs is not None:
        ev.detection_pairs = args.detection_pairs
    frames = load_frames(R / "simulate" / "wm_train", size=model.spec.image_size)
    _, held = split_episodes(frames.num_episodes, 0.05, args.seed)
    frames = M.inside_frames(frames, sim.bound)  # (as the stage)
    det = load_frames(R / "simulate" / "detection_eval", size=model.spec.image_size)
    gt = pd.read_parquet(R / "simulate" / "ground_truth" / "detection.parquet").sort_values("episode_index")
    out: dict = {"run_dir": str(R), "coverage_pairs": ev.coverage_pairs, "coverage_samples": ev.coverage_samples, "detection_pairs": ev.detection_pairs}
    seconds: dict = {}
    out.update(M.measure(model, frames, held, det, gt["p_fail"].to_numpy(), sim, ev, args.seed, seconds=seconds))
    out.update(seconds)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    for k, v in out.items():
        print(f"{k:<40}{v}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
