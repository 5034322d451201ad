"""LeRobot's pi05 / pi0 / smolvla fine-tuned by ``stage=finetune`` with the labels' weights:
the real LeRobot classes and processors, at tiny sizes with a tokenizer and VLM folder the tests
write (no hub)."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
from conftest import SUMMATION_ORDER_GAP, relative_gap, run_cli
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


@pytest.mark.parametrize("policy_type", ["pi05", "smolvla"])
@pytest.mark.slow
def test_vla_finetunes_with_the_weights_and_reloads(labelled, assets, tmp_path, policy_type):
    d = tmp_path / "run"
    proc = _run(labelled, d, *overrides(policy_type, assets))
    assert f"[finetune] {policy_type}: 3 steps" in proc.stdout
    m = json.loads((d / "finetune" / "metrics.json").read_text())
    assert m["policy"] == policy_type and m["sampling_weighted"] and m["loss_weighted"]
    assert torch.isfinite(torch.tensor(m["final"]["loss"])) and m["final"]["risky_fraction"] >= 0
    policy_dir = d / "finetune" / "policy"
    assert json.loads((policy_dir / "config.json").read_text())["type"] == policy_type
    assert (d / "finetune" / "checkpoints" / "000002" / "pretrained_model" / "model.safetensors").is_file()
    # LeRobot's loaders (with the saved model_sizes.json), as stage=evaluate loads it
    from pipeline.evaluation import load_policy

    policy, pre, post = load_policy(policy_dir)
    batch = {"observation.image": torch.rand(2, 3, 64, 64), "observation.state": torch.zeros(2, 3), "task": ["go"] * 2}
    with torch.no_grad():
        a = post(policy.predict_action_chunk(pre(batch)))
    assert policy.config.type == policy_type and tuple(a.shape) == (2, 8, 1) and torch.isfinite(a).all()
    saved = load_file(policy_dir / "model.safetensors")
    state = policy.state_dict()
    assert all(torch.equal(saved[k], state[k]) for k in saved if k in state)
    if policy_type == "smolvla":  # closed loop in the simulator
        run_cli("run", "stage=evaluate", f"run_dir={d}", *overrides(policy_type, assets), "evaluate.episodes=4",
                "evaluate.videos=1", *SMOKE, check=True)
        m = json.loads((d / "evaluate" / "metrics.json").read_text())
        assert m["n"] == 4 and 0 <= m["success_rate"] <= 1



@pytest.mark.slow
def test_weights_reach_the_vla_loss_and_a_pretrained_start(labelled, assets, tmp_path):
    """In-process, with the stage's own builder and loop: different weights train a different
    pi05, weights scaled by a constant do not (weight-sum normalisation), pi0 trains and
    reloads, and a checkpoint given as policy.pretrained_path is where the next run starts."""
    import numpy as np

    from pipeline.compose import compose
    from pipeline.data.cards import load_card
    from pipeline.distributed import Dist
    from pipeline.policies import trainees
    from pipeline.training.finetune import train

    cfg = compose([*overrides("pi05", assets), *SMOKE, f"run_dir={tmp_path}"])
    card = load_card(cfg.dataset.card)
    root = json.loads((labelled[0] / "ingest" / "dataset.json").read_text())["root"]

    start = {}  # the builder's weights (seed 0: the same for every run)

    def trained(weight):
        trainee, index = trainees.lerobot_vla(cfg.policy, card, root, 0, "cpu")
        start.update({k: v.detach().clone() for k, v in trainee.policy.state_dict().items()})
        w = weight(index)
        train(trainee, w, cfg.policy, cfg.weighting, 0, ckpt_root=None, dist=Dist(),
              device=torch.device("cpu"), progress=False)
        return trainee, {k: v.detach().clone() for k, v in trainee.policy.state_dict().items()}

    ones, s_ones = trained(lambda index: np.ones(len(index)))
    _, s_scaled = trained(lambda index: np.full(len(index), 0.1))
    _, s_mixed = trained(lambda index: np.where(np.arange(len(index)) % 3 == 0, 0.1, 1.0))
    # scaled weights: the same math up to float rounding (conftest.SUMMATION_ORDER_GAP); mixed: another model
    assert relative_gap(s_scaled, s_ones, start) < SUMMATION_ORDER_GAP
    assert relative_gap(s_mixed, s_ones, start) > 10 * SUMMATION_ORDER_GAP

    # pi0 (the same builder with LeRobot's pi0 classes): trains, saves, reloads with lerobot's loaders
    from pipeline.evaluation import load_policy

    cfg0 = compose([*overrides("pi0", assets), *SMOKE, f"run_dir={tmp_path}"])
    pi0, index = trainees.lerobot_vla(cfg0.policy, card, root, 0, "cpu")
    out = train(pi0, np.ones(len(index)), cfg0.policy, cfg0.weighting, 0, ckpt_root=None, dist=Dist(),
                device=torch.device("cpu"), progress=False)
    assert out["steps"] == 3 and all(np.isfinite(r["value"]) for r in out["history"])
    pi0.save(tmp_path / "pi0")
    policy, pre, post = load_policy(tmp_path / "pi0")
    assert policy.config.type == "pi0" and (tmp_path / "pi0" / "model_sizes.json").is_file()
    saved = pi0.policy.state_dict()
    assert all(torch.equal(v, saved[k]) for k, v in policy.state_dict().items())
    with torch.no_grad():
        a = post(policy.predict_action_chunk(pre({"observation.image": torch.rand(2, 3, 64, 64),
                                                  "observation.state": torch.zeros(2, 3), "task": ["go"] * 2})))
    assert tuple(a.shape) == (2, 8, 1) and torch.isfinite(a).all()

    folder = tmp_path / "pretrained"
    ones.save(folder)
    cfg.policy.pretrained_path = str(folder)
    again, _ = trainees.lerobot_vla(cfg.policy, card, root, 1, "cpu")  # another seed: the weights come from the folder
    state = again.policy.state_dict()
    assert all(torch.equal(state[k], s_ones[k]) for k in s_ones)


@pytest.mark.slow
def test_loss_weights_reach_the_vla_loss_with_sampling_off(labelled, assets, tmp_path):
    """weighting.sampling=false: every run draws the same frames and flow noise, so only the
    loss weights can change pi05's first step. Uniform weights give the unweighted gradient
    (weighting.loss=false); two different weight vectors give different gradients; and the
    gradient is the weighted one, sum_i w_i grad l_i / sum_i w_i: times the batch's weight sum
    it is linear in the weights."""
    import numpy as np

    from pipeline.compose import compose
    from pipeline.data.cards import load_card
    from pipeline.distributed import Dist
    from pipeline.policies import trainees
    from pipeline.training.finetune import train

    cfg = compose([*overrides("pi05", assets), *SMOKE, f"run_dir={tmp_path}", "weighting.sampling=false",
                   "policy.steps=1"])
    assert cfg.policy.loss_normalization == "weight_sum" and cfg.policy.grad_accumulation == 1
    card = load_card(cfg.dataset.card)
    root = json.loads((labelled[0] / "ingest" / "dataset.json").read_text())["root"]
    n = len(trainees.lerobot_vla(cfg.policy, card, root, 0, "cpu")[1])
    rng = np.random.default_rng(0)
    w_a, w_b = rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)  # distinct in every batch

    def first_step(weight, loss=True):
        """pi05's first-step gradient, the rows of its batch and their per-sample losses."""
        cfg.weighting.loss = loss
        trainee, _ = trainees.lerobot_vla(cfg.policy, card, root, 0, "cpu")
        seen, grads = {}, {}
        make_batch, per_sample_loss = trainee.make_batch, trainee.per_sample_loss

        def batch(rows):
            seen.setdefault("rows", rows.copy())
            return make_batch(rows)

        def loss_fn(b, noise, tau):
            per = per_sample_loss(b, noise, tau)
            seen.setdefault("per", per.detach().clone())
            return per

        trainee.make_batch, trainee.per_sample_loss = batch, loss_fn
        for name, prm in trainee.policy.named_parameters():  # the gradient before clipping
            if prm.requires_grad:
                prm.register_post_accumulate_grad_hook(
                    lambda q, name=name: None if name in grads else grads.update({name: q.grad.double().clone()}))
        train(trainee, weight, cfg.policy, cfg.weighting, 0, ckpt_root=None, dist=Dist(),
              device=torch.device("cpu"), progress=False)
        return grads, seen["rows"], seen["per"]

    def gap(g, h):
        return sum(float((g[k] - h[k]).abs().sum()) for k in g) / sum(float(g[k].abs().sum()) for k in g)

    g_ones, rows, per = first_step(np.ones(n))
    g_off, rows_off, per_off = first_step(w_a, loss=False)  # loss weights off: the unweighted loss
    g_a, rows_a, per_a = first_step(w_a)
    g_b, rows_b, _ = first_step(w_b)
    g_ab, _, _ = first_step(w_a + w_b)
    # sampling off: the same frames and the same per-sample losses whatever the weights
    assert all(np.array_equal(r, rows) for r in (rows_off, rows_a, rows_b))
    assert torch.equal(per_off, per) and torch.equal(per_a, per)
    assert len(set(w_a[rows].tolist())) == len(rows)  # the batch's weights are not uniform
    # uniform weights: the unweighted loss's gradient; different weights: different gradients
    assert g_ones.keys() == g_off.keys() == g_a.keys() and len(g_ones) > 10
    assert gap(g_ones, g_off) < 1e-6
    assert gap(g_a, g_ones) > 1e-2 and gap(g_b, g_ones) > 1e-2 and gap(g_a, g_b) > 1e-2
    # sum_i w_i grad l_i is linear in w: (w_a) + (w_b) = (w_a + w_b), with each run's own sum_i w_i
    s_a, s_b, s_ab = (float(w[rows].sum()) for w in (w_a, w_b, w_a + w_b))
    combined = {k: g_a[k] * s_a + g_b[k] * s_b for k in g_a}
    assert gap({k: g_ab[k] * s_ab for k in g_ab}, combined) < 1e-5  # measured 1.2e-7


