"""The rows of the report: success per row pooled over its seeds, with each row's labels."""

from __future__ import annotations

from pathlib import Path

from pipeline.report.labels import read_json, stage_complete

ROW_ORDER = ("nominal", "robust", "best_of_n", "oracle", "filtering")


def collect_rows(run_dir: Path, order: list[str], confidence: float, experiment: str = "policy_improvement") -> dict:
    """Success per row pooled over its seeds (only complete evaluate stages count)."""
    from pipeline.evaluation import wilson_interval
    from pipeline.experiments import experiment_dir

    rows: dict[str, dict] = {}
    root = experiment_dir(run_dir, experiment)
    if root.is_dir():
        names = [m for m in order if (root / m).is_dir()]
        names += sorted(p.name for p in root.iterdir() if p.is_dir() and p.name not in names)
        for m in names:
            per_seed, k, n, modes = {}, 0, 0, {}
            seed_dirs = sorted((p for p in (root / m).iterdir() if p.name.startswith("seed")),
                               key=lambda p: int(p.name[4:]) if p.name[4:].isdigit() else 10**9)
            for sd in seed_dirs:
                ev = sd / "evaluate"
                met = read_json(ev / "metrics.json") if stage_complete(ev) else None
                if met is None:
                    continue
                per_seed[sd.name[4:]] = met["success_rate"]
                k, n = k + int(met["successes"]), n + int(met["n"])
                for mode, c in met.get("failure_modes", {}).items():
                    modes[mode] = modes.get(mode, 0) + int(c)
            if n == 0:
                continue
            label_dir = _label_dir(run_dir, root / m, seed_dirs)
            lo, hi = wilson_interval(k, n, confidence)
            rows[m] = {"success_rate": k / n, "ci_low": lo, "ci_high": hi, "n": n, "successes": k,
                       "seeds": [int(s) for s in per_seed], "per_seed": per_seed, "failure_modes": modes,
                       "labels": read_json(label_dir / "metrics.json") if label_dir else None,
                       "label_summary": read_json(label_dir / "summary.json") if label_dir else None,
                       "label_dir": str(label_dir.relative_to(run_dir)) if label_dir else None}
    elif stage_complete(run_dir / "evaluate"):
        met = read_json(run_dir / "evaluate" / "metrics.json")
        name = met.get("weighting", "policy")
        rows[name] = {"success_rate": met["success_rate"], "ci_low": met["ci_low"], "ci_high": met["ci_high"],
                      "n": met["n"], "successes": met["successes"], "seeds": [met.get("policy_seed", 0)],
                      "per_seed": {str(met.get("policy_seed", 0)): met["success_rate"]},
                      "failure_modes": met.get("failure_modes", {}),
                      "labels": read_json(run_dir / "label" / "metrics.json"),
                      "label_summary": read_json(run_dir / "label" / "summary.json"), "label_dir": "label"}
    return rows


def collect_designs(run_dir: Path, designs: dict, order: list[str], confidence: float) -> dict:
    """``experiment=demo_design``: per design with an evaluated job, its demos (number, risky
    share, the risky line's clearance, each kind's mean ground-truth ``p_collision``) and its rows
    (:func:`collect_rows`)."""
    import pandas as pd

    from pipeline.experiments import design_dir
    from pipeline.sim.demonstrator import RISKY_CLEARANCE

    out: dict[str, dict] = {}
    for d, settings in designs.items():
        ddir = design_dir(run_dir, d)
        rows = collect_rows(ddir, order, confidence, experiment="demo_design")
        if not rows:
            continue
        sim = ddir / "simulate" if stage_complete(ddir / "simulate") else run_dir / "simulate"  # reused: the base's
        gt = pd.read_parquet(sim / "ground_truth" / "demos.parquet")
        sim_cfg = (read_json(sim / "manifest.json") or {}).get("config", {}).get("simulate", {})
        out[d] = {"settings": list(settings), "demos": int(len(gt)), "risky_share": float((gt["kind"] == "risky").mean()),
                  # an option at its default is left out of the stage config
                  "risky_clearance": float(sim_cfg.get("risky_clearance", RISKY_CLEARANCE)),
                  "p_collision_by_kind": {k: float(v) for k, v in gt.groupby("kind")["p_collision"].mean().items()},
                  "rows": rows}
    return out


def endpoint_gaps(designs: dict, row: str = "nominal") -> list[dict]:
    """Per number of demos and risky line with a design of robust demos only (risky share 0) and
    one of risky demos only (share 1), both with ``row`` evaluated: the two policies' success and
    their gap. The mixes measured lie between the two, so the gap is about the most room (oracle
    minus nominal) a mix of that size can have (a weighting can still pick the safer demos of
    one kind: the 100% risky design's Best-of-N beats its Nominal)."""
    out = []
    for n, c in sorted({(d["demos"], d["risky_clearance"]) for d in designs.values()}):
        ends = {d["risky_share"]: d["rows"][row] for d in designs.values()
                if (d["demos"], d["risky_clearance"]) == (n, c) and d["risky_share"] in (0.0, 1.0) and row in d["rows"]}
        if len(ends) == 2:
            both = compare({"robust_only": ends[0.0], "risky_only": ends[1.0]}, "robust_only", "risky_only")
            out.append({"demos": n, "risky_clearance": c, "row": row, "robust_only": ends[0.0]["success_rate"],
                        "risky_only": ends[1.0]["success_rate"], "gap": both["difference"],
                        "intervals_overlap": both["intervals_overlap"]})
    return out


def _label_dir(run_dir: Path, row_dir: Path, seed_dirs: list[Path]) -> Path | None:
    """The label stage a row's fine-tuning read: its own, or the base run's when the row's
    labelling is the base run's (found through the finetune manifest's input run id)."""
    for sd in seed_dirs:
        man = read_json(sd / "finetune" / "manifest.json") or {}
        want = man.get("inputs", {}).get("stage:label")
        for cand in (row_dir / "label", run_dir / "label"):
            if want and (read_json(cand / "manifest.json") or {}).get("run_id") == want:
                return cand
    return None


def compare(rows: dict, a: str = "robust", b: str = "nominal") -> dict | None:
    if a not in rows or b not in rows:
        return None
    ra, rb = rows[a], rows[b]
    return {"rows": [a, b], "difference": ra["success_rate"] - rb["success_rate"],
            "intervals_overlap": not (ra["ci_low"] > rb["ci_high"] or rb["ci_low"] > ra["ci_high"])}
