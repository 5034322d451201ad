"""How far apart the labels of two runs of the same command are (issue: two machines gave 28
and 29 risky demos). Compares ``steer/episodes.parquet`` and ``label/labels.parquet`` of run
directories that differ only in where or how they ran (thread count, machine):

    OMP_NUM_THREADS=1 pipeline run stage=label run_dir=A ...
    OMP_NUM_THREADS=2 pipeline run stage=label run_dir=B ...
    python bench/label_spread.py --run-dirs A B --json spread.json

Writes, per pair of runs: the largest and median absolute difference of the nominal and
steered scores, how many verdicts differ, and for each differing demo its two scores and the
threshold; and, per run, the risky count and the demos whose steered score lies within the
largest difference of the threshold (the verdicts float rounding can flip).
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import pandas as pd


def load(run_dir: Path) -> pd.DataFrame:
    steer = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    labels = pd.read_parquet(run_dir / "label" / "labels.parquet")
    return labels.merge(steer[["episode_index", "scores"]], on="episode_index").set_index("episode_index")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-dirs", nargs="+", type=Path, required=True)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    runs = {str(d): load(d) for d in args.run_dirs}
    threshold = json.loads((args.run_dirs[0] / "label" / "summary.json").read_text())["threshold"]
    out: dict = {"threshold": threshold, "runs": {}, "pairs": []}
    biggest = 0.0
    for (a, da), (b, db) in itertools.combinations(runs.items(), 2):
        d_nom = (da["nominal_score"] - db["nominal_score"]).abs()
        d_st = (da["steered_score"] - db["steered_score"]).abs()
        flips = da.index[da["risky"] != db["risky"]]
        any_diff = [bool(np.any(np.asarray(x) != np.asarray(y))) for x, y in zip(da["scores"], db["scores"])]
        biggest = max(biggest, float(d_st.max()))
        out["pairs"].append({
            "runs": [a, b], "nominal_max_abs_diff": float(d_nom.max()), "nominal_median_abs_diff": float(d_nom.median()),
            "steered_max_abs_diff": float(d_st.max()), "steered_median_abs_diff": float(d_st.median()),
            "demos_with_any_score_difference": int(sum(any_diff)), "verdicts_differ": int(len(flips)),
            "flipped": [{"episode_index": int(e), "steered_score": [float(da.loc[e, "steered_score"]),
                                                                     float(db.loc[e, "steered_score"])]}
                        for e in flips]})
    for r, d in runs.items():
        near = d.index[(d["steered_score"] - threshold).abs() <= max(biggest, 1e-12)]
        out["runs"][r] = {"risky": int(d["risky"].sum()), "demos": int(len(d)),
                          "within_max_diff_of_threshold": [int(e) for e in near]}
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
