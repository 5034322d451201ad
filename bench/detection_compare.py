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

``negatives_by_approach``: on the pairs that cannot fail (label false), the share each method flags
per bin of the true closest approach to the disc, ``sqrt(min_margin + r^2) - r`` in m (``min_margin``:
the lowest safety margin any of the ground truth's Monte Carlo rollouts reached; ``r``: the disc's
radius). A method whose false alarms sit at small approaches is pushed past the true support by a
few centimetres; one whose false alarms sit far from the disc misreads.
"""

from __future__ import annotations

import argparse
import itertools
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
    if "min_margin" in pred.columns:
        out["negatives_by_approach"] = negatives_by_approach(pred)
    for m, r in out["methods"].items():
        print(f"{m:<24} TPR {r['tpr']:.2f} ({_span(r['tpr_ci95'])})  TNR {r['tnr']:.2f} ({_span(r['tnr_ci95'])})"
              f"{_minus(out['all_positives']['methods'][m], 'TPR')}")
        rare = out["rare_positives"]["methods"][m]
        print(f"{'':<24} rare positives flagged {rare['tpr']:.2f}{_minus(rare, 'rare')}")
    if "negatives_by_approach" in out:
        print("negatives flagged, by the true closest approach to the disc (m):")
        for b in out["negatives_by_approach"]:
            print(f"  {b['bin']:<14} {b['pairs']:>4} pairs  "
                  + "  ".join(f"{m} {s:.2f}" for m, s in b["flagged"].items()))
    write_json(args.json, out)


#: upper edges (m) of the closest-approach bins of :func:`negatives_by_approach`
APPROACH_EDGES = (0.02, 0.05, 0.1, 0.2, 0.5)


def approach(min_margin, radius: float):
    """The closest approach to the disc's edge (m) of a safety margin ``px^2 + py^2 - r^2``."""
    import numpy as np

    return np.sqrt(np.maximum(np.asarray(min_margin, dtype=float) + radius**2, 0.0)) - radius


def approach_bins(values):
    """``(low, high, mask)`` per bin of :data:`APPROACH_EDGES` over closest approaches ``values``
    (the first bin from 0 inclusive, the last open above: ``high`` None)."""
    import numpy as np

    values = np.asarray(values, dtype=float)
    for lo, hi in itertools.pairwise((0.0, *APPROACH_EDGES, np.inf)):
        mask = (values <= hi) if lo == 0 else (values > lo) & (values <= hi)
        yield lo, (None if hi == np.inf else hi), mask


def negatives_by_approach(pred, radius: float | None = None) -> list[dict]:
    """Per bin of the true closest approach to the disc (m), the negatives' count and each
    method's flagged share; ``radius``: the disc's (default: the simulator's)."""
    if radius is None:
        from pipeline.sim.dubins import DubinsParams

        radius = DubinsParams().disc_radius
    neg = pred[~pred["label"].astype(bool)]
    rows = []
    for lo, hi, mask in approach_bins(approach(neg["min_margin"], radius)):
        g = neg[mask]
        if g["pair"].nunique() == 0:
            continue
        name = f"<= {hi:g}" if lo == 0 else (f"> {lo:g}" if hi is None else f"{lo:g} - {hi:g}")
        rows.append({"bin": name, "low": lo, "high": hi, "pairs": int(g["pair"].nunique()),
                     "flagged": {m: float(h["steered_fails"].astype(bool).mean()) for m, h in g.groupby("method", sort=False)}})
    return rows


def _span(ci: list[float], sign: str = "") -> str:
    return f"{ci[0]:{sign}.2f} to {ci[1]:{sign}.2f}"


def _minus(row: dict, what: str) -> str:
    return "" if "diff" not in row else f", {what} minus best_of_n {row['diff']:+.2f} ({_span(row['ci95'], '+')})"


if __name__ == "__main__":
    main()
