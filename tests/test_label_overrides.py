"""``label.overrides=FILE.csv``: a reviewer corrects the verdicts; the weights follow."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from conftest import run_cli, tree_checksum
from pipeline.label_overrides import read_overrides

SMOKE = ["profile=smoke", "log.wandb=disabled"]


def _stage_checksums(run_dir):
    return {p.name: tree_checksum(p) for p in sorted(run_dir.iterdir()) if p.is_dir() and not p.name.startswith(".")}


def test_booleans_are_read_in_any_case(tmp_path):
    f = tmp_path / "o.csv"
    f.write_text("risky,episode_index,note\nTRUE,0,x\n false ,1,\n1,2,\n0,3,\nTrue,4,\n\n")
    assert read_overrides(f) == {0: True, 1: False, 2: True, 3: False, 4: True}


@pytest.mark.slow
def test_overrides_set_the_verdicts_the_source_and_the_weights(labelled, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(labelled[0], run_dir)
    before = pd.read_parquet(run_dir / "label" / "labels.parquet").set_index("episode_index")
    assert (before["source"] == "steered").all()
    # flip episode 0 and restate episode 1's verdict as it is; the others keep the steered one
    flip, same = (int(e) for e in before.index[:2])
    f = tmp_path / "review.csv"
    f.write_text(f"episode_index,risky\n{flip},{'false' if before.loc[flip, 'risky'] else 'TRUE'}\n"
                 f"{same},{int(before.loc[same, 'risky'])}\n")
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={f}", *SMOKE, check=True)
    assert "[label] running" in proc.stdout and f"2 verdicts from {f}" in proc.stdout
    labels = pd.read_parquet(run_dir / "label" / "labels.parquet").set_index("episode_index")
    assert labels.loc[flip, "risky"] == (not before.loc[flip, "risky"])
    assert labels.loc[same, "risky"] == before.loc[same, "risky"]
    assert list(labels["source"]) == ["override" if e in (flip, same) else "steered" for e in labels.index]
    others = [e for e in labels.index if e not in (flip, same)]
    assert (labels.loc[others, "risky"] == before.loc[others, "risky"]).all()
    assert (labels["weight"] == np.where(labels["risky"], 0.1, 1.0)).all()  # the weights follow the verdicts
    weights = pd.read_parquet(run_dir / "label" / "weights.parquet")
    assert (weights["weight"] == weights["episode_index"].map(labels["weight"])).all()
    s = json.loads((run_dir / "label" / "summary.json").read_text())
    assert s["overridden"] == 2 and s["risky"] == int(labels["risky"].sum())
    # the same file again: reused; an edited file: labelled again
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={f}", *SMOKE, check=True)
    assert "[label] reused" in proc.stdout
    f.write_text(f"episode_index,risky\n{flip},{str(bool(before.loc[flip, 'risky'])).lower()}\n")
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={f}", *SMOKE, check=True)
    assert "[label] running" in proc.stdout
    labels = pd.read_parquet(run_dir / "label" / "labels.parquet").set_index("episode_index")
    assert labels.loc[flip, "risky"] == before.loc[flip, "risky"] and (labels["source"] == "override").sum() == 1


@pytest.mark.reliability
def test_an_unknown_episode_exits_2_with_one_line_and_writes_nothing(labelled, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(labelled[0], run_dir)
    before = _stage_checksums(run_dir)
    f = tmp_path / "review.csv"
    f.write_text("episode_index,risky\n0,true\n9999,false\n")
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={f}", *SMOKE)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "unknown episode 9999" in err[0], proc.stderr
    assert _stage_checksums(run_dir) == before  # the earlier labels are kept, nothing else written


@pytest.mark.reliability
@pytest.mark.parametrize("text,words", [
    ("episode_index,risky\n0,true\n1,maybe\n", ["line 3", "risky must be true/false/1/0", "'maybe'"]),
    ("episode_index,risky\n0,yes\n", ["risky must be true/false/1/0", "'yes'"]),
    ("episode,risky\n0,true\n", ["missing column 'episode_index'"]),
    ("episode_index\n0\n", ["missing column 'risky'"]),
    ("episode_index,risky\nzero,true\n", ["episode_index must be an integer"]),
    (None, ["no such file"]),
])
@pytest.mark.slow
def test_a_bad_file_exits_2_with_one_line_before_any_stage_runs(tmp_path, text, words):
    f = tmp_path / "review.csv"
    if text is not None:
        f.write_text(text)
    run_dir = tmp_path / "run"
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={f}", *SMOKE)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "label.overrides" in err[0] and all(w in err[0] for w in words), proc.stderr
    assert not run_dir.exists()  # stopped before the first stage: nothing written
