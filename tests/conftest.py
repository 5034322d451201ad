"""Shared fixtures: real LeRobot datasets written with lerobot, real CLI runs, tiny sizes."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("WANDB_MODE", "offline")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `pytest -n 2` (the README's command): one torch thread per worker and per process it starts,
    # so two workers share two cores instead of four threads fighting over them (the full suite:
    # 9 min 24 s at -n 2 against 13 min 59 s in one process at torch's default, 2026-12-23;
    # bench/test_threads.py). Set before torch is imported, which reads them once.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)  # in case a plugin imported torch before this file

REPO = Path(__file__).resolve().parents[1]
PIPELINE = [sys.executable, "-m", "pipeline"]


def run_cli(*args: str, check: bool = False, timeout: int = 600, fresh: bool = False) -> subprocess.CompletedProcess:
    """``pipeline <args>`` through the real entry point, :func:`pipeline.cli.main`: in this
    process (torch, lerobot and hydra are imported once per session, not once per call), or in a
    fresh one with ``fresh=True`` (for what only a new process shows: import-time behaviour, a
    checkpoint loading without this session's imports). Either way the result is a
    ``CompletedProcess`` with the exit code, stdout and stderr (Python-level output and logging;
    an uncaught exception becomes exit code 1 with its traceback on stderr, as in a process)."""
    if fresh:
        env = {**os.environ, "HF_HUB_OFFLINE": "1"}
        proc = subprocess.run([*PIPELINE, *args], capture_output=True, text=True, env=env, timeout=timeout)
    else:
        proc = _run_in_process(list(args))
    if check and proc.returncode != 0:
        raise AssertionError(f"pipeline {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def _run_in_process(argv: list[str]) -> subprocess.CompletedProcess:
    import contextlib
    import io
    import logging
    import traceback

    from pipeline.cli import main

    out, err = io.StringIO(), io.StringIO()
    root = logging.getLogger()
    handler = logging.StreamHandler(err)  # what `pipeline`'s logging.basicConfig gives a process
    handler.setFormatter(logging.Formatter("%(message)s"))
    level, environ, cwd = root.level, dict(os.environ), os.getcwd()
    root.addHandler(handler)
    root.setLevel(logging.INFO)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if not isinstance(e.code, int) and e.code is not None:
                    print(e.code, file=sys.stderr)
            except Exception:  # noqa: BLE001  (a process would print it and exit 1)
                traceback.print_exc()
                code = 1
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        os.environ.clear()
        os.environ.update(environ)
        os.chdir(cwd)
    return subprocess.CompletedProcess(["pipeline", *argv], code, out.getvalue(), err.getvalue())


def tree_checksum(root: Path) -> str:
    """Content checksum of every file under ``root`` (to prove a dataset was not modified)."""
    h = hashlib.sha256()
    for p in sorted(Path(root).rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


FOREIGN_CARD = """---
name: two_cam_arm
task: Push the cube to the line.
fps: 10
cameras:
  observation.images.front: exterior_1_left
  observation.images.wrist: wrist_left
state_keys: [observation.state]
state_dim: 4
action_keys: [action]
action_dim: 2
failure:
  critic: vlm
  prompt: "Is the cube past the line? Respond with a single word: Yes or No."
  failure_answer: "no"
  threshold: 0.0
weights:
  robust: 1.0
  risky: 0.1
---

# Two-camera arm (test dataset)
"""


def smooth_frame(e: int, t: int, cam: int, size: int = 32) -> np.ndarray:
    """A smooth uint8 frame (a moving colour gradient), which a video codec keeps nearly intact."""
    y, x = np.mgrid[0:size, 0:size] / size
    ch = [np.sin(2 * np.pi * (x + 0.05 * t + 0.3 * c + 0.2 * e + 0.5 * cam)) + np.cos(2 * np.pi * y) for c in range(3)]
    return np.clip(np.stack(ch, -1) * 60 + 128, 0, 255).astype(np.uint8)


def write_foreign_dataset(root: Path, lengths=(12, 12, 12), nan_at: tuple[int, int] | None = None, seed: int = 0,
                          video: bool = False):
    """A LeRobot v3.0 dataset written directly with lerobot, with camera names of its own;
    ``video``: the cameras encoded as mp4 (32x32 smooth frames, :func:`smooth_frame`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    S = 32 if video else 16
    cam = {"dtype": "video" if video else "image", "shape": (S, S, 3), "names": ["height", "width", "channel"]}
    features = {
        "observation.images.front": cam,
        "observation.images.wrist": dict(cam),
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
    }
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create("test/two_cam_arm", fps=10, features=features, root=root, use_videos=video)
    for e, T in enumerate(lengths):
        for t in range(T):
            action = rng.normal(size=2).astype(np.float32)
            if nan_at == (e, t):
                action[0] = np.nan
            ds.add_frame({
                "observation.images.front": smooth_frame(e, t, 0) if video else rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
                "observation.images.wrist": smooth_frame(e, t, 1) if video else rng.integers(0, 255, (S, S, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=4).astype(np.float32),
                "action": action,
                "task": "Push the cube to the line.",
            })
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="session")
def foreign_dataset(tmp_path_factory) -> Path:
    return write_foreign_dataset(tmp_path_factory.mktemp("foreign") / "two_cam_arm")


@pytest.fixture(scope="session")
def video_dataset(tmp_path_factory) -> Path:
    return write_foreign_dataset(tmp_path_factory.mktemp("video") / "two_cam_arm", video=True)


@pytest.fixture(scope="session")
def foreign_card(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("cards") / "two_cam_arm.md"
    p.write_text(FOREIGN_CARD)
    return p


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> Path:
    """``pipeline run stage=simulate profile=smoke`` once per session, through the real CLI."""
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    run_cli("run", "stage=simulate", "profile=smoke", f"run_dir={run_dir}", check=True)
    return run_dir


@pytest.fixture(scope="session")
def smoke_trained(smoke_run, tmp_path_factory):
    """``smoke_run`` plus ``stage=train_world_model`` and ``stage=train_critic`` (smoke
    profile, through the real CLI), once per session: ``(run_dir, world-model process,
    critic process)``. Tests copy it before changing anything."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    shutil.copytree(smoke_run, run_dir)
    wm = run_cli("run", "stage=train_world_model", "profile=smoke", f"run_dir={run_dir}", check=True)
    cr = run_cli("run", "stage=train_critic", "profile=smoke", f"run_dir={run_dir}", check=True)
    return run_dir, wm, cr


@pytest.fixture(scope="session")
def labelled(smoke_trained, tmp_path_factory):
    """``pipeline run stage=label profile=smoke`` on a copy of ``smoke_trained`` (it reuses the
    trained world model and critic, ingests and steers): ``(run_dir, completed process)``. Tests
    copy it before changing anything. (The whole DAG from an empty run directory:
    ``tests/test_cli.py::test_whole_dag_runs_every_stage_and_ends_with_the_report``.)"""
    run_dir = tmp_path_factory.mktemp("label") / "run"
    shutil.copytree(smoke_trained[0], run_dir)
    proc = run_cli("run", "stage=label", f"run_dir={run_dir}", "profile=smoke", "log.wandb=disabled", check=True)
    assert "[train_world_model] reused" in proc.stdout and "[train_critic] reused" in proc.stdout
    return run_dir, proc


def kill_chain(args: list[str], points: list, timeout: float = 300) -> list[str]:
    """Run ``pipeline <args>`` and SIGKILL it as soon as ``points[0]()`` is true; again for
    each point in turn (each run resumes the last one's work). Returns what each kill
    interrupted (the point's name); asserts every run was killed, not finished."""
    import signal
    import time

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    hits = []
    for point in points:
        p = subprocess.Popen([*PIPELINE, *args], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        deadline = time.time() + timeout
        while time.time() < deadline and p.poll() is None and not point():
            time.sleep(0.02)
        finished = p.poll() is not None
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        assert not finished, f"the run finished before kill point {point.__name__}"
        hits.append(point.__name__)
    return hits


# Tolerance of the cross-run training equalities. Two runs of the same math that sum in another
# order (one batch vs micro-batches, one process vs two) end apart by about 2e-6 of how far
# training moved the weights (L1 over all weights, 12 Adam steps of the smoke policy; measured:
# full batch vs 2 micro-batches 1.8e-6, vs 4 micro-batches 2.2e-6, 1 vs 2 processes 1.7e-6). The
# largest single weight is no measure: Adam normalises each coordinate, so where a gradient is
# ~0 the float noise decides its whole step (1.45e-5 to 2.3e-5 on some machines, 1.6e-5 here).
# A different seed ends about as far apart as training moved (ratio 1.0), so 1e-4 leaves 50x
# headroom over the summation order and still fails on any real difference in data or math.
SUMMATION_ORDER_GAP = 1e-4


def relative_gap(a: dict, b: dict, start: dict) -> float:
    """``sum |a - b| / sum |a - start|`` over the weights: how far apart two trained models
    are, as a share of how far training moved ``a`` from ``start``."""
    apart = sum(float((a[k].double() - b[k].double()).abs().sum()) for k in a)
    moved = sum(float((a[k].double() - start[k].double()).abs().sum()) for k in a)
    assert moved > 0, "training did not move the weights"
    return apart / moved
