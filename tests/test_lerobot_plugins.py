"""LeRobot plugins: ``tiny_flow`` (policy) and ``naughty_dubins`` (env), found by lerobot itself.

``pip install -e .`` installs the distributions ``lerobot_policy_tiny_flow`` and
``lerobot_env_naughty_dubins`` (pipeline/plugins/), which lerobot's
``register_third_party_plugins()`` imports in ``lerobot-train`` / ``lerobot-eval``: each check
below runs lerobot in a fresh process in which the user never imports ``pipeline``.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_cli

PLUGINS = ("lerobot_policy_tiny_flow", "lerobot_env_naughty_dubins")
BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
EPISODES, EVAL_SEED = 24, 10_000


def _run(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, check=False, capture_output=True, text=True, env=ENV, cwd=cwd, timeout=timeout)
    assert proc.returncode == 0, f"{args[0]} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def test_plugins_are_installed_distributions_that_lerobot_imports(tmp_path):
    names = {d.metadata["Name"] for d in importlib.metadata.distributions()}
    assert set(PLUGINS) <= names, "reinstall with `pip install -e .` (the plugins are its path dependencies)"
    from packaging.requirements import Requirement

    # path dependencies (``name @ file://...``; tools write the separator with or without spaces)
    urls = {(r := Requirement(line)).name: r.url for line in importlib.metadata.requires("pipeline-stressdream")}
    for dist in ("lerobot-policy-tiny-flow", "lerobot-env-naughty-dubins"):
        assert (urls.get(dist) or "").startswith("file:"), f"{dist} is not a path dependency: {urls.get(dist)}"
    code = """
import sys
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.utils.import_utils import register_third_party_plugins
before = ("tiny_flow" in PreTrainedConfig.get_known_choices(), "naughty_dubins" in EnvConfig.get_known_choices())
assert not any(m == "pipeline" or m.startswith("pipeline.") for m in sys.modules), "pipeline imported early"
register_third_party_plugins()
import gymnasium as gym
print(before, "tiny_flow" in PreTrainedConfig.get_known_choices(), "naughty_dubins" in EnvConfig.get_known_choices(),
      "NaughtyDubinsGoal-v0" in gym.registry, EnvConfig.get_choice_class("naughty_dubins").__module__)
"""
    out = _run([sys.executable, "-c", code], tmp_path).stdout.split()
    assert out == ["(False,", "False)", "True", "True", "True", "pipeline.sim.lerobot_env"], out


def _random_tiny_flow(seed: int = 0):
    from lerobot.configs.types import FeatureType, PolicyFeature

    from pipeline.policies import TinyFlowConfig, TinyFlowPolicy
    from pipeline.policies.tiny_flow import make_tiny_flow_pre_post_processors

    cfg = TinyFlowConfig(input_features={"observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                                         "observation.state": PolicyFeature(FeatureType.STATE, (3,))},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (1,))}, device="cpu")
    stats = {"observation.state": {"mean": torch.tensor([-0.5, 0.0, 0.0]), "std": torch.tensor([0.6, 0.3, 0.4])},
             "action": {"mean": torch.zeros(1), "std": torch.full((1,), 0.8)}}
    torch.manual_seed(seed)
    policy = TinyFlowPolicy(cfg).eval()
    pre, post = make_tiny_flow_pre_post_processors(cfg, stats)
    # the same sampling noise in both loops (stage=evaluate draws it from its own generator,
    # lerobot's rollout from torch's global one): what is left to compare is the episodes
    chunk = policy.predict_action_chunk
    policy.predict_action_chunk = lambda batch, generator=None, **kw: chunk(batch, generator=torch.Generator().manual_seed(0))
    return policy, pre, post


@pytest.mark.slow
def test_lerobot_rollout_in_the_env_plugin_replays_stage_evaluates_episodes():
    """``--env.replay_seed/replay_episodes --seed=0``: lerobot's own rollout loop meets exactly the
    episodes of ``stage=evaluate`` (start states and flips): with the policy's noise fixed, every
    episode ends at the same step with the same outcome."""
    from lerobot.envs.factory import make_env
    from lerobot.scripts.lerobot_eval import rollout as lerobot_rollout

    from pipeline.evaluation import rollout
    from pipeline.sim.dubins import DubinsParams
    from pipeline.sim.lerobot_env import NaughtyDubinsEnvConfig

    n = 32
    policy, pre, post = _random_tiny_flow()
    stage = rollout(policy, pre, post, DubinsParams(), "observation.image", 32, n, EVAL_SEED)
    cfg = NaughtyDubinsEnvConfig(image_size=32, replay_seed=EVAL_SEED, replay_episodes=n)
    vec = make_env(cfg, n_envs=n, use_async_envs=True)[cfg.type][0]  # stays a SyncVectorEnv
    assert type(vec).__name__ == "SyncVectorEnv"
    env_pre, env_post = cfg.get_env_processors()
    with torch.no_grad():
        data = lerobot_rollout(vec, policy, env_pre, env_post, pre, post, seeds=list(range(n)))
    vec.close()
    done_at = torch.argmax(data["done"].int(), dim=1)
    mask = torch.arange(data["done"].shape[1])[None] <= done_at[:, None] + 1  # as lerobot's eval_policy
    success = (data["success"] & mask).any(1).numpy()
    assert np.array_equal(done_at.numpy() + 1, stage.steps)
    assert np.array_equal(success, stage.success)
    assert len(set(stage.outcome.tolist())) >= 2, "a test of one outcome only"  # not all the same ending


def test_env_plugin_refuses_episodes_it_cannot_replay():
    import gymnasium as gym

    import pipeline.sim.lerobot_env  # noqa: F401

    env = gym.make("NaughtyDubinsGoal-v0", obs_type="pixels_agent_pos", replay_seed=EVAL_SEED, replay_episodes=4)
    with pytest.raises(ValueError, match=r"--seed=0"):
        env.reset(seed=1000)  # lerobot-eval's default --seed
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"pixels", "agent_pos"}
    with pytest.raises(ValueError, match="go together"):
        gym.make("NaughtyDubinsGoal-v0", replay_seed=1)


@pytest.fixture(scope="module")
def evaluated(labelled, tmp_path_factory):
    """A copy of the session's labelled smoke run with ``stage=evaluate`` (finetune + evaluate)."""
    run_dir = tmp_path_factory.mktemp("plugins") / "run"
    shutil.copytree(labelled[0], run_dir)
    run_cli("run", "stage=evaluate", f"run_dir={run_dir}", "profile=smoke", "log.wandb=disabled",
            f"evaluate.episodes={EPISODES}", f"evaluate.seed={EVAL_SEED}", "evaluate.videos=0", check=True)
    return run_dir


