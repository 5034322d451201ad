# Qwen3-VL yes/no log-odds; the prompt and the failure answer come from the data card.
defaults:
  - qwen_vl_schema
name: qwen_vl
