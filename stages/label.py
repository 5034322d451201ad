"""``stage=label``: robust (1.0) / risky (0.1) labels from the steered imaginations, and weights.

An episode is risky when the critic's score of its worst-case steered imagination
(``steer/episodes.parquet``: ``best_score``) exceeds ``weighting.threshold`` (null: the
data card's ``failure.threshold``; for a VLM, log-odds 0). ``weighting.labels=oracle``
(simulated data only) labels from the ground truth instead: risky when the Monte Carlo
failure probability exceeds ``weighting.oracle_p_fail``. The ground truth is that of the
event the critic scores (``weighting.ground_truth=collision``: ``p_collision``, entering the
disc) unless ``weighting.ground_truth=task`` (``p_fail``: also leaving the arena, time-outs).
Writes:

- ``labels.parquet``: episode_index, task, nominal_score, steered_score, risky, weight,
  method, seed, source (``steered``, ``oracle`` with ``weighting.labels=oracle``, or
  ``override``: the verdict comes from ``label.overrides``, a reviewer's CSV of
  ``episode_index, risky``, and the weight follows it);
- ``weights.parquet``: index (the dataset's global frame index), episode_index, weight
  (LeRobot's static per-frame sample-weight schema; ``pipeline.weighting.EpisodeWeighter``
  serves it as a ``lerobot.utils.sample_weighting.SampleWeighter``);
- ``summary.json`` (counts, threshold, weights) and ``scores.png`` (score histogram);
- ``metrics.json``: with the simulator's dataset (neither ``dataset.root`` nor ``dataset.repo_id``
  set), ``risky_gt_fail_mean`` / ``robust_gt_fail_mean``
  (mean Monte Carlo failure probability of the demos labelled risky / robust), ``auroc``
  (steered score against "ground-truth failure probability > weighting.oracle_p_fail") and
  ``ground_truth_event`` / ``ground_truth_column``, the failure event they compare with; and the
  imagination against the ground truth (:func:`imagined_vs_true`): ``nominal_fail_fraction`` beside
  ``gt_fail_mean``, ``demo_fail_prob_mae`` / ``demo_fail_prob_spearman`` (from the
  ``steering.fail_prob_samples`` nominal imaginations per demo of ``stage=steer``).

The source dataset is only read.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    import numpy as np
    import pandas as pd

    from pipeline.data import is_simulated_dataset
    from pipeline.data.cards import load_card
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.weighting import LABELS, WEIGHTS, check_weights, frame_weights
    from pipeline.config import GROUND_TRUTH_COLUMNS

    w = cfg.weighting
    gt_col = GROUND_TRUTH_COLUMNS[w.ground_truth]
    card = load_card(cfg.dataset.card)
    threshold = float(card.failure.threshold if w.threshold is None else w.threshold)
    steer = pd.read_parquet(ctx.inputs["steer"] / "episodes.parquet")
    episodes = pd.read_parquet(ctx.inputs["ingest"] / "episodes.parquet")
    overrides = cfg.label.overrides
    if overrides is not None:  # a reviewer's corrections: checked before anything is written
        from pipeline.label_overrides import apply_overrides, check_known, read_overrides

        try:
            check_known(read_overrides(overrides), episodes["episode_index"], overrides)
        except ValueError as e:
            raise UserError(str(e)) from None
    sim_dir = ctx.stage_dir("simulate")
    gt_path = (sim_dir or ctx.run_dir.stage_dir("simulate")) / "ground_truth" / "demos.parquet"
    # the simulator's ground truth describes the demos only when they are the simulator's (the
    # rule the DAG uses); a user dataset (dataset.root or dataset.repo_id) is never compared with it
    has_gt = is_simulated_dataset(cfg) and gt_path.exists()
    method = steer["method"]
    if w.labels == "oracle":
        if not has_gt:
            raise UserError("weighting.labels=oracle needs the simulator's ground truth (the embedded dataset); "
                            "use weighting.labels=steered for your own data")
        p_fail = steer[["episode_index"]].merge(pd.read_parquet(gt_path)[["episode_index", gt_col]],
                                                on="episode_index", how="left")[gt_col].to_numpy()
        risky = p_fail > w.oracle_p_fail
        method = pd.Series(["oracle"] * len(steer))
    else:
        risky = steer["best_score"].to_numpy() > threshold
    source = np.full(len(steer), w.labels, dtype=object)  # steered (or oracle), or override
    if overrides is not None:
        risky, source = apply_overrides(overrides, steer["episode_index"], risky, w.labels)
    labels = pd.DataFrame({
        "episode_index": steer["episode_index"].astype(np.int64),
        "task": steer["task"],
        "nominal_score": steer["nominal_score"].astype(float),
        "steered_score": steer["best_score"].astype(float),
        "risky": risky,
        "weight": np.where(risky, w.risky_weight, w.robust_weight).astype(float),
        "method": method.to_numpy(),
        "seed": steer["seed"].astype(np.int64),
        "source": source,
    }).sort_values("episode_index").reset_index(drop=True)
    try:
        weights = frame_weights(episodes, labels)
        check_weights(weights["weight"], "label")
    except ValueError as e:
        raise UserError(str(e)) from None
    write_parquet(labels, ctx.out / LABELS)
    write_parquet(weights, ctx.out / WEIGHTS)
    n_risky = int(labels["risky"].sum())
    summary = {
        "episodes": int(len(labels)), "risky": n_risky, "robust": int(len(labels) - n_risky),
        "threshold": threshold, "robust_weight": float(w.robust_weight), "risky_weight": float(w.risky_weight),
        "frames": int(len(weights)), "frames_risky": int(weights["episode_index"].isin(
            labels.loc[labels["risky"], "episode_index"]).sum()),
        "method": str(labels["method"].iloc[0]) if len(labels) else None,
        "weighting": w.name,
    }
    if overrides is not None:
        summary["overridden"] = int((labels["source"] == "override").sum())
    atomic_write_json(ctx.out / "summary.json", summary)
    _histogram(labels, threshold, ctx.out / "scores.png")

    metrics: dict = {"threshold": threshold, "risky": n_risky, "episodes": int(len(labels))}
    if has_gt:
        gt = pd.read_parquet(gt_path)
        gt = gt[[c for c in ("episode_index", gt_col, "kind") if c in gt.columns]].rename(columns={gt_col: "p_gt"})
        m = labels.merge(gt, on="episode_index")
        truth = m["p_gt"].to_numpy() > w.oracle_p_fail
        metrics.update({
            # the ground truth these metrics compare with: the failure event and its column
            "ground_truth_event": w.ground_truth, "ground_truth_column": gt_col,
            "risky_gt_fail_mean": _mean(m.loc[m["risky"], "p_gt"]),
            "robust_gt_fail_mean": _mean(m.loc[~m["risky"], "p_gt"]),
            "auroc": auroc(m["steered_score"].to_numpy(), truth),
            "auroc_nominal": auroc(m["nominal_score"].to_numpy(), truth),
            "gt_positives": int(truth.sum()),
            "oracle_p_fail": float(w.oracle_p_fail),
            "label_accuracy": float((m["risky"].to_numpy() == truth).mean()),
        })
        metrics.update(imagined_vs_true(steer, m))
        if "kind" in m.columns:
            metrics["risky_fraction_by_kind"] = {k: float(v) for k, v in m.groupby("kind")["risky"].mean().items()}
    atomic_write_json(ctx.out / "metrics.json", metrics)
    from pipeline.training.tracking import Tracker

    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"weighting": w, "threshold": threshold})
    tracker.table("labels", labels)
    tracker.summary({k: v for k, v in {**summary, **metrics}.items() if isinstance(v, (int, float, str, bool))})
    tracker.finish()
    msg = f"[label] {n_risky} of {len(labels)} episodes risky (threshold {threshold:g}; weights {w.risky_weight:g} / " \
          f"{w.robust_weight:g})"
    if overrides is not None:
        msg += f"; {summary['overridden']} verdicts from {overrides}"
    if "auroc" in metrics:
        msg += (f"; ground truth: mean failure probability risky {_fmt(metrics['risky_gt_fail_mean'])} vs robust "
                f"{_fmt(metrics['robust_gt_fail_mean'])}, AUROC {_fmt(metrics['auroc'])}")
    print(msg)
    return {**summary, **{k: v for k, v in metrics.items() if k in ("auroc", "risky_gt_fail_mean",
                                                                       "robust_gt_fail_mean")}}


def imagined_vs_true(steer, m) -> dict:
    """The imagination against the ground truth ``m.p_gt``, per demo: the nominal imagination's
    failing share (``nominal_fail_fraction``) beside the demos' mean true probability, and where
    steer sampled it (``steering.fail_prob_samples``), the imagined failure probability's MAE and
    Spearman correlation with the true one."""
    import numpy as np
    from scipy.stats import spearmanr

    j = m[["episode_index", "p_gt"]].merge(steer, on="episode_index")
    out = {"nominal_fail_fraction": float(j["nominal_fails"].mean()), "gt_fail_mean": float(j["p_gt"].mean())}
    if "nominal_fail_prob" in j.columns and j["nominal_fail_prob"].notna().all() and len(j):
        fp, pt = j["nominal_fail_prob"].to_numpy(float), j["p_gt"].to_numpy(float)
        rho = float(spearmanr(fp, pt).statistic) if fp.std() > 0 and pt.std() > 0 else None
        out.update({"demo_fail_prob_mae": float(np.abs(fp - pt).mean()), "demo_fail_prob_spearman": rho,
                    "demo_fail_prob_mean_model": float(fp.mean())})
    return out


def auroc(score, truth) -> float | None:
    """Area under the ROC curve of ``score`` for the boolean ``truth`` (ties count half)."""
    import numpy as np
    from scipy.stats import rankdata

    truth = np.asarray(truth, dtype=bool)
    n1, n0 = int(truth.sum()), int((~truth).sum())
    if n1 == 0 or n0 == 0:
        return None
    r = rankdata(score)
    return float((r[truth].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _mean(x) -> float | None:
    return float(x.mean()) if len(x) else None


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _histogram(labels, threshold: float, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.hist(labels["nominal_score"], bins=30, alpha=0.6, label="nominal")
    ax.hist(labels["steered_score"], bins=30, alpha=0.6, label="steered")
    ax.axvline(threshold, color="k", ls="--", lw=0.8, label=f"threshold {threshold:g}")
    ax.set_xlabel("critic score (> threshold: risky)")
    ax.set_ylabel("episodes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
