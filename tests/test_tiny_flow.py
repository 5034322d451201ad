"""The embedded ``tiny_flow`` policy as a LeRobot plugin: per-sample loss, training signal, loading."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

import pipeline.policies as policies
from lerobot.configs.types import FeatureType, PolicyFeature


def _config(**kw):
    return policies.TinyFlowConfig(
        input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (3,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))}, device="cpu", **kw)


def _batch(B=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"observation.image": torch.rand(B, 3, 64, 64, generator=g),
            "observation.state": torch.randn(B, 3, generator=g),
            "action": torch.randn(B, 16, 1, generator=g),
            "action_is_pad": torch.zeros(B, 16, dtype=torch.bool)}


def test_per_sample_loss_and_padding():
    torch.manual_seed(0)
    p = policies.TinyFlowPolicy(_config())
    b = _batch()
    n = torch.randn(8, 16, 1)
    t = torch.rand(8)
    per, _ = p(b, reduction="none", noise=n, time=t)
    mean, _ = p(b, noise=n, time=t)
    assert per.shape == (8,) and torch.allclose(per.mean(), mean)
    # padded steps do not count in the loss
    b2 = dict(b, action_is_pad=b["action_is_pad"].clone())
    b2["action_is_pad"][:, 10:] = True
    a = b["action"]
    xt = (1 - t)[:, None, None] * n + t[:, None, None] * a
    err = (p._velocity(xt, t, p._features(b)) - (a - n)) ** 2
    torch.testing.assert_close(p(b2, reduction="none", noise=n, time=t)[0], err[:, :10].mean(dim=(1, 2)))


@pytest.mark.slow
def test_it_learns_a_state_conditioned_chunk():
    torch.manual_seed(0)
    p = policies.TinyFlowPolicy(_config(width=128, blocks=2))
    opt = torch.optim.Adam(p.parameters(), lr=2e-3)
    b = _batch(64)
    b["action"] = b["observation.state"][:, :1, None].expand(-1, 16, 1).clone()  # action = px, held
    for _ in range(300):
        loss, _ = p(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = p.predict_action_chunk(b)
    err = (pred - b["action"]).abs().mean()
    assert float(err) < 0.25 * float(b["action"].abs().mean()), float(err)


@pytest.mark.slow
def test_checkpoint_loads_with_lerobots_own_loaders_in_a_fresh_process(tmp_path):
    torch.manual_seed(0)
    p = policies.TinyFlowPolicy(_config()).eval()
    p.save_pretrained(tmp_path / "ckpt")
    b = _batch(2)
    torch.save(b, tmp_path / "batch.pt")
    torch.manual_seed(7)
    ref = p.predict_action_chunk(b)
    code = f"""
import torch, pipeline.policies.tiny_flow
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
cfg = PreTrainedConfig.from_pretrained({str(tmp_path / 'ckpt')!r})
assert cfg.type == "tiny_flow", cfg.type
policy = get_policy_class(cfg.type).from_pretrained({str(tmp_path / 'ckpt')!r}).eval()
b = torch.load({str(tmp_path / 'batch.pt')!r})
torch.manual_seed(7)
torch.save(policy.predict_action_chunk(b), {str(tmp_path / 'out.pt')!r})
a = policy.select_action(b)
assert a.shape == (2, 1)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    torch.testing.assert_close(torch.load(tmp_path / "out.pt"), ref)
