"""``stage=train_world_model`` and ``stage=train_critic`` through the real CLI (smoke sizes)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import PIPELINE, run_cli
from pipeline.critics import load_critic
from pipeline.rundir import RunDir
from pipeline.world_models import load_world_model

# longer than the smoke profile so that a kill lands between checkpoints
RESUMABLE = ["world_model.train.vae_steps=60", "world_model.train.denoiser_steps=60",
             "world_model.train.checkpoint_every=5", "log.wandb=disabled"]


def test_world_model_stage_writes_model_metrics_and_logs(smoke_trained):
    run_dir, proc, _ = smoke_trained
    out = run_dir / "train_world_model"
    m = json.loads((out / "metrics.json").read_text())
    assert m["noise_dim"] == 5 * 4 * 4 * 4  # H x C x (32/8)^2
    for key in ("window_position_error", "copy_last_frame_error", "open_loop_error", "flips_only_error",
                "coverage_ratio", "heading_std_true", "fail_prob_corr", "fail_prob_pairs", "wall_time_s",
                "position_spread_ratio", "readout_error_real_frames", "learned_reader_error_real_frames"):
        assert key in m, key
    # the metrics' instrument (the renderer fitted to the frame) reads recorded frames to well
    # under a millimetre, whatever the world model learned
    assert m["readout_error_real_frames"] < 2e-3
    assert 0 < m["ae_position_error"] and 0 <= m["ae_heading_error_over_0.5_share"] <= 1
    assert m["position_std_true"] > 0
    assert m["position_spread_ratio"] == pytest.approx(m["position_std_model"] / m["position_std_true"])
    # recorded, not timed here: a loaded 2-core machine took 85 s, an idle one under 60 (speed is bench/'s)
    assert m["wall_time_s"] > 0
    assert m["window_position_error"] > 0 and m["heading_std_true"] > 0
    # beside the mean: the median, the share of imagined end frames without a car, the mean where drawn
    for k in ("window_position", "open_loop"):
        assert m[f"{k}_error_median"] > 0 and 0 <= m[f"{k}_car_absent_share"] <= 1
        if m[f"{k}_car_absent_share"] == 0:
            assert m[f"{k}_error_car_present"] == pytest.approx(m["window_position_error" if k == "window_position"
                                                                  else "open_loop_error"], rel=1e-5)
    # the spread correction is fitted, saved with the model and reported beside the raw sampler

    model = load_world_model(out)
    assert model.spread_correction and m["spread_gain"] > 1.2
    assert model.spread_gain() == pytest.approx(m["spread_gain"])
    assert m["coverage_ratio_uncorrected"] is not None
    # the pooled ratios' intervals over the pairs hold the ratios
    assert m["coverage_ratio_low"] <= m["coverage_ratio"] <= m["coverage_ratio_high"]
    assert m["position_spread_ratio_low"] <= m["position_spread_ratio"] <= m["position_spread_ratio_high"]
    # the heading read from the latent too, by a probe fitted on the training split, with its own
    # error on the truth's spread and on held-out frames beside it
    assert m["latent_probe_steps"] == 100 and m["latent_heading_error_median"] >= 0
    assert m["coverage_ratio_latent_low"] <= m["coverage_ratio_latent"] <= m["coverage_ratio_latent_high"]
    assert m["coverage_latent_instrument"] > 0 and m["coverage_ratio_latent_uncorrected"] is not None
    assert "noise_dim 320" in proc.stdout
    from PIL import Image

    assert Image.open(out / "samples.png").size[0] >= 128
    log = pd.read_parquet(out / "train_log.parquet")
    assert {"vae/recon_mse", "reader/mse", "denoiser/loss"} <= set(log["name"])
    # wandb offline run files under the run directory
    assert list((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    # the checkpoint loads and imagines
    wm = load_world_model(out)
    first = torch.zeros(2, 1, *wm.latent_frame_shape)
    noise = torch.randn(2, 2, *wm.noise_shape())
    lat = wm.imagine(first, torch.zeros(2, 7, 1), noise)
    assert lat.shape == (2, 7, *wm.latent_frame_shape)
    assert not (run_dir / ".train_world_model.resume").exists(), "checkpoints are removed once the stage completes"


def test_critic_stage_writes_critic_and_metrics(smoke_trained):
    run_dir, _, proc = smoke_trained
    out = run_dir / "train_critic"
    m = json.loads((out / "metrics.json").read_text())
    for key in ("margin_mae_near_disc", "frame_accuracy", "episode_accuracy", "wall_time_s",
                "recon_margin_mae_near_disc", "recon_frame_recall_inside"):
        assert key in m
    # it learned from the trained world model's reconstructions too
    manifest = json.loads((out / "manifest.json").read_text())
    assert "stage:train_world_model" in manifest["inputs"] and m["reconstruction_fraction"] == 0.5
    critic = load_critic(out)
    assert critic.spec.located_variance == m["located_variance"] > 0
    # frames of the scene with the car near the disc (a critic reads noise as "no car located")
    from pipeline.sim.dubins import DubinsParams
    from pipeline.sim.render import render

    states = np.array([[0.3, 0.0, 0.0], [0.45, 0.1, 1.0], [0.35, -0.2, 2.0]] * 2)
    frames = torch.from_numpy(render(states, DubinsParams(), 64)).permute(0, 3, 1, 2).float() / 255
    video = frames.reshape(2, 1, 3, 3, 64, 64).clone().requires_grad_(True)
    s = critic.score(video)
    assert s.shape == (2,)
    s.sum().backward()
    assert video.grad.abs().sum() > 0
    assert "[train_critic] held-out margin error" in proc.stdout


def test_a_world_model_at_a_larger_size_reconstructs_the_critics_frames_from_frames_at_its_own_size(smoke_run):
    """``world_model.image_size=64`` with the critic at 32: the world model gets the recorded
    64x64 frames (not the critic's 32x32 ones upsampled); at 32 the critic's own frames."""
    from pipeline.compose import compose
    from pipeline.critics.train_margin import reconstruction_source
    from pipeline.data.frames import load_frames

    wm_train = smoke_run / "simulate" / "wm_train"
    small = load_frames(wm_train, size=32).images
    big = reconstruction_source(compose(["profile=smoke", "world_model.image_size=64"]), wm_train, small)
    assert big.shape == (len(small), 64, 64, 3) and big.dtype == np.uint8
    # the same frames: area-averaged to 32 they are the critic's
    pooled = big.reshape(len(small), 32, 2, 32, 2, 3).astype(float).mean(axis=(2, 4))
    assert np.abs(pooled - small).max() <= 1
    assert reconstruction_source(compose(["profile=smoke"]), wm_train, small) is small


def test_trained_stages_are_reused(smoke_trained):
    run_dir, _, _ = smoke_trained
    proc = run_cli("run", "stage=train_critic", "profile=smoke", f"run_dir={run_dir}", check=True)
    assert "[train_critic] reused" in proc.stdout


def test_other_demos_resimulate_but_reuse_the_trained_world_model_and_critic(smoke_trained, tmp_path):
    """The world model and the critic read the simulator's ``wm_train`` part (and the world model
    ``detection_eval``): a run that changes only the demos re-simulates and re-ingests, and reuses
    both; one that changes ``wm_train`` would retrain them (its part's fingerprint changes)."""
    run_dir = tmp_path / "run"
    shutil.copytree(smoke_trained[0], run_dir)
    before = json.loads((run_dir / "simulate" / "manifest.json").read_text())
    proc = run_cli("run", "stage=steer", "profile=smoke", f"run_dir={run_dir}", "simulate.demos_risky=3",
                   "log.wandb=disabled", check=True)
    assert "[simulate] running" in proc.stdout and "[ingest] running" in proc.stdout
    assert "[train_world_model] reused" in proc.stdout and "[train_critic] reused" in proc.stdout
    after = json.loads((run_dir / "simulate" / "manifest.json").read_text())
    assert after["result"]["demos"]["episodes"] == 5 and after["run_id"] != before["run_id"]
    assert {k for k in after["parts"] if after["parts"][k] != before["parts"][k]} == {"demos"}
    wm = json.loads((run_dir / "train_world_model" / "manifest.json").read_text())
    assert wm["inputs"]["stage:simulate"] == {"parts": {p: after["parts"][p] for p in ("wm_train", "detection_eval")}}


def test_the_simulators_parts_depend_only_on_their_own_settings(tmp_path):
    """What ``parts`` declares holds for the written data: other demos leave the tables of
    ``wm_train`` and ``detection_eval`` (frames, actions, states, ground truth) as they were."""
    from pipeline.compose import compose
    from pipeline.dag import get_stage, part_fingerprints
    from pipeline.sim.datasets import simulate_all

    def sim(out, *overrides):
        cfg = compose(["profile=smoke", *overrides])
        simulate_all(out, cfg.sim, cfg.simulate, cfg.seed)
        return part_fingerprints(get_stage("simulate"), cfg)

    a, b = sim(tmp_path / "a"), sim(tmp_path / "b", "simulate.demos_risky=3")
    assert a["wm_train"] == b["wm_train"] and a["detection_eval"] == b["detection_eval"] and a["demos"] != b["demos"]
    for part in ("wm_train", "detection_eval"):
        files = sorted(q.relative_to(tmp_path / "a") for q in (tmp_path / "a" / part).rglob("*.parquet"))
        assert files
        for f in files:  # the tables (frames as PNG bytes, actions, states); not the files' own metadata
            pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "a" / f), pd.read_parquet(tmp_path / "b" / f))
    for gt in ("wm_train.parquet", "detection.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "a" / "ground_truth" / gt),
                                      pd.read_parquet(tmp_path / "b" / "ground_truth" / gt))
    assert len(pd.read_parquet(tmp_path / "b" / "ground_truth" / "demos.parquet")) == 5
    c = part_fingerprints(get_stage("simulate"), compose(["profile=smoke", "simulate.wm_train_episodes=7"]))
    assert c["wm_train"] != a["wm_train"] and c["demos"] == a["demos"]


