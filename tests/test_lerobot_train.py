"""``pipeline-lerobot-train``: lerobot's own ``train()`` with ``--sample_weighting.type=static`` and weighted sampling."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from replay import pipeline_loop_first_step
from scipy import stats

from pipeline.lerobot_train import StaticWeighter, WeightedEpisodeSampler, check_lerobot_version, weighted_sampler_state
from pipeline.weighting import frame_weights

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _table(index, weight) -> pd.DataFrame:
    return pd.DataFrame({"index": np.asarray(index, dtype=np.int64), "weight": np.asarray(weight, dtype=np.float64)})


def test_static_weights_fallback_and_normalisation():
    w = StaticWeighter(_table([10, 11, 12, 13], [1.0, 0.1, 0.0, 2.0]), fallback_weight=0.5)
    norm, st = w.compute_batch_weights({"index": torch.tensor([10, 11, 12, 13, 99, 3])})
    raw = torch.tensor([1.0, 0.1, 0.0, 2.0, 0.5, 0.5])  # 99 and 3: not in the file -> fallback
    assert torch.allclose(norm, raw * 6 / raw.sum()) and float(norm.sum()) == pytest.approx(6.0)
    assert st["type"] == "static" and st["mean_weight"] == pytest.approx(float(raw.mean()))
    zero, _ = w.compute_batch_weights({"index": torch.tensor([12, 12])})
    assert zero.tolist() == [0.0, 0.0]  # loss 0, no division by 0
    with pytest.raises(ValueError, match="fallback_weight"):
        StaticWeighter(_table([0], [1.0]), fallback_weight=-1)


def test_static_weights_file_is_checked(tmp_path):
    _table([0, 1], [1.0, -1.0]).to_parquet(tmp_path / "neg.parquet")
    pd.DataFrame({"index": [0], "w": [1.0]}).to_parquet(tmp_path / "nocol.parquet")
    with pytest.raises(ValueError, match=">= 0"):
        StaticWeighter.from_file(tmp_path / "neg.parquet")
    with pytest.raises(ValueError, match="no 'weight' column"):
        StaticWeighter.from_file(tmp_path / "nocol.parquet")


def test_other_lerobot_versions_are_refused_in_one_line():
    with pytest.raises(SystemExit) as e:
        check_lerobot_version("0.7.0")
    assert "tested with lerobot 0.6.1" in str(e.value) and "\n" not in str(e.value)


# episodes of 7, 5, 9 frames at global indices 100.. ; episode 1 is not used (a dataset subset)
FROM, TO = [100, 107, 112], [107, 112, 121]
EP_W = {0: 1.0, 1: 1.0, 2: 0.1}


def _sampler(batch_size=8, num_processes=1, seed=3, **kw) -> WeightedEpisodeSampler:
    frames = np.arange(100, 121)
    ep = np.searchsorted(np.array(TO), frames, side="right")
    lookup = dict(zip(frames, [EP_W[e] for e in ep]))
    rel = {int(a): k for k, a in enumerate([*range(100, 107), *range(112, 121)])}
    return WeightedEpisodeSampler(FROM, TO, episode_indices_to_use=[0, 2], seed=seed, absolute_to_relative_idx=rel,
                                  weight_of=lambda f: [lookup[int(x)] for x in f], batch_size=batch_size,
                                  num_processes=num_processes, **kw)


def test_weighted_sampler_frame_proportions_chi_square():
    """The adapter's frames (episodes, subset, relative indices) are drawn in proportion to their weight."""
    s = _sampler(drop_n_last_frames=1)  # as lerobot passes a policy's drop_n_last_frames
    draws = []
    while len(draws) < 40_000:
        draws += list(iter(s))
    counts = np.bincount(np.asarray(draws), minlength=16)
    # relative 0..5: episode 0 frames 100..105 (106 dropped), 7..14: episode 2 frames 112..119 (120 dropped)
    w = np.array([1.0] * 6 + [0.0] + [0.1] * 8 + [0.0])
    assert counts[w == 0].sum() == 0
    keep = w > 0
    p = stats.chisquare(counts[keep], w[keep] / w[keep].sum() * counts.sum()).pvalue
    assert p > 1e-3, (p, counts)
    assert len(s) % 8 == 0  # whole batches per epoch: accelerate never pads or cuts a step


def test_ranks_take_disjoint_shares_of_one_stream_and_resume_at_the_step():
    from accelerate.data_loader import BatchSamplerShard
    from torch.utils.data import BatchSampler

    B, N, steps = 4, 2, 12
    one = _sampler(batch_size=B * N, num_processes=1)
    stream = [b for _, b in zip(range(steps), BatchSampler(_cycle(one), B * N, drop_last=False))]
    ranks = []
    for r in range(N):
        s = _sampler(batch_size=B, num_processes=N)
        shard = BatchSamplerShard(BatchSampler(s, B, drop_last=False), num_processes=N, process_index=r)
        ranks.append([b for _, b in zip(range(steps), _cycle(shard))])
    for k in range(steps):  # step k: rank 0 then rank 1 == the one-process global batch k
        assert ranks[0][k] + ranks[1][k] == stream[k]
    # resume after 5 steps (what lerobot's train() does with the checkpoint's batch size / processes)
    s = _sampler(batch_size=B, num_processes=N)
    s.load_state_dict(weighted_sampler_state(5, len(s), B, N))
    shard = BatchSamplerShard(BatchSampler(s, B, drop_last=False), num_processes=N, process_index=1)
    assert [b for _, b in zip(range(steps - 5), _cycle(shard))] == ranks[1][5:]


def _cycle(iterable):
    while True:
        yield from iterable


