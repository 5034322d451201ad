"""``stage=evaluate``, ``experiment=policy_improvement`` (hydra sweep over a shared base run), ``stage=report``."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest

from conftest import run_cli
from pipeline.evaluation import episode_streams, wilson_interval
from pipeline.sim.dubins import DubinsParams

SMOKE = ["profile=smoke", "evaluate.episodes=24", "evaluate.videos=1"]
ROWS = ["nominal", "robust", "best_of_n", "oracle", "filtering"]


def test_wilson_interval_textbook_values():
    # all failures / all successes: the closed forms z^2 / (n + z^2) and n / (n + z^2)
    z2 = 1.959963984540054**2
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z2 / (10 + z2), rel=1e-9)
    lo, hi = wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(10 / (10 + z2), rel=1e-9)
    lo, hi = wilson_interval(30, 100)
    assert lo < 0.3 < hi and (lo, hi) == pytest.approx((0.2189, 0.3958), abs=5e-4)
    # symmetric in successes <-> failures, narrower with more data and with lower confidence
    a, b = wilson_interval(7, 20), wilson_interval(13, 20)
    assert a[0] == pytest.approx(1 - b[1]) and a[1] == pytest.approx(1 - b[0])
    assert np.diff(wilson_interval(300, 1000)) < np.diff(wilson_interval(30, 100))
    assert np.diff(wilson_interval(30, 100, 0.8)) < np.diff(wilson_interval(30, 100, 0.95))


def test_evaluation_episodes_depend_only_on_the_evaluation_seed():
    p = DubinsParams()
    s1, f1 = episode_streams(5, 50, p)
    s2, f2 = episode_streams(5, 50, p)
    s3, f3 = episode_streams(6, 50, p)
    assert np.array_equal(s1, s2) and np.array_equal(f1, f2)
    assert not np.array_equal(s1, s3) and not np.array_equal(f1, f3)
    assert f1.shape == (50, p.max_steps) and abs((f1 == -1).mean() - p.flip_prob) < 0.03


@pytest.fixture(scope="module")
def experiment(smoke_trained, tmp_path_factory):
    """``experiment=policy_improvement`` (seeds 0 and 1) on a copy of the session's trained smoke run."""
    run_dir = tmp_path_factory.mktemp("exp") / "run"
    shutil.copytree(smoke_trained[0], run_dir)
    proc = run_cli("run", "experiment=policy_improvement", f"run_dir={run_dir}", *SMOKE, "experiment.seeds=[0,1]",
                   check=True, timeout=900)
    return run_dir, proc


def _job(run_dir, row, seed=None):
    d = run_dir / "experiments" / "policy_improvement" / row
    return d if seed is None else d / f"seed{seed}"


def test_experiment_runs_every_row_and_seed_on_shared_upstream(experiment):
    run_dir, proc = experiment
    for row in ROWS:
        for seed in (0, 1):
            job = _job(run_dir, row, seed)
            m = json.loads((job / "evaluate" / "metrics.json").read_text())
            assert m["n"] == 24 and 0 <= m["ci_low"] <= m["success_rate"] <= m["ci_high"] <= 1
            assert m["policy_seed"] == seed
            assert json.loads((job / "finetune" / "metrics.json").read_text())["seed"] == seed
            # the world model, critic and steering are the base run's, never recomputed per job
            assert not any((job / s).exists() for s in ("simulate", "train_world_model", "train_critic", "steer"))
            man = json.loads((job / "finetune" / "manifest.json").read_text())
            label_man = json.loads((_job(run_dir, row) / "label" / "manifest.json").read_text())
            assert man["inputs"]["stage:label"] == label_man["run_id"]  # the row's labels, shared by its seeds
    base_steer = json.loads((run_dir / "steer" / "manifest.json").read_text())["run_id"]
    for row in ("robust", "oracle", "filtering", "nominal"):
        assert json.loads((_job(run_dir, row) / "label" / "manifest.json").read_text())["inputs"]["stage:steer"] \
            == base_steer
    # Best-of-N steers differently: its own steer stage, in its row folder
    bon = pd.read_parquet(_job(run_dir, "best_of_n") / "steer" / "episodes.parquet")
    assert set(bon["method"]) == {"best_of_n"}
    assert proc.stdout.count("[policy_improvement] job ") == len(ROWS) * 2


