"""Self-imitation learning (Oh et al., ICML 2018), fine-tuning with the agent's own algorithm.

SIL replays the agent's own past decisions that turned out better than expected. ``SIL`` runs on
a SAC, TD3 or PPO agent (chosen by the agent config in ``BudgetConfig.sac``); the SAC version is
described first, then what differs for TD3 and PPO.

**SAC.**

* **Return-annotated buffer.** Every env writes its episode into a per-env episode store
  ([N, T] slots indexed by the step counter). When an episode ends the return of each of its
  steps is computed at once (one [T, T] discount matmul) and the rows ``(s_t, a_t, R_t)`` enter a
  separate prioritised ring buffer. SAC's critic estimates the *soft* value of a policy, in which
  every later step also earns ``-alpha log pi(a_k|s_k)``, and the project bootstraps time-limit
  truncations; a plain Monte-Carlo return would sit far below Q at every step (by the entropy
  terms, and by ``gamma^(T-t) V(s_T)`` at truncations) and SIL would almost never fire. So R is
  the Monte-Carlo estimate of the same quantity Q estimates:
  ``R_t = c r_t + sum_{k>t} gamma^(k-t) (c r_k - alpha log pi(a_k|s_k)) + gamma^(L-t) V_soft(s_L)``
  with ``c`` = ``reward_scale``, ``r`` the env reward the learner sees (delayed on delayed
  tasks), ``log pi`` and alpha as they were when the step was taken, and the last term only when
  the episode was truncated by the time limit at length L (``V_soft(s) = E_a[min_i Q_i(s, a) -
  alpha log pi(a|s)]``, from the critic at the episode end). ``soft_return=False`` and
  ``bootstrap_truncation=False`` give SIL's original pure extrinsic Monte-Carlo return.
* **Losses** on a prioritised batch (weights w from importance sampling):
  ``V(s) = mean_j min_i Q_i(s, a_j)``, ``a_j ~ pi(.|s)`` (``value_samples`` draws; the soft Q of
  the current policy, without the current step's entropy term);
  actor: ``L_a = sum_b w_b * clip(R_b - V(s_b), 0, adv_clip) * (-log pi(a_b|s_b)) / n``
  (gradient of -log pi stopped where it exceeds ``max_nlogp``);
  critic: ``L_c = sum_b w_b * sum_i huber((R_b - Q_i(s_b, a_b))+, adv_clip) / n``, i.e.
  ``0.5 (R - Q)+^2`` with its gradient clipped at ``adv_clip`` (SIL's clipped value loss);
  ``n = max(#{b : R_b > V(s_b)}, min_batch_normaliser)``. Both terms are exactly zero where
  R <= V (actor) and R <= Q (critic).
* **Priorities** ``max(clip(R - V, 0, adv_clip), 1e-6)`` after each SIL update, new rows at the
  running max priority; sampling proportional to priority^alpha with IS weights ^beta
  (alpha 0.6, beta 0.1: Oh et al.'s MuJoCo setting).
* **Combination with SAC.** Each train step = one vector env step, ``G`` ordinary SAC updates on
  uniform batches of the main (agent's) replay buffer with the ground-truth reward, then
  ``updates_per_step`` SIL updates. A SIL update is a separate gradient step: the actor gets
  ``loss_weight * L_a`` and the twin critic ``loss_weight * value_weight * L_c``, each applied with
  the *same* Adam state and learning rate as the SAC updates (as SIL shares A2C/PPO's optimiser);
  the target critic, the temperature and the SAC losses are untouched. SIL updates start once
  the SIL buffer holds ``min_size`` rows.

**TD3** (deterministic actor mu, twin critic; same buffer, priorities, schedule and weights):

* **Return**: the plain discounted return of ``reward_scale * r`` (no entropy terms: TD3's
  critic estimates the ordinary Q of mu), plus ``gamma^(L-t) V(s_L)`` at time-limit ends
  (``bootstrap_truncation``) with ``V(s) = min_i Q_i(s, mu(s))``.
* **Value** ``V(s) = min_i Q_i(s, mu(s))`` (the deterministic policy's value; no samples).
* **Critic term**: the same ``sum_b w_b sum_i huber((R_b - Q_i(s_b, a_b))+, adv_clip) / n``.
* **Actor term** (the choice for a deterministic actor, which has no log-likelihood): a
  behaviour-cloning term toward the replayed action weighted by SIL's clipped advantage,
  ``L_a = sum_b w_b clip(R_b - V(s_b), 0, adv_clip) * 0.5 ||mu(s_b) - a_b||^2 / n``. It is the
  ``-log pi(a|s)`` of SIL for the Gaussian ``N(mu(s), I)`` up to a constant, i.e. SIL's actor
  loss for a unit-variance Gaussian policy centred on mu; like SIL's it is zero where R <= V and
  its gradient pulls mu(s) toward actions that did better than mu's own value. It is applied
  with TD3's actor Adam state on every SIL update (not delayed); targets stay TD3's.

**PPO** (the original SIL setting: on-policy agent plus off-policy self-imitation):

* The episode store is filled during each PPO rollout and keeps the *pre-tanh* action ``u`` (so
  the log-likelihood is exact; the tanh Jacobian does not depend on the parameters);
  ``R_t`` is the discounted return of ``reward_scale * r`` plus ``gamma^(L-t) V(s_L)`` at
  time-limit ends, with PPO's value network V (observations normalised with the agent's running
  statistics).
* Losses, as in Oh et al.: actor ``sum w clip(R - V(s), 0, adv_clip) (-log N(u | loc(s),
  scale(s))) / n`` (no gradient where ``-log pi > max_nlogp``), value ``sum w huber((R -
  V(s))+, adv_clip) / n``; one gradient step of ``loss_weight * (L_a + value_weight * L_v)`` on
  PPO's (policy, value) parameters with PPO's own Adam state and gradient-norm clip.
* Schedule: one train step = one PPO iteration (rollout, the agent's PPO update on r), then
  ``updates_per_step`` SIL updates (per iteration).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from utility_jax.agents.common import clip_by_global_norm
from utility_jax.agents.networks import tanh_gaussian_log_prob_of_action
from utility_jax.agents.ppo import PPO, PPOHParams, normal_log_prob
from utility_jax.agents.sac import SACHParams, SACNets, SACOptState, SACParams, policy_sample
from utility_jax.agents.td3 import TD3Nets, TD3OptState, TD3Params
from utility_jax.baselines.common import (
    BudgetConfig,
    FineTuner,
    ImproveState,
    advance,
    start_state,
    step_metrics,
)


@dataclasses.dataclass(frozen=True)
class SILConfig:
    """Static configuration of SIL."""

    capacity: int = 50_000
    """Rows (s, a, R) of the prioritised SIL buffer (Oh et al.'s MuJoCo runs: 50k)."""
    batch_size: int = 256
    """Rows per SIL update."""
    updates_per_step: int = 1
    """SIL updates per train step (after the agent's G updates; PPO: per iteration)."""
    value_samples: int = 4
    """Policy samples a ~ pi(.|s) averaged for V(s)."""
    min_size: int = 256
    """SIL updates start once the SIL buffer holds this many rows."""
    min_batch_normaliser: int = 64
    """Lower bound of the loss normaliser n (SIL's min_batch_size)."""
    soft_return: bool = True
    """Add the entropy terms -alpha log pi(a_k|s_k) of the later steps to R (SAC's soft Q;
    ignored for TD3 and PPO, whose values have no entropy terms)."""
    bootstrap_truncation: bool = True
    """At a time-limit end, add gamma^(L-t) V_soft(s_L) to R (the project bootstraps
    truncations); terminations are never bootstrapped."""

    def validate(self) -> "SILConfig":
        """Raise ValueError for an impossible configuration."""
        for name in ("capacity", "batch_size", "updates_per_step", "value_samples", "min_size",
                     "min_batch_normaliser"):
            if getattr(self, name) < 1:
                raise ValueError(f"SILConfig.{name} must be >= 1, got {getattr(self, name)}")
        return self


class SILHParams(NamedTuple):
    """Sweepable scalars of SIL."""

    loss_weight: Any = 0.1
    """Weight of the whole SIL loss (Oh et al.'s PPO/MuJoCo setting: 0.1)."""
    value_weight: Any = 0.01
    """Weight of the critic term relative to the actor term (SIL's w_value)."""
    adv_clip: Any = 1.0
    """Clip of (R - V)+ in the actor weight and priorities, and of the critic gradient."""
    max_nlogp: Any = 100.0
    """-log pi(a|s) above this gets no gradient (SIL's max_nlogp for MuJoCo)."""
    priority_alpha: Any = 0.6
    """Prioritisation exponent."""
    priority_beta: Any = 0.1
    """Importance-sampling exponent."""


class SILBuffer(NamedTuple):
    """Prioritised ring buffer of (s, a, R)."""

    obs: jax.Array
    """[C, O]"""
    action: jax.Array
    """[C, A]"""
    ret: jax.Array
    """[C] Monte-Carlo return R."""
    priority: jax.Array
    """[C] priority (0 on empty rows)."""
    pos: jax.Array
    """int32 next row to write."""
    size: jax.Array
    """int32 filled rows."""
    max_priority: jax.Array
    """Priority given to new rows (running max, starts at 1)."""


class EpisodeStore(NamedTuple):
    """The current episode of every env, slot t = step t of the episode."""

    obs: jax.Array
    """[N, T, O]"""
    action: jax.Array
    """[N, T, A]"""
    reward: jax.Array
    """[N, T] reward_scale * r."""
    entropy: jax.Array
    """[N, T] entropy term -alpha log pi(a_t|s_t) of the step (0 if not soft_return)."""
    valid: jax.Array
    """[N, T] 1.0 where written in the current episode."""


class SILMethod(NamedTuple):
    """SIL's part of the improvement state."""

    buffer: SILBuffer
    episodes: EpisodeStore


def sil_buffer_init(capacity: int, obs_size: int, action_size: int) -> SILBuffer:
    """An empty SIL buffer."""
    return SILBuffer(jnp.zeros((capacity, obs_size), jnp.float32),
                     jnp.zeros((capacity, action_size), jnp.float32),
                     jnp.zeros((capacity,), jnp.float32), jnp.zeros((capacity,), jnp.float32),
                     jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32),
                     jnp.ones((), jnp.float32))


