"""Demonstrations: roll out a black-box agent for m trajectories and keep what explaining it needs.

The agent is seen only through ``policy(obs[B, O], key) -> action[B, A]`` (the paper's black-box
assumption, section 3): no parameters, values or log-probabilities. :func:`collect_demos` runs m
envs side by side for one episode each under one ``lax.scan`` and keeps, for every step t of every
trajectory j, the observation, the action, the ground-truth rewards (the delayed reward the agent was
trained on and the dense per-step reward), the end flags, and a snapshot of the env state *before*
the step (physics, delay accumulator, auto-reset key), so Monte-Carlo rollouts can restart from any
demonstrated state (``utility_jax.explain.mc_q``).

Only the first episode of each env is a trajectory: steps after its end (possible on tasks that
terminate, e.g. a fallen hopper) are marked ``valid == 0`` and are ignored everywhere downstream.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from utility_jax.agents.sac import SACNets, policy_mode, policy_sample
from utility_jax.envs.rollout import rows_until_all_done, stops_early

Policy = Callable[[jax.Array, jax.Array], jax.Array]
"""A black-box agent: ``policy(obs[B, O], key) -> action[B, A]`` with actions in ``[-1, 1]``."""

PolicyFn = Callable[[Any, jax.Array, jax.Array], jax.Array]
"""A parameterised policy: ``policy_fn(params, obs[B, O], key) -> action[B, A]`` (jittable in params)."""


class Demos(NamedTuple):
    """m demonstrated trajectories of T steps (leading axes [m, T]); see the module docstring."""

    obs: jax.Array
    """[m, T, O] observation s_t the action was taken in."""
    action: jax.Array
    """[m, T, A] action a_t the agent took (after the env's clip to [-1, 1])."""
    reward: jax.Array
    """[m, T] delayed ground-truth reward paid at step t (what the agent was trained on)."""
    dense_reward: jax.Array
    """[m, T] dense ground-truth reward r(s_t, a_t) of step t."""
    next_obs: jax.Array
    """[m, T, O] true next observation s_{t+1} (before any auto-reset)."""
    terminated: jax.Array
    """[m, T] 1.0 where the task terminated at step t (not the time limit)."""
    valid: jax.Array
    """[m, T] 1.0 for the steps of the trajectory (the first episode of each env), else 0.0."""
    step: jax.Array
    """[m, T] int32 time index t within the episode of the state s_t."""
    states: Any
    """Env-state snapshots before each step: a batched ``State`` with leading axes [m, T]
    (None when collected with ``keep_states=False``)."""

    @property
    def num_trajectories(self) -> int:
        """m (static)."""
        return self.obs.shape[0]

    @property
    def length(self) -> int:
        """T, steps per trajectory (static)."""
        return self.obs.shape[1]

    def returns(self) -> jax.Array:
        """[m] undiscounted ground-truth return of each trajectory (dense = delayed return)."""
        return jnp.sum(self.dense_reward * self.valid, axis=1)


def _clip_action(a: jax.Array) -> jax.Array:
    return jnp.clip(jnp.asarray(a, jnp.float32), -1.0, 1.0)


def collect_demos(env, policy: Policy, key: jax.Array, num_trajectories: int,
                  length: int | None = None, keep_states: bool = True) -> Demos:
    """Roll out ``policy`` from ``num_trajectories`` fresh episodes for ``length`` steps (default
    ``env.episode_length``) under one ``lax.scan``; pure and jittable (``env``, ``policy``, sizes
    static).

    Args:
      env: an env from ``make_env`` (ONE env; it is vmapped here).
      policy: the black-box agent ``policy(obs[m, O], key) -> action[m, A]``.
      key: PRNG key (resets, auto-reset keys and the policy's keys are split from it).
      num_trajectories: m.
      length: steps per trajectory; default ``env.episode_length`` (one full episode).
      keep_states: store the env-state snapshot before every step (needed for restarts).
        Without them the rollout stops once every trajectory has ended
        (``utility_jax.envs.rollout``, at ``length`` > 200 on tasks whose episodes can end
        early; the rows after it are zeros, valid 0).
    """
    length = int(env.episode_length if length is None else length)
    k_reset, k_act = jax.random.split(key)
    state0 = jax.vmap(env.reset)(jax.random.split(k_reset, num_trajectories))

    def body(carry, k):
        state, alive = carry
        action = _clip_action(policy(state.obs, k))
        nxt = jax.vmap(env.step)(state, action)
        out = dict(
            obs=state.obs, action=action, reward=nxt.reward,
            dense_reward=nxt.info["dense_reward"], next_obs=nxt.info["next_obs"],
            terminated=nxt.info["terminated"], valid=alive, step=state.info["steps"],
            states=state if keep_states else None,
        )
        alive = alive * (1.0 - nxt.done)
        return (nxt, alive), out

    alive0 = jnp.ones((num_trajectories,), jnp.float32)
    keys = jax.random.split(k_act, length)
    if keep_states:
        _, out = jax.lax.scan(body, (state0, alive0), keys)
    else:
        # Without snapshots nothing needs the steps after the last episode's end: they are not
        # run, and their rows are zeros (valid 0, as the scan's would be).
        _, out, _ = rows_until_all_done(lambda c, t: body(c, keys[t]), (state0, alive0), length,
                                        lambda c: c[1], stops_early(env, length))
    # scan stacks along axis 0 = time; demonstrations are [m, T, ...].
    out = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), out)
    return Demos(**out)


