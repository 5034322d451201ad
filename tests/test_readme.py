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
