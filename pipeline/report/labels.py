"""``report/labels.html``: one row per demo, to review the labels (written by ``stage=report``).

Each row: the recorded / nominal / steered strip (``report/labels/ep_XXXXXX.png``, frames of
``steer/videos``), nominal and steered critic score, the critic score per steering iteration
(an inline SVG sparkline of ``steer/episodes.parquet``'s ``scores``), the label, where it
came from (``source``: steered / oracle / override) and the weight. With the simulator's
ground truth (when the label stage compared with it: ``label/metrics.json`` names
``ground_truth_column``) also the ground-truth failure probability and whether the label
agrees with it, marked *evaluation only* (no label or weight is computed from it).

The page is self-contained (inline CSS and JS, no network): click a column header to sort,
tick *risky only* / *disagreements only* to filter. Its state lives in the URL hash,
``#sort=steered_score`` (``-steered_score``: descending) ``&risky=1&disagree=1``, which the
page applies on load, so a link or a headless browser can ask for a sorted, filtered view.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path

PAGE = "labels.html"
STRIPS = "labels"


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def stage_complete(stage_dir: Path) -> bool:
    m = read_json(Path(stage_dir) / "manifest.json")
    return bool(m) and m.get("status") == "complete"


def video_strip(video: Path, path: Path, columns: int = 8, size: int | None = None) -> bool:
    """PNG of ``columns`` frames of a steer video (recorded | nominal | steered side by side),
    rearranged as three rows (recorded, nominal, steered) over time; ``size``: each frame
    resized to ``size`` x ``size`` pixels (None: as in the video)."""
    import av
    import numpy as np
    from PIL import Image

    try:
        with av.open(str(video)) as f:
            frames = [fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)]
    except (OSError, av.error.FFmpegError):
        return False
    if not frames:
        return False
    H, W = frames[0].shape[:2]
    panel = H  # square panels
    gap = max(0, (W - 3 * panel) // 2)
    idx = np.linspace(0, len(frames) - 1, min(columns, len(frames))).round().astype(int)

    def cell(a):
        if size is not None and a.shape[0] != size:
            a = np.asarray(Image.fromarray(a).resize((size, size), Image.BILINEAR))
        return np.pad(a, ((2, 2), (2, 2), (0, 0)), constant_values=255)

    rows = []
    for k in range(3):
        x0 = k * (panel + gap)
        rows.append(np.concatenate([cell(frames[i][:, x0:x0 + panel]) for i in idx], 1))
    Image.fromarray(np.concatenate(rows, 0)).save(path)
    return True


def label_dir_for(run_dir: Path, rows: dict) -> Path | None:
    """The labels the report shows: those of the robust row (else the first row with labels),
    as for the weight histogram; without rows, the run's own complete ``label`` stage."""
    for m in ("robust", *rows):
        d = rows.get(m, {}).get("label_dir")
        if d and (run_dir / d / "labels.parquet").exists():
            return run_dir / d
    d = run_dir / "label"
    return d if stage_complete(d) and (d / "labels.parquet").exists() else None


def steer_dir_for(run_dir: Path, label_dir: Path) -> Path | None:
    """The steer stage the labels were made from (the label manifest's input run id), looked for
    beside the label folder and in the run directory; else the run's own complete steer."""
    want = ((read_json(label_dir / "manifest.json") or {}).get("inputs") or {}).get("stage:steer")
    cands = [label_dir.parent / "steer", run_dir / "steer"]
    for c in cands:
        if want and (read_json(c / "manifest.json") or {}).get("run_id") == want:
            return c
    for c in cands:
        if stage_complete(c) and (c / "episodes.parquet").exists():
            return c
    return None