def episode_store_init(num_envs: int, episode_length: int, obs_size: int,
                       action_size: int) -> EpisodeStore:
    """Empty episode slots."""
    n, t = num_envs, episode_length
    z = jnp.zeros((n, t), jnp.float32)
    return EpisodeStore(jnp.zeros((n, t, obs_size), jnp.float32),
                        jnp.zeros((n, t, action_size), jnp.float32), z, z, z)


def discount_matrix(episode_length: int, discount: float) -> np.ndarray:
    """[T, T] upper-triangular M[t, k] = gamma^(k - t) for k >= t (R = r @ M.T)."""
    t = np.arange(episode_length)
    e = t[None, :] - t[:, None]
    return np.where(e >= 0, float(discount) ** np.maximum(e, 0), 0.0).astype(np.float32)


def episode_returns(store: EpisodeStore, discount: float, last_index: jax.Array | None = None,
                    bootstrap: jax.Array | None = None) -> jax.Array:
    """[N, T] return from every valid slot t to the end of its episode:
    ``reward_t + sum_{k>t} gamma^(k-t) (reward_k + entropy_k) + gamma^(L-t) bootstrap`` with
    L = ``last_index + 1`` (``bootstrap`` [N] is 0 where nothing is bootstrapped)."""
    T = store.reward.shape[1]
    m = jnp.asarray(discount_matrix(T, discount))
    both = (store.reward + store.entropy) * store.valid
    ret = both @ m.T - store.entropy * store.valid
    if bootstrap is not None:
        t = jnp.arange(T)
        power = (last_index[:, None] + 1 - t[None, :]).astype(jnp.float32)
        ret = ret + jnp.where(power > 0, discount ** jnp.maximum(power, 0.0), 0.0) \
            * bootstrap[:, None] * store.valid
    return ret


