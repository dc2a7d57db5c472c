"""The agent's own algorithm as the fine-tuning baselines drive it: one *learner* per base agent.

"The baselines that fine-tune the agent use the agent's own algorithm" (issue 7): RICE, SIL and
LIR continue the agent's whole training state with the algorithm that trained it, plus their own
ingredients. A learner is the algorithm-specific part of that, behind one small protocol, so that
each method's own logic (critical-state restarts and RND; the SIL buffer and losses; the LIR
intrinsic reward and its meta-gradient) is written once:

* off-policy agents (``SACLearner``, ``TD3Learner``): a train step is one vector env step with
  the agent's exploration policy (``act_and_step``: transition inserted into the agent's replay
  buffer) followed by G gradient updates of the agent's algorithm on uniform batches of that
  buffer (``learn``: any ``reward_fn`` applied at sample time, an optional ``after_update`` hook
  after each update, e.g. SIL's or LIR's extra step);
* PPO (``PPOLearner``): a train step is one PPO iteration: a rollout of ``unroll_length`` steps
  (``rollout``, with an optional per-step hook that may replace the env state after the step,
  e.g. RICE's critical-state restarts, or record the step, e.g. SIL's episode store) followed by
  the agent's update (``update``: observation statistics, GAE on ``reward_fn`` of the rollout,
  clipped-surrogate epochs).

Every learner also gives the agent object (``agent``), its default sweepable scalars, its actor
(``actor(ts)``, what ``evaluate`` and the black-box policy need) and ``evaluate`` (the agent's own
deterministic ground-truth evaluation, the one "<agent> continued" is evaluated with).
``learner_for(agent_cfg, env)`` picks the learner from the type of the agent's config.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from utility_jax.agents.common import transition
from utility_jax.agents.ppo import (
    PPO,
    PPOConfig,
    PPOHParams,
    Rollout,
    normal_log_prob,
    obs_stats_update,
)
from utility_jax.agents.replay import ReplayBuffer, buffer_insert, buffer_sample
from utility_jax.agents.sac import RewardFn, SACHParams, identity_reward, policy_sample, sac_update
from utility_jax.agents.td3 import TD3, TD3Config, TD3HParams
from utility_jax.agents.train import SAC, SACConfig

AfterUpdate = Callable[[Any, Any, Any, Any, jax.Array], tuple[Any, Any, Any, dict]]
"""``after_update(params, opt, extra, batch, key) -> (params, opt, extra, metrics)``."""


def _env_step(env, env_state, action):
    return jax.vmap(env.step)(env_state, action)


@dataclasses.dataclass(frozen=True)
class SACLearner:
    """SAC (``utility_jax.agents.train``): stochastic tanh-Gaussian exploration, G SAC updates."""

    cfg: SACConfig
    env: Any

    algo = "sac"

    @property
    def agent(self) -> SAC:
        """The SAC agent object with the agent's configuration."""
        return SAC(self.cfg, self.env)

    @property
    def nets(self):
        """The SAC modules."""
        return self.agent.nets

    def default_hparams(self) -> SACHParams:
        """Default SAC scalars."""
        return SACHParams()

    def actor(self, ts):
        """The actor parameters of a train state."""
        return ts.params.actor

    def evaluate(self, actor, key: jax.Array) -> dict:
        """The agent's deterministic ground-truth evaluation (``tanh(mean)``)."""
        return self.agent.evaluate(actor, key)

    def act_and_step(self, ts, key: jax.Array, hp: Any = None):
        """Stochastic action of the current policy in every env and the resulting env states.

        Returns ``(action [N, A], log_prob [N], next_state, buffer)`` with the transition already
        inserted into the replay buffer (ground-truth env reward, true next observation,
        ``1 - terminated``)."""
        del hp
        action, logp = policy_sample(self.nets, ts.params.actor, ts.env_state.obs, key)
        next_state = _env_step(self.env, ts.env_state, action)
        buffer = buffer_insert(ts.buffer, transition(ts.env_state, action, next_state))
        return action, logp, next_state, buffer

    def learn(self, ts, buffer: ReplayBuffer, key: jax.Array, hp: SACHParams,
              reward_fn: RewardFn = identity_reward, reward_params: Any = None,
              after_update: AfterUpdate | None = None, extra: Any = None):
        """``grad_updates_per_step`` SAC updates (``lax.scan``) on uniform batches of ``buffer``,
        from ``ts.params`` / ``ts.opt``. Returns ``(ts with the new params and optimiser states,
        extra, metrics averaged over the updates)``."""
        nets = self.nets

        def update(carry, k):
            params, opt, extra = carry
            k_s, k_u, k_a = jax.random.split(k, 3)
            batch = buffer_sample(buffer, k_s, self.cfg.batch_size)
            params, opt, m = sac_update(nets, params, opt, batch, k_u, hp, reward_fn,
                                        reward_params)
            if after_update is not None:
                params, opt, extra, m2 = after_update(params, opt, extra, batch, k_a)
                m = {**m, **m2}
            return (params, opt, extra), m

        (params, opt, extra), m = jax.lax.scan(
            update, (ts.params, ts.opt, extra),
            jax.random.split(key, self.cfg.grad_updates_per_step))
        return ts._replace(params=params, opt=opt), extra, jax.tree_util.tree_map(jnp.mean, m)


