"""``stage=finetune``: LeRobot-layout checkpoints, ``resume=true``, several processes under accelerate."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pandas as pd
import pytest
import torch
from conftest import SUMMATION_ORDER_GAP, relative_gap, run_cli
from safetensors.torch import load_file

SMOKE = ["profile=smoke", "log.wandb=disabled"]


def _copy(labelled, d):
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "finetune", ignore_errors=True)
    return d


def _weights(run_dir):
    return load_file(run_dir / "finetune" / "policy" / "model.safetensors")


@pytest.mark.reliability
@pytest.mark.slow
def test_checkpoints_in_lerobot_layout_and_resume_true_continues(labelled, tmp_path):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    import pipeline.policies.tiny_flow  # noqa: F401

    d = _copy(labelled, tmp_path / "run")
    # nothing to continue yet: exit 2, one line, nothing written
    proc = run_cli("run", "stage=finetune", f"run_dir={d}", "resume=true", *SMOKE)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "resume=true" in lines[0] and "holds no checkpoint" in lines[0]
    assert not (d / "finetune").exists()

    run_cli("run", "stage=finetune", f"run_dir={d}", "policy.steps=10", "policy.checkpoint_every=4",
            "policy.keep_checkpoints=null", *SMOKE, check=True)
    ck = d / "finetune" / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == ["000004", "000008", "000010", "last"]
    assert (ck / "last").resolve() == (ck / "000010").resolve()
    for step in ("000004", "000010"):
        pm = ck / step / "pretrained_model"
        assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
            p.name for p in pm.iterdir()}
        assert json.loads((ck / step / "training_state" / "training_step.json").read_text()) == {"step": int(step)}
        cfg = PreTrainedConfig.from_pretrained(str(pm))
        get_policy_class(cfg.type).from_pretrained(str(pm), config=cfg)  # lerobot's own loader
    # the last checkpoint is the final policy
    last = load_file(ck / "000010" / "pretrained_model" / "model.safetensors")
    final = _weights(d)
    assert all(torch.equal(last[k], final[k]) for k in final)

    # more steps + resume=true: continues from step 10 instead of starting over
    proc = run_cli("run", "stage=finetune", f"run_dir={d}", "policy.steps=16", "policy.checkpoint_every=4",
                   "policy.keep_checkpoints=2", "resume=true", *SMOKE, check=True)
    assert "resuming from step 10" in proc.stdout
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["resumed_from"] == 10 and m["steps"] == 16
    assert sorted(p.name for p in ck.iterdir()) == ["000012", "000016", "last"]  # keep_checkpoints=2
    log = pd.read_parquet(d / "finetune" / "train_log.parquet")
    assert log["step"].max() == 16 and 10 in set(log["step"])  # the history of the first 10 steps is kept
    assert any(not torch.equal(_weights(d)[k], final[k]) for k in final)
    # without resume=true the changed config starts from scratch
    proc = run_cli("run", "stage=finetune", f"run_dir={d}", "policy.steps=12", *SMOKE, check=True)
    assert "resuming" not in proc.stdout


def _launch(n, run_dir, *overrides, port):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", str(n),
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port",
           str(port), "-m", "pipeline", "run", "stage=finetune", f"run_dir={run_dir}", *overrides, *SMOKE]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


def _initial_weights(run_dir, args):
    """The weights stage=finetune starts from (its own builder, seed 0), for relative_gap."""
    from pipeline.compose import compose
    from pipeline.data.cards import load_card
    from pipeline.policies import trainees

    cfg = compose([*SMOKE, *args, f"run_dir={run_dir}"])
    root = json.loads((run_dir / "ingest" / "dataset.json").read_text())["root"]
    trainee, _ = trainees.tiny_flow(cfg.policy, load_card(cfg.dataset.card), root, cfg.seed, "cpu")
    return {k: v.detach().clone() for k, v in trainee.policy.state_dict().items()}


@pytest.mark.reliability
@pytest.mark.slow
def test_two_processes_give_the_one_process_run(labelled, tmp_path):
    one, two = _copy(labelled, tmp_path / "one"), _copy(labelled, tmp_path / "two")
    args = ["policy.steps=12", "policy.batch_size=16", "policy.checkpoint_every=6"]
    run_cli("run", "stage=finetune", f"run_dir={one}", *args, *SMOKE, check=True)
    proc = _launch(2, two, *args, port=29541)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("[finetune] flow_matching: 12 steps on 2 process(es)") == 1  # rank 0 reports
    m1 = json.loads((one / "finetune" / "metrics.json").read_text())
    m2 = json.loads((two / "finetune" / "metrics.json").read_text())
    assert m2["processes"] == 2 and m1["processes"] == 1
    # the same global batches, noise and gradient: the same model up to float summation order
    # (the all-reduce adds the two halves' gradients; one process sums the 16 samples at once)
    w1, w2 = _weights(one), _weights(two)
    assert relative_gap(w2, w1, _initial_weights(one, args)) < SUMMATION_ORDER_GAP
    for key in ("loss", "weighted_loss", "mean_weight", "risky_fraction"):
        assert m2["final"][key] == pytest.approx(m1["final"][key], rel=1e-4, abs=1e-6), key


@pytest.mark.reliability
def test_a_global_batch_the_processes_cannot_share_is_refused():
    from pipeline.config import FlowMatchingPolicyConfig, WeightingConfig
    from pipeline.distributed import Dist
    from pipeline.training.finetune import train

    pc = FlowMatchingPolicyConfig(name="flow_matching", batch_size=15)
    with pytest.raises(ValueError, match="not divisible by the 2 processes"):
        train(None, None, pc, WeightingConfig(name="robust"), 0, ckpt_root=None, dist=Dist(0, 2),
              device=torch.device("cpu"))
    pc = FlowMatchingPolicyConfig(name="flow_matching", batch_size=4, grad_accumulation=4)
    with pytest.raises(ValueError, match="more than each process's 2 samples"):
        train(None, None, pc, WeightingConfig(name="robust"), 0, ckpt_root=None, dist=Dist(0, 2),
              device=torch.device("cpu"))


class _ChunkLossPolicy(torch.nn.Module):
    """A tiny policy whose ``forward(batch, reduction="none")`` returns the loss per sample,
    chunk step and action dimension, ``(B, chunk, A)``, unless ``per_sample``."""

    def __init__(self, per_sample: bool):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(3, 2))
        self.per_sample = per_sample

    def forward(self, batch, reduction="mean"):
        per = (batch["x"] @ self.w - batch["y"]) ** 2  # (B, chunk, A)
        return (per.mean(dim=(1, 2)) if self.per_sample else per), {}


@pytest.mark.reliability
@pytest.mark.parametrize("grad_accumulation", [1, 2])
def test_a_loss_that_is_not_one_per_sample_stops_finetuning(grad_accumulation):
    """``forward(batch, reduction="none")`` returning ``(B, chunk, A)`` would broadcast against
    the ``(B,)`` weights without an error; the loop stops with one line instead."""
    import numpy as np

    from pipeline.config import FlowMatchingPolicyConfig, WeightingConfig
    from pipeline.distributed import Dist
    from pipeline.errors import UserError
    from pipeline.training.finetune import Trainee, train

    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(10, 5, 3, generator=g), torch.randn(10, 5, 2, generator=g)

    def trainee(per_sample):
        return Trainee(_ChunkLossPolicy(per_sample), lambda b: b, None,
                       lambda rows: {"x": x[torch.from_numpy(rows)], "y": y[torch.from_numpy(rows)]})

    pc = FlowMatchingPolicyConfig(name="flow_matching", batch_size=4, steps=2, grad_accumulation=grad_accumulation)
    weight = np.where(np.arange(10) % 3 == 0, 0.1, 1.0)
    b = 4 // grad_accumulation
    msg = (f"policy=flow_matching: forward(batch, reduction='none') returned a loss of shape ({b}, 5, 2) for {b} "
           f"samples; the loss weights need one loss per sample, shape ({b},)")
    bad = trainee(per_sample=False)
    start = bad.policy.w.detach().clone()
    with pytest.raises(UserError) as e:
        train(bad, weight, pc, WeightingConfig(name="robust"), 0, ckpt_root=None, dist=Dist(),
              device=torch.device("cpu"), progress=False)
    assert str(e.value) == msg and "\n" not in str(e.value)
    assert torch.equal(bad.policy.w.detach(), start)  # stopped before any update
    # the same policy reducing to (B,) trains
    out = train(trainee(per_sample=True), weight, pc, WeightingConfig(name="robust"), 0, ckpt_root=None,
                dist=Dist(), device=torch.device("cpu"), progress=False)
    assert out["steps"] == 2
