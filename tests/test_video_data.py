"""Video-encoded LeRobot datasets (what DROID-style datasets are): read with lerobot's own
decoder by every stage, a truncated video file refused at ingest, fine-tuning batches the
same with either loader."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import run_cli, smooth_frame, tree_checksum

CARD_CAMS = ["observation.images.front", "observation.images.wrist"]


def _ingest_args(root, card, run_dir):
    return ["run", "stage=ingest", "dataset=lerobot", f"dataset.root={root}", f"dataset.card={card}",
            f"run_dir={run_dir}", "log.wandb=disabled", "world_model.window=5"]


def test_video_frames_are_lerobots_decoding_of_the_recorded_frames(video_dataset):
    from pipeline.data.frames import load_frames
    from pipeline.data.lerobot_io import open_dataset

    ds = open_dataset(video_dataset)
    for c, key in enumerate(CARD_CAMS):
        f = load_frames(video_dataset, image_key=key)
        assert f.images.shape == (36, 32, 32, 3) and f.images.dtype == np.uint8
        for r in (0, 11, 12, 35):  # first / last frame of episodes (files hold several episodes)
            item = (ds[r][key] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
            assert np.array_equal(f.images[r], item)  # exactly what a LeRobotDataset item decodes
            e, t = int(f.episode_index[r]), r - int(f.starts[f.episode_index[r]])
            err = np.abs(f.images[r].astype(int) - smooth_frame(e, t, c).astype(int)).mean()
            assert err < 12, (key, r, err)  # and close to what was recorded (a lossy codec)
        assert f.images[0].std() > 20  # not a blank frame
    small = load_frames(video_dataset, image_key=CARD_CAMS[0], size=16)
    assert small.images.shape == (36, 16, 16, 3)


@pytest.mark.reliability
@pytest.mark.slow
def test_a_truncated_video_file_is_refused_at_ingest(video_dataset, foreign_card, tmp_path):
    import shutil

    ok = run_cli(*_ingest_args(video_dataset, foreign_card, tmp_path / "ok"))
    assert ok.returncode == 0, ok.stderr
    d = tmp_path / "ds"
    shutil.copytree(video_dataset, d)
    mp4 = sorted((d / "videos").rglob("*.mp4"))[0]
    mp4.write_bytes(mp4.read_bytes()[: mp4.stat().st_size // 2])
    before = tree_checksum(d)
    proc = run_cli(*_ingest_args(d, foreign_card, tmp_path / "run"))
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error")]
    assert len(lines) == 1 and "truncated or corrupt" in lines[0] and mp4.name in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert tree_checksum(d) == before and not (tmp_path / "run").exists()


def test_finetune_batches_of_a_video_dataset_are_the_same_with_either_loader(video_dataset, foreign_card):
    from pipeline.compose import compose
    from pipeline.data.cards import load_card
    from pipeline.policies import trainees
    from pipeline.training.loader import collate

    card = load_card(str(foreign_card))
    built = {}
    for loader in ("memory", "lerobot"):
        cfg = compose(["policy.image_size=16", f"policy.loader={loader}", "policy.chunk=4", "policy.execute=2"])
        built[loader] = trainees.tiny_flow(cfg.policy, card, str(video_dataset), 0, "cpu")
    (mem, idx_m), (stream, idx_s) = built["memory"], built["lerobot"]
    assert np.array_equal(idx_m, idx_s) and stream.rows is not None and stream.workers == 2
    rows = np.array([0, 11, 12, 30, 35])
    a = mem.make_batch(rows)
    b = collate([stream.rows[int(r)] for r in rows])
    assert set(a) == set(b)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert a["observation.images.front"].shape == (5, 3, 16, 16) and bool(a["action_is_pad"][1, 1:].all())
