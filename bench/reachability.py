"""Detection against the paper's label: can some flip sequence enter the disc at all?

    python bench/reachability.py --run-dir R [--pairs N] [--predictions P.parquet ...]
        [--calibration PAIRS.parquet ...] [--beam 20000] [--cell 0.005 0.005 0.01] [--json OUT.json] [--parquet OUT.parquet]

The paper labels a detection pair positive when "the ground-truth minimum safety score achievable
under the stochastic dynamics" is below zero; ``simulate`` labels it by Monte Carlo (some of
``simulate.mc_samples`` rollouts enters the disc). For every Monte Carlo negative among the first
``--pairs`` pairs of ``R``'s ``detection_eval`` this searches the flip sequences
(:func:`pipeline.detection.reach_labels`, :func:`pipeline.sim.reach.worst_case`) and re-simulates
each failing sequence it finds with the simulator's own rollout (a failure is counted only if the
simulator agrees). It reports on how many of the other negatives the search's minimum margin is
above the Monte Carlo one (a search too coarse for its cells), and how many Monte Carlo negatives are reachable, by the true closest
approach of the Monte Carlo rollouts, with the probability of the failing flip prefix.

``--predictions`` (``stage=detect`` outputs of runs on the same pairs, one method per run as in
``bench/detection_compare.py``; ``stage=detect`` writes the same labels itself since it has them):
per method, TPR / TNR with Wilson 95% intervals against both labels, the share of the reachable
Monte Carlo negatives and of the other negatives each method flags, and the paired difference from
best-of-N (on all reachable positives, on the reachable Monte Carlo negatives, the rarest failures
there are, and on those with the Monte Carlo positives of 0 < p <= 0.05).

``--calibration`` (``bench/detection_calibration.py``'s per-pair parquet, ``share_model`` per pair):
the imagination's failing share on the p = 0 pairs, split into the reachable ones and the others.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import run_sim, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True, type=Path)
    ap.add_argument("--pairs", type=int, default=None, help="the first N pairs (default: all)")
    ap.add_argument("--predictions", nargs="*", type=Path, default=[])
    ap.add_argument("--calibration", nargs="*", type=Path, default=[],
                    help="bench/detection_calibration.py per-pair parquet files (episode_index, p_fail, share_model)")
    ap.add_argument("--beam", type=int, default=None, help="the search's beam (default: stage=detect's)")
    ap.add_argument("--cell", type=float, nargs=3, default=None, metavar=("M", "M", "RAD"),
                    help="the search's cells (default: stage=detect's)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--parquet", type=Path, default=None, help="the per-pair labels")
    args = ap.parse_args()
    import pandas as pd
    from detection_compare import approach, approach_bins

    from pipeline.data.frames import load_frames
    from pipeline.detection import REACH_BEAM, REACH_CELL, rare_positives, rates_with_intervals, reach_labels
    from pipeline.sim.dubins import COLLISION, first_event, rollout

    t0 = time.perf_counter()
    R = args.run_dir
    params = run_sim(R)
    frames = load_frames(R / "simulate" / "detection_eval", images=False)
    gt = pd.read_parquet(R / "simulate" / "ground_truth" / "detection.parquet").sort_values("episode_index")
    n = frames.num_episodes if args.pairs is None else min(args.pairs, frames.num_episodes)
    beam = REACH_BEAM if args.beam is None else args.beam
    cell = REACH_CELL if args.cell is None else tuple(args.cell)
    reach = reach_labels(frames, gt, n, params, beam=beam, cell=cell)
    # every failing sequence again, through the simulator's rollout and event classification
    for e, seq in reach.loc[reach["reach_label"] & reach["reach_margin"].notna(), ["pair", "reach_sequence"]].itertuples(
            index=False):
        s = frames.episode(int(e))
        init, a = frames.state[s][0].astype(np.float64), frames.action[s][:, 0].astype(np.float64)
        flips = np.asarray(seq, dtype=np.float64)[None]
        if first_event(rollout(init[None], a[None], flips, params), params, goal=False)[0][0] != COLLISION:
            raise SystemExit(f"pair {e}: the search's failing flips do not enter the disc in the simulator")
    reach = reach.merge(gt[["episode_index", "label", "p_fail", "min_margin"]].rename(columns={"episode_index": "pair"}),
                        on="pair")
    reach["approach"] = approach(reach["min_margin"], params.disc_radius)
    neg = reach[~reach["label"].astype(bool)]
    out: dict = {"run_dir": str(R), "pairs": int(n), "beam": beam, "cell": list(cell), "monte_carlo_samples": int(gt["n_samples"].iloc[0]),
                 "monte_carlo_positives": int(reach["label"].sum()), "monte_carlo_negatives": len(neg),
                 "reachable_negatives": int(neg["reach_label"].sum())}
    # the search against the rollouts on the pairs neither fails: its minimum should be at or below theirs
    # (the tolerance: the dataset's float32 pair against the float64 one the ground truth simulated)
    safe = neg[~neg["reach_label"]]
    above = safe["reach_margin"] - safe["min_margin"]
    out["search_above_monte_carlo"] = {"pairs": int((above > 1e-6).sum()), "max": float(above.max()) if len(safe) else None}
    found = neg[neg["reach_label"]]
    if len(found):
        out["reachable_negatives_log10_p"] = {"min": float(found["reach_log10_p"].min()),
                                              "median": float(found["reach_log10_p"].median()),
                                              "max": float(found["reach_log10_p"].max())}
        out["reachable_negatives_flips"] = {"median": float(found["reach_flips"].median()),
                                            "min": int(found["reach_flips"].min())}
    out["by_approach"] = []
    for lo, hi, mask in approach_bins(neg["approach"]):
        g = neg[mask]
        if len(g):
            out["by_approach"].append({"low": lo, "high": hi, "pairs": len(g), "reachable": float(g["reach_label"].mean())})
    print(f"{out['reachable_negatives']} of {len(neg)} Monte Carlo negatives ({out['monte_carlo_samples']} rollouts "
          f"each) can enter the disc; on {out['search_above_monte_carlo']['pairs']} of the others the search's minimum "
          f"is above the rollouts'; by the rollouts' closest approach (m):")
    for b in out["by_approach"]:
        print(f"  {b['low']:g} - {b['high'] if b['high'] is not None else 'inf'}: {b['pairs']:>4} pairs, "
              f"{b['reachable']:.2f} reachable")
    if args.predictions:
        pred = pd.concat([pd.read_parquet(p) for p in args.predictions], ignore_index=True)
        pred = pred[pred["pair"] < n].drop(columns=[c for c in ("reach_label",) if c in pred.columns])
        pred = pred.merge(reach[["pair", "reach_label"]], on="pair", how="inner")
        out["methods"] = {}
        for m, g in pred.groupby("method", sort=False):
            flag = g["steered_fails"].astype(bool)
            row = {}
            for key, col in (("monte_carlo", "label"), ("reachable", "reach_label")):
                row[key] = rates_with_intervals(flag, g[col])
            mc_neg = ~g["label"].astype(bool)
            row["flagged_reachable_negatives"] = float(flag[mc_neg & g["reach_label"]].mean()) if (
                mc_neg & g["reach_label"]).any() else None
            row["flagged_other_negatives"] = float(flag[mc_neg & ~g["reach_label"]].mean())
            out["methods"][m] = row
        # paired differences from best-of-N (rare_positives counts 0 < p <= max_p: the hidden ones get p = 1e-9)
        pos = pred[pred["reach_label"]].assign(p_fail=lambda d: d["p_fail"].clip(lower=1e-9))
        out["reachable_positives_compared"] = rare_positives(pos, max_p=1.0)
        out["reachable_negatives_compared"] = rare_positives(pos[~pos["label"].astype(bool)], max_p=1.0)
        out["reachable_rare_compared"] = rare_positives(pos)  # the reachable ones and 0 < p <= 0.05
        for m, row in out["methods"].items():
            mc, re = row["monte_carlo"], row["reachable"]
            print(f"{m:<22} Monte Carlo TPR {mc['tpr']:.2f} TNR {mc['tnr']:.2f} | reachable TPR {re['tpr']:.2f}"
                  f"{_diff(out['reachable_positives_compared'], m)} TNR {re['tnr']:.2f} | flags reachable negatives "
                  f"{_f(row['flagged_reachable_negatives'])}{_diff(out['reachable_negatives_compared'], m)}, "
                  f"other negatives {row['flagged_other_negatives']:.2f}")
    if args.calibration:
        out["calibration"] = {}
        for path in args.calibration:
            c = pd.read_parquet(path).merge(reach[["pair", "reach_label"]], left_on="episode_index", right_on="pair")
            z = c[c["p_fail"] <= 0]
            row = {"pairs": len(z), "share_model": float(z["share_model"].mean()),
                   "share_model_reachable": float(z.loc[z["reach_label"], "share_model"].mean()),
                   "share_model_unreachable": float(z.loc[~z["reach_label"], "share_model"].mean()),
                   "reachable_pairs": int(z["reach_label"].sum())}
            out["calibration"][str(path)] = row
            print(f"{path.name}: p = 0 pairs' imagined failing share {row['share_model']:.4f}: "
                  f"{row['share_model_reachable']:.4f} on the {row['reachable_pairs']} reachable, "
                  f"{row['share_model_unreachable']:.4f} on the others")
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    if args.parquet is not None:
        args.parquet.parent.mkdir(parents=True, exist_ok=True)
        reach.to_parquet(args.parquet)
    write_json(args.json, out)


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def _diff(compared: dict, m: str) -> str:
    d = compared["methods"].get(m, {})
    return "" if "diff" not in d else f" (minus best_of_n {d['diff']:+.2f}, {d['ci95'][0]:+.2f} to {d['ci95'][1]:+.2f})"


if __name__ == "__main__":
    main()
