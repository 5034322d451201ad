# @package _global_
# No experiment: `pipeline run` runs the stages of one run directory.
experiment:
  name: null
