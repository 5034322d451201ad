"""Named steerers: the methods of ``steering.method`` and the variants the detection experiment compares."""

from __future__ import annotations

from pipeline.steering.options import METHODS

#: name -> overrides of the steering config
VARIANTS: dict[str, dict] = {m: {"method": m} for m in METHODS}
VARIANTS.update({
    "stressdream_approx": {"method": "stressdream", "gradient": "approx"},
    "stressdream_exact": {"method": "stressdream", "gradient": "exact"},
    "stressdream_joint": {"method": "stressdream", "windows": "joint"},
    "stressdream_optimistic": {"method": "stressdream", "sign": "optimistic"},
    # Algorithm 1 without its step limits as well (no per-coordinate clamp, no norm clip): with
    # them a step moves the noise by at most eta, so 10 iterations cannot leave the typical set
    # far behind (the paper's -717.6 for "w/o all reg." at D = 1,024 is beyond that bound)
    "stressdream_noreg_unclipped": {"method": "stressdream_noreg", "clip": None, "clamp": float("inf")},
})


def settings_for(steering_cfg, name: str, seed: int):
    """:class:`SteerSettings` of the variant ``name`` on top of the steering config."""
    if name not in VARIANTS:
        raise ValueError(f"unknown steering method {name!r}; choose from {sorted(VARIANTS)}")
    return steering_cfg.settings(seed, **VARIANTS[name])
