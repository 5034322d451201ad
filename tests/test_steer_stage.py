"""``stage=steer`` through the real CLI: outputs, kill-and-resume, two-process sharding."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import av
import numpy as np
import pandas as pd
import pytest
from conftest import kill_chain, run_cli

SMALL = ["profile=smoke", "log.wandb=disabled", "steering.batch_size=1"]


@pytest.fixture(scope="module")
def trained_run(smoke_trained, tmp_path_factory):
    """A copy of the session's trained smoke run (simulate, world model, critic)."""
    run_dir = tmp_path_factory.mktemp("steer") / "run"
    shutil.copytree(smoke_trained[0], run_dir)
    return run_dir


@pytest.fixture(scope="module")
def steered(trained_run, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("steered") / "run"
    shutil.copytree(trained_run, run_dir)
    proc = run_cli("run", "stage=steer", f"run_dir={run_dir}", *SMALL, check=True)
    return run_dir, proc


@pytest.fixture(scope="module")
def reference_labels(steered, tmp_path_factory):
    """``stage=label`` in one process on the steered run: the labels every variant must give."""
    run_dir = tmp_path_factory.mktemp("labelled_ref") / "run"
    shutil.copytree(steered[0], run_dir)
    run_cli("run", "stage=label", f"run_dir={run_dir}", *SMALL, check=True)
    return run_dir


def _same_labels(run_dir, reference):
    for name in ("labels.parquet", "weights.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(run_dir / "label" / name),
                                      pd.read_parquet(reference / "label" / name))


def _episodes(run_dir):
    return pd.read_parquet(run_dir / "steer" / "episodes.parquet")


def test_steer_writes_one_row_per_episode_with_videos_and_plot(steered):
    run_dir, proc = steered
    df = _episodes(run_dir)
    ingest = pd.read_parquet(run_dir / "ingest" / "episodes.parquet")
    assert sorted(df["episode_index"]) == sorted(ingest["episode_index"])
    for col in ("nominal_score", "best_score", "scores", "seed", "norm_logprob", "isotropy", "spectral",
                "wall_time_s", "task", "steered_fails"):
        assert col in df.columns
    assert all(len(s) == 4 for s in df["scores"])  # the smoke profile: 4 iterations (the Dubins preset 10)
    # the best iteration is at least the nominal one (float32: the nominal score comes from the
    # no-graph sampler, the iterations' from the sampler that keeps the graph)
    assert (df["best_score"] >= df["nominal_score"] - 1e-4 * np.maximum(1, df["nominal_score"].abs())).all()
    assert df["seed"].nunique() == len(df)
    lengths = dict(zip(ingest["episode_index"], ingest["length"]))
    for _, row in df.iterrows():
        with av.open(str(run_dir / "steer" / row["video"])) as f:
            frames = [fr for fr in f.decode(video=0)]
        assert len(frames) == lengths[row["episode_index"]] + 1  # first frame + one per action
        assert frames[0].width == 3 * 128 + 2 * 4 - (3 * 128 + 2 * 4) % 2
    assert (run_dir / "steer" / "scores.png").stat().st_size > 1000
    s = json.loads((run_dir / "steer" / "summary.json").read_text())
    assert s["episodes"] == len(df) and s["method"] == "stressdream"
    assert not list(run_dir.glob(".steer.resume*"))  # resume folder removed on success


@pytest.mark.reliability
@pytest.mark.slow
def test_label_killed_three_times_through_steer_ends_with_the_uninterrupted_labels(trained_run, steered,
                                                                                  reference_labels, tmp_path):
    """SIGKILL `stage=label` (which runs steer first) while it loads, between two of steer's
    chunks, and (in a run that resumed those chunks) after the last chunk before steer commits;
    the final labels, weights and steer results are those of an uninterrupted run. (Each kill is
    a fresh process that pays lerobot's import, ~11 s: one kill per distinct point, not one per
    chunk.)"""
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)

    def chunks():
        return len(list(run_dir.glob(".steer.resume/*/chunks/chunk_*.parquet")))

    def loading():
        return (run_dir / ".lock").exists() and time.sleep(1.0) is None

    def after(n):
        def point():
            return chunks() >= n
        point.__name__ = f"after_chunk_{n}"
        return point

    hits = kill_chain(["run", "stage=label", f"run_dir={run_dir}", *SMALL], [loading, after(2), after(4)])
    assert hits == ["loading", "after_chunk_2", "after_chunk_4"]
    assert not (run_dir / "steer").exists() and not (run_dir / "label").exists()  # nothing looks complete
    assert chunks() == 4
    run_cli("run", "stage=label", f"run_dir={run_dir}", *SMALL, check=True)
    _same_labels(run_dir, reference_labels)
    resumed, full = _episodes(run_dir), _episodes(steered[0])
    cols = ["episode_index", "seed", "nominal_score", "best_score", "norm_logprob", "isotropy", "spectral"]
    pd.testing.assert_frame_equal(resumed[cols], full[cols])
    np.testing.assert_array_equal(np.stack(resumed["scores"]), np.stack(full["scores"]))


