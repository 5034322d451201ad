"""``stage=finetune policy.trainer=lerobot``: pi05 / pi0 / smolvla fine-tuned by LeRobot's own
``lerobot-train`` with the labels' weights, at the tiny sizes of tests/vla_assets.py (the real
classes and processors, no hub). In-process runs of the CLI; the 2-process and kill runs are
subprocesses."""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import kill_chain, run_cli
from replay import pipeline_loop_first_step
from vla_assets import overrides, write_assets

SMOKE = ["profile=smoke", "log.wandb=disabled", "policy.trainer=lerobot", "policy.num_workers=0"]


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    return write_assets(tmp_path_factory.mktemp("vla_assets"))


@pytest.fixture(scope="module")
def mixed(labelled, tmp_path_factory):
    """The labelled smoke run with episodes 0 and 2 made risky by a reviewer's overrides, at
    weight 0.5 (at 0.1 the weighted sampler rarely mixes them into a batch of 4); tests copy it."""
    root = tmp_path_factory.mktemp("mixed")
    csv = root / "overrides.csv"
    pd.DataFrame({"episode_index": [0, 1, 2, 3], "risky": [True, False, True, False]}).to_csv(csv, index=False)
    d = root / "run"
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "finetune", ignore_errors=True)
    from pipeline.cli import main

    args = [f"label.overrides={csv}", "weighting.risky_weight=0.5"]
    assert main(["run", "stage=label", f"run_dir={d}", *args, "profile=smoke", "log.wandb=disabled"]) == 0
    return d, args


def _copy(mixed, d: Path) -> list[str]:
    shutil.copytree(mixed[0], d)
    return [f"run_dir={d}", *mixed[1]]


def _record(monkeypatch, seen: list):
    """Record what lerobot's ``update_policy`` gets at each step: the preprocessed batch, the
    policy before the step, the RNG state its forward starts from, the per-sample losses
    (drawn with that state, which is then restored) and the loss it returns."""
    import lerobot.scripts.lerobot_train as lt

    original = getattr(lt.update_policy, "unrecorded", lt.update_policy)

    def record(train_metrics, policy, batch, *a, **k):
        rng = torch.get_rng_state()
        with torch.no_grad():
            per, _ = policy.forward(batch, reduction="none")
        torch.set_rng_state(rng)
        item = {"index": batch["index"].tolist(), "per": per.detach().clone(), "rng": rng}
        if not seen:
            item.update(batch={key: v.clone() if torch.is_tensor(v) else v for key, v in batch.items()},
                        policy=copy.deepcopy(policy))
        out = original(train_metrics, policy, batch, *a, **k)
        item["loss"] = float(out[0].loss.val)
        seen.append(item)
        return out

    record.unrecorded = original
    monkeypatch.setattr(lt, "update_policy", record)


def _frame_weights(run_dir: Path) -> np.ndarray:
    table = pd.read_parquet(run_dir / "label" / "weights.parquet").sort_values("index")
    assert table["index"].tolist() == list(range(len(table)))  # row r is global frame r
    return table["weight"].to_numpy()


