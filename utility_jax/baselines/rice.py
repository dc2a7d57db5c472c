"""RICE (Cheng et al., ICML 2024): refine the agent from a mixture of default initial states and
critical states found by its mask-network explanation, with an RND exploration bonus.

1. **Explanation** (``rice_explain``): train the mask network of the agent
   (``utility_jax.baselines.mask_net``); roll the agent out from ``pool_size`` fresh initial
   states, score every step with the importance P(not blind | s_t), and keep the most important
   step of each trajectory: its full env state (physics, observation, step counter, delay
   accumulator), observation and the agent's action there form the initial critical-state pool.
2. **Refinement** (``RICE``): fine-tuning of the agent **with its own algorithm** (SAC, TD3 or
   PPO, chosen by the agent config in ``BudgetConfig.sac``) on ``r + 0.01 * RND bonus``. Whenever
   an episode of a training env ends, the next episode starts, with probability ``reset_prob``
   (p = 0.5), from a critical state drawn uniformly from the pool, restored exactly (the rest of
   that episode is the remaining ``T - t`` steps, and the delayed-reward accumulator continues
   where the original trajectory left it); otherwise from the env's normal initial distribution
   (its auto-reset). RICE's Algorithm 2 finds the critical state of a fresh rollout of the current
   policy at each reset; here the training episodes themselves are those rollouts: every episode
   that started from the initial distribution is scored by the (fixed) mask network as it runs, and
   when it ends its most important state replaces the oldest entry of the pool. So the critical
   states always come from recent fresh trajectories of the current policy and cost no extra env
   steps.

   * SAC / TD3 (off-policy): one train step = one vector env step of the agent's exploration
     policy (restarts applied to the envs whose episode ended), one RND predictor step on the
     states just reached, then the agent's G updates on the continued replay buffer with the
     bonus applied at sample time (current predictor, normalised per batch).
   * PPO (RICE's own setting, on-policy): one train step = one PPO iteration; the restarts happen
     inside the rollout (the next rollout step starts from the restored state; GAE is cut at the
     episode end as usual), the bonus of every rollout transition is computed with the predictor
     as it was during the rollout (normalised over the rollout batch), then the RND predictor
     steps on the rollout's next states and the agent's PPO update runs on
     ``r + 0.01 * bonus``. The RND inputs are whitened with the agent's running observation
     statistics (no replay buffer).

``critical_pairs`` exports the explanation's critical states as state-action pairs (obs [K, O],
actions [K, A]), the same format as UTILITY's misleading set C, for the "RICE + constraint"
fidelity variant.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from utility_jax.agents.ppo import PPOTrainState
from utility_jax.baselines.common import (
    BudgetConfig,
    FineTuner,
    ImproveState,
    advance,
    start_state,
    step_metrics,
    tree_select,
)
from utility_jax.baselines.learners import PPOLearner
from utility_jax.baselines.mask_net import (
    MaskConfig,
    MaskHParams,
    MaskParams,
    agent_action,
    importance,
    mask_fidelity,
    train_mask,
)
from utility_jax.baselines.rnd import (
    RNDConfig,
    RNDHParams,
    RNDState,
    bonus_reward_fn,
    rnd_init,
    rnd_update,
    whitening_from_rows,
)
from utility_jax.envs.snapshot import index_state, restore

KEEP_LIVE_INFO = ("last_return", "last_length", "episodes_done")
"""``state.info`` keys kept from the live env (cross-episode bookkeeping) when a critical state is
restored; every other field comes from the stored state, and ``info["rng"]`` gets a fresh key."""


@dataclasses.dataclass(frozen=True)
class RICEConfig:
    """Static configuration of RICE."""

    mask: MaskConfig = MaskConfig()
    """The mask network and its PPO training."""
    rnd: RNDConfig = RNDConfig()
    """The RND exploration bonus."""
    pool_size: int = 256
    """Critical states kept in the pool (K). The explanation fills it from K fresh trajectories
    of the agent (K * episode_length env steps, counted in ``explain_env_steps``)."""
    refresh_pool: bool = True
    """During refinement, push the critical state of every finished episode that started from the
    initial distribution into the pool (ring, oldest replaced). False: keep the explanation's
    pool fixed."""
    fidelity_episodes: int = 16
    """Episodes of the mask-fidelity diagnostic (agent vs masked agent return) after training."""

    def validate(self) -> "RICEConfig":
        """Raise ValueError for an impossible configuration."""
        self.mask.validate()
        if self.pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {self.pool_size}")
        return self


class RICEHParams(NamedTuple):
    """Sweepable scalars of RICE."""

    reset_prob: Any = 0.5
    """p: probability that an episode starts from a critical state instead of the initial
    distribution."""
    mask: MaskHParams = MaskHParams()
    """Mask-network training scalars (learning rate, blinding bonus alpha, ...)."""
    rnd: RNDHParams = RNDHParams()
    """RND scalars (predictor learning rate, bonus weight 0.01)."""


class CriticalPool(NamedTuple):
    """Ring of K critical states."""

    state: Any
    """Batched env states [K] (full snapshots: physics, obs, counters, delay accumulator, rng)."""
    obs: jax.Array
    """[K, O] observation of each critical state."""
    action: jax.Array
    """[K, A] action the policy took there."""
    importance: jax.Array
    """[K] its importance P(not blind)."""
    step: jax.Array
    """[K] int32 time step of the critical state within its episode."""
    pos: jax.Array
    """int32: next ring row to write."""
    size: jax.Array
    """int32: filled rows."""


class CriticalTracker(NamedTuple):
    """Per-env running arg max of the importance along the current episode."""

    state: Any
    """Batched env states [N]: the most important state so far."""
    action: jax.Array
    """[N, A] the action taken there."""
    importance: jax.Array
    """[N] its importance (-inf before the first tracked step)."""
    step: jax.Array
    """[N] int32 its time step."""
    from_rho: jax.Array
    """[N] 1.0 if the current episode started from the initial distribution (tracked), else 0."""


class RICEExplanation(NamedTuple):
    """RICE's explanation of the agent."""

    mask_params: MaskParams
    pool: CriticalPool
    """Critical states of ``pool_size`` fresh trajectories of the agent."""
    metrics: dict
    """Mask training curves (per iteration) and the fidelity diagnostic."""