@pytest.mark.slow
def test_lerobot_eval_evaluates_the_finetuned_policy_on_stage_evaluates_episodes(evaluated, tmp_path):
    out = tmp_path / "eval"
    proc = _run([str(BIN / "lerobot-eval"), f"--policy.path={evaluated / 'finetune' / 'policy'}",
                 "--env.type=naughty_dubins", f"--env.replay_seed={EVAL_SEED}", f"--env.replay_episodes={EPISODES}",
                 "--seed=0", f"--eval.n_episodes={EPISODES}", f"--eval.batch_size={EPISODES // 2}",
                 "--policy.device=cpu", f"--output_dir={out}"], tmp_path)
    log = proc.stdout + proc.stderr
    assert all(f"Imported third-party plugin: {p}" in log for p in PLUGINS), log[-3000:]
    info = json.loads((out / "eval_info.json").read_text())["overall"]
    stage = json.loads((evaluated / "evaluate" / "metrics.json").read_text())
    assert info["n_episodes"] == stage["n"] == EPISODES
    assert 0 <= info["pc_success"] <= 100 and len(info["video_paths"]) == 10
    # the same episodes, but the policy's sampling noise is lerobot's (torch's global generator):
    # the two rates are two draws of the same policy's success, not one number
    print(f"lerobot-eval {info['pc_success'] / 100:.3f} vs stage=evaluate {stage['success_rate']:.3f}")


@pytest.mark.slow
def test_pretrained_config_loads_the_checkpoint_in_a_fresh_process(evaluated, tmp_path):
    code = f"""
import sys, torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.import_utils import register_third_party_plugins
path = {str(evaluated / 'finetune' / 'policy')!r}
try:
    PreTrainedConfig.from_pretrained(path)
    raise SystemExit("loaded before the plugins were registered")
except Exception as e:
    print("unregistered:", type(e).__name__)
register_third_party_plugins()  # what lerobot's scripts do first; or: import lerobot_policy_tiny_flow
cfg = PreTrainedConfig.from_pretrained(path)
policy = get_policy_class(cfg.type).from_pretrained(path).eval()
pre, post = make_pre_post_processors(cfg, pretrained_path=path)
a = post(policy.select_action(pre({{"observation.image": torch.rand(2, 3, 32, 32), "observation.state": torch.zeros(2, 3)}})))
print(cfg.type, type(policy).__module__, tuple(a.shape), bool(torch.isfinite(a).all()))
"""
    out = _run([sys.executable, "-c", code], tmp_path).stdout
    assert "unregistered:" in out and "tiny_flow pipeline.policies.tiny_flow.modeling_tiny_flow (2, 1) True" in out, out


@pytest.mark.slow
def test_lerobot_train_trains_tiny_flow_on_the_simulated_demos_and_evaluates_in_the_env(smoke_run, tmp_path):
    out = tmp_path / "train"
    _run([str(BIN / "lerobot-train"), "--policy.type=tiny_flow", f"--dataset.root={smoke_run / 'simulate' / 'demos'}",
          "--dataset.repo_id=naughty_dubins/demos", "--steps=2", "--batch_size=8", "--num_workers=0", "--save_freq=2",
          "--policy.push_to_hub=false", "--policy.device=cpu", "--wandb.enable=false", f"--output_dir={out}",
          "--env.type=naughty_dubins", "--env_eval_freq=2", "--eval.n_episodes=2", "--eval.batch_size=2"], tmp_path)
    model = out / "checkpoints" / "000002" / "pretrained_model"
    cfg = json.loads((model / "config.json").read_text())
    assert cfg["type"] == "tiny_flow" and (model / "model.safetensors").is_file()
    assert set(cfg["input_features"]) == {"observation.image", "observation.state"}
    assert len(list((out / "eval").rglob("eval_episode_*.mp4"))) == 2  # the in-training evaluation in the env