@pytest.mark.reliability
@pytest.mark.slow
def test_two_processes_split_the_episodes_and_merge(trained_run, steered, reference_labels, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "29533",
           "-m", "pipeline", "run", "stage=label", f"run_dir={run_dir}", *SMALL]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    df = _episodes(run_dir)
    s = json.loads((run_dir / "steer" / "summary.json").read_text())
    assert s["processes"] == 2
    assert df["episode_index"].is_unique and len(df) == len(_episodes(steered[0]))
    full = _episodes(steered[0])
    np.testing.assert_allclose(df["best_score"], full["best_score"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(df["nominal_score"], full["nominal_score"], rtol=1e-4, atol=1e-4)
    assert proc.stdout.count("[steer] done") == 1  # rank 0 reports and commits
    # label (rank 0, from the merged steer results) gives the one-process labels and weights
    ref = pd.read_parquet(reference_labels / "label" / "labels.parquet")
    got = pd.read_parquet(run_dir / "label" / "labels.parquet")
    pd.testing.assert_frame_equal(got.drop(columns=["nominal_score", "steered_score"]),
                                  ref.drop(columns=["nominal_score", "steered_score"]))
    np.testing.assert_allclose(got["steered_score"], ref["steered_score"], rtol=1e-4, atol=1e-4)
    pd.testing.assert_frame_equal(pd.read_parquet(run_dir / "label" / "weights.parquet"),
                                  pd.read_parquet(reference_labels / "label" / "weights.parquet"))


@pytest.mark.slow
def test_detect_reports_every_method_against_the_monte_carlo_labels(trained_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(trained_run, run_dir)
    proc = run_cli("run", "stage=detect", f"run_dir={run_dir}", "detect.ood_steps=20", "detect.batch_size=3", *SMALL,
                   check=True)
    out = run_dir / "detect"
    # detect.pairs (100 by default) above the simulated pairs: every simulated pair, and a line that says so
    assert "detect.pairs=100 but simulate wrote" in proc.stdout
    m = json.loads((out / "metrics.json").read_text())
    names = {"nominal", "best_of_n", "stressdream", "stressdream_noreg", "classifier_guidance",
             "stressdream_no_norm", "stressdream_no_iso", "stressdream_no_spec"}
    assert names <= set(m["methods"])
    gt = pd.read_parquet(run_dir / "simulate" / "ground_truth" / "detection.parquet")
    assert m["pairs"] == len(gt) and m["positives"] == int(gt["label"].sum())
    pred = pd.read_parquet(out / "predictions.parquet")
    assert len(pred) == m["pairs"] * len(m["methods"])
    for name, v in m["methods"].items():
        for key in ("tpr", "tnr", "norm_logprob", "isotropy", "spectral", "ood"):
            assert key in v
        p = pred[pred["method"] == name]
        pos = p[p["label"]]
        if len(pos):
            assert v["tpr"] == pytest.approx(pos["steered_fails"].mean())
    table = (out / "detect.md").read_text()
    assert all(f"| {n} |" in table for n in names)
    assert (out / "detect.png").stat().st_size > 1000 and (out / "detect.csv").exists()
    # detection by rarity: every pair in one bin, the negatives' bin is 1 - TNR
    rarity = pd.read_csv(out / "by_rarity.csv")
    split = rarity["bin"].str.startswith("p = 0,")  # the p = 0 bin again, split by reachability
    assert rarity.loc[~split, "pairs"].sum() == m["pairs"] and m["by_rarity"]["pairs"] == rarity["pairs"].tolist()
    assert rarity["bin"][0] == "p = 0" and rarity["pairs"][0] == m["negatives"]
    assert rarity["bin"][1:3].tolist() == ["p = 0, a flip sequence fails", "p = 0, none found"]
    assert rarity["pairs"][1:3].sum() == m["negatives"]
    if m["negatives"]:
        assert rarity["stressdream"][0] == pytest.approx(1 - m["methods"]["stressdream"]["tnr"])
    assert "Detection by how rare" in table and (out / "by_rarity.png").stat().st_size > 1000
    # the paper's reachability label: every Monte Carlo positive, and the negatives a flip sequence fails
    reach = pd.read_parquet(out / "reachability.parquet").sort_values("pair")
    assert len(reach) == m["pairs"] and (reach["reach_label"].to_numpy() >= gt.sort_values("episode_index")["label"]
                                         .to_numpy().astype(bool)).all()
    assert m["reachable"]["positives"] == int(reach["reach_label"].sum()) == m["positives"] + m["reachable"][
        "monte_carlo_negatives_reachable"] and rarity["pairs"][1] == m["reachable"]["monte_carlo_negatives_reachable"]
    if m["negatives"]:  # the Monte Carlo TNR of flagging exactly the reachable pairs
        mc_neg = reach[~reach["pair"].isin(gt.loc[gt["label"].astype(bool), "episode_index"])]
        assert m["reachable"]["monte_carlo_tnr_ceiling"] == pytest.approx(1 - mc_neg["reach_label"].mean())
        assert f"scores TNR {m['reachable']['monte_carlo_tnr_ceiling']:.3f}" in table
        assert f"scores Monte Carlo TNR {m['reachable']['monte_carlo_tnr_ceiling']:.2f} at most" in proc.stdout
    p = pred[pred["method"] == "nominal"].merge(reach, on="pair", suffixes=("", "_r"))
    assert (p["reach_label"] == p["reach_label_r"]).all()
    if p["reach_label"].any():
        assert m["methods"]["nominal"]["reachable_tpr"] == pytest.approx(p.loc[p["reach_label"], "steered_fails"].mean())
    from pipeline.data.frames import load_frames
    from pipeline.sim.dubins import COLLISION, DubinsParams, first_event, rollout
    from pipeline.sim.reach import worst_case

    frames = load_frames(run_dir / "simulate" / "detection_eval", images=False)
    for e in reach.loc[reach["reach_label"] & reach["reach_margin"].notna(), "pair"]:  # its witness re-simulated
        s = frames.episode(int(e))
        init, a = frames.state[s][0].astype(float), frames.action[s][:, 0].astype(float)
        w = worst_case(init, a, DubinsParams())
        assert first_event(rollout(init[None], a[None], w.flips[None], DubinsParams()), DubinsParams(), False)[0][0] == COLLISION


def test_detection_calibration_diagnostic_runs_on_a_trained_run(trained_run, tmp_path, monkeypatch, capsys):
    """bench/detection_calibration.py: one row per non-empty bin, the four sources, the share
    of pairs with any failing sample never below the share of failing samples, and the same
    table as JSON; ``--sources`` runs a subset."""
    from conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "bench"))
    import detection_calibration

    def bench(*extra):  # its main() in this process: (exit code, stdout, stderr)
        monkeypatch.setattr(sys, "argv", ["detection_calibration.py", "--run-dir", str(trained_run), "--pairs", "4",
                                          "--samples", "2", *extra])
        code = 0
        try:
            detection_calibration.main()
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 1
            print(e.code, file=sys.stderr)
        out = capsys.readouterr()
        return subprocess.CompletedProcess([], code, out.out, out.err)

    proc = bench("--json", str(tmp_path / "cal.json"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("4 detection pairs, 2 samples") and "critic+ae" in lines[1]
    out = json.loads((tmp_path / "cal.json").read_text())
    assert out["sources"] == ["sim", "critic", "critic+ae", "model"] and out["pairs"] == 4
    assert sum(r["pairs"] for r in out["bins"]) == 4 and len(lines) == 2 + len(out["bins"]) + 3
    assert lines[2 + len(out["bins"])].startswith("95% interval of each share")
    for r in out["bins"]:
        for k in out["sources"]:
            assert 0 <= r[k]["share"] <= r[k]["any"] + 1e-9 <= 1 + 1e-9
            lo, hi = r[k]["share_ci95"]
            assert lo - 1e-9 <= r[k]["share"] <= hi + 1e-9
    assert set(out["best_of_samples"]["model"]) == {"tpr", "tnr"}
    only = bench("--sources", "sim,critic", "--per-pair", str(tmp_path / "pairs.parquet"),
                 "--json", str(tmp_path / "only.json"))
    assert only.returncode == 0 and "critic+ae" not in only.stdout and "model TPR" not in only.stdout
    # --per-pair: one row per pair whose shares average to the table's
    from pipeline.detection import rarity_bins

    per = pd.read_parquet(tmp_path / "pairs.parquet")
    assert list(per.columns) == ["episode_index", "p_fail", "min_margin", "nominal_clearance_m", "share_sim",
                                 "share_critic"] and len(per) == 4
    b, labels = rarity_bins(per["p_fail"].to_numpy())
    for r in json.loads((tmp_path / "only.json").read_text())["bins"]:
        assert per["share_sim"][b == labels.index(r["bin"])].mean() == pytest.approx(r["sim"]["share"])
    # a flip-free rollout is one of the outcomes: where it enters the disc, failure is possible
    assert (per["p_fail"][per["nominal_clearance_m"] < 0] > 0).all()
    assert np.isfinite(per["nominal_clearance_m"]).all()
    bad = bench("--sources", "magic")
    assert bad.returncode != 0 and "unknown ['magic']" in bad.stderr


def test_imagination_restart_imagines_the_pairs_three_ways(trained_run, tmp_path, monkeypatch, capsys):
    """bench/imagination_restart.py: the p = 0 pairs, imagined whole, cut after --offset frames and
    restarted from the recorded frame at --offset; shares in [0, 1]; a bad offset is refused."""
    from conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "bench"))
    import imagination_restart

    gt = pd.read_parquet(trained_run / "simulate" / "ground_truth" / "detection.parquet")
    longest = int(gt.loc[gt["p_fail"] == 0, "length"].max())
    assert longest >= 3, "the smoke run needs a p = 0 pair of 3 frames or more"
    argv = ["imagination_restart.py", "--run-dir", str(trained_run), "--samples", "2", "--offset", "2",
            "--min-length", str(longest), "--json", str(tmp_path / "r.json")]
    monkeypatch.setattr(sys, "argv", argv)
    imagination_restart.main()
    out = json.loads((tmp_path / "r.json").read_text())
    assert out["pairs"] == int(((gt["p_fail"] == 0) & (gt["length"] >= longest)).sum()) >= 1
    assert set(out["shares"]) == {"full", "head", "restart"}
    assert all(0 <= v["share"] <= v["any"] <= 1 for v in out["shares"].values())
    assert "restart" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", argv[:5] + ["--offset", str(longest), "--min-length", str(longest)])
    with pytest.raises(SystemExit, match="--offset must be"):
        imagination_restart.main()
    # --noise-scale 0: every sample of a pair is the one deterministic path, so a pair fails in all
    # of its samples or in none (the share of failing samples is the share of pairs with any)
    monkeypatch.setattr(sys, "argv", argv + ["--samples", "3", "--noise-scale", "0"])
    imagination_restart.main()
    zero = json.loads((tmp_path / "r.json").read_text())
    assert zero["noise_scale"] == 0 and zero["samples"] == 3
    assert all(v["share"] == pytest.approx(v["any"]) for v in zero["shares"].values())
    monkeypatch.setattr(sys, "argv", argv + ["--noise-scale", "-1"])
    with pytest.raises(SystemExit, match="--noise-scale must be >= 0"):
        imagination_restart.main()


def test_deterministic_drift_follows_the_path_window_by_window(trained_run, tmp_path, monkeypatch, capsys):
    """bench/deterministic_drift.py: the p = 0 pairs' deterministic path against the true mean path,
    per window (drift grows from 0, its along/cross parts bound it), the failing pairs listed; the
    mean head alone is another path; too few flip sequences are refused."""
    from conftest import REPO

    monkeypatch.syspath_prepend(str(REPO / "bench"))
    import deterministic_drift

    gt = pd.read_parquet(trained_run / "simulate" / "ground_truth" / "detection.parquet")
    longest = int(gt.loc[gt["p_fail"] == 0, "length"].max())
    # the smoke model is barely trained: keep every window, wherever its path reads the car
    argv = ["deterministic_drift.py", "--run-dir", str(trained_run), "--min-length", str(longest), "--mc", "16",
            "--edge-margin", "-100",
            "--json", str(tmp_path / "d.json"), "--per-window", str(tmp_path / "w.parquet")]
    monkeypatch.setattr(sys, "argv", argv)
    deterministic_drift.main()
    out = json.loads((tmp_path / "d.json").read_text())
    win = pd.read_parquet(tmp_path / "w.parquet")
    assert out["pairs"] == int(((gt["p_fail"] == 0) & (gt["length"] >= longest)).sum()) >= 1
    assert out["windows"] == len(win) > 0 and not out["mean_head_only"]
    assert (win["drift"] >= 0).all() and np.allclose(win["drift"] ** 2, win["along"] ** 2 + win["cross"] ** 2,
                                                     rtol=1e-4, atol=1e-9)
    assert len(out["failing_pairs"]) == round(out["critic_fails_share"] * out["pairs"])
    assert win.groupby("pair")["turn_bias"].apply(lambda t: t.isna().iloc[0]).all()  # no turn before window 2
    assert "drift by window" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", argv + ["--mean-head-only"])
    deterministic_drift.main()
    alone = json.loads((tmp_path / "d.json").read_text())
    assert alone["mean_head_only"] and alone["pairs"] == out["pairs"]
    # each window on its own first frame twice (the path itself: tests/test_world_model.py)
    from pipeline.world_models import load_world_model

    monkeypatch.setattr(sys, "argv", argv + ["--own-frame-history"])
    if load_world_model(trained_run / "train_world_model").spec.motion_context:
        deterministic_drift.main()
        own = json.loads((tmp_path / "d.json").read_text())
        assert own["own_frame_history"] and not out["own_frame_history"] and own["pairs"] == out["pairs"]
    else:
        with pytest.raises(SystemExit, match="no motion context"):
            deterministic_drift.main()
    monkeypatch.setattr(sys, "argv", argv + ["--mc", "1"])
    with pytest.raises(SystemExit, match="--mc must be at least 2"):
        deterministic_drift.main()


def test_rarity_table_bins_pairs_by_true_failure_probability():
    from pipeline.detection import rarity_table

    p_fail = [0.0, 0.0, 0.005, 0.03, 0.3, 0.9]
    rows = []
    for method, flags in (("nominal", [0, 0, 0, 1, 0, 1]), ("best_of_n", [1, 0, 1, 1, 1, 1])):
        for pair, (p, f) in enumerate(zip(p_fail, flags)):
            # best-of-N's scores: 4 imaginations, `pair` of them failing (score > 0), capped at 4
            scores = [1.0] * min(pair, 4) + [-1.0] * (4 - min(pair, 4))
            rows.append({"pair": pair, "method": method, "p_fail": p, "steered_fails": bool(f), "scores": scores})
    t = rarity_table(pd.DataFrame(rows)).set_index("bin")
    assert t["pairs"].tolist() == [2, 1, 1, 0, 1, 1]
    assert t.loc["p = 0", "best_of_n"] == 0.5 and t.loc["p = 0", "nominal"] == 0.0
    assert t.loc["0 < p <= 0.01", "true_p_fail"] == pytest.approx(0.005)
    assert t.loc["0.01 < p <= 0.05", "nominal"] == 1.0
    assert t.loc["p = 0", "model_p_fail"] == pytest.approx((0 + 0.25) / 2)  # pairs 0 and 1
    assert t.loc["0.5 < p <= 1", "model_p_fail"] == 1.0
    assert np.isnan(t.loc["0.05 < p <= 0.2", "nominal"])  # an empty bin
    # without best_of_n there is no sample of the model's failure probability
    only_nominal = pd.DataFrame([r for r in rows if r["method"] == "nominal"])
    assert rarity_table(only_nominal)["model_p_fail"].isna().all()


def test_rare_positives_compare_each_method_with_best_of_n_on_the_same_rare_pairs():
    from pipeline.detection import rare_positives

    p_fail = [0.0, 0.004, 0.02, 0.04, 0.05, 0.3]  # rare positives: pairs 1-4
    flags = {"best_of_n": [1, 0, 1, 0, 0, 1], "stressdream": [0, 1, 1, 1, 1, 0]}
    rows = [{"pair": i, "method": m, "p_fail": p, "steered_fails": bool(f[i])}
            for m, f in flags.items() for i, p in enumerate(p_fail)]
    r = rare_positives(pd.DataFrame(rows))
    assert r["pairs"] == 4 and r["max_p"] == 0.05
    assert r["methods"]["best_of_n"] == {"tpr": 0.25}
    sd = r["methods"]["stressdream"]
    d = np.array([1, 0, 1, 1])  # stressdream minus best_of_n on pairs 1-4
    assert sd["tpr"] == 1.0 and sd["diff"] == pytest.approx(0.75)
    half = 1.96 * d.std(ddof=1) / 2
    assert sd["ci95"] == pytest.approx([0.75 - half, 0.75 + half])
    # without the reference there is no difference to give
    alone = rare_positives(pd.DataFrame([x for x in rows if x["method"] == "stressdream"]))
    assert alone["methods"]["stressdream"] == {"tpr": 1.0}


@pytest.mark.reliability
def test_detect_refuses_an_unknown_method(trained_run):
    proc = run_cli("run", "stage=detect", f"run_dir={trained_run}", "detect.methods=[magic]", *SMALL)
    assert proc.returncode == 2
    assert "unknown method 'magic'" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