@pytest.mark.slow
def test_first_step_weighted_loss_equals_the_pipeline_loops_and_the_checkpoint_is_lerobots(
        mixed, assets, tmp_path, monkeypatch):
    """pi05 through lerobot-train: on the batch lerobot drew (the same frames as our loop's one
    seeded weighted stream) and with the noise its forward drew, the first step's weighted loss
    equals :func:`pipeline.training.finetune.train`'s; the checkpoints are lerobot-train's and
    ``stage=evaluate``'s loader reads the final policy."""
    from pipeline.cli import main
    from pipeline.evaluation import load_policy

    d = tmp_path / "run"
    args = _copy(mixed, d)
    seen: list = []
    _record(monkeypatch, seen)
    assert main(["run", "stage=finetune", *args, *overrides("pi05", assets), *SMOKE, "policy.batch_size=8"]) == 0
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["trainer"] == "lerobot" and m["policy"] == "pi05" and m["loss_weighted"] and m["sampling_weighted"]
    assert len(seen) == 3 and m["final"]["loss"] == pytest.approx(seen[-1]["loss"])
    ck = d / "finetune" / "checkpoints"
    assert sorted(p.name for p in ck.iterdir()) == ["000002", "000003", "last"]
    assert (ck / "last").resolve() == (ck / "000003").resolve()
    assert {"optimizer_state.safetensors", "rng_state.safetensors", "training_step.json"} <= {
        p.name for p in (ck / "000003" / "training_state").iterdir()}
    sw = json.loads((ck / "000003" / "pretrained_model" / "train_config.json").read_text())["sample_weighting"]
    assert sw["type"] == "static" and sw["weights_path"].endswith("label/weights.parquet")
    assert sw["loss"] is True and sw["sampling"] is True
    log = pd.read_parquet(d / "finetune" / "train_log.parquet")
    assert sorted(set(log["name"])) == ["grad_norm", "loss", "lr"] and log["step"].max() == 3
    policy, pre, post = load_policy(d / "finetune" / "policy")  # with model_sizes.json, as stage=evaluate
    assert policy.config.type == "pi05" and (d / "finetune" / "policy" / "model_sizes.json").is_file()
    with torch.no_grad():
        a = post(policy.predict_action_chunk(pre({"observation.image": torch.rand(2, 3, 64, 64),
                                                  "observation.state": torch.zeros(2, 3), "task": ["go"] * 2})))
    assert tuple(a.shape) == (2, 8, 1) and torch.isfinite(a).all()

    first = seen[0]
    weight = _frame_weights(d)
    ours, rows = pipeline_loop_first_step(first["policy"], first["batch"], first["rng"], weight, 8, m["seed"],
                                          "pi05", 1e-3)
    assert rows == first["index"]  # the same frames from the one seeded stream
    w = weight[rows]
    assert len(set(w)) == 2, "a batch of one weight would not test the weighting"
    assert ours == pytest.approx(float((first["per"].double().numpy() * w).sum() / w.sum()), rel=1e-6)
    print(f"first-step weighted loss: lerobot-train {first['loss']:.9f}, pipeline loop {ours:.9f}, "
          f"relative difference {abs(first['loss'] - ours) / ours:.2e}")
    # lerobot: sum(w' l) / (sum(w') + 1e-6) with w' scaled to sum to B = 8: 1.25e-7 of the loss, plus rounding
    assert ours == pytest.approx(first["loss"], rel=1e-6)


@pytest.mark.slow
def test_with_sampling_off_the_weights_move_the_loss_and_nothing_else(mixed, assets, tmp_path, monkeypatch):
    """weighting.sampling=false: lerobot's own shuffled sampler draws the same frames with the
    loss weights on or off, the per-sample losses of step 1 are the same, and only the loss
    differs: the weighted mean with the weights on, the plain mean with them off."""
    from pipeline.cli import main

    runs = {}
    for loss in (True, False):
        d = tmp_path / f"loss_{loss}"
        seen: list = []
        _record(monkeypatch, seen)
        assert main(["run", "stage=finetune", *_copy(mixed, d), *overrides("pi05", assets), *SMOKE,
                     "policy.batch_size=8", "weighting.sampling=false", f"weighting.loss={str(loss).lower()}"]) == 0
        m = json.loads((d / "finetune" / "metrics.json").read_text())
        assert m["sampling_weighted"] is False and m["loss_weighted"] is loss
        runs[loss] = seen
    on, off = runs[True], runs[False]
    assert [s["index"] for s in on] == [s["index"] for s in off]  # the same frames at every step
    assert torch.equal(on[0]["per"], off[0]["per"])  # the same start, frames and noise
    weight = _frame_weights(tmp_path / "loss_True")
    w = weight[on[0]["index"]]
    assert len(set(w)) == 2, "a batch of one weight would not test the weighting"
    per = on[0]["per"].double().numpy()
    assert on[0]["loss"] == pytest.approx(float((per * w).sum() / w.sum()), rel=1e-6)
    assert off[0]["loss"] == pytest.approx(float(per.mean()), rel=1e-6)
    assert abs(on[0]["loss"] - off[0]["loss"]) > 1e-3 * off[0]["loss"]


