"""Ctrl-World as released (issue 24): the released module's state-dict keys and shapes, the SVD
folder's ``image_encoder/``, DROID's pose statistics and the choice recorded in ``model.pt``.

``fixtures/ctrl_world_release_keys_tiny.json`` holds the names and shapes of the released
module's ``state_dict()`` at a tiny configuration, and the sizes of each component; it was
written from the release's own classes by ``fixtures/make_ctrl_world_release_keys.py``. The
project's model is built here from the same sizes, so a key the project renames, drops, adds
or reshapes (or a fixture written from a changed release) fails the first test.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_backends import tiny_ctrl_world_spec, write_droid_dataset, write_tiny_clip_text, write_tiny_svd

pytestmark = pytest.mark.real_backend

FIXTURE = Path(__file__).parent / "fixtures" / "ctrl_world_release_keys_tiny.json"
# the numbers of the release's dataset_meta_info/droid/stat.json (Robert-gyj/Ctrl-World@4c713d1), typed in
RELEASE_STATE_01 = [0.2676655471324921, -0.441715806722641, -0.042784303426742554, -3.1373724937438965,
                    -1.214390754699707, -2.11581574678421, 0.0]
RELEASE_STATE_99 = [0.781050771474838, 0.4366717040538788, 0.7843997478485107, 3.137465238571167,
                    0.9039141565561147, 1.9915846586227417, 0.9911894202232361]


def release_normalize_bound(x, lo, hi):
    """The release's ``normalize_bound`` (its rollout scripts and dataset), restated in numpy."""
    return np.clip(2 * (x - lo) / (hi - lo + 1e-8) - 1, -1, 1)


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    """The fixture, the SVD folders of its sizes (with and without ``image_encoder/``), its CLIP folder,
    and a checkpoint of exactly its keys and shapes (random values)."""
    fx = json.loads(FIXTURE.read_text())
    c = fx["components"]
    tmp = tmp_path_factory.mktemp("cw_release")
    svd = write_tiny_svd(tmp / "svd", unet=c["unet"], vae=c["vae"], image_encoder=c["image_encoder"])
    bare = write_tiny_svd(tmp / "svd_no_image_encoder", unet=c["unet"], vae=c["vae"], image_encoder=None)
    clip = write_tiny_clip_text(tmp / "clip", **{k: v for k, v in c["text_encoder"].items() if k != "vocab_size"})
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(shape, generator=g) for k, shape in fx["keys"].items()}
    torch.save(state, tmp / "checkpoint-10000.pt")
    act = c["action_encoder"]
    spec = tiny_ctrl_world_spec(action_dim=act["action_dim"], action_hidden=act["hidden"])
    return {"fx": fx, "svd": svd, "bare": bare, "clip": clip, "state": state, "ckpt": tmp / "checkpoint-10000.pt",
            "spec": spec, "tmp": tmp}


def test_the_strict_loader_accepts_exactly_the_released_modules_keys_and_shapes(release, tmp_path):
    from pipeline.world_models.ctrl_world import CtrlWorld

    fx = release["fx"]
    assert fx["release"]["repo"] == "Robert-gyj/Ctrl-World" and len(fx["keys"]) == fx["num_keys"]
    assert {k.split(".")[0] for k in fx["keys"]} == {"unet", "vae", "image_encoder", "text_encoder", "action_encoder"}
    assert sorted(k for k in fx["keys"] if k.startswith("action_encoder.")) == [
        f"action_encoder.action_encode.{i}.{p}" for i in (0, 2, 4) for p in ("bias", "weight")]
    model = CtrlWorld.from_pretrained(release["spec"], release["svd"], release["clip"], str(release["ckpt"]))
    assert {k: list(v.shape) for k, v in model.state_dict().items()} == fx["keys"]
    for k in ("action_encoder.action_encode.4.weight", "unet.conv_in.weight", "image_encoder.visual_projection.weight"):
        torch.testing.assert_close(model.state_dict()[k], release["state"][k])  # loaded, not only accepted
    # and it is strict: one key renamed, or one reshaped, is refused by name
    key = "unet.down_blocks.0.attentions.0.transformer_blocks.0.attn2.to_k.weight"
    renamed = {("unet.down_blocks.0.attentions.0.transformer_blocks.0.attn2.to_key.weight" if k == key else k): v
               for k, v in release["state"].items()}
    with pytest.raises(ValueError, match=r"missing key\(s\): " + key.replace(".", r"\.")):
        model.load_released(renamed)
    reshaped = {**release["state"], key: release["state"][key][:, :-1]}
    with pytest.raises(ValueError, match=r"1 shape mismatch\(es\), e\.g\. " + key.replace(".", r"\.")):
        model.load_released(reshaped)