def test_rows_label_and_weight_as_configured(experiment):
    run_dir, _ = experiment
    gt = pd.read_parquet(run_dir / "simulate" / "ground_truth" / "demos.parquet")
    steer = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    lab = {row: pd.read_parquet(_job(run_dir, row) / "label" / "labels.parquet") for row in ROWS}
    assert (lab["nominal"]["weight"] == 1.0).all()
    r = lab["robust"].merge(steer, on="episode_index")
    assert (r["risky"] == (r["best_score"] > 0)).all()
    assert (lab["robust"]["weight"] == np.where(lab["robust"]["risky"], 0.1, 1.0)).all()
    assert (lab["filtering"]["risky"] == lab["robust"]["risky"]).all()
    assert (lab["filtering"]["weight"] == np.where(lab["filtering"]["risky"], 0.0, 1.0)).all()
    o = lab["oracle"].merge(gt, on="episode_index")
    # the oracle labels from the ground truth of the critic's event (weighting.ground_truth=collision)
    assert (o["risky"] == (o["p_collision"] > 0.1)).all() and set(o["method"]) == {"oracle"}
    fin = json.loads((_job(run_dir, "nominal", 0) / "finetune" / "metrics.json").read_text())
    assert fin["weighting"] == "uniform"


def test_every_row_meets_the_same_episodes(experiment):
    run_dir, _ = experiment
    cols = ["start_x", "start_y", "start_theta"]
    ref = pd.read_parquet(_job(run_dir, "nominal", 0) / "evaluate" / "episodes.parquet")[cols]
    for row in ROWS:
        for seed in (0, 1):
            ep = pd.read_parquet(_job(run_dir, row, seed) / "evaluate" / "episodes.parquet")
            pd.testing.assert_frame_equal(ep[cols], ref)
            assert set(ep["outcome"]) <= {"success", "collision", "out_of_bounds", "timeout"}
            assert (ep["success"] == (ep["outcome"] == "success")).all()


@pytest.mark.slow
def test_summary_pools_seeds_and_the_report_renders(experiment):
    run_dir, proc = experiment
    rep = run_dir / "report"
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["rows"] == ROWS and set(summary["methods"]) == set(ROWS)
    for row in ROWS:
        s = summary["methods"][row]
        mets = [json.loads((_job(run_dir, row, k) / "evaluate" / "metrics.json").read_text()) for k in (0, 1)]
        assert s["n"] == 48 and s["seeds"] == [0, 1]
        assert s["successes"] == sum(m["successes"] for m in mets)
        assert (s["ci_low"], s["ci_high"]) == pytest.approx(wilson_interval(s["successes"], 48))
    c = summary["comparison"]
    assert c["difference"] == pytest.approx(summary["methods"]["robust"]["success_rate"]
                                            - summary["methods"]["nominal"]["success_rate"])
    html = (rep / "report.html").read_text()
    md = (rep / "report.md").read_text()
    links = re.findall(r"(?:src|href)='([^']+)'", html)
    assert {"success.png", "scores.png", "weights.png"} <= set(links)
    assert any(link.endswith(".mp4") for link in links)
    for link in links:
        assert (rep / link).resolve().is_file(), link
    for link in re.findall(r"\]\(([^)]+)\)", md):
        assert (rep / link).resolve().is_file(), link
    assert "report.html" in proc.stdout
    # rerunning the report reads the same files and gives the same numbers
    before = (rep / "summary.json").read_text()
    run_cli("run", "stage=report", "experiment=policy_improvement", f"run_dir={run_dir}", *SMOKE,
            "experiment.seeds=[0,1]", check=True)
    assert (rep / "summary.json").read_text() == before