@pytest.mark.parametrize("policy_type", ["pi0", "smolvla"])
@pytest.mark.slow
def test_pi0_and_smolvla_train_through_lerobot_and_reload(labelled, assets, tmp_path, policy_type):
    from pipeline.cli import main
    from pipeline.evaluation import load_policy

    d = tmp_path / "run"
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "finetune", ignore_errors=True)
    assert main(["run", "stage=finetune", f"run_dir={d}", *overrides(policy_type, assets), *SMOKE]) == 0
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["trainer"] == "lerobot" and m["policy"] == policy_type and np.isfinite(m["final"]["loss"])
    policy, pre, post = load_policy(d / "finetune" / "policy")
    with torch.no_grad():
        a = post(policy.predict_action_chunk(pre({"observation.image": torch.rand(2, 3, 64, 64),
                                                  "observation.state": torch.zeros(2, 3), "task": ["go"] * 2})))
    assert policy.config.type == policy_type and tuple(a.shape) == (2, 8, 1) and torch.isfinite(a).all()


def test_settings_lerobot_train_lacks_exit_2_with_one_line_and_nothing_written(labelled, assets, tmp_path, capsys):
    from pipeline.cli import main

    d = tmp_path / "run"
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "finetune", ignore_errors=True)
    for bad, says in (("policy.grad_accumulation=2", "has no gradient accumulation"),
                      ("policy.loss_normalization=batch_size", "normalises by the batch's weight sum")):
        assert main(["run", "stage=finetune", f"run_dir={d}", *overrides("pi05", assets), *SMOKE, bad]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: policy=pi05 policy.trainer=lerobot: ") and says in lines[0]
        assert not (d / "finetune").exists()


@pytest.mark.slow
@pytest.mark.reliability
def test_two_processes_and_a_killed_run_resume_through_lerobot(labelled, assets, tmp_path):
    """``accelerate launch --num_processes 2``: one lerobot-train run over both processes (each
    takes half of the global batch; rank 0 writes). A SIGKILLed run continues from the checkpoint
    ``last`` points to and keeps the steps before it in its log."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    two = tmp_path / "two"
    shutil.copytree(labelled[0], two)
    shutil.rmtree(two / "finetune", ignore_errors=True)
    cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
           "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port",
           "29561", "-m", "pipeline", "run", "stage=finetune", f"run_dir={two}", *overrides("pi05", assets), *SMOKE]
    proc = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("[finetune] pi05: 3 steps with lerobot-train on 2 process(es)") == 1
    m = json.loads((two / "finetune" / "metrics.json").read_text())
    assert m["processes"] == 2 and m["batch_size"] == 4
    cfg = json.loads((two / "finetune" / "checkpoints" / "000003" / "pretrained_model" / "train_config.json").read_text())
    assert cfg["batch_size"] == 2  # lerobot's batch is per process
    assert not list(two.glob(".finetune.resume*"))

    d = tmp_path / "killed"
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "finetune", ignore_errors=True)
    args = ["run", "stage=finetune", f"run_dir={d}", *overrides("pi05", assets), *SMOKE, "policy.steps=60",
            "policy.checkpoint_every=10"]

    def after_a_checkpoint():
        return any(p.exists() for p in d.glob(".finetune.resume/*/lerobot/checkpoints/last"))

    assert kill_chain(args, [after_a_checkpoint]) == ["after_a_checkpoint"]
    proc = run_cli(*args)  # the resume in this process: the killed one was a fresh process
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["resumed_from"] in (10, 20, 30, 40, 50)
    assert f"Resuming data order at epoch 0, sample {m['resumed_from'] * 4}" in proc.stdout + proc.stderr
    log = pd.read_parquet(d / "finetune" / "train_log.parquet").query("name == 'loss'")
    assert log["step"].tolist() == list(range(1, 61))  # the killed attempt's steps are kept, none twice
    assert (d / "finetune" / "checkpoints" / "last").resolve().name == "000060"
    assert not list(d.glob(".finetune.resume*"))
