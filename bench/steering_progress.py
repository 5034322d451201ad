"""Diagnostic: how far steering moves each demo's score, against how far it has to go.

    python bench/steering_progress.py --steer R/steer/episodes.parquet \
        --ground-truth R/simulate/ground_truth/demos.parquet [--threshold 0] [--oracle-p 0.1] [--json OUT.json]

Reads only files (no model): ``stage=steer``'s episodes table and the simulator's ground
truth of the demos. Splits the demos by the ground truth (``p_collision`` above ``--oracle-p``:
truly risky, the oracle's rule) and gives for each group:

- how often the nominal imagination fails, the steered one fails, steering turns a
  non-failing nominal into a failure (``found``) and a failing nominal into a non-failing
  steered result (``lost``);
- the score gain of the optimisation (last iteration's score minus the first's) and, for the
  demos whose nominal imagination does not fail, the gap to the threshold (threshold minus
  the nominal score): steering can flip a verdict only where the gain reaches the gap;
- the imagined failure probability ``q`` (``nominal_fail_prob``: the failing share of
  independent nominal imaginations, ``steering.fail_prob_samples`` of them) and the chance
  that Best-of-N with ``N`` generations finds a failure if its samples were those,
  ``1 - (1 - q)^N`` (``N``: the steering iterations, the same budget).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from common import finish, steer_truth_parser, with_ground_truth


def _median(x) -> float | None:
    x = np.asarray(list(x), dtype=float)
    return float(np.median(x)) if len(x) else None


def progress(steer: pd.DataFrame, truth: pd.DataFrame, threshold: float = 0.0, oracle_p: float = 0.1) -> dict:
    """The per-group figures described in the module docstring."""
    d = with_ground_truth(steer, truth[["episode_index", "p_collision"]])
    n_gen = len(d["scores"].iloc[0])
    scores = np.stack([np.asarray(s, dtype=float) for s in d["scores"]])
    d = d.assign(gain=scores[:, -1] - scores[:, 0], gap=threshold - d["nominal_score"],
                 truly_risky=d["p_collision"] > oracle_p)
    out = {"episodes": len(d), "threshold": threshold, "oracle_p": oracle_p, "generations": n_gen, "groups": {}}
    for name, g in (("truly_risky", d[d["truly_risky"]]), ("truly_robust", d[~d["truly_risky"]])):
        not_failing = g[~g["nominal_fails"]]
        q = g["nominal_fail_prob"].astype(float) if g["nominal_fail_prob"].notna().all() else None
        out["groups"][name] = {
            "demos": len(g),
            "mean_p_collision": float(g["p_collision"].mean()) if len(g) else None,
            "nominal_fails": int(g["nominal_fails"].sum()),
            "steered_fails": int(g["steered_fails"].sum()),
            "found": int((g["steered_fails"] & ~g["nominal_fails"]).sum()),
            "lost": int((~g["steered_fails"] & g["nominal_fails"]).sum()),
            "ended_below_nominal": int((g["best_score"] < g["nominal_score"]).sum()),
            "median_gain": _median(g["gain"]),
            "max_gain": float(g["gain"].max()) if len(g) else None,
            "median_gap_of_non_failing": _median(not_failing["gap"]),
            "non_failing_whose_gain_reaches_the_gap": int((not_failing["gain"] >= not_failing["gap"]).sum()),
            "non_failing": len(not_failing),
            "mean_imagined_fail_prob": None if q is None else float(q.mean()),
            "expected_best_of_n_finds": None if q is None else float((1 - (1 - q) ** n_gen).sum()),
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = steer_truth_parser(__doc__.splitlines()[0])
    ap.add_argument("--threshold", type=float, default=0.0, help="the critic's failure threshold")
    ap.add_argument("--oracle-p", type=float, default=0.1, help="true p above which a demo is risky")
    args = ap.parse_args(argv)
    res = progress(pd.read_parquet(args.steer), pd.read_parquet(args.ground_truth), args.threshold, args.oracle_p)
    return finish(res, args.steer, args.json, indent=2)


if __name__ == "__main__":
    main()
