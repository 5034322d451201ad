# @package _global_
# The demo-design sweep: the policy-improvement rows at several designs of the demos, on one
# world model and critic (trained once in the base run: they do not read the demos).
#
#   pipeline run experiment=demo_design run_dir=R
#
# Per design (below), R/experiments/demo_design/<design>/ simulates, ingests and steers its
# demos, then runs every row and seed there as experiment=policy_improvement does. The report
# tables and plots each row's success against the risky share, per number of demos. A design
# sets only demo settings (simulate.demos_robust, demos_risky, robust_max_p_collision,
# screen_samples, risky_clearance). Command-line overrides apply to every design, e.g. the unscreened robust
# expert: simulate.robust_max_p_collision=null (profile=default screens at 0.02).
defaults:
  - policy_improvement
  - _self_
experiment:
  name: demo_design
  rows: [nominal, robust, best_of_n, oracle]
  designs:
    risky25_n40: [simulate.demos_robust=30, simulate.demos_risky=10]
    risky50_n40: [simulate.demos_robust=20, simulate.demos_risky=20]
    risky75_n40: [simulate.demos_robust=10, simulate.demos_risky=30]
    risky25_n120: [simulate.demos_robust=90, simulate.demos_risky=30]
    risky50_n120: [simulate.demos_robust=60, simulate.demos_risky=60]
    risky75_n120: [simulate.demos_robust=30, simulate.demos_risky=90]
    # the mix's endpoints, one expert's demos only: the gap between their Nominal rows is about the
    # most room that a weighting of a mix of the two can have
    risky0_n40: [simulate.demos_robust=40, simulate.demos_risky=0]
    risky100_n40: [simulate.demos_robust=0, simulate.demos_risky=40]
    # the risky expert's line nearer the disc (simulate.risky_clearance, default 0.05 m: the line
    # 5-10 cm below it): riskier near-misses at the share with the most room above
    risky50_n40_c025: [simulate.demos_robust=20, simulate.demos_risky=20, simulate.risky_clearance=0.025]
    risky50_n40_c0: [simulate.demos_robust=20, simulate.demos_risky=20, simulate.risky_clearance=0.0]