def sil_insert(buf: SILBuffer, obs, action, ret, valid) -> SILBuffer:
    """Write the rows where ``valid`` (flat [R]) into the ring at the current max priority."""
    cap = buf.ret.shape[0]
    valid = valid > 0
    rank = jnp.cumsum(valid.astype(jnp.int32)) - 1
    idx = jnp.where(valid, (buf.pos + rank) % cap, cap)
    n = jnp.sum(valid.astype(jnp.int32))

    def put(dst, src):
        return dst.at[idx].set(src.astype(dst.dtype), mode="drop")

    return SILBuffer(put(buf.obs, obs), put(buf.action, action), put(buf.ret, ret),
                     put(buf.priority, jnp.full(ret.shape, buf.max_priority)),
                     ((buf.pos + n) % cap).astype(jnp.int32),
                     jnp.minimum(buf.size + n, cap).astype(jnp.int32), buf.max_priority)


def record_step(store: EpisodeStore, buf: SILBuffer, step_index, obs, action, scaled_reward,
                entropy, done, bootstrap, discount: float):
    """Write one vector env step into the episode store; move finished episodes (``done`` [N]) to
    the SIL buffer with their returns (``bootstrap`` [N]: value added at the episode end, 0 for
    terminations) and clear their slots. Returns (store, buffer)."""
    n, t = store.valid.shape
    rows = jnp.arange(n)
    store = EpisodeStore(store.obs.at[rows, step_index].set(obs),
                         store.action.at[rows, step_index].set(action),
                         store.reward.at[rows, step_index].set(scaled_reward),
                         store.entropy.at[rows, step_index].set(entropy),
                         store.valid.at[rows, step_index].set(1.0))
    ret = episode_returns(store, discount, step_index, bootstrap)
    ins = store.valid * (done > 0)[:, None]
    buf = sil_insert(buf, store.obs.reshape(n * t, -1), store.action.reshape(n * t, -1),
                     ret.reshape(n * t), ins.reshape(n * t))
    store = store._replace(valid=store.valid * (1.0 - (done > 0)[:, None]))
    return store, buf


