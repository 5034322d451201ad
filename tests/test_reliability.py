"""Reliability: numerical faults, full disks, devices and processes that are not there.

Every test here is marked ``reliability``; the other reliability tests (kill and resume,
sharding, the bad-input cases, the run-directory lock) live beside the stage they test and
carry the same marker: ``pytest -m reliability`` runs them all.
"""

from __future__ import annotations

import pytest
import torch

from test_steering import Brightness, _batch, _model

from pipeline.steering.steerer import SteerSettings, Steerer

pytestmark = pytest.mark.reliability


class Faulty(Brightness):
    """Brightness whose score (and so its gradient) is NaN or inf for episode ``row`` on the
    calls listed in ``bad_calls``."""

    def __init__(self, row: int, bad_calls: set[int], value: float = float("nan")):
        self.row, self.bad_calls, self.value, self.calls = row, bad_calls, value, 0

    def score(self, video, spec=None):
        sc = super().score(video, spec)
        self.calls += 1
        if self.calls in self.bad_calls:
            poison = torch.ones_like(sc)
            poison[self.row] = self.value
            sc = sc * poison
        return sc


def _settings(**kw):
    return SteerSettings(method="stressdream", iso_block=8, iso_permutations=10, iterations=6, **kw)


@pytest.mark.parametrize("windows, gradient, value", [
    ("sequential", "approx", float("nan")), ("sequential", "exact", float("inf")),
    ("joint", "approx", float("nan")), ("joint", "exact", float("nan")),
])
def test_a_nan_or_inf_critic_gradient_skips_that_iteration_and_the_run_goes_on(windows, gradient, value):
    m, b = _model(), _batch(_model())
    clean = Steerer(m, Brightness(), _settings(windows=windows, gradient=gradient))(b)
    # the nominal pass is call 1; calls 3 and 4 are steering iterations
    faulty = Steerer(m, Faulty(row=1, bad_calls={3, 4}, value=value), _settings(windows=windows, gradient=gradient))(b)
    assert faulty.skipped.tolist()[1] >= 1 and faulty.skipped.tolist()[0] == 0 and faulty.skipped.tolist()[2] == 0
    for t in (faulty.noise, faulty.latents, faulty.best_score):
        assert torch.isfinite(t).all()
    if windows == "joint":  # episodes are independent: the healthy ones are untouched
        for i in (0, 2):
            torch.testing.assert_close(faulty.noise[i], clean.noise[i])
            torch.testing.assert_close(faulty.best_score[i], clean.best_score[i])
    assert clean.skipped.sum() == 0


def test_non_finite_noise_returns_to_the_best_noise_and_is_recorded():
    m = _model()
    st = Steerer(m, Brightness(), _settings())
    eps = torch.randn(3, 1, *st.noise_shape)
    fallback = torch.randn_like(eps)
    eps[1, 0].view(-1)[5] = float("nan")
    eps[2, 0].view(-1)[0] = float("inf")
    st.skipped = torch.zeros(3, dtype=torch.long)
    out = st._update(eps, torch.randn_like(eps), torch.ones(3, dtype=torch.bool), fallback=fallback)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1:], fallback[1:])
    assert st.skipped.tolist() == [0, 1, 1]
    assert not torch.equal(out[0], eps[0])  # the healthy episode took its step


def test_classifier_guidance_skips_a_nan_gradient():
    m, b = _model(), _batch(_model())
    res = Steerer(m, Faulty(row=0, bad_calls={2}), SteerSettings(method="classifier_guidance", iso_block=8,
                                                                  iso_permutations=10))(b)
    assert res.skipped.tolist()[0] == 1 and res.skipped.tolist()[1:] == [0, 0]
    assert torch.isfinite(res.latents).all() and torch.isfinite(res.best_score).all()


def test_a_full_disk_exits_2_with_one_line_and_a_rerun_completes(smoke_run, tmp_path, capsys, monkeypatch):
    import errno
    import shutil

    import pipeline.rundir as rundir
    from conftest import tree_checksum
    from pipeline.cli import main

    run_dir = tmp_path / "run"
    shutil.copytree(smoke_run, run_dir)
    for later in run_dir.iterdir():  # other tests may have run later stages in the shared fixture
        if later.is_dir() and later.name not in ("simulate",):
            shutil.rmtree(later)
    source = tree_checksum(run_dir / "simulate" / "demos")
    real = rundir.atomic_write_bytes

    def full(path, data):
        if path.name == "manifest.json" and ".ingest.tmp" in str(path):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(rundir, "atomic_write_bytes", full)
    code = main(["run", "stage=ingest", f"run_dir={run_dir}", "profile=smoke", "log.wandb=disabled"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: no space left on the device writing ") and "manifest.json" in err[0]
    assert not (run_dir / "ingest").exists() and not list(run_dir.glob(".ingest.tmp-*"))
    assert tree_checksum(run_dir / "simulate" / "demos") == source
    monkeypatch.setattr(rundir, "atomic_write_bytes", real)
    assert main(["run", "stage=ingest", f"run_dir={run_dir}", "profile=smoke", "log.wandb=disabled"]) == 0
    assert (run_dir / "ingest" / "manifest.json").is_file()


def test_more_processes_than_episodes_is_refused_before_any_work(tmp_path):
    from pipeline.distributed import Dist
    from pipeline.errors import UserError
    from pipeline.steering.chunks import run_chunks

    called = []
    with pytest.raises(UserError, match=r"3 processes for 2 episode\(s\).*--num_processes 2"):
        run_chunks([[0, 1]], lambda c, items: called.append(c), tmp_path / "chunks", Dist(rank=0, world_size=3),
                   desc="steer")
    assert not called and not (tmp_path / "chunks").exists()


@pytest.mark.slow
def test_a_gpu_requested_where_there_is_none_exits_2(tmp_path):
    from conftest import run_cli

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: the refusal is for machines without one")
    proc = run_cli("run", "stage=simulate", f"run_dir={tmp_path / 'run'}", "profile=smoke", "device=cuda")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: device=cuda but no CUDA GPU is visible to torch here; use device=auto or device=cpu"]
    assert not (tmp_path / "run").exists()
    proc = run_cli("run", "stage=simulate", f"run_dir={tmp_path / 'run'}", "device=tpu")
    assert proc.returncode == 2 and "device=tpu is not a device" in proc.stderr
