"""RICE's explanation of the agent: the mask network (Cheng et al. 2024, an improved StateMask).

The mask network is a Bernoulli policy over "keep" (take the agent's action) and "blind" (replace
it by a uniformly random action) at every step. RICE reformulates StateMask's objective
``min |eta(pi) - eta(pi_masked)|`` as "maximise the masked agent's return plus a small bonus for
blinding": the mask network is trained with PPO on the reward ``R_t + alpha * blind_t``, so it
learns to blind wherever the agent's choice does not matter for the return and to keep the agent's
action where it does. The importance of a step is the probability of *not* blinding,
``P(keep | s_t)``; RICE's critical state of a trajectory is its most important step.

The agent is used as a black box: its action is its deterministic action (SAC: ``tanh(mean)``,
TD3: ``mu(s)``, PPO: ``tanh(loc)``; as RICE's code calls ``predict(deterministic=True)``), or its
exploration policy's action if ``MaskConfig.deterministic_agent`` is False. ``agent`` arguments
are the SAC modules (``SACNets``, with SAC actor parameters) or any base-agent object of
``utility_jax.agents.algos`` (SAC, TD3, PPO, with ``actor_params(agent, ts)``). The task reward
is the env's reward as the learner sees it (the delayed reward on delayed tasks).

Training is a pure function: ``iterations`` x (rollout of ``num_envs`` envs for ``rollout_steps``
steps under ``lax.scan``, GAE, ``epochs`` x ``minibatches`` clipped-PPO updates), all in one
``lax.scan``; the envs continue across iterations with auto-reset. Truncations are bootstrapped
with the value of the true next observation, terminations are not.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.algos import policy_fn
from utility_jax.agents.networks import MLP
from utility_jax.agents.sac import SACNets, policy_mode, policy_sample


@dataclasses.dataclass(frozen=True)
class MaskConfig:
    """Static configuration of the mask network and of its PPO training."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the mask network and of its value network."""
    num_envs: int = 64
    """Parallel envs of each PPO rollout."""
    rollout_steps: int = 100
    """Steps per env of each PPO rollout (one episode at the paper's T=100)."""
    iterations: int = 50
    """PPO iterations (rollout + update). Env steps spent: iterations * num_envs * rollout_steps."""
    epochs: int = 4
    """PPO epochs over each rollout."""
    minibatches: int = 4
    """Minibatches per epoch (must divide num_envs * rollout_steps)."""
    discount: float = 0.99
    """Discount of the mask network's return."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """PPO ratio clip."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip of the PPO update."""
    deterministic_agent: bool = True
    """Agent acts with tanh(mean) (True, as RICE's code) or samples its policy (False)."""

    @property
    def env_steps(self) -> int:
        """Env steps spent training the mask network."""
        return self.iterations * self.num_envs * self.rollout_steps

    def validate(self) -> "MaskConfig":
        """Raise ValueError for an impossible configuration."""
        for name in ("num_envs", "rollout_steps", "iterations", "epochs", "minibatches"):
            if getattr(self, name) < 1:
                raise ValueError(f"MaskConfig.{name} must be >= 1, got {getattr(self, name)}")
        if (self.num_envs * self.rollout_steps) % self.minibatches:
            raise ValueError(f"minibatches={self.minibatches} must divide num_envs * rollout_steps"
                             f" = {self.num_envs * self.rollout_steps}")
        return self


class MaskHParams(NamedTuple):
    """Sweepable scalars of the mask network's training."""

    lr: Any = 3e-4
    """Adam learning rate (mask and value networks)."""
    blind_bonus: Any = 0.01
    """alpha: reward bonus per blinded step (RICE's reformulated objective)."""
    value_coef: Any = 0.5
    """Weight of the value loss."""
    entropy_coef: Any = 0.0
    """Weight of the Bernoulli entropy bonus (SB3's PPO default 0)."""


class MaskParams(NamedTuple):
    """Parameters of the mask network (logit of P(keep)) and of its value network."""

    mask: Any
    value: Any


class MaskNets(NamedTuple):
    """The flax modules of the mask network and its value network."""

    mask: MLP
    value: MLP


def make_mask_nets(cfg: MaskConfig) -> MaskNets:
    """Mask network (one logit: log-odds of keeping the agent's action) and value network."""
    return MaskNets(MLP(tuple(cfg.hidden), 1), MLP(tuple(cfg.hidden), 1))


def mask_init(key: jax.Array, obs_size: int, cfg: MaskConfig = MaskConfig()) -> MaskParams:
    """Fresh mask and value parameters (P(keep) starts near 1/2)."""
    nets = make_mask_nets(cfg)
    k_m, k_v = jax.random.split(key)
    x = jnp.zeros((1, obs_size), jnp.float32)
    return MaskParams(nets.mask.init(k_m, x), nets.value.init(k_v, x))