def sil_sample(buf: SILBuffer, key: jax.Array, batch_size: int, alpha, beta):
    """Prioritised sample: indices [B] with P(i) ~ priority_i^alpha over the filled rows, and the
    normalised importance weights (size * P(i))^-beta / max_j (size * P(j))^-beta."""
    cap = buf.ret.shape[0]
    filled = jnp.arange(cap) < buf.size
    p = jnp.where(filled, jnp.maximum(buf.priority, 1e-6) ** alpha, 0.0)
    cdf = jnp.cumsum(p)
    total = cdf[-1]
    u = jax.random.uniform(key, (batch_size,)) * total
    idx = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, jnp.maximum(buf.size - 1, 0))
    size = jnp.maximum(buf.size, 1).astype(jnp.float32)
    prob = p[idx] / total
    p_min = jnp.min(jnp.where(filled, p, jnp.inf)) / total
    w = (size * prob) ** (-beta) / (size * p_min) ** (-beta)
    return idx, w


def sil_value(nets: SACNets, params: SACParams, obs: jax.Array, key: jax.Array,
              n_samples: int, soft: bool = False) -> jax.Array:
    """SAC: V(s) = mean over ``n_samples`` a ~ pi(.|s) of min_i Q_i(s, a) (minus alpha log pi(a|s)
    if ``soft``), obs [B, O] -> [B]."""
    keys = jax.random.split(key, n_samples)
    alpha = jnp.exp(params.log_alpha)

    def one(k):
        a, logp = policy_sample(nets, params.actor, obs, k)
        v = nets.critic.apply(params.critic, obs, a).min(axis=-1)
        return v - alpha * logp if soft else v

    return jax.lax.stop_gradient(jnp.mean(jax.vmap(one)(keys), axis=0))


def td3_sil_value(nets: TD3Nets, params: TD3Params, obs: jax.Array) -> jax.Array:
    """TD3: V(s) = min_i Q_i(s, mu(s)), obs [B, O] -> [B] (no gradient)."""
    a = nets.actor.apply(params.actor, obs)
    return jax.lax.stop_gradient(nets.critic.apply(params.critic, obs, a).min(axis=-1))


def _huber_pos(d: jax.Array, c) -> jax.Array:
    """0.5 d^2 for 0 <= d <= c, c (d - c/2) above, 0 for d <= 0."""
    d = jnp.maximum(d, 0.0)
    q = jnp.minimum(d, c)
    return 0.5 * q * q + c * (d - q)


