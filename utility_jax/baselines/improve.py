"""``improve_with``: one entry for every baseline, with the same budget and the same evaluation.

    state, metrics = improve_with("rice", agent_state, env, BudgetConfig(env_steps, sac=agent_cfg),
                                  key)

is a pure function of its array arguments (``method``, ``env``, ``budget_cfg`` and ``method_cfg``
are static), so ``jax.jit`` compiles it as one program and ``jax.vmap`` over (agent states, keys)
runs a seed sweep. The agent config in ``budget_cfg.sac`` (``SACConfig``, ``TD3Config`` or
``PPOConfig``) selects the algorithm every method fine-tunes with: the agent's own. Every method

* starts from the agent's whole train state (and, off-policy, continues its replay buffer);
* spends exactly ``budget_cfg.env_steps`` env steps of its own interaction (``num_chunks`` chunks
  of the agent's chunk size; RICE's explanation steps are reported separately as
  ``explain_env_steps``);
* is evaluated by the agent's own ``evaluate`` (deterministic policy: SAC ``tanh(mean)``, TD3
  ``mu(s)``, PPO ``tanh(loc)``; ``eval_episodes`` fresh episodes, undiscounted ground-truth
  return) before improving (the agent, ``metrics["start"]``) and after every chunk
  (``metrics["chunks"]``), exactly as "<agent> continued" (``continued``) is.

For a host loop with checkpoints and progress between chunks, use ``make_improver`` and call its
``init`` / ``chunk`` (jitted) yourself, as ``utility_jax.agents.runner`` does for SAC.
"""

from __future__ import annotations

from typing import Any

import jax

from utility_jax.baselines.common import BudgetConfig
from utility_jax.baselines.continued import Continued
from utility_jax.baselines.lir import LIR
from utility_jax.baselines.rice import RICE
from utility_jax.baselines.sil import SIL

METHODS = {"continued": Continued, "rice": RICE, "sil": SIL, "lir": LIR}
"""Improvement methods by name."""

ALIASES = {"sac": "continued", "sac-continued": "continued", "sac_continued": "continued",
           "td3-continued": "continued", "ppo-continued": "continued"}
"""Other accepted names."""

METHOD_ALGOS: dict[str, tuple[str, ...]] = {name: cls.algos for name, cls in METHODS.items()}
"""Agent algorithms each method is implemented for (``sac``, ``td3``, ``ppo``)."""


def method_names() -> list[str]:
    """Canonical method names."""
    return sorted(METHODS)


def supported_algos(method: str) -> tuple[str, ...]:
    """The agent algorithms ``method`` (a name or an alias) is implemented for."""
    return METHOD_ALGOS[ALIASES.get(method, method)]


def make_improver(method: str, env, budget_cfg: BudgetConfig, method_cfg: Any = None):
    """The improver object of ``method`` (``init``, ``chunk``, ``default_hparams``, ``core``: the
    learner of the agent's algorithm). ValueError for an unknown method or one not implemented
    for the agent's algorithm."""
    name = ALIASES.get(method, method)
    if name not in METHODS:
        raise ValueError(f"unknown improvement method {method!r}; choose one of "
                         f"{', '.join(method_names() + sorted(ALIASES))}")
    cls = METHODS[name]
    budget_cfg.validate()
    if budget_cfg.algo not in cls.algos:
        raise ValueError(f"improvement method {method!r} is not implemented for a "
                         f"{budget_cfg.algo.upper()} agent (only for {', '.join(cls.algos)})")
    return cls(env, budget_cfg) if method_cfg is None else cls(env, budget_cfg, method_cfg)


def improve_with(method: str, agent_state: Any, env, budget_cfg: BudgetConfig,
                 key: jax.Array, *, method_cfg: Any = None, hp: Any = None,
                 method_hp: Any = None):
    """Improve the agent ``agent_state`` with ``method`` for ``budget_cfg.env_steps`` env steps,
    using the agent's own algorithm. Returns ``(final ImproveState, metrics)`` with ``metrics`` =
    ``{"start": evaluation of the agent, "explain": the method's explanation diagnostics (RICE;
    else {}), "chunks": per-chunk metrics stacked on a leading axis, "final": the last chunk's
    evaluation}``.

    ``hp`` are the agent algorithm's scalars (``SACHParams`` / ``TD3HParams`` / ``PPOHParams``:
    learning rates, reward scale, ...) used for the improvement: pass the agent's (default: the
    algorithm's defaults). ``method_hp`` are the method's sweepable scalars (default: the
    method's defaults).
    """
    imp = make_improver(method, env, budget_cfg, method_cfg)
    mhp = imp.default_hparams() if method_hp is None else method_hp
    hp = imp.agent_hparams(hp)
    core = imp.core
    k_init, k_start = jax.random.split(key)
    start = core.evaluate(core.actor(agent_state), k_start)
    state, explain = imp.init(agent_state, k_init, hp, mhp)
    state, chunks = jax.lax.scan(lambda s, _: imp.chunk(s, hp, mhp), state, None,
                                 length=budget_cfg.num_chunks)
    final = {k: chunks[k][-1] for k in ("eval_return", "eval_return_std", "env_steps",
                                        "explain_env_steps")}
    return state, {"start": start, "explain": explain, "chunks": chunks, "final": final}
