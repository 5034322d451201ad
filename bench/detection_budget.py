"""Detection against the generation budget: TPR / TNR after each of the first k generations.

    python bench/detection_budget.py --predictions P.parquet [P2.parquet ...] [--check Q.parquet ...]
        [--budgets 1 2 5 10 20] [--json OUT.json] [--plot OUT.png] [--write-predictions K OUT.parquet]

``stage=detect`` keeps each pair's score after every generation (``scores``: StressDream's
iterations, Best-of-N's samples, the nominal imagination first). Neither depends on the total:
StressDream's iteration k updates the noise from the iterations before it, and Best-of-N's
sample k is drawn from the pair's seed and k. So a run at ``steering.iterations=K`` holds every
smaller budget, and a method flags a pair within budget k when one of its first k scores is
above the critic's threshold (0), as ``steered_fails`` counts over all K.

Only methods whose score after k generations is a k-generation run's (``PREFIX_METHODS``): the
sequential preset's per-iteration scores are maxima over windows whose histories came from all
of the iterations, so it is left out. Per method and budget k: TPR / TNR with Wilson 95% intervals on the Monte Carlo label and, where
the predictions carry it, on the flip search's reachability label (the paper's); the share of
rare positives (0 < p <= 0.05) it flags and, at the same k, its paired difference from Best-of-N
(:func:`pipeline.detection.rare_positives`, and the same on all reachable positives).

``--check``: predictions of runs at a smaller budget on the same pairs (``stage=detect`` at the
default ``steering.iterations``). Their ``steered_fails`` must equal this run's flags at their
budget; the JSON says on how many pairs they differ (a float's last digits can move a score that
sits on the threshold when the thread count differs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from common import write_json

THRESHOLD = 0.0  # the embedded critic's failure threshold (stage=detect's result_rows)
# the methods whose score after generation k is what a run with k generations gives; the sequential
# preset's per-iteration scores are maxima over windows whose histories came from all iterations
PREFIX_METHODS = ("nominal", "best_of_n", "stressdream_joint")


def first_crossing(scores) -> np.ndarray:
    """Per pair, the generation (1-based) of its first finite score above the threshold; inf if none."""
    out = np.full(len(scores), np.inf)
    for i, s in enumerate(scores):
        s = np.asarray(s, dtype=float)
        above = np.flatnonzero(np.isfinite(s) & (s > THRESHOLD))
        if above.size:
            out[i] = above[0] + 1
    return out


def flags_at(scores, k: int) -> np.ndarray:
    """Per pair, whether one of its first ``k`` finite scores is above the threshold."""
    return first_crossing(scores) <= k


def budget_table(pred, budgets, first=None) -> dict:
    """Per budget and method, the rates and the differences from Best-of-N (see the module doc);
    ``first``: :func:`first_crossing` of ``pred["scores"]``, where the caller has it."""
    from pipeline.detection import rare_positives, rates_with_intervals

    labels = [("monte_carlo", "label")] + ([("reachable", "reach_label")] if "reach_label" in pred.columns else [])
    if first is None:
        first = first_crossing(pred["scores"])  # once: a pair is flagged within budget k when first <= k
    out = []
    for k in budgets:
        at = pred.assign(steered_fails=first <= k)
        entry: dict = {"budget": int(k), "methods": {}}
        for m, g in at.groupby("method", sort=False):
            entry["methods"][m] = {key: rates_with_intervals(g["steered_fails"], g[col]) for key, col in labels}
        entry["rare"] = rare_positives(at)
        if "reach_label" in at.columns:
            pos = at[at["reach_label"].astype(bool)].assign(p_fail=lambda d: d["p_fail"].clip(lower=1e-9))
            entry["reachable_positives"] = rare_positives(pos, max_p=1.0)
        out.append(entry)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--predictions", nargs="+", type=Path, required=True)
    ap.add_argument("--check", nargs="*", type=Path, default=[],
                    help="predictions at a smaller budget on the same pairs: their flags must be this run's at that budget")
    ap.add_argument("--budgets", nargs="*", type=int, default=None, help="default: every k from 1 to the runs' budget")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--plot", type=Path, default=None, help="TPR and TNR against the budget, per label")
    ap.add_argument("--write-predictions", nargs=2, default=None, metavar=("K", "OUT"),
                    help="the predictions as a run at budget K would flag them (steered_fails), less the scores")
    args = ap.parse_args()
    import pandas as pd

    pred = pd.concat([pd.read_parquet(p) for p in args.predictions], ignore_index=True)
    if "scores" not in pred.columns:
        raise SystemExit(f"{args.predictions[0]}: no per-generation `scores` column; give stage=detect's predictions.parquet")
    skipped = sorted(set(pred["method"]) - set(PREFIX_METHODS))
    if skipped:
        print(f"left out (their scores after k generations are not a k-generation run's): {', '.join(skipped)}")
        pred = pred[pred["method"].isin(PREFIX_METHODS)]
    if pred.empty:
        raise SystemExit(f"no predictions of {', '.join(PREFIX_METHODS)}")
    if pred.duplicated(["method", "pair"]).any():
        raise SystemExit("a method's pair appears twice: give each method's predictions once")
    # a method with fewer generations (nominal: 1) keeps its full-budget flags at larger budgets
    K = int(pred["scores"].map(len).max())
    budgets = list(range(1, K + 1)) if not args.budgets else sorted(set(args.budgets))
    if budgets[0] < 1 or budgets[-1] > K:
        raise SystemExit(f"--budgets must lie in 1..{K}, the most generations a method has")
    write_k = int(args.write_predictions[0]) if args.write_predictions is not None else None
    if write_k is not None and not 1 <= write_k <= K:
        raise SystemExit(f"--write-predictions {write_k}: the budget must lie in 1..{K}")
    out: dict = {"predictions": [str(p) for p in args.predictions], "generations": K, "pairs": int(pred["pair"].nunique()),
                 "left_out": skipped}
    first = first_crossing(pred["scores"])
    # the flags at the full budget (some score above the threshold at all) are the stage's own
    full = np.isfinite(first)
    for m in pred["method"].unique():
        sel = (pred["method"] == m).to_numpy()
        if (full[sel] != pred["steered_fails"].to_numpy(dtype=bool)[sel]).any():
            raise SystemExit(f"{m}: the scores do not give the stage's steered_fails; are these stage=detect predictions?")
    out["checks"] = []
    for path in args.check:
        ref = pd.read_parquet(path)
        ref = ref[ref["pair"].isin(pred["pair"])]
        for m, r in ref[ref["method"].isin(PREFIX_METHODS)].groupby("method", sort=False):
            k = int(r["scores"].map(len).max()) if "scores" in r.columns else None
            g = pred[pred["method"] == m].set_index("pair").reindex(r["pair"])
            if k is None or g["scores"].isna().any():
                continue
            mine = flags_at(g["scores"], k)
            differ = int((mine != r["steered_fails"].to_numpy(dtype=bool)).sum())
            out["checks"].append({"predictions": str(path), "method": m, "budget": k, "pairs": len(r), "differ": differ})
            print(f"check {path.name} {m}: budget {k}, {differ} of {len(r)} pairs flagged differently")
    out["budgets"] = budget_table(pred, budgets, first)
    for e in out["budgets"]:
        parts = []
        for m, row in e["methods"].items():
            mc = row["monte_carlo"]
            s = f"{m} MC {mc['tpr']:.3f}/{mc['tnr']:.3f}"
            if "reachable" in row:
                s += f" reach {row['reachable']['tpr']:.3f}/{row['reachable']['tnr']:.3f}"
            rare = e["rare"]["methods"].get(m, {})
            if "diff" in rare:
                s += f" rare {rare['tpr']:.2f} ({rare['diff']:+.2f})"
            parts.append(s)
        print(f"k={e['budget']:>2}: " + " | ".join(parts))
    if args.plot is not None:
        plot(out["budgets"], args.plot)
    if write_k is not None:
        path = Path(args.write_predictions[1])
        at = pred.assign(steered_fails=first <= write_k, budget=write_k).drop(columns=["scores"]).reset_index(drop=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        at.to_parquet(path)
        print(f"wrote {path} (budget {write_k})")
    if args.json is not None:
        write_json(args.json, out)


def plot(budgets: list[dict], path: Path) -> None:
    """TPR (solid) and TNR (dashed) of each method against the budget, one panel per label, the
    0.9 line of the faithful-imagination issue's item 6 drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in ("monte_carlo", "reachable") if k in next(iter(budgets[0]["methods"].values()))]
    fig, axes = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), sharey=True, squeeze=False)
    ks = [e["budget"] for e in budgets]
    for ax, key in zip(axes[0], keys):
        for i, m in enumerate(budgets[0]["methods"]):
            c = f"C{i}"
            ax.plot(ks, [e["methods"][m][key]["tpr"] for e in budgets], "-o", ms=3, color=c, label=f"{m} TPR")
            ax.plot(ks, [e["methods"][m][key]["tnr"] for e in budgets], "--s", ms=3, color=c, label=f"{m} TNR")
        ax.axhline(0.9, color="grey", lw=0.8)
        ax.set_title({"monte_carlo": "Monte Carlo label", "reachable": "reachability label (the paper's)"}[key])
        ax.set_xlabel("generations per pair (budget k)")
    axes[0][0].set_ylabel("rate")
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
