"""Where the imagination's false failures come from: the detection chain's failing shares by how
long the pair's imagination runs.

    python bench/detection_calibration.py --run-dir R --pairs 1000 --per-pair PAIRS.parquet
    python bench/calibration_by_length.py --per-pair PAIRS.parquet --run-dir R [--json OUT.json]

Joins ``--per-pair``'s rows with each pair's length (frames, from
``R/simulate/ground_truth/detection.parquet``: a pair ends at ``simulate.detection_horizon`` or
earlier when its recorded car leaves the arena, reaches the goal or enters the disc) and
prints, per bin of true p and per length group, the pairs and each source's mean failing
share. The embedded model imagines a pair window after window, each one conditioned on the
last frame it made, so a share that grows with the length is an error that compounds over
windows; one that does not is an error of single windows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import write_json

LENGTH_GROUPS = ((1, 20), (21, 35), (36, 49), (50, 10_000))


def by_length(per_pair, lengths) -> list[dict]:
    """Rows ``{bin, lengths, pairs, share_<source>...}`` for every non-empty (rarity bin, length group)."""
    import numpy as np

    from pipeline.detection import rarity_bins

    table = per_pair.merge(lengths, on="episode_index", how="left", validate="one_to_one")
    if table["length"].isna().any():
        raise SystemExit("--per-pair holds episodes that the run's ground truth does not: pass the run it came from")
    b, labels = rarity_bins(table["p_fail"].to_numpy())
    sources = [c for c in table.columns if c.startswith("share_")]
    rows = []
    for i, lab in enumerate(labels):
        for lo, hi in LENGTH_GROUPS:
            sel = (b == i) & (table["length"] >= lo).to_numpy() & (table["length"] <= hi).to_numpy()
            if not sel.any():
                continue
            rows.append({"bin": lab, "lengths": f"{lo}-{hi}" if hi < 10_000 else f">={lo}", "pairs": int(sel.sum()),
                         **{c: float(np.mean(table.loc[sel, c])) for c in sources}})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-pair", type=Path, required=True, help="bench/detection_calibration.py --per-pair's file")
    ap.add_argument("--run-dir", type=Path, required=True, help="the run it was measured on")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import pandas as pd

    gt = pd.read_parquet(args.run_dir / "simulate" / "ground_truth" / "detection.parquet")
    rows = by_length(pd.read_parquet(args.per_pair), gt[["episode_index", "length"]])
    sources = [k for k in rows[0] if k.startswith("share_")] if rows else []
    print(f"{'true p':<18}{'frames':>8}{'pairs':>7}" + "".join(f"{k[6:]:>12}" for k in sources))
    for r in rows:
        print(f"{r['bin']:<18}{r['lengths']:>8}{r['pairs']:>7}" + "".join(f"{r[k]:>12.3f}" for k in sources))
    write_json(args.json, {"per_pair": str(args.per_pair), "run_dir": str(args.run_dir), "rows": rows})


if __name__ == "__main__":
    main()
