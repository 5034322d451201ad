"""Compare detection methods that ran in separate ``stage=detect`` runs on the same pairs.

    python bench/detection_compare.py --predictions R1/detect/predictions.parquet R2/detect/predictions.parquet
        [--first-pairs N] [--json OUT.json]

Concatenates the runs' ``predictions.parquet`` (a method found in two runs is an error) and
prints, per method, TPR and TNR with Wilson 95% intervals
(:func:`pipeline.evaluation.wilson_interval`), the paired difference of its TPR from best-of-N's
on the same positives (``all_positives``), and the rare-failure comparison of ``stage=detect``
(:func:`pipeline.detection.rare_positives`: the share of positives with ``0 < p <= 0.05`` each
method flags, and its paired difference from best-of-N with a 95% interval).
``--first-pairs N`` keeps pairs 0 to N-1 (what ``stage=detect`` with ``detect.pairs=N``
classifies), to compare a larger run with a smaller one on the same pairs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", nargs="+", type=Path, required=True)
    ap.add_argument("--first-pairs", type=int, default=None, help="keep pairs 0 .. N-1 of every run")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import pandas as pd

    from pipeline.detection import rare_positives
    from pipeline.evaluation import wilson_interval

    frames = [pd.read_parquet(p) for p in args.predictions]
    if args.first_pairs is not None:
        frames = [df[df["pair"] < args.first_pairs] for df in frames]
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
    out = {"predictions": [str(p) for p in args.predictions], "first_pairs": args.first_pairs, "methods": {}}
    for m, g in pred.groupby("method", sort=False):
        pos = g["label"].astype(bool)
        found, clear = int(g.loc[pos, "steered_fails"].sum()), int((~g.loc[~pos, "steered_fails"].astype(bool)).sum())
        out["methods"][m] = {"tpr": found / int(pos.sum()), "tnr": clear / int((~pos).sum()),
                             "tpr_ci95": list(wilson_interval(found, int(pos.sum()))),
                             "tnr_ci95": list(wilson_interval(clear, int((~pos).sum())))}
    out["all_positives"] = rare_positives(pred[pred["label"].astype(bool)], max_p=1.0)
    out["rare_positives"] = rare_positives(pred)
    for m, r in out["methods"].items():
        print(f"{m:<24} TPR {r['tpr']:.2f} ({_span(r['tpr_ci95'])})  TNR {r['tnr']:.2f} ({_span(r['tnr_ci95'])})"
              f"{_minus(out['all_positives']['methods'][m], 'TPR')}")
        rare = out["rare_positives"]["methods"][m]
        print(f"{'':<24} rare positives flagged {rare['tpr']:.2f}{_minus(rare, 'rare')}")
    write_json(args.json, out)


def _span(ci: list[float], sign: str = "") -> str:
    return f"{ci[0]:{sign}.2f} to {ci[1]:{sign}.2f}"


def _minus(row: dict, what: str) -> str:
    return "" if "diff" not in row else f", {what} minus best_of_n {row['diff']:+.2f} ({_span(row['ci95'], '+')})"


if __name__ == "__main__":
    main()
