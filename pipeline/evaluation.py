"""Closed-loop evaluation of a policy in the simulator's true stochastic dynamics.

Every compared policy meets the same episodes: the start states, the flips of the
naughty dynamics (drawn up front for every step of every episode) and the policy's
sampling noise all come from the evaluation seed, not from the training seed (common
random numbers: differences between policies are not differences of luck).

The policy is loaded the way a LeRobot user loads it: ``PreTrainedConfig.from_pretrained``,
``get_policy_class(cfg.type).from_pretrained`` and the saved pre/post-processors
(``make_pre_post_processors(cfg, pretrained_path=...)``); it predicts a chunk of actions,
``n_action_steps`` of them are executed open loop, then it re-plans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.data.frames import downsample
from pipeline.sim.demonstrator import sample_start
from pipeline.sim.dubins import OUTCOME_NAMES, SUCCESS, DubinsParams, safety_margin, sample_flips
from pipeline.sim.env import BatchDubins


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (exact 0 / 1 ends stay inside [0, 1])."""
    if n <= 0:
        return float("nan"), float("nan")
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def episode_streams(seed: int, episodes: int, p: DubinsParams) -> tuple[np.ndarray, np.ndarray]:
    """Start states ``(n, 3)`` and flips ``(n, max_steps)`` of the evaluation episodes."""
    rng_start, rng_flip = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, 11]).spawn(2))
    return sample_start(rng_start, episodes), sample_flips(rng_flip, (episodes, p.max_steps), p.flip_prob)


def load_policy(path: Path, device: str = "cpu"):
    """``(policy, preprocessor, postprocessor)`` of a LeRobot-format checkpoint folder."""
    import pipeline.policies.tiny_flow  # noqa: F401  (registers tiny_flow with LeRobot)
    from pipeline.policies.lerobot_vla import load_checkpoint

    return load_checkpoint(path, device)


@dataclass
class Rollouts:
    outcome: np.ndarray  # (n,) codes of pipeline.sim.dubins (SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT)
    steps: np.ndarray  # (n,) steps taken
    min_margin: np.ndarray  # (n,) smallest safety margin px^2 + py^2 - r^2 along the way
    final_x: np.ndarray  # (n,)
    starts: np.ndarray  # (n, 3) start states
    frames: np.ndarray  # (videos, T, H, W, 3) uint8 of the first episodes (finished ones frozen)

    @property
    def success(self) -> np.ndarray:
        return self.outcome == SUCCESS

    def breakdown(self) -> dict[str, int]:
        return {name: int((self.outcome == code).sum()) for code, name in OUTCOME_NAMES.items()}


@torch.no_grad()
def rollout(policy, pre, post, p: DubinsParams, image_key: str, image_size: int, episodes: int, seed: int,
            videos: int = 0, progress=None, task: str | None = None) -> Rollouts:
    """Roll the policy out on ``episodes`` vectorised cars of the goal-reaching task.

    ``task`` (the language instruction) goes into every observation, for the VLAs."""
    starts, flips = episode_streams(seed, episodes, p)
    env = BatchDubins(p, goal=True, image_size=image_size, seed=seed)
    obs = env.reset(starts)
    gen = torch.Generator().manual_seed(int(seed))
    # tiny_flow draws its sampling noise from ``gen``; LeRobot's VLAs from the global stream
    noise_kw = {"generator": gen} if policy.config.type == "tiny_flow" else {}
    torch.manual_seed(int(seed))
    policy.reset()
    execute = int(policy.config.n_action_steps)
    size = int(policy.config.input_features[image_key].shape[-1])  # frames as the policy was trained on them
    min_margin = safety_margin(env.states, p)
    recorded = [obs["image"][:videos]]
    chunk = None
    for t in range(p.max_steps):
        if env.done.all():
            break
        if t % execute == 0:
            img = downsample(obs["image"], size)
            raw = {image_key: torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255.0,
                   "observation.state": torch.from_numpy(obs["state"]).float()}
            if task is not None:
                raw["task"] = [task] * len(img)
            with torch.no_grad():
                chunk = post(policy.predict_action_chunk(pre(raw), **noise_kw)).cpu().numpy()
        obs = env.step(chunk[:, t % execute, 0], flips[:, t])
        min_margin = np.where(env.done & (env.steps < t + 1), min_margin,
                              np.minimum(min_margin, safety_margin(env.states, p)))
        recorded.append(obs["image"][:videos])
        if progress is not None:
            progress.update(1)
    frames = np.stack(recorded, axis=1) if videos else np.zeros((0, 0, image_size, image_size, 3), np.uint8)
    return Rollouts(outcome=env.outcome.copy(), steps=env.steps.copy(), min_margin=min_margin,
                    final_x=env.states[:, 0].copy(), starts=starts, frames=frames)
