"""Fine-tuning Ctrl-World on the task's LeRobot data (``pipeline/world_models/train_ctrl_world.py``,
``stage=train_world_model world_model=ctrl_world``) on a tiny configuration of the same classes
and a tiny three-camera DROID-style dataset written by the test."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch

from tiny_backends import tiny_ctrl_world_spec, write_droid_dataset, write_tiny_ctrl_world

pytestmark = pytest.mark.real_backend


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    d = tmp_path_factory.mktemp("cw_ft")
    cw = write_tiny_ctrl_world(d / "cw")
    return {**cw, "data": write_droid_dataset(d / "droid", lengths=(30, 33, 27))}


def _card():
    from pipeline.data.cards import load_card

    return load_card("block_stack")


def _episodes(root):
    from pipeline.data.lerobot_io import open_dataset

    meta = open_dataset(root).meta.episodes
    return pd.DataFrame({"episode_index": meta["episode_index"], "dataset_from_index": meta["dataset_from_index"],
                         "dataset_to_index": meta["dataset_to_index"]})


def _model(assets):
    from pipeline.world_models.ctrl_world import CtrlWorld

    return CtrlWorld.from_pretrained(tiny_ctrl_world_spec(task="stack"), assets["svd"], assets["clip"],
                                     str(assets["checkpoint"]))


def _fc(**kw):
    from pipeline.config import CtrlWorldFinetuneConfig

    return CtrlWorldFinetuneConfig(**{"steps": 6, "batch_size": 4, "lr": 1e-3, "checkpoint_every": 3,
                                      "gradient_checkpointing": False, "eval_windows": 4, "video_every": 0, **kw})


class _Stop(Exception):
    pass


class _KillAt:
    """A tracker whose log raises at a step (an interrupted run)."""

    run = None

    def __init__(self, step):
        self.step = step

    def log(self, metrics, step=None):
        if step == self.step:
            raise _Stop


def test_latent_cache_is_reused_and_rebuilt_when_a_frame_changes(assets, tmp_path):
    import shutil

    import pyarrow.parquet as pq

    from pipeline.world_models.train_ctrl_world import cached_latents

    data = tmp_path / "droid"
    shutil.copytree(assets["data"], data)
    model, card, eps = _model(assets), _card(), _episodes(data)
    first, info1 = cached_latents(model, data, card, eps, tmp_path / "cache", progress=False)
    again, info2 = cached_latents(model, data, card, eps, tmp_path / "cache", progress=False)
    assert not info1["reused"] and info2["reused"] and info1["key"] == info2["key"]
    assert [len(e.latents) for e in first] == [10, 11, 9]  # 30, 33, 27 frames at 15 fps -> 5 fps
    torch.testing.assert_close(again[1].latents, first[1].latents)
    # change one frame of one camera: the key changes and the latents are rebuilt
    f = next((data / "data").rglob("*.parquet"))
    t = pq.read_table(f)
    col = t.column("observation.images.wrist_left").to_pylist()
    from io import BytesIO

    from PIL import Image

    img = np.asarray(Image.open(BytesIO(col[3]["bytes"]))).copy()
    img[:] = 255 - img
    buf = BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    col[3] = {**col[3], "bytes": buf.getvalue()}
    idx = t.schema.get_field_index("observation.images.wrist_left")
    pq.write_table(t.set_column(idx, t.schema.field(idx), [col]), f)
    rebuilt, info3 = cached_latents(model, data, card, eps, tmp_path / "cache", progress=False)
    assert not info3["reused"] and info3["key"] != info1["key"]
    assert not torch.allclose(rebuilt[0].latents[1], first[0].latents[1])  # frame 3 at 15 fps = frame 1 at 5 fps
    torch.testing.assert_close(rebuilt[1].latents, first[1].latents)


@pytest.mark.parametrize("mode", ["full", "lora"])
@pytest.mark.slow
def test_finetune_lowers_the_loss_and_resumes_from_the_saved_step(assets, tmp_path, mode):
    from pipeline.distributed import Dist
    from pipeline.world_models.train_ctrl_world import (all_windows, cached_latents, draws, finetune, heldout_loss,
                                                        merged_state_dict)

    card = _card()
    model = _model(assets)
    eps, _ = cached_latents(model, assets["data"], card, _episodes(assets["data"]), tmp_path / "cache", progress=False)
    train, held = eps[:2], eps[2:]
    # the loss on the training clips (fixed noise and sigma: the per-step loss is as noisy as sigma) goes down
    clips = all_windows(train, model.spec)
    fixed = draws(model, len(clips), torch.Generator().manual_seed(5))
    cpu = torch.device("cpu")
    start = heldout_loss(model, train, clips, fixed, cpu)
    fc = _fc(steps=40, checkpoint_every=100, lr=3e-3 if mode == "full" else 1e-2, lora_rank=4, mode=mode)
    out = finetune(model, train, held, fc, 0, dist=Dist(), resume_dir=tmp_path / "long", device=cpu, progress=False)
    end = heldout_loss(model, train, clips, fixed, cpu)
    assert end < 0.8 * start, (start, end)
    assert np.isfinite(out["heldout_loss_before"]) and np.isfinite(out["heldout_loss_after"])
    sd = merged_state_dict(model)
    assert not any(".lora_" in k or ".base_layer." in k for k in sd)
    assert set(sd) == set(_model(assets).state_dict())  # the plain Ctrl-World keys: loads strictly

    if mode == "lora":
        # reduced precision: bf16 autocast, fp16 autocast with loss scaling (here on the CPU)
        for precision in ("bf16", "fp16"):
            short = finetune(_model(assets), train, held, _fc(steps=2, precision=precision, mode=mode, lora_rank=4), 0,
                             dist=Dist(), resume_dir=tmp_path / precision, device=cpu, progress=False)
            assert all(np.isfinite(h["value"]) for h in short["history"]) and short["steps"] == 2
        return  # resuming restores the trainable parameters by name: the same code as full fine-tuning
    # an interrupted run resumes from its checkpoint and ends where the uninterrupted one does
    fc = _fc(mode=mode, lora_rank=4)
    whole = finetune(_model(assets), train, held, fc, 0, dist=Dist(), resume_dir=tmp_path / "a",
                     device=torch.device("cpu"), progress=False)
    with pytest.raises(_Stop):
        finetune(_model(assets), train, held, fc, 0, dist=Dist(), resume_dir=tmp_path / "b",
                 device=torch.device("cpu"), tracker=_KillAt(5), progress=False)
    assert [p.name for p in (tmp_path / "b").glob("ckpt_*.pt")] == ["ckpt_000003.pt"]
    resumed = finetune(_model(assets), train, held, fc, 0, dist=Dist(), resume_dir=tmp_path / "b",
                       device=torch.device("cpu"), progress=False)
    assert resumed["resumed_from"] == 3 and resumed["steps_run"] == 3
    np.testing.assert_allclose([h["value"] for h in resumed["history"]], [h["value"] for h in whole["history"]],
                               rtol=1e-4)


def _args(assets, run_dir, cache, *extra, wandb="disabled"):
    return ["run", "stage=train_world_model", f"run_dir={run_dir}", f"log.wandb={wandb}", "world_model=ctrl_world",
            f"world_model.svd_model={assets['svd']}", f"world_model.clip_model={assets['clip']}",
            f"world_model.checkpoint={assets['checkpoint']}", "world_model.height=32", "world_model.width=48",
            "world_model.sampling_steps=2", "world_model.action_hidden=32", f"dataset.root={assets['data']}",
            "dataset.card=block_stack", "world_model.finetune.steps=4", "world_model.finetune.batch_size=4",
            "world_model.finetune.lr=1e-3", "world_model.finetune.checkpoint_every=2",
            "world_model.finetune.gradient_checkpointing=false", "world_model.finetune.eval_frames=4",
            "world_model.finetune.video_every=2", f"world_model.finetune.latent_cache={cache}", *extra]


@pytest.mark.reliability
@pytest.mark.slow
def test_two_processes_follow_the_one_process_loss_curve(assets, tmp_path):
    """``accelerate launch --num_processes 2`` with the same global batch: the same loss curve
    and weights as one process (float summation order aside); the second run reuses the latents."""
    from conftest import run_cli

    cache = tmp_path / "cache"
    one = run_cli(*_args(assets, tmp_path / "one", cache, wandb="offline"))
    assert one.returncode == 0, one.stderr[-3000:]
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", "29563",
           "-m", "pipeline", *_args(assets, tmp_path / "two", cache)]
    two = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert two.returncode == 0, two.stderr[-3000:]
    m1 = json.loads((tmp_path / "one" / "train_world_model" / "metrics.json").read_text())
    m2 = json.loads((tmp_path / "two" / "train_world_model" / "metrics.json").read_text())
    assert (m1["processes"], m2["processes"]) == (1, 2) and m1["steps"] == m2["steps"] == 4
    assert not m1["latent_cache"]["reused"] and m2["latent_cache"]["reused"]
    l1 = pd.read_parquet(tmp_path / "one" / "train_world_model" / "train_log.parquet")
    l2 = pd.read_parquet(tmp_path / "two" / "train_world_model" / "train_log.parquet")
    np.testing.assert_allclose(l2["value"], l1["value"], rtol=1e-4, atol=1e-6)
    w1 = torch.load(tmp_path / "one" / "train_world_model" / "ctrl_world.pt", weights_only=True)
    w2 = torch.load(tmp_path / "two" / "train_world_model" / "ctrl_world.pt", weights_only=True)
    # the two runs moved the weights alike: their difference is under 1% of how far they moved (Adam
    # normalises each coordinate, so where a gradient is ~0 float-order noise decides its step)
    w0 = torch.load(assets["checkpoint"], weights_only=True)
    moved = sum(float((w1[k] - w0[k]).abs().sum()) for k in w1)
    apart = sum(float((w2[k] - w1[k]).abs().sum()) for k in w1)
    assert moved > 0 and apart < 0.01 * moved, (apart, moved)
    assert len(m1["nominal_frame_mse_before"]) == len(m1["nominal_frame_mse_after"]) == 4
    assert np.isfinite(m1["heldout_loss_before"]) and np.isfinite(m1["heldout_loss_after"])
    videos = sorted(p.name for p in (tmp_path / "one" / "train_world_model" / "videos").iterdir())
    assert videos == ["final.mp4", "step_000002.mp4", "step_000004.mp4"]
    # wandb (offline run files): the loss curve and the held-out imagination videos
    logged = list((tmp_path / "one" / "wandb").glob("offline-run-*/files/media/videos/**/*.mp4"))
    assert len(logged) == 2
