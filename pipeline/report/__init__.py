"""``stage=report``: ``report.md``, a static ``report.html`` with its images, and ``summary.json``.

Everything is computed from the run directory's files (rerunning gives the same numbers):

- the success table (pooled over seeds, with the Wilson interval of the pooled rate, and
  per seed) of ``experiment=policy_improvement`` (``experiments/policy_improvement/<row>/seed<S>/
  evaluate/metrics.json``), or of the run's own ``evaluate`` stage;
- the labels of each row (``label/metrics.json``: risky demos, AUROC against the ground truth);
- the detection TPR/TNR and typicality tables of ``detect`` when it ran;
- plots: success with intervals, TPR/TNR, critic score per steering iteration, weights;
- strips of recorded | nominal | steered imaginations of the riskiest and the most robust
  demos (frames of ``steer/videos``);
- ``labels.html``: one row per demo, sortable and filterable (:mod:`pipeline.report.labels`).

``summary.json``: ``{"experiment", "rows" (the table's order), "methods": {row: {"success_rate", "ci_low", "ci_high", "n",
"seeds", "successes", "per_seed", "failure_modes"}}, "comparison", "detection", "labels"}``.

Modules: :mod:`.collect` (the rows), :mod:`.plots`, :mod:`.render` (the document and
:func:`~pipeline.report.render.write_report`), :mod:`.labels` (``labels.html``).
"""
