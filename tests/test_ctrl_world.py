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
