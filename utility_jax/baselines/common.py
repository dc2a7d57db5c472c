"""Pieces shared by the baselines: the common improvement budget, the state every method carries,
and the learner building blocks (one vector env step, G gradient updates of the agent's own
algorithm) that each method's own pure train step is composed from.

Every method starts from the agent's whole train state (SAC: actor, twin critic, target critic,
temperature, their Adam states; TD3: actor, twin critic, both targets, Adam states and the update
counter; PPO: policy, value, Adam state, observation statistics; plus the env states and, for the
off-policy agents, the replay buffer) and continues it with the agent's own algorithm
(``utility_jax.baselines.learners``). Off-policy methods continue the agent's replay buffer: the
improvement stage's transitions are added to it, so every method learns from the same data the
agent left plus what it collects itself (see ``docs/baselines.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from utility_jax.agents.replay import ReplayBuffer
from utility_jax.agents.sac import RewardFn, SACHParams
from utility_jax.agents.train import SAC, SACConfig, TrainState
from utility_jax.baselines.learners import SACLearner, algo_of, learner_for
from utility_jax.errors import BudgetError


@dataclasses.dataclass(frozen=True)
class BudgetConfig:
    """The improvement budget and evaluation protocol, identical for every method."""

    env_steps: int = 102_400
    """Env steps of the improvement stage (the learner's own interaction with the task), the same
    for every method. Must be a positive multiple of the agent config's ``steps_per_env_chunk``
    (SAC/TD3: ``steps_per_chunk * num_envs``; PPO: ``iterations_per_chunk * num_envs *
    unroll_length``). Env steps a method spends on its own explanation before improving (RICE's
    mask-network training and its first critical-state rollouts) are counted and reported
    separately as ``explain_env_steps``."""
    sac: Any = SACConfig()
    """The agent's configuration: ``SACConfig``, ``TD3Config`` or ``PPOConfig`` (the field keeps
    its historical name; ``agent`` is an alias). It selects the algorithm the methods fine-tune
    with. Its sizes (networks, ``num_envs``, batch and update sizes, ``buffer_size``) must be those
    the agent was trained with, since the improvement stage continues the agent's state; its
    chunking (``steps_per_chunk`` / ``iterations_per_chunk``) and ``eval_episodes`` set the
    chunking and the evaluation of the improvement stage. ``total_env_steps`` and
    ``learning_starts`` belong to the agent's run and are ignored here."""

    @property
    def agent(self) -> Any:
        """The agent's configuration (``sac``)."""
        return self.sac

    @property
    def algo(self) -> str:
        """``sac``, ``td3`` or ``ppo``: the algorithm of the agent's configuration."""
        return algo_of(self.sac)

    @property
    def steps_per_step(self) -> int:
        """Env steps of one train step (SAC/TD3: ``num_envs``; PPO: one iteration)."""
        if self.algo == "ppo":
            return self.sac.steps_per_iteration
        return self.sac.num_envs

    @property
    def steps_per_chunk(self) -> int:
        """Train steps (SAC/TD3) or iterations (PPO) of one chunk."""
        if self.algo == "ppo":
            return self.sac.iterations_per_chunk
        return self.sac.steps_per_chunk

    @property
    def steps_per_env_chunk(self) -> int:
        """Env steps of one chunk."""
        return self.steps_per_chunk * self.steps_per_step

    @property
    def num_chunks(self) -> int:
        """Chunks of the improvement stage (one deterministic evaluation after each)."""
        return self.env_steps // self.steps_per_env_chunk

    def validate(self) -> "BudgetConfig":
        """Raise BudgetError, saying what to change, when the budget cannot be run as given."""
        per = self.steps_per_env_chunk
        if per < 1:
            raise BudgetError(f"env steps per chunk must be >= 1, got {per}")
        if self.env_steps < per or self.env_steps % per:
            n = max(1, round(self.env_steps / per))
            raise BudgetError(
                f"env_steps={self.env_steps} must be a positive multiple of the env steps of one "
                f"chunk = {per}; e.g. env_steps={n * per}")
        if self.sac.eval_episodes < 1:
            raise BudgetError(f"eval_episodes must be >= 1, got {self.sac.eval_episodes}")
        return self


class ImproveState(NamedTuple):
    """State of an improvement run: the learner's train state plus the method's own state."""

    ts: Any
    """The learner (the agent's ``TrainState`` / ``TD3TrainState`` / ``PPOTrainState``, with a
    fresh run key)."""
    method: Any
    """Method-specific pytree (RND, mask network and critical-state pool, SIL buffer, LIR's
    intrinsic reward and extrinsic critic; ``()`` for the "<agent> continued" control)."""
    start_env_steps: jax.Array
    """int32: ``ts.env_steps`` when the improvement stage started (the agent's budget)."""
    explain_env_steps: jax.Array
    """int32: env steps the method spent on its own explanation (RICE), 0 otherwise."""


