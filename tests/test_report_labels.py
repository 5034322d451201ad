"""``report/labels.html``: one row per demo, sortable and filterable, checked in headless Chromium."""

from __future__ import annotations

import html
import re
import shutil
import subprocess

import pandas as pd
import pytest

from conftest import run_cli

SMOKE = ["profile=smoke", "log.wandb=disabled"]
TRICKY_TASK = "<b>\"Drive\" & 'stop'</b>"


@pytest.fixture(scope="module")
def reported(labelled, tmp_path_factory):
    """A copy of the labelled smoke run whose lowest-scored demo a reviewer made risky
    (``label.overrides``) and one task holds HTML; then ``stage=report``'s ``run`` in process
    (the smoke run has no evaluated policy, and the page needs none)."""
    import stages.report
    from pipeline.compose import compose
    from pipeline.dag import StageContext
    from pipeline.rundir import RunDir

    run_dir = tmp_path_factory.mktemp("labels_page") / "run"
    shutil.copytree(labelled[0], run_dir)
    shutil.rmtree(run_dir / "report", ignore_errors=True)
    steered = pd.read_parquet(run_dir / "label" / "labels.parquet")
    low = int(steered.sort_values(["steered_score", "episode_index"]).iloc[0]["episode_index"])
    review = run_dir.parent / "review.csv"
    review.write_text(f"episode_index,risky\n{low},true\n")
    run_cli("run", "stage=label", f"run_dir={run_dir}", f"label.overrides={review}", *SMOKE, check=True)
    labels = pd.read_parquet(run_dir / "label" / "labels.parquet")
    labels.loc[labels["episode_index"] == low, "task"] = TRICKY_TASK
    labels.to_parquet(run_dir / "label" / "labels.parquet")
    out = run_dir / "report"
    out.mkdir()
    cfg = compose([*SMOKE, f"run_dir={run_dir}"])
    stages.report.run(cfg, StageContext(name="report", out=out, run_dir=RunDir(run_dir)))
    return run_dir, labels, low


def _rows(dom: str) -> list[tuple[int, bool]]:
    """(episode, shown) of each table row, in page order."""
    return [(int(m.group(1)), "data-hidden" not in m.group(0))
            for m in re.finditer(r"<tr id=\"ep-(\d+)\"[^>]*>", dom)]


def test_the_page_has_one_row_per_demo_with_its_strip_scores_label_and_ground_truth(reported):
    run_dir, labels, low = reported
    rep = run_dir / "report"
    page = (rep / "labels.html").read_text()
    assert "labels.html" in (rep / "report.html").read_text() and "](labels.html)" in (rep / "report.md").read_text()
    ids = [int(e) for e in re.findall(r"<tr id='ep-(\d+)'", page)]
    assert ids == sorted(labels["episode_index"])  # one row per demo
    steer = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    for e in steer.loc[steer["video"].notna(), "episode_index"]:
        assert (rep / "labels" / f"ep_{int(e):06d}.png").stat().st_size > 500
    for link in re.findall(r"(?:src|href)='([^']+)'", page):  # images and videos by relative path
        assert not link.startswith(("http", "/")) and (rep / link).resolve().is_file(), link
    assert "<script src" not in page and "<link" not in page  # self-contained
    assert page.count("<svg class='spark'") == len(labels)  # the score per iteration of every demo
    row = re.search(rf"<tr id='ep-{low}'.*?</tr>", page, flags=re.S).group(0)
    assert "risky" in row and ">override<" in row and ">0.1<" in row  # the reviewer's verdict, its weight
    # text is escaped, also inside attributes
    assert TRICKY_TASK not in page and html.escape(TRICKY_TASK, quote=True) in page
    # the simulator's ground truth is there, marked as evaluation only
    assert "p_collision (ground truth, evaluation only)" in page and "Evaluation only:" in page


def test_without_ground_truth_the_page_has_no_evaluation_columns(reported, tmp_path):
    """A user dataset: label/metrics.json names no ground truth, so the page shows none."""
    import json

    from pipeline.report.labels import write_labels_page

    run_dir, labels, _ = reported
    user = tmp_path / "run"
    for d in ("label", "steer", "simulate"):
        shutil.copytree(run_dir / d, user / d)
    met = json.loads((user / "label" / "metrics.json").read_text())
    (user / "label" / "metrics.json").write_text(json.dumps({k: met[k] for k in ("threshold", "risky", "episodes")}))
    page = write_labels_page(user, {}, user / "report").read_text().split("<script>")[0]
    assert len(re.findall(r"<tr id='ep-", page)) == len(labels)
    assert "evaluation only" not in page.lower() and "id='f-disagree'" not in page and "id='f-risky'" in page


def _chromium():
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("headless Chromium is not installed (.ci/run installs the Debian package 'chromium')")
    return exe


def _browse(exe, url: str, tmp_path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                           "--disable-extensions", f"--user-data-dir={tmp_path / 'chromium-profile'}", *args, url],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_the_page_sorts_and_filters_in_headless_chromium(reported, tmp_path):
    exe = _chromium()
    run_dir, labels, low = reported
    page = (run_dir / "report" / "labels.html").resolve()
    gt = pd.read_parquet(run_dir / "simulate" / "ground_truth" / "demos.parquet").set_index("episode_index")
    by_score = labels.sort_values(["steered_score", "episode_index"])["episode_index"].tolist()

    def dom(fragment: str) -> list[tuple[int, bool]]:
        proc = _browse(exe, f"{page.as_uri()}#{fragment}", tmp_path, "--dump-dom")
        assert proc.returncode == 0 and "<tbody>" in proc.stdout, proc.stderr[-2000:]
        return _rows(proc.stdout)

    rows = dom("sort=steered_score")  # the script sorts on load, from the URL hash
    assert [e for e, _ in rows] == by_score and all(shown for _, shown in rows)
    rows = dom("sort=-steered_score")
    desc = labels.sort_values(["steered_score", "episode_index"], ascending=[False, True])["episode_index"].tolist()
    assert [e for e, _ in rows] == desc
    rows = dom("sort=episode&risky=1")  # risky only
    assert [e for e, shown in rows if shown] == labels.loc[labels["risky"], "episode_index"].tolist()
    assert low in [e for e, shown in rows if shown]
    truth = labels["episode_index"].map(gt["p_collision"]) > 0.1
    rows = dom("sort=episode&disagree=1")  # disagreements with the ground truth only
    assert [e for e, shown in rows if shown] == labels.loc[labels["risky"] != truth, "episode_index"].tolist()
    # a screenshot of the sorted page beside it
    shot = run_dir / "report" / "labels.png"
    proc = _browse(exe, f"{page.as_uri()}#sort=-steered_score", tmp_path, "--window-size=1400,900",
                   f"--screenshot={shot}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 5000
