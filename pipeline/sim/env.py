"""Gymnasium environments over the vectorised simulator.

``NaughtyDubins-v0``: the paper's system; episodes end on entering the disc, leaving the
bounds, or after ``max_steps``. ``NaughtyDubinsGoal-v0``: the goal-reaching variant
(success at ``px >= goal_x``), start states of the demonstrators.
Observations: ``{"image": uint8 (H, W, 3), "state": float32 (3,)}``; with
``obs_type="pixels_agent_pos"`` the same arrays keyed ``{"pixels", "agent_pos"}``, the keys
LeRobot's ``preprocess_observation`` maps to ``observation.image`` / ``observation.state``
(what the LeRobot env plugin, :mod:`pipeline.sim.lerobot_env`, asks for). ``info["is_success"]``
says whether the step reached the goal (what ``lerobot-eval`` counts).

``replay_seed`` / ``replay_episodes``: ``reset(seed=i)`` replays episode ``i`` of
``stage=evaluate``'s episodes for ``evaluate.seed = replay_seed`` and ``evaluate.episodes =
replay_episodes`` (its start state and every flip of the dynamics; only the policy's own
sampling noise is not the stage's), so ``lerobot-eval --seed=0`` meets the stage's episodes.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pipeline.sim.demonstrator import sample_start
from pipeline.sim.dubins import (
    NO_EVENT,
    OUTCOME_NAMES,
    SUCCESS,
    TIMEOUT,
    DubinsParams,
    event_now,
    safety_margin,
    sample_flips,
    step,
)
from pipeline.sim.render import render


class NaughtyDubinsEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    OBS_KEYS: ClassVar[dict[str, tuple[str, str]]] = {"image_state": ("image", "state"), "pixels_agent_pos": ("pixels", "agent_pos")}

    def __init__(self, goal: bool = False, image_size: int = 64, render_mode: str | None = "rgb_array",
                 obs_type: str = "image_state", replay_seed: int | None = None, replay_episodes: int | None = None,
                 task_description: str = "", **params):
        if obs_type not in self.OBS_KEYS:
            raise ValueError(f"obs_type must be one of {sorted(self.OBS_KEYS)}, got {obs_type!r}")
        if (replay_seed is None) != (replay_episodes is None):
            raise ValueError("replay_seed and replay_episodes go together (stage=evaluate's seed and episodes)")
        self.p = replace(DubinsParams(), **params)
        self.goal = goal
        self.image_size = image_size
        self.render_mode = render_mode
        self.obs_type = obs_type
        self.task_description = self.task = task_description  # the language instruction LeRobot's rollout reads
        self._image_key, self._state_key = self.OBS_KEYS[obs_type]
        self.action_space = spaces.Box(-self.p.max_omega, self.p.max_omega, shape=(1,), dtype=np.float32)
        self.observation_space = spaces.Dict({
            self._image_key: spaces.Box(0, 255, shape=(image_size, image_size, 3), dtype=np.uint8),
            self._state_key: spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32),
        })
        self.state = np.zeros(3)
        self.t = 0
        self._replay = None
        if replay_seed is not None:
            if not goal:
                raise ValueError("replay_seed replays stage=evaluate's episodes of the goal-reaching task (goal=True)")
            from pipeline.evaluation import episode_streams

            self._replay = episode_streams(int(replay_seed), int(replay_episodes), self.p)
        self._episode: int | None = None

    def _obs(self) -> dict:
        return {self._image_key: render(self.state[None], self.p, self.image_size, goal=self.goal)[0],
                self._state_key: self.state.astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._replay is not None and not (options and "state" in options):
            starts = self._replay[0]
            if seed is not None:
                if not 0 <= seed < len(starts):
                    raise ValueError(f"replaying stage=evaluate's {len(starts)} episodes: reset(seed=i) takes the "
                                     f"episode index i in [0, {len(starts)}), got seed={seed} (lerobot-eval: --seed=0 "
                                     f"and --eval.n_episodes <= {len(starts)})")
                self._episode = int(seed)
            elif self._episode is None:
                raise ValueError("replaying stage=evaluate's episodes: the first reset needs seed=<episode index>")
            self.state = starts[self._episode].astype(np.float64)
            self.t = 0
            return self._obs(), {"safety_margin": float(safety_margin(self.state, self.p))}
        self._episode = None
        if options and "state" in options:
            self.state = np.asarray(options["state"], dtype=np.float64)
        elif self.goal:
            self.state = sample_start(self.np_random, 1)[0]
        else:
            while True:
                xy = self.np_random.uniform(-0.9 * self.p.bound, 0.9 * self.p.bound, 2)
                if np.hypot(*xy) > self.p.disc_radius:
                    break
            self.state = np.array([xy[0], xy[1], self.np_random.uniform(-np.pi, np.pi)])
        self.t = 0
        return self._obs(), {"safety_margin": float(safety_margin(self.state, self.p))}

    def step(self, action):
        a = float(np.asarray(action).reshape(-1)[0])
        if self._episode is not None and self.t < self.p.max_steps:
            flip = self._replay[1][self._episode, self.t: self.t + 1]
        else:
            flip = sample_flips(self.np_random, (1,), self.p.flip_prob)
        self.state = step(self.state[None], np.array([a]), flip, self.p)[0]
        self.t += 1
        event = int(event_now(self.state, self.p, self.goal))
        terminated = event != NO_EVENT
        truncated = not terminated and self.t >= self.p.max_steps
        reward = 1.0 if event == SUCCESS else 0.0
        info = {"safety_margin": float(safety_margin(self.state, self.p)), "flip": float(flip[0]),
                "event": OUTCOME_NAMES.get(event), "is_success": event == SUCCESS}
        return self._obs(), reward, terminated, truncated, info

    def render(self):
        return self._obs()[self._image_key]


def register_envs() -> None:
    for env_id, goal in (("NaughtyDubins-v0", False), ("NaughtyDubinsGoal-v0", True)):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="pipeline.sim.env:NaughtyDubinsEnv", kwargs={"goal": goal})


register_envs()


class BatchDubins:
    """B naughty Dubins cars stepped together (numpy), for closed-loop evaluation.

    ``reset(states (B, 3))``; ``step(actions (B,))`` advances every car that has not
    finished; finished cars keep their state. ``outcome`` holds one of the codes of
    :mod:`pipeline.sim.dubins` per car (-1 while running; TIMEOUT after ``max_steps``).
    """

    RUNNING = NO_EVENT

    def __init__(self, p: DubinsParams, goal: bool = True, image_size: int = 64, seed: int = 0):
        self.p, self.goal, self.image_size = p, goal, image_size
        self.rng = np.random.default_rng(seed)

    def reset(self, states: np.ndarray) -> dict:
        self.states = np.asarray(states, dtype=np.float64).copy()
        B = self.states.shape[0]
        self.outcome = np.full(B, self.RUNNING, dtype=np.int64)
        self.steps = np.zeros(B, dtype=np.int64)
        return self.observe()

    @property
    def done(self) -> np.ndarray:
        return self.outcome != self.RUNNING

    def observe(self) -> dict:
        return {"image": render(self.states, self.p, self.image_size, goal=self.goal),
                "state": self.states.astype(np.float32)}

    def step(self, actions: np.ndarray, flips: np.ndarray | None = None) -> dict:
        running = ~self.done
        if flips is None:
            flips = sample_flips(self.rng, running.shape, self.p.flip_prob)
        nxt = step(self.states, np.asarray(actions, dtype=np.float64).reshape(-1), flips, self.p)
        self.states = np.where(running[:, None], nxt, self.states)
        self.steps += running
        self.outcome = np.where(running, event_now(self.states, self.p, self.goal), self.outcome)
        self.outcome[running & (self.outcome == self.RUNNING) & (self.steps >= self.p.max_steps)] = TIMEOUT
        return self.observe()
