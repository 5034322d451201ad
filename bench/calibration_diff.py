"""Paired difference of two models' failing shares, pair by pair, per bin of true p.

    python bench/calibration_diff.py --per-pair BASE.parquet [OTHER.parquet] [--source model]
        [--boot 2000] [--seed 0] [--json OUT.json]

With one table, each bin's share with its 95% bootstrap interval over the bin's pairs (as
``detection_calibration.py`` writes it today, for tables written before it did). With two, reads two ``bench/detection_calibration.py --per-pair`` tables of the same pairs (same run's
``detection_eval``, same ``--pairs``; an episode in one and not the other is an error) and
prints, per bin of the true failure probability (:func:`pipeline.detection.rarity_bins`), the
mean ``share_<source>`` of each and their paired difference (OTHER minus BASE) with a 95%
bootstrap interval over the bin's pairs. Which pairs are in a bin decides as much of its share
as the model does (the rare bins hold tens of pairs, and a few of them hold most of the
failing samples), so two trainings compared on their bin means alone can look apart where the
same pairs say they are not, and the reverse.

``--json`` writes the same table: per bin, ``pairs``, ``base`` and ``base_ci95``; with two tables
also ``other``, ``other_ci95``, ``diff``, ``low``, ``high`` (the difference's interval) and
``corr`` (the two models' per-pair shares' correlation in the bin).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import bootstrap_mean_ci, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-pair", nargs="+", type=Path, required=True, metavar="TABLE",
                    help="BASE [OTHER]: one or two detection_calibration.py --per-pair tables")
    ap.add_argument("--source", default="model", help="the share_<source> column to compare (default model)")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples of each bin's pairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if len(args.per_pair) > 2:
        raise SystemExit("--per-pair takes one table (intervals) or two (their paired difference)")
    import numpy as np
    import pandas as pd

    from pipeline.detection import rarity_bins

    col = f"share_{args.source}"
    tables = [pd.read_parquet(p) for p in args.per_pair]
    for path, df in zip(args.per_pair, tables):
        if col not in df.columns:
            raise SystemExit(f"{path} has no {col} column: run bench/detection_calibration.py with that source")
    two = len(tables) == 2
    m = tables[0][["episode_index", "p_fail", col]].rename(columns={col: f"{col}_base"})
    if two:
        if set(tables[0]["episode_index"]) != set(tables[1]["episode_index"]):
            raise SystemExit("the two tables hold other pairs: run both with the same run's detection_eval and --pairs")
        m = m.merge(tables[1][["episode_index", col]].rename(columns={col: f"{col}_other"}), on="episode_index")
    idx, labels = rarity_bins(m["p_fail"].to_numpy())
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{'true p':18s} {'pairs':>5s} {'base (95% interval)':>22s}"
          + (f" {'other (95% interval)':>22s} {'other - base (95% interval)':>30s} {'corr':>6s}" if two else ""))
    for b, label in enumerate(labels):
        s = m[idx == b]
        if len(s) == 0:
            continue
        a = s[f"{col}_base"].to_numpy(float)
        row = {"bin": label, "pairs": int(len(s)), "base": float(a.mean()),
               "base_ci95": list(bootstrap_mean_ci(a, args.boot, args.seed))}
        line = f"{label:18s} {len(s):5d} {a.mean():7.3f} ({row['base_ci95'][0]:.3f}-{row['base_ci95'][1]:.3f})"
        if two:
            o = s[f"{col}_other"].to_numpy(float)
            d = o - a
            low, high = bootstrap_mean_ci(d, args.boot, rng=rng)  # one generator across the bins
            corr = float(np.corrcoef(a, o)[0, 1]) if len(s) > 1 and a.std() > 0 and o.std() > 0 else None
            row.update({"other": float(o.mean()), "other_ci95": list(bootstrap_mean_ci(o, args.boot, args.seed)),
                        "diff": float(d.mean()), "low": low, "high": high, "corr": corr})
            cs = "n/a" if corr is None else f"{corr:.2f}"
            line += (f" {o.mean():7.3f} ({row['other_ci95'][0]:.3f}-{row['other_ci95'][1]:.3f})"
                     f" {d.mean():+9.3f} ({low:+.3f} to {high:+.3f}) {cs:>6s}")
        rows.append(row)
        print(line)
    write_json(args.json, {"base": str(args.per_pair[0]), "other": str(args.per_pair[1]) if two else None,
                           "source": args.source, "boot": args.boot, "seed": args.seed, "bins": rows})


if __name__ == "__main__":
    main()
