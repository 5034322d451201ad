"""The CLI, the stage DAG and the run directory, through the real `pipeline` command."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import PIPELINE, run_cli
from pipeline.cli import main
from pipeline.dag import STAGES, get_stage
from pipeline.rundir import RunDir

ALL_STAGES = ["simulate", "ingest", "train_world_model", "train_critic", "steer", "label", "finetune",
              "evaluate", "report", "detect"]


def test_help():
    proc = run_cli("--help", check=True)
    assert "run" in proc.stdout and "stages" in proc.stdout and "profile" in proc.stdout


def test_stages_lists_every_stage(capsys, tmp_path):
    assert main(["stages", f"run_dir={tmp_path / 'r'}"]) == 0
    out = capsys.readouterr().out
    for name in ALL_STAGES:
        assert f"  {name} " in out, name
    assert list(STAGES) == ALL_STAGES
    assert not (tmp_path / "r").exists(), "`pipeline stages` must not create the run directory"


@pytest.mark.reliability
@pytest.mark.parametrize(
    "override, words",
    [
        ("stage=simulat", "did you mean 'simulate'?"),
        ("stage=lable", "did you mean 'label'?"),
        ("world_model=ctrl_wrld", "did you mean 'ctrl_world'?"),
        ("critic=qwen_v", "did you mean 'qwen_vl'?"),
        ("policy=flow_matchin", "did you mean 'flow_matching'?"),
        ("weighting=uniformm", "did you mean 'uniform'?"),
        ("profile=smok", "did you mean 'smoke'?"),
        ("dataset=lerobt", "did you mean 'lerobot'?"),
        ("sim.flip_prb=0.3", "did you mean 'sim.flip_prob'?"),
        ("sim.flip_prob=2.0", "sim.flip_prob must be in [0, 1]"),
        ("sim.flip_prob=abc", "invalid config"),
        ("sim.image_size=30", "multiple of 8"),
        ("simulate.robust_max_p_collision=1.5", "simulate.robust_max_p_collision must be null or in [0, 1)"),
        ("simulate.risky_clearance=-0.1", "simulate.risky_clearance must be in [0, 1] m"),
        ("experiment=policy_improvment", "did you mean 'policy_improvement'?"),
        ("steering.method=magic", "unknown steering method 'magic'"),
        ("steering.gradient=fast", "steering.gradient must be one of"),
    ],
)
def test_bad_config_exits_2_with_one_line(override, words, capsys, tmp_path):
    run_dir = tmp_path / "r"
    code = main(["run", override, "profile=smoke", f"run_dir={run_dir}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: ") and words in err[0], err
    assert not run_dir.exists()


@pytest.mark.reliability
def test_bad_config_from_a_fresh_process_has_no_traceback(tmp_path):
    proc = run_cli("run", "world_model=ctrl_wrld", f"run_dir={tmp_path / 'r'}", fresh=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == "error: unknown world_model 'ctrl_wrld': did you mean 'ctrl_world'?"


def test_simulate_writes_three_lerobot_datasets(smoke_run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for name in ("wm_train", "demos", "detection_eval"):
        ds = LeRobotDataset(f"naughty_dubins/{name}", root=smoke_run / "simulate" / name, video_backend="pyav")
        assert ds.num_episodes >= 4
        item = ds[0]
        assert tuple(item["observation.image"].shape) == (3, 64, 64)
        assert tuple(item["observation.state"].shape) == (3,)
        assert item["action"].numel() == 1
        assert isinstance(item["task"], str) and item["task"]
    gt = smoke_run / "simulate" / "ground_truth"
    assert {p.name for p in gt.iterdir()} == {"wm_train.parquet", "demos.parquet", "detection.parquet"}
    import pandas as pd

    demos = pd.read_parquet(gt / "demos.parquet")
    assert set(demos["kind"]) == {"robust", "risky"} and demos["p_fail"].between(0, 1).all()
    det = pd.read_parquet(gt / "detection.parquet")
    assert set(det["label"]) <= {0, 1} and len(det) == 4
    m = json.loads((smoke_run / "simulate" / "manifest.json").read_text())
    assert m["status"] == "complete" and m["config"]["simulate"]["demos_robust"] == 2
    assert {"python", "lerobot", "torch"} <= set(m["versions"]) and m["wall_time_s"] > 0


def _mtimes(folder: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_rerun_reuses_without_rewriting(smoke_run):
    before = _mtimes(smoke_run / "simulate")
    proc = run_cli("run", "stage=simulate", "profile=smoke", f"run_dir={smoke_run}", check=True)
    assert "[simulate] reused" in proc.stdout
    assert _mtimes(smoke_run / "simulate") == before


def test_an_option_added_at_its_default_keeps_the_stage_config_of_existing_runs():
    """``simulate.wm_train_saturated`` came after run directories existed: at its default (0,
    the old behaviour) it stays out of simulate's config, so their simulate stage is reused;
    set, it is in the config and the stage reruns."""
    from pipeline.compose import compose
    from pipeline.dag import stage_config
    from pipeline.rundir import config_hash

    old = stage_config(get_stage("simulate"), compose([]))
    assert "wm_train_saturated" not in old["simulate"] and "wm_train_episodes" in old["simulate"]
    new = stage_config(get_stage("simulate"), compose(["simulate.wm_train_saturated=0.5"]))
    assert new["simulate"]["wm_train_saturated"] == 0.5 and config_hash(new) != config_hash(old)


@pytest.mark.slow
def test_changed_config_and_force_rerun(smoke_run, tmp_path, capsys):
    import shutil

    from pipeline.cli import _duration

    run_dir = tmp_path / "copy"
    shutil.copytree(smoke_run, run_dir)
    first = json.loads((run_dir / "simulate" / "manifest.json").read_text())["run_id"]
    assert main(["stages", "profile=smoke", f"run_dir={run_dir}"]) == 0
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("  simulate "))
    wall = json.loads((run_dir / "simulate" / "manifest.json").read_text())["wall_time_s"]
    assert "simulate           done " in line and f" {_duration(wall)}  " in line  # each stage's own time
    assert "the finished stages took" in out and "  train_world_model  missing " in out
    assert main(["run", "stage=simulate", "profile=smoke", "force=true", f"run_dir={run_dir}"]) == 0
    second = json.loads((run_dir / "simulate" / "manifest.json").read_text())["run_id"]
    assert second != first
    # ingest depends on simulate; a changed simulate config reruns both
    assert main(["run", "stage=ingest", "profile=smoke", "sim.flip_prob=0.3", f"run_dir={run_dir}"]) == 0
    m = json.loads((run_dir / "simulate" / "manifest.json").read_text())
    assert m["run_id"] != second and m["config"]["sim"]["flip_prob"] == 0.3
    ing = json.loads((run_dir / "ingest" / "manifest.json").read_text())
    assert ing["inputs"]["stage:simulate"] == {"parts": {"demos": m["parts"]["demos"]}}  # the part it reads
    assert not list(run_dir.glob(".*.tmp-*")) and not list(run_dir.glob(".*.old-*"))
    # a setting ingest does not depend on leaves it reused; one it depends on reruns it
    capsys.readouterr()
    assert main(["run", "stage=ingest", "profile=smoke", "sim.flip_prob=0.3", "world_model.sampling_steps=9",
                 f"run_dir={run_dir}"]) == 0
    assert "[ingest] reused" in capsys.readouterr().out
    assert main(["run", "stage=ingest", "profile=smoke", "sim.flip_prob=0.3", "world_model.window=3",
                 f"run_dir={run_dir}"]) == 0
    assert "[ingest] running" in capsys.readouterr().out


@pytest.mark.slow
def test_whole_dag_runs_every_stage_and_ends_with_the_report(tmp_path):
    proc = run_cli("run", "profile=smoke", f"run_dir={tmp_path / 'r'}", check=True)
    assert (tmp_path / "r" / "simulate" / "manifest.json").is_file()
    assert (tmp_path / "r" / "ingest" / "episodes.parquet").is_file()
    assert (tmp_path / "r" / "train_world_model" / "model.pt").is_file()
    assert (tmp_path / "r" / "train_critic" / "critic.pt").is_file()
    assert (tmp_path / "r" / "steer" / "episodes.parquet").is_file()
    assert (tmp_path / "r" / "label" / "weights.parquet").is_file()
    assert (tmp_path / "r" / "finetune" / "policy" / "model.safetensors").is_file()
    assert (tmp_path / "r" / "evaluate" / "metrics.json").is_file()
    assert "not built yet" not in proc.stdout
    report = tmp_path / "r" / "report" / "report.html"
    assert report.is_file() and proc.stdout.strip().splitlines()[-1] == f"report: {report} (and report.md, summary.json)"
    assert (tmp_path / "r" / "report" / "labels.html").is_file()  # every demo's label (test_report_labels.py)
    summary = __import__("json").loads((tmp_path / "r" / "report" / "summary.json").read_text())
    assert list(summary["methods"]) == ["robust"] and summary["methods"]["robust"]["n"] == 200


@pytest.mark.reliability
@pytest.mark.slow
def test_killed_stage_leaves_nothing_that_looks_complete(tmp_path):
    run_dir = tmp_path / "r"
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.Popen([*PIPELINE, "run", "stage=simulate", "profile=default", f"run_dir={run_dir}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 120
    while time.time() < deadline and not list(run_dir.glob(".simulate.tmp-*/wm_train/data")):
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert list(run_dir.glob(".simulate.tmp-*")), "the stage should have been killed mid-write"
    assert not (run_dir / "simulate").exists()
    assert RunDir(run_dir).manifest("simulate") is None
    out = run_cli("stages", "profile=default", f"run_dir={run_dir}", check=True).stdout
    assert "simulate           missing" in out
    run_cli("run", "stage=simulate", "profile=smoke", f"run_dir={run_dir}", check=True)
    assert RunDir(run_dir).manifest("simulate") is not None
    assert not list(run_dir.glob(".simulate.tmp-*")), "leftovers are cleaned on the rerun"


@pytest.mark.slow
def test_damaged_output_is_not_reused(smoke_run, tmp_path):
    import shutil

    run_dir = tmp_path / "copy"
    shutil.copytree(smoke_run, run_dir)
    victim = next((run_dir / "simulate" / "ground_truth").glob("demos.parquet"))
    victim.write_bytes(victim.read_bytes()[:10])  # truncated: size no longer matches the manifest
    assert RunDir(run_dir).manifest("simulate") is None
    proc = run_cli("run", "stage=simulate", "profile=smoke", f"run_dir={run_dir}", check=True)
    assert "[simulate] running" in proc.stdout


@pytest.mark.reliability
def test_second_run_on_same_run_dir_refuses(tmp_path):
    run_dir = RunDir(tmp_path / "r")
    with run_dir.lock():
        proc = run_cli("run", "stage=simulate", "profile=smoke", f"run_dir={run_dir.path}")
    assert proc.returncode == 2 and "in use by another pipeline run" in proc.stderr
    assert not (run_dir.path / "simulate").exists()


def test_unwritable_run_dir(capsys):
    code = main(["run", "stage=simulate", "profile=smoke", "run_dir=/proc/pipeline-test/r"])
    err = capsys.readouterr().err
    assert code == 2 and "not writable" in err and len(err.strip().splitlines()) == 1


def test_module_entry_point_matches_console_script():
    proc = subprocess.run([sys.executable, "-m", "pipeline", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "usage: pipeline" in proc.stdout


@pytest.mark.reliability
def test_a_hard_linked_copy_of_a_run_dir_locks_on_its_own(tmp_path):
    """``cp -al`` copies ``.lock`` as a hard link: the two directories must not lock each other,
    and one directory still admits one run."""
    from pipeline.errors import UserError

    a, b = RunDir(tmp_path / "a"), RunDir(tmp_path / "b")
    with a.lock():
        pass
    b.path.mkdir()
    os.link(a.path / ".lock", b.path / ".lock")
    with a.lock():
        assert os.stat(a.path / ".lock").st_nlink == 1 and os.stat(b.path / ".lock").st_nlink == 1
        with b.lock(), pytest.raises(UserError, match="in use by another pipeline run"), b.lock():  # the copy runs
            pass
        with pytest.raises(UserError, match="in use by another pipeline run"), a.lock():
            pass
    assert not list(a.path.glob(".lock.tmp-*"))
    # held through the shared link by someone else: refused, with the way out
    import fcntl

    c = tmp_path / "c"
    c.mkdir()
    os.link(b.path / ".lock", c / ".lock")
    with open(c / ".lock") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(UserError, match="hard-linked with another run directory"), b.lock():
            pass
