"""The critic interface and the embedded safety-margin critic (unit level)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.critics import load_critic
from pipeline.critics.safety_margin import MarginSpec, SafetyMarginCritic, true_margin


def _critic(head: str = "keypoint") -> SafetyMarginCritic:
    torch.manual_seed(0)
    return SafetyMarginCritic(MarginSpec(image_size=32, channels=8, margin_scale=0.05, head=head)).eval()


@pytest.mark.parametrize("head", ["keypoint", "margin"])
def test_score_is_minus_the_lowest_frame_margin_and_differentiable(head):
    c = _critic(head)
    video = torch.rand(3, 1, 4, 3, 32, 32, requires_grad=True)
    s = c.score(video)
    assert s.shape == (3,)
    margins = c.margins(video)
    assert margins.shape == (3, 4)
    assert torch.allclose(s, -margins.min(dim=1).values / 0.05)
    assert torch.equal(c.fails(video), s > c.threshold)
    s.sum().backward()
    assert video.grad is not None and video.grad.abs().sum() > 0


@pytest.mark.parametrize("head", ["keypoint", "margin"])
def test_frames_of_other_sizes_are_resized_differentiably(head):
    c = _critic(head)
    big = torch.rand(2, 1, 2, 3, 64, 64, requires_grad=True)
    small = torch.nn.functional.avg_pool2d(big.detach().reshape(4, 3, 64, 64), 2).reshape(2, 1, 2, 3, 32, 32)
    assert torch.allclose(c.score(big), c.score(small), atol=1e-5)
    c.score(big).sum().backward()
    assert big.grad.abs().sum() > 0


def test_views_take_the_lowest_margin():
    c = _critic()
    v = torch.rand(2, 3, 2, 3, 32, 32)
    per_view = torch.stack([c.margins(v[:, i:i + 1]) for i in range(3)], 1)
    assert torch.allclose(c.margins(v), per_view.min(1).values)


def test_true_margin_is_the_papers_safety_margin():
    s = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.0, 1.0], [1.0, 1.0, 0.0]])
    assert torch.allclose(true_margin(s, 0.25), torch.tensor([-0.0625, 0.0, 2.0 - 0.0625]))


def test_keypoint_head_reads_positions_in_metres_and_the_margin_from_them():
    """The soft-argmax's grid: pixel centres in metres, x to the right, y up (as the scene is
    rendered); the nowhere slot far outside the arena; the margin |p|^2 - r^2 of the position."""
    c = _critic("keypoint")
    r = c.reader
    K, S = r.keypoints, r.image_size
    px = 2 * r.bound / S
    logits = torch.full((2, K, S, S), -1e4)
    logits[0, :, 0, S - 1] = 1e4  # top-right pixel

    class Fixed(torch.nn.Module):  # a fixed heat map instead of the convolutions
        def forward(self, x):
            return logits

    r.features = Fixed()
    with torch.no_grad():
        r.nowhere.fill_(-1e4)
        r.nowhere[:1] = 0.0
        logits[1, :, :, :] = -1e4  # frame 1: every pixel far below the nowhere logit of keypoint 0
        pos = r.keypoint_positions(torch.zeros(2, 3, S, S))
    corner = r.bound - px / 2
    torch.testing.assert_close(pos[0], torch.tensor([[corner, corner]] * K))
    assert pos[1, 0].tolist() == pytest.approx([3 * r.bound, 3 * r.bound])  # nowhere: far from the disc
    c = _critic("keypoint")
    with torch.no_grad():
        frames = torch.rand(3, 3, S, S)
        xy = c.positions_frames(frames)
        torch.testing.assert_close(c.margins_frames(frames), (xy**2).sum(1) - c.spec.disc_radius**2)


def test_a_car_the_heat_maps_cannot_locate_reads_clear_of_the_disc(tmp_path):
    """A diffuse heat map (imagination's faded car) has its mean at the image centre, inside the
    disc. With ``located_variance`` its spread (here 2 * (2 * bound)^2 / 12, a uniform map's) marks
    it as not locating the car: the margin is ``margin_clip``, not the centre's; a map on one pixel
    keeps that pixel's margin. The bound is saved in the checkpoint."""
    torch.manual_seed(0)
    c = SafetyMarginCritic(MarginSpec(image_size=32, channels=8, head="keypoint")).eval()
    r = c.reader
    K, S = r.keypoints, r.image_size
    logits = torch.zeros(2, K, S, S)  # frame 0: uniform over the pixels
    logits[1] = -1e4
    logits[1, :, S // 2, S // 2] = 1e4  # frame 1: one pixel next to the centre

    class Fixed(torch.nn.Module):
        def forward(self, x):
            return logits

    r.features = Fixed()
    frames = torch.zeros(2, 3, S, S)
    with torch.no_grad():
        r.nowhere.fill_(-1e4)
        plain = c.margins_frames(frames)
        var = c.spread_frames(frames)
        assert plain[0] < 0 and plain[1] < 0  # both read inside the disc without the bound
        assert var[0] == pytest.approx(2 * (2 * r.bound) ** 2 / 12, rel=0.01) and var[1] < 1e-6
        c.spec.located_variance = 0.5
        located = c.margins_frames(frames)
    assert located[0] == pytest.approx(c.spec.margin_clip) and located[1] == pytest.approx(float(plain[1]))
    d = _critic("keypoint")
    d.spec.located_variance = 0.5
    torch.save(d.checkpoint(), tmp_path / "critic.pt")
    assert load_critic(tmp_path).spec.located_variance == 0.5


def test_located_variance_is_the_widest_spread_of_whole_car_frames():
    from pipeline.critics.train_margin import _blur, located_variance
    from pipeline.data.frames import Frames

    torch.manual_seed(0)
    c = _critic("keypoint")
    n = 40
    images = (torch.rand(n, 32, 32, 3) * 255).to(torch.uint8).numpy()
    state = np.zeros((n, 3), dtype=np.float32)
    state[:, 0] = np.linspace(-1.45, 1.45, n)  # the ends show part of the car only
    frames = Frames(images=images, state=state, action=np.zeros((n, 1), np.float32),
                    episode_index=np.zeros(n, np.int64), index=np.arange(n), starts=np.array([0]),
                    lengths=np.array([n]), fps=10)
    whole = np.abs(state[:, 0]) < c.spec.bound - 0.25
    with torch.no_grad():
        x = torch.from_numpy(images[whole]).permute(0, 3, 1, 2).float() / 255
        expect = max(float(c.spread_frames(x).max()), float(c.spread_frames(_blur(x)).max()))
        assert located_variance(c, frames, np.array([0])) == pytest.approx(expect)


@pytest.mark.reliability
@pytest.mark.parametrize("head", ["keypoint", "margin"])
def test_checkpoint_roundtrip_and_refusal(tmp_path, head):
    c = _critic(head)
    torch.save(c.checkpoint(), tmp_path / "critic.pt")
    d = load_critic(tmp_path)
    assert d.spec.head == head
    v = torch.rand(2, 1, 3, 3, 32, 32)
    assert torch.equal(d.score(v), c.score(v))
    # a checkpoint written before critic heads existed is the margin regressor
    old = c.checkpoint() if head == "margin" else _critic("margin").checkpoint()
    del old["spec"]["head"], old["spec"]["bound"]
    assert SafetyMarginCritic.from_checkpoint(old).spec.head == "margin"
    torch.save({"format": "x"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a critic checkpoint"):
        load_critic(tmp_path / "bad.pt")


def test_critic_needs_the_world_model_only_when_it_learns_from_reconstructions():
    from pipeline.compose import compose
    from pipeline.dag import get_stage

    spec = get_stage("train_critic")
    assert spec.upstream(compose([])) == ["simulate", "train_world_model"]
    assert spec.upstream(compose(["critic.train.reconstruction_fraction=0"])) == ["simulate"]
