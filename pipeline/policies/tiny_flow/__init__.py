"""The embedded flow-matching action-chunk policy, as a LeRobot policy plugin."""

from pipeline.policies.tiny_flow.configuration_tiny_flow import TinyFlowConfig
from pipeline.policies.tiny_flow.modeling_tiny_flow import TinyFlowPolicy
from pipeline.policies.tiny_flow.processor_tiny_flow import make_tiny_flow_pre_post_processors

__all__ = ["TinyFlowConfig", "TinyFlowPolicy", "make_tiny_flow_pre_post_processors"]
