"""Policies. Importing this package registers the embedded ``tiny_flow`` policy with LeRobot
(``PreTrainedConfig.register_subclass("tiny_flow")``), so that lerobot's own
``PreTrainedConfig.from_pretrained`` / ``get_policy_class("tiny_flow").from_pretrained`` /
``make_policy`` load its checkpoints."""

from pipeline.policies.tiny_flow import TinyFlowConfig, TinyFlowPolicy

__all__ = ["TinyFlowConfig", "TinyFlowPolicy"]
