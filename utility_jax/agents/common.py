"""Pieces shared by the SAC, PPO and TD3 base agents (the conventions of the SAC core in ``train.py``).

* :func:`transition` turns (state, action, next state) into the replay row the SAC core stores.
* :func:`evaluate_policy` is the deterministic ground-truth evaluation (``SAC.evaluate``) for any
  ``act(obs[B, O]) -> action[B, A]``.
* :func:`clip_by_global_norm` clips a gradient pytree with a (traced, sweepable) maximum norm.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from utility_jax.agents.replay import Transition
from utility_jax.envs.rollout import stops_early, until_all_done


def transition(env_state: Any, action: jax.Array, next_state: Any) -> Transition:
    """The replay row of one vector env step: ground-truth (delayed) reward, the true next
    observation (before auto-reset) and ``discount = 1 - terminated`` (truncations bootstrap)."""
    return Transition(
        obs=env_state.obs,
        action=action,
        reward=next_state.reward,
        next_obs=next_state.info["next_obs"],
        discount=1.0 - next_state.info["terminated"],
    )


def evaluate_policy(env: Any, act: Callable[..., jax.Array], key: jax.Array, episodes: int,
                    act_key: jax.Array | None = None) -> dict:
    """Run ``act`` on ``episodes`` fresh episodes (parallel envs) for ``env.episode_length`` steps,
    or until every one of them has ended (``utility_jax.envs.rollout``: at T > 200, on tasks
    whose episodes can end early).

    Returns the mean and std of the undiscounted ground-truth (dense) return of the first episode
    of each env (the delayed return equals the dense one, so this is the task's true return), and
    ``eval_length``, the mean length of those episodes (below ``env.episode_length`` when the
    policy terminates early, e.g. an ant that flips over). ``key`` draws the initial states.
    With ``act_key``, ``act(obs, k)`` also gets a fresh key each step (a stochastic policy), from
    ``jax.random.split(act_key, env.episode_length)``; without it, ``act(obs)``.
    """
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))
    keys = None if act_key is None else jax.random.split(act_key, env.episode_length)

    def step(carry, t):
        state, ret, alive, length = carry
        action = act(state.obs) if keys is None else act(state.obs, keys[t])
        state = jax.vmap(env.step)(state, action)
        ret = ret + alive * state.info["dense_reward"]
        length = length + alive
        alive = alive * (1.0 - state.done)
        return state, ret, alive, length

    zeros = jnp.zeros(episodes)
    # Stops once every episode has ended (what follows would add alive = 0 terms only).
    (_, ret, _, length), _ = until_all_done(step, (states, zeros, zeros + 1.0, zeros),
                                            env.episode_length, lambda c: c[2],
                                            stops_early(env, env.episode_length))
    return {"eval_return": ret.mean(), "eval_return_std": ret.std(), "eval_length": length.mean()}


def global_norm(tree: Any) -> jax.Array:
    """sqrt of the sum of squares of every leaf."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def clip_by_global_norm(grads: Any, max_norm: Any) -> tuple[Any, jax.Array]:
    """Scale ``grads`` so that their global norm is at most ``max_norm`` (a traced scalar; inf
    disables clipping). Returns (clipped grads, norm before clipping)."""
    norm = global_norm(grads)
    scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
    return jax.tree_util.tree_map(lambda g: g * scale, grads), norm
