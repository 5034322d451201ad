"""Qwen-VL critic (``pipeline/critics/qwen_vl.py``) on a tiny randomly initialised Qwen3-VL of
transformers' own classes, written to a local folder by the test (``tests/tiny_backends.py``)."""

from __future__ import annotations

import pytest
import torch
from tiny_backends import qwen_image_processor, write_tiny_qwen3_vl

pytestmark = pytest.mark.real_backend

PROMPT = "Are the two blocks stacked? Respond with a single word: Yes or No."
VIEWS = ["exterior_1_left", "exterior_2_left", "wrist_left"]


@pytest.fixture(scope="module")
def qwen_folder(tmp_path_factory):
    return write_tiny_qwen3_vl(tmp_path_factory.mktemp("qwen") / "model")


QWEN2_5_VL_IMAGE_SETTINGS = dict(patch_size=14, temporal_patch_size=2, merge_size=2,
                                 image_mean=[0.48145466, 0.4578275, 0.40821073],
                                 image_std=[0.26862954, 0.26130258, 0.27577711],
                                 size={"shortest_edge": 3136, "longest_edge": 12845056})


@pytest.mark.parametrize("settings", ["qwen3_vl", "downscaled", "qwen2_5_vl"])
def test_pixel_values_equal_the_processors_own(settings):
    """The torch re-implementation gives the processor's pixel values and grid: the Qwen3-VL
    settings (upscaled to its 65,536-pixel minimum), a small budget (downscaled, antialiased)
    and the Qwen2.5-VL settings (patch 14, CLIP mean and std)."""
    from transformers import Qwen2VLImageProcessor

    from pipeline.critics.qwen_vl import QwenPixels

    ip = {"qwen3_vl": qwen_image_processor, "downscaled": lambda: qwen_image_processor(shortest_edge=32 * 32,
                                                                                       longest_edge=64 * 64),
          "qwen2_5_vl": lambda: Qwen2VLImageProcessor(**QWEN2_5_VL_IMAGE_SETTINGS)}[settings]()
    pixels = QwenPixels(ip)
    for H, W in [(192, 320), (100, 37)]:
        imgs = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(H))
        theirs = ip(images=[im * 255 for im in imgs], return_tensors="pt")
        ours, grid = pixels(imgs)
        assert ours.shape == theirs["pixel_values"].shape and torch.equal(grid, theirs["image_grid_thw"])
        assert float((ours - theirs["pixel_values"]).abs().max()) <= 1e-4
    if settings == "qwen3_vl":  # 192x320 is below the minimum: upscaled to multiples of 32 (patch 16 x merge 2)
        assert pixels.target_size(192, 320) == (224, 352)