def test_jobs_are_wandb_runs_of_one_group(experiment):
    run_dir, _ = experiment
    for row in ("nominal", "robust"):
        runs = list((_job(run_dir, row, 1) / "wandb").glob("offline-run-*/*.wandb"))
        assert len(runs) == 2  # finetune and evaluate
        for r in runs:
            data = r.read_bytes()
            assert b"policy_improvement" in data and f"{row}/seed1".encode() in data


# what each weighting-ablation row changes from robust's job config (one thing each)
ABLATION = {"filtering": {"risky_weight": 0.0}, "risky_w03": {"risky_weight": 0.3}, "risky_w1": {"risky_weight": 1.0},
            "loss_only": {"sampling": False}, "sampling_only": {"loss": False}, "threshold_low": {"threshold": -0.5},
            "threshold_high": {"threshold": 0.5}}


def test_each_weighting_ablation_row_changes_one_setting_of_robust():
    from dataclasses import asdict

    from pipeline.compose import compose, groups
    from pipeline.experiments import job_overrides

    exp = compose(["experiment=weighting_ablation"]).experiment
    assert exp.name == "policy_improvement" and exp.rows == ["nominal", "robust", *ABLATION]
    assert compose(["experiment=policy_improvement"]).experiment.rows == ROWS

    def job(row):
        cfg = compose(job_overrides([], [], exp.methods[row], exp.name, row, 0, set(groups())))
        return cfg, asdict(cfg.weighting)

    base_cfg, base = job("robust")
    for row, change in ABLATION.items():
        cfg, w = job(row)
        assert {k: v for k, v in w.items() if base[k] != v} == change, row
        assert cfg.steering == base_cfg.steering and cfg.policy == base_cfg.policy  # StressDream's labels, one policy


