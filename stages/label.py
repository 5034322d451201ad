"""``stage=label``: robust (1.0) / risky (0.1) labels from the steered imaginations, and weights.

The rule (:mod:`pipeline.weighting.labels`): an episode is risky when the critic's score of
its worst-case steered imagination exceeds ``weighting.threshold`` (null: the data card's
``failure.threshold``; for a VLM, log-odds 0); ``weighting.labels=oracle`` (simulated data)
labels from the ground truth of ``weighting.ground_truth`` (``collision``: ``p_collision``, the
event the critic scores; ``task``: ``p_fail``); ``label.overrides`` (a reviewer's CSV of
``episode_index, risky``) replaces verdicts. Writes ``labels.parquet`` (episode_index, task,
nominal_score, steered_score, risky, weight, method, seed, source), ``weights.parquet`` (index,
episode_index, weight: LeRobot's static per-frame sample-weight schema), ``summary.json``,
``scores.png`` and ``metrics.json`` (with the simulator's dataset: the labels and the
imagination against the ground truth). The source dataset is only read.
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    import pandas as pd

    from pipeline.config import GROUND_TRUTH_COLUMNS
    from pipeline.data import is_simulated_dataset
    from pipeline.data.cards import load_card
    from pipeline.errors import UserError
    from pipeline.rundir import atomic_write_json, write_parquet
    from pipeline.training.tracking import Tracker
    from pipeline.weighting import LABELS, WEIGHTS, check_weights, frame_weights
    from pipeline.weighting import labels as rule

    w, overrides = cfg.weighting, cfg.label.overrides
    gt_col = GROUND_TRUTH_COLUMNS[w.ground_truth]
    threshold = float(load_card(cfg.dataset.card).failure.threshold if w.threshold is None else w.threshold)
    steer = pd.read_parquet(ctx.inputs["steer"] / "episodes.parquet")
    episodes = pd.read_parquet(ctx.inputs["ingest"] / "episodes.parquet")
    if overrides is not None:  # a reviewer's corrections: checked before anything is written
        from pipeline.label_overrides import check_known, read_overrides

        try:
            check_known(read_overrides(overrides), episodes["episode_index"], overrides)
        except ValueError as e:
            raise UserError(str(e)) from None
    gt_path = (ctx.stage_dir("simulate") or ctx.run_dir.stage_dir("simulate")) / "ground_truth" / "demos.parquet"
    # the simulator's ground truth describes the demos only when they are the simulator's (the
    # rule the DAG uses); a user dataset (dataset.root or dataset.repo_id) is never compared with it
    has_gt = is_simulated_dataset(cfg) and gt_path.exists()
    p_oracle = None
    if w.labels == "oracle":
        if not has_gt:
            raise UserError("weighting.labels=oracle needs the simulator's ground truth (the embedded dataset); "
                            "use weighting.labels=steered for your own data")
        p_oracle = steer[["episode_index"]].merge(pd.read_parquet(gt_path)[["episode_index", gt_col]],
                                                  on="episode_index", how="left")[gt_col].to_numpy()
    labels = rule.label_episodes(steer, w, threshold, p_oracle, overrides)
    try:
        weights = frame_weights(episodes, labels)
        check_weights(weights["weight"], "label")
    except ValueError as e:
        raise UserError(str(e)) from None
    write_parquet(labels, ctx.out / LABELS)
    write_parquet(weights, ctx.out / WEIGHTS)
    summary = rule.summary_of(labels, weights, threshold, w, overrides is not None)
    atomic_write_json(ctx.out / "summary.json", summary)
    rule.histogram(labels, threshold, ctx.out / "scores.png")
    metrics: dict = {"threshold": threshold, "risky": summary["risky"], "episodes": int(len(labels))}
    if has_gt:
        metrics.update(rule.ground_truth_metrics(labels, steer, pd.read_parquet(gt_path), w, gt_col))
    atomic_write_json(ctx.out / "metrics.json", metrics)
    tracker = Tracker(cfg.log, ctx.run_dir.path, ctx.name, {"weighting": w, "threshold": threshold})
    tracker.table("labels", labels)
    tracker.summary({k: v for k, v in {**summary, **metrics}.items() if isinstance(v, (int, float, str, bool))})
    tracker.finish()
    msg = f"[label] {summary['risky']} of {len(labels)} episodes risky (threshold {threshold:g}; weights " \
          f"{w.risky_weight:g} / {w.robust_weight:g})"
    if overrides is not None:
        msg += f"; {summary['overridden']} verdicts from {overrides}"
    if "auroc" in metrics:
        msg += (f"; ground truth: mean failure probability risky {rule.fmt(metrics['risky_gt_fail_mean'])} vs "
                f"robust {rule.fmt(metrics['robust_gt_fail_mean'])}, AUROC {rule.fmt(metrics['auroc'])}")
    print(msg)
    return {**summary, **{k: v for k, v in metrics.items() if k in ("auroc", "risky_gt_fail_mean",
                                                                       "robust_gt_fail_mean")}}