def sil_terms(imitation: jax.Array, q: jax.Array, ret: jax.Array, weight: jax.Array,
              value: jax.Array, adv_clip, min_batch_normaliser: int = 64):
    """SIL's two terms for a batch, whatever the algorithm.

    ``imitation`` [B]: the actor's per-row imitation loss of the replayed action (SAC/PPO:
    ``-log pi(a|s)``; TD3: ``0.5 ||mu(s) - a||^2``); ``q`` [B, K]: the K value estimates of the
    replayed (s, a) that regress on R (twin Q, or PPO's V as K = 1); ``value`` [B]: V(s).
    Returns ``(actor_loss = sum w clip(R - V, 0, adv_clip) imitation / n, critic_loss = sum w
    sum_k huber((R - q_k)+, adv_clip) / n, clipped advantage [B])`` with
    ``n = max(#{R > V}, min_batch_normaliser)``."""
    value = jax.lax.stop_gradient(value)
    adv = jax.lax.stop_gradient(jnp.clip(ret - value, 0.0, adv_clip))
    n = jnp.maximum(jnp.sum((ret - value > 0).astype(jnp.float32)), float(min_batch_normaliser))
    actor_loss = jnp.sum(weight * adv * imitation) / n
    critic_loss = jnp.sum(weight[:, None] * _huber_pos(ret[:, None] - q, adv_clip)) / n
    return actor_loss, critic_loss, adv


def _clip_nlogp(nlogp: jax.Array, max_nlogp) -> jax.Array:
    """-log pi with no gradient where it exceeds ``max_nlogp`` (SIL's max_nlogp)."""
    return jax.lax.stop_gradient(jnp.minimum(nlogp, max_nlogp) - nlogp) + nlogp


def sil_losses(actor_params, critic_params, nets: SACNets, obs, action, ret, weight, value,
               hp: SILHParams = SILHParams(), min_batch_normaliser: int = 64):
    """SAC: SIL's actor and critic terms for a batch (see module docstring); ``value`` [B] is
    V(s). Returns ``(actor_loss, critic_loss, clipped_advantage [B])``."""
    mean, log_std = nets.actor.apply(actor_params, obs)
    nlogp = -tanh_gaussian_log_prob_of_action(mean, log_std, action)
    q = nets.critic.apply(critic_params, obs, action)  # [B, 2]
    return sil_terms(_clip_nlogp(nlogp, hp.max_nlogp), q, ret, weight, value, hp.adv_clip,
                     min_batch_normaliser)


def td3_sil_losses(actor_params, critic_params, nets: TD3Nets, obs, action, ret, weight, value,
                   hp: SILHParams = SILHParams(), min_batch_normaliser: int = 64):
    """TD3: the advantage-weighted behaviour-cloning actor term ``0.5 ||mu(s) - a||^2`` and the
    critic term (see module docstring); ``value`` [B] is V(s) = min_i Q_i(s, mu(s)).
    Returns ``(actor_loss, critic_loss, clipped_advantage [B])``."""
    mu = nets.actor.apply(actor_params, obs)
    bc = 0.5 * jnp.sum(jnp.square(mu - action), axis=-1)
    q = nets.critic.apply(critic_params, obs, action)  # [B, 2]
    return sil_terms(bc, q, ret, weight, value, hp.adv_clip, min_batch_normaliser)


def _adam(lr):
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def _sample_batch(buf: SILBuffer, key: jax.Array, shp: SILHParams, cfg: SILConfig):
    idx, w = sil_sample(buf, key, cfg.batch_size, shp.priority_alpha, shp.priority_beta)
    return idx, w, buf.obs[idx], buf.action[idx], buf.ret[idx]


def _refresh_priorities(buf: SILBuffer, idx, ret, value, shp: SILHParams):
    adv = jnp.clip(ret - value, 0.0, shp.adv_clip)
    prio = jnp.maximum(adv, 1e-6)
    buf = buf._replace(priority=buf.priority.at[idx].set(prio),
                       max_priority=jnp.maximum(buf.max_priority, jnp.max(prio)))
    return buf, {"sil_valid_frac": jnp.mean((ret > value).astype(jnp.float32)),
                 "sil_adv": jnp.mean(adv)}