class FineTuner:
    """Mixin of the improvement methods (dataclasses with ``env`` and ``budget``): the learner of
    the agent's algorithm, chosen by the type of ``budget.sac``."""

    env: Any
    budget: BudgetConfig

    algos: tuple[str, ...] = ("sac", "td3", "ppo")
    """Agent algorithms the method is implemented for."""

    @property
    def algo(self) -> str:
        """The agent's algorithm (``sac``, ``td3``, ``ppo``)."""
        return self.budget.algo

    @property
    def core(self):
        """The learner of the agent's algorithm (``utility_jax.baselines.learners``)."""
        if self.algo not in self.algos:
            raise ValueError(f"{type(self).__name__} is not implemented for a "
                             f"{self.algo.upper()} agent (only {', '.join(self.algos)})")
        return learner_for(self.budget.sac, self.env)

    @property
    def sac(self):
        """The agent object (SAC, TD3 or PPO) with the agent's configuration (historical name)."""
        return self.core.agent

    def agent_hparams(self, hp: Any = None) -> Any:
        """``hp``, or the agent algorithm's default scalars when None."""
        return self.core.default_hparams() if hp is None else hp

    def run_chunk(self, train_step: Callable, st: "ImproveState", extra_last: tuple[str, ...] = ()):
        """``budget.steps_per_chunk`` train steps ``train_step(st) -> (st, metrics)``
        (``lax.scan``), then the common evaluation (``finish_chunk``)."""
        st, m = jax.lax.scan(lambda s, _: train_step(s), st, None,
                             length=self.budget.steps_per_chunk)
        return finish_chunk(self.core, st, dict(m), extra_last)


def start_state(agent_state: Any, key: jax.Array, method: Any = (),
                explain_env_steps: int | jax.Array = 0) -> ImproveState:
    """The improvement state that starts from the agent's train state with run key ``key``."""
    ts = agent_state._replace(key=jnp.asarray(key))
    return ImproveState(ts, method, jnp.asarray(agent_state.env_steps, jnp.int32),
                        jnp.asarray(explain_env_steps, jnp.int32))


def env_step(sac: SAC, env_state, action):
    """One vector env step (``jax.vmap(env.step)``)."""
    return jax.vmap(sac.env.step)(env_state, action)


def act_and_step(sac: SAC, ts: TrainState, key: jax.Array):
    """SAC: ``SACLearner.act_and_step`` (kept for existing callers)."""
    return SACLearner(sac.cfg, sac.env).act_and_step(ts, key)


def sac_updates(sac: SAC, params, opt, buffer: ReplayBuffer, key: jax.Array, hp: SACHParams,
                reward_fn: RewardFn, reward_params: Any = None,
                after_update: Callable | None = None, extra: Any = None):
    """SAC: ``SACLearner.learn`` on ``(params, opt)``; returns ``(params, opt, extra, metrics)``
    (kept for existing callers)."""
    ts = TrainState(params, opt, buffer, None, None, None, None)
    ts, extra, m = SACLearner(sac.cfg, sac.env).learn(ts, buffer, key, hp, reward_fn,
                                                      reward_params, after_update, extra)
    return ts.params, ts.opt, extra, m


def tree_select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise select between two pytrees of equal structure with a per-row predicate.

    ``pred`` has the leading (batch) shape of the leaves, e.g. ``[N]`` for batched env states; it
    is broadcast over the trailing axes of each leaf. Typed PRNG key leaves are supported.
    """

    def sel(x, y):
        x, y = jnp.asarray(x), jnp.asarray(y)
        is_key = jax.dtypes.issubdtype(y.dtype, jax.dtypes.prng_key)
        if is_key:
            impl = jax.random.key_impl(y)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        p = jnp.reshape(pred, pred.shape + (1,) * (y.ndim - pred.ndim))
        out = jnp.where(p, x, y)
        return jax.random.wrap_key_data(out, impl=impl) if is_key else out

    return jax.tree_util.tree_map(sel, on_true, on_false)


def finish_chunk(core: Any, st: ImproveState, m: dict, extra_last: tuple[str, ...] = ()):
    """Average per-step metrics ``m`` over the chunk, evaluate the actor, add the env-step counts.

    ``core`` is a learner (``learners.SACLearner``, ...) or a SAC / TD3 agent object; the
    evaluation is the agent's own deterministic one. Metrics named in ``extra_last`` (and
    ``train_return``) keep their last value instead of the chunk mean. Returns ``(state with
    advanced key, metrics)``.
    """
    metrics = jax.tree_util.tree_map(jnp.mean, m)
    for name in ("train_return",) + tuple(extra_last):
        if name in m:
            metrics[name] = m[name][-1]
    key, k_eval = jax.random.split(st.ts.key)
    st = st._replace(ts=st.ts._replace(key=key))
    actor = core.actor(st.ts) if hasattr(core, "actor") else st.ts.params.actor
    metrics.update(core.evaluate(actor, k_eval))
    metrics["env_steps"] = st.ts.env_steps - st.start_env_steps
    metrics["explain_env_steps"] = st.explain_env_steps
    return st, metrics


def step_metrics(next_state, m: dict) -> dict:
    """Per-step metrics shared by every off-policy method (as ``SAC.train_step`` reports them)."""
    m = dict(m)
    m["train_return"] = jnp.mean(next_state.info["last_return"])
    m["env_reward"] = jnp.mean(next_state.reward)
    return m


def advance(ts: Any, key, params, opt, buffer, env_state, num_envs: int) -> Any:
    """The learner's state after one off-policy train step (other fields, e.g. TD3's update
    counter, as in ``ts``)."""
    return ts._replace(params=params, opt=opt, buffer=buffer, env_state=env_state, key=key,
                       step=ts.step + 1, env_steps=ts.env_steps + num_envs)
