"""The steering methods, registered by name: what ``steering.method`` and ``detect.methods`` accept.

Each is a steering algorithm (a :class:`~pipeline.steering.steerer.Steerer` method that takes
the batch's :class:`~pipeline.steering.steerer.Start` and returns a ``SteerResult``), the
number of imaginations it costs per episode, and the settings it fixes (``sets``). An ablation
or a detection variant is a :func:`variant` of another method: ``stressdream_no_iso`` is
StressDream with ``lambda_iso=0``. A new method is one function and one :func:`register` line::

    register("my_method", "my_pkg.steer:my_method", generations=lambda s: s.iterations)

No torch here: the config schema checks names against :data:`STEERERS`.
"""

from __future__ import annotations

from collections.abc import Callable

from pipeline.registry import Component, Registry

#: steering.method=<name> -> its algorithm (target), ``generations`` (settings -> imaginations
#: per episode) and ``sets`` (settings it fixes, applied over the steering config)
STEERERS = Registry("steering method", "steering.method")


def register(name: str, target: str | Callable, generations: Callable, **sets) -> Component:
    return STEERERS.register(name, target, generations=generations, sets=sets)


def variant(name: str, of: str, **sets) -> Component:
    """``name``: method ``of`` with ``sets`` on top of the settings it already fixes."""
    base = STEERERS.get(of)
    return register(name, base.target, base.meta["generations"], **{**base.meta["sets"], **sets})


def _one(s) -> int:
    return 1


def _iterations(s) -> int:
    return int(s.iterations)


def _samples(s) -> int:  # best-of-N: the same number of generations as StressDream unless given
    return int(s.samples or s.iterations)


register("nominal", "pipeline.steering.steerer:Steerer.nominal", _one)
register("best_of_n", "pipeline.steering.steerer:Steerer.best_of_n", _samples)
register("stressdream", "pipeline.steering.steerer:Steerer.stressdream", _iterations)
register("classifier_guidance", "pipeline.steering.steerer:Steerer.classifier_guidance", _one)
# the paper's ablations: StressDream without all or one of its regularisers; dropping the norm
# term drops the projection to the sqrt(D) shell as well (both constrain the norm)
variant("stressdream_noreg", "stressdream", lambda_norm=0.0, lambda_iso=0.0, lambda_spec=0.0, renormalize="none")
variant("stressdream_no_norm", "stressdream", lambda_norm=0.0, renormalize="none")
variant("stressdream_no_iso", "stressdream", lambda_iso=0.0)
variant("stressdream_no_spec", "stressdream", lambda_spec=0.0)
# the variants the detection experiment compares
variant("stressdream_approx", "stressdream", gradient="approx")
variant("stressdream_exact", "stressdream", gradient="exact")
variant("stressdream_joint", "stressdream", windows="joint")
variant("stressdream_optimistic", "stressdream", sign="optimistic")
# Algorithm 1 without its step limits as well (no per-coordinate clamp, no norm clip): with
# them a step moves the noise by at most eta, so 10 iterations cannot leave the typical set
# far behind (the paper's -717.6 for "w/o all reg." at D = 1,024 is beyond that bound)
variant("stressdream_noreg_unclipped", "stressdream_noreg", clip=None, clamp=float("inf"))


def settings_for(steering_cfg, name: str, seed: int):
    """:class:`~pipeline.steering.steerer.SteerSettings` of method ``name`` over the steering config."""
    return steering_cfg.settings(seed, method=name)