# --- the console script and lerobot's train() ---------------------------------------------------
def _weights_file(demos: Path, path: Path, risky: float = 0.1) -> pd.DataFrame:
    """label/weights.parquet's schema: even episodes robust (1.0), odd ones risky (``risky``)."""
    eps = pd.concat([pd.read_parquet(p) for p in sorted((demos / "meta" / "episodes").rglob("*.parquet"))])
    labels = pd.DataFrame({"episode_index": eps["episode_index"],
                           "weight": np.where(eps["episode_index"] % 2 == 0, 1.0, risky)})
    table = frame_weights(eps, labels)
    table.to_parquet(path)
    return table


def _args(demos: Path, weights: Path, out: Path, steps: int) -> list[str]:
    return ["--policy.type=tiny_flow", f"--dataset.root={demos}", "--dataset.repo_id=naughty_dubins/demos",
            f"--steps={steps}", "--batch_size=8", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1",
            "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", f"--output_dir={out}",
            "--sample_weighting.type=static", f"--sample_weighting.weights_path={weights}"]


@pytest.mark.slow
def test_console_script_trains_tiny_flow_with_the_weights_and_writes_lerobots_checkpoint(smoke_run, tmp_path):
    demos = smoke_run / "simulate" / "demos"
    _weights_file(demos, tmp_path / "weights.parquet")
    out = tmp_path / "train"
    proc = subprocess.run([str(BIN / "pipeline-lerobot-train"), *_args(demos, tmp_path / "weights.parquet", out, 3)],
                          check=False, capture_output=True, text=True, env=ENV, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Creating sample weighter: static" in proc.stderr + proc.stdout
    ckpt = out / "checkpoints" / "000003"
    model, state = ckpt / "pretrained_model", ckpt / "training_state"
    assert json.loads((model / "config.json").read_text())["type"] == "tiny_flow"
    assert (model / "model.safetensors").is_file() and (state / "optimizer_state.safetensors").is_file()
    assert json.loads((state / "training_step.json").read_text())["step"] == 3
    sw = json.loads((model / "train_config.json").read_text())["sample_weighting"]
    assert sw["type"] == "static" and sw["weights_path"].endswith("weights.parquet") and sw["sampling"] is True
    assert (out / "checkpoints" / "last").resolve() == ckpt.resolve()
    resumed = subprocess.run([str(BIN / "pipeline-lerobot-train"), "--resume=true", "--steps=4",
                              f"--config_path={model / 'train_config.json'}"],
                             check=False, capture_output=True, text=True, env=ENV, cwd=tmp_path, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "Resuming data order at epoch 0, sample 24" in resumed.stderr + resumed.stdout  # 3 steps x 8
    assert (out / "checkpoints" / "000004" / "pretrained_model" / "model.safetensors").is_file()
    from pipeline.lerobot_train import main

    with pytest.raises(SystemExit, match="pipeline-lerobot-train: cannot read sample_weighting.weights_path"):
        main(_args(demos, tmp_path / "none.parquet", tmp_path / "t2", 2))  # one line, before any training


@pytest.mark.slow
def test_first_step_weighted_loss_equals_the_finetune_trainers(smoke_run, tmp_path, monkeypatch):
    """lerobot's ``update_policy`` (in-process ``pipeline-lerobot-train``) and ``stage=finetune``'s
    loop (:func:`pipeline.training.finetune.train`) on step 1: the same frames (one seeded weighted
    stream in both), the same weights, the same loss. The flow noise is the one lerobot's forward
    drew (its RNG state replayed); what differs is where each loop normalises: lerobot
    ``sum(w' l) / (sum(w') + 1e-6)`` with ``w'`` scaled to sum to B, ours ``sum(w l) / sum(w)``."""

    import lerobot.scripts.lerobot_train as lt

    from pipeline.lerobot_train import main
    from pipeline.policies import TinyFlowPolicy

    demos = smoke_run / "simulate" / "demos"
    table = _weights_file(demos, tmp_path / "weights.parquet")
    table["weight"] = 0.2 + 0.2 * (table["index"] % 5)  # per-frame weights: every batch mixes several
    table.to_parquet(tmp_path / "weights.parquet")
    seen: dict = {}
    original = lt.update_policy

    def record(train_metrics, policy, batch, *a, **k):
        first = not seen
        if first:
            seen.update(batch={key: v.clone() if torch.is_tensor(v) else v for key, v in batch.items()},
                        state=copy.deepcopy(policy.state_dict()), rng=torch.get_rng_state(), config=policy.config)
        out = original(train_metrics, policy, batch, *a, **k)
        if first:
            seen["loss"] = float(out[0].loss.val)
        return out

    monkeypatch.setattr(lt, "update_policy", record)
    monkeypatch.chdir(tmp_path)
    main(_args(demos, tmp_path / "weights.parquet", tmp_path / "train", 2))
    assert (tmp_path / "train" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()

    policy = TinyFlowPolicy(copy.deepcopy(seen["config"]))
    policy.load_state_dict(seen["state"])
    weight = table.sort_values("index")["weight"].to_numpy()  # one row per frame, row r = global index r
    # seed 1000: lerobot-train's default --seed
    ours, rows = pipeline_loop_first_step(policy, seen["batch"], seen["rng"], weight, 8, 1000, "tiny_flow", 1e-4)
    assert rows == seen["batch"]["index"].tolist()  # the same frames
    assert len(set(weight[rows])) >= 2, "a batch of one weight would not test the weighting"
    print(f"first-step weighted loss: lerobot {seen['loss']:.9f}, finetune trainer {ours:.9f}, "
          f"relative difference {abs(seen['loss'] - ours) / ours:.2e}")
    # measured 1.3e-7: lerobot's epsilon, 1e-6 / (sum of weights = B = 8) = 1.25e-7, and float32 rounding
    assert ours == pytest.approx(seen["loss"], rel=1e-6)
