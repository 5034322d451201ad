# @package _global_
# The paper's policy-improvement experiment (Sec. 6.2) on the embedded task, a hydra sweep:
#
#   pipeline run experiment=policy_improvement run_dir=R
#
# The base run R trains the world model and the critic and steers every demo once; each
# row below then labels the demos its way and fine-tunes + evaluates the same policy for
# every value of experiment.seeds (policy.seed), in R/experiments/policy_improvement/<row>/seed<S>.
# Every row is evaluated on the same episodes (evaluate.seed). Command-line overrides apply
# to every row before the row's own, e.g. the ablations
#   weighting.threshold=2.0   weighting.risky_weight=0.3
#   weighting.loss=false (sampling only)   weighting.sampling=false (loss only)
# and `stage=report` afterwards writes R/report/ (the sweep also ends with it). The weighting
# ablations are rows of this experiment too (`experiment=weighting_ablation` runs them; it
# reuses the rows already run here).
experiment:
  name: policy_improvement
  seeds: [0, 1, 2]
  rows: [nominal, robust, best_of_n, oracle, filtering]
  methods:
    # the paper's Nominal: every demo weight 1
    nominal: [weighting=uniform, weighting.robust_weight=1.0, weighting.risky_weight=1.0]
    # the paper's Robust: StressDream labels, risky 0.1 in loss and sampling
    robust: [weighting=robust]
    # labels from the worst of N unsteered imaginations (as many generations as StressDream's)
    best_of_n: [weighting=robust, steering.method=best_of_n]
    # labels from the simulator's ground-truth failure probability (> weighting.oracle_p_fail): the ceiling
    oracle: [weighting=robust, weighting.labels=oracle]
    # StressDream labels, risky demos dropped (weight 0)
    filtering: [weighting=robust, weighting.risky_weight=0.0]
    # the weighting ablations (experiment=weighting_ablation): StressDream labels, one change each
    risky_w03: [weighting=robust, weighting.risky_weight=0.3]
    # every weight 1 in a weighted loss and a weighted sampler: Nominal's math, so it measures the seed noise
    risky_w1: [weighting=robust, weighting.risky_weight=1.0]
    loss_only: [weighting=robust, weighting.sampling=false]
    sampling_only: [weighting=robust, weighting.loss=false]
    # risky when the steered score > -0.5 (the margin critic: margin below +0.025 m^2, near misses count)
    threshold_low: [weighting=robust, weighting.threshold=-0.5]
    # risky when the steered score > +0.5 (margin below -0.025 m^2: only imaginations deep in the disc)
    threshold_high: [weighting=robust, weighting.threshold=0.5]
