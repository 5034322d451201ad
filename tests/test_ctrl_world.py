"""Ctrl-World (``pipeline/world_models/ctrl_world.py``) on a tiny configuration of the same
diffusers / transformers classes, written to local folders by the test (``tests/tiny_backends.py``)."""

from __future__ import annotations

import pytest
import torch
from tiny_backends import tiny_ctrl_world_spec, write_tiny_ctrl_world

pytestmark = pytest.mark.real_backend


@pytest.fixture(scope="module")
def tiny_cw(tmp_path_factory):
    return write_tiny_ctrl_world(tmp_path_factory.mktemp("ctrl_world"))


@pytest.fixture(scope="module")
def model(tiny_cw):
    from pipeline.world_models.ctrl_world import CtrlWorld

    return CtrlWorld.from_pretrained(tiny_ctrl_world_spec(task="stack the blocks"), tiny_cw["svd"], tiny_cw["clip"],
                                     str(tiny_cw["checkpoint"]))


def test_noise_shape_views_and_the_real_size_dimension(model):
    from pipeline.world_models.ctrl_world import CtrlWorld

    H, W = model.spec.height, model.spec.width
    assert model.noise_shape() == (5, 4, 3 * H // 8, W // 8) and model.window == 4
    # the same code at the released size: 5 frames x 4 channels x (3 x 24) x 40
    real = CtrlWorld(tiny_ctrl_world_spec(height=192, width=320), model.unet, model.vae, model.text_encoder,
                     model.tokenizer, model.scheduler)
    assert real.noise_shape() == (5, 4, 72, 40) and real.noise_dim(None) == 57_600
    # views are encoded one by one and stacked along latent height; decode splits them again
    video = torch.rand(1, 3, 2, 3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        z = model.encode(video)
        one = model.encode(video[:, 1:2])
        assert z.shape == (1, 2, 4, 3 * H // 8, W // 8)
        torch.testing.assert_close(z[..., H // 8:2 * H // 8, :], one, rtol=1e-4, atol=1e-5)
        assert model.decode(z).shape == video.shape


@pytest.mark.slow
def test_generation_is_deterministic_given_the_noise_and_the_gradient_reaches_it(model):
    g = torch.Generator().manual_seed(1)
    z0 = model.encode(torch.rand(2, 3, 1, 3, model.spec.height, model.spec.width, generator=g))[:, 0]
    hist = model.first_history(z0, torch.zeros(2, 7))
    poses = torch.rand(2, 7, 7, generator=g) * 2 - 1  # 7 steps: 2 windows of 4 new frames
    noise = torch.randn(2, 2, *model.noise_shape(), generator=g)
    with torch.no_grad():
        a = model.imagine(hist, poses, noise)
        b = model.imagine(hist, poses, noise)
        c = model.imagine(hist, poses, noise + 0.5 * torch.randn(noise.shape, generator=g))
    assert a.shape == (2, 7, 4, 3 * model.spec.height // 8, model.spec.width // 8)
    assert torch.equal(a, b) and not torch.allclose(a, c)
    # exact gradient through the 3-step sampler of one window, from the decoded video to the noise
    eps = noise[:, 0].clone().requires_grad_(True)
    ctx = model.context(hist, poses[:, :4])
    video = model.decode(model.to_latents(model.sample_x0(eps, ctx), ctx))
    (grad,) = torch.autograd.grad(video.mean(), eps)
    assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0


def test_frame_level_unet_equals_the_stock_unet_when_every_frame_has_the_same_token(model):
    """The frame-level forward pass re-implements the stock one: with one token repeated over
    the frames it gives the stock model's output exactly."""
    from diffusers import UNetSpatioTemporalConditionModel

    stock = UNetSpatioTemporalConditionModel.from_config(model.unet.config)
    stock.load_state_dict(model.unet.state_dict())
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 11, 8, 12, 6, generator=g)
    tok = torch.randn(2, 1, 32, generator=g)
    ids = torch.tensor([[7.0, 127.0, 0.02]]).expand(2, 3)
    t = torch.tensor([0.3, -0.1])
    with torch.no_grad():
        ours = model.unet(x, t, tok.expand(-1, 11, -1), ids)[0]
        theirs = stock(x, t, tok, ids).sample
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-6)


def test_loading_is_strict_and_names_what_does_not_fit(tiny_cw, tmp_path):
    from pipeline.world_models.ctrl_world import CtrlWorld

    state = torch.load(tiny_cw["checkpoint"], weights_only=True)
    assert any(k.startswith("action_encoder.action_encode.") for k in state) and any(k.startswith("unet.") for k in state)
    missing = dict(state)
    missing.pop("action_encoder.action_encode.4.bias")
    torch.save(missing, tmp_path / "missing.pt")
    extra = {**state, "unet.extra_head.weight": torch.zeros(1)}
    torch.save(extra, tmp_path / "extra.pt")
    for name, key in [("missing", "action_encoder.action_encode.4.bias"), ("extra", "unet.extra_head.weight")]:
        with pytest.raises(ValueError, match=rf"{name if name == 'missing' else 'unexpected'} key\(s\): {key}"):
            CtrlWorld.from_pretrained(tiny_ctrl_world_spec(), tiny_cw["svd"], tiny_cw["clip"], str(tmp_path / f"{name}.pt"))


def test_the_steering_gradient_reaches_the_noise_through_ctrl_world_and_qwen_vl(model, tmp_path):
    """One window of the steerer with the Qwen-VL critic: the approximate gradient (w.r.t. the
    generated clean latent) and the exact one (through the sampler, w.r.t. the noise) are finite
    and non-zero."""
    from tiny_backends import write_tiny_qwen3_vl

    from pipeline.config import SteeringConfig
    from pipeline.critics.qwen_vl import QwenVLCritic
    from pipeline.steering.methods import settings_for
    from pipeline.steering.steerer import Steerer

    critic = QwenVLCritic.from_pretrained(str(write_tiny_qwen3_vl(tmp_path / "qwen")), "Are the two blocks stacked?",
                                          "no", ["exterior_1_left", "exterior_2_left", "wrist_left"], frames=2)
    steerer = Steerer(model, critic, settings_for(SteeringConfig(), "stressdream", 0))
    g = torch.Generator().manual_seed(3)
    z0 = model.encode(torch.rand(1, 3, 1, 3, model.spec.height, model.spec.width, generator=g))[:, 0]
    hist = model.first_history(z0, torch.zeros(1, 7))
    acts = torch.rand(1, 4, 7, generator=g) * 2 - 1
    eps = torch.randn(1, *model.noise_shape(), generator=g)
    lengths = torch.tensor([4])
    lat, x0 = steerer._window(eps, hist, acts, "approx")
    (g_approx,) = torch.autograd.grad(steerer._score(lat, lengths).sum(), x0)
    e = eps.clone().requires_grad_(True)
    lat, _ = steerer._window(e, hist, acts, "exact")
    (g_exact,) = torch.autograd.grad(steerer._score(lat, lengths).sum(), e)
    for grad in (g_approx, g_exact):
        assert torch.isfinite(grad).all() and float(grad[:, 1:].abs().sum()) > 0


@pytest.mark.slow
def test_stage_label_with_ctrl_world_and_qwen_vl(tiny_cw, tmp_path):
    """``pipeline run stage=label world_model=ctrl_world critic=qwen_vl`` end to end on a tiny
    three-camera DROID-style LeRobot dataset (15 -> 5 fps), tiny local checkpoints of both."""
    import numpy as np
    import pandas as pd
    from conftest import run_cli, tree_checksum
    from tiny_backends import write_droid_dataset, write_tiny_qwen3_vl

    data = write_droid_dataset(tmp_path / "droid")
    qwen = write_tiny_qwen3_vl(tmp_path / "qwen")
    before = tree_checksum(data)
    d = tmp_path / "run"
    args = ["run", "stage=label", "profile=smoke", "log.wandb=disabled", "world_model=ctrl_world", "critic=qwen_vl",
            f"world_model.svd_model={tiny_cw['svd']}", f"world_model.clip_model={tiny_cw['clip']}",
            "world_model.height=32", "world_model.width=48", "world_model.sampling_steps=2",
            "world_model.action_hidden=32", f"critic.model={qwen}", "critic.frames=2", f"dataset.root={data}",
            "dataset.card=block_stack", "steering=stressdream_ctrl_world", "steering.iterations=2",
            "world_model.finetune.steps=2", "world_model.finetune.batch_size=2", "world_model.finetune.video_every=0",
            "world_model.finetune.gradient_checkpointing=false", "world_model.finetune.eval_frames=4",
            f"world_model.finetune.latent_cache={tmp_path / 'cache'}"]
    proc = run_cli(*args, f"run_dir={d}", f"world_model.checkpoint={tiny_cw['checkpoint']}")
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = __import__("json").loads((d / "train_world_model" / "metrics.json").read_text())
    assert m["noise_shape"] == [5, 4, 12, 6] and m["noise_dim"] == 1440 and len(m["pose_percentiles"]["q01"]) == 7
    # fine-tuned in the same run (2 steps), and that checkpoint is what steer loaded
    pointer = torch.load(d / "train_world_model" / "model.pt", weights_only=False)
    assert m["steps"] == 2 and pointer["checkpoint"] == "ctrl_world.pt"
    assert (d / "train_world_model" / "ctrl_world.pt").is_file()
    ep = pd.read_parquet(d / "steer" / "episodes.parquet")
    # 18 and 22 frames at 15 fps -> 6 and 8 frames at 5 fps -> 5 and 7 imagined frames, 2 windows of 4 each
    assert ep["length"].tolist() == [5, 7] and ep["windows"].tolist() == [2, 2]
    S = np.array([np.asarray(s) for s in ep["scores"]])
    assert S.shape == (2, 2) and np.isfinite(S).all()
    assert (S[:, 0] != S[:, 1]).all()  # the second iteration's noise moved: the gradient reached it
    assert all((d / "steer" / v).is_file() for v in ep["video"])
    w = pd.read_parquet(d / "label" / "weights.parquet")
    assert len(w) == 40 and set(w["weight"]).issubset({0.1, 1.0})
    assert tree_checksum(data) == before
    # a state dict that does not fit the model: exit 2, one line naming a key
    bad = tmp_path / "bad.pt"
    state = torch.load(tiny_cw["checkpoint"], weights_only=True)
    state.pop(next(k for k in state if k.startswith("unet.conv_in")))
    torch.save(state, bad)
    proc = run_cli(*args, f"run_dir={tmp_path / 'run2'}", f"world_model.checkpoint={bad}")
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "missing key(s): unet.conv_in" in last, proc.stderr[-2000:]
