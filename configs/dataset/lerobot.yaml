# Any LeRobot v3.0 dataset: `dataset=lerobot dataset.root=/path/to/ds dataset.card=my_card.md`.
defaults:
  - dataset_schema
name: lerobot
root: ???
repo_id: null
card: ???