def sparkline(scores, threshold: float | None = None, width: int = 140, height: int = 34) -> str:
    """Inline SVG of a score curve (one point per steering iteration); the threshold dashed."""
    vals = [float(v) for v in scores if v is not None and math.isfinite(float(v))]
    if not vals:
        return "<span class='na'>n/a</span>"
    lo, hi = min(vals), max(vals)
    if threshold is not None and math.isfinite(threshold):
        # show the threshold when it is near the curve (within its own span)
        span = max(hi - lo, 1e-9)
        show_t = lo - span <= threshold <= hi + span
        if show_t:
            lo, hi = min(lo, threshold), max(hi, threshold)
    else:
        show_t = False
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    pad = 3
    n = len(vals)

    def xy(i, v):
        x = pad + (width - 2 * pad) * (i / (n - 1) if n > 1 else 0.5)
        y = pad + (height - 2 * pad) * (1 - (v - lo) / (hi - lo))
        return x, y

    pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in (xy(i, v) for i, v in enumerate(vals)))
    lx, ly = xy(n - 1, vals[-1])
    title = html.escape(f"{n} iterations: first {vals[0]:.3f}, last {vals[-1]:.3f}, min {min(vals):.3f}, "
                        f"max {max(vals):.3f}")
    parts = [f"<svg class='spark' width='{width}' height='{height}' viewBox='0 0 {width} {height}' "
             f"role='img' aria-label='{title}'><title>{title}</title>"]
    if show_t:
        _, ty = xy(0, threshold)
        parts.append(f"<line x1='0' x2='{width}' y1='{ty:.1f}' y2='{ty:.1f}' stroke='#999' stroke-dasharray='3,2' "
                     "stroke-width='1'/>")
    parts.append(f"<polyline fill='none' stroke='#c44e52' stroke-width='1.5' points='{pts}'/>")
    parts.append(f"<circle cx='{lx:.1f}' cy='{ly:.1f}' r='2' fill='#c44e52'/></svg>")
    return "".join(parts)


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _rise(scores) -> float | str:
    """How far steering moved the score (last iteration minus first): the sparkline's sort value."""
    vals = [v for v in (_num(x) for x in scores) if v is not None]
    return vals[-1] - vals[0] if vals else ""


def _cell(text: str, sort=None, cls: str = "", raw: bool = False) -> str:
    """A ``<td>``; ``sort``: the value the JS sorts by (numbers compare as numbers)."""
    attrs = ""
    if sort is not None:
        attrs += f" data-v='{html.escape(str(sort), quote=True)}'"
    if cls:
        attrs += f" class='{cls}'"
    return f"<td{attrs}>{text if raw else html.escape(str(text))}</td>"


