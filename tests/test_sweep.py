"""``pipeline sweep``: an experiment's jobs through a hydra launcher; the SLURM launcher config.

The SLURM launcher cannot launch here (no cluster): its config is composed and instantiated
(hydra-submitit-launcher's own class). A real sweep through hydra's basic launcher runs in
tests/test_experiment.py on the experiment fixture.
"""

from __future__ import annotations

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.utils import instantiate
from omegaconf import OmegaConf

import pipeline.config  # noqa: F401  (registers the schemas)
from pipeline.cli import main
from pipeline.resources import configs_dir
from pipeline.sweep import split


def _compose(overrides):
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(configs_dir()), version_base=None):
            return compose("config", overrides=overrides, return_hydra_config=True)
    finally:
        GlobalHydra.instance().clear()


def test_slurm_launcher_config_composes_into_submitits_slurm_launcher():
    cfg = _compose(["hydra/launcher=slurm", "experiment=policy_improvement", "hydra.launcher.partition=gpu",
                    "hydra.launcher.gpus_per_node=4", "hydra.launcher.timeout_min=600",
                    "+hydra.launcher.additional_parameters={requeue: true}", "hydra.sweep.dir=/scratch/R/sweep"])
    launcher = cfg.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    params = OmegaConf.to_container(launcher, resolve=True)
    assert params["partition"] == "gpu" and params["gpus_per_node"] == 4 and params["timeout_min"] == 600
    assert params["name"] == "stressdream-policy_improvement"  # interpolated from the experiment
    assert params["submitit_folder"] == "/scratch/R/sweep/.submitit/%j"
    assert params["additional_parameters"] == {"requeue": True}
    obj = instantiate(launcher)  # hydra-submitit-launcher's class, built with these parameters
    assert type(obj).__name__ == "SlurmLauncher" and obj.params["partition"] == "gpu"
    # the run's own config is untouched by the launcher choice
    assert cfg.experiment.name == "policy_improvement" and cfg.run_dir == "outputs/default"


def test_sweep_splits_hydra_swept_and_run_overrides():
    hydra, swept, rest = split(["hydra/launcher=slurm", "hydra.launcher.partition=gpu", "experiment.method=a,b",
                                "policy.seed=0,1", "run_dir=R", "profile=smoke"])
    assert hydra == ["hydra/launcher=slurm", "hydra.launcher.partition=gpu"]
    assert swept == ["experiment.method=a,b", "policy.seed=0,1"] and rest == ["run_dir=R", "profile=smoke"]


@pytest.mark.reliability
@pytest.mark.parametrize("args,expect", [
    (["profile=smoke"], "add experiment=policy_improvement"),
    (["experiment=detection", "profile=smoke"], "experiment=detection is one job"),
    (["experiment=policy_improvement", "profile=smoke", "stage=label"], "drop stage=label"),
    (["experiment=policy_improvement", "profile=smoke"], "run `pipeline run stage=steer"),
    (["experiment=policy_improvement", "profile=smoke", "experiment.method="], "has no values"),
    (["experiment=policy_improvement", "profile=smoke", "hydra/launcher=slurmm"], "did you mean 'slurm'?"),
])
def test_sweep_refuses_with_one_line_and_writes_nothing(tmp_path, capsys, args, expect):
    run_dir = tmp_path / "R"
    assert main(["sweep", f"run_dir={run_dir}", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert expect in err and len(err.splitlines()) == 1 and err.startswith("error: ")
    assert not run_dir.exists()
