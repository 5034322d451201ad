"""Compare detection methods that ran in separate ``stage=detect`` runs on the same pairs.

    python bench/detection_compare.py --predictions R1/detect/predictions.parquet R2/detect/predictions.parquet
        [--first-pairs N] [--against B1/detect/predictions.parquet ...] [--json OUT.json]

Concatenates the runs' ``predictions.parquet`` (a method found in two runs is an error) and
prints, per method, TPR and TNR with Wilson 95% intervals
(:func:`pipeline.evaluation.wilson_interval`), the paired difference of its TPR from best-of-N's
on the same positives (``all_positives``), and the rare-failure comparison of ``stage=detect``
(:func:`pipeline.detection.rare_positives`: the share of positives with ``0 < p <= 0.05`` each
method flags, and its paired difference from best-of-N with a 95% interval).
``--first-pairs N`` keeps pairs 0 to N-1 (what ``stage=detect`` with ``detect.pairs=N``
classifies), to compare a larger run with a smaller one on the same pairs.

``--against``: the same methods' runs on another model (another world model or critic, the
same pairs and labels): ``against``, per method in both, this model's TPR and TNR minus the
other's, paired on the same pairs with a 95% interval (:func:`paired_difference`), on the Monte
Carlo label and (where the rows have ``reach_label``) on the paper's reachability label.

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
    ap.add_argument("--against", nargs="+", type=Path, default=None,
                    help="predictions.parquet of the same methods on another model: paired differences")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from pipeline.detection import rare_positives
    from pipeline.evaluation import wilson_interval

    pred = _joined(args.predictions, args.first_pairs)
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
    if args.against:
        other = _joined(args.against, args.first_pairs)
        if set(other["pair"]) != set(pred["pair"]):
            raise SystemExit("--against classified other pairs; run both models with the same detect.pairs")
        out["against"] = {"predictions": [str(p) for p in args.against], "methods": {}}
        print("this model minus the other, paired on the same pairs (95% interval):")
        theirs = set(other["method"])
        for m in pred["method"].unique():
            if m in theirs:
                row = paired_difference(pred[pred["method"] == m], other[other["method"] == m])
                out["against"]["methods"][m] = row
                print(f"  {m:<22} " + "  ".join(f"{k} {v['diff']:+.3f} ({_span(v['ci95'], '+')})" for k, v in row.items()))
    write_json(args.json, out)


def _joined(paths: list[Path], first_pairs: int | None):
    """The runs' ``predictions.parquet`` rows concatenated; a method in two runs, or runs of other
    pairs, stop with one line."""
    import pandas as pd

    frames = [pd.read_parquet(p) for p in paths]
    if first_pairs is not None:
        frames = [df[df["pair"] < first_pairs] for df in frames]
    seen: dict[str, Path] = {}
    for path, df in zip(paths, frames):
        for m in df["method"].unique():
            if m in seen:
                raise SystemExit(f"method {m!r} is in both {seen[m]} and {path}; keep it in one run")
            seen[m] = path
    pairs = [set(df["pair"]) for df in frames]
    if any(p != pairs[0] for p in pairs[1:]):
        raise SystemExit("the runs classified different pairs; run them with the same detect.pairs")
    return pd.concat(frames, ignore_index=True)


def paired_difference(a, b) -> dict:
    """One method's rows on two models (the same pairs): ``tpr``, ``tnr`` (and ``reach_tpr``,
    ``reach_tnr`` where both have ``reach_label``) of ``a`` minus ``b``'s, each with the number of
    pairs and a 95% interval (Wald, on the per-pair differences in {-1, 0, 1}). A pair's label
    must be the same in both (the same ground truth)."""
    from pipeline.detection import paired_mean_interval

    j = a.set_index("pair").join(b.set_index("pair"), rsuffix="_b", how="inner")
    out: dict = {}
    labels = [("", "label")] + ([("reach_", "reach_label")] if {"reach_label", "reach_label_b"} <= set(j.columns) else [])
    for prefix, col in labels:
        if (j[col].astype(bool) != j[f"{col}_b"].astype(bool)).any():
            raise SystemExit(f"the two models' runs disagree on {col}: they are not the same pairs' ground truth")
        pos = j[col].astype(bool).to_numpy()
        d = j["steered_fails"].astype(float).to_numpy() - j["steered_fails_b"].astype(float).to_numpy()
        for name, mask, sign in (("tpr", pos, 1.0), ("tnr", ~pos, -1.0)):  # (TNR: flagging less is better)
            diff, ci = paired_mean_interval(sign * d[mask])
            out[prefix + name] = {"pairs": int(mask.sum()), "diff": diff, "ci95": ci}
    return out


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
