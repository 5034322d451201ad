"""A reviewer's corrections of the labels: ``label.overrides=FILE.csv``.

The file has a header row with (at least) the columns ``episode_index`` and ``risky``;
``risky`` is a boolean written ``true`` / ``false`` / ``1`` / ``0`` (any case). Each row sets
that episode's verdict, whatever the steered imagination said; the weight follows the verdict.

The checks here read the file only (the config checks call :func:`read_overrides`, so a
bad file stops before any stage runs); :func:`check_known` checks the episodes against the
dataset's (``stage=label``, before it writes anything). Both raise ``ValueError`` with one line.
"""

from __future__ import annotations

import csv
from pathlib import Path

COLUMNS = ("episode_index", "risky")
_TRUE, _FALSE = ("true", "1"), ("false", "0")


def read_overrides(path: str | Path) -> dict[int, bool]:
    """``{episode_index: risky}`` from the CSV at ``path``; ``ValueError`` (one line) when the file
    is missing, lacks a column, or holds a value that is not an integer episode / a boolean."""
    p = Path(path).expanduser()
    where = f"label.overrides {p}"
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"{where}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{where}: cannot read it ({type(e).__name__})") from None
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None:
        raise ValueError(f"{where}: the file is empty; it needs a header row 'episode_index,risky'")
    names = [h.strip() for h in header]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise ValueError(f"{where}: missing column {', '.join(repr(c) for c in missing)} "
                         f"(the header has {names}; it needs 'episode_index' and 'risky')")
    ie, ir = names.index("episode_index"), names.index("risky")
    out: dict[int, bool] = {}
    for line, row in enumerate(reader, start=2):
        if not any(c.strip() for c in row):
            continue  # blank line
        cells = [c.strip() for c in row] + [""] * len(names)
        ep, risky = cells[ie], cells[ir].lower()
        try:
            e = int(ep)
        except ValueError:
            raise ValueError(f"{where} line {line}: episode_index must be an integer, got {ep!r}") from None
        if risky in _TRUE:
            value = True
        elif risky in _FALSE:
            value = False
        else:
            raise ValueError(f"{where} line {line}: risky must be true/false/1/0, got {cells[ir]!r}")
        if e in out and out[e] != value:
            raise ValueError(f"{where} line {line}: episode {e} is given twice with different verdicts")
        out[e] = value
    return out


def check_known(overrides: dict[int, bool], episodes, path: str | Path) -> None:
    """``ValueError`` (one line) when ``overrides`` names an episode not in ``episodes``."""
    known = {int(e) for e in episodes}
    unknown = sorted(set(overrides) - known)
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        span = f"{min(known)}-{max(known)}" if known else "none"
        raise ValueError(f"label.overrides {Path(path).expanduser()}: unknown episode "
                         f"{', '.join(map(str, unknown[:5]))}{more} (the dataset's episodes: {span}, "
                         f"{len(known)} in all)")


def apply_overrides(path: str | Path, episode_index, risky, source: str):
    """``(risky, source)`` arrays for the episodes ``episode_index`` (in that order): the file's
    verdict where it names the episode (source ``override``), else ``risky`` (source ``source``).
    Call :func:`check_known` first."""
    import numpy as np

    fixes = read_overrides(path)
    eps = np.asarray(episode_index, dtype=np.int64)
    out = np.asarray(risky, dtype=bool).copy()
    src = np.full(len(eps), source, dtype=object)
    for i, e in enumerate(eps):
        if int(e) in fixes:
            out[i], src[i] = fixes[int(e)], "override"
    return out, src
