"""The "<agent> continued" control that every improvement method must beat.

The agent's own algorithm (SAC, TD3 or PPO) on the ground-truth reward r from the agent's full
state (networks, targets, temperature, optimiser states, replay buffer or observation statistics,
env states) for the same improvement budget of env steps as every other method: exactly the
agent's own ``train_step`` (PPO: ``iteration``) run further, with a fresh run key.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from utility_jax.baselines.common import BudgetConfig, FineTuner, ImproveState, start_state


@dataclasses.dataclass(frozen=True)
class Continued(FineTuner):
    """"<agent> continued" (pure ``init`` / ``chunk``): a thin layer over the agent's train step;
    for SAC, TD3 and PPO agents."""

    env: Any
    budget: BudgetConfig
    cfg: Any = None
    """Unused (no method-specific configuration)."""

    name = "continued"

    def default_hparams(self) -> tuple:
        """No method-specific scalars."""
        return ()

    def init(self, agent_state: Any, key: jax.Array, hp: Any = None, mhp: Any = ()):
        """The agent's state with a fresh run key."""
        del hp, mhp
        self.budget.validate()
        return start_state(agent_state, key), {}

    def chunk(self, st: ImproveState, hp: Any = None, mhp: Any = ()):
        """``steps_per_chunk`` plain train steps of the agent's algorithm (PPO: iterations), then
        the common evaluation."""
        del mhp
        hp = self.agent_hparams(hp)
        agent = self.core.agent
        step = agent.iteration if self.algo == "ppo" else agent.train_step

        def train_step(s: ImproveState):
            ts, m = step(s.ts, hp)
            return s._replace(ts=ts), m

        return self.run_chunk(train_step, st)
