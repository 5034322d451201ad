"""The steerer's settings: one dataclass, the fields of the ``steering`` config group and of
:class:`~pipeline.steering.steerer.SteerSettings` (which adds the seed). No torch here, so the
config schema can extend it without importing the steerer."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.errors import suggest
from pipeline.fields import added_option
from pipeline.steering.methods import STEERERS


@dataclass
class SteerOptions:
    """How the steerer optimises the initial noise (paper Algorithm 1) and its baselines.

    Args:
        method: a name of :data:`~pipeline.steering.methods.STEERERS`: nominal | best_of_n |
            stressdream | classifier_guidance, or a variant (stressdream_noreg, stressdream_no_norm,
            stressdream_no_iso, stressdream_no_spec, ...), which fixes some of the settings below.
        iterations: optimisation iterations m (= generations per window).
        step_size: eta; beta: the score-distillation coefficient of the approximate gradient.
        lambda_norm / lambda_iso / lambda_spec: weights of C_norm, C_iso, C_spec.
        iso_block / iso_permutations: k and the number of random permutations of C_iso.
        spec_bins: radial frequency bins B of C_spec.
        spectral: binned (paper) | every_bin (released code: every DFT frequency).
        temporal_flatness: weight of the released code's per-frame energy flatness term.
        clamp: per-coordinate gradient clamp; clip: global gradient-norm clip (null: none).
        clip_semantic / clip_regularizer: separate norm clips of the two gradients (released: 40 / 20).
        shell_tolerance: project to the sqrt(D) shell when | ||eps|| - sqrt(D) | exceeds it.
        renormalize: project (paper) | zscore (released code) | none.
        gradient: exact (through the sampler, checkpointed) | approx (beta * dS/dx0).
        sign: pessimistic (toward failure) | optimistic.
        windows: sequential (each window in turn, the paper's) | joint (all windows together).
        keep_nominal: sequential windows only: when the steered imagination scores below the
            nominal one (each window's best, chosen greedily, can lead later windows away from
            a failure the nominal imagination reaches), keep the nominal imagination and noise.
            The joint method and Best-of-N keep it anyway (it is their first candidate).
        samples: N of best_of_n (null: iterations, the same number of generations).
        guidance_scale: step of classifier guidance on the clean estimate at each Euler step.
        sampling_steps: Euler steps (null: the world model's own).
    """

    method: str = "stressdream"
    iterations: int = 10
    step_size: float = 1.0
    beta: float = 10.0
    lambda_norm: float = 1.0
    lambda_iso: float = 0.5
    lambda_spec: float = 5.0
    iso_block: int = 16
    iso_permutations: int = 100
    spec_bins: int = 4
    spectral: str = "binned"
    temporal_flatness: float = 0.0
    clamp: float = 0.3
    clip: float | None = 1.0
    clip_semantic: float | None = None
    clip_regularizer: float | None = None
    shell_tolerance: float = 3.0
    renormalize: str = "project"
    gradient: str = "exact"
    sign: str = "pessimistic"
    windows: str = "sequential"
    keep_nominal: bool = added_option(False)
    samples: int | None = None
    guidance_scale: float = 1.0
    sampling_steps: int | None = None

    def __post_init__(self) -> None:
        if self.method not in STEERERS:
            raise ValueError(f"unknown steering method {self.method!r}: {suggest(str(self.method), STEERERS.names())}")
        for name, value, choices in (("gradient", self.gradient, ("exact", "approx")),
                                     ("sign", self.sign, ("pessimistic", "optimistic")),
                                     ("windows", self.windows, ("sequential", "joint")),
                                     ("renormalize", self.renormalize, ("project", "zscore", "none"))):
            if value not in choices:
                raise ValueError(f"steering.{name} must be one of {list(choices)}, got {value!r}")
        if self.iterations < 1:
            raise ValueError(f"steering.iterations must be >= 1, got {self.iterations}")