def keep_logit(cfg: MaskConfig, mask_params, obs: jax.Array) -> jax.Array:
    """Log-odds of keeping the agent's action, obs [..., O] -> [...]."""
    return make_mask_nets(cfg).mask.apply(mask_params, obs)[..., 0]


def importance(cfg: MaskConfig, mask_params, obs: jax.Array) -> jax.Array:
    """RICE's step importance P(keep | s) = P(not blind | s), obs [..., O] -> [...]."""
    return jax.nn.sigmoid(keep_logit(cfg, mask_params, obs))


def agent_action(agent: Any, actor_params, obs: jax.Array, key: jax.Array,
                 deterministic: bool) -> jax.Array:
    """The agent's action: its deterministic action or its exploration policy's.

    ``agent``: ``SACNets`` (SAC actor parameters) or a base-agent object (SAC, TD3, PPO)."""
    if isinstance(agent, SACNets):
        if deterministic:
            return policy_mode(agent, actor_params, obs)
        return policy_sample(agent, actor_params, obs, key)[0]
    return policy_fn(agent, deterministic)(actor_params, obs, key)


def masked_action(cfg: MaskConfig, agent: Any, actor_params, mask_params, obs: jax.Array,
                  key: jax.Array):
    """The masked agent's action for obs [N, O]: the agent's where keep ~ Bernoulli(P(keep)),
    uniform in [-1, 1]^A where blinded. Returns (action [N, A], keep [N] in {0,1}, logit [N])."""
    k_a, k_m, k_r = jax.random.split(key, 3)
    a = agent_action(agent, actor_params, obs, k_a, cfg.deterministic_agent)
    logit = keep_logit(cfg, mask_params, obs)
    keep = (jax.random.uniform(k_m, logit.shape) < jax.nn.sigmoid(logit)).astype(jnp.float32)
    rand = jax.random.uniform(k_r, a.shape, minval=-1.0, maxval=1.0)
    return jnp.where(keep[..., None] > 0, a, rand), keep, logit


def _bernoulli_logp(logit: jax.Array, keep: jax.Array) -> jax.Array:
    return keep * jax.nn.log_sigmoid(logit) + (1.0 - keep) * jax.nn.log_sigmoid(-logit)


def _optimizer(cfg: MaskConfig, lr):
    clip = float(cfg.max_grad_norm)
    return optax.inject_hyperparams(
        lambda learning_rate: optax.chain(optax.clip_by_global_norm(clip),
                                          optax.adam(learning_rate)))(learning_rate=lr)


class MaskTrainState(NamedTuple):
    """State of the mask network's PPO training."""

    params: MaskParams
    opt: Any
    env_state: Any
    """Batched env state of the rollout envs (num_envs)."""
    key: jax.Array


class _Rollout(NamedTuple):
    obs: jax.Array
    keep: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    next_value: jax.Array
    terminated: jax.Array
    done: jax.Array


def _gae(ro: _Rollout, discount: float, lam: float) -> jax.Array:
    """GAE advantages [T, N]; truncations bootstrap with V(true next obs), terminations do not."""
    delta = ro.reward + discount * (1.0 - ro.terminated) * ro.next_value - ro.value

    def body(next_adv, x):
        d, done = x
        adv = d + discount * lam * (1.0 - done) * next_adv
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(delta[0]), (delta, ro.done), reverse=True)
    return adv


