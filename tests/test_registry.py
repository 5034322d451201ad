"""One registry per kind of component (pipeline/registry.py): names, formats and hooks, and a
toy critic registered from this file that ``stage=train_critic`` prepares and ``stage=steer``
steers with, with no stage or DAG rule naming it."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest
import torch

from pipeline.critics.base import Critic
from pipeline.registry import Registry

TOY_FORMAT = "tests.bright_pixels/1"
CALLS = {"score": 0}


class BrightPixels(Critic):
    """Toy critic: the mean brightness of the last imagined frame minus ``offset`` (differentiable)."""

    name = "bright_pixels"

    def __init__(self, offset: float):
        super().__init__()
        self.offset = float(offset)

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "BrightPixels":
        return cls(ckpt["offset"])

    def score(self, video: torch.Tensor, spec=None) -> torch.Tensor:
        CALLS["score"] += 1
        return video[:, :, -1].mean(dim=(1, 2, 3, 4)) - self.offset


def prepare_bright_pixels(cfg, ctx) -> dict:
    from pipeline.critics import CHECKPOINT
    from pipeline.training.checkpoint import save_state

    save_state(ctx.out / CHECKPOINT, {"format": TOY_FORMAT, "offset": 0.9})
    return {"critic": "bright_pixels"}


def test_registry_names_formats_hooks_and_did_you_mean():
    from pipeline.errors import UserError

    reg = Registry("thing", "thing")
    reg.register("alpha", "pipeline.registry:Registry", format="x/1", hooks={"fit": "pipeline.registry:resolve"},
                 upstream=("simulate",), distributed=lambda cfg: cfg["n"] > 1)
    assert reg.get("alpha").load() is Registry  # imported on first use
    assert reg.get("alpha").load("fit").__name__ == "resolve"
    assert reg.by_format("x/1").name == "alpha" and reg.by_format("y/1") is None
    assert reg.get("alpha").setting("upstream") == ("simulate",)
    assert reg.get("alpha").setting("distributed", {"n": 2}) is True
    with pytest.raises(UserError, match=r"unknown thing 'alpah': did you mean 'alpha'\?"):
        reg.get("alpah")
    with pytest.raises(ValueError, match="registered twice"):
        reg.register("alpha", "x:y")
    with pytest.raises(ValueError, match="format 'x/1'"):
        reg.register("beta", "x:y", format="x/1")
    with pytest.raises(KeyError, match="no 'trainee' hook"):
        reg.get("alpha").load("trainee")


def test_the_shipped_components_are_registered_once_each():
    from pipeline.critics import CRITICS
    from pipeline.policies import POLICIES
    from pipeline.world_models import WORLD_MODELS

    assert WORLD_MODELS.names() == ["tiny_latent_diffusion", "ctrl_world"]
    assert CRITICS.names() == ["safety_margin", "xclip", "qwen_vl"]
    assert POLICIES.names() == ["flow_matching", "pi05", "pi0", "smolvla"]
    for reg in (WORLD_MODELS, CRITICS):  # the class a format names is the component's own
        for name in reg.names():
            c = reg.get(name)
            assert c.format and "fit" in c.hooks and c.load().name == name


def _toy_stage_run(cfg, ctx):
    (ctx.out / "hello.json").write_text(json.dumps({"seed": cfg.seed}))
    return {"said": "hello"}


def test_a_toy_stage_registered_here_runs_through_the_runner_and_is_listed(tmp_path, capsys):
    """A stage is one ``STAGES.register`` line with its spec: the runner runs it, commits its
    output with a manifest, reuses it on the next request, and ``pipeline stages`` lists it."""
    from pipeline.cli import main
    from pipeline.compose import compose
    from pipeline.dag import STAGES, Runner, StageSpec, get_stage
    from pipeline.errors import UserError
    from pipeline.rundir import RunDir

    spec = StageSpec("toy_hello", "write hello.json", "toy_hello", lambda cfg: [], ("seed",))
    STAGES.register("toy_hello", _toy_stage_run, spec=spec)
    try:
        cfg = compose([f"run_dir={tmp_path / 'run'}", "log.wandb=disabled", "seed=3"])
        runner = Runner(cfg, RunDir(cfg.run_dir))
        out = runner.run("toy_hello")
        assert out["result"] == {"said": "hello"} and "hello.json" in json.dumps(out["outputs"])
        assert json.loads((tmp_path / "run" / "toy_hello" / "hello.json").read_text()) == {"seed": 3}
        assert Runner(cfg, RunDir(cfg.run_dir)).status("toy_hello") == "done"
        assert get_stage("toy_hello") is spec
        assert main(["stages", f"run_dir={tmp_path / 'run'}"]) == 0
        assert "toy_hello" in capsys.readouterr().out
        with pytest.raises(UserError, match="did you mean 'toy_hello'"):
            get_stage("toy_helo")
    finally:
        STAGES.unregister("toy_hello")
    assert "toy_hello" not in STAGES


@pytest.mark.slow
def test_a_toy_critic_registered_here_is_prepared_and_steered_with(labelled, tmp_path):
    import stages.steer
    import stages.train_critic
    from pipeline.compose import compose
    from pipeline.critics import CRITICS
    from pipeline.dag import StageContext, _critic_upstream
    from pipeline.distributed import Dist
    from pipeline.rundir import RunDir

    run_dir = tmp_path / "run"
    shutil.copytree(labelled[0], run_dir)
    CRITICS.register("bright_pixels", BrightPixels, format=TOY_FORMAT, hooks={"fit": prepare_bright_pixels},
                     pretrained=True)
    try:
        cfg = compose(["profile=smoke", "log.wandb=disabled", f"run_dir={run_dir}"])
        cfg.critic.name = "bright_pixels"  # what critic=bright_pixels selects once a config group names it
        assert _critic_upstream(cfg) == []  # pretrained: nothing upstream to train on
        critic_dir = tmp_path / "critic"
        critic_dir.mkdir()
        stages.train_critic.run(cfg, StageContext(name="train_critic", out=critic_dir, run_dir=RunDir(run_dir)))
        out = tmp_path / "steer"
        out.mkdir()
        ctx = StageContext(name="steer", out=out, run_dir=RunDir(run_dir), work=tmp_path / "work", dist=Dist(),
                           inputs={"train_world_model": run_dir / "train_world_model", "train_critic": critic_dir,
                                   "ingest": run_dir / "ingest"})
        CALLS["score"] = 0
        stages.steer.run(cfg, ctx)
    finally:
        CRITICS.unregister("bright_pixels")
    assert CALLS["score"] > 0  # the toy scored the imaginations
    steered = pd.read_parquet(out / "episodes.parquet")
    recorded = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    assert len(steered) == len(recorded) and steered["best_score"].between(-1.0, 0.2).all()
    assert not (steered["best_score"].to_numpy() == recorded["best_score"].to_numpy()).all()
    assert json.loads((out / "summary.json").read_text())["episodes"] == len(steered)


def mirrored(steerer, start):
    """Toy steering method: the imagination of ``-eps_0`` (the nominal noise mirrored)."""
    from pipeline.steering.steerer import SteerResult

    CALLS["mirrored"] = CALLS.get("mirrored", 0) + 1
    with torch.no_grad():
        lat, _ = steerer.imagine(start.first, start.acts, -start.eps0)
        score = steerer._score(lat[:, :start.T], start.lengths)
    return SteerResult(lat[:, :start.T], -start.eps0, start.nominal[:, :start.T], start.nominal_score, score,
                       score[:, None].clone())


def test_a_toy_steering_method_registered_here_is_what_stage_steer_runs(labelled, tmp_path):
    import stages.steer
    from pipeline.compose import compose
    from pipeline.dag import StageContext
    from pipeline.distributed import Dist
    from pipeline.rundir import RunDir
    from pipeline.steering.methods import STEERERS, register

    run_dir = labelled[0]
    register("mirrored", mirrored, generations=lambda s: 1)
    try:
        cfg = compose(["profile=smoke", "log.wandb=disabled", f"run_dir={run_dir}"])
        cfg.steering.method = "mirrored"  # steering.method=mirrored once it is registered
        out = tmp_path / "steer"
        out.mkdir()
        ctx = StageContext(name="steer", out=out, run_dir=RunDir(run_dir), work=tmp_path / "work", dist=Dist(),
                           inputs={k: run_dir / k for k in ("train_world_model", "train_critic", "ingest")})
        CALLS["mirrored"] = 0
        stages.steer.run(cfg, ctx)
    finally:
        STEERERS.unregister("mirrored")
    steered = pd.read_parquet(out / "episodes.parquet")
    recorded = pd.read_parquet(run_dir / "steer" / "episodes.parquet")
    assert CALLS["mirrored"] >= 1 and (steered["method"] == "mirrored").all()
    # the nominal imagination is the recorded run's; the returned one is the mirrored noise's
    assert steered["nominal_score"].to_numpy() == pytest.approx(recorded["nominal_score"].to_numpy(), abs=1e-5)
    assert not (steered["best_score"].to_numpy() == recorded["best_score"].to_numpy()).all()
    with pytest.raises(ValueError, match="did you mean 'mirrored'"):
        register("mirrored", mirrored, generations=lambda s: 1)
        try:
            cfg.steering.settings(0, method="mirored")
        finally:
            STEERERS.unregister("mirrored")
