"""The naughty Dubins car simulator (paper Sec. 5, Appendix D).

Importing this package registers the gymnasium ids ``NaughtyDubins-v0`` and
``NaughtyDubinsGoal-v0`` (also reachable as ``gym.make("pipeline.sim:NaughtyDubins-v0")``).
"""

from pipeline.sim import env as _env  # noqa: F401  (registers the gymnasium environments)