def write_labels_page(run_dir: Path, rows: dict, out: Path) -> Path | None:
    """Write ``out/labels.html`` and its strips ``out/labels/ep_XXXXXX.png``; None when the run
    has no labels yet."""
    import pandas as pd

    run_dir, out = Path(run_dir), Path(out)
    label_dir = label_dir_for(run_dir, rows)
    if label_dir is None:
        return None
    labels = pd.read_parquet(label_dir / "labels.parquet").sort_values("episode_index").reset_index(drop=True)
    metrics = read_json(label_dir / "metrics.json") or {}
    summary = read_json(label_dir / "summary.json") or {}
    threshold = _num(summary.get("threshold", metrics.get("threshold")))
    steer_dir = steer_dir_for(run_dir, label_dir)
    steer = None
    if steer_dir is not None:
        steer = pd.read_parquet(steer_dir / "episodes.parquet").set_index("episode_index")
    gt_col = metrics.get("ground_truth_column")
    gt = None
    gt_path = run_dir / "simulate" / "ground_truth" / "demos.parquet"
    if gt_col and gt_path.exists():
        g = pd.read_parquet(gt_path)
        if gt_col in g.columns:
            gt = g.set_index("episode_index")[gt_col]
    p_cut = _num(metrics.get("oracle_p_fail"))
    strips = out / STRIPS
    strips.mkdir(parents=True, exist_ok=True)

    body, n_risky, n_disagree = [], 0, 0
    for r in labels.itertuples(index=False):
        e = int(r.episode_index)
        risky = bool(r.risky)
        n_risky += risky
        srow = steer.loc[e] if steer is not None and e in steer.index else None
        strip = "<span class='na'>no video</span>"
        video = None if srow is None else srow.get("video")
        if isinstance(video, str) and video:
            name = f"ep_{e:06d}.png"
            if video_strip(steer_dir / video, strips / name, columns=8, size=32):
                src = html.escape(f"{STRIPS}/{name}", quote=True)
                href = html.escape(os.path.relpath(steer_dir / video, out), quote=True)
                strip = f"<a href='{href}'><img src='{src}' alt='episode {e}: recorded, nominal, steered'></a>"
        scores = [] if srow is None or srow.get("scores") is None else list(srow["scores"])
        nominal, steered, weight = _num(r.nominal_score), _num(r.steered_score), _num(r.weight)
        source = str(getattr(r, "source", None) or ("oracle" if getattr(r, "method", "") == "oracle" else "steered"))
        cells = [
            _cell(e, e),
            _cell(strip, raw=True, cls="strip"),
            _cell("n/a" if nominal is None else f"{nominal:.3f}", nominal if nominal is not None else ""),
            _cell("n/a" if steered is None else f"{steered:.3f}", steered if steered is not None else ""),
            _cell(sparkline(scores, threshold), _rise(scores), raw=True),
            _cell("risky" if risky else "robust", int(risky), cls="risky" if risky else "robust"),
            _cell(source, source, cls="override" if source == "override" else ""),
            _cell("n/a" if weight is None else f"{weight:g}", weight if weight is not None else ""),
        ]
        disagree = False
        if gt is not None:
            p = _num(gt.get(e))
            truth = None if p is None or p_cut is None else p > p_cut
            disagree = truth is not None and truth != risky
            n_disagree += disagree
            cells.append(_cell("n/a" if p is None else f"{p:.3f}", p if p is not None else "", cls="gt"))
            cells.append(_cell("n/a" if truth is None else ("no" if disagree else "yes"),
                               "" if truth is None else int(not disagree), cls="gt disagree" if disagree else "gt"))
        task = html.escape(str(getattr(r, "task", "")), quote=True)
        body.append(f"<tr id='ep-{e}' data-episode='{e}' data-risky='{int(risky)}' data-disagree='{int(disagree)}' "
                    f"title='{task}'>" + "".join(cells) + "</tr>")

    header = [("episode", "episode", "num"), ("recorded / nominal / steered", None, None),
              ("nominal score", "nominal_score", "num"), ("steered score", "steered_score", "num"),
              ("critic score per steering iteration (sorts by last - first)", "rise", "num"), ("label", "label", "num"),
              ("source", "source", "text"), ("weight", "weight", "num")]
    if gt is not None:
        header += [(f"{gt_col} (ground truth, evaluation only)", "p_gt", "num"),
                   ("label agrees with ground truth (evaluation only)", "agrees", "num")]
    ths = []
    for text, key, kind in header:
        cls = " class='gt'" if key in ("p_gt", "agrees") else ""
        if key is None:
            ths.append(f"<th{cls}>{html.escape(text)}</th>")
        else:
            ths.append(f"<th{cls} data-key='{key}' data-type='{kind}' tabindex='0'>{html.escape(text)}"
                       "<span class='arrow'></span></th>")

    e = html.escape
    n = len(labels)
    where = os.path.relpath(label_dir, run_dir)
    intro = (f"{n} demos, {n_risky} risky; labels of {where}/labels.parquet"
             + (f", steering of {os.path.relpath(steer_dir, run_dir)}/episodes.parquet" if steer_dir else "")
             + (f"; threshold {threshold:g} (steered score above it: risky)" if threshold is not None else "") + ".")
    gt_note = ""
    if gt is not None:
        gt_note = (f"<p class='gt-note'><b>Evaluation only:</b> the shaded columns hold the simulator's Monte Carlo "
                   f"failure probability ({e(gt_col)}) and whether the label agrees with "
                   f"'{e(gt_col)} &gt; {p_cut:g}'; no label or weight is computed from them. "
                   f"{n_disagree} of {n} labels disagree.</p>")
    filters = ("<label><input type='checkbox' id='f-risky'> risky only</label>"
               + (" <label><input type='checkbox' id='f-disagree'> disagreements with the ground truth only</label>"
                  if gt is not None else ""))
    page = f"""<!doctype html>
<html><head><meta charset='utf-8'><title>{e(f"Labels: {run_dir.name}")}</title>
<style>{_CSS}</style></head><body>
<h1>{e(f"Labels of every demo: {run_dir.name}")}</h1>
<p>{e(intro)} Rows of each strip: recorded, nominal imagination, steered imagination (click it for the video).
Sparklines: the critic score per steering iteration (dashed: the threshold). Click a column header to sort.</p>
{gt_note}
<p class='filters'>{filters} <span id='shown'></span></p>
<table id='labels'><thead><tr>{''.join(ths)}</tr></thead>
<tbody>
{chr(10).join(body)}
</tbody></table>
<script>{_JS}</script>
</body></html>
"""
    path = out / PAGE
    path.write_text(page)
    return path


