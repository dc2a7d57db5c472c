"""Python API for users who bring their own env or agent.

    from utility_jax.api import explain_agent, improve_agent
    ex = explain_agent(env, policy, preset="cpu", out_dir="runs/my-explanation")
    state, metrics = improve_agent(env, ex, preset="cpu")

`policy(obs[B, O], key) -> action[B, A]` is the black-box agent; `env` is any task from
`utility_jax.envs.make_env` (or an object with the same reset/step interface).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp


def explain_agent(env, policy: Callable, *, preset: str = "cpu", out_dir: str | Path = "runs/explain",
                  seed: int = 0, **overrides):
    """Two-level explanation of a black-box agent (demos, ML-IRL r_hat / pi_hat, Monte-Carlo Q,
    misleading pairs C, cost c); writes explanation.json and pictures into `out_dir`.
    `overrides` replace fields of the preset's ExplainConfig. Returns the Explanation."""
    from utility_jax.explain import explain_preset, run_explanation

    cfg = dataclasses.replace(explain_preset(preset), **overrides)
    return run_explanation(env, policy, cfg, Path(out_dir), jax.random.PRNGKey(seed))


def improve_agent(env, explanation, *, preset: str = "cpu", variant: str = "utility",
                  budget_fraction: float = 0.5, budget_reference: str = "pi_hat", seed: int = 0,
                  config=None, hparams=None):
    """UTILITY's improvement from an Explanation (starts from its pi_hat). Returns
    (final ImproveState, per-chunk metrics); the evaluation is the deterministic ground-truth
    return. The cost budget is b = budget_fraction * J_c of ``budget_reference`` (``pi_hat`` or
    ``demos``, see ``utility_jax.pipeline.reference_cost_return``). `config` (ImproveConfig) /
    `hparams` (ImproveHParams) override the preset."""
    from utility_jax.explain.cost import cost_fn
    from utility_jax.explain.irl import scaled_reward_fn
    from utility_jax.improve import ImproveContext, ImproveHParams, Improver
    from utility_jax.presets import improve_preset

    cfg = config or dataclasses.replace(improve_preset(preset), variant=variant)
    cfg.validate()
    improver = Improver(cfg, env, scaled_reward_fn(explanation.reward_net), cost_fn)
    from utility_jax.pipeline import reference_cost_return

    hp = hparams or ImproveHParams(
        budget=budget_fraction * reference_cost_return(explanation, budget_reference))
    ctx = ImproveContext.from_explanation(explanation)
    state, metrics = jax.jit(improver.train)(jax.random.PRNGKey(seed), hp, ctx)
    return state, jax.tree_util.tree_map(jnp.asarray, metrics)


def sac_policy(nets, actor_params, deterministic: bool = False) -> Callable[[Any, Any], Any]:
    """A trained SAC actor as a black-box `policy(obs, key) -> action`."""
    from utility_jax.agents.sac import policy_mode, policy_sample

    if deterministic:
        return lambda obs, key: policy_mode(nets, actor_params, obs)
    return lambda obs, key: policy_sample(nets, actor_params, obs, key)[0]
