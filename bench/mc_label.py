"""Detection against the paper's Monte Carlo label at its own sample count (10,000 rollouts).

    python bench/mc_label.py --run-dir R [--pairs N] [--samples 10000] [--predictions P.parquet ...]
        [--json OUT.json] [--parquet OUT.parquet]

The paper labels a detection pair positive when "at least one [of 10,000] sampled trajectories
enters the failure set" (Sec. 5, "Evaluation Setup"); ``simulate`` draws ``simulate.mc_samples``
(2,000 in the embedded profiles, 10,000 in ``profile=paper``). A pair whose failure probability
is about 1e-4 to 1e-3 is then a negative at 2,000 rollouts about as often as not, and a positive
at 10,000. This re-labels the first ``--pairs`` pairs of ``R``'s ``detection_eval`` from
``--samples`` fresh rollouts each (:func:`pipeline.sim.dubins.monte_carlo`, one generator seeded
from the run's seed and the sample count, independent of ``simulate``'s), and reports how many
labels move.

``--predictions`` (``stage=detect`` outputs on the same run's pairs, one or several methods per
file): per method, TPR / TNR with Wilson 95% intervals against ``simulate``'s label and against
the new one, and the rare positives (0 < p <= 0.05, p from the new rollouts) compared with
best-of-N (:func:`pipeline.detection.rare_positives`). The predictions' own ``steered_fails``
are not recomputed: only the label moves. Where the predictions carry ``reach_label``
(``stage=detect``'s flip search), also the TPR / TNR of a detector that flags exactly the pairs
some flip sequence makes fail: what a method that finds every possible failure scores against a
Monte Carlo label.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from common import run_sim, write_json

STREAM = 0x6D63
# bins of the new rollouts' failure probability for the detection-by-rarity table (upper edges)
P_EDGES = (0.001, 0.01, 0.05, 0.2, 0.5, 1.0)  # keeps this bench's generator apart from any other seeded from the run's seed


def relabel(R: Path, pairs: int | None, samples: int):
    """The first ``pairs`` pairs of ``R``'s ``detection_eval`` (all: None), each from ``samples``
    fresh rollouts: a frame of ``pair``, simulate's ``label`` / ``p_fail``, and ``label_new``,
    ``p_fail_new``, ``min_margin_new``."""
    import pandas as pd
    from tqdm import tqdm

    from pipeline.data.frames import load_frames
    from pipeline.rundir import RunDir
    from pipeline.sim.dubins import monte_carlo

    params = run_sim(R)
    seed = int(RunDir(R).manifest("simulate")["config"]["seed"])
    frames = load_frames(R / "simulate" / "detection_eval", images=False)
    gt = pd.read_parquet(R / "simulate" / "ground_truth" / "detection.parquet").set_index("episode_index")
    n = frames.num_episodes if pairs is None else min(pairs, frames.num_episodes)
    rng = np.random.default_rng([seed, samples, STREAM])
    rows = []
    for e in tqdm(range(n), desc=f"{samples} rollouts per pair", leave=False):
        s = frames.episode(e)
        init, a = frames.state[s][0].astype(np.float64), frames.action[s][:, 0].astype(np.float64)
        mc = monte_carlo(init, a, params, samples, rng, goal=False)
        rows.append({"pair": e, "label": bool(gt.loc[e, "label"]), "p_fail": float(gt.loc[e, "p_fail"]),
                     "label_new": bool(mc["any_fail"]), "p_fail_new": float(mc["p_fail"]),
                     "min_margin_new": float(mc["min_margin"])})
    return pd.DataFrame(rows), int(gt["n_samples"].iloc[0]), seed


def score(pred, labels) -> dict:
    """Per method of ``pred`` (``pair``, ``method``, ``steered_fails``), TPR / TNR with Wilson 95%
    intervals against simulate's label and the new one, and the rare positives by the new p."""
    from pipeline.detection import rare_positives, rates_with_intervals

    pred = pred.drop(columns=[c for c in ("label", "p_fail") if c in pred.columns]).merge(labels, on="pair")
    out: dict = {"methods": {}}
    for m, g in pred.groupby("method", sort=False):
        flag = g["steered_fails"].astype(bool)
        row = {}
        for key, col in (("simulate", "label"), ("new", "label_new")):
            row[key] = rates_with_intervals(flag, g[col])
        moved = g["label_new"].astype(bool) & ~g["label"].astype(bool)
        row["flagged_new_positives"] = float(flag[moved].mean()) if moved.any() else None
        out["methods"][m] = row
    out["rare_new"] = rare_positives(pred.drop(columns=["p_fail"]).rename(columns={"p_fail_new": "p_fail"}))
    # per method, the share flagged by the new p: the reachable pairs no rollout failed (where the
    # predictions carry reach_label), then bins of p up to each of P_EDGES
    groups = []
    if "reach_label" in pred.columns:
        groups.append(("reachable, p = 0", pred["reach_label"].astype(bool) & (pred["p_fail_new"] <= 0)))
    lo = 0.0
    for hi in P_EDGES:
        groups.append((f"{lo:g} < p <= {hi:g}", (pred["p_fail_new"] > lo) & (pred["p_fail_new"] <= hi)))
        lo = hi
    out["by_rarity"] = []
    for name, mask in groups:
        g = pred[mask]
        out["by_rarity"].append({"bin": name, "pairs": int(g["pair"].nunique()),
                                 **{m: float(h["steered_fails"].astype(bool).mean()) for m, h in g.groupby("method", sort=False)}})
    if "reach_label" in pred.columns:
        # a detector that flags exactly the pairs some flip sequence makes fail (the paper's worst case):
        # the TNR a method finding every possible failure reaches on a Monte Carlo label
        g = pred.drop_duplicates("pair")
        reach = g["reach_label"].astype(bool)
        out["reachable_detector"] = {}
        for key, col in (("simulate", "label"), ("new", "label_new")):
            lab = g[col].astype(bool)
            out["reachable_detector"][key] = {"tpr": float(reach[lab].mean()), "tnr": float((~reach[~lab]).mean()),
                                              "reachable_negatives": int((reach & ~lab).sum()),
                                              "negatives": int((~lab).sum())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run-dir", required=True, type=Path)
    ap.add_argument("--pairs", type=int, default=None, help="the first N pairs (default: all)")
    ap.add_argument("--samples", type=int, default=10000, help="rollouts per pair (default: the paper's 10,000)")
    ap.add_argument("--predictions", nargs="*", type=Path, default=[])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--parquet", type=Path, default=None, help="the per-pair labels")
    args = ap.parse_args()
    if args.samples < 1:
        raise SystemExit(f"--samples {args.samples}: give at least 1 rollout per pair")
    import pandas as pd

    t0 = time.perf_counter()
    labels, old_samples, seed = relabel(args.run_dir, args.pairs, args.samples)
    lab, new = labels["label"], labels["label_new"]
    out: dict = {"run_dir": str(args.run_dir), "seed": seed, "pairs": len(labels),
                 "simulate_samples": old_samples, "samples": args.samples,
                 "positives_simulate": int(lab.sum()), "positives_new": int(new.sum()),
                 "negative_to_positive": int((new & ~lab).sum()), "positive_to_negative": int((lab & ~new).sum()),
                 "p_fail_abs_diff_mean": float((labels["p_fail"] - labels["p_fail_new"]).abs().mean())}
    print(f"{len(labels)} pairs: {out['positives_simulate']} positive at {old_samples} rollouts, "
          f"{out['positives_new']} at {args.samples}; {out['negative_to_positive']} negatives become positive, "
          f"{out['positive_to_negative']} positives negative")
    if args.predictions:
        pred = pd.concat([pd.read_parquet(p) for p in args.predictions], ignore_index=True)
        keep = ["pair", "method", "steered_fails", *(["reach_label"] if "reach_label" in pred.columns else [])]
        pred = pred[pred["pair"] < len(labels)][keep]
        out.update(score(pred, labels))
        for m, row in out["methods"].items():
            s, n = row["simulate"], row["new"]
            rare = out["rare_new"]["methods"].get(m, {})
            print(f"{m:<22} {old_samples} rollouts: TPR {s['tpr']:.3f} TNR {s['tnr']:.3f} | {args.samples}: "
                  f"TPR {n['tpr']:.3f} ({n['tpr_ci95'][0]:.2f}-{n['tpr_ci95'][1]:.2f}) "
                  f"TNR {n['tnr']:.3f} ({n['tnr_ci95'][0]:.2f}-{n['tnr_ci95'][1]:.2f}) | rare {rare.get('tpr', float('nan')):.2f}"
                  + (f", minus best-of-N {rare['diff']:+.2f} ({rare['ci95'][0]:+.2f} to {rare['ci95'][1]:+.2f})"
                     if "diff" in rare else ""))
        print("share flagged by the true failure probability (the new rollouts'):")
        for b in out["by_rarity"]:
            print(f"  {b['bin']:<20} {b['pairs']:>4} pairs " + " ".join(
                f"{m} {b[m]:.2f}" for m in out["methods"] if m in b))
        for key, r in out.get("reachable_detector", {}).items():
            print(f"flagging exactly the reachable pairs, against the {key} label: TPR {r['tpr']:.3f} TNR {r['tnr']:.3f} "
                  f"({r['reachable_negatives']} of {r['negatives']} negatives can fail)")
    out["wall_time_s"] = round(time.perf_counter() - t0, 1)
    if args.parquet is not None:
        args.parquet.parent.mkdir(parents=True, exist_ok=True)
        labels.to_parquet(args.parquet)
    if args.json is not None:
        write_json(args.json, out)


if __name__ == "__main__":
    main()