@dataclasses.dataclass(frozen=True)
class TD3Learner:
    """TD3 (``utility_jax.agents.td3``): ``clip(mu(s) + exploration_noise N(0, 1), -1, 1)``
    exploration, G TD3 updates with the policy delay (actor and targets on every
    ``policy_delay``-th update, counted by the state's ``updates``)."""

    cfg: TD3Config
    env: Any

    algo = "td3"

    @property
    def agent(self) -> TD3:
        """The TD3 agent object with the agent's configuration."""
        return TD3(self.cfg, self.env)

    @property
    def nets(self):
        """The TD3 modules."""
        return self.agent.nets

    def default_hparams(self) -> TD3HParams:
        """Default TD3 scalars."""
        return TD3HParams()

    def actor(self, ts):
        """The actor parameters of a train state."""
        return ts.params.actor

    def evaluate(self, actor, key: jax.Array) -> dict:
        """The agent's deterministic ground-truth evaluation (``mu(s)``)."""
        return self.agent.evaluate(actor, key)

    def act_and_step(self, ts, key: jax.Array, hp: TD3HParams):
        """Exploration action in every env and the resulting env states; returns ``(action,
        zeros [N] (no log-probability), next_state, buffer)`` with the transition inserted."""
        action = self.agent.act(ts.params.actor, ts.env_state.obs, key,
                                exploration_noise=hp.exploration_noise)
        next_state = _env_step(self.env, ts.env_state, action)
        buffer = buffer_insert(ts.buffer, transition(ts.env_state, action, next_state))
        return action, jnp.zeros(action.shape[:1], jnp.float32), next_state, buffer

    def learn(self, ts, buffer: ReplayBuffer, key: jax.Array, hp: TD3HParams,
              reward_fn: RewardFn = identity_reward, reward_params: Any = None,
              after_update: AfterUpdate | None = None, extra: Any = None):
        """``grad_updates_per_step`` TD3 updates on uniform batches of ``buffer`` from
        ``ts.params`` / ``ts.opt`` / ``ts.updates``, with the policy-delay schedule of
        ``TD3.train_step`` (static groups of ``policy_delay`` updates when it divides G, else a
        ``lax.cond`` on the counter). Returns ``(ts with new params, optimiser states and update
        counter, extra, metrics)``; ``actor_loss`` is averaged over the delayed updates only. With
        ``identity_reward`` and no hook, ``act_and_step`` + ``learn`` with the keys of
        ``TD3.train_step`` is exactly that train step (tested)."""
        params, opt, n, extra, metrics = self.agent.updates(
            ts.params, ts.opt, ts.updates, buffer, key, hp, reward_params, reward_fn,
            after_update, extra)
        return ts._replace(params=params, opt=opt, updates=n), extra, metrics


