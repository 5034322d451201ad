"""``stage=report``: ``report.md``, a static ``report.html`` with its images, ``labels.html`` and
``summary.json``, every number read from the run directory's files (:mod:`pipeline.report`).
"""

from __future__ import annotations


def run(cfg, ctx) -> dict:
    from pipeline.report.render import write_report

    summary = write_report(cfg, ctx.run_dir.path, ctx.out)
    return {"rows": summary["rows"], "comparison": summary["comparison"]}