def test_weighting_ablation_rows_run_beside_the_experiments_and_the_report_tables_them(experiment, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(experiment[0], run_dir)
    proc = run_cli("run", "experiment=weighting_ablation", f"run_dir={run_dir}", *SMOKE, "experiment.seeds=[0]",
                   "experiment.rows=[robust,loss_only,threshold_high]", check=True)
    assert proc.stdout.count("[finetune] running") == 2  # robust/seed0 is the policy_improvement job's, reused
    steer = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    high = pd.read_parquet(_job(run_dir, "threshold_high") / "label" / "labels.parquet").merge(steer, on="episode_index")
    assert (high["risky"] == (high["best_score"] > 0.5)).all()
    fin = json.loads((_job(run_dir, "loss_only", 0) / "finetune" / "metrics.json").read_text())
    assert fin["loss_weighted"] and not fin["sampling_weighted"]
    summary = json.loads((run_dir / "report" / "summary.json").read_text())
    abl = summary["ablations"]
    assert {"robust", "loss_only", "threshold_high"} <= set(abl) and abl["robust"]["minus_robust"] == 0
    assert abl["threshold_high"]["overrides"] == "weighting=robust weighting.threshold=0.5"
    assert abl["loss_only"]["minus_robust"] == pytest.approx(
        summary["methods"]["loss_only"]["success_rate"] - summary["methods"]["robust"]["success_rate"])
    assert "## Weighting ablations" in (run_dir / "report" / "report.md").read_text()


def test_demo_design_runs_every_design_on_one_world_model_and_tables_them(smoke_trained, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(smoke_trained[0], run_dir)
    designs = ["+experiment.designs.few=['simulate.demos_robust=0','simulate.demos_risky=3']",  # one expert's only
               "+experiment.designs.many=['simulate.demos_robust=3','simulate.demos_risky=3','simulate.risky_clearance=0.0']",
               "experiment.run_designs=[few,many]"]
    proc = run_cli("run", "experiment=demo_design", f"run_dir={run_dir}", *SMOKE, "experiment.seeds=[0]",
                   "experiment.rows=[oracle]", *designs, check=True)
    # the world model and critic are the base run's: never retrained for a design
    assert "[train_world_model] running" not in proc.stdout and "[train_critic] running" not in proc.stdout
    assert proc.stdout.count("[simulate] running") == 2 and proc.stdout.count("[steer] running") == 2
    root = run_dir / "experiments" / "demo_design"
    for d, n in (("few", 3), ("many", 6)):
        assert not (root / d / "train_world_model").exists()
        gt = pd.read_parquet(root / d / "simulate" / "ground_truth" / "demos.parquet")
        assert len(gt) == n
        o = pd.read_parquet(root / d / "experiments" / "demo_design" / "oracle" / "label" / "labels.parquet")
        o = o.merge(gt, on="episode_index")  # the oracle labels from the design's own ground truth
        assert len(o) == n and (o["risky"] == (o["p_collision"] > 0.1)).all()
    summary = json.loads((run_dir / "report" / "summary.json").read_text())
    got = summary["designs"]
    assert set(got) == {"few", "many"} and got["few"]["demos"] == 3 and got["many"]["risky_share"] == 0.5
    assert got["few"]["risky_share"] == 1.0 and set(got["few"]["p_collision_by_kind"]) == {"risky"}
    # the risky line: the default's 5-10 cm below the disc for few, 0-5 cm for many (gt: the last design's)
    assert got["few"]["risky_clearance"] == 0.05 and got["many"]["risky_clearance"] == 0.0
    below = -gt.loc[gt["kind"] == "risky", "knob_line_y"] - 0.25
    assert len(below) == 3 and ((below >= 0) & (below <= 0.05)).all(), below
    assert set(got["many"]["rows"]) == {"oracle"} and got["few"]["rows"]["oracle"]["n"] == 24
    assert got["many"]["rows"]["oracle"]["risky"] == int((gt["p_collision"] > 0.1).sum())  # gt: the last design's
    assert (run_dir / "report" / "designs.png").stat().st_size > 1000
    report = (run_dir / "report" / "report.md").read_text()
    assert "## Demo design" in report
    few = next(line for line in report.splitlines() if line.startswith("| few |"))
    assert "| n/a / " in few, few  # no robust demos in that design: no mean to show


@pytest.mark.reliability
def test_demo_design_on_a_base_run_without_simulator_parts_exits_2_and_says_how_to_fix_it(smoke_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(smoke_run, run_dir)
    man = run_dir / "simulate" / "manifest.json"
    m = json.loads(man.read_text())
    m.pop("parts")  # a simulate stage written before parts existed
    man.write_text(json.dumps(m))
    proc = run_cli("run", "experiment=demo_design", f"run_dir={run_dir}", "profile=smoke")
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1 and "predates per-dataset fingerprints" in line[0] and "stage=simulate" in line[0]
    assert not (run_dir / "train_world_model").exists() and not (run_dir / "experiments").exists()


@pytest.mark.reliability
def test_a_design_that_changes_more_than_the_demos_exits_2(tmp_path):
    proc = run_cli("run", "experiment=demo_design", f"run_dir={tmp_path / 'r'}", "profile=smoke",
                   "+experiment.designs.x=['sim.flip_prob=0.3']")
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1 and "'sim.flip_prob=0.3' is not a demo setting" in line[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_rerunning_the_experiment_reuses_every_job(experiment):
    run_dir, _ = experiment
    proc = run_cli("run", "experiment=policy_improvement", f"run_dir={run_dir}", *SMOKE, "experiment.seeds=[0,1]",
                   check=True)
    assert "[finetune] running" not in proc.stdout and "[evaluate] running" not in proc.stdout
    assert "[report] running" in proc.stdout


@pytest.mark.slow
def test_sweep_through_hydras_launcher_runs_the_same_jobs(experiment):
    """``pipeline sweep`` (hydra's basic launcher here; SLURM on a cluster) runs each (row, seed)
    job through the same job function: on the finished experiment every job reuses its stages."""
    run_dir, _ = experiment
    jobs = [(r, k) for r in ("robust", "nominal") for k in (0, 1)]
    before = {j: json.loads((_job(run_dir, *j) / "finetune" / "manifest.json").read_text())["run_id"] for j in jobs}
    proc = run_cli("sweep", "experiment=policy_improvement", f"run_dir={run_dir}", *SMOKE,
                   "experiment.method=robust,nominal", "policy.seed=0,1", check=True)
    assert "[finetune] running" not in proc.stdout and "[evaluate] running" not in proc.stdout
    assert proc.stdout.count("[sweep] job ") == 4
    for j in jobs:
        assert json.loads((_job(run_dir, *j) / "finetune" / "manifest.json").read_text())["run_id"] == before[j]
        assert json.loads((_job(run_dir, *j) / "job.json").read_text()) == {"row": j[0], "seed": j[1], "status": "done"}
    status = json.loads((run_dir / "experiments" / "policy_improvement" / "jobs.json").read_text())
    assert all(status[f"{r}/seed{k}"]["status"] == "done" for r, k in jobs) and len(status) == len(ROWS) * 2
    sweeps = list((run_dir / "experiments" / "policy_improvement" / ".sweeps").iterdir())
    assert len(sweeps) == 1 and sorted(p.name for p in sweeps[0].iterdir()) == ["0", "1", "2", "3", "multirun.yaml"]
    assert "[report] running" in proc.stdout and (run_dir / "report" / "report.html").is_file()


@pytest.mark.reliability
@pytest.mark.parametrize("args,words", [
    (["experiment=policy_improvment"], ["unknown experiment", "policy_improvement"]),
    (["experiment=policy_improvement", "stage=finetune"], ["drop stage=finetune"]),
    (["experiment=policy_improvement", "experiment.seeds=[]"], ["experiment.seeds is empty"]),
    (["weighting.labels=ground_truth"], ["weighting.labels", "oracle"]),
])
@pytest.mark.slow
def test_bad_experiment_input_exits_2_with_one_line(tmp_path, args, words):
    proc = run_cli("run", f"run_dir={tmp_path / 'r'}", "profile=smoke", *args)
    assert proc.returncode == 2, proc.stderr
    line = proc.stderr.strip().splitlines()
    assert len(line) == 1 and all(w in line[0] for w in words), proc.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_detection_experiment_reports_tpr_tnr_and_typicality(smoke_trained, tmp_path):
    run_dir = tmp_path / "det"
    shutil.copytree(smoke_trained[0], run_dir)  # the trained smoke run: detect and report run on it
    proc = run_cli("run", "experiment=detection", f"run_dir={run_dir}", "profile=smoke", "detect.pairs=4",
                   "detect.batch_size=4", "detect.methods=[nominal,stressdream]", "detect.ood_steps=20", check=True)
    det = json.loads((run_dir / "detect" / "metrics.json").read_text())
    summary = json.loads((run_dir / "report" / "summary.json").read_text())
    assert set(summary["detection"]) == {"nominal", "stressdream"}
    for m in ("nominal", "stressdream"):
        assert summary["detection"][m]["tpr"] == det["methods"][m]["tpr"]
        assert summary["detection"][m]["reachable_tnr"] == det["methods"][m]["reachable_tnr"]
        assert summary["detection"][m]["norm_logprob"] == det["methods"][m]["norm_logprob"]
    md = (run_dir / "report" / "report.md").read_text()
    assert "Failure detection" in md and "TNR, reachable" in md and "Typicality" in md and (run_dir / "report" / "detection.png").is_file()
    assert summary["methods"] == {} and "report.html" in proc.stdout


def test_command_line_knobs_apply_to_every_row_and_the_row_wins():
    from pipeline.compose import compose, groups as _groups
    from pipeline.experiments import job_overrides, sweep

    jobs = sweep(["nominal", "robust"], [0, 2])
    assert jobs == [["experiment.method=nominal", "policy.seed=0"], ["experiment.method=nominal", "policy.seed=2"],
                    ["experiment.method=robust", "policy.seed=0"], ["experiment.method=robust", "policy.seed=2"]]
    base = compose(["experiment=policy_improvement"])
    user = ["experiment=policy_improvement", "weighting.risky_weight=0.3", "weighting.loss=false", "weighting=robust",
            "weighting.threshold=2.5", "stage=finetune"]
    cfgs = {}
    for job in jobs:
        row = job[0].split("=")[1]
        cfgs[(row, job[1])] = compose(job_overrides(user, job, base.experiment.methods[row], "policy_improvement", row,
                                                    int(job[1].split("=")[1]), set(_groups())))
    r = cfgs[("robust", "policy.seed=2")]
    assert (r.weighting.risky_weight, r.weighting.loss, r.weighting.threshold, r.policy.seed) == (0.3, False, 2.5, 2)
    assert r.log.group == "policy_improvement" and r.log.name == "robust/seed2" and r.stage is None
    n = cfgs[("nominal", "policy.seed=0")]  # the row's own settings win over the command line's
    assert n.weighting.name == "uniform" and n.weighting.risky_weight == 1.0 and n.policy.seed == 0


def test_the_design_plot_has_a_panel_per_axis_a_design_was_swept_on(tmp_path):
    from pipeline.report.plots import design_panels, plot_designs

    row = {"success_rate": 0.8, "ci_low": 0.75, "ci_high": 0.85}

    def design(n, share, clearance):
        return {"demos": n, "risky_share": share, "risky_clearance": clearance, "rows": {"nominal": row, "oracle": row}}

    sweep = {"a": design(40, 0.25, 0.05), "b": design(40, 0.5, 0.05), "c": design(120, 0.5, 0.05),
             "d": design(40, 0.5, 0.0), "e": design(40, 0.5, 0.025)}
    # 40 demos at the default line swept over the share; 40 demos at 50% over the line; 120 demos alone
    assert design_panels(sweep) == [("share", (40, 0.05)), ("line", (40, 0.5))]
    # designs that share no axis: one panel each
    assert design_panels({"c": sweep["c"], "d": sweep["d"]}) == [("share", (40, 0.0)), ("share", (120, 0.05))]
    plot_designs(sweep, tmp_path / "designs.png")
    assert (tmp_path / "designs.png").stat().st_size > 1000


def test_the_mix_endpoints_gap_needs_both_one_expert_designs_at_one_size_and_line():
    from pipeline.report.collect import endpoint_gaps

    def design(n, share, success, clearance=0.05):
        row = {"success_rate": success, "ci_low": success - 0.03, "ci_high": success + 0.03}
        return {"demos": n, "risky_share": share, "risky_clearance": clearance, "rows": {"nominal": row}}

    sweep = {"r0": design(40, 0.0, 0.96), "r50": design(40, 0.5, 0.76), "r100": design(40, 1.0, 0.71),
             "n120": design(120, 0.0, 0.97), "c0": design(40, 1.0, 0.6, clearance=0.0)}
    (gap,) = endpoint_gaps(sweep)  # 120 demos and the 0 m line have one endpoint each: no gap
    assert (gap["demos"], gap["risky_clearance"]) == (40, 0.05) and not gap["intervals_overlap"]
    assert gap["robust_only"] == 0.96 and gap["risky_only"] == 0.71 and abs(gap["gap"] - 0.25) < 1e-12
    assert endpoint_gaps(sweep, row="oracle") == []  # the row was not evaluated
    sweep["r100"]["rows"]["nominal"]["ci_high"] = 0.97
    assert endpoint_gaps(sweep)[0]["intervals_overlap"]
    sweep["r100"]["rows"]["nominal"] = {"success_rate": 0.999, "ci_low": 0.995, "ci_high": 1.0}  # risky-only above
    assert endpoint_gaps(sweep)[0]["gap"] < 0 and not endpoint_gaps(sweep)[0]["intervals_overlap"]
