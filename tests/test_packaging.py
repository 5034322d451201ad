"""The wheel carries configs/ and data_cards/ inside the package, and works outside a checkout."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile

import pytest

from conftest import REPO


@pytest.mark.slow
def test_wheel_ships_configs_and_cards_and_runs_from_them(tmp_path):
    wheel_dir = tmp_path / "wheel"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(wheel_dir), str(REPO)],
        check=True, capture_output=True, text=True,
    )
    (wheel,) = wheel_dir.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "pipeline/configs/config.yaml" in names
    assert "pipeline/configs/profile/smoke.yaml" in names
    assert "pipeline/data_cards/block_stack.md" in names
    assert "pipeline/world_models/data/droid_pose_stats.json" in names  # Ctrl-World's DROID pose statistics
    assert "stages/simulate.py" in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "pipeline = pipeline.cli:entrypoint" in zipfile.ZipFile(wheel).read(entry).decode()

    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True, text=True)
    env = {**os.environ, "PYTHONPATH": str(target)}
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("from pipeline.resources import configs_dir, data_cards_dir; "
            "from pipeline.world_models.pose_stats import DROID_STATS_FILE, droid_pose_stats; "
            "print(configs_dir()); print(data_cards_dir()); print(DROID_STATS_FILE if droid_pose_stats().dim == 7 else '')")
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True, check=True)
    assert all(line.startswith(str(target)) for line in out.stdout.split()), out.stdout
    proc = subprocess.run([sys.executable, "-m", "pipeline", "stages", f"run_dir={work / 'r'}"],
                          cwd=work, env=env, capture_output=True, text=True)
    assert proc.returncode == 0 and "simulate" in proc.stdout, proc.stderr
