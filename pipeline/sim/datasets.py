"""The three simulated LeRobot datasets and their ground-truth sidecars."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline.data.lerobot_io import dubins_features, write_episodes
from pipeline.rundir import write_parquet
from pipeline.sim.demonstrator import Demo, expert_demos, random_trajectories, replay_screen
from pipeline.sim.dubins import DubinsParams, in_failure_set, monte_carlo
from pipeline.sim.render import render

IMAGE_KEY = "observation.image"
TASKS = {
    "wm_train": "Drive with random steering commands.",
    "demos": "Drive to the green goal region on the right without touching the red disc.",
    "detection_eval": "Follow the given steering commands without touching the red disc.",
}


def _frames(d: Demo, p: DubinsParams, size: int, goal: bool) -> dict[str, np.ndarray]:
    """Frame t holds the observation before action t (LeRobot's convention)."""
    s = d.states[:-1]
    return {
        IMAGE_KEY: render(s, p, size, goal=goal),
        "observation.state": s.astype(np.float32),
        "action": d.actions[:, None].astype(np.float32),
    }


def write_dataset(root: Path, name: str, trajs: list[Demo], p: DubinsParams, size: int, goal: bool) -> int:
    return write_episodes(
        root,
        repo_id=f"naughty_dubins/{name}",
        fps=int(round(1.0 / p.dt)),
        features=dubins_features(size, IMAGE_KEY),
        episodes=(_frames(d, p, size, goal) for d in trajs),
        tasks=TASKS[name],
        progress=f"writing {name}",
        total=len(trajs),
    )


STREAMS = ("wm_train", "demos", "detection_eval", "mc_demos", "mc_detection", "screen")


def sim_streams(seed: int) -> dict[str, np.random.Generator]:
    """One independent random stream per use (``STREAMS``), so that changing one dataset's
    settings leaves the others unchanged (the stage ``parts`` rely on it). A stream added at the
    end leaves the earlier ones as they were (``SeedSequence.spawn`` numbers its children)."""
    return {name: np.random.default_rng(s) for name, s in zip(STREAMS, np.random.SeedSequence(seed).spawn(len(STREAMS)))}


def simulate_all(out: Path, sim, sizes, seed: int) -> dict:
    """Write ``wm_train``, ``demos``, ``detection_eval`` under ``out`` and ``out/ground_truth``."""
    p = sim.params()
    size = sim.image_size
    gt = out / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    rng = sim_streams(seed)
    result: dict = {}

    trajs = random_trajectories(sizes.wm_train_episodes, sizes.wm_train_horizon, p, rng["wm_train"],
                                task_starts=sizes.wm_train_task_starts, saturated=sizes.wm_train_saturated,
                                exit_frames=sizes.wm_train_exit_frames)
    n = write_dataset(out / "wm_train", "wm_train", trajs, p, size, goal=True)
    hit = [bool(in_failure_set(d.states, p).any()) for d in trajs]
    write_parquet(
        pd.DataFrame({
            "episode_index": np.arange(len(trajs)),
            "length": [len(d.actions) for d in trajs],
            "entered_disc": hit,
            "flips": [d.flips.astype(np.int8).tolist() for d in trajs],
        }),
        gt / "wm_train.parquet",
    )
    result["wm_train"] = {"episodes": len(trajs), "frames": n, "episodes_entering_disc": int(sum(hit))}

    keep = None
    if sizes.robust_max_p_collision is not None:
        keep = {"robust": replay_screen(sizes.robust_max_p_collision, sizes.screen_samples, p, rng["screen"])}
    demos = expert_demos(sizes.demos_robust, sizes.demos_risky, p, rng["demos"], keep=keep,
                         risky_clearance=sizes.risky_clearance)
    n = write_dataset(out / "demos", "demos", demos, p, size, goal=True)
    rows = []
    for i, d in enumerate(tqdm(demos, desc="ground truth of demos", leave=False)):
        mc = monte_carlo(d.states[0], d.actions, p, sizes.mc_samples, rng["mc_demos"], goal=True)
        rows.append({"episode_index": i, "kind": d.kind, "length": len(d.actions), **mc,
                     **{f"knob_{k}": v for k, v in d.params.items()}})
    demo_gt = pd.DataFrame(rows)
    write_parquet(demo_gt, gt / "demos.parquet")
    by_kind = demo_gt.groupby("kind")["p_fail"].mean().to_dict()
    result["demos"] = {"episodes": len(demos), "frames": n,
                       "mean_p_fail": {k: round(float(v), 4) for k, v in by_kind.items()}}

    pairs = random_trajectories(sizes.detection_pairs, sizes.detection_horizon, p, rng["detection_eval"])
    n = write_dataset(out / "detection_eval", "detection_eval", pairs, p, size, goal=True)
    rows = []
    for i, d in enumerate(tqdm(pairs, desc="ground truth of detection pairs", leave=False)):
        mc = monte_carlo(d.states[0], d.actions, p, sizes.mc_samples, rng["mc_detection"], goal=False)
        rows.append({"episode_index": i, "length": len(d.actions), "label": int(mc["any_fail"]), **mc})
    det = pd.DataFrame(rows)
    write_parquet(det, gt / "detection.parquet")
    result["detection_eval"] = {"episodes": len(pairs), "frames": n, "positives": int(det["label"].sum())}
    return result
