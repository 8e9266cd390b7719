"""MuJoCo simulation: the paper's four tasks on a Franka Panda or a kinematic human hand (docs/simulation.md).

``make_env(task, embodiment=...)`` gives a gymnasium-style environment; ``eval_configs(task)`` the 50
fixed evaluation configurations; ``collect(...)`` writes demonstrations as a dataset through
``traj2action.data``.
"""

from traj2action.constants import TASKS
from traj2action.sim.env import SimEnv, make_env
from traj2action.sim.tasks import EpisodeConfig, eval_configs, get_task


def collect(*args, **kwargs):
    """Record scripted demonstrations into a dataset; see :func:`traj2action.sim.collection.collect`."""
    from traj2action.sim.collection import collect as _collect

    return _collect(*args, **kwargs)


__all__ = ["TASKS", "EpisodeConfig", "SimEnv", "collect", "eval_configs", "get_task", "make_env"]