def test_the_loader_names_the_image_encoder_keys_when_the_svd_folder_lacks_the_encoder(release):
    from pipeline.world_models.ctrl_world import CtrlWorld, missing_svd_subfolders

    n = sum(k.startswith("image_encoder.") for k in release["fx"]["keys"])
    with pytest.raises(ValueError) as e:
        CtrlWorld.from_pretrained(release["spec"], release["bare"], release["clip"], str(release["ckpt"]))
    msg = str(e.value)
    assert f"{n} unexpected image_encoder.* key(s) (e.g. image_encoder." in msg
    assert "no image_encoder/ subfolder" in msg and "unet." not in msg  # nothing else is wrong
    assert missing_svd_subfolders(str(release["bare"]), str(release["ckpt"])) == ["image_encoder"]
    assert missing_svd_subfolders(str(release["svd"]), str(release["ckpt"])) == []
    no_encoder = {k: v for k, v in release["state"].items() if not k.startswith("image_encoder.")}
    torch.save(no_encoder, release["tmp"] / "no_encoder.pt")  # a state dict without it needs no such folder
    assert missing_svd_subfolders(str(release["bare"]), str(release["tmp"] / "no_encoder.pt")) == []
    assert missing_svd_subfolders("stabilityai/stable-video-diffusion-img2vid", str(release["ckpt"])) == []  # hub id


def test_a_pose_outside_droids_range_maps_as_the_release_maps_it():
    from pipeline.world_models.ctrl_world import CtrlWorldSpec
    from pipeline.world_models.pose_stats import DROID_STATS_FILE, droid_pose_stats, normalize_poses

    d = json.loads(DROID_STATS_FILE.read_text())
    assert d["source"] == {"repo": "Robert-gyj/Ctrl-World", "commit": "4c713d18e458a3ae70911572df2c4a8bf659b931",
                           "path": "dataset_meta_info/droid/stat.json"}
    stats = droid_pose_stats()
    assert list(stats.q01) == RELEASE_STATE_01 and list(stats.q99) == RELEASE_STATE_99
    assert CtrlWorldSpec().pose_stats == "droid" and CtrlWorldSpec().action_low == RELEASE_STATE_01
    lo, hi = np.array(RELEASE_STATE_01), np.array(RELEASE_STATE_99)
    poses = np.stack([lo - 0.5, hi + 0.5, (lo + hi) / 2, lo + 0.25 * (hi - lo), lo, hi])  # below, above, inside
    poses[0, 3], poses[1, 3] = -3.14159, 3.14159  # roll just past DROID's +-3.137
    ours = normalize_poses(torch.from_numpy(poses), torch.tensor(stats.q01), torch.tensor(stats.q99)).numpy()
    np.testing.assert_allclose(ours, release_normalize_bound(poses, lo, hi), atol=1e-6)
    np.testing.assert_allclose(ours[:3], [[-1] * 7, [1] * 7, [0] * 7], atol=1e-6)
    np.testing.assert_allclose(ours[3], -0.5, atol=1e-6)


def test_the_rollout_normalises_poses_through_the_same_function(release):
    """The context a window is generated from (rollout, steering, the GPU bench) carries the poses
    mapped by the spec's statistics."""
    from pipeline.world_models.ctrl_world import CtrlWorld

    model = CtrlWorld.from_pretrained(release["spec"], release["svd"], release["clip"], str(release["ckpt"]))
    lo, hi = np.array(RELEASE_STATE_01), np.array(RELEASE_STATE_99)
    g = torch.Generator().manual_seed(1)
    raw = torch.from_numpy(lo + (hi - lo) * (torch.rand(1, 5, 7, generator=g).numpy() * 1.4 - 0.2)).float()
    z0 = torch.zeros(1, *model.noise_shape()[1:])
    ctx = model.context(model.first_history(z0, raw[:, 0]), raw[:, 1:])
    expect = release_normalize_bound(torch.cat([raw[:, :1].expand(-1, 7, -1), raw[:, 1:]], 1).numpy(), lo, hi)
    np.testing.assert_allclose(ctx.actions.numpy(), expect, atol=1e-6)
    # in bf16 (the GPU's dtype) the statistics stay float32: DROID's roll range would round to 3.1406
    model.to(torch.bfloat16)
    np.testing.assert_allclose(model.normalize_actions(raw).numpy(), release_normalize_bound(raw.numpy(), lo, hi),
                               atol=1e-6)