@pytest.mark.reliability
@pytest.mark.slow
def test_bad_vla_settings_exit_2_with_one_line(labelled, assets, tmp_path):
    proc = _run(labelled, tmp_path / "run", *overrides("pi0", assets), "+policy.lerobot.nonsense=1", check=False)
    assert proc.returncode == 2, proc.stderr[-1500:]
    lines = proc.stderr.strip().splitlines()
    assert lines == ["error: policy=pi0: policy.lerobot.nonsense is not a field of LeRobot's pi0 config"]
    assert not (tmp_path / "run" / "finetune").exists()


def test_sizes_and_types_are_checked_before_building():
    from vla_assets import PI_SIZES

    from pipeline.config import LeRobotPolicyConfig
    from pipeline.policies.lerobot_vla import model_sizes

    bad_vision = {**PI_SIZES, "vision": {**PI_SIZES["vision"], "extra_key": 3}}
    with pytest.raises(ValueError, match="policy.sizes.vision must set exactly"), model_sizes("pi0", bad_vision):
        pass
    with pytest.raises(ValueError, match="unknown keys"), model_sizes("pi05", {**PI_SIZES, "text": {}}):
        pass
    with pytest.raises(ValueError, match="policy.type must be one of"):
        LeRobotPolicyConfig(name="octo", type="octo")
    # the patch is undone afterwards: the standard sizes again
    from lerobot.policies.pi0 import modeling_pi0

    with model_sizes("pi0", PI_SIZES):
        assert modeling_pi0.get_gemma_config("gemma_2b").width == 32
    assert modeling_pi0.get_gemma_config("gemma_2b").width == 2048
