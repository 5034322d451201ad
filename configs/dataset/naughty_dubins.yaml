# The demos that `stage=simulate` writes into this run directory.
defaults:
  - dataset_schema
name: naughty_dubins
root: null
repo_id: null
card: naughty_dubins
