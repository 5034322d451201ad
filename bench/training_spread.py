"""How far two trainings of one recipe differ: several trainings' failing shares on the same pairs.

    python bench/training_spread.py --per-pair T0.parquet T1.parquet [T2.parquet ...] [--names A B ...]
        [--source model] [--boot 2000] [--seed 0] [--metrics M0.json M1.json ...] [--json OUT.json]

Each table is a ``bench/detection_calibration.py --per-pair`` table of the same pairs, one per
training of the same world-model recipe on the same data (``world_model.train.seed``). Per bin of
the true failure probability (:func:`pipeline.detection.rarity_bins`) it prints each training's
share of failing samples, their mean, the standard deviation between the trainings (``ddof=1``)
and, beside it, the standard error a single training's share has from which pairs the bin holds
(the pair bootstrap that ``calibration_diff.py``'s intervals come from, averaged over the
trainings). ``ratio`` = between-training std / pair standard error: near 1 or below, a lever's
paired interval over the pairs covers what retraining moves; well above 1, a difference between
two single trainings can be the training, not the lever.

``overlap``: per bin, how the trainings share their failing pairs. For each two trainings, the
share of the pairs that either fails at least once that both fail at least once (Jaccard), and
the correlation of their per-pair shares. High: the recipe fails the same pairs (a systematic
error); low: each training its own (an error of the training).

``--metrics``: one world-model metrics JSON per training (a run's ``train_world_model/metrics.json``
or ``bench/wm_metrics.py``'s, which measures every run with the same sizes); per key of
:data:`METRIC_KEYS`, each training's value, mean, std, min and max.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

from common import write_json

#: world-model metrics whose spread between trainings is reported (the faithful-imagination issue's)
METRIC_KEYS = ("window_position_error", "window_position_error_car_present", "window_position_car_absent_share",
               "open_loop_error", "open_loop_error_car_present", "coverage_ratio", "position_spread_ratio",
               "fail_prob_corr", "fail_prob_mae")


def _stats(values: list[float]) -> dict:
    import numpy as np

    v = np.asarray([x for x in values if x is not None], dtype=float)
    if len(v) == 0:
        return {"values": values, "mean": None, "std": None, "min": None, "max": None}
    return {"values": values, "mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None,
            "min": float(v.min()), "max": float(v.max())}


def spread_table(tables: list, names: list[str], col: str, boot: int, seed: int) -> list[dict]:
    """Per bin: each training's share, their mean and between-training std, the pair bootstrap's
    standard error of one training's share (mean over the trainings), their ratio and the overlap of
    the failing pairs. ``tables``: data frames with ``episode_index``, ``p_fail`` and ``col``."""
    import numpy as np

    from pipeline.detection import rarity_bins

    m = tables[0][["episode_index", "p_fail"]]
    for name, t in zip(names, tables):
        m = m.merge(t[["episode_index", col]].rename(columns={col: name}), on="episode_index")
    idx, labels = rarity_bins(m["p_fail"].to_numpy())
    rng = np.random.default_rng(seed)
    rows = []
    for b, label in enumerate(labels):
        s = m[idx == b]
        if len(s) == 0:
            continue
        shares = {n: s[n].to_numpy(float) for n in names}
        means = [float(v.mean()) for v in shares.values()]
        draws = rng.integers(0, len(s), size=(boot, len(s)))  # the same resampled pairs for every training
        pair_se = float(np.mean([v[draws].mean(axis=1).std(ddof=1) for v in shares.values()]))
        between = float(np.std(means, ddof=1))
        pairs = []
        for a, c in itertools.combinations(names, 2):
            fa, fc = shares[a] > 0, shares[c] > 0
            either = int((fa | fc).sum())
            corr = (float(np.corrcoef(shares[a], shares[c])[0, 1])
                    if len(s) > 1 and shares[a].std() > 0 and shares[c].std() > 0 else None)
            pairs.append({"trainings": [a, c], "either_fails": either,
                          "both_fail": int((fa & fc).sum()), "jaccard": (float((fa & fc).sum() / either) if either else None),
                          "corr": corr, "diff": float(shares[c].mean() - shares[a].mean())})
        rows.append({"bin": label, "pairs": len(s), "shares": dict(zip(names, means)),
                     "mean": float(np.mean(means)), "between_std": between, "pair_se": pair_se,
                     "ratio": (between / pair_se) if pair_se > 0 else None,
                     "max_abs_diff": max(abs(p["diff"]) for p in pairs), "overlap": pairs})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-pair", nargs="+", type=Path, required=True, metavar="TABLE",
                    help="two or more detection_calibration.py --per-pair tables of the same pairs")
    ap.add_argument("--names", nargs="+", default=None, help="a name per table (default t0, t1, ...)")
    ap.add_argument("--source", default="model", help="the share_<source> column (default model)")
    ap.add_argument("--boot", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--metrics", nargs="+", type=Path, default=None, metavar="JSON",
                    help="a world-model metrics JSON per table, in the same order")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import pandas as pd

    if len(args.per_pair) < 2:
        raise SystemExit("--per-pair takes two or more tables: one per training of the recipe")
    names = args.names or [f"t{i}" for i in range(len(args.per_pair))]
    if len(names) != len(args.per_pair) or len(set(names)) != len(names):
        raise SystemExit(f"--names needs {len(args.per_pair)} distinct names, one per table; got {names}")
    col = f"share_{args.source}"
    tables = [pd.read_parquet(p) for p in args.per_pair]
    for path, df in zip(args.per_pair, tables):
        if col not in df.columns:
            raise SystemExit(f"{path} has no {col} column: run bench/detection_calibration.py with that source")
        if set(df["episode_index"]) != set(tables[0]["episode_index"]):
            raise SystemExit(f"{path} holds other pairs than {args.per_pair[0]}: run each with the same run's "
                             "detection_eval and --pairs")
    rows = spread_table(tables, names, col, args.boot, args.seed)
    print(f"{'true p':18s} {'pairs':>5s} " + " ".join(f"{n:>8s}" for n in names)
          + f" {'mean':>7s} {'between':>8s} {'pair se':>8s} {'ratio':>6s} {'jaccard':>8s}")
    for r in rows:
        jac = [p["jaccard"] for p in r["overlap"] if p["jaccard"] is not None]
        print(f"{r['bin']:18s} {r['pairs']:5d} " + " ".join(f"{r['shares'][n]:8.4f}" for n in names)
              + f" {r['mean']:7.4f} {r['between_std']:8.4f} {r['pair_se']:8.4f} "
              + ("   n/a" if r["ratio"] is None else f"{r['ratio']:6.2f}")
              + (f" {sum(jac) / len(jac):8.2f}" if jac else "      n/a"))
    out = {"tables": [str(p) for p in args.per_pair], "names": names, "source": args.source, "boot": args.boot,
           "seed": args.seed, "bins": rows}
    if args.metrics:
        if len(args.metrics) != len(names):
            raise SystemExit(f"--metrics needs one JSON per table ({len(names)}), got {len(args.metrics)}")
        for path in args.metrics:
            if not path.is_file():
                raise SystemExit(f"{path} not found: a run's train_world_model/metrics.json or bench/wm_metrics.py --json")
        ms = [json.loads(path.read_text()) for path in args.metrics]
        out["metrics"] = {k: _stats([m.get(k) for m in ms]) for k in METRIC_KEYS}
        for k, st in out["metrics"].items():
            if st["mean"] is not None:
                print(f"{k:36s} " + " ".join("   n/a" if v is None else f"{v:8.4f}" for v in st["values"])
                      + f"  mean {st['mean']:.4f}" + ("" if st["std"] is None else f"  std {st['std']:.4f}"))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
