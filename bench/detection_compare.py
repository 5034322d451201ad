"""Compare detection methods that ran in separate ``stage=detect`` runs on the same pairs.

    python bench/detection_compare.py --predictions R1/detect/predictions.parquet R2/detect/predictions.parquet
        [--json OUT.json]

Concatenates the runs' ``predictions.parquet`` (a method found in two runs is an error) and
prints, per method, TPR and TNR, and the rare-failure comparison of ``stage=detect``
(:func:`pipeline.detection.rare_positives`: the share of positives with ``0 < p <= 0.05`` each
method flags, and its paired difference from best-of-N with a 95% interval).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", nargs="+", type=Path, required=True)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import pandas as pd

    from pipeline.detection import rare_positives

    frames = [pd.read_parquet(p) for p in args.predictions]
    seen: dict[str, Path] = {}
    for path, df in zip(args.predictions, frames):
        for m in df["method"].unique():
            if m in seen:
                raise SystemExit(f"method {m!r} is in both {seen[m]} and {path}; keep it in one run")
            seen[m] = path
    pred = pd.concat(frames, ignore_index=True)
    pairs = [set(df["pair"]) for df in frames]
    if any(p != pairs[0] for p in pairs[1:]):
        raise SystemExit("the runs classified different pairs; run them with the same detect.pairs")
    out = {"predictions": [str(p) for p in args.predictions], "methods": {}}
    for m, g in pred.groupby("method", sort=False):
        pos = g["label"].astype(bool)
        out["methods"][m] = {"tpr": float(g.loc[pos, "steered_fails"].mean()),
                             "tnr": float(1 - g.loc[~pos, "steered_fails"].mean())}
    out["rare_positives"] = rare_positives(pred)
    for m, r in out["methods"].items():
        rare = out["rare_positives"]["methods"][m]
        extra = "" if "diff" not in rare else (f", minus best_of_n {rare['diff']:+.2f} "
                                              f"({rare['ci95'][0]:+.2f} to {rare['ci95'][1]:+.2f})")
        print(f"{m:<24} TPR {r['tpr']:.2f}  TNR {r['tnr']:.2f}  rare positives flagged {rare['tpr']:.2f}{extra}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
