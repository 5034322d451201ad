"""What ``stage=finetune`` trains: a :class:`pipeline.training.finetune.Trainee` per policy family.

Both read the demonstrations through lerobot (:func:`pipeline.data.frames.load_frames`, or
per batch with ``policy.loader=lerobot``: :mod:`pipeline.training.loader`) and
build batches LeRobot-style (camera images in [0, 1] ``(B, 3, H, W)``, ``observation.state``,
the action chunk ``action (B, chunk, A)`` with ``action_is_pad``, ``task``), which the
policy's own preprocessor then normalises and tokenises.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.training.finetune import Trainee, chunk_rows
from pipeline.training.loader import LeRobotRows


def _batch_fn(images: dict[str, torch.Tensor], state, action, rows, pad, task):
    def make(mi: np.ndarray) -> dict:
        out = {k: v[mi].float() / 255.0 for k, v in images.items()}
        out.update({"observation.state": state[mi], "action": action[rows[mi]],
                    "action_is_pad": torch.from_numpy(pad[mi])})
        if task is not None:
            out["task"] = [str(t) for t in task[mi]]
        return out

    return make


def tiny_flow(pc, card, root, seed: int, device: str) -> tuple[Trainee, np.ndarray]:
    """The embedded ``tiny_flow`` policy on the first camera; ``(trainee, frame index)``."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from pipeline.data.frames import load_frames
    from pipeline.policies import TinyFlowConfig, TinyFlowPolicy
    from pipeline.policies.tiny_flow import make_tiny_flow_pre_post_processors

    image_key = next(iter(card.cameras))
    stream = pc.loader == "lerobot"
    frames = load_frames(root, image_key=image_key, state_key=card.state_keys[0],
                         action_key=card.action_keys[0], size=pc.image_size, images=not stream)
    rows, pad = chunk_rows(frames, pc.chunk)
    state = torch.from_numpy(frames.state).float()
    action = torch.from_numpy(frames.action).float()
    images = {image_key: torch.from_numpy(frames.images).permute(0, 3, 1, 2).contiguous()}
    S = pc.image_size if stream else frames.images.shape[1]
    pcfg = TinyFlowConfig(
        input_features={image_key: PolicyFeature(FeatureType.VISUAL, (3, S, S)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (state.shape[1],))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action.shape[1],))},
        chunk_size=pc.chunk, n_action_steps=pc.execute, image_size=pc.image_size, width=pc.width,
        blocks=pc.blocks, optimizer_lr=pc.lr, device=device)
    stats = {"observation.state": {"mean": state.mean(0), "std": state.std(0).clamp_min(1e-6)},
             "action": {"mean": action.mean(0), "std": action.std(0).clamp_min(1e-6)}}
    torch.manual_seed(seed)
    policy = TinyFlowPolicy(pcfg)
    pre, post = make_tiny_flow_pre_post_processors(pcfg, stats)
    trainee = Trainee(policy, pre, post, _batch_fn(images, state, action, rows, pad, None),
                      noise_shape=(pc.chunk, action.shape[1]))
    if stream:
        trainee.rows = LeRobotRows(root, [image_key], state, action, rows, pad, size=pc.image_size)
        trainee.workers = pc.num_workers
    return trainee, frames.index


def lerobot_vla(pc, card, root, seed: int, device: str) -> tuple[Trainee, np.ndarray]:
    """LeRobot's pi05 / pi0 / smolvla on every camera of the card; ``(trainee, frame index)``."""
    from pipeline.data.frames import load_frames
    from pipeline.data.lerobot_io import open_dataset
    from pipeline.policies import lerobot_vla

    meta = open_dataset(root).meta
    stream = pc.loader == "lerobot"
    first, images = None, {}
    for key in card.cameras:  # native resolution: the policy resizes (pi0: with padding)
        frames = load_frames(root, image_key=key, state_key=card.state_keys[0],
                             action_key=card.action_keys[0], images=not stream)
        images[key] = torch.from_numpy(frames.images).permute(0, 3, 1, 2).contiguous()
        first = first or frames
        if stream:
            break  # the numeric columns are the same for every camera
    rows, pad = chunk_rows(first, pc.chunk)
    task = first.task if first.task is not None else np.array([card.task] * len(first.index), dtype=object)
    state, action = torch.from_numpy(first.state).float(), torch.from_numpy(first.action).float()
    torch.manual_seed(seed)
    policy, pre, post = lerobot_vla.build(pc, meta, device)
    trainee = Trainee(policy, pre, post, _batch_fn(images, state, action, rows, pad, task),
                      extra=lerobot_vla.saved_extras(pc))
    if stream:
        trainee.rows = LeRobotRows(root, list(card.cameras), state, action, rows, pad, task)
        trainee.workers = pc.num_workers
    return trainee, first.index