def actor_critic_sil_update(params, opt, buf: SILBuffer, key: jax.Array, shp: SILHParams,
                            cfg: SILConfig, value_fn, losses_fn):
    """One SIL update of an actor-critic agent whose ``params`` / ``opt`` have ``actor`` and
    ``critic`` fields (SAC, TD3), with the agent's own Adam states; priorities refreshed.

    ``value_fn(params, obs, key) -> V [B]``; ``losses_fn(actor, critic, obs, action, ret, w,
    value) -> (actor_loss, critic_loss, adv)``. The actor gets ``loss_weight * L_a``, the critic
    ``loss_weight * value_weight * L_c``."""
    k_s, k_v = jax.random.split(key)
    idx, w, obs, action, ret = _sample_batch(buf, k_s, shp, cfg)
    value = value_fn(params, obs, k_v)

    def actor_obj(a):
        return shp.loss_weight * losses_fn(a, params.critic, obs, action, ret, w, value)[0]

    def critic_obj(c):
        return shp.loss_weight * shp.value_weight * losses_fn(params.actor, c, obs, action, ret,
                                                              w, value)[1]

    a_loss, a_grad = jax.value_and_grad(actor_obj)(params.actor)
    c_loss, c_grad = jax.value_and_grad(critic_obj)(params.critic)
    # inject_hyperparams: the learning rates are the ones stored in the agent's Adam states.
    a_upd, a_opt = _adam(0.0).update(a_grad, opt.actor, params.actor)
    c_upd, c_opt = _adam(0.0).update(c_grad, opt.critic, params.critic)
    params = params._replace(actor=optax.apply_updates(params.actor, a_upd),
                             critic=optax.apply_updates(params.critic, c_upd))
    buf, m = _refresh_priorities(buf, idx, ret, value, shp)
    m.update(sil_actor_loss=a_loss, sil_critic_loss=c_loss)
    return params, opt._replace(actor=a_opt, critic=c_opt), buf, m


def sil_update(nets: SACNets, params: SACParams, opt: SACOptState, buf: SILBuffer,
               key: jax.Array, hp: SACHParams, shp: SILHParams, cfg: SILConfig):
    """SAC: one SIL update of actor and critic with SAC's Adam states; priorities refreshed."""
    del hp
    return actor_critic_sil_update(
        params, opt, buf, key, shp, cfg,
        lambda p, o, k: sil_value(nets, p, o, k, cfg.value_samples),
        lambda a, c, *b: sil_losses(a, c, nets, *b, shp, cfg.min_batch_normaliser))


def td3_sil_update(nets: TD3Nets, params: TD3Params, opt: TD3OptState, buf: SILBuffer,
                   key: jax.Array, shp: SILHParams, cfg: SILConfig):
    """TD3: one SIL update of actor and twin critic with TD3's Adam states (targets untouched)."""
    return actor_critic_sil_update(
        params, opt, buf, key, shp, cfg, lambda p, o, k: td3_sil_value(nets, p, o),
        lambda a, c, *b: td3_sil_losses(a, c, nets, *b, shp, cfg.min_batch_normaliser))


def ppo_sil_losses(ppo: PPO, params, stats, obs, u, ret, weight, hp: SILHParams = SILHParams(),
                   min_batch_normaliser: int = 64):
    """PPO: SIL's policy term (``-log N(u | loc, scale)``, the pre-tanh log-likelihood) and value
    term (PPO's V as the one regressing estimate) for a batch of raw observations and pre-tanh
    actions; ``stats`` normalise the observations as the agent does. V(s) in the advantage is
    the value network without gradient. Returns ``(policy_loss, value_loss, adv)``."""
    x = ppo.normalize(stats, obs)
    loc, scale = ppo.policy_net.apply(params.policy, x)
    nlogp = -normal_log_prob(u, loc, scale)
    v = ppo.value_net.apply(params.value, x)
    return sil_terms(_clip_nlogp(nlogp, hp.max_nlogp), v[:, None], ret, weight, v, hp.adv_clip,
                     min_batch_normaliser)


