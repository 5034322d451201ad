"""Does the test suite run faster with one torch thread per process, or as pytest-xdist workers?
Runs the same pytest selection in one invocation, one after the other: once with
``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` at 1, once with both unset (torch's default: one
thread per core), and with ``--workers N`` a third time as ``pytest -n N`` (tests/conftest.py
gives each worker one thread); it prints the wall times and their ratios:

    python bench/test_threads.py -m "not slow" --workers 2 --json threads.json

Extra arguments go to pytest. Measured on 2026-12-22 (the fast lane, idle): 299.8 s at one
thread, 305.8 s at the default (ratio 1.02): threads alone do not matter. Two one-thread
workers do (docs/performance.md), so the README's command is ``pytest -n 2``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import write_json


def run(extra: list[str], threads: str | None, workers: int = 0) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env["HF_HUB_OFFLINE"] = "1"
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = threads
    t0 = time.perf_counter()
    xdist = ["-n", str(workers)] if workers else []
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *xdist, *extra],
                          cwd=REPO, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    tail = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    m = re.search(r"(\d+) passed", tail)
    return {"threads": threads or "default", "workers": workers, "wall_s": round(wall, 1), "rc": proc.returncode,
            "passed": int(m.group(1)) if m else None, "summary": tail}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--workers", type=int, default=0, help="also run as pytest -n WORKERS (one thread each)")
    args, extra = ap.parse_known_args()
    one = run(extra, "1")
    default = run(extra, None)
    out = {"pytest_args": extra, "cpu_count": os.cpu_count(), "one_thread": one, "default_threads": default,
           "ratio_default_over_one": round(default["wall_s"] / one["wall_s"], 3)}
    if args.workers:
        out["workers"] = run(extra, None, args.workers)
        out["ratio_default_over_workers"] = round(default["wall_s"] / out["workers"]["wall_s"], 3)
    print(json.dumps(out, indent=1))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
