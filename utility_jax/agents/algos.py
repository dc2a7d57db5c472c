"""One entry point for the three base agents (SAC, PPO, TD3), for the CLI's ``--agent-algo``.

Every agent object has the same protocol:

* ``agent.cfg`` (static dataclass with ``validate()`` and ``num_chunks``),
* ``agent.init(key, hp) -> state`` and ``agent.chunk(state, hp, reward_params) -> (state, metrics)``
  with ``metrics["eval_return"]`` and ``metrics["env_steps"]``,
* ``agent.evaluate(actor, key) -> {"eval_return", "eval_return_std", "eval_length"}`` and
  ``agent.train(key, hp, reward_params) -> (state, stacked metrics)``.

:func:`actor_params` and :func:`policy_fn` turn a train state into the black-box
``policy(obs, key) -> action`` that the explanation consumes, whatever the algorithm.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

from utility_jax.agents.ppo import PPO, PPOConfig, PPOHParams
from utility_jax.agents.runner import run_sac, seed_keys
from utility_jax.agents.sac import SACHParams, identity_reward, policy_mode, policy_sample
from utility_jax.agents.td3 import TD3, TD3Config, TD3HParams
from utility_jax.agents.train import SAC, SACConfig, sweep_hparams


class Algorithm(NamedTuple):
    """The classes of one base-agent algorithm."""

    config: type
    hparams: type
    agent: type


ALGORITHMS: dict[str, Algorithm] = {
    "sac": Algorithm(SACConfig, SACHParams, SAC),
    "ppo": Algorithm(PPOConfig, PPOHParams, PPO),
    "td3": Algorithm(TD3Config, TD3HParams, TD3),
}
"""``--agent-algo`` name -> (config class, hparams class, agent class)."""


def _algo(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"unknown agent algorithm {name!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]


def make_agent(algo: str, env: Any, cfg: Any = None, reward_fn=identity_reward, **overrides):
    """The agent object of ``algo`` (``sac``, ``ppo``, ``td3``) on ``env``.

    ``cfg`` defaults to the algorithm's default config; ``overrides`` replace config fields.
    The config is validated (``BudgetError`` says what to change).
    """
    a = _algo(algo)
    cfg = a.config() if cfg is None else cfg
    if not isinstance(cfg, a.config):
        raise TypeError(f"{algo} needs a {a.config.__name__}, got {type(cfg).__name__}")
    cfg = dataclasses.replace(cfg, **overrides).validate()
    return a.agent(cfg, env, reward_fn)


def saved_agent_config(algo: str, saved: dict) -> Any:
    """The agent's config of a run's config.json (or a bundle's copy of it), its JSON lists
    back to the tuples of the config dataclass."""
    agent = {k: tuple(v) if isinstance(v, list) else v for k, v in saved["agent"].items()}
    return _algo(algo).config(**agent)


def sweep_init_args(agent: Any, seed: int, seeds: int) -> tuple[Any, Any]:
    """(keys, hps) of ``jax.vmap(agent.init)`` for the sweep of seeds ``seed`` ..
    ``seed + seeds - 1`` at the default hyperparameters (what ``run_agent`` starts from)."""
    return seed_keys(seed, seeds), sweep_hparams(default_hparams(agent), seeds)


def stacked_actor_template(agent: Any, seed: int, seeds: int) -> Any:
    """The shapes (``jax.ShapeDtypeStruct``) of ``actor_params`` of ``seeds`` vmapped agents."""
    import jax

    return jax.eval_shape(jax.vmap(lambda k, h: actor_params(agent, agent.init(k, h))),
                          *sweep_init_args(agent, seed, seeds))


def default_hparams(agent: Any) -> Any:
    """The default sweepable hyperparameters of an agent object."""
    for a in ALGORITHMS.values():
        if isinstance(agent, a.agent):
            return a.hparams()
    raise TypeError(f"not a base agent: {type(agent).__name__}")


def actor_params(agent: Any, ts: Any) -> Any:
    """What ``agent.evaluate`` and ``policy_fn(agent)`` need from a train state."""
    if isinstance(agent, SAC):
        return ts.params.actor
    return agent.actor_params(ts)


def zero_action_actor(agent: Any, actor: Any) -> Any:
    """``actor`` (any leading batch axes) with its policy network's parameters set to zero: the
    deterministic policy of every base agent then outputs a = 0, the centre of the action box,
    whatever the observation. ``agent.evaluate`` on it scores the "do nothing" reference policy
    with the agent's own compiled evaluation (same shapes, so no new compile). PPO's observation
    statistics are kept (the normaliser would divide by zero variances)."""
    import jax
    import jax.numpy as jnp

    zeros = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)  # noqa: E731
    if isinstance(agent, PPO):
        return actor._replace(policy=zeros(actor.policy))
    return zeros(actor)


def policy_fn(agent: Any, deterministic: bool = False):
    """``policy_fn(actor, obs[B, O], key) -> action[B, A]`` for ``actor = actor_params(agent, ts)``."""
    if isinstance(agent, SAC):
        nets = agent.nets
        if deterministic:
            return lambda p, obs, key: policy_mode(nets, p, obs)
        return lambda p, obs, key: policy_sample(nets, p, obs, key)[0]
    return agent.policy_fn(deterministic)


def run_agent(
    agent: Any,
    out_dir: Path,
    *,
    seed: int = 0,
    seeds: int = 1,
    hp: Any = None,
    reward_params: Any = None,
    checkpoint_every: int = 1,
    stop_after_chunks: int | None = None,
    progress: bool = True,
    desc: str = "agent",
    mesh=None,
):
    """``run_sac`` for any base agent: train ``seeds`` vmapped runs with metrics.jsonl and
    resumable whole-state checkpoints under out_dir; with a ``mesh`` the seed axis is sharded over
    its devices. Returns (batched state, records, timing)."""
    # run_sac only uses the protocol (init, chunk, cfg.num_chunks), so it drives every agent.
    return run_sac(agent, out_dir, seed=seed, seeds=seeds,
                   hp=default_hparams(agent) if hp is None else hp, reward_params=reward_params,
                   checkpoint_every=checkpoint_every, stop_after_chunks=stop_after_chunks,
                   progress=progress, desc=desc, mesh=mesh)
