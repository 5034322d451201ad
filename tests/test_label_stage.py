"""``stage=label``: labels and per-frame weights from steer's results; LeRobot's SampleWeighter."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch

from conftest import SUMMATION_ORDER_GAP, relative_gap, run_cli, tree_checksum
from pipeline.weighting import EpisodeWeighter, load_weights

SMOKE = ["profile=smoke", "log.wandb=disabled"]


def test_labels_and_weights_are_consistent_with_steer(labelled):
    run_dir, proc = labelled
    labels = pd.read_parquet(run_dir / "label" / "labels.parquet")
    weights = pd.read_parquet(run_dir / "label" / "weights.parquet")
    steer = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    assert list(labels.columns) == ["episode_index", "task", "nominal_score", "steered_score", "risky", "weight",
                                    "method", "seed", "source"]
    assert list(weights.columns) == ["index", "episode_index", "weight"]
    m = labels.merge(steer, on="episode_index")
    np.testing.assert_allclose(m["steered_score"], m["best_score"])
    assert (m["risky"] == (m["best_score"] > 0.0)).all()  # the card's threshold
    assert (labels["weight"] == np.where(labels["risky"], 0.1, 1.0)).all()
    # every frame of the dataset once, with its episode's weight
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("naughty_dubins/demos", root=run_dir / "simulate" / "demos")
    idx = np.asarray(ds.hf_dataset["index"])
    assert sorted(weights["index"]) == sorted(idx.tolist())
    per_ep = dict(zip(labels["episode_index"], labels["weight"]))
    assert (weights["weight"] == weights["episode_index"].map(per_ep)).all()
    s = json.loads((run_dir / "label" / "summary.json").read_text())
    assert s["risky"] + s["robust"] == len(labels) == s["episodes"]
    met = json.loads((run_dir / "label" / "metrics.json").read_text())
    for k in ("risky_gt_fail_mean", "robust_gt_fail_mean", "auroc"):
        assert k in met
    # compared with the ground truth of the event the critic scores: entering the disc
    assert (met["ground_truth_event"], met["ground_truth_column"]) == ("collision", "p_collision")
    gt = labels.merge(pd.read_parquet(run_dir / "simulate" / "ground_truth" / "demos.parquet"), on="episode_index")
    if (~gt["risky"]).any():
        assert met["robust_gt_fail_mean"] == pytest.approx(gt.loc[~gt["risky"], "p_collision"].mean())
    # the imagination against the ground truth: steer's sampled failure probability per demo
    j = steer.merge(gt[["episode_index", "p_collision"]], on="episode_index")
    fp = j["nominal_fail_prob"].to_numpy(float)
    samples = json.loads((run_dir / "steer" / "summary.json").read_text())["fail_prob_samples"]
    assert samples >= 2 and np.allclose(fp * samples, np.round(fp * samples))  # shares of `samples` draws
    assert met["demo_fail_prob_mae"] == pytest.approx(np.abs(fp - j["p_collision"]).mean())
    assert met["demo_fail_prob_mean_model"] == pytest.approx(fp.mean())
    assert met["nominal_fail_fraction"] == pytest.approx(j["nominal_fails"].mean())
    assert met["gt_fail_mean"] == pytest.approx(j["p_collision"].mean())
    assert (run_dir / "label" / "scores.png").stat().st_size > 1000


def test_episode_weighter_is_a_lerobot_sample_weighter(labelled):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.sample_weighting import SampleWeighter

    run_dir, _ = labelled
    w = EpisodeWeighter.from_file(run_dir / "label")
    assert isinstance(w, SampleWeighter)
    ds = LeRobotDataset("naughty_dubins/demos", root=run_dir / "simulate" / "demos")
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    weights, stats = w.compute_batch_weights(batch)
    table = load_weights(run_dir / "label").set_index("index")["weight"]
    np.testing.assert_allclose(weights.numpy(), table.loc[batch["index"].numpy()].to_numpy(), rtol=1e-6)
    assert stats["mean_weight"] == pytest.approx(float(weights.mean()))
    with pytest.raises(KeyError, match="outside"):
        w.compute_batch_weights({"index": torch.tensor([10**9])})


@pytest.mark.reliability
@pytest.mark.parametrize("override,words", [
    ("weighting.risky_weight=-1", "weighting.risky_weight must be >= 0"),
    ("weighting.robust_weight=nan", "must be a finite number"),
    ("weighting.risky_weight=abc", "invalid config"),
])
@pytest.mark.slow
def test_invalid_weights_exit_2_with_one_line(labelled, override, words):
    run_dir, _ = labelled
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", override, *SMOKE)
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and words in err[0], proc.stderr


@pytest.mark.reliability
def test_all_zero_weights_exit_2_and_write_nothing(labelled, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(labelled[0], run_dir)
    before = tree_checksum(run_dir / "label")
    src = tree_checksum(run_dir / "simulate" / "demos")
    # every demo risky (threshold far below every score) and risky weight 0
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", "weighting.threshold=-1e9",
                   "weighting.risky_weight=0", *SMOKE)
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "every weight is 0" in err[0], proc.stderr
    assert tree_checksum(run_dir / "label") == before  # the earlier labels are kept
    assert tree_checksum(run_dir / "simulate" / "demos") == src  # the source dataset is untouched


@pytest.mark.slow
def test_finetune_checkpoint_loads_with_lerobot_in_a_fresh_process(labelled):
    import subprocess
    import sys

    run_dir, _ = labelled
    run_cli("run", "stage=finetune", f"run_dir={run_dir}", *SMOKE, check=True)
    out = run_dir / "finetune"
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 20 and m["loss_weighted"] and m["sampling_weighted"]
    log = pd.read_parquet(out / "train_log.parquet")
    assert {"loss", "weighted_loss", "mean_weight", "effective_sample_size", "risky_fraction", "lr"} <= set(log["name"])
    code = f"""