def ppo_sil_update(ppo: PPO, params, opt, stats, buf: SILBuffer, key: jax.Array,
                   hp: PPOHParams, shp: SILHParams, cfg: SILConfig):
    """PPO: one SIL step of ``loss_weight * (L_policy + value_weight * L_value)`` on PPO's
    (policy, value) parameters with PPO's Adam state and gradient-norm clip."""
    idx, w, obs, u, ret = _sample_batch(buf, key, shp, cfg)

    def obj(p):
        a, c, _ = ppo_sil_losses(ppo, p, stats, obs, u, ret, w, shp, cfg.min_batch_normaliser)
        return shp.loss_weight * (a + shp.value_weight * c), (a, c)

    (_, (a_loss, c_loss)), g = jax.value_and_grad(obj, has_aux=True)(params)
    g, _ = clip_by_global_norm(g, hp.max_grad_norm)
    upd, opt = _adam(0.0).update(g, opt, params)
    params = optax.apply_updates(params, upd)
    value = jax.lax.stop_gradient(ppo.value_net.apply(params.value, ppo.normalize(stats, obs)))
    buf, m = _refresh_priorities(buf, idx, ret, value, shp)
    m.update(sil_actor_loss=a_loss, sil_critic_loss=c_loss)
    return params, opt, buf, m


_ZERO_METRICS = ("sil_actor_loss", "sil_critic_loss", "sil_valid_frac", "sil_adv")


def _sil_updates(carry, key: jax.Array, n: int, min_size: int, update):
    """``n`` SIL updates ``update(carry, key) -> (carry, metrics)`` (``lax.scan``), each skipped
    (zero metrics) while the SIL buffer (``carry[-1]``) holds fewer than ``min_size`` rows."""

    def one(c, k):
        def skip(c):
            return c, {name: jnp.zeros((), jnp.float32) for name in _ZERO_METRICS}

        return jax.lax.cond(c[-1].size >= min_size, lambda c: update(c, k), skip, c)

    carry, m = jax.lax.scan(one, carry, jax.random.split(key, n))
    return carry, jax.tree_util.tree_map(jnp.mean, m)