def test_score_backward_polarity_and_prompt(qwen_folder):
    from pipeline.critics.qwen_vl import QwenVLCritic
    from pipeline.data.cards import FailureSpec

    critic = QwenVLCritic.from_pretrained(str(qwen_folder), PROMPT, "no", VIEWS, frames=2)
    video = torch.rand(2, 3, 5, 3, 48, 80, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    s = critic.score(video)
    assert s.shape == (2,) and torch.isfinite(s).all()
    (g,) = torch.autograd.grad(s.sum(), video)
    assert torch.isfinite(g).all() and float(g.abs().sum()) > 0
    # only the sampled frames (2 of 5: the first and the last) get gradient; every view does
    per_frame = g.abs().sum(dim=(0, 3, 4, 5))
    assert (per_frame[:, [0, 4]] > 0).all() and (per_frame[:, 1:4] == 0).all()
    assert all(p.grad is None and not p.requires_grad for p in critic.model.parameters())
    with torch.no_grad():
        odds = critic.log_odds(video)
        # failure answer "no": the score is log p(No) - log p(Yes); "yes" flips it
        torch.testing.assert_close(s.detach(), -odds)
        yes = critic.score(video, FailureSpec(prompt=PROMPT, failure_answer="yes"))
        torch.testing.assert_close(yes, odds)
        # each batch element is scored on its own video
        torch.testing.assert_close(critic.log_odds(video[1:]), odds[1:], rtol=1e-4, atol=1e-5)
    text = critic.chat_text(PROMPT, 2)
    assert text.index("exterior 1 left camera view:") < text.index("wrist left camera view:") < text.index(PROMPT)
    assert text.count("<|image_pad|>") == 6 and text.rstrip().endswith("</think>")  # thinking switched off
    with pytest.raises(ValueError, match="video has 1 views"):
        critic.score(video[:, :1])


def test_qwen2_5_vl_scores_and_backpropagates_through_the_same_code(tmp_path):
    """Qwen2.5-VL (patch 14, CLIP normalisation, windowed vision attention) through the same critic."""
    from tiny_backends import write_tiny_qwen2_5_vl

    from pipeline.critics.qwen_vl import QwenVLCritic

    folder = write_tiny_qwen2_5_vl(tmp_path / "qwen25")
    critic = QwenVLCritic.from_pretrained(str(folder), PROMPT, "yes", VIEWS, frames=2)
    assert critic.model.config.model_type == "qwen2_5_vl" and critic.pixels.patch == 14
    video = torch.rand(2, 3, 5, 3, 32, 48, generator=torch.Generator().manual_seed(4)).requires_grad_(True)
    s = critic.score(video)
    (g,) = torch.autograd.grad(s.sum(), video)
    assert torch.isfinite(s).all() and torch.isfinite(g).all() and float(g.abs().sum()) > 0
    with torch.no_grad():
        torch.testing.assert_close(s.detach(), critic.log_odds(video))  # failure answer "yes": the log-odds itself


def test_answer_words_must_be_single_tokens(tmp_path, qwen_folder):
    from pipeline.critics.qwen_vl import QwenVLCritic

    no_answers = write_tiny_qwen3_vl(tmp_path / "noans", with_answers=False)
    with pytest.raises(ValueError, match="'Yes' is not a single token"):
        QwenVLCritic.from_pretrained(str(no_answers), PROMPT, "no", VIEWS)
    with pytest.raises(ValueError, match="failure_answer must be 'yes' or 'no'"):
        QwenVLCritic.from_pretrained(str(qwen_folder), PROMPT, "maybe", VIEWS)


@pytest.mark.reliability
@pytest.mark.slow
def test_stage_train_critic_qwen_vl(qwen_folder, tmp_path):
    """``critic=qwen_vl`` through the stage: bad inputs exit 2 with one line and leave nothing a
    rerun misreads; then the card's question and polarity are recorded in the same run directory
    and ``load_critic`` rebuilds the critic."""
    from conftest import run_cli

    from pipeline.critics import load_critic
    from pipeline.rundir import RunDir

    d = tmp_path / "run"
    common = ["run", "stage=train_critic", "critic=qwen_vl", "log.wandb=disabled", "critic.frames=2", f"run_dir={d}"]
    no_answers = write_tiny_qwen3_vl(tmp_path / "noans", with_answers=False)
    cases = [
        ([f"critic.model={no_answers}", "dataset.card=block_stack"], "'Yes' is not a single token"),
        ([f"critic.model={qwen_folder}", "dataset.card=naughty_dubins"], "has no failure.prompt"),
    ]
    for args, msg in cases:
        bad = run_cli(*common, *args)
        lines = bad.stderr.strip().splitlines()
        assert bad.returncode == 2 and len(lines) == 1 and msg in lines[0], bad.stderr[-2000:]
        assert not (d / "train_critic").exists() and RunDir(d).manifest("train_critic") is None
    proc = run_cli(*common, f"critic.model={qwen_folder}", "dataset.card=block_stack")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "nothing to train" in proc.stdout
    ckpt = torch.load(d / "train_critic" / "critic.pt", weights_only=False)
    assert ckpt["format"] == "pipeline.qwen_vl_critic/1" and ckpt["prompt"] == PROMPT
    assert ckpt["failure_answer"] == "no" and ckpt["views"] == VIEWS and ckpt["frames"] == 2
    critic = load_critic(d / "train_critic")
    assert critic.name == "qwen_vl" and critic.views == VIEWS
    with torch.no_grad():
        assert critic.score(torch.rand(1, 3, 4, 3, 32, 32)).shape == (1,)
