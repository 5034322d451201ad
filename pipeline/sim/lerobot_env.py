"""The goal-reaching naughty Dubins task as a LeRobot environment (``--env.type=naughty_dubins``).

Importing this module registers :class:`NaughtyDubinsEnvConfig` with
``EnvConfig.register_subclass("naughty_dubins")`` and the gymnasium id
``NaughtyDubinsGoal-v0``. The installed distribution ``lerobot_env_naughty_dubins``
(``pipeline/plugins/``) imports it, so ``lerobot-eval`` / ``lerobot-train`` find the task
through ``register_third_party_plugins()`` without the user importing anything::

    lerobot-eval --policy.path=RUN/finetune/policy --env.type=naughty_dubins \\
        --eval.n_episodes=200 --eval.batch_size=50 --policy.device=cpu

How lerobot 0.6.1 uses an ``EnvConfig`` (``lerobot/envs/configs.py``, ``factory.py``,
``scripts/lerobot_eval.py``):

- ``create_envs`` -> ``gym.make(gym_id, disable_env_checker=..., **gym_kwargs)`` in a
  ``SyncVectorEnv`` (same-step autoreset; kept synchronous here whatever
  ``eval.use_async_envs`` says, see :meth:`NaughtyDubinsEnvConfig.create_envs`); when ``gym_id`` is not registered it imports
  ``package_name`` first. ``gym_kwargs["max_episode_steps"]`` adds the ``TimeLimit`` whose
  ``_max_episode_steps`` the rollout reads as its step limit.
- ``preprocess_observation`` maps the env's ``pixels`` (uint8 HWC) to ``observation.image``
  (float CHW in [0, 1]) and ``agent_pos`` to ``observation.state``: the keys of the simulated
  demos, hence of the policies trained on them (``obs_type="pixels_agent_pos"``).
- ``features`` / ``features_map`` (env key -> policy key) give a policy built from scratch its
  input and output features (``env_to_policy_features``); a checkpoint keeps its own inputs.
- success is ``info["is_success"]`` (``final_info`` at the terminal step); the language
  instruction comes from the env's ``task_description``.
- ``reset(seed=start_seed + i)`` per episode (``--seed``, 1000 by default): each episode's
  start state and flips come from the env's own generator, so these are not the episodes of
  ``stage=evaluate`` (one seed for the whole batch). ``--env.replay_seed=<evaluate.seed>
  --env.replay_episodes=<evaluate.episodes> --seed=0`` replays the stage's episodes instead
  (start states and flips; the policy's sampling noise still comes from torch's global
  generator, the stage draws it from its own).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from pipeline.sim import env as _env  # noqa: F401  (registers NaughtyDubinsGoal-v0 with gymnasium)
from pipeline.sim.datasets import TASKS

ENV_TYPE = "naughty_dubins"
GYM_ID = "NaughtyDubinsGoal-v0"


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class NaughtyDubinsEnvConfig(EnvConfig):
    """The goal-reaching naughty Dubins car; defaults are the simulator's (``sim.*``).

    Args:
        task: the gymnasium id (the goal-reaching variant).
        episode_length: step limit (``sim.max_steps``).
        image_size: rendered frames (``sim.image_size``: what ``stage=simulate`` wrote); the
            policy resizes them to its own input size as it did in training.
        flip_prob / disc_radius / bound / goal_x / speed / dt / max_omega: ``sim.*``.
        replay_seed / replay_episodes: ``evaluate.seed`` / ``evaluate.episodes`` of a run, to
            replay ``stage=evaluate``'s episodes (with ``--seed=0``); None: fresh episodes.
        instruction: the language instruction (the demos' task).
    """

    task: str | None = GYM_ID
    fps: int = 20
    episode_length: int = 100
    image_size: int = 64
    flip_prob: float = 0.2
    disc_radius: float = 0.25
    bound: float = 1.5
    goal_x: float = 1.2
    speed: float = 1.0
    dt: float = 0.05
    max_omega: float = 1.25
    replay_seed: int | None = None
    replay_episodes: int | None = None
    instruction: str = TASKS["demos"]
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: {
        ACTION: ACTION, "agent_pos": OBS_STATE, "pixels": OBS_IMAGE,
    })

    def __post_init__(self) -> None:
        self.fps = round(1 / self.dt)  # the simulator's control rate (videos, recordings)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(1,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(3,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)),
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        """Always a ``SyncVectorEnv``: a step of the car is microseconds, while each worker of
        lerobot-eval's default ``AsyncVectorEnv`` (``eval.use_async_envs=true``) is a process that
        imports torch and lerobot (~0.5 GB each: 50 of them exhaust a small machine)."""
        return super().create_envs(n_envs=n_envs, use_async_envs=False)

    @property
    def package_name(self) -> str:
        return "lerobot_env_naughty_dubins"

    @property
    def gym_id(self) -> str:
        return self.task

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": "pixels_agent_pos",
            "image_size": self.image_size,
            "max_episode_steps": self.episode_length,
            "max_steps": self.episode_length,
            "flip_prob": self.flip_prob,
            "disc_radius": self.disc_radius,
            "bound": self.bound,
            "goal_x": self.goal_x,
            "speed": self.speed,
            "dt": self.dt,
            "max_omega": self.max_omega,
            "replay_seed": self.replay_seed,
            "replay_episodes": self.replay_episodes,
            "task_description": self.instruction,
        }