@pytest.mark.reliability
@pytest.mark.slow
def test_same_seed_same_model_and_a_killed_run_resumes_to_it(smoke_run, tmp_path):
    """SIGKILL mid-training, rerun: it resumes from the checkpoint and ends with the same weights
    (and so the same generations) as an uninterrupted run with the same seed."""
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(smoke_run, a)
    shutil.copytree(smoke_run, b)
    run_cli("run", "stage=train_world_model", "profile=smoke", f"run_dir={a}", *RESUMABLE, check=True)

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen([*PIPELINE, "run", "stage=train_world_model", "profile=smoke", f"run_dir={b}", *RESUMABLE],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 120
    state = None
    while time.time() < deadline and proc.poll() is None:
        found = list(b.glob(".train_world_model.resume/*/train_state.pt"))
        if found:
            st = torch.load(found[0], weights_only=False)
            if st["phase"] == "denoiser" and st["step"] >= 5:
                state = st
                break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert state is not None, "no denoiser checkpoint appeared before the run ended"
    assert RunDir(b).manifest("train_world_model") is None

    rerun = run_cli("run", "stage=train_world_model", "profile=smoke", f"run_dir={b}", *RESUMABLE, check=True)
    assert "resuming from denoiser step" in rerun.stdout
    resumed = json.loads((b / "train_world_model" / "metrics.json").read_text())["resumed_from"]
    assert resumed["phase"] == "denoiser" and resumed["step"] >= 5
    sa = torch.load(a / "train_world_model" / "model.pt", weights_only=False)["state_dict"]
    sb = torch.load(b / "train_world_model" / "model.pt", weights_only=False)["state_dict"]
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    ma = json.loads((a / "train_world_model" / "metrics.json").read_text())
    mb = json.loads((b / "train_world_model" / "metrics.json").read_text())
    assert ma["window_position_error"] == mb["window_position_error"]
    assert ma["coverage_ratio"] == mb["coverage_ratio"]


@pytest.mark.reliability
@pytest.mark.slow
def test_train_world_model_refuses_unloadable_ctrl_world_and_bad_sizes(smoke_run, tmp_path):
    run_dir = tmp_path / "r"
    shutil.copytree(smoke_run, run_dir)
    # DROID's 7-dim pose statistics cannot normalise the embedded task's 1-dim poses (one line, exit 2)
    proc = run_cli("run", "stage=train_world_model", "profile=smoke", "world_model=ctrl_world", f"run_dir={run_dir}")
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "pose_stats=droid has 7 dimensions" in last and "Traceback" not in proc.stderr
    # Ctrl-World's default components are hub ids: offline they cannot load (one line, exit 2)
    proc = run_cli("run", "stage=train_world_model", "profile=smoke", "world_model=ctrl_world",
                   "world_model.pose_stats=dataset", f"run_dir={run_dir}")
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "could not load its components" in last and "Traceback" not in proc.stderr
    proc = run_cli("run", "stage=train_world_model", "profile=smoke", "world_model.image_size=48", f"run_dir={run_dir}")
    assert proc.returncode == 2 and "multiple of 32" in proc.stderr
    assert RunDir(run_dir).manifest("train_world_model") is None