import torch, pipeline.policies.tiny_flow
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
path = {str(out / 'policy')!r}
cfg = PreTrainedConfig.from_pretrained(path)
policy = get_policy_class(cfg.type).from_pretrained(path).eval()
batch = {{"observation.image": torch.rand(3, 3, 32, 32), "observation.state": torch.zeros(3, 3)}}
a = policy.select_action(batch)
assert cfg.type == "tiny_flow" and a.shape == (3, 1) and torch.isfinite(a).all()
print("ok", cfg.chunk_size, cfg.n_action_steps)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "ok 16 8" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.reliability
@pytest.mark.slow
def test_finetune_killed_three_times_ends_with_the_uninterrupted_weights(labelled, tmp_path):
    """SIGKILL `stage=finetune` after a checkpoint, then twice more in runs that resumed one; the
    last run ends with the uninterrupted run's weights and losses. (Each kill is a fresh process
    that pays lerobot's import, ~11 s, so the chain has three kills, not one per checkpoint.)"""
    import shutil

    from safetensors.torch import load_file

    from conftest import kill_chain

    longer = ["policy.steps=60", "policy.checkpoint_every=5", "policy.keep_checkpoints=null"]
    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(labelled[0], d)
        shutil.rmtree(d / "finetune", ignore_errors=True)
    run_cli("run", "stage=finetune", f"run_dir={a}", *longer, *SMOKE, check=True)

    def steps():
        return [int(f.parent.parent.name) for f in
                b.glob(".finetune.resume/*/checkpoints/[0-9]*/training_state/training_step.json")]

    def at(n):
        def point():
            return max(steps(), default=0) >= n
        point.__name__ = f"checkpoint_{n}"
        return point

    kill_chain(["run", "stage=finetune", f"run_dir={b}", *longer, *SMOKE], [at(10), at(25), at(40)])
    assert max(steps()) < 60 and not (b / "finetune").exists(), "every kill should land mid-training"
    proc = run_cli("run", "stage=finetune", f"run_dir={b}", *longer, *SMOKE, check=True)
    assert "resuming from step" in proc.stdout
    wa = load_file(a / "finetune" / "policy" / "model.safetensors")
    wb = load_file(b / "finetune" / "policy" / "model.safetensors")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    # the same batches at the same steps: the logged losses agree exactly
    la, lb = (pd.read_parquet(d / "finetune" / "train_log.parquet") for d in (a, b))
    pd.testing.assert_frame_equal(la, lb)