class RICEMethod(NamedTuple):
    """RICE's part of the improvement state."""

    mask_params: MaskParams
    pool: CriticalPool
    tracker: CriticalTracker
    rnd: RNDState


def critical_pairs(pool: CriticalPool) -> tuple[jax.Array, jax.Array]:
    """The pool's critical states as state-action pairs (obs [K, O], action [K, A]), the format of
    UTILITY's misleading set C, e.g. for ``utility_jax.explain.cost.make_cost``."""
    return pool.obs, pool.action


def tracker_init(env_state, action_size: int, from_rho: jax.Array) -> CriticalTracker:
    """An empty tracker for the batched ``env_state`` (``from_rho`` [N]: which envs to track)."""
    n = env_state.obs.shape[0]
    return CriticalTracker(env_state, jnp.zeros((n, action_size), jnp.float32),
                           jnp.full((n,), -jnp.inf, jnp.float32), jnp.zeros((n,), jnp.int32),
                           jnp.asarray(from_rho, jnp.float32))


def track(tracker: CriticalTracker, env_state, action: jax.Array,
          imp: jax.Array) -> CriticalTracker:
    """Record (state, action) of tracked envs whose importance beats their episode's best."""
    better = (tracker.from_rho > 0) & (imp > tracker.importance)
    return CriticalTracker(
        tree_select(better, env_state, tracker.state),
        jnp.where(better[:, None], action, tracker.action),
        jnp.where(better, imp, tracker.importance),
        jnp.where(better, env_state.info["steps"], tracker.step).astype(jnp.int32),
        tracker.from_rho)


def pool_from_tracker(tracker: CriticalTracker) -> CriticalPool:
    """A full pool holding the tracker's best states (one per env)."""
    n = tracker.importance.shape[0]
    return CriticalPool(tracker.state, tracker.state.obs, tracker.action, tracker.importance,
                        tracker.step, jnp.zeros((), jnp.int32), jnp.asarray(n, jnp.int32))


