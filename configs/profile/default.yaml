# @package _global_
# The embedded default: profile=fidelity's models, data and steering, with cheaper measurements
# (docs/results.md, "The default profile: fidelity's models, lighter measurements"). Its world
# model (but its learned state reader), critic, labels and policy equal fidelity's; only these
# figures are coarser:
#   - simulate.detection_pairs 200 (fidelity 500): only the world model's metrics read them
#     (world_model.eval.detection_pairs, 50 here, 100 in fidelity) and stage=detect, which is not
#     part of `pipeline run`;
#   - world_model.eval.coverage_samples 32 (64): the spread metrics' samples per window;
#   - steering.fail_prob_samples 16 (64): the demos' imagined failure probability in
#     label/metrics.json, coarser (MAE 0.103 against 0.078 from 64); steer 2 min 45 s against
#     4 min 10 s (docs/results.md).
# It also skips the learned state reader (a diagnostic; every other weight stays fidelity's).
# The whole DAG took 16 min 31 s on an idle 2-core CPU (world model + critic 10 min 49 s) on
# 2026-12-23, and up to twice as long at a slow hour (docs/results.md, "The new default within
# the budget"). (A lighter training, tried on 2026-12-22, broke the world model.)
defaults:
  - fidelity
  - _self_
profile_name: default
simulate:
  detection_pairs: 200
world_model:
  train:
    # the learned state reader only feeds learned_reader_error_real_frames (the metrics read frames
    # with the fitted renderer): skipped, its batches still drawn, so every other weight is fidelity's
    reader: false
  eval:
    coverage_samples: 32
    # the failure-probability metrics (fail_prob_*) on 50 detection pairs (fidelity 100): about 40 s less
    detection_pairs: 50
steering:
  fail_prob_samples: 16
