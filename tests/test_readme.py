"""The README's Quick start is what CI runs."""

from __future__ import annotations

import re

from conftest import REPO


def _bash_blocks(text: str) -> list[str]:
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", text, flags=re.S)]


def test_quick_start_blocks_and_ci_agree():
    blocks = _bash_blocks((REPO / "README.md").read_text())
    setup_and_run, test = blocks[0], blocks[1]
    assert "pip install" in setup_and_run and "pipeline run" in setup_and_run
    assert "pytest" in test
    ci = (REPO / ".ci" / "run").read_text()
    assert test in ci.splitlines(), ".ci/run must run the README's test command verbatim"


def test_the_readme_command_runs_two_workers_of_one_torch_thread_each():
    """`pytest -n 2` (the README's command) shares the two cores out as two one-thread workers; the
    processes a test starts inherit the one thread through the environment."""
    import os

    import pytest
    import torch

    test = _bash_blocks((REPO / "README.md").read_text())[1]
    assert re.search(r"pytest -n 2\b", test)
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        pytest.skip("run outside pytest-xdist (no -n): torch keeps its default threads")
    assert torch.get_num_threads() == 1
    assert os.environ["OMP_NUM_THREADS"] == os.environ["MKL_NUM_THREADS"] == "1"
