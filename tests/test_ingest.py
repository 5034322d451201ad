"""`stage=ingest` on datasets written directly with lerobot, and its bad-input catalogue."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from conftest import FOREIGN_CARD, run_cli, tree_checksum, write_foreign_dataset


def ingest_args(root, card, run_dir, *extra):
    return ("run", "stage=ingest", "dataset=lerobot", f"dataset.root={root}", f"dataset.card={card}",
            f"run_dir={run_dir}", *extra)


@pytest.mark.slow
def test_ingest_foreign_dataset_writes_manifest(foreign_dataset, foreign_card, tmp_path):
    before = tree_checksum(foreign_dataset)
    run_dir = tmp_path / "run"
    proc = run_cli(*ingest_args(foreign_dataset, foreign_card, run_dir), check=True)
    episodes = pd.read_parquet(run_dir / "ingest" / "episodes.parquet")
    assert episodes["episode_index"].tolist() == [0, 1, 2]
    assert episodes["length"].tolist() == [12, 12, 12]
    assert episodes["dataset_from_index"].tolist() == [0, 12, 24]
    assert episodes["dataset_to_index"].tolist() == [12, 24, 36]
    assert set(episodes["task"]) == {"Push the cube to the line."}
    meta = json.loads((run_dir / "ingest" / "dataset.json").read_text())
    assert meta["card"]["cameras"] == {"observation.images.front": "exterior_1_left",
                                       "observation.images.wrist": "wrist_left"}
    manifest = json.loads((run_dir / "ingest" / "manifest.json").read_text())
    assert manifest["status"] == "complete" and "external:dataset" in manifest["inputs"]
    assert "simulate" not in [p.name for p in run_dir.iterdir()], "an external dataset must not trigger simulate"
    assert tree_checksum(foreign_dataset) == before
    # unchanged inputs: reused
    again = run_cli(*ingest_args(foreign_dataset, foreign_card, run_dir), check=True)
    assert "reused" in again.stdout, again.stdout + proc.stdout


def _card(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "card.md"
    p.write_text(text)
    return p


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def _set_episode_length(root: Path, episode: int, length: int) -> None:
    for f in (root / "meta" / "episodes").rglob("*.parquet"):
        df = pd.read_parquet(f)
        df.loc[df["episode_index"] == episode, "length"] = length
        df.to_parquet(f, index=False)


def _edit_info(root: Path, **changes) -> None:
    p = root / "meta" / "info.json"
    info = json.loads(p.read_text())
    info.update(changes)
    p.write_text(json.dumps(info))


# each case: (id, how to make the dataset, how to make the card, expected words in the message)
def case_missing(ds, tmp):
    return tmp / "nowhere", FOREIGN_CARD


def case_not_lerobot(ds, tmp):
    d = tmp / "empty_folder"
    d.mkdir()
    return d, FOREIGN_CARD


def case_v21(ds, tmp):
    d = _copy(ds, tmp)
    _edit_info(d, codebase_version="v2.1")
    return d, FOREIGN_CARD


def case_corrupt_info(ds, tmp):
    d = _copy(ds, tmp)
    (d / "meta" / "info.json").write_text("{not json")
    return d, FOREIGN_CARD


def case_corrupt_data(ds, tmp):
    d = _copy(ds, tmp)
    for f in (d / "data").rglob("*.parquet"):
        f.write_bytes(b"garbage")
    return d, FOREIGN_CARD


def case_missing_camera(ds, tmp):
    return ds, FOREIGN_CARD.replace("observation.images.wrist:", "observation.images.top:")


def case_missing_state_key(ds, tmp):
    return ds, FOREIGN_CARD.replace("state_keys: [observation.state]", "state_keys: [observation.joints]")


def case_action_dim(ds, tmp):
    return ds, FOREIGN_CARD.replace("action_dim: 2", "action_dim: 7")


def case_state_dim(ds, tmp):
    return ds, FOREIGN_CARD.replace("state_dim: 4", "state_dim: 3")


def case_fps(ds, tmp):
    return ds, FOREIGN_CARD.replace("fps: 10", "fps: 15")


def case_empty_episode(ds, tmp):
    d = _copy(ds, tmp)
    _set_episode_length(d, 1, 0)
    return d, FOREIGN_CARD


CASES = {
    "missing dataset": (case_missing, "does not exist"),
    "not a lerobot dataset": (case_not_lerobot, "meta/info.json"),
    "non-v3 dataset": (case_v21, "v2.1"),
    "corrupt info.json": (case_corrupt_info, "corrupt"),
    "corrupt data files": (case_corrupt_data, "could not be read"),
    "missing camera key": (case_missing_camera, "camera key 'observation.images.top'"),
    "missing state key": (case_missing_state_key, "state key 'observation.joints'"),
    "action dim mismatch": (case_action_dim, "action dimension"),
    "state dim mismatch": (case_state_dim, "state dimension"),
    "fps mismatch": (case_fps, "fps"),
    "empty episode": (case_empty_episode, "empty episodes"),
}


@pytest.mark.reliability
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.slow
def test_bad_input_exits_2_with_one_line(name, foreign_dataset, tmp_path):
    make, words = CASES[name]
    root, card_text = make(foreign_dataset, tmp_path)
    card = _card(tmp_path, card_text)
    before = tree_checksum(root) if root.exists() else None
    run_dir = tmp_path / "run"
    proc = run_cli(*ingest_args(root, card, run_dir))
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and words in lines[0], lines[0]
    assert "Traceback" not in proc.stderr
    assert not run_dir.exists(), "a failed ingest must leave nothing behind"
    if before is not None:
        assert tree_checksum(root) == before, "the source dataset must not be modified"


@pytest.mark.reliability
@pytest.mark.slow
def test_nan_in_actions(tmp_path):
    root = write_foreign_dataset(tmp_path / "nan_ds", nan_at=(1, 3))
    card = _card(tmp_path, FOREIGN_CARD)
    proc = run_cli(*ingest_args(root, card, tmp_path / "run"))
    assert proc.returncode == 2
    assert "NaN/inf" in proc.stderr and "episodes [1]" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_episode_shorter_than_window(tmp_path):
    root = write_foreign_dataset(tmp_path / "short_ds", lengths=(12, 4, 12))
    card = _card(tmp_path, FOREIGN_CARD)
    proc = run_cli(*ingest_args(root, card, tmp_path / "run"))
    assert proc.returncode == 2 and "episodes [1]" in proc.stderr and "window" in proc.stderr
    # a shorter window makes the same dataset usable
    ok = run_cli(*ingest_args(root, card, tmp_path / "run", "world_model.window=3"))
    assert ok.returncode == 0, ok.stderr


@pytest.mark.slow
def test_ingest_of_simulated_demos(smoke_run):
    proc = run_cli("run", "stage=ingest", "profile=smoke", f"run_dir={smoke_run}", check=True)
    assert "[simulate] reused" in proc.stdout
    episodes = pd.read_parquet(smoke_run / "ingest" / "episodes.parquet")
    assert len(episodes) == 4 and (episodes["length"] > 0).all()
