"""Paired difference of two models' failing shares, pair by pair, per bin of true p.

    python bench/calibration_diff.py --per-pair BASE.parquet OTHER.parquet [--source model]
        [--boot 2000] [--seed 0] [--json OUT.json]

Reads two ``bench/detection_calibration.py --per-pair`` tables of the same pairs (same run's
``detection_eval``, same ``--pairs``; an episode in one and not the other is an error) and
prints, per bin of the true failure probability (:func:`pipeline.detection.rarity_bins`), the
mean ``share_<source>`` of each and their paired difference (OTHER minus BASE) with a 95%
bootstrap interval over the bin's pairs. Which pairs are in a bin decides as much of its share
as the model does (the rare bins hold tens of pairs, and a few of them hold most of the
failing samples), so two trainings compared on their bin means alone can look apart where the
same pairs say they are not, and the reverse.

``--json`` writes the same table: per bin, ``pairs``, ``base``, ``other``, ``diff``, ``low``,
``high`` and ``corr`` (the two models' per-pair shares' correlation in the bin).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-pair", nargs=2, type=Path, required=True, metavar=("BASE", "OTHER"))
    ap.add_argument("--source", default="model", help="the share_<source> column to compare (default model)")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples of each bin's pairs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import numpy as np
    import pandas as pd

    from pipeline.detection import rarity_bins

    col = f"share_{args.source}"
    base, other = (pd.read_parquet(p) for p in args.per_pair)
    for path, df in zip(args.per_pair, (base, other)):
        if col not in df.columns:
            raise SystemExit(f"{path} has no {col} column: run bench/detection_calibration.py with that source")
    if set(base["episode_index"]) != set(other["episode_index"]):
        raise SystemExit("the two tables hold other pairs: run both with the same run's detection_eval and --pairs")
    m = base[["episode_index", "p_fail", col]].merge(other[["episode_index", col]], on="episode_index",
                                                   suffixes=("_base", "_other"))
    idx, labels = rarity_bins(m["p_fail"].to_numpy())
    rng = np.random.default_rng(args.seed)
    rows = []
    print(f"{'true p':18s} {'pairs':>5s} {'base':>7s} {'other':>7s} {'other - base (95% interval)':>30s} {'corr':>6s}")
    for b, label in enumerate(labels):
        s = m[idx == b]
        if len(s) == 0:
            continue
        a, o = s[f"{col}_base"].to_numpy(float), s[f"{col}_other"].to_numpy(float)
        d = o - a
        boot = d[rng.integers(0, len(d), size=(args.boot, len(d)))].mean(axis=1)
        low, high = (float(v) for v in np.percentile(boot, [2.5, 97.5]))
        corr = float(np.corrcoef(a, o)[0, 1]) if len(s) > 1 and a.std() > 0 and o.std() > 0 else None
        rows.append({"bin": label, "pairs": int(len(s)), "base": float(a.mean()), "other": float(o.mean()),
                     "diff": float(d.mean()), "low": low, "high": high, "corr": corr})
        cs = "n/a" if corr is None else f"{corr:.2f}"
        print(f"{label:18s} {len(s):5d} {a.mean():7.3f} {o.mean():7.3f} "
              f"{d.mean():+9.3f} ({low:+.3f} to {high:+.3f}) {cs:>6s}")
    write_json(args.json, {"base": str(args.per_pair[0]), "other": str(args.per_pair[1]), "source": args.source,
                           "boot": args.boot, "seed": args.seed, "bins": rows})


if __name__ == "__main__":
    main()
