# @package _global_
# The paper's Dubins failure-detection experiment (Sec. 5): `stage=detect` on the base run,
# then `stage=report` (TPR/TNR and typicality tables).
#
#   pipeline run experiment=detection run_dir=R [detect.pairs=500 'detect.methods=[...]']
experiment:
  name: detection
  seeds: [0]
  methods: {}
