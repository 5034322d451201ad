"""LeRobot policy plugin ``tiny_flow``: importing it registers the pipeline's embedded policy.

lerobot's ``register_third_party_plugins()`` imports this module because the distribution
``lerobot_policy_tiny_flow`` is installed (by the pipeline's ``pip install -e .``). The code
is the pipeline's (``pipeline/policies/tiny_flow``): ``TinyFlowConfig`` is registered with
``PreTrainedConfig.register_subclass("tiny_flow")``, and lerobot finds ``TinyFlowPolicy`` and
``make_tiny_flow_pre_post_processors`` in the sibling ``modeling_`` / ``processor_`` modules.
"""

from pipeline.policies.tiny_flow import TinyFlowConfig, TinyFlowPolicy, make_tiny_flow_pre_post_processors

__all__ = ["TinyFlowConfig", "TinyFlowPolicy", "make_tiny_flow_pre_post_processors"]
