"""Policies, registered in :data:`POLICIES` under their ``policy=<name>``.

This package is torch-free: the registrations name their classes and hooks as strings
(:mod:`pipeline.registry`). Importing :mod:`pipeline.policies.tiny_flow` (or asking this package
for ``TinyFlowConfig`` / ``TinyFlowPolicy``) registers the embedded ``tiny_flow`` policy with
LeRobot (``PreTrainedConfig.register_subclass("tiny_flow")``), so that lerobot's own
``PreTrainedConfig.from_pretrained`` / ``get_policy_class("tiny_flow").from_pretrained`` /
``make_policy`` load its checkpoints.
"""

from __future__ import annotations

from pipeline.registry import Registry, lazy_attributes

#: policy=<name> -> its class, ``trainee`` (stage=finetune's builder, ``(pc, card, root, seed,
#: device) -> (Trainee, frame index)``, :mod:`pipeline.policies.trainees`). meta: ``schema``
#: (its config dataclass: the ``policy`` group's schema ``<name>_schema``,
#: pipeline.config.GROUP_SCHEMAS), ``lerobot_type`` (a LeRobot policy type: ``policy.type``)
POLICIES = Registry("policy", "policy")
POLICIES.register("flow_matching", "pipeline.policies.tiny_flow:TinyFlowPolicy",
                  schema="pipeline.config:FlowMatchingPolicyConfig",
                  hooks={"trainee": "pipeline.policies.trainees:tiny_flow"})
for _name in ("pi05", "pi0", "smolvla"):
    POLICIES.register(_name, f"lerobot.policies.{_name}.modeling_{_name}", schema="pipeline.config:LeRobotPolicyConfig",
                      hooks={"trainee": "pipeline.policies.trainees:lerobot_vla"}, lerobot_type=_name)


# the embedded policy, imported (with torch and lerobot) on first use
__getattr__ = lazy_attributes(__name__, {n: f"pipeline.policies.tiny_flow:{n}"
                                         for n in ("TinyFlowConfig", "TinyFlowPolicy")})


__all__ = ["POLICIES", "TinyFlowConfig", "TinyFlowPolicy"]