def pool_push(pool: CriticalPool, tracker: CriticalTracker, push: jax.Array) -> CriticalPool:
    """Write the tracked best states of the envs where ``push`` [N] into the ring (oldest first
    overwritten). Envs whose tracker saw no step are never pushed."""
    k = pool.importance.shape[0]
    push = push & jnp.isfinite(tracker.importance)
    rank = jnp.cumsum(push.astype(jnp.int32)) - 1
    idx = jnp.where(push, (pool.pos + rank) % k, k)  # k: out of range, dropped

    def put(dst, src):
        return dst.at[idx].set(src.astype(dst.dtype), mode="drop")

    def put_leaf(dst, src):
        if jax.dtypes.issubdtype(jnp.asarray(dst).dtype, jax.dtypes.prng_key):
            data = put(jax.random.key_data(dst), jax.random.key_data(src))
            return jax.random.wrap_key_data(data, impl=jax.random.key_impl(dst))
        return put(dst, src)

    n_push = jnp.sum(push.astype(jnp.int32))
    return CriticalPool(
        jax.tree_util.tree_map(put_leaf, pool.state, tracker.state),
        put(pool.obs, tracker.state.obs), put(pool.action, tracker.action),
        put(pool.importance, tracker.importance), put(pool.step, tracker.step),
        ((pool.pos + n_push) % k).astype(jnp.int32),
        jnp.minimum(pool.size + n_push, k).astype(jnp.int32))


def restore_critical(live_state, pool: CriticalPool, idx: jax.Array, use: jax.Array,
                     keys: jax.Array):
    """Replace the envs where ``use`` [N] by the restored pool entries ``idx`` [N].

    The restored state is the stored snapshot exactly (``utility_jax.envs.snapshot.restore``) with
    a fresh auto-reset key from ``keys`` [N] and the live env's cross-episode bookkeeping
    (``KEEP_LIVE_INFO``); elsewhere the live state is unchanged."""
    cand = restore(index_state(pool.state, idx), keys)
    info = dict(cand.info)
    for name in KEEP_LIVE_INFO:
        if name in info:
            info[name] = live_state.info[name]
    cand = cand.replace(info=info)
    return tree_select(use, cand, live_state)


def critical_rollout(env, agent: Any, actor_params, mask_params, key: jax.Array,
                     n: int, mask_cfg: MaskConfig = MaskConfig()) -> CriticalPool:
    """The critical state of each of ``n`` fresh trajectories of the agent: roll out
    ``episode_length`` steps, keep the most important step of each first episode.

    ``agent``: ``SACNets`` or a base-agent object (see ``mask_net.agent_action``)."""
    k_env, k_run = jax.random.split(key)
    s0 = jax.vmap(env.reset)(jax.random.split(k_env, n))
    tr = tracker_init(s0, env.action_size, jnp.ones(n))

    def step(carry, k):
        state, tr = carry
        a = agent_action(agent, actor_params, state.obs, k, mask_cfg.deterministic_agent)
        tr = track(tr, state, a, importance(mask_cfg, mask_params, state.obs))
        nxt = jax.vmap(env.step)(state, a)
        tr = tr._replace(from_rho=tr.from_rho * (1.0 - nxt.done))  # first episode only
        return (nxt, tr), None

    (_, tr), _ = jax.lax.scan(step, (s0, tr), jax.random.split(k_run, env.episode_length))
    return pool_from_tracker(tr)


def rice_explain(env, agent: Any, actor_params, key: jax.Array,
                 cfg: RICEConfig = RICEConfig(), hp: RICEHParams = RICEHParams()
                 ) -> RICEExplanation:
    """Mask network of the agent plus the critical states of ``pool_size`` fresh trajectories.

    ``agent``: ``SACNets`` (with SAC actor parameters) or a base-agent object of any algorithm
    (with ``actor_params(agent, ts)``); see ``mask_net.agent_action``.

    Env steps spent: ``cfg.mask.env_steps + cfg.pool_size * env.episode_length`` (see
    ``explain_env_steps``); the fidelity diagnostic's episodes are evaluation, not counted."""
    cfg.validate()
    k_mask, k_pool, k_fid = jax.random.split(key, 3)
    mask_params, curves = train_mask(env, agent, actor_params, k_mask, cfg.mask, hp.mask)
    pool = critical_rollout(env, agent, actor_params, mask_params.mask, k_pool,
                            cfg.pool_size, cfg.mask)
    fid = mask_fidelity(env, agent, actor_params, mask_params.mask, k_fid, cfg.mask,
                        cfg.fidelity_episodes)
    return RICEExplanation(mask_params, pool, {"mask_training": curves, "fidelity": fid})


