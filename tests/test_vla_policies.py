"""LeRobot's pi05 / pi0 / smolvla fine-tuned by ``stage=finetune`` with the labels' weights:
the real LeRobot classes and processors, at tiny sizes with a tokenizer and VLM folder the tests
write (no hub)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from conftest import run_cli
from safetensors.torch import load_file
from vla_assets import overrides, write_assets

SMOKE = ["profile=smoke", "log.wandb=disabled"]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return write_assets(tmp_path_factory.mktemp("vla_assets"))


def _run(labelled, d, *args, check=True):
    if not d.exists():
        shutil.copytree(labelled[0], d)
        shutil.rmtree(d / "finetune", ignore_errors=True)
    return run_cli("run", "stage=finetune", f"run_dir={d}", *args, *SMOKE, check=check)


_LOAD = """
import sys, torch
import pipeline.policies
from pipeline.evaluation import load_policy
policy, pre, post = load_policy(sys.argv[1])
batch = {"observation.image": torch.rand(2, 3, 64, 64), "observation.state": torch.zeros(2, 3), "task": ["go", "go"]}
with torch.no_grad():
    a = post(policy.predict_action_chunk(pre(batch)))
print("ok", policy.config.type, tuple(a.shape), bool(torch.isfinite(a).all()))
"""


@pytest.mark.parametrize("policy_type", ["pi05", "pi0", "smolvla"])
def test_vla_finetunes_with_the_weights_and_reloads_in_a_fresh_process(labelled, assets, tmp_path, policy_type):
    d = tmp_path / "run"
    proc = _run(labelled, d, *overrides(policy_type, assets))
    assert f"[finetune] {policy_type}: 3 steps" in proc.stdout
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["policy"] == policy_type and m["sampling_weighted"] and m["loss_weighted"]
    assert torch.isfinite(torch.tensor(m["final"]["loss"])) and m["final"]["risky_fraction"] >= 0
    policy_dir = d / "finetune" / "policy"
    assert json.loads((policy_dir / "config.json").read_text())["type"] == policy_type
    assert (d / "finetune" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()
    out = subprocess.run([sys.executable, "-c", _LOAD, str(policy_dir)], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"ok {policy_type} (2, 8, 1) True" in out.stdout


def test_weights_reach_the_vla_loss_and_a_pretrained_start(labelled, assets, tmp_path):
    import pandas as pd

    base = overrides("pi05", assets)
    # a threshold between the demos' steered scores: some risky (0.1), some robust (1.0)
    scores = pd.read_parquet(labelled[0] / "label" / "labels.parquet")["steered_score"].sort_values().to_numpy()
    mid = f"weighting.threshold={(scores[len(scores) // 2 - 1] + scores[len(scores) // 2]) / 2}"
    robust, uniform = tmp_path / "robust", tmp_path / "uniform"
    _run(labelled, robust, *base, mid)
    assert pd.read_parquet(robust / "label" / "labels.parquet")["risky"].sum() == len(scores) // 2
    _run(labelled, uniform, *base, "weighting=uniform")
    wr, wu = load_file(robust / "finetune" / "policy" / "model.safetensors"), load_file(
        uniform / "finetune" / "policy" / "model.safetensors")
    assert any(not torch.equal(wr[k], wu[k]) for k in wr)  # same seed, only the weights differ
    # continue from the fine-tuned checkpoint as policy.pretrained_path (the released-checkpoint path)
    again = tmp_path / "again"
    proc = _run(labelled, again, *base, mid, f"policy.pretrained_path={robust / 'finetune' / 'policy'}", "policy.steps=1")
    assert "[finetune] pi05: 1 steps" in proc.stdout
    start = load_file(again / "finetune" / "checkpoints" / "000001" / "pretrained_model" / "model.safetensors")
    near = max(float((start[k].float() - wr[k].float()).abs().max()) for k in wr)
    assert near < 5e-3  # one small step from the pretrained weights, not a fresh initialisation


def test_closed_loop_evaluation_of_a_vla(labelled, assets, tmp_path):
    d = tmp_path / "run"
    _run(labelled, d, *overrides("smolvla", assets))
    proc = run_cli("run", "stage=evaluate", f"run_dir={d}", *overrides("smolvla", assets), "evaluate.episodes=4",
                   "evaluate.videos=1", *SMOKE, check=True)
    m = json.loads((d / "evaluate" / "metrics.json").read_text())
    assert m["n"] == 4 and 0 <= m["success_rate"] <= 1, proc.stdout


@pytest.mark.parametrize("bad, words", [
    ("+policy.lerobot.nonsense=1", "policy.lerobot.nonsense is not a field"),
    ("+policy.sizes.vision.extra_key=3", "policy.sizes.vision must set exactly"),
    ("policy.type=octo", "policy.type must be one of"),
])
def test_bad_vla_settings_exit_2_with_one_line(labelled, assets, tmp_path, bad, words):
    proc = _run(labelled, tmp_path / "run", *overrides("pi0", assets), bad, check=False)
    assert proc.returncode == 2, proc.stderr[-1500:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], lines
    assert not (tmp_path / "run" / "finetune").exists()