@pytest.fixture(scope="module")
def droid(tmp_path_factory):
    return write_droid_dataset(tmp_path_factory.mktemp("droid") / "data")


def _run(capsys, run_dir, release, *extra):
    from pipeline.cli import main

    code = main(["run", "stage=train_world_model", "profile=smoke", "log.wandb=disabled", "world_model=ctrl_world",
                 "dataset.card=block_stack", f"run_dir={run_dir}", f"world_model.clip_model={release['clip']}",
                 "world_model.height=32", "world_model.width=48", "world_model.action_hidden=1024",
                 "world_model.finetune.steps=0", *extra])
    return code, capsys.readouterr()


def test_stage_train_world_model_stops_on_a_missing_image_encoder_before_anything_heavy(release, droid, tmp_path,
                                                                                          capsys):
    d = tmp_path / "run"
    code, out = _run(capsys, d, release, f"dataset.root={droid}", f"world_model.svd_model={release['bare']}",
                     f"world_model.checkpoint={release['ckpt']}")
    lines = out.err.strip().splitlines()
    assert code == 2 and lines[-1].startswith("error: world_model.svd_model="), out.err[-2000:]
    assert "has no image_encoder/ subfolder" in lines[-1] and "--include 'image_encoder/*'" in lines[-1]
    assert not (d / "train_world_model").exists()  # nothing written


def test_the_pose_statistics_choice_is_recorded_in_model_pt(release, droid, tmp_path, capsys):
    from pipeline.data.views import read_poses
    from pipeline.world_models import load_world_model

    # the released checkpoint without fine-tuning: DROID's, and the history spacing of the config
    d = tmp_path / "droid"
    code, out = _run(capsys, d, release, f"dataset.root={droid}", f"world_model.svd_model={release['svd']}",
                     f"world_model.checkpoint={release['ckpt']}", "world_model.history_index=[0,0,-8,-6,-4,-2]")
    assert code == 0, out.err[-3000:]
    ptr = torch.load(d / "train_world_model" / "model.pt", weights_only=False)
    assert ptr["spec"]["pose_stats"] == "droid" and ptr["spec"]["action_low"] == RELEASE_STATE_01
    assert ptr["spec"]["action_high"] == RELEASE_STATE_99
    assert list(ptr["spec"]["history_index"]) == [0, 0, -8, -6, -4, -2]
    m = json.loads((d / "train_world_model" / "metrics.json").read_text())
    assert m["pose_stats"] == "droid" and m["pose_percentiles"]["q01"] == RELEASE_STATE_01
    assert 0 < m["pose_values_clipped"] <= 1  # the test data's poses are not DROID's
    model = load_world_model(d / "train_world_model")
    assert model.spec.pose_stats == "droid" and model.spec.history_index == (0, 0, -8, -6, -4, -2)

    # the dataset's own percentiles: refused with the checkpoint and no fine-tuning (before anything runs) ...
    code, out = _run(capsys, tmp_path / "refused", release, f"dataset.root={droid}",
                     f"world_model.svd_model={release['svd']}", f"world_model.checkpoint={release['ckpt']}",
                     "world_model.pose_stats=dataset")
    assert code == 2 and "world_model.pose_stats=dataset needs fine-tuning" in out.err, out.err[-2000:]
    # ... used (and recorded) when the model does not start from that checkpoint
    d = tmp_path / "dataset"
    code, out = _run(capsys, d, release, f"dataset.root={droid}", f"world_model.svd_model={release['svd']}",
                     "world_model.pose_stats=dataset")
    assert code == 0, out.err[-3000:]
    poses = read_poses(droid, ["observation.state.cartesian_position", "observation.state.gripper_position"])
    ptr = torch.load(d / "train_world_model" / "model.pt", weights_only=False)
    assert ptr["spec"]["pose_stats"] == "dataset"
    np.testing.assert_allclose(ptr["spec"]["action_low"], np.percentile(poses, 1, axis=0), rtol=1e-6)
    np.testing.assert_allclose(ptr["spec"]["action_high"], np.percentile(poses, 99, axis=0), rtol=1e-6)
    assert json.loads((d / "train_world_model" / "metrics.json").read_text())["pose_values_clipped"] < 0.05