def explain_env_steps(cfg: RICEConfig, episode_length: int) -> int:
    """Env steps RICE's explanation spends (mask training and the initial pool's rollouts)."""
    return cfg.mask.env_steps + cfg.pool_size * episode_length


def critical_restarts(cfg: RICEConfig, action_size: int, mask_params, pool: CriticalPool,
                      tracker: CriticalTracker, state, action: jax.Array, next_state,
                      keys: tuple[jax.Array, jax.Array, jax.Array], reset_prob):
    """RICE's mixed initial states for one vector env step ``state --action--> next_state``.

    Scores ``state`` with the mask network (the tracker keeps each tracked episode's most
    important step), pushes the critical state of every tracked episode that just ended into the
    pool (``refresh_pool``), and restarts each env whose episode ended from a uniformly drawn
    pool state with probability ``reset_prob`` (else keeps its auto-reset). ``keys`` = (coin,
    pool index, auto-reset keys). Returns ``(env_state the next step starts from, pool, tracker,
    use [N] (restarted from a critical state), done [N])``."""
    k_u, k_idx, k_rng = keys
    n = state.obs.shape[0]
    imp = importance(cfg.mask, mask_params, state.obs)
    tracker = track(tracker, state, action, imp)
    done = next_state.done > 0
    if cfg.refresh_pool:
        pool = pool_push(pool, tracker, done & (tracker.from_rho > 0))
    use = done & (jax.random.uniform(k_u, (n,)) < reset_prob) & (pool.size > 0)
    idx = jax.random.randint(k_idx, (n,), 0, jnp.maximum(pool.size, 1))
    env_state = restore_critical(next_state, pool, idx, use, jax.random.split(k_rng, n))
    fresh = tracker_init(env_state, action_size, jnp.ones(n))
    tracker = tree_select(done, fresh._replace(from_rho=1.0 - use.astype(jnp.float32)), tracker)
    return env_state, pool, tracker, use, done


def _obs_whitening(agent_state) -> tuple[jax.Array, jax.Array]:
    """RND input whitening from the agent's state: its replay buffer's filled rows (SAC, TD3) or
    its running observation statistics (PPO)."""
    if isinstance(agent_state, PPOTrainState):
        st = agent_state.obs_stats
        seen = st.count > 0
        var = jnp.where(seen, st.m2 / jnp.maximum(st.count, 1.0), 1.0)
        return jnp.where(seen, st.mean, 0.0), jnp.maximum(jnp.sqrt(var), 1e-6)
    buf = agent_state.buffer
    valid = jnp.arange(buf.capacity) < buf.size
    return whitening_from_rows(buf.data.next_obs, valid)


