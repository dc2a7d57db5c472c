"""``make_env``: a task from the registry wrapped as a delayed-reward, auto-resetting env."""

from __future__ import annotations

import functools
import numbers

import jax
from brax.envs.base import State, Wrapper

from utility_jax.envs.registry import make_task
from utility_jax.envs.rollout import episodes_can_end
from utility_jax.envs.wrappers import (
    AutoReset,
    DelayedReward,
    EpisodeLimit,
    EpisodeStats,
    TaskAdapter,
)


class TaskEnv(Wrapper):
    """The env returned by :func:`make_env`: ONE env, jittable and vmappable ``reset``/``step``.

    Attributes:
      task: the task name.
      delay: the reward delay as given (0 and 1 both mean dense).
      episode_length: the time limit in steps.
      backend: the physics backend passed to the task factory.
      fresh_reset: whether auto-resets draw fresh initial states (see ``AutoReset``).
      task_kwargs: extra keyword arguments given to the task factory.
      raw_env: the unwrapped task.
    """

    def __init__(self, env, *, task, delay, episode_length, backend, fresh_reset, task_kwargs, raw):
        """Internal: use :func:`make_env`."""
        super().__init__(env)
        self.task = task
        self.delay = delay
        self.episode_length = episode_length
        self.backend_name = backend
        self.fresh_reset = fresh_reset
        self.task_kwargs = dict(task_kwargs)
        self.raw_env = raw

    @functools.cached_property
    def episodes_can_end(self) -> bool:
        """Whether an episode can end before the time limit (the raw task's ``done`` depends on
        the state; ``utility_jax.envs.rollout.episodes_can_end``, traced once per env): rollouts
        of more than 200 steps stop at the last episode's end only then."""
        return episodes_can_end(self.raw_env)

    def reset(self, key: jax.Array) -> State:
        """Initial state of one env from ``key`` (vmap over keys for a batch)."""
        return self.env.reset(key)

    def step(self, state: State, action: jax.Array) -> State:
        """One step with ``action`` in ``[-1, 1]^action_size`` (clipped), auto-resetting on done."""
        return self.env.step(state, action)

    def __repr__(self) -> str:
        return (
            f"TaskEnv(task={self.task!r}, delay={self.delay}, episode_length="
            f"{self.episode_length}, backend={self.backend_name!r}, fresh_reset={self.fresh_reset})"
        )


def _check_int(name: str, value, minimum: int) -> int:
    """``value`` as an int >= ``minimum`` (bools and non-integers rejected)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def make_env(
    task: str,
    *,
    delay: int = 20,
    episode_length: int = 100,
    backend: str = "mjx",
    fresh_reset: bool = True,
    **task_kwargs,
) -> TaskEnv:
    """Build task ``task`` as raw task -> TaskAdapter -> EpisodeLimit -> DelayedReward ->
    EpisodeStats -> AutoReset (see ``utility_jax.envs.wrappers`` and ``docs/envs.md``).

    Args:
      task: a registered task (``known_tasks()``): any Brax task name (``ant``, ``halfcheetah``,
        ``hopper``, ``walker2d``, ``humanoid``, ...) or a probe (``probe_onestep``,
        ``probe_constant``, ``probe_action``, ``point_mass``).
      delay: reward delay in steps, >= 0. The summed reward of each block of ``delay`` steps is paid
        at the block end and at any episode end; 0 or 1 give the dense reward. ``delay >
        episode_length`` is allowed and pays the whole return at the episode end.
      episode_length: time limit in steps, >= 1; reaching it ends the episode by truncation.
      backend: physics backend, always passed to Brax (whose default would be ``generalized``).
      fresh_reset: True (default): each auto-reset draws a fresh initial state with a key from
        ``info["rng"]``; False: reuse the env's first initial state (cheaper, as Brax does).
      **task_kwargs: forwarded to the task factory (e.g. Brax env constructor arguments).

    Raises:
      ValueError: unknown task (the message lists the known tasks), or a bad ``delay`` /
        ``episode_length``.
    """
    delay = _check_int("delay", delay, 0)
    episode_length = _check_int("episode_length", episode_length, 1)
    raw = make_task(task, backend=backend, **task_kwargs)
    env = TaskAdapter(raw)
    env = EpisodeLimit(env, episode_length)
    env = DelayedReward(env, delay)
    env = EpisodeStats(env)
    env = AutoReset(env, fresh_reset=fresh_reset)
    return TaskEnv(
        env,
        task=task,
        delay=delay,
        episode_length=episode_length,
        backend=backend,
        fresh_reset=bool(fresh_reset),
        task_kwargs=task_kwargs,
        raw=raw,
    )
