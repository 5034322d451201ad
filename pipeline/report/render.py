"""The report as one document rendered to Markdown and to HTML (:class:`Doc`), and
:func:`write_report`, what ``stage=report`` writes."""

from __future__ import annotations

import html
from pathlib import Path

from pipeline.report.collect import ROW_ORDER, collect_designs, collect_rows, compare, endpoint_gaps
from pipeline.report.labels import read_json, stage_complete, video_strip, write_labels_page
from pipeline.report.plots import plot_designs, plot_detection, plot_scores, plot_success, plot_weights


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


class Doc:
    """A report as blocks, rendered to markdown and to HTML from the same content."""

    def __init__(self, title: str):
        self.title, self.blocks = title, []

    def h(self, text: str):
        self.blocks.append(("h", text))

    def p(self, text: str):
        self.blocks.append(("p", text))

    def table(self, header: list[str], rows: list[list]):
        self.blocks.append(("table", (header, [[_fmt(c) for c in r] for r in rows])))

    def img(self, src: str, alt: str):
        self.blocks.append(("img", (src, alt)))

    def link(self, href: str, text: str):
        self.blocks.append(("link", (href, text)))

    def markdown(self) -> str:
        out = [f"# {self.title}", ""]
        for kind, v in self.blocks:
            if kind == "h":
                out += [f"## {v}", ""]
            elif kind == "p":
                out += [v, ""]
            elif kind == "table":
                header, rows = v
                out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
                out += ["| " + " | ".join(r) + " |" for r in rows] + [""]
            elif kind == "img":
                out += [f"![{v[1]}]({v[0]})", ""]
            elif kind == "link":
                out += [f"- [{v[1]}]({v[0]})"]
        return "\n".join(out) + "\n"

    def html(self) -> str:
        e = html.escape
        out = ["<!doctype html><html><head><meta charset='utf-8'>", f"<title>{e(self.title)}</title>",
               ("<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
                "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
                "text-align:right}th{background:#f3f3f3}img{max-width:100%;margin:0.5em 0}</style></head><body>"),
               f"<h1>{e(self.title)}</h1>"]
        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h2>{e(v)}</h2>")
            elif kind == "p":
                out.append(f"<p>{e(v)}</p>")
            elif kind == "table":
                header, rows = v
                out.append("<table><tr>" + "".join(f"<th>{e(c)}</th>" for c in header) + "</tr>")
                out += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in rows]
                out.append("</table>")
            elif kind == "img":
                out.append(f"<img src='{e(v[0])}' alt='{e(v[1])}'>")
            elif kind == "link":
                out.append(f"<p><a href='{e(v[0])}'>{e(v[1])}</a></p>")
        return "\n".join(out + ["</body></html>"]) + "\n"


def ablation_rows(rows: dict, methods: dict) -> dict:
    """Every row with its overrides and its success minus robust's, when the rows include one
    beyond the policy-improvement experiment's own (``ROW_ORDER``), e.g. the weighting
    ablations; else empty."""
    if "robust" not in rows or all(m in ROW_ORDER for m in rows):
        return {}
    base = rows["robust"]["success_rate"]
    out = {}
    for m, r in rows.items():
        ls = r["label_summary"] or {}
        out[m] = {"overrides": " ".join(methods.get(m, [])) or "n/a", "success_rate": r["success_rate"],
                  "ci_low": r["ci_low"], "ci_high": r["ci_high"], "minus_robust": r["success_rate"] - base,
                  "risky": ls.get("risky"), "risky_weight": ls.get("risky_weight"),
                  "uniform": ls.get("risky_weight") == ls.get("robust_weight")}
    return out