@dataclasses.dataclass(frozen=True)
class RICE(FineTuner):
    """RICE's improvement stage (pure ``init`` / ``train_step`` / ``chunk``), fine-tuning with the
    agent's own algorithm: SAC, TD3 (off-policy train steps) or PPO (iterations)."""

    env: Any
    budget: BudgetConfig
    cfg: RICEConfig = RICEConfig()

    name = "rice"
    algos = ("sac", "td3", "ppo")

    def default_hparams(self) -> RICEHParams:
        """Default sweepable scalars."""
        return RICEHParams()

    def init(self, agent_state: Any, key: jax.Array, hp: Any = None,
             mhp: RICEHParams = RICEHParams()):
        """Explanation of the agent, then the refinement's state (RND whitened with the agent's
        buffer or observation statistics; envs continue from the agent's env states, whose
        current episodes are not tracked since they did not start under the refinement).
        Returns (state, info)."""
        del hp
        self.budget.validate()
        self.cfg.validate()
        core = self.core
        k_exp, k_rnd, k_run = jax.random.split(key, 3)
        expl = rice_explain(self.env, core.agent, core.actor(agent_state), k_exp, self.cfg, mhp)
        mean, std = _obs_whitening(agent_state)
        rnd = rnd_init(k_rnd, self.env.observation_size, self.cfg.rnd, mhp.rnd, mean, std)
        n = self.budget.sac.num_envs
        tracker = tracker_init(agent_state.env_state, self.env.action_size, jnp.zeros(n))
        method = RICEMethod(expl.mask_params.mask, expl.pool, tracker, rnd)
        st = start_state(agent_state, k_run, method,
                         explain_env_steps(self.cfg, self.env.episode_length))
        return st, expl.metrics

    def train_step(self, st: ImproveState, hp: Any, mhp: RICEHParams):
        """SAC / TD3: one vector env step (critical-state importance tracked, episode starts
        mixed), an RND predictor update on the states just reached, G updates of the agent's
        algorithm on r + weight * bonus. PPO: one iteration (see the module docstring)."""
        if self.algo == "ppo":
            return self._ppo_iteration(st, hp, mhp)
        core, ts, m = self.core, st.ts, st.method
        n = self.budget.sac.num_envs
        key, k_act, k_upd, k_u, k_idx, k_rng = jax.random.split(ts.key, 6)
        action, _, next_state, buffer = core.act_and_step(ts, k_act, hp)
        env_state, pool, tracker, use, done = critical_restarts(
            self.cfg, self.env.action_size, m.mask_params, m.pool, m.tracker, ts.env_state,
            action, next_state, (k_u, k_idx, k_rng), mhp.reset_prob)
        rnd, bonus_before = rnd_update(m.rnd, next_state.info["next_obs"], self.cfg.rnd, mhp.rnd)
        ts1, _, um = core.learn(ts, buffer, k_upd, hp, bonus_reward_fn(self.cfg.rnd),
                                (rnd, mhp.rnd.weight))
        metrics = step_metrics(next_state, um)
        metrics.update(rnd_raw_bonus=bonus_before,
                       critical_starts=jnp.sum(use.astype(jnp.float32)),
                       episode_ends=jnp.sum(done.astype(jnp.float32)),
                       pool_importance=jnp.mean(pool.importance))
        ts = advance(ts1, key, ts1.params, ts1.opt, buffer, env_state, n)
        return st._replace(ts=ts, method=RICEMethod(m.mask_params, pool, tracker, rnd)), metrics

    def ppo_rollout(self, st: ImproveState, key: jax.Array, mhp: RICEHParams):
        """PPO: the rollout of one iteration with critical-state restarts inside it. Returns
        ``(env_state, Rollout [T, N], pool, tracker, [critical starts, episode ends])``."""
        m = st.method
        core = PPOLearner(self.budget.sac, self.env)

        def hook(hc, state, u, nxt, k):
            pool, tracker, counts = hc
            env_state, pool, tracker, use, done = critical_restarts(
                self.cfg, self.env.action_size, m.mask_params, pool, tracker, state,
                jnp.tanh(u), nxt, tuple(jax.random.split(k, 3)), mhp.reset_prob)
            counts = counts + jnp.stack([jnp.sum(use), jnp.sum(done)]).astype(jnp.float32)
            return env_state, (pool, tracker, counts)

        env_state, ro, (pool, tracker, counts) = core.rollout(
            st.ts, key, hook, (m.pool, m.tracker, jnp.zeros(2, jnp.float32)))
        return env_state, ro, pool, tracker, counts

    def _ppo_iteration(self, st: ImproveState, hp: Any, mhp: RICEHParams):
        """One PPO iteration with critical-state restarts inside the rollout and the RND bonus."""
        core = PPOLearner(self.budget.sac, self.env, bonus_reward_fn(self.cfg.rnd))
        ts, m = st.ts, st.method
        key, k_roll, k_upd = jax.random.split(ts.key, 3)
        env_state, ro, pool, tracker, counts = self.ppo_rollout(st, k_roll, mhp)
        # The bonus of the rollout's transitions: the predictor as it was during the rollout.
        ts, metrics = core.update(ts, env_state, ro, k_upd, hp, (m.rnd, mhp.rnd.weight))
        rnd, bonus_before = rnd_update(m.rnd, ro.next_obs.reshape(-1, ro.next_obs.shape[-1]),
                                       self.cfg.rnd, mhp.rnd)
        metrics.update(rnd_raw_bonus=bonus_before, critical_starts=counts[0],
                       episode_ends=counts[1], pool_importance=jnp.mean(pool.importance))
        ts = ts._replace(key=key)
        return st._replace(ts=ts, method=RICEMethod(m.mask_params, pool, tracker, rnd)), metrics

    def chunk(self, st: ImproveState, hp: Any = None, mhp: RICEHParams = RICEHParams()):
        """``steps_per_chunk`` train steps (PPO: ``iterations_per_chunk`` iterations) under
        ``lax.scan``, then the common evaluation."""
        hp = self.agent_hparams(hp)
        return self.run_chunk(lambda s: self.train_step(s, hp, mhp), st)