def mode_and_sample_episodes(env, policy_fn: PolicyFn, mode_fn: PolicyFn, params: Any,
                             key: jax.Array, num_mode: int, num_sample: int,
                             length: int | None = None) -> Demos:
    """``num_mode`` episodes of ``mode_fn`` (e.g. a policy's deterministic mode) followed by
    ``num_sample`` of ``policy_fn`` (its samples), with snapshots, in one rollout program: one
    env-step program to compile instead of one per kind of episode."""
    is_mode = jnp.arange(num_mode + num_sample) < num_mode

    def policy(obs, k):
        return jnp.where(is_mode[:, None], mode_fn(params, obs, k), policy_fn(params, obs, k))

    return collect_demos(env, policy, key, num_mode + num_sample, length, keep_states=True)


def take_trajectories(demos: Demos, start: int, stop: int) -> Demos:
    """Trajectories ``start:stop`` of ``demos`` (every field, snapshots included)."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], demos)


def flatten_pairs(demos: Demos) -> dict:
    """The m * T (s, a) pairs of D as flat arrays (index ``j * T + t``): obs, action, valid,
    dense_reward, reward, traj, step."""
    m, T = demos.num_trajectories, demos.length
    traj = jnp.repeat(jnp.arange(m, dtype=jnp.int32), T)
    return dict(
        obs=demos.obs.reshape(m * T, -1),
        action=demos.action.reshape(m * T, -1),
        valid=demos.valid.reshape(m * T),
        dense_reward=demos.dense_reward.reshape(m * T),
        reward=demos.reward.reshape(m * T),
        traj=traj,
        step=demos.step.reshape(m * T),
    )


def sac_policy_fn(nets: SACNets, deterministic: bool = False) -> PolicyFn:
    """``policy_fn(actor_params, obs, key)`` of a SAC actor: a tanh-Gaussian sample, or
    ``tanh(mean)`` when ``deterministic``."""
    if deterministic:
        return lambda params, obs, key: policy_mode(nets, params, obs)
    return lambda params, obs, key: policy_sample(nets, params, obs, key)[0]


def black_box(policy_fn: PolicyFn, params: Any) -> Policy:
    """Close ``policy_fn`` over ``params``: the black-box ``policy(obs, key)`` the explanation sees."""
    return lambda obs, key: policy_fn(params, obs, key)
