"""The report's plots (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success(rows: dict, path: Path) -> None:
    plt = _plt()
    names = list(rows)
    fig, ax = plt.subplots(figsize=(1.3 * len(names) + 2, 3.4))
    rates = [rows[m]["success_rate"] for m in names]
    err = [[r - rows[m]["ci_low"] for m, r in zip(names, rates)], [rows[m]["ci_high"] - r for m, r in zip(names, rates)]]
    ax.bar(names, rates, yerr=err, capsize=5, color="#4c72b0")
    for i, m in enumerate(names):
        for s in rows[m]["per_seed"].values():
            ax.plot(i, s, "k.", ms=4)
    if len(names) > 5:
        ax.tick_params(axis="x", labelrotation=30)
    ax.set_ylim(0, 1)
    ax.set_ylabel("closed-loop success (95% CI; dots: seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def design_panels(designs: dict) -> list[tuple[str, tuple]]:
    """The panels of :func:`plot_designs`: ``("share", (demos, risky_clearance))`` for each number
    of demos and risky line run at several risky shares, then ``("line", (demos, risky_share))``
    for each number of demos and risky share run at several clearances; when no design shares
    either, one ``share`` panel per (demos, risky line)."""
    ds = list(designs.values())
    by_line = sorted({(d["demos"], d["risky_clearance"]) for d in ds})
    by_share = sorted({(d["demos"], d["risky_share"]) for d in ds})
    panels = [("share", k) for k in by_line
              if len({d["risky_share"] for d in ds if (d["demos"], d["risky_clearance"]) == k}) > 1]
    panels += [("line", k) for k in by_share
               if len({d["risky_clearance"] for d in ds if (d["demos"], d["risky_share"]) == k}) > 1]
    return panels or [("share", k) for k in by_line]


def plot_designs(designs: dict, path: Path) -> None:
    """Each row's success (95% intervals) against the demos' risky share, one panel per number of
    demos and risky line (``risky_clearance``); and against the risky line's clearance, one panel
    per number of demos and risky share that was run at several clearances."""
    from pipeline.sim.demonstrator import risky_line_band

    plt = _plt()
    ds = list(designs.values())
    one_line = len({d["risky_clearance"] for d in ds}) == 1
    panels = design_panels(designs)
    colour = {row: f"C{i}" for i, row in enumerate(dict.fromkeys(r for d in ds for r in d["rows"]))}
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False, sharey=True)
    for ax, (axis, (n, v)) in zip(axes[0], panels):
        if axis == "share":  # (x, design) pairs, sorted by x
            here = sorted(((d["risky_share"], d) for d in ds if (d["demos"], d["risky_clearance"]) == (n, v)),
                          key=lambda xd: xd[0])
            near, far = risky_line_band(v)
            ax.set_title(f"{n} demos" if one_line else f"{n} demos, risky line {100 * near:.1f}-{100 * far:.1f} cm below")
            ax.set_xlabel("risky share of the demos")
        else:
            here = sorted(((100 * d["risky_clearance"], d) for d in ds if (d["demos"], d["risky_share"]) == (n, v)),
                          key=lambda xd: xd[0])
            ax.set_title(f"{n} demos, {100 * v:.0f}% risky")
            ax.set_xlabel("risky line's clearance below the disc (cm, nearest)")
        for row in dict.fromkeys(r for _, d in here for r in d["rows"]):
            pts = [(x, d["rows"][row]) for x, d in here if row in d["rows"]]
            x = [a for a, _ in pts]
            y = [r["success_rate"] for _, r in pts]
            err = [[r["success_rate"] - r["ci_low"] for _, r in pts], [r["ci_high"] - r["success_rate"] for _, r in pts]]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=4, label=row, color=colour[row])
        ax.set_ylim(0, 1)
    axes[0][0].set_ylabel("closed-loop success (95% CI)")
    axes[0][-1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_detection(methods: dict, path: Path) -> None:
    import numpy as np

    plt = _plt()
    names = list(methods)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(1.0 * len(names) + 2, 3.6))
    ax.bar(x - 0.2, [methods[m]["tpr"] for m in names], 0.4, label="TPR")
    ax.bar(x + 0.2, [methods[m]["tnr"] for m in names], 0.4, label="TNR")
    ax.set_xticks(x, names, rotation=30, ha="right")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_scores(steer, path: Path) -> None:
    import numpy as np

    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    curves = [np.asarray(s, dtype=float) for s in steer["scores"]]
    L = max(len(c) for c in curves)
    for c in curves:
        ax.plot(np.arange(len(c)), c, color="0.7", lw=0.6)
    mean = np.array([np.mean([c[i] for c in curves if len(c) > i]) for i in range(L)])
    ax.plot(np.arange(L), mean, color="C3", lw=2, label="mean over demos")
    ax.set_xlabel("steering iteration")
    ax.set_ylabel("critic score (> 0: failure)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_weights(labels, path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    axes[0].hist(labels["weight"], bins=20, color="#55a868")
    axes[0].set_xlabel("demo weight")
    axes[0].set_ylabel("demos")
    axes[1].hist(labels["steered_score"], bins=20, color="#c44e52")
    axes[1].set_xlabel("steered critic score")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