@pytest.mark.slow
def test_gradient_accumulation_gives_the_full_batch_step_and_bf16_trains(labelled, tmp_path):
    """In-process, with the stage's own builder and loop (pipeline/policies/trainees.py, train())."""
    from pipeline.compose import compose
    from pipeline.data.cards import load_card
    from pipeline.distributed import Dist
    from pipeline.errors import UserError
    from pipeline.policies import trainees
    from pipeline.training.finetune import train
    from pipeline.weighting import load_weights

    root = json.loads((labelled[0] / "ingest" / "dataset.json").read_text())["root"]
    table = load_weights(labelled[0] / "label")
    by_index = dict(zip(table["index"], table["weight"]))

    runs, outs = {}, {}
    for name, extra in (("full", []), ("accum", ["policy.grad_accumulation=4"]), ("bf16", ["policy.precision=bf16"]),
                        ("lerobot", ["policy.loader=lerobot", "policy.num_workers=1"])):
        cfg = compose([*SMOKE, "policy.steps=8", f"run_dir={tmp_path}", *extra])
        trainee, index = trainees.tiny_flow(cfg.policy, load_card(cfg.dataset.card), root, 0, "cpu")
        start = {k: v.detach().clone() for k, v in trainee.policy.state_dict().items()}
        out = train(trainee, np.array([by_index[int(i)] for i in index]), cfg.policy, cfg.weighting, 0,
                    ckpt_root=None, dist=Dist(), device=torch.device("cpu"), progress=False)
        assert out["steps"] == 8 and all(np.isfinite(r["value"]) for r in out["history"])
        runs[name] = {k: v.detach().clone() for k, v in trainee.policy.state_dict().items()}
        outs[name] = out
    # frames read per batch through LeRobotDataset items by a worker process: the same batches, the same model
    assert outs["lerobot"]["history"] == outs["full"]["history"]
    for k in runs["full"]:
        assert torch.equal(runs["lerobot"][k], runs["full"][k]), k
    assert outs["lerobot"]["steps_run"] == 8 and 0 < outs["full"]["loader_s"] < outs["full"]["train_s"]
    # 4 micro-batches of 4 normalised by the whole batch's weight sum: the same 8 steps as batches of 16,
    # up to float summation order (conftest.SUMMATION_ORDER_GAP)
    assert relative_gap(runs["accum"], runs["full"], start) < SUMMATION_ORDER_GAP
    # bf16 autocast trains a different (nearby) model
    diff = max(float((runs["bf16"][k].float() - runs["full"][k].float()).abs().max()) for k in runs["full"])
    assert 0 < diff < 0.1
    with pytest.raises(UserError, match="policy.precision must be one of"):
        compose([*SMOKE, "policy.precision=fp16"])


@pytest.mark.slow
def test_labels_table_goes_to_wandb(labelled, tmp_path):
    import shutil

    d = tmp_path / "w"
    shutil.copytree(labelled[0], d)
    shutil.rmtree(d / "label")
    run_cli("run", "stage=label", f"run_dir={d}", "profile=smoke", "log.wandb=offline", check=True)
    runs = list((d / "wandb").glob("offline-run-*/*.wandb"))
    data = b"".join(r.read_bytes() for r in runs)
    assert b"labels" in data and b"table-file" in data  # a wandb Table of the labels
    tables = list((d / "wandb").glob("offline-run-*/files/media/table/labels_*.table.json"))
    assert tables, "the labels table file"
    t = json.loads(tables[0].read_text())
    labels = pd.read_parquet(d / "label" / "labels.parquet")
    assert t["columns"] == list(labels.columns) and len(t["data"]) == len(labels)


@pytest.mark.reliability
def test_a_repo_id_dataset_is_a_user_dataset_and_gets_no_simulator_ground_truth(labelled, tmp_path):
    """``dataset.repo_id`` alone names a user dataset, for the DAG (ingest reads it, not the
    simulator's demos) and for stage=label (one rule, pipeline.data.is_simulated_dataset): the
    run directory's simulator ground truth is not merged into its label metrics, and
    weighting.labels=oracle is refused."""
    import shutil

    import stages.label
    from pipeline.compose import compose
    from pipeline.dag import StageContext, get_stage
    from pipeline.data import is_simulated_dataset
    from pipeline.errors import UserError
    from pipeline.rundir import RunDir

    run_dir = tmp_path / "run"
    shutil.copytree(labelled[0], run_dir)
    assert (run_dir / "simulate" / "ground_truth" / "demos.parquet").is_file()  # there to be (wrongly) merged

    def label(*overrides):
        cfg = compose([*SMOKE, f"run_dir={run_dir}", *overrides])
        out = tmp_path / f"out{len(list(tmp_path.glob('out*')))}"
        out.mkdir()
        ctx = StageContext(name="label", out=out, run_dir=RunDir(run_dir),
                           inputs={"ingest": run_dir / "ingest", "steer": run_dir / "steer"})
        stages.label.run(cfg, ctx)
        return cfg, json.loads((out / "metrics.json").read_text())

    cfg, sim = label()  # the simulator's demos: compared with its ground truth
    assert is_simulated_dataset(cfg) and get_stage("ingest").upstream(cfg) == ["simulate"]
    assert "auroc" in sim and "risky_gt_fail_mean" in sim
    user = ["dataset.repo_id=someone/my_robot_demos"]
    cfg, met = label(*user)
    assert not is_simulated_dataset(cfg) and get_stage("ingest").upstream(cfg) == []
    assert set(met) == {"threshold", "risky", "episodes"}  # no ground-truth metric
    assert met["risky"] == sim["risky"]  # the labels themselves do not change
    with pytest.raises(UserError, match="weighting.labels=oracle needs the simulator's ground truth"):
        label(*user, "weighting.labels=oracle")
    assert not is_simulated_dataset(compose([*SMOKE, f"dataset.root={tmp_path}"]))