_CSS = ("body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right;vertical-align:middle}"
        "th{background:#f3f3f3;cursor:pointer;user-select:none}th:focus{outline:2px solid #4c72b0}"
        "td.strip{padding:1px}td.strip img{display:block}td.risky{color:#b00;font-weight:bold}"
        "td.override{font-style:italic}.gt{background:#fff6dc}th.gt{background:#f5e6b8}"
        "td.disagree{color:#b00;font-weight:bold}.gt-note{background:#fff6dc;padding:.5em;border:1px solid #e5d39a}"
        ".na{color:#999}.arrow{color:#4c72b0;margin-left:.3em}.filters label{margin-right:1em}")

# Sorting and filtering; the state is the URL hash (#sort=KEY or -KEY, &risky=1, &disagree=1).
_JS = r"""
(function () {
  var table = document.getElementById('labels');
  var tbody = table.tBodies[0];
  var heads = Array.prototype.slice.call(table.tHead.rows[0].cells);
  var boxes = {risky: document.getElementById('f-risky'), disagree: document.getElementById('f-disagree')};
  function state() {
    var s = {sort: null, desc: false, risky: false, disagree: false};
    location.hash.replace(/^#/, '').split('&').forEach(function (kv) {
      var p = kv.split('='), k = decodeURIComponent(p[0] || ''), v = decodeURIComponent(p[1] || '');
      if (k === 'sort' && v) { s.desc = v.charAt(0) === '-'; s.sort = v.replace(/^-/, ''); }
      if (k === 'risky' || k === 'disagree') { s[k] = v === '1' || v === 'true'; }
    });
    return s;
  }
  function write(s) {
    var parts = [];
    if (s.sort) { parts.push('sort=' + (s.desc ? '-' : '') + s.sort); }
    if (s.risky) { parts.push('risky=1'); }
    if (s.disagree) { parts.push('disagree=1'); }
    history.replaceState(null, '', parts.length ? '#' + parts.join('&') : location.pathname + location.search);
    apply(s);
  }
  function value(row, col, kind) {
    var c = row.cells[col], v = c.getAttribute('data-v');
    if (v === null) { v = c.textContent; }
    if (kind === 'num') { var f = parseFloat(v); return isNaN(f) ? null : f; }
    return v;
  }
  function apply(s) {
    var col = -1, kind = 'num';
    heads.forEach(function (h, i) {
      var a = h.querySelector('.arrow');
      if (a) { a.textContent = ''; }
      if (s.sort && h.getAttribute('data-key') === s.sort) { col = i; kind = h.getAttribute('data-type'); }
    });
    var rows = Array.prototype.slice.call(tbody.rows);
    if (col >= 0) {
      heads[col].querySelector('.arrow').textContent = s.desc ? '\u25bc' : '\u25b2';
      rows.sort(function (a, b) {
        var x = value(a, col, kind), y = value(b, col, kind), r;
        if (x === null || y === null) { r = (x === null) - (y === null); return r; }  // n/a last
        r = x < y ? -1 : x > y ? 1 : 0;
        if (s.desc) { r = -r; }
        return r || (+a.getAttribute('data-episode') - +b.getAttribute('data-episode'));
      });
      rows.forEach(function (r) { tbody.appendChild(r); });
    }
    var shown = 0;
    rows.forEach(function (r) {
      var hide = (s.risky && r.getAttribute('data-risky') !== '1') ||
                 (s.disagree && r.getAttribute('data-disagree') !== '1');
      r.style.display = hide ? 'none' : '';
      if (hide) { r.setAttribute('data-hidden', '1'); } else { r.removeAttribute('data-hidden'); shown++; }
    });
    if (boxes.risky) { boxes.risky.checked = s.risky; }
    if (boxes.disagree) { boxes.disagree.checked = s.disagree; }
    document.getElementById('shown').textContent = shown + ' of ' + rows.length + ' demos shown';
    table.setAttribute('data-sorted', s.sort ? (s.desc ? '-' : '') + s.sort : '');
  }
  heads.forEach(function (h) {
    var key = h.getAttribute('data-key');
    if (!key) { return; }
    function click() {
      var s = state();
      s.desc = s.sort === key ? !s.desc : false;
      s.sort = key;
      write(s);
    }
    h.addEventListener('click', click);
    h.addEventListener('keydown', function (ev) { if (ev.key === 'Enter' || ev.key === ' ') { ev.preventDefault(); click(); } });
  });
  Object.keys(boxes).forEach(function (k) {
    if (!boxes[k]) { return; }
    boxes[k].addEventListener('change', function () { var s = state(); s[k] = boxes[k].checked; write(s); });
  });
  window.addEventListener('hashchange', function () { apply(state()); });
  apply(state());
})();
"""