def train_mask(env, agent: Any, actor_params, key: jax.Array,
               cfg: MaskConfig = MaskConfig(), hp: MaskHParams = MaskHParams()):
    """Train the mask network of the agent ``actor_params`` on ``env`` (pure, jittable).

    Returns ``(MaskParams, metrics)`` with per-iteration metrics: ``blind_rate`` (fraction of
    blinded steps), ``masked_return`` (mean ground-truth return of the masked agent's episodes
    finished so far), ``value_loss``, ``policy_loss``.
    """
    cfg.validate()
    nets = make_mask_nets(cfg)
    k_init, k_env, k_run = jax.random.split(key, 3)
    params = mask_init(k_init, env.observation_size, cfg)
    opt = _optimizer(cfg, hp.lr).init(params)
    env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
    n_rows = cfg.num_envs * cfg.rollout_steps
    mb = n_rows // cfg.minibatches

    def rollout_step(carry, k):
        state, p = carry
        action, keep, logit = masked_action(cfg, agent, actor_params, p.mask, state.obs, k)
        nxt = jax.vmap(env.step)(state, action)
        value = nets.value.apply(p.value, state.obs)[..., 0]
        next_value = nets.value.apply(p.value, nxt.info["next_obs"])[..., 0]
        ro = _Rollout(state.obs, keep, _bernoulli_logp(logit, keep), value,
                      nxt.reward + hp.blind_bonus * (1.0 - keep), next_value,
                      nxt.info["terminated"], nxt.done)
        return (nxt, p), (ro, nxt.info["last_return"])

    def loss_fn(p, batch):
        obs, keep, old_logp, adv, ret = batch
        logit = nets.mask.apply(p.mask, obs)[..., 0]
        logp = _bernoulli_logp(logit, keep)
        ratio = jnp.exp(logp - old_logp)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv,
                                   jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
        v = nets.value.apply(p.value, obs)[..., 0]
        v_loss = 0.5 * jnp.mean(jnp.square(v - ret))
        pk = jax.nn.sigmoid(logit)
        ent = -jnp.mean(pk * jax.nn.log_sigmoid(logit) + (1 - pk) * jax.nn.log_sigmoid(-logit))
        return pg + hp.value_coef * v_loss - hp.entropy_coef * ent, (pg, v_loss)

    def iteration(ms: MaskTrainState, _):
        key, k_roll, k_perm = jax.random.split(ms.key, 3)
        (env_state, _), (ro, last_ret) = jax.lax.scan(
            rollout_step, (ms.env_state, ms.params), jax.random.split(k_roll, cfg.rollout_steps))
        adv = _gae(ro, cfg.discount, cfg.gae_lambda)
        ret = adv + ro.value
        flat = jax.tree_util.tree_map(lambda x: x.reshape((n_rows,) + x.shape[2:]),
                                      (ro.obs, ro.keep, ro.logp, adv, ret))

        def epoch(carry, k):
            p, o = carry
            perm = jax.random.permutation(k, n_rows).reshape(cfg.minibatches, mb)

            def minibatch(c, idx):
                p, o = c
                batch = jax.tree_util.tree_map(lambda x: x[idx], flat)
                (_, (pg, vl)), g = jax.value_and_grad(loss_fn, has_aux=True)(p, batch)
                upd, o = _optimizer(cfg, hp.lr).update(g, o, p)
                return (optax.apply_updates(p, upd), o), (pg, vl)

            return jax.lax.scan(minibatch, (p, o), perm)

        (params, opt), (pg, vl) = jax.lax.scan(epoch, (ms.params, ms.opt),
                                               jax.random.split(k_perm, cfg.epochs))
        metrics = {"blind_rate": 1.0 - ro.keep.mean(), "masked_return": last_ret[-1].mean(),
                   "policy_loss": pg.mean(), "value_loss": vl.mean()}
        return MaskTrainState(params, opt, env_state, key), metrics

    ms, metrics = jax.lax.scan(iteration, MaskTrainState(params, opt, env_state, k_run), None,
                               length=cfg.iterations)
    return ms.params, metrics


def mask_fidelity(env, agent: Any, actor_params, mask_params, key: jax.Array,
                  cfg: MaskConfig = MaskConfig(), episodes: int = 16) -> dict:
    """Ground-truth return of the agent and of the masked agent on ``episodes`` fresh episodes
    (the same initial states), and the masked agent's blinding rate. A faithful mask keeps the
    return while blinding often."""
    keys = jax.random.split(key, episodes)
    s0 = jax.vmap(env.reset)(keys)

    def run(masked: bool, k):
        def step(carry, kk):
            state, ret, alive, blinds, steps = carry
            if masked:
                a, keep, _ = masked_action(cfg, agent, actor_params, mask_params, state.obs, kk)
            else:
                a = agent_action(agent, actor_params, state.obs, kk, cfg.deterministic_agent)
                keep = jnp.ones(episodes)
            state = jax.vmap(env.step)(state, a)
            ret = ret + alive * state.info["dense_reward"]
            blinds = blinds + alive * (1.0 - keep)
            steps = steps + alive
            alive = alive * (1.0 - state.done)
            return (state, ret, alive, blinds, steps), None

        z = jnp.zeros(episodes)
        (_, ret, _, blinds, steps), _ = jax.lax.scan(step, (s0, z, z + 1.0, z, z),
                                                     jax.random.split(k, env.episode_length))
        return ret, blinds.sum() / jnp.maximum(steps.sum(), 1.0)

    k_a, k_m = jax.random.split(key)
    agent_ret, _ = run(False, k_a)
    masked_ret, blind_rate = run(True, k_m)
    return {"agent_return": agent_ret.mean(), "masked_return": masked_ret.mean(),
            "blind_rate": blind_rate}
