"""Whether two run directories trained and labelled the same: the world model's and critic's
weights, the steered scores, the labels and weights, the fine-tuned policy, and which metrics
and stage times differ. For runs of two profiles or settings that should agree on the models
(``profile=default`` against ``profile=fidelity``), or of one command on two machines:

    pipeline run run_dir=A
    pipeline run profile=fidelity run_dir=B
    python bench/compare_runs.py --run-dirs A B --json compare.json

Per artifact: ``equal`` (tensor for tensor, frame for frame) and, where not, how many entries
differ and the largest difference; world-model weights are grouped by their first name part
(``vae``, ``reader``, ``mean_net``, ...). Per stage: each run's wall time (``manifest.json``).
Stages missing in either run are left out; columns ending in ``time_s`` are not compared.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.common import write_json  # noqa: E402
from pipeline.training.checkpoint import read_checkpoint  # noqa: E402

STAGES = ("simulate", "train_world_model", "train_critic", "steer", "label", "finetune", "evaluate", "report")


def _state(path: Path) -> dict[str, torch.Tensor]:
    """The weights of a saved world model or critic (their ``checkpoint()``'s ``state_dict``)."""
    _, ckpt, _ = read_checkpoint(path, path.name)
    return dict(ckpt["state_dict"])


def compare_tensors(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], group: bool = False) -> dict:
    """Equality of two state dicts (by key; ``group``: also per first name part)."""
    def one(keys) -> dict:
        keys = sorted(keys)
        if any(k not in b for k in keys):
            return {"equal": False, "missing": [k for k in keys if k not in b]}
        diff = [k for k in keys if a[k].shape != b[k].shape or not torch.equal(a[k], b[k])]
        n = sum(a[k].numel() for k in keys)
        out = {"equal": not diff, "tensors": len(keys), "entries": int(n)}
        if diff:
            same_shape = [k for k in diff if a[k].shape == b[k].shape]
            out["tensors_differing"] = len(diff)
            out["entries_differing"] = int(sum((a[k] != b[k]).sum() for k in same_shape))
            out["max_abs_difference"] = float(max((a[k].double() - b[k].double()).abs().max() for k in same_shape)) \
                if same_shape else None
        return out

    res = one(a.keys())
    if group:
        parts = sorted({k.split(".")[0] for k in a})
        res["by_part"] = {p: one([k for k in a if k.split(".")[0] == p]) for p in parts}
    return res


def compare_frames(a: pd.DataFrame, b: pd.DataFrame) -> dict:
    if list(a.columns) != list(b.columns) or len(a) != len(b):
        return {"equal": False, "columns": [list(a.columns), list(b.columns)], "rows": [len(a), len(b)]}
    timed = [c for c in a.columns if c.endswith("time_s")]  # how long, not what: left out
    diff = [c for c in a.columns if c not in timed and not a[c].equals(b[c])]
    return {"equal": not diff, "columns_differing": diff, "columns_ignored": timed}


def _same(x, y) -> bool:
    """Equal metric values, NaN equal to NaN (json.loads reads NaN as float nan)."""
    return x == y or (isinstance(x, float) and isinstance(y, float) and x != x and y != y)


def compare_runs(A: Path, B: Path) -> dict:
    out: dict = {"runs": [str(A), str(B)], "stage_wall_time_s": {}, "artifacts": {}, "metrics_differing": {}}
    for s in STAGES:
        ma, mb = A / s / "manifest.json", B / s / "manifest.json"
        if ma.exists() and mb.exists():
            out["stage_wall_time_s"][s] = [json.loads(ma.read_text()).get("wall_time_s"),
                                           json.loads(mb.read_text()).get("wall_time_s")]
    art = out["artifacts"]
    for name, rel, group in (("world_model", "train_world_model/model.pt", True), ("critic", "train_critic/critic.pt", False)):
        if (A / rel).exists() and (B / rel).exists():
            art[name] = compare_tensors(_state(A / rel), _state(B / rel), group=group)
    for rel in ("steer/episodes.parquet", "label/labels.parquet", "label/weights.parquet"):
        if (A / rel).exists() and (B / rel).exists():
            art[rel] = compare_frames(pd.read_parquet(A / rel), pd.read_parquet(B / rel))
    pa, pb = A / "finetune" / "policy", B / "finetune" / "policy"
    if pa.is_dir() and pb.is_dir():
        from safetensors.torch import load_file

        for f in sorted(pa.glob("*.safetensors")):
            if (pb / f.name).exists():
                art[f"finetune/policy/{f.name}"] = compare_tensors(load_file(f), load_file(pb / f.name))
    for s in STAGES:
        fa, fb = A / s / "metrics.json", B / s / "metrics.json"
        if fa.exists() and fb.exists():
            x, y = json.loads(fa.read_text()), json.loads(fb.read_text())
            d = {k: [x.get(k), y.get(k)] for k in sorted(set(x) | set(y)) if not _same(x.get(k), y.get(k))}
            if d:
                out["metrics_differing"][s] = d
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dirs", nargs=2, type=Path, required=True, metavar=("A", "B"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    for d in args.run_dirs:
        if not d.is_dir():
            raise SystemExit(f"--run-dirs: {d} is not a directory; give two run directories of `pipeline run`")
    out = compare_runs(*args.run_dirs)
    for name, r in out["artifacts"].items():
        extra = "" if r["equal"] else f" ({r.get('tensors_differing', r.get('columns_differing'))} differ)"
        print(f"{name}: {'equal' if r['equal'] else 'DIFFERENT'}{extra}")
        for part, pr in r.get("by_part", {}).items():
            if not pr["equal"]:
                print(f"  {part}: different, largest difference {pr.get('max_abs_difference')}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
