"""Pre/post-processing of ``tiny_flow``: LeRobot's default (normalise, batch, device; unnormalise)."""

from __future__ import annotations

from lerobot.processor.factory import make_default_pre_post_processors

from pipeline.policies.tiny_flow.configuration_tiny_flow import TinyFlowConfig


def make_tiny_flow_pre_post_processors(config: TinyFlowConfig, dataset_stats=None):
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