@dataclasses.dataclass(frozen=True)
class SIL(FineTuner):
    """Self-imitation improvement stage with the agent's own algorithm (SAC, TD3 or PPO; pure
    ``init`` / ``train_step`` / ``chunk``)."""

    env: Any
    budget: BudgetConfig
    cfg: SILConfig = SILConfig()

    name = "sil"
    algos = ("sac", "td3", "ppo")

    def default_hparams(self) -> SILHParams:
        """Default sweepable scalars."""
        return SILHParams()

    def init(self, agent_state: Any, key: jax.Array, hp: Any = None,
             mhp: SILHParams = SILHParams()):
        """The agent's state with an empty SIL buffer and empty episode slots."""
        del hp, mhp
        self.budget.validate()
        self.cfg.validate()
        o, a = self.env.observation_size, self.env.action_size
        method = SILMethod(sil_buffer_init(self.cfg.capacity, o, a),
                           episode_store_init(self.budget.sac.num_envs, self.env.episode_length,
                                              o, a))
        return start_state(agent_state, key, method), {}

    def _entropy_and_end_value(self, ts, logp, next_obs, key):
        """(entropy term of the step [N], V(true next obs) [N]) of the off-policy learners."""
        core = self.core
        if self.algo == "sac":
            alpha = jnp.exp(ts.params.log_alpha)
            entropy = -alpha * logp if self.cfg.soft_return else jnp.zeros_like(logp)
            v_end = sil_value(core.nets, ts.params, next_obs, key, self.cfg.value_samples,
                              soft=self.cfg.soft_return)
            return entropy, v_end
        return jnp.zeros_like(logp), td3_sil_value(core.nets, ts.params, next_obs)

    def _sil_update(self, p, o, b, k, hp, mhp):
        if self.algo == "sac":
            return sil_update(self.core.nets, p, o, b, k, hp, mhp, self.cfg)
        return td3_sil_update(self.core.nets, p, o, b, k, mhp, self.cfg)

    def train_step(self, st: ImproveState, hp: Any, mhp: SILHParams):
        """SAC / TD3: env step (recorded for SIL), G updates of the agent's algorithm,
        ``updates_per_step`` SIL updates. PPO: one iteration (rollout recorded for SIL, the
        agent's PPO update), then the SIL updates."""
        if self.algo == "ppo":
            return self._ppo_iteration(st, hp, mhp)
        core, ts, m = self.core, st.ts, st.method
        key, k_act, k_upd, k_sil, k_boot = jax.random.split(ts.key, 5)
        action, logp, next_state, buffer = core.act_and_step(ts, k_act, hp)
        entropy, v_end = self._entropy_and_end_value(ts, logp, next_state.info["next_obs"],
                                                     k_boot)
        if self.cfg.bootstrap_truncation:
            boot = next_state.info["truncation"] * v_end
        else:
            boot = jnp.zeros_like(logp)
        store, sbuf = record_step(m.episodes, m.buffer, ts.env_state.info["steps"],
                                  ts.env_state.obs, action, hp.reward_scale * next_state.reward,
                                  entropy, next_state.done, boot, self.budget.sac.discount)
        ts1, _, um = core.learn(ts, buffer, k_upd, hp)

        def update(c, k):
            p, o, b = c
            p, o, b, mm = self._sil_update(p, o, b, k, hp, mhp)
            return (p, o, b), mm

        (params, opt, sbuf), sm = _sil_updates((ts1.params, ts1.opt, sbuf), k_sil,
                                               self.cfg.updates_per_step, self.cfg.min_size,
                                               update)
        metrics = step_metrics(next_state, um)
        metrics.update(sm)
        metrics["sil_buffer_size"] = sbuf.size.astype(jnp.float32)
        ts = advance(ts1, key, params, opt, buffer, next_state, self.budget.sac.num_envs)
        return st._replace(ts=ts, method=SILMethod(sbuf, store)), metrics

    def _ppo_iteration(self, st: ImproveState, hp: Any, mhp: SILHParams):
        core, ts, m = self.core, st.ts, st.method
        ppo = core.agent
        key, k_roll, k_upd, k_sil = jax.random.split(ts.key, 4)
        discount = self.budget.sac.discount
        value0, stats0 = ts.params.value, ts.obs_stats  # the rollout's (pre-update) value net

        def hook(hc, state, u, nxt, k):
            store, sbuf = hc
            del k
            if self.cfg.bootstrap_truncation:
                v_end = ppo.value_net.apply(value0, ppo.normalize(stats0, nxt.info["next_obs"]))
                boot = nxt.info["truncation"] * v_end
            else:
                boot = jnp.zeros_like(nxt.reward)
            store, sbuf = record_step(store, sbuf, state.info["steps"], state.obs, u,
                                      hp.reward_scale * nxt.reward, jnp.zeros_like(nxt.reward),
                                      nxt.done, boot, discount)
            return nxt, (store, sbuf)

        env_state, ro, (store, sbuf) = core.rollout(ts, k_roll, hook, (m.episodes, m.buffer))
        ts, metrics = core.update(ts, env_state, ro, k_upd, hp)
        stats = ts.obs_stats  # after the update (the statistics the agent now acts with)

        def update(c, k):
            p, o, b = c
            p, o, b, mm = ppo_sil_update(ppo, p, o, stats, b, k, hp, mhp, self.cfg)
            return (p, o, b), mm

        (params, opt, sbuf), sm = _sil_updates((ts.params, ts.opt, sbuf), k_sil,
                                               self.cfg.updates_per_step, self.cfg.min_size,
                                               update)
        metrics.update(sm)
        metrics["sil_buffer_size"] = sbuf.size.astype(jnp.float32)
        ts = ts._replace(params=params, opt=opt, key=key)
        return st._replace(ts=ts, method=SILMethod(sbuf, store)), metrics

    def chunk(self, st: ImproveState, hp: Any = None, mhp: SILHParams = SILHParams()):
        """``steps_per_chunk`` train steps (PPO: iterations) under ``lax.scan``, then the common
        evaluation."""
        hp = self.agent_hparams(hp)
        return self.run_chunk(lambda s: self.train_step(s, hp, mhp), st,
                              extra_last=("sil_buffer_size",))
