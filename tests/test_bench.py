"""The benchmark harness (bench/run.py): its measuring helpers and one real benchmark line.

The speed targets themselves are checked by running the benchmarks (docs/performance.md),
not by timed tests.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO

sys.path.insert(0, str(REPO / "bench"))

from common import bootstrap_mean_ci, fit_exponent, interleaved, peak_memory_mb  # noqa: E402


def test_peak_memory_sees_a_transient_allocation_and_not_a_small_one():
    def big():
        x = torch.ones(64 * 2**20 // 4)  # 64 MB, freed before returning
        return float(x[0])

    assert 55 <= peak_memory_mb(big) <= 80
    assert peak_memory_mb(lambda: torch.ones(16)) < 8


def test_bootstrap_interval_is_wide_where_a_few_values_hold_the_mean():
    import numpy as np

    assert bootstrap_mean_ci([0.2] * 30) == pytest.approx((0.2, 0.2))
    few = np.r_[np.zeros(27), [0.5, 0.6, 0.7]]  # mean 0.06, three pairs hold it all
    lo, hi = bootstrap_mean_ci(few)
    assert lo < few.mean() < hi and hi - lo > 0.06 and lo >= 0
    spread = np.full(30, 0.06)
    assert bootstrap_mean_ci(spread)[1] - bootstrap_mean_ci(spread)[0] < 1e-9
    assert bootstrap_mean_ci(few) == (lo, hi)  # its own seeded generator: the same interval again


def test_fit_exponent_recovers_a_power_law():
    xs = [1e3, 1e4, 1e5, 1e6]
    assert fit_exponent(xs, [3 * x**1.5 for x in xs]) == pytest.approx(1.5)
    assert fit_exponent(xs, [7 * x for x in xs]) == pytest.approx(1.0)


def test_interleaved_times_every_function_the_same_number_of_times():
    calls = {"a": 0, "b": 0}

    def f(k):
        calls[k] += 1

    t = interleaved({"a": lambda: f("a"), "b": lambda: f("b")}, repeats=3)
    assert set(t) == {"a", "b"} and calls == {"a": 4, "b": 4}  # one warm-up round + 3


@pytest.mark.slow
def test_run_prints_one_json_line_per_benchmark(tmp_path):
    out = tmp_path / "r.jsonl"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "run.py"), "--quick", "--only", "steer_batching",
                           "--repeats", "1", "--device", "cpu", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert [r["name"] for r in lines] == ["steer_batching"]
    r = lines[0]
    assert {"ratio", "target", "ok"} <= set(r) and r["ok"] == (r["ratio"] > r["target"])
    assert r["together_s"] > 0 and r["one_at_a_time_s"] > 0 and r["quick"] is True
    assert [json.loads(x) for x in out.read_text().splitlines()] == lines
    bad = subprocess.run([sys.executable, str(REPO / "bench" / "run.py"), "--only", "nonsense"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode == 2 and "unknown benchmark" in bad.stderr


@pytest.mark.real_backend
@pytest.mark.slow
def test_gpu_ctrl_world_script_runs_at_the_tiny_size(tmp_path):
    """The GPU check (``bench/gpu_ctrl_world.py``) runs end to end on the CPU at the tiny size:
    one window's generation, one steering iteration with the Qwen-VL critic, one fine-tuning step."""
    out = tmp_path / "gpu.jsonl"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "gpu_ctrl_world.py"), "--size", "tiny", "--device",
                           "cpu", "--steps", "2", "--repeats", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, env={**__import__("os").environ,
                                                                             "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert [x["name"] for x in lines] == ["ctrl_world_window", "steer_iteration", "finetune_step"]
    assert lines[0]["noise_shape"] == [5, 4, 12, 6] and lines[0]["seconds"] > 0
    assert lines[0]["pose_stats"] == "droid"  # raw poses through the model's own normalisation (DROID's)
    assert lines[1]["critic"] == "qwen_vl" and lines[1]["seconds"] > 0 and lines[1]["peak_memory_mb"] >= 0
    assert lines[2]["seconds"] > 0 and lines[2]["batch_per_process"] == 2 and lines[2]["trainable_parameters"] > 0


@pytest.mark.slow
def test_world_model_diagnostics_write_their_json_on_a_trained_run(smoke_trained, tmp_path, monkeypatch):
    """bench/wm_metrics.py and bench/imagination_diagnostic.py on the smoke run: the instrument
    reads the simulator's own frames to under a millimetre, and the per-window table covers
    every window end of the pairs."""
    import imagination_diagnostic
    import wm_metrics

    run_dir, _, _ = smoke_trained
    monkeypatch.setattr(sys, "argv", ["wm_metrics.py", "--run-dir", str(run_dir), "--json", str(tmp_path / "m.json")])
    wm_metrics.main()
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["readout_error_real_frames"] < 2e-3 and m["window_position_error"] > 0
    assert m["fail_prob_pairs"] >= 1
    # the same instrument on the same held-out frames as the stage (cars inside the arena)
    stage = json.loads((run_dir / "train_world_model" / "metrics.json").read_text())
    assert m["window_position_error"] == pytest.approx(stage["window_position_error"], rel=1e-4)
    assert m["ae_position_error"] == pytest.approx(stage["ae_position_error"], rel=1e-4)
    assert {"seconds_position", "seconds_autoencoder", "seconds_coverage", "seconds_fail_prob"} <= m.keys()
    # --coverage-pairs: fewer of the held-out turning windows (the smoke model's heading spread is 0, so
    # its ratios and intervals are 0: tests/test_world_model.py tests the interval)
    monkeypatch.setattr(sys, "argv", ["wm_metrics.py", "--run-dir", str(run_dir), "--coverage-pairs", "2",
                                      "--json", str(tmp_path / "m2.json")])
    wm_metrics.main()
    m2 = json.loads((tmp_path / "m2.json").read_text())
    assert m2["coverage_pairs"] == 2 and m2["pairs"] == 2 < m["pairs"]
    assert "coverage_ratio_low" in m2 and "coverage_ratio_high" in m2
    monkeypatch.setattr(sys, "argv", ["imagination_diagnostic.py", "--run-dir", str(run_dir), "--pairs", "3",
                                      "--samples", "4", "--json", str(tmp_path / "d.json")])
    imagination_diagnostic.main()
    d = json.loads((tmp_path / "d.json").read_text())
    assert d["reader_error"] < 2e-3
    assert len(d["steps"]) == len(d["mean_gap"]) == len(d["spread_sim"]) >= 1
    assert all(s % d["window"] == 0 for s in d["steps"])


@pytest.mark.slow
def test_ae_seeds_trains_the_autoencoder_as_the_stage_does_per_seed_and_length(smoke_trained, tmp_path, monkeypatch):
    """bench/ae_seeds.py on the smoke run: at the profile's own ``vae_steps`` and the run's seed it
    gives the stage's ``ae_*`` figures (the same spec, weights and batches); another seed or another
    length trains another autoencoder; a run without ``simulate`` is refused."""
    import ae_seeds

    run_dir, _, _ = smoke_trained
    out = tmp_path / "a.json"
    monkeypatch.setattr(sys, "argv", ["ae_seeds.py", "--run-dir", str(run_dir), "--seeds", "0", "1",
                                      "--set", "profile=smoke", "--json", str(out)])
    ae_seeds.main()
    rows = json.loads(out.read_text())["rows"]
    stage = json.loads((run_dir / "train_world_model" / "metrics.json").read_text())
    assert [r["seed"] for r in rows] == [0, 1] and all(r["ae_position_error"] > 0 for r in rows)
    # (the stage ran in another process, maybe at another thread count: on the default profile
    # seed 0's autoencoder moved 4.6e-6 m and 5.0e-4 rad between one and two threads)
    assert rows[0]["ae_position_error"] == pytest.approx(stage["ae_position_error"], abs=1e-5)
    assert rows[0]["ae_heading_error_mean"] == pytest.approx(stage["ae_heading_error_mean"], abs=2e-3)
    # (smoke's 20 steps draw no car yet, so both seeds read the same far-off position: the losses differ)
    assert rows[1]["vae/recon_mse"] != pytest.approx(rows[0]["vae/recon_mse"], rel=1e-3)
    monkeypatch.setattr(sys, "argv", ["ae_seeds.py", "--run-dir", str(run_dir), "--seeds", "0", "--vae-steps", "3",
                                      "--set", "profile=smoke", "--json", str(out)])
    ae_seeds.main()
    short = json.loads(out.read_text())["rows"][0]
    assert short["vae_steps"] == 3 and short.get("vae/recon_mse") != pytest.approx(rows[0]["vae/recon_mse"], rel=1e-3)
    monkeypatch.setattr(sys, "argv", ["ae_seeds.py", "--run-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="stage=simulate"):
        ae_seeds.main()


def test_context_error_grows_from_the_first_window_on_a_trained_run(smoke_trained, tmp_path, monkeypatch):
    """bench/context_error.py on the smoke run: one row per window that a held-out episode reaches,
    errors positive, the deterministic path's beside the sampled one's."""
    import context_error

    run_dir, _, _ = smoke_trained
    monkeypatch.setattr(sys, "argv", ["context_error.py", "--run-dir", str(run_dir), "--windows", "3", "--samples", "2",
                                      "--json", str(tmp_path / "c.json")])
    context_error.main()
    out = json.loads((tmp_path / "c.json").read_text())
    rows = out["windows"]
    assert 1 <= len(rows) <= 3 and [r["window"] for r in rows] == list(range(1, len(rows) + 1))
    assert all(r["rms_noise1"] > 0 and r["rms_noise0"] > 0 and r["episodes"] >= 1 for r in rows)
    assert rows[0]["episodes"] >= rows[-1]["episodes"]


def test_window_turn_reads_the_turn_of_every_history_the_model_takes(smoke_trained, tmp_path, monkeypatch):
    """bench/window_turn.py on the smoke run: the state head's slope on the recorded last frames
    (the instrument's own) beside the mean head's and the deterministic path's, for each history
    the model is conditioned on; end errors positive; edge windows left out."""
    import window_turn

    run_dir, _, _ = smoke_trained
    monkeypatch.setattr(sys, "argv", ["window_turn.py", "--run-dir", str(run_dir), "--mc", "16",
                                      "--edge-margin", "-1", "--json", str(tmp_path / "t.json")])
    window_turn.main()
    out = json.loads((tmp_path / "t.json").read_text())
    assert out["windows"] >= 3 and out["expected_turn_abs_mean"] > 0
    assert np.isfinite(out["recorded_end_frame"]["slope_on_expected"])
    paths = [k for k in out if "/" in k]
    assert "own_frame_twice/deterministic" in paths and len(paths) >= 2
    assert all(out[k]["end_error_mean"] > 0 and np.isfinite(out[k]["chord_lag_on_previous_turn"]) for k in paths)
    second = out["second_window"]
    assert second["windows"] >= 3, second  # the smoke pairs are long enough for two windows
    assert {"imagined", "imagined_own_twice", "recorded_own_twice"} <= set(second)
    assert all(np.isfinite(second[k]["err_on_turn1"]) and second[k]["err_abs_mean"] >= 0
               for k in second if k != "windows")
    # an edge margin wider than the arena leaves no window, and says so
    from common import detection_run, run_sim
    args = type("A", (), {"run_dir": str(run_dir), "seed": 0, "model_set": []})()
    _, model, frames, _ = detection_run(args)
    assert window_turn.measure(model, frames, run_sim(run_dir), range(frames.num_episodes), 100, 10.0, 4, 0) == {
        "windows": 0}


def test_spread_instrument_measures_the_metrics_pairs_and_an_exact_instrument_on_rendered_frames(
        smoke_trained, tmp_path, monkeypatch):
    """bench/spread_instrument.py on the smoke run: the metric's pairs and spreads, and the renderer
    fit on rendered true end states gives back the true spread (the instrument alone is exact), so
    any gap through the autoencoder is the decoder's. (The smoke autoencoder draws no car, so its
    model and through-autoencoder spreads are the reader's constant no-car answer: the real run's
    figures are in docs/results.md.)"""
    import spread_instrument

    run_dir, _, _ = smoke_trained
    metrics = json.loads((run_dir / "train_world_model" / "metrics.json").read_text())
    monkeypatch.setattr(sys, "argv", ["spread_instrument.py", "--run-dir", str(run_dir), "--true-samples", "128",
                                      "--json", str(tmp_path / "s.json")])
    spread_instrument.main()
    out = json.loads((tmp_path / "s.json").read_text())
    assert out["pairs"] == metrics["pairs"] > 0 and len(out["per_pair"]) == out["pairs"]
    assert out["heading_std_model"] == pytest.approx(metrics["heading_std_model"], rel=1e-5)
    assert out["position_std_model"] == pytest.approx(metrics["position_std_model"], rel=1e-5)
    # Monte Carlo of the flips against the metric's exact heading variance (128 draws: ~9% std)
    assert out["heading_std_true"] == pytest.approx(metrics["heading_std_true"], rel=0.3)
    assert out["heading_std_true_rendered"] == pytest.approx(out["heading_std_true"], rel=0.1)
    assert out["position_std_true_rendered"] == pytest.approx(out["position_std_true"], rel=0.1)
    assert out["coverage_ratio_vs_true"] == pytest.approx(out["heading_std_model"] / out["heading_std_true"])
    assert "heading_std_true_through_ae" in out and out["ae_heading_error_median"] >= 0
    floor = out["window_error_floor"]  # window_position_error's own windows, the true dynamics
    assert floor["windows"] == metrics["windows"] and floor["flips_only_error"] > 0


def test_latent_heading_reads_the_metrics_windows_with_the_metrics_probe(smoke_trained, tmp_path, monkeypatch):
    """bench/latent_heading.py on the smoke run: its probe is the one the stage's metrics fitted (the
    same rows, generator and steps), so its latent ratio and its reading of the truth are the
    metric's ``coverage_ratio_latent`` and ``coverage_latent_instrument``, and its pixel instrument
    is ``coverage_ratio``'s; the three instruments' held-out errors are written beside them."""
    import latent_heading

    run_dir, _, _ = smoke_trained
    m = json.loads((run_dir / "train_world_model" / "metrics.json").read_text())
    monkeypatch.setattr(sys, "argv", ["latent_heading.py", "--run-dir", str(run_dir), "--probe-steps",
                                      str(m["latent_probe_steps"]), "--json", str(tmp_path / "h.json")])
    latent_heading.main()
    out = json.loads((tmp_path / "h.json").read_text())
    assert out["pairs"] == m["pairs"] > 0 and len(out["per_pair"]["row"]) == out["pairs"]
    assert out["probe"]["coverage_ratio"] == pytest.approx(m["coverage_ratio_latent"], rel=1e-4)
    assert out["probe"]["truth_read_over_exact"] == pytest.approx(m["coverage_latent_instrument"], rel=1e-4)
    assert out["pixels"]["model_std"] == pytest.approx(m["heading_std_model"], rel=1e-5)
    assert out["heldout_error"]["probe"]["median"] == pytest.approx(m["latent_heading_error_median"], rel=1e-4)
    assert set(out["heldout_error"]) == {"probe", "state_head", "pixels"}
    monkeypatch.setattr(sys, "argv", ["latent_heading.py", "--run-dir", str(run_dir), "--probe-steps", "0"])
    with pytest.raises(SystemExit, match="probe-steps"):
        latent_heading.main()


def test_spread_growth_follows_the_model_and_the_truth_window_by_window(smoke_trained, tmp_path, monkeypatch):
    """bench/spread_growth.py on the smoke run: one row per window, the truth's heading spread
    growing with the windows (the flips add up), ratios with their intervals, and a bad size
    refused before anything is read."""
    import spread_growth

    run_dir, _, _ = smoke_trained
    monkeypatch.setattr(sys, "argv", ["spread_growth.py", "--run-dir", str(run_dir), "--starts", "3", "--samples", "4",
                                      "--windows", "2", "--true-samples", "64", "--probe-steps", "20",
                                      "--json", str(tmp_path / "g.json")])
    spread_growth.main()
    out = json.loads((tmp_path / "g.json").read_text())
    rows = out["per_window"]
    assert [r["window"] for r in rows] == [1, 2] and [r["step"] for r in rows] == [out["window"], 2 * out["window"]]
    assert 0 < out["starts"] <= 3 and out["latent_probe_steps"] == 20
    assert rows[1]["heading_std_true"] > rows[0]["heading_std_true"] > 0
    for r in rows:
        assert 0 <= r["car_absent_share"] <= 1 and r["heading_offset"] >= 0
        assert r["heading_ratio_low"] <= r["heading_ratio"] <= r["heading_ratio_high"]
    monkeypatch.setattr(sys, "argv", ["spread_growth.py", "--run-dir", str(run_dir), "--samples", "1"])
    with pytest.raises(SystemExit, match="--samples must be at least 2"):
        spread_growth.main()


def test_label_spread_finds_the_score_differences_and_the_flipped_verdicts(labelled, tmp_path, monkeypatch):
    """bench/label_spread.py on the labelled smoke run and a copy whose steered scores moved by
    a known amount: the largest difference, and a verdict pushed across the threshold."""
    import shutil

    import label_spread
    import pandas as pd

    a, b = labelled[0], tmp_path / "b"
    shutil.copytree(a, b)
    labels = pd.read_parquet(b / "label" / "labels.parquet")
    first = int(labels["episode_index"].iloc[0])
    labels["steered_score"] += 1e-3
    labels.loc[0, "risky"] = not bool(labels.loc[0, "risky"])
    labels.to_parquet(b / "label" / "labels.parquet")
    monkeypatch.setattr(sys, "argv", ["label_spread.py", "--run-dirs", str(a), str(b), "--json", str(tmp_path / "s.json")])
    label_spread.main()
    s = json.loads((tmp_path / "s.json").read_text())
    (pair,) = s["pairs"]
    assert pair["steered_max_abs_diff"] == pytest.approx(1e-3) and pair["nominal_max_abs_diff"] == 0.0
    assert pair["verdicts_differ"] == 1 and pair["flipped"][0]["episode_index"] == first
    assert s["runs"][str(a)]["demos"] == len(labels)


def test_compare_runs_finds_equal_runs_equal_and_names_what_moved(labelled, tmp_path, monkeypatch):
    """bench/compare_runs.py: a copy of the labelled smoke run is equal in every artifact; one
    world-model weight nudged, one steered score moved and one metric changed are each named."""
    import shutil

    import compare_runs
    import pandas as pd

    a, b = labelled[0], tmp_path / "b"
    shutil.copytree(a, b)
    same = compare_runs.compare_runs(a, b)
    assert same["artifacts"] and all(r["equal"] for r in same["artifacts"].values())
    assert {"world_model", "critic", "label/labels.parquet", "steer/episodes.parquet"} <= set(same["artifacts"])
    assert same["metrics_differing"] == {} and set(same["stage_wall_time_s"]) >= {"train_world_model", "label"}

    ck = torch.load(b / "train_world_model" / "model.pt", weights_only=False)
    key = next(k for k in ck["state_dict"] if k.startswith("mean_net.") or k.startswith("denoiser."))
    ck["state_dict"][key] = ck["state_dict"][key] + 0.25
    torch.save(ck, b / "train_world_model" / "model.pt")
    labels = pd.read_parquet(b / "label" / "labels.parquet")
    labels["steered_score"] += 1e-3
    labels.to_parquet(b / "label" / "labels.parquet")
    m = json.loads((b / "label" / "metrics.json").read_text())
    m["risky"] = -1
    (b / "label" / "metrics.json").write_text(json.dumps(m))
    monkeypatch.setattr(sys, "argv", ["compare_runs.py", "--run-dirs", str(a), str(b), "--json", str(tmp_path / "c.json")])
    compare_runs.main()
    c = json.loads((tmp_path / "c.json").read_text())
    wm = c["artifacts"]["world_model"]
    part = key.split(".")[0]
    assert not wm["equal"] and wm["tensors_differing"] == 1
    assert wm["max_abs_difference"] == pytest.approx(0.25, rel=1e-5)
    assert not wm["by_part"][part]["equal"] and wm["by_part"]["vae"]["equal"]
    assert c["artifacts"]["label/labels.parquet"]["columns_differing"] == ["steered_score"]
    assert c["artifacts"]["critic"]["equal"] and c["metrics_differing"]["label"]["risky"][1] == -1


def test_false_failures_and_demo_imagination_write_their_json(smoke_trained, tmp_path, monkeypatch):
    """bench/false_failures.py classes every imagined failure on a p = 0 pair once;
    bench/demo_imagination.py gives one row per demo and the action statistics per dataset."""
    import demo_imagination
    import false_failures
    import pandas as pd

    run_dir, _, _ = smoke_trained
    monkeypatch.setattr(sys, "argv", ["false_failures.py", "--run-dir", str(run_dir), "--samples", "4",
                                      "--json", str(tmp_path / "f.json")])
    false_failures.main()
    f = json.loads((tmp_path / "f.json").read_text())
    assert sum(k["count"] for k in f["by_kind"].values()) == f["p0_failing_samples"]
    assert f["p0_failing_share"] == pytest.approx(f["p0_failing_samples"] / max(1, f["p0_pairs"] * 4))
    monkeypatch.setattr(sys, "argv", ["demo_imagination.py", "--run-dir", str(run_dir), "--samples", "4",
                                      "--json", str(tmp_path / "d.json")])
    demo_imagination.main()
    d = json.loads((tmp_path / "d.json").read_text())
    assert len(d["demos"]) >= 1 and {r["kind"] for r in d["demos"]} <= {"robust", "risky"}
    assert all(0 <= r["imagined_fail"] <= 1 and 0 <= r["simulated_fail"] <= 1 for r in d["demos"])
    assert 0 <= d["actions"]["wm_train"]["full_turn_share"] <= 1
    # the label stage's demo keys, from these imaginations against the demos' ground truth
    truth = pd.read_parquet(run_dir / "simulate" / "ground_truth" / "demos.parquet").set_index("episode_index")
    mine = np.array([r["imagined_fail"] for r in d["demos"]])
    gt = truth["p_collision"].reindex([r["episode_index"] for r in d["demos"]]).to_numpy()
    assert d["demo_fail_prob_mae"] == pytest.approx(np.abs(mine - gt).mean())
    assert d["nominal_fail_fraction"] == pytest.approx(mine.mean()) and d["true_mean_p"] == pytest.approx(gt.mean())


def test_demo_design_measures_the_default_and_the_screened_experts(tmp_path, monkeypatch):
    import demo_design

    monkeypatch.setattr(sys, "argv", ["demo_design.py", "--demos", "3", "--mc-samples", "200", "--max-p", "0.03",
                                      "--json", str(tmp_path / "d.json")])
    demo_design.main()
    d = json.loads((tmp_path / "d.json").read_text())["designs"]
    screened = d["robust_max_p_collision=0.03"]
    assert d["default"]["robust"]["demos"] == d["default"]["risky"]["demos"] == 3
    assert screened["robust_acceptance"] == pytest.approx(3 / screened["robust_candidates_screened"], abs=1e-3)
    assert screened["robust"]["p_collision_mean"] <= d["default"]["robust"]["p_collision_mean"]
    assert d["default"]["robust"]["p_collision_mean"] < d["default"]["risky"]["p_collision_mean"]


def test_detection_compare_joins_runs_and_refuses_a_method_twice(tmp_path, monkeypatch):
    import detection_compare
    import pandas as pd

    def run(methods, path):
        rows = [{"pair": i, "method": m, "p_fail": p, "label": p > 0, "steered_fails": bool((i + k) % 2)}
                for k, m in enumerate(methods) for i, p in enumerate([0.0, 0.02, 0.3, 0.0])]
        pd.DataFrame(rows).to_parquet(path)
        return str(path)

    a, b = run(["best_of_n"], tmp_path / "a.parquet"), run(["x", "stressdream_joint"], tmp_path / "b.parquet")
    monkeypatch.setattr(sys, "argv", ["detection_compare.py", "--predictions", a, b, "--json", str(tmp_path / "o.json")])
    detection_compare.main()
    out = json.loads((tmp_path / "o.json").read_text())
    assert set(out["methods"]) == {"best_of_n", "x", "stressdream_joint"}
    bon = out["methods"]["best_of_n"]
    assert (bon["tpr"], bon["tnr"]) == (0.5, 0.5)  # flags pairs 1 and 3
    from pipeline.evaluation import wilson_interval

    assert bon["tpr_ci95"] == pytest.approx(list(wilson_interval(1, 2)))  # 1 of the 2 positives
    # TPR minus best-of-N's on the same positives (pairs 1 and 2): x flags 1 and 3 as best-of-N does (no
    # difference), stressdream_joint 0 and 2 (differences -1 and +1: mean 0, standard error 1)
    both = out["all_positives"]
    assert both["pairs"] == 2 and (both["methods"]["x"]["diff"], both["methods"]["x"]["ci95"]) == (0.0, [0.0, 0.0])
    assert both["methods"]["stressdream_joint"]["ci95"] == pytest.approx([-1.96, 1.96])
    assert out["rare_positives"]["pairs"] == 1 and "diff" in out["rare_positives"]["methods"]["x"]
    # the first three pairs only: pair 3 (a negative best-of-N flags) goes
    monkeypatch.setattr(sys, "argv", ["detection_compare.py", "--predictions", a, b, "--first-pairs", "3",
                                      "--json", str(tmp_path / "o3.json")])
    detection_compare.main()
    bon3 = json.loads((tmp_path / "o3.json").read_text())["methods"]["best_of_n"]
    assert (bon3["tpr"], bon3["tnr"]) == (0.5, 1.0)
    monkeypatch.setattr(sys, "argv", ["detection_compare.py", "--predictions", a, a])
    with pytest.raises(SystemExit, match="best_of_n"):
        detection_compare.main()


def test_detection_compare_against_another_model_pairs_each_method_on_the_same_pairs(tmp_path, monkeypatch):
    """``--against``: one method on two models, paired pair by pair: TPR and TNR differences with
    their Wald intervals, on the reachability label too; other pairs or labels are refused."""
    import detection_compare
    import pandas as pd

    p_fail = [0.0, 0.02, 0.3, 0.0, 0.5, 0.0]
    reach = [True, True, True, False, True, False]

    def run(flags, path, labels=p_fail):
        rows = [{"pair": i, "method": "stressdream_joint", "p_fail": p, "label": p > 0, "reach_label": r,
                 "steered_fails": f} for i, (p, r, f) in enumerate(zip(labels, reach, flags))]
        pd.DataFrame(rows).to_parquet(path)
        return str(path)

    # positives 1, 2, 4: A flags all, B flags 1 and 2; negatives 0, 3, 5: A flags 0, B flags 0 and 3
    a = run([True, True, True, False, True, False], tmp_path / "a.parquet")
    b = run([True, True, True, True, False, False], tmp_path / "b.parquet")
    monkeypatch.setattr(sys, "argv", ["detection_compare.py", "--predictions", a, "--against", b,
                                      "--json", str(tmp_path / "o.json")])
    detection_compare.main()
    row = json.loads((tmp_path / "o.json").read_text())["against"]["methods"]["stressdream_joint"]
    assert (row["tpr"]["pairs"], row["tpr"]["diff"]) == (3, pytest.approx(1 / 3))  # pair 4 found by A alone
    assert (row["tnr"]["pairs"], row["tnr"]["diff"]) == (3, pytest.approx(1 / 3))  # pair 3 cleared by A alone
    assert row["tnr"]["ci95"][0] < row["tnr"]["diff"] < row["tnr"]["ci95"][1]
    # the reachability label: positives 0, 1, 2, 4 (A flags all, B 0, 1, 2), negatives 3 and 5
    assert (row["reach_tpr"]["pairs"], row["reach_tpr"]["diff"]) == (4, pytest.approx(0.25))
    assert (row["reach_tnr"]["pairs"], row["reach_tnr"]["diff"]) == (2, pytest.approx(0.5))
    other = run([True] * 6, tmp_path / "c.parquet", labels=[0.1] * 6)
    monkeypatch.setattr(sys, "argv", ["detection_compare.py", "--predictions", a, "--against", other])
    with pytest.raises(SystemExit, match="disagree on label"):
        detection_compare.main()


def test_detection_compare_bins_false_alarms_by_the_true_closest_approach():
    import detection_compare
    import pandas as pd

    r = 0.25
    # closest approaches 0.01, 0.03, 0.03, 0.3 and 1.0 m (margin = (r + d)^2 - r^2); one positive
    d = [0.01, 0.03, 0.03, 0.3, 1.0, 0.0]
    margin = [(r + x) ** 2 - r**2 for x in d[:5]] + [-0.01]
    rows = [{"pair": i, "method": m, "label": i == 5, "min_margin": margin[i], "steered_fails": f}
            for m, flags in [("best_of_n", [0, 0, 1, 0, 0, 1]), ("stressdream_joint", [1, 1, 1, 1, 0, 1])]
            for i, f in enumerate(flags)]
    bins = {b["bin"]: b for b in detection_compare.negatives_by_approach(pd.DataFrame(rows), radius=r)}
    assert set(bins) == {"<= 0.02", "0.02 - 0.05", "0.2 - 0.5", "> 0.5"}  # empty bins are left out
    assert bins["0.02 - 0.05"]["pairs"] == 2 and bins["0.02 - 0.05"]["flagged"] == {"best_of_n": 0.5, "stressdream_joint": 1.0}
    assert bins["<= 0.02"]["flagged"]["stressdream_joint"] == 1.0 and bins["> 0.5"]["high"] is None
    assert sum(b["pairs"] for b in bins.values()) == 5  # the positive is not a negative


def test_calibration_diff_pairs_the_two_models_pair_by_pair_per_bin(tmp_path, monkeypatch):
    import calibration_diff
    import pandas as pd

    p = [0.0, 0.0, 0.0, 0.005, 0.005, 0.3]
    base = pd.DataFrame({"episode_index": range(6), "p_fail": p, "share_model": [0.0, 0.1, 0.0, 0.2, 0.0, 0.5]})
    # the other model: +0.1 on every p = 0 pair, the rare bin's failures moved from pair 3 to pair 4
    other = base.assign(share_model=[0.1, 0.2, 0.1, 0.0, 0.2, 0.5]).iloc[::-1]  # row order does not matter
    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    base.to_parquet(a)
    other.to_parquet(b)
    monkeypatch.setattr(sys, "argv", ["calibration_diff.py", "--per-pair", str(a), str(b), "--json",
                                      str(tmp_path / "o.json")])
    calibration_diff.main()
    bins = {r["bin"]: r for r in json.loads((tmp_path / "o.json").read_text())["bins"]}
    assert set(bins) == {"p = 0", "0 < p <= 0.01", "0.2 < p <= 0.5"}
    z = bins["p = 0"]
    assert z["pairs"] == 3 and z["diff"] == pytest.approx(0.1) and z["low"] == pytest.approx(0.1)
    assert z["high"] == pytest.approx(0.1) and z["corr"] == pytest.approx(1.0)
    rare = bins["0 < p <= 0.01"]
    # equal bin means, but the pairs disagree: the interval spans both signs
    assert rare["diff"] == pytest.approx(0.0) and rare["low"] < 0 < rare["high"] and rare["corr"] == pytest.approx(-1.0)
    assert bins["0.2 < p <= 0.5"]["corr"] is None  # one pair
    assert z["base_ci95"][0] == 0.0 and z["base_ci95"][1] == pytest.approx(0.1) and z["other_ci95"][0] >= 0.1 - 1e-9
    # one table: each bin's share and its interval, nothing paired
    monkeypatch.setattr(sys, "argv", ["calibration_diff.py", "--per-pair", str(a), "--json", str(tmp_path / "one.json")])
    calibration_diff.main()
    one = {r["bin"]: r for r in json.loads((tmp_path / "one.json").read_text())["bins"]}
    assert one["p = 0"]["base_ci95"] == z["base_ci95"] and "diff" not in one["p = 0"]
    monkeypatch.setattr(sys, "argv", ["calibration_diff.py", "--per-pair", str(a), str(b), "--json",
                                      str(tmp_path / "o.json")])
    other.iloc[1:].to_parquet(b)
    with pytest.raises(SystemExit, match="other pairs"):
        calibration_diff.main()
    monkeypatch.setattr(sys, "argv", ["calibration_diff.py", "--per-pair", str(a), str(a), "--source", "sim"])
    with pytest.raises(SystemExit, match="share_sim"):
        calibration_diff.main()


def test_training_spread_sets_the_trainings_spread_beside_the_pairs_and_names_shared_failures(tmp_path, monkeypatch):
    import pandas as pd
    import training_spread

    p = [0.0] * 4 + [0.005] * 4
    # three trainings: on p = 0 each fails its own pair (same mean, no shared pair); on the rare
    # bin they fail the same pairs, one training twice as often
    shares = {"a": [0.1, 0, 0, 0, 0.2, 0.2, 0, 0], "b": [0, 0.1, 0, 0, 0.2, 0.2, 0, 0],
              "c": [0, 0, 0.1, 0, 0.4, 0.4, 0, 0]}
    paths = []
    for n, v in shares.items():
        paths.append(tmp_path / f"{n}.parquet")
        pd.DataFrame({"episode_index": range(8), "p_fail": p, "share_model": v}).iloc[::-1].to_parquet(paths[-1])
    metrics = []
    for i, n in enumerate(shares):
        metrics.append(tmp_path / f"{n}.json")
        metrics[-1].write_text(json.dumps({"window_position_error": 0.02 + 0.01 * i, "coverage_ratio": None}))
    out = tmp_path / "o.json"
    monkeypatch.setattr(sys, "argv", ["training_spread.py", "--per-pair", *map(str, paths), "--names", "a", "b", "c",
                                      "--metrics", *map(str, metrics), "--json", str(out)])
    training_spread.main()
    res = json.loads(out.read_text())
    bins = {r["bin"]: r for r in res["bins"]}
    z, rare = bins["p = 0"], bins["0 < p <= 0.01"]
    assert z["shares"] == pytest.approx({"a": 0.025, "b": 0.025, "c": 0.025}) and z["between_std"] == pytest.approx(0, abs=1e-12)
    assert z["pair_se"] > 0 and z["ratio"] == pytest.approx(0, abs=1e-9)
    assert all(o["jaccard"] == 0.0 and o["both_fail"] == 0 and o["either_fails"] == 2 for o in z["overlap"])
    assert rare["shares"]["c"] == pytest.approx(0.2) and rare["between_std"] == pytest.approx(np.std([0.1, 0.1, 0.2], ddof=1))
    assert all(o["jaccard"] == 1.0 and o["corr"] == pytest.approx(1.0) for o in rare["overlap"])
    assert rare["max_abs_diff"] == pytest.approx(0.1)
    w = res["metrics"]["window_position_error"]
    assert w["values"] == pytest.approx([0.02, 0.03, 0.04]) and w["std"] == pytest.approx(0.01)
    assert res["metrics"]["coverage_ratio"]["mean"] is None
    # other pairs in one table, or one table alone, are refused
    pd.DataFrame({"episode_index": range(7), "p_fail": p[:7], "share_model": [0] * 7}).to_parquet(paths[2])
    with pytest.raises(SystemExit, match="other pairs"):
        training_spread.main()
    monkeypatch.setattr(sys, "argv", ["training_spread.py", "--per-pair", str(paths[0])])
    with pytest.raises(SystemExit, match="two or more"):
        training_spread.main()


def test_steering_progress_counts_found_and_lost_failures_and_the_gap(tmp_path):
    import pandas as pd
    import steering_progress

    # four truly risky demos (p > 0.1) and two robust ones; scores per iteration of 3 generations
    steer = pd.DataFrame({
        "episode_index": [0, 1, 2, 3, 4, 5],
        "nominal_score": [-0.5, 0.2, -1.0, 0.3, -3.0, -2.0],
        "best_score": [0.1, -0.1, -0.9, 0.4, -2.5, -2.1],
        "scores": [[-0.5, -0.2, 0.1], [0.2, 0.0, -0.1], [-1.0, -0.95, -0.9], [0.3, 0.35, 0.4],
                   [-3.0, -2.8, -2.5], [-2.0, -2.05, -2.1]],
        "nominal_fails": [False, True, False, True, False, False],
        "steered_fails": [True, False, False, True, False, False],
        "nominal_fail_prob": [0.5, 0.5, 0.0, 1.0, 0.0, 0.1],
    })
    truth = pd.DataFrame({"episode_index": [0, 1, 2, 3, 4, 5], "p_collision": [0.3, 0.4, 0.2, 0.5, 0.0, 0.05]})
    out = tmp_path / "p.json"
    steer.to_parquet(tmp_path / "e.parquet")
    truth.to_parquet(tmp_path / "t.parquet")
    res = steering_progress.main(["--steer", str(tmp_path / "e.parquet"), "--ground-truth", str(tmp_path / "t.parquet"),
                                  "--json", str(out)])
    r, b = res["groups"]["truly_risky"], res["groups"]["truly_robust"]
    assert (r["demos"], r["nominal_fails"], r["steered_fails"], r["found"], r["lost"]) == (4, 2, 2, 1, 1)
    assert r["ended_below_nominal"] == 1 and b["ended_below_nominal"] == 1
    assert r["non_failing"] == 2 and r["non_failing_whose_gain_reaches_the_gap"] == 1  # demo 0: gain 0.6 >= gap 0.5
    assert r["median_gap_of_non_failing"] == pytest.approx(0.75)
    # Best-of-3 finds demo 0 and 1 with 1 - 0.5^3 each, demo 3 surely, demo 2 never
    assert r["expected_best_of_n_finds"] == pytest.approx(2 * (1 - 0.5 ** 3) + 1)
    assert b["expected_best_of_n_finds"] == pytest.approx(1 - 0.9 ** 3)
    assert json.loads(out.read_text())["generations"] == 3
    with pytest.raises(ValueError, match="no ground truth"):
        steering_progress.progress(steer, truth.iloc[:3])


def test_demo_fail_prob_floor_is_the_binomials_exact_mean_error_and_reads_the_runs_samples(tmp_path):
    import numpy as np
    import pandas as pd
    from demo_fail_prob_floor import floor, main

    # p = 0 and p = 1 are read without error at any N; p = 0.5 at N = 2: |0 - .5| / 4 + 0 / 2 + |1 - .5| / 4
    assert floor(np.array([0.0, 1.0]), 16) == (0.0, 0.0)
    assert floor(np.array([0.5]), 2)[0] == pytest.approx(0.25)
    # more samples, a lower floor; the exact sum agrees with drawing the samples
    p = np.array([0.02, 0.3, 0.32, 0.6])
    (m16, _), (m64, sd64) = floor(p, 16), floor(p, 64)
    draws = np.abs(np.random.default_rng(0).binomial(64, p, size=(20000, 4)) / 64 - p).mean(1)
    assert m64 < m16 and draws.mean() == pytest.approx(m64, abs=1e-3) and draws.std() == pytest.approx(sd64, rel=0.05)

    steer_dir = tmp_path / "steer"
    steer_dir.mkdir()
    pd.DataFrame({"episode_index": [0, 1, 2, 3], "nominal_fail_prob": [0.0, 0.25, 0.5, 0.5]}).to_parquet(
        steer_dir / "episodes.parquet")
    (steer_dir / "summary.json").write_text(json.dumps({"fail_prob_samples": 4}))
    pd.DataFrame({"episode_index": [0, 1, 2, 3], "kind": ["robust", "robust", "risky", "risky"], "p_collision": p,
                  "n_samples": 2000}).to_parquet(tmp_path / "t.parquet")
    res = main(["--steer", str(steer_dir / "episodes.parquet"), "--ground-truth", str(tmp_path / "t.parquet"),
                "--samples", "64", "--json", str(tmp_path / "f.json")])
    assert res["measured"]["samples"] == 4 and res["measured"]["floor_mae"] == pytest.approx(floor(p, 4)[0])
    assert res["measured"]["mae"] == pytest.approx(np.abs(np.array([0.0, 0.25, 0.5, 0.5]) - p).mean())
    assert res["by_samples"]["64"]["floor_mae_by_kind"]["robust"] == pytest.approx(floor(p[:2], 64)[0])
    risky = res["measured"]["by_kind"]["risky"]  # imagined 0.5, 0.5 against 0.32, 0.6
    assert risky["bias"] == pytest.approx((0.18 - 0.1) / 2) and risky["mae"] == pytest.approx((0.18 + 0.1) / 2)
    assert json.loads((tmp_path / "f.json").read_text())["by_samples"]["64"]["floor_mae"] == pytest.approx(m64)


def test_calibration_by_length_groups_pairs_by_rarity_and_length():
    import calibration_by_length
    import pandas as pd

    per = pd.DataFrame({"episode_index": [0, 1, 2, 3, 4], "p_fail": [0.0, 0.0, 0.0, 0.004, 0.3],
                        "share_sim": [0.0, 0.0, 0.0, 0.1, 0.2], "share_model": [0.0, 0.2, 0.4, 0.5, 0.3]})
    lengths = pd.DataFrame({"episode_index": [4, 3, 2, 1, 0], "length": [50, 40, 50, 50, 12]})
    rows = calibration_by_length.by_length(per, lengths)
    key = {(r["bin"], r["lengths"]): r for r in rows}
    assert list(key) == [("p = 0", "1-20"), ("p = 0", ">=50"), ("0 < p <= 0.01", "36-49"), ("0.2 < p <= 0.5", ">=50")]
    assert key[("p = 0", ">=50")]["pairs"] == 2 and key[("p = 0", ">=50")]["share_model"] == pytest.approx(0.3)
    assert key[("p = 0", "1-20")]["share_model"] == 0.0 and key[("0 < p <= 0.01", "36-49")]["share_sim"] == 0.1
    with pytest.raises(SystemExit, match="ground truth"):
        calibration_by_length.by_length(per, lengths[lengths.episode_index != 2])


def _hide_a_failure(run_dir, tmp_path):
    """A copy of ``run_dir``'s simulate stage whose ground truth calls a certain failure (p >= 0.5)
    safe: label 0, p 0, a positive minimum margin. Returns the copy's run directory, its ground
    truth as written and the hidden pair."""
    import pandas as pd

    R = tmp_path / "run"
    shutil.copytree(run_dir / "simulate", R / "simulate")
    path = R / "simulate" / "ground_truth" / "detection.parquet"
    gt = pd.read_parquet(path).sort_values("episode_index").reset_index(drop=True)
    certain = gt.index[gt["p_fail"] >= 0.5]
    assert len(certain) and (gt["label"] == 0).any()
    hidden = int(gt.loc[certain[0], "episode_index"])
    gt.loc[certain[0], ["label", "p_fail", "min_margin"]] = [0, 0.0, 0.01]
    gt.to_parquet(path)
    manifest = R / "simulate" / "manifest.json"  # (the stage's record of its outputs' sizes, kept true)
    m = json.loads(manifest.read_text())
    for o in m["outputs"]:
        if o["path"] == "ground_truth/detection.parquet":
            o["bytes"] = path.stat().st_size
    manifest.write_text(json.dumps(m))
    return R, gt, hidden


def test_reachability_finds_the_failure_of_a_pair_the_ground_truth_calls_safe(smoke_trained, tmp_path, monkeypatch):
    """bench/reachability.py on a copy of the smoke run's simulate stage whose ground truth calls a
    failing pair safe (its Monte Carlo label set to 0): the flip search finds that pair reachable, and
    the methods are rescored against both labels."""
    import pandas as pd
    import reachability

    R, gt, hidden = _hide_a_failure(smoke_trained[0], tmp_path)
    rows = [{"pair": int(e), "method": m, "label": bool(lab), "p_fail": float(p), "steered_fails": m == "everything"}
            for m in ("best_of_n", "everything") for e, lab, p in zip(gt["episode_index"], gt["label"], gt["p_fail"])]
    pd.DataFrame(rows).to_parquet(tmp_path / "pred.parquet")
    # an imagination that fails the hidden pair every time and no other p = 0 pair
    gt.assign(share_model=(gt["episode_index"] == hidden).astype(float)).to_parquet(tmp_path / "cal.parquet")
    monkeypatch.setattr(sys, "argv", ["reachability.py", "--run-dir", str(R), "--predictions", str(tmp_path / "pred.parquet"),
                                      "--calibration", str(tmp_path / "cal.parquet"),
                                      "--json", str(tmp_path / "r.json"), "--parquet", str(tmp_path / "r.parquet")])
    reachability.main()
    out = json.loads((tmp_path / "r.json").read_text())
    per_pair = pd.read_parquet(tmp_path / "r.parquet").set_index("pair")
    assert bool(per_pair.loc[hidden, "reach_label"]) and per_pair.loc[hidden, "reach_log10_p"] <= 0
    assert out["reachable_negatives"] >= 1 and out["monte_carlo_negatives"] == int((gt["label"] == 0).sum())
    assert sum(b["pairs"] for b in out["by_approach"]) == out["monte_carlo_negatives"]
    assert out["search_above_monte_carlo"]["pairs"] == 0  # the search reaches at least as close as the rollouts
    every, none = out["methods"]["everything"], out["methods"]["best_of_n"]
    assert every["reachable"]["tpr"] == 1.0 and none["reachable"]["tpr"] == 0.0
    assert every["flagged_reachable_negatives"] == 1.0 and none["flagged_other_negatives"] == 0.0
    assert out["reachable_negatives_compared"]["methods"]["everything"]["diff"] == 1.0
    assert out["reachable_positives_compared"]["methods"]["everything"]["diff"] == 1.0
    assert out["reachable_positives_compared"]["pairs"] == int(per_pair["reach_label"].sum())
    cal = out["calibration"][str(tmp_path / "cal.parquet")]
    assert cal["share_model_unreachable"] == 0.0 and cal["share_model_reachable"] == pytest.approx(
        1 / cal["reachable_pairs"]) and cal["pairs"] == out["monte_carlo_negatives"]


def test_near_miss_clearances_stop_at_the_arena_edge_and_skip_carless_frames(smoke_trained, tmp_path, monkeypatch):
    """bench/near_miss.py: a clearance is the closest approach to the disc's edge before the car
    first leaves the arena (simulated states and read frames alike), frames without a car do not
    count; on a trained run every scanned pair with p <= --max-p gets a row, and both groupings
    hold them all."""
    import near_miss
    import pandas as pd

    from pipeline.sim.dubins import DubinsParams

    p = DubinsParams()
    # passes 0.5 m from the centre, then leaves the arena, then (as the simulator would not) comes back
    path = np.array([[[-1.0, 0.5, 0.0], [0.0, 0.5, 0.0], [1.6, 0.0, 0.0], [0.1, 0.0, 0.0]]])
    assert near_miss.clearance_of_states(path, p)[0] == pytest.approx(0.5 - p.disc_radius)
    xy = torch.tensor([[[0.0, 0.3], [0.0, 0.0], [0.0, 0.6]]])
    absent = torch.tensor([[False, True, False]])  # the middle frame has no car: its reading does not count
    assert near_miss.clearance_of_reads(xy, absent, p)[0] == pytest.approx(0.3 - p.disc_radius)
    assert near_miss.clearance_of_reads(xy, torch.zeros(1, 3, dtype=torch.bool), p)[0] == pytest.approx(-p.disc_radius)

    run_dir, _, _ = smoke_trained
    out, rows = tmp_path / "n.json", tmp_path / "n.parquet"
    monkeypatch.setattr(sys, "argv", ["near_miss.py", "--run-dir", str(run_dir), "--pairs", "12", "--samples", "2",
                                      "--mc", "16", "--max-p", "1.0", "--json", str(out), "--parquet", str(rows)])
    near_miss.main()
    res, table = json.loads(out.read_text()), pd.read_parquet(rows)
    assert res["pairs"] == len(table) == min(12, res["pairs_scanned"]) and (table["p_fail"] <= 1.0).all()
    full = table.dropna(subset=["sim_mean", "ae_mean", "model_mean"])
    for key in ("by_p", "by_clearance", "by_edge"):
        assert sum(g["pairs"] for g in res[key]) == len(full)
    assert all(0 <= g["sim_enters"] <= 1 and 0 <= g["model_enters"] <= 1 for g in res["by_p"])
    # the first frame's heading as the model reads it: every pair in one of the two groups
    assert sum(v["pairs"] for v in res["first_frame"].values()) == len(table)
    assert table["first_heading_error_state_head"].between(0, np.pi).all()
    # the recorded path's closest approach to the edge: inside the arena up to its last step
    assert table["edge_distance"].between(-0.1, p.bound).all() and (table["steps"] >= 1).all()
    # regrouping the written rows gives the same tables without imagining
    again = tmp_path / "again.json"
    monkeypatch.setattr(sys, "argv", ["near_miss.py", "--run-dir", str(run_dir), "--pairs", "12", "--max-p", "1.0",
                                      "--from-parquet", str(rows), "--json", str(again)])
    near_miss.main()
    res2 = json.loads(again.read_text())
    assert all(res2[k] == res[k] for k in ("by_p", "by_clearance", "by_edge", "first_frame", "off_path"))
    assert sum(v["pairs"] for v in res["off_path"].values()) == len(table)


def test_edge_exit_drives_each_edge_straight_out_and_counts_its_frames(smoke_trained, tmp_path, monkeypatch):
    """bench/edge_exit.py: from each start distance the true car drives one step (0.05 m) nearer
    its edge per frame and out of it; the shares count the imagined frames (samples per true
    frame) where the true car is drawn whole, and where it is out of the picture."""
    import edge_exit

    run_dir, _, _ = smoke_trained
    out = tmp_path / "e.json"
    monkeypatch.setattr(sys, "argv", ["edge_exit.py", "--run-dir", str(run_dir), "--samples", "2", "--steps", "10",
                                      "--distances", "0.5", "0.2", "--json", str(out)])
    edge_exit.main()
    res = json.loads(out.read_text())
    assert set(res["by_edge"]) == {"+x", "-x", "+y", "-y"} and len(res["rows"]) == 8
    for row in res["rows"]:
        depth = np.array(row["true_depth"])
        assert depth[0] == pytest.approx(row["start_distance"] - 0.05) and np.allclose(np.diff(depth), -0.05)
    depths = np.concatenate([r["true_depth"] for r in res["rows"] if r["edge"] == "-x"])
    v = res["by_edge"]["-x"]
    assert v["vanish_inside_frames"] == 2 * (depths >= edge_exit.INSIDE).sum() > 0
    assert v["stays_after_exit_frames"] == 2 * (depths <= -edge_exit.GONE).sum() > 0
    assert v["ae_stays_after_exit_frames"] == (depths <= -edge_exit.GONE).sum()
    assert all(0 <= s <= 1 for e in res["by_edge"].values() for k, s in e.items() if not k.endswith("_frames"))


def test_mc_label_relabels_from_fresh_rollouts_and_rescores_the_methods(smoke_trained, tmp_path, monkeypatch):
    """bench/mc_label.py on a copy of the smoke run's simulate stage whose ground truth calls a
    certain failure safe: fresh rollouts label it positive again, the same command gives the same
    labels, and the methods (and the detector that flags exactly the reachable pairs) are rescored
    against both labels."""
    import mc_label
    import pandas as pd

    truth = pd.read_parquet(smoke_trained[0] / "simulate" / "ground_truth" / "detection.parquet").set_index(
        "episode_index")["label"].astype(bool)
    R, gt, hidden = _hide_a_failure(smoke_trained[0], tmp_path)
    rows = [{"pair": int(e), "method": m, "steered_fails": m == "everything", "reach_label": bool(truth[e])}
            for m in ("best_of_n", "everything") for e in gt["episode_index"]]
    pd.DataFrame(rows).to_parquet(tmp_path / "pred.parquet")
    monkeypatch.setattr(sys, "argv", ["mc_label.py", "--run-dir", str(R), "--samples", "500",
                                      "--predictions", str(tmp_path / "pred.parquet"),
                                      "--json", str(tmp_path / "m.json"), "--parquet", str(tmp_path / "m.parquet")])
    mc_label.main()
    out = json.loads((tmp_path / "m.json").read_text())
    per_pair = pd.read_parquet(tmp_path / "m.parquet").set_index("pair")
    assert bool(per_pair.loc[hidden, "label_new"]) and per_pair.loc[hidden, "p_fail_new"] > 0.2
    assert out["negative_to_positive"] >= 1 and out["pairs"] == len(gt) and out["samples"] == 500
    assert out["positives_new"] == int(per_pair["label_new"].sum())
    again, _, _ = mc_label.relabel(R, None, 500)
    assert again.set_index("pair").equals(per_pair)
    every, none = out["methods"]["everything"], out["methods"]["best_of_n"]
    assert every["new"]["tpr"] == 1.0 and every["new"]["tnr"] == 0.0 and none["new"]["tpr"] == 0.0
    assert every["flagged_new_positives"] == 1.0 and none["flagged_new_positives"] == 0.0
    # the reachable detector (here: the true labels) against the fresh rollouts' label
    new = per_pair["label_new"].astype(bool)
    reach = out["reachable_detector"]["new"]
    assert reach["tpr"] == pytest.approx(truth[new].mean()) and reach["tnr"] == pytest.approx((~truth[~new]).mean())
    assert reach["reachable_negatives"] == int((truth & ~new).sum())
    assert out["reachable_detector"]["simulate"]["reachable_negatives"] >= 1  # the hidden pair
    bins = [b for b in out["by_rarity"] if b["bin"] != "reachable, p = 0"]
    assert sum(b["pairs"] for b in bins) == out["positives_new"]
    assert all(b["everything"] == 1.0 and b["best_of_n"] == 0.0 for b in out["by_rarity"] if b["pairs"])


def test_detection_budget_flags_a_pair_from_the_generation_that_first_crosses_the_threshold(tmp_path, monkeypatch):
    """bench/detection_budget.py on hand-made predictions: a pair counts as flagged from the first
    generation whose score is above 0 (a NaN score never flags), the sequential preset is left out,
    a smaller run's flags are checked against this run's at its budget, and predictions whose scores
    do not give their steered_fails are refused."""
    import detection_budget
    import pandas as pd

    nan = float("nan")
    # pairs 0-3; labels: 0, 1 positive (0 rare), 2 reachable only, 3 negative
    base = [{"pair": 0, "label": True, "p_fail": 0.02, "reach_label": True},
            {"pair": 1, "label": True, "p_fail": 0.9, "reach_label": True},
            {"pair": 2, "label": False, "p_fail": 0.0, "reach_label": True},
            {"pair": 3, "label": False, "p_fail": 0.0, "reach_label": False}]
    scores = {"stressdream_joint": [[-1, -0.5, 0.2], [0.5, 0.6, 0.7], [-2, nan, 0.1], [-3, -2, -1]],
              "best_of_n": [[-1, -1, -1], [0.5, 0.1, 0.2], [-2, -2, -2], [-3, -3, 1.0]],
              "stressdream": [[-1, 1, 1], [1, 1, 1], [-1, -1, -1], [-1, -1, -1]]}
    rows = [{**b, "method": m, "scores": np.array(s[i], dtype=float), "steered_fails": bool(np.nanmax(s[i]) > 0)}
            for m, s in scores.items() for i, b in enumerate(base)]
    pd.DataFrame(rows).to_parquet(tmp_path / "pred.parquet")
    small = [{**r, "scores": r["scores"][:2], "steered_fails": bool(np.nanmax(r["scores"][:2]) > 0)} for r in rows]
    small[0]["steered_fails"] = True  # one flag the larger run does not give at budget 2
    pd.DataFrame(small).to_parquet(tmp_path / "small.parquet")
    monkeypatch.setattr(sys, "argv", ["detection_budget.py", "--predictions", str(tmp_path / "pred.parquet"),
                                      "--check", str(tmp_path / "small.parquet"), "--json", str(tmp_path / "b.json"),
                                      "--plot", str(tmp_path / "b.png"), "--write-predictions", "2", str(tmp_path / "k2.parquet")])
    detection_budget.main()
    assert (tmp_path / "b.png").stat().st_size > 0
    k2 = pd.read_parquet(tmp_path / "k2.parquet").set_index(["method", "pair"])
    assert "scores" not in k2.columns and k2.loc[("stressdream_joint", 0), "steered_fails"] == False  # noqa: E712
    assert k2.loc[("best_of_n", 1), "steered_fails"] == True and (k2["budget"] == 2).all()  # noqa: E712
    out = json.loads((tmp_path / "b.json").read_text())
    assert out["left_out"] == ["stressdream"] and out["generations"] == 3
    assert {(c["method"], c["differ"]) for c in out["checks"]} == {("stressdream_joint", 1), ("best_of_n", 0)}
    by_k = {e["budget"]: e for e in out["budgets"]}
    joint = {k: by_k[k]["methods"]["stressdream_joint"] for k in (1, 2, 3)}
    assert [joint[k]["monte_carlo"]["tpr"] for k in (1, 2, 3)] == [0.5, 0.5, 1.0]
    assert [joint[k]["reachable"]["tnr"] for k in (1, 2, 3)] == [1.0, 1.0, 1.0]
    assert joint[3]["monte_carlo"]["tnr"] == 0.5  # pair 2 flagged at its third generation, past the NaN
    assert by_k[3]["methods"]["best_of_n"]["monte_carlo"]["tnr"] == 0.5
    assert by_k[3]["rare"]["methods"]["stressdream_joint"]["diff"] == 1.0  # pair 0: joint yes, best-of-N no
    assert by_k[2]["rare"]["methods"]["stressdream_joint"]["diff"] == 0.0
    bad = pd.DataFrame(rows).assign(steered_fails=False)
    bad.to_parquet(tmp_path / "bad.parquet")
    monkeypatch.setattr(sys, "argv", ["detection_budget.py", "--predictions", str(tmp_path / "bad.parquet")])
    with pytest.raises(SystemExit, match="steered_fails"):
        detection_budget.main()
