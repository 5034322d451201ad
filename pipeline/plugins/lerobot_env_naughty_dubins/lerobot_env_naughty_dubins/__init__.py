"""LeRobot env plugin ``naughty_dubins``: importing it registers the goal-reaching naughty Dubins task.

lerobot's ``register_third_party_plugins()`` imports this module because the distribution
``lerobot_env_naughty_dubins`` is installed (by the pipeline's ``pip install -e .``); it is
also the ``package_name`` that ``EnvConfig.create_envs`` imports when the gymnasium id is
missing. The code is the pipeline's (``pipeline/sim/lerobot_env.py``): the ``EnvConfig``
``naughty_dubins`` and the gymnasium id ``NaughtyDubinsGoal-v0``.
"""

from pipeline.sim.lerobot_env import ENV_TYPE, GYM_ID, NaughtyDubinsEnvConfig

__all__ = ["ENV_TYPE", "GYM_ID", "NaughtyDubinsEnvConfig"]