def write_report(cfg, R: Path, out: Path) -> dict:
    """Write ``report.md``, ``report.html`` (with its images), ``labels.html`` and
    ``summary.json`` of the run directory ``R`` into ``out``; the summary."""
    import os

    import pandas as pd

    from pipeline.rundir import atomic_write_json

    exp = cfg.experiment.name or "run"
    order = list(cfg.experiment.rows or cfg.experiment.methods) or list(ROW_ORDER)
    rows = collect_rows(R, order + [m for m in ROW_ORDER if m not in order], cfg.evaluate.confidence)
    doc = Doc(f"StressDream pipeline report: {exp} ({R.name})")
    doc.p(f"Run directory {R}. Every number below is read from the run's files by `pipeline run stage=report "
          f"run_dir={R}`; rerunning it gives the same report.")
    summary: dict = {"experiment": exp, "rows": list(rows), "methods": {}, "comparison": None, "detection": None,
                     "labels": {}, "failed": {}}
    from pipeline.experiments import EXPERIMENTS, experiment_dir

    kind = EXPERIMENTS.get(exp).meta if exp in EXPERIMENTS else {}
    jobs = read_json(experiment_dir(R, exp) / "jobs.json") if kind.get("jobs") else None
    for v in (jobs or {}).values():
        if v.get("status") == "failed":
            summary["failed"].setdefault(v["row"], v["error"])

    if rows:
        doc.h("Closed-loop success (true stochastic dynamics)")
        ev = cfg.evaluate
        doc.p(f"Success = reaching the goal without entering the disc or leaving the bounds. Rates pooled over the "
              f"seeds of each row ({ev.confidence:.0%} Wilson interval of the pooled rate); every row is evaluated on "
              f"the same episodes (evaluate.seed).")
        table = []
        for m, r in rows.items():
            lab = r["labels"] or {}
            ls = r["label_summary"] or {}
            uniform = ls.get("risky_weight") == ls.get("robust_weight")
            table.append([m, r["success_rate"], f"{r['ci_low']:.3f}-{r['ci_high']:.3f}", r["n"],
                          ", ".join(f"{s}: {v:.3f}" for s, v in r["per_seed"].items()),
                          ", ".join(f"{k} {v}" for k, v in r["failure_modes"].items()),
                          "uniform weights" if uniform else f"{ls.get('risky', 'n/a')}/{ls.get('episodes', 'n/a')}"
                          + f" at {ls.get('risky_weight', 'n/a')}",
                          None if uniform else lab.get("label_accuracy")])
            summary["methods"][m] = {k: r[k] for k in ("success_rate", "ci_low", "ci_high", "n", "successes", "seeds",
                                                       "per_seed", "failure_modes")}
            oracle = (ls.get("method") == "oracle")
            if uniform:
                continue
            summary["labels"][m] = {"risky": ls.get("risky"), "episodes": ls.get("episodes"),
                                    "method": ls.get("method"), "label_accuracy": lab.get("label_accuracy"),
                                    "auroc": None if oracle else lab.get("auroc"),
                                    "risky_gt_fail_mean": lab.get("risky_gt_fail_mean"),
                                    "robust_gt_fail_mean": lab.get("robust_gt_fail_mean")}
        doc.table(["row", "success", "95% CI", "n", "per seed", "failures", "risky demos (weight)", "label accuracy"], table)

        c = compare(rows)
        summary["comparison"] = c
        if c:
            doc.p(f"Robust - Nominal: {100 * c['difference']:+.1f} points; the intervals "
                  f"{'overlap' if c['intervals_overlap'] else 'do not overlap'}.")
        plot_success(rows, out / "success.png")
        doc.img("success.png", "success rate per row with 95% intervals")
        ablations = ablation_rows(rows, cfg.experiment.methods or {})
        if ablations:
            summary["ablations"] = ablations
            doc.h("Weighting ablations")
            doc.p("Each row's overrides (`experiment.methods`, applied after the command line's) and its success "
                  "minus robust's, pooled over the seeds; `pipeline run experiment=weighting_ablation` runs them.")
            doc.table(["row", "overrides", "success", "95% CI", "minus robust (points)", "risky demos (weight)"],
                      [[m, a["overrides"], a["success_rate"], f"{a['ci_low']:.3f}-{a['ci_high']:.3f}",
                        f"{100 * a['minus_robust']:+.1f}",
                        "uniform weights" if a["uniform"] else f"{a['risky']} at {a['risky_weight']}"]
                       for m, a in ablations.items()])
        lab_rows = [[m, s["method"], s["risky"], s["episodes"], s["risky_gt_fail_mean"], s["robust_gt_fail_mean"],
                     s["label_accuracy"], s["auroc"]]
                    for m, s in summary["labels"].items() if s["episodes"] is not None]
        if lab_rows:
            doc.h("Labels against the ground truth")
            doc.p("Mean Monte Carlo failure probability (from the simulator's sidecar) of the demos each row labels "
                  "risky and robust; label accuracy and the AUROC of the steered score against the ground-truth "
                  "label 'failure probability > weighting.oracle_p_fail' (the oracle row's labels are that label).")
            doc.table(["row", "labels from", "risky", "demos", "risky: mean p_fail", "robust: mean p_fail",
                       "label accuracy", "steered-score AUROC"], lab_rows)
        weighted = next((m for m in ("robust", *rows) if m in rows and rows[m]["label_dir"]), None)
        if weighted and (R / rows[weighted]["label_dir"] / "labels.parquet").exists():
            labels = pd.read_parquet(R / rows[weighted]["label_dir"] / "labels.parquet")
            plot_weights(labels, out / "weights.png", f"labels of row '{weighted}'")
            doc.img("weights.png", "weight and steered-score histograms")
    elif not kind.get("designs"):
        doc.p("No evaluated policy in this run directory yet (run `pipeline run experiment=policy_improvement` "
              "or `pipeline run stage=evaluate`).")
    designs = collect_designs(R, cfg.experiment.designs or {}, order, cfg.evaluate.confidence) \
        if kind.get("designs") else {}
    if designs:
        from pipeline.sim.demonstrator import risky_line_band

        def labelled(r: dict) -> dict:  # the row's labels (none for the uniform nominal row)
            ls, lab = r["label_summary"] or {}, r["labels"] or {}
            if ls.get("risky_weight") == ls.get("robust_weight"):
                return {"risky": None, "label_accuracy": None}
            return {"risky": ls.get("risky"), "label_accuracy": lab.get("label_accuracy")}

        summary["designs"] = {d: {**{k: v for k, v in x.items() if k != "rows"},
                                  "rows": {m: {**{k: r[k] for k in ("success_rate", "ci_low", "ci_high", "n", "seeds")},
                                               **labelled(r)} for m, r in x["rows"].items()}}
                              for d, x in designs.items()}
        doc.h("Demo design")
        doc.p("Each design's demos (`experiment.designs`) on the base run's world model and critic; success pooled "
              "over the seeds (95% Wilson interval); how far below the disc the risky expert's line runs "
              "(`simulate.risky_clearance`); the demos' mean ground-truth p_collision by kind; the demos "
              "each row labels risky and the labels' accuracy against the ground truth.")
        doc.table(["design", "demos", "risky share", "risky line below the disc (m)", "p_collision robust / risky",
                   "row", "success", "95% CI", "n", "risky labels", "label accuracy"],
                  [[d, x["demos"], f"{x['risky_share']:.2f}",
                    "{:.3f}-{:.3f}".format(*risky_line_band(x["risky_clearance"])),
                    " / ".join(f"{x['p_collision_by_kind'][k]:.3f}" if k in x["p_collision_by_kind"] else "n/a"
                               for k in ("robust", "risky")),  # n/a: a design of one expert's demos
                    m, r["success_rate"], f"{r['ci_low']:.3f}-{r['ci_high']:.3f}", r["n"], r["risky"], r["label_accuracy"]]
                   for d, x in summary["designs"].items() for m, r in x["rows"].items()])
        summary["design_endpoints"] = endpoint_gaps(summary["designs"])
        for e in summary["design_endpoints"]:
            near, far = risky_line_band(e["risky_clearance"])
            doc.p(f"The mix's endpoints at {e['demos']} demos (risky line {near:.3f}-{far:.3f} m below the disc): "
                  f"Nominal from the robust expert's demos only {e['robust_only']:.3f}, from the risky expert's only "
                  f"{e['risky_only']:.3f}: a gap of {100 * e['gap']:.1f} points, about the most room (oracle minus "
                  "nominal) a weighting of a mix of the two can have.")
        plot_designs(designs, out / "designs.png")
        doc.img("designs.png", "success of each row against the risky share of the demos")

    for m, err in summary["failed"].items():
        doc.p(f"Row '{m}' did not run: {err}")

    det = read_json(R / "detect" / "metrics.json") if stage_complete(R / "detect") else None
    if det:
        methods = det["methods"]
        doc.h("Failure detection (detection_eval pairs)")
        doc.p(f"{det.get('pairs', 'n/a')} pairs, {det.get('positives', 'n/a')} positives (ground-truth failure). "
              "A pair is predicted to fail when its steered imagination's critic score exceeds the threshold.")
        reach = det.get("reachable")
        if reach:  # the paper's label beside the Monte Carlo one
            doc.p(f"Reachable (the paper's label): some flip sequence enters the disc; "
                  f"{reach['monte_carlo_negatives_reachable']} pairs no Monte Carlo rollout failed can "
                  f"({reach['positives']} reachable positives).")
        doc.table(["method", "TPR", "TNR", *(["TPR, reachable", "TNR, reachable"] if reach else []), "predicted failures"],
                  [[m, v["tpr"], v["tnr"], *([v.get("reachable_tpr"), v.get("reachable_tnr")] if reach else []),
                    v.get("predicted_failures")] for m, v in methods.items()])
        plot_detection(methods, out / "detection.png")
        doc.img("detection.png", "TPR and TNR per method")
        doc.h("Typicality of the steered noise")
        doc.p("norm_logprob: log-density of ||eps|| under the chi distribution of N(0, I) (higher is more typical); "
              "isotropy / spectral: |C_iso| and |C_spec| (lower is more typical); ood: the latent OOD score.")
        doc.table(["method", "norm_logprob", "isotropy", "spectral", "ood"],
                  [[m, v.get("norm_logprob"), v.get("isotropy"), v.get("spectral"), v.get("ood")]
                   for m, v in methods.items()])
        keys = ("tpr", "tnr", *(("reachable_tpr", "reachable_tnr") if reach else ()), "norm_logprob", "isotropy",
                "spectral", "ood")
        summary["detection"] = {m: {k: v.get(k) for k in keys} for m, v in methods.items()}

    steer_dir = R / "steer"
    if stage_complete(steer_dir) and (steer_dir / "episodes.parquet").exists():
        steer = pd.read_parquet(steer_dir / "episodes.parquet")
        doc.h("Steering")
        s = read_json(steer_dir / "summary.json") or {}
        doc.p(f"{len(steer)} demos steered with {s.get('method', 'n/a')} ({s.get('preset', 'n/a')}): imagined failure "
              f"fraction nominal {_fmt(s.get('nominal_fail_fraction'))} -> steered "
              f"{_fmt(s.get('steered_fail_fraction'))}.")
        plot_scores(steer, out / "scores.png")
        doc.img("scores.png", "critic score per steering iteration")
        if not det:
            doc.table(["norm_logprob", "isotropy", "spectral"],
                      [[float(steer["norm_logprob"].mean()), float(steer["isotropy"].mean()),
                        float(steer["spectral"].mean())]])
        with_video = steer[steer["video"].notna()].sort_values(["best_score", "episode_index"])
        picks = []
        if len(with_video):
            picks = [("riskiest", with_video.iloc[-1]), ("most robust", with_video.iloc[0])]
        for kind, row in picks:
            name = f"strip_{kind.replace(' ', '_')}.png"
            if video_strip(steer_dir / row["video"], out / name):
                doc.p(f"{kind} demo: episode {int(row['episode_index'])}, steered score {row['best_score']:.2f} "
                      f"(nominal {row['nominal_score']:.2f}); rows: recorded, nominal imagination, steered imagination.")
                doc.img(name, f"{kind} demo strip")
                doc.link(os.path.relpath(steer_dir / row["video"], out), f"video of episode {int(row['episode_index'])}")
    if write_labels_page(R, rows, out):  # every demo's label, sortable: pipeline/report/labels.py
        doc.h("Every demo")
        doc.link("labels.html", "labels.html: every demo's strips, scores, label and weight (sortable, filterable)")
    (out / "report.md").write_text(doc.markdown())
    (out / "report.html").write_text(doc.html())
    atomic_write_json(out / "summary.json", summary)
    print(f"[report] {R / 'report' / 'report.html'} ({len(rows)} rows" + (", detection" if det else "") + ")")
    return summary
