"""X-CLIP critic (``pipeline/critics/xclip.py``) on a tiny randomly initialised X-CLIP of
transformers' own classes, written to a local folder by the test (no hub)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.real_backend

POS, NEG = "the car enters the red disc", ["the car drives past the disc", "the car stops"]


@pytest.fixture(scope="module")
def xclip_folder(tmp_path_factory):
    from transformers import VideoMAEImageProcessor, XCLIPConfig, XCLIPModel, XCLIPProcessor

    from tiny_backends import char_clip_tokenizer

    d = tmp_path_factory.mktemp("xclip")
    tok = char_clip_tokenizer(d)
    vocab = tok.get_vocab()
    ip = VideoMAEImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32})
    XCLIPProcessor(image_processor=ip, tokenizer=tok).save_pretrained(d / "model")
    torch.manual_seed(0)
    cfg = XCLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=37, num_hidden_layers=1,
                         num_attention_heads=2, max_position_embeddings=48),
        vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=1, num_attention_heads=2,
                           image_size=32, patch_size=16, num_frames=4, mit_hidden_size=32, mit_intermediate_size=37,
                           mit_num_hidden_layers=1, mit_num_attention_heads=2),
        projection_dim=32, prompt_layers=1, prompt_num_attention_heads=2)
    XCLIPModel(cfg).save_pretrained(d / "model")
    return d / "model"


def _video(B=2, V=1, T=8, S=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (B, V, T, 3, S, S), generator=g).float() / 255.0)


def test_pixel_values_equal_the_processors_own(xclip_folder):
    from transformers import XCLIPProcessor

    from pipeline.critics.xclip import XClipCritic

    critic = XClipCritic.from_pretrained(str(xclip_folder), POS, NEG)
    proc = XCLIPProcessor.from_pretrained(str(xclip_folder))
    video = _video(B=2, T=8)[:, 0]
    ours = critic.pixel_values(video)
    idx = np.linspace(0, 7, 4).round().astype(int)
    theirs = proc.image_processor([[(video[n, i].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
                                    for i in idx] for n in range(2)], return_tensors="pt")["pixel_values"]
    assert ours.shape == theirs.shape == (2, 4, 3, 32, 32)
    assert float((ours - theirs).abs().max()) <= 1e-4
    # larger frames are resized (short side) and centre-cropped to the model's input, differentiably
    big = critic.pixel_values(torch.rand(1, 8, 3, 48, 64))
    assert big.shape == (1, 4, 3, 32, 32)


def test_score_backward_and_polarity(xclip_folder):
    from pipeline.critics.xclip import XClipCritic

    critic = XClipCritic.from_pretrained(str(xclip_folder), POS, NEG[:1])
    video = _video(B=2).requires_grad_(True)
    s = critic.score(video)
    assert s.shape == (2,) and torch.isfinite(s).all()
    (g,) = torch.autograd.grad(s.sum(), video)
    assert torch.isfinite(g).all() and float(g.abs().sum()) > 0
    assert all(p.grad is None for p in critic.model.parameters())  # frozen
    # the failure description is the positive one: swapping it with the alternative flips the sign
    swapped = XClipCritic.from_pretrained(str(xclip_folder), NEG[0], [POS])
    with torch.no_grad():
        torch.testing.assert_close(swapped.score(video), -critic.score(video), rtol=1e-4, atol=1e-6)
        # two identical views score as one view
        two = torch.cat([video, video], dim=1)
        torch.testing.assert_close(critic.score(two), critic.score(video), rtol=1e-5, atol=1e-6)
    assert critic.fails(video).dtype == torch.bool
    with pytest.raises(ValueError, match="at least one negative"):
        XClipCritic.from_pretrained(str(xclip_folder), POS, [])


@pytest.mark.slow
def test_stage_steer_with_critic_xclip(xclip_folder, labelled, tmp_path):
    """``critic=xclip`` through the stages: train_critic records the model (nothing to train),
    steer scores every imagination with it."""
    import shutil

    import pandas as pd

    from conftest import run_cli

    d = tmp_path / "run"
    shutil.copytree(labelled[0], d)
    args = ["run", "stage=steer", f"run_dir={d}", "profile=smoke", "log.wandb=disabled", "critic=xclip",
            f"critic.model={xclip_folder}", f"critic.positive='{POS}'", f"critic.negatives=['{NEG[0]}','{NEG[1]}']",
            "steering.iterations=3", "steering.videos=0"]
    proc = run_cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "critic=xclip" in proc.stdout and "nothing to train" in proc.stdout
    ckpt = torch.load(d / "train_critic" / "critic.pt", weights_only=False)
    assert ckpt["format"] == "pipeline.xclip_critic/1" and ckpt["negatives"] == NEG
    ep = pd.read_parquet(d / "steer" / "episodes.parquet")
    n = len(pd.read_parquet(d / "ingest" / "episodes.parquet"))
    assert len(ep) == n and set(ep["method"]) == {"stressdream"}
    S = np.array([np.asarray(s) for s in ep["scores"]])
    assert S.shape == (n, 3) and np.isfinite(S).all() and np.isfinite(ep["best_score"]).all()
    assert np.abs(S).max() <= 2.0  # a difference of cosine similarities
    bad = run_cli(*[a if not a.startswith("critic.model=") else f"critic.model={tmp_path / 'nowhere'}" for a in args])
    assert bad.returncode == 2 and "could not be loaded as an X-CLIP model" in bad.stderr.strip().splitlines()[-1]
    missing = run_cli("run", "stage=steer", f"run_dir={d}", "profile=smoke", "critic=xclip")
    assert missing.returncode == 2 and "critic.positive" in missing.stderr