@dataclasses.dataclass(frozen=True)
class PPOLearner:
    """PPO (``utility_jax.agents.ppo``): one train step is one iteration (rollout of
    ``unroll_length`` vector steps with the stochastic policy, then the agent's update).

    ``reward_fn`` is the training reward of the update (``reward_params`` passed to
    ``update``), e.g. RICE's ``r + 0.01 * bonus`` or LIR's ``r + w * r_in``."""

    cfg: PPOConfig
    env: Any
    reward_fn: RewardFn = identity_reward

    algo = "ppo"

    @property
    def agent(self) -> PPO:
        """The PPO agent object with the agent's configuration and ``reward_fn``."""
        return PPO(self.cfg, self.env, self.reward_fn)

    def default_hparams(self) -> PPOHParams:
        """Default PPO scalars."""
        return PPOHParams()

    def actor(self, ts):
        """The policy parameters and observation statistics of a train state (``PPOActor``)."""
        return self.agent.actor_params(ts)

    def evaluate(self, actor, key: jax.Array) -> dict:
        """The agent's deterministic ground-truth evaluation (``tanh(loc)``)."""
        return self.agent.evaluate(actor, key)

    def rollout(self, ts, key: jax.Array, hook: Callable | None = None, hook_carry: Any = None):
        """``unroll_length`` vector env steps of the stochastic policy from ``ts.env_state``.

        ``hook(hook_carry, state, u, next_state, key) -> (next_state, hook_carry)``, if given,
        runs after every step (it sees the row's step before any change and may replace the env
        state the next step starts from). Returns ``(env_state, Rollout [T, N], hook_carry)``;
        the rollout rows are those of the env step itself (reward, true next observation,
        termination and end flags)."""
        agent = self.agent
        stats = ts.obs_stats

        def step(carry, k):
            state, hc = carry
            k_a, k_h = jax.random.split(k)
            loc, scale = agent.policy_net.apply(ts.params.policy, agent.normalize(stats, state.obs))
            u = loc + scale * jax.random.normal(k_a, loc.shape, loc.dtype)
            nxt = _env_step(self.env, state, jnp.tanh(u))
            row = Rollout(state.obs, u, normal_log_prob(u, loc, scale), nxt.reward,
                          nxt.info["next_obs"], nxt.info["terminated"], nxt.done,
                          nxt.info["last_return"])
            if hook is not None:
                nxt, hc = hook(hc, state, u, nxt, k_h)
            return (nxt, hc), row

        (env_state, hc), ro = jax.lax.scan(step, (ts.env_state, hook_carry),
                                           jax.random.split(key, self.cfg.unroll_length))
        return env_state, ro, hc

    def statistics(self, ts, ro: Rollout):
        """The observation statistics after folding in the rollout (as ``PPO.learn``)."""
        if self.cfg.normalize_observations:
            return obs_stats_update(ts.obs_stats, ro.obs)
        return ts.obs_stats

    def update(self, ts, env_state, ro: Rollout, key: jax.Array, hp: PPOHParams,
               reward_params: Any = None):
        """The agent's update on a rollout (``PPO.learn``: observation statistics, GAE of
        ``reward_fn``, ``update_epochs`` x ``num_minibatches`` clipped-surrogate steps) and the
        advance of the counters, exactly as ``PPO.iteration`` after its rollout. Returns
        ``(ts, metrics)``."""
        return self.agent.learn(ts, env_state, ro, key, hp, reward_params)


LEARNERS = {SACConfig: SACLearner, TD3Config: TD3Learner, PPOConfig: PPOLearner}
"""Agent config class -> learner class."""


def algo_of(agent_cfg: Any) -> str:
    """``sac``, ``td3`` or ``ppo`` for an agent config (TypeError for anything else)."""
    for cfg_cls, learner in LEARNERS.items():
        if isinstance(agent_cfg, cfg_cls):
            return learner.algo
    raise TypeError(f"not a base-agent config: {type(agent_cfg).__name__} (SACConfig, TD3Config "
                    "or PPOConfig)")


def learner_for(agent_cfg: Any, env: Any, reward_fn: RewardFn | None = None):
    """The learner of the agent whose config is ``agent_cfg`` (a ``reward_fn`` only for PPO,
    whose update takes it from the learner; the off-policy learners take it per ``learn``)."""
    learner = LEARNERS[type(agent_cfg)] if type(agent_cfg) in LEARNERS else None
    if learner is None:
        algo_of(agent_cfg)  # subclasses, or a TypeError saying what is expected
        learner = next(v for k, v in LEARNERS.items() if isinstance(agent_cfg, k))
    if learner is PPOLearner and reward_fn is not None:
        return PPOLearner(agent_cfg, env, reward_fn)
    return learner(agent_cfg, env)
