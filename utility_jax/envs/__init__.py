"""Tasks: registry of Brax/MJX and probe tasks, delayed-reward episode wrappers, state snapshots.

``make_env(task, delay=20, episode_length=100, backend="mjx")`` returns ONE env with jittable,
vmappable ``reset(key)`` / ``step(state, action)``; see ``docs/envs.md`` for the semantics.
"""

from utility_jax.envs import probes as _probes  # noqa: F401  (registers the probe tasks)
from utility_jax.envs.env import TaskEnv, make_env
from utility_jax.envs.probes import ACTION_TARGET, point_mass_levels
from utility_jax.envs.registry import known_tasks, make_task, register_task
from utility_jax.envs.snapshot import index_state, restore, snapshot, stack_states, tile_state
from utility_jax.envs.tracing import TraceCounter
from utility_jax.envs.wrappers import (
    TASK_INFO_KEY,
    AutoReset,
    DelayedReward,
    EpisodeLimit,
    EpisodeStats,
    TaskAdapter,
)

__all__ = [
    "ACTION_TARGET",
    "AutoReset",
    "DelayedReward",
    "EpisodeLimit",
    "EpisodeStats",
    "TASK_INFO_KEY",
    "TaskAdapter",
    "TaskEnv",
    "TraceCounter",
    "index_state",
    "known_tasks",
    "make_env",
    "make_task",
    "point_mass_levels",
    "register_task",
    "restore",
    "snapshot",
    "stack_states",
    "tile_state",
]
