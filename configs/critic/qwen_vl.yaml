# Qwen3-VL / Qwen2.5-VL yes/no log-odds; the question and the failure answer come from the data card.
#   pipeline run stage=steer critic=qwen_vl critic.model=/models/Qwen3-VL-4B-Instruct dataset.card=block_stack
defaults:
  - qwen_vl_schema
name: qwen_vl
