"""LIR: learning intrinsic rewards for policy gradient (Zheng et al., NeurIPS 2018), fine-tuning
with the agent's own algorithm: SAC, TD3 or PPO (chosen by the agent config in
``BudgetConfig.sac``). The SAC version is described first, then what differs for TD3 and PPO.

**SAC.**

* **Intrinsic reward** ``r_in(s, a)``: an MLP on (s, a) with tanh hidden layers and a tanh output
  (LIRPG's architecture, 2 x 64), output layer initialised to zero so that r_in = 0 and the
  refinement starts from the agent's objective exactly.
* **Policy** learns on ``r + w * r_in`` (``intrinsic_weight`` w): ordinary SAC updates on the
  agent's (continued) replay buffer with ``reward_fn = r + w * r_in`` applied at sample time.
* **Extrinsic critic** ``Q_ex``: a twin critic of the current policy on the ground-truth reward
  alone (expected-SARSA TD with the clipped double-Q target and *no* entropy term, i.e. SAC's
  ``critic_loss`` with alpha = 0), initialised from the agent's critic, updated after every SAC
  update on the same batch; it plays the role of LIRPG's extrinsic value V^ex.
* **Meta-gradient.** SAC's "policy update" is one soft policy-iteration step: a critic step on
  the mixed reward followed by an actor step on the updated critic. For a batch B,
  ``theta'(eta) = actor_step(critic_step(eta))`` (the same losses, keys, Adam states and learning
  rates as the real update; the Adam steps are optax updates, differentiated through with
  ``eps_root = 1e-16`` so that sqrt is differentiable at zero second moments), and the extrinsic
  objective after that update is ``J_ex(theta') = mean_{s in B} min_i Q_ex_i(s, a')``,
  ``a' ~ pi_theta'(.|s)`` (reparameterised, fixed noise). ``eta`` ascends
  ``dJ_ex(theta'(eta))/d eta`` with Adam (global-norm clip 0.5 as LIRPG, epsilon 1e-16 because
  the meta-gradient is tiny). SAC's ``critic_loss``
  stops the gradient through its TD target (as TD learning must); the critic step's dependence on
  the reward is restored exactly by adding the zero-valued term
  ``-mean_b sum_i Q_i(s_b, a_b) * (reward_b - stop_gradient(reward_b))`` to the critic loss of the
  look-ahead (the squared TD error's gradient is linear in the reward). The meta-gradient is
  checked against finite differences of ``J_ex(theta'(eta))`` in the tests.
* **Schedule.** Per train step: one vector env step, G SAC updates (+ G extrinsic-critic
  updates), then ``meta_updates_per_step`` meta-gradient steps of eta on fresh batches, from the
  current actor/critic/Adam states.

**TD3.** The policy learns by TD3 updates (policy delay, target smoothing) on ``r + w r_in``.
``Q_ex`` is a twin critic on r alone with TD3's target (clipped double Q of the target critic of
Q_ex at the smoothed action of TD3's target actor), Polyak-averaged after every update. The
look-ahead is one full (delayed) TD3 update, ``theta'(eta) = actor_step(critic_step(eta))``: a
critic step on the mixed reward (with the same reward-sensitivity term, since TD3's target also
stops gradients) then the deterministic-policy-gradient actor step ascending ``Q_1(s, mu(s))`` on
the updated critic, both with TD3's Adam states; ``J_ex(theta') = mean_s min_i Q_ex_i(s,
mu_theta'(s))`` (no sampling noise: the actor is deterministic). ``td3_lookahead_update`` equals
``td3_update(..., delayed_step=True)``'s actor (tested).

**PPO** (LIRPG's own setting). One train step is one PPO iteration on ``r + w r_in(s, tanh(u))``:
the rollout, then the agent's PPO update (its value network learns the mixed return, LIRPG's
V^{ex+in}). An extrinsic value network ``V_ex`` (the agent's value architecture, initialised from
the agent's value network) regresses on the GAE targets of r alone after every iteration
(``update_epochs`` x ``num_minibatches`` Adam steps, as the agent's value). The meta-gradient
goes through one PPO policy update, as LIRPG's through one policy-gradient step: from the
rollout's parameters and Adam state, ``theta'(eta)`` is one clipped-surrogate Adam step (PPO's
loss, global-norm clip and Adam, ``eps_root`` as above) on a random minibatch of the rollout whose
advantages are the GAE of ``reward_scale (r + w r_in_eta)`` with the agent's value network
(differentiable in eta; GAE is linear in the reward); the extrinsic objective is LIRPG's
importance-sampled ``J_ex(theta') = mean_b pi_theta'(u_b|s_b) / pi_old(u_b|s_b) * A_ex_b`` on the
same minibatch, with ``A_ex`` the GAE of ``reward_scale * r`` under ``V_ex``. eta takes one Adam
step per iteration (``meta_updates_per_step`` minibatches).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from utility_jax.agents import td3 as td3_lib
from utility_jax.agents.common import clip_by_global_norm
from utility_jax.agents.ppo import PPO, PPOBatch, PPOHParams, Rollout, gae, normal_log_prob
from utility_jax.agents.replay import Transition, buffer_sample
from utility_jax.agents.sac import (
    SACHParams,
    SACNets,
    SACOptState,
    SACParams,
    actor_loss,
    critic_loss,
    policy_sample,
)
from utility_jax.agents.td3 import TD3HParams, TD3Nets, TD3OptState, TD3Params
from utility_jax.baselines.common import (
    BudgetConfig,
    FineTuner,
    ImproveState,
    advance,
    start_state,
    step_metrics,
)
from utility_jax.baselines.learners import PPOLearner

LOOKAHEAD_EPS_ROOT = 1e-16
"""``eps_root`` of the differentiated look-ahead Adam steps (the real updates use 0)."""


class IntrinsicReward(nn.Module):
    """r_in(s, a) = tanh(MLP_tanh(s, a)), output layer zero-initialised."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths (tanh activations)."""

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        out = nn.Dense(1, kernel_init=nn.initializers.zeros, bias_init=nn.initializers.zeros)(x)
        return jnp.tanh(out[..., 0])


@dataclasses.dataclass(frozen=True)
class LIRConfig:
    """Static configuration of LIR."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the intrinsic reward network (LIRPG: 2 x 64, tanh)."""
    meta_updates_per_step: int = 1
    """Meta-gradient steps of the intrinsic reward per train step."""
    meta_grad_clip: float = 0.5
    """Global-norm clip of the intrinsic reward's meta-gradient (LIRPG's max_grad_norm)."""
    meta_adam_eps: float = 1e-16
    """Adam epsilon of the intrinsic reward. The meta-gradient is second order in the SAC
    learning rates (about 1e-9 at 3e-4), far below Adam's usual 1e-8, which would otherwise
    dominate the denominator and scale the steps down by orders of magnitude."""

    def validate(self) -> "LIRConfig":
        """Raise ValueError for an impossible configuration."""
        if self.meta_updates_per_step < 1:
            raise ValueError(f"meta_updates_per_step must be >= 1, got "
                             f"{self.meta_updates_per_step}")
        return self


class LIRHParams(NamedTuple):
    """Sweepable scalars of LIR."""

    intrinsic_lr: Any = 1e-4
    """Adam learning rate of the intrinsic reward (LIRPG's lr_beta)."""
    intrinsic_weight: Any = 1.0
    """w in r + w * r_in (LIRPG's r_in_coef; the extrinsic reward keeps weight 1)."""
    extrinsic_critic_lr: Any = 3e-4
    """Adam learning rate of the extrinsic critic Q_ex."""


class ExtrinsicCritic(NamedTuple):
    """Q_ex: twin critic of the current policy on the ground-truth reward (PPO: the extrinsic
    value network V_ex, with ``target = ()``)."""

    critic: Any
    target: Any
    opt: Any


class LIRMethod(NamedTuple):
    """LIR's part of the improvement state."""

    eta: Any
    """Intrinsic reward parameters."""
    eta_opt: Any
    q_ex: ExtrinsicCritic


def _adam(lr):
    return optax.inject_hyperparams(optax.adam)(learning_rate=lr)


def _eta_optimizer(cfg: LIRConfig, lr):
    clip, eps = float(cfg.meta_grad_clip), float(cfg.meta_adam_eps)
    return optax.inject_hyperparams(
        lambda learning_rate: optax.chain(optax.clip_by_global_norm(clip),
                                          optax.adam(learning_rate, eps=eps)))(learning_rate=lr)


def intrinsic_reward(cfg: LIRConfig, eta, obs: jax.Array, action: jax.Array) -> jax.Array:
    """r_in(s, a) in (-1, 1) for obs [..., O], action [..., A] -> [...]."""
    return IntrinsicReward(tuple(cfg.hidden)).apply(eta, obs, action)


def mixed_reward_fn(cfg: LIRConfig):
    """SAC ``reward_fn`` giving ``r + w * r_in(s, a)``; its ``reward_params`` are (eta, w)."""

    def reward_fn(reward_params, obs, action, next_obs, r):
        del next_obs
        eta, w = reward_params
        return r + w * intrinsic_reward(cfg, eta, obs, action)

    return reward_fn


def _no_entropy(params: SACParams, critic, target) -> SACParams:
    """SACParams whose soft target has alpha = 0 (``exp(-inf)``): the plain expected-SARSA
    target of the current policy."""
    return SACParams(params.actor, critic, target, jnp.asarray(-jnp.inf, jnp.float32))


def extrinsic_critic_update(nets: SACNets, params: SACParams, q_ex: ExtrinsicCritic,
                            batch: Transition, key: jax.Array, hp: SACHParams, lhp: LIRHParams):
    """One TD step of Q_ex on reward_scale * r (no entropy term) and its Polyak target."""
    p = _no_entropy(params, q_ex.critic, q_ex.target)
    (loss, _), g = jax.value_and_grad(critic_loss, has_aux=True)(
        q_ex.critic, p, nets, batch, hp.reward_scale * batch.reward, key)
    upd, opt = _adam(lhp.extrinsic_critic_lr).update(g, q_ex.opt, q_ex.critic)
    critic = optax.apply_updates(q_ex.critic, upd)
    target = optax.incremental_update(critic, q_ex.target, nets.tau)
    return ExtrinsicCritic(critic, target, opt), loss


def _lookahead_adam_step(params, grads, opt_state):
    """The optax Adam update of ``params`` from ``opt_state`` (the real optimiser state), with
    ``eps_root`` raised to ``LOOKAHEAD_EPS_ROOT`` so that it can be differentiated.

    ``inject_hyperparams`` reads the hyperparameters from the state, so ``eps_root`` is replaced
    there; the learning rate is the one stored in the state (the one the real updates use)."""
    opt_state = opt_state._replace(hyperparams={**opt_state.hyperparams,
                                                "eps_root": jnp.asarray(LOOKAHEAD_EPS_ROOT,
                                                                        jnp.float32)})
    upd, _ = _adam(0.0).update(grads, opt_state, params)
    return optax.apply_updates(params, upd)


def reward_sensitive_critic_grad(loss_fn, critic_apply, critic_params, batch: Transition,
                                 reward: jax.Array):
    """Gradient of a TD critic loss w.r.t. the critic that is differentiable w.r.t. ``reward``.

    ``loss_fn(critic_params, reward) -> loss`` is ``0.5 mean_b sum_i (Q_i(s_b, a_b) - y_b)^2``
    with a target ``y = reward + ...`` whose gradient is stopped (SAC's and TD3's critic losses);
    its critic gradient is linear in the reward with slope ``-mean_b sum_i dQ_i/dc``, restored by
    the zero-valued term ``-mean_b sum_i Q_i(s_b, a_b) (reward_b - stop_gradient(reward_b))``."""
    g = jax.grad(loss_fn)(critic_params, jax.lax.stop_gradient(reward))

    def sensitivity(c):
        q = critic_apply(c, batch.obs, batch.action)  # [B, n_critics]
        return -jnp.mean(jnp.sum(q, axis=-1) * (reward - jax.lax.stop_gradient(reward)))

    return jax.tree_util.tree_map(jnp.add, g, jax.grad(sensitivity)(critic_params))


def _critic_grad_with_reward_sensitivity(nets: SACNets, params: SACParams, batch: Transition,
                                         reward: jax.Array, key: jax.Array):
    """grad of SAC's critic_loss w.r.t. the critic, differentiable w.r.t. the reward."""
    return reward_sensitive_critic_grad(
        lambda c, r: critic_loss(c, params, nets, batch, r, key)[0], nets.critic.apply,
        params.critic, batch, reward)


def lookahead_update(eta, lcfg: LIRConfig, weight, nets: SACNets, params: SACParams,
                     opt: SACOptState, batch: Transition, key: jax.Array, hp: SACHParams):
    """(critic', actor') after one SAC critic step then actor step on ``r + weight * r_in_eta``,
    differentiable w.r.t. ``eta``. With the same ``key`` it is ``sac_update``'s critic and actor
    update (up to the look-ahead's ``eps_root``)."""
    k_critic, k_actor = jax.random.split(key)
    reward = hp.reward_scale * (batch.reward
                                + weight * intrinsic_reward(lcfg, eta, batch.obs, batch.action))
    c_grad = _critic_grad_with_reward_sensitivity(nets, params, batch, reward, k_critic)
    critic1 = _lookahead_adam_step(params.critic, c_grad, opt.critic)
    a_grad, _ = jax.grad(actor_loss, has_aux=True)(params.actor, params._replace(critic=critic1),
                                                   nets, batch.obs, k_actor)
    actor1 = _lookahead_adam_step(params.actor, a_grad, opt.actor)
    return critic1, actor1


def lookahead_objective(eta, lcfg: LIRConfig, weight, nets: SACNets, params: SACParams,
                        opt: SACOptState, q_ex_critic, batch: Transition, key: jax.Array,
                        hp: SACHParams):
    """J_ex(theta'(eta)): extrinsic value of the actor after one SAC critic+actor step on
    ``r + weight * r_in_eta`` (see module docstring). ``key`` splits into the update's key (used
    as ``sac_update`` uses its key) and the key of J_ex's action sample."""
    k_update, k_eval = jax.random.split(key)
    _, actor1 = lookahead_update(eta, lcfg, weight, nets, params, opt, batch, k_update, hp)
    a, _ = policy_sample(nets, actor1, batch.obs, k_eval)
    return jnp.mean(nets.critic.apply(q_ex_critic, batch.obs, a).min(axis=-1))


def meta_gradient(eta, lcfg: LIRConfig, weight, nets: SACNets, params: SACParams,
                  opt: SACOptState, q_ex_critic, batch: Transition, key: jax.Array,
                  hp: SACHParams):
    """(J_ex(theta'(eta)), dJ_ex/d eta)."""
    return jax.value_and_grad(lookahead_objective)(eta, lcfg, weight, nets, params, opt,
                                                   q_ex_critic, batch, key, hp)


# ---- TD3 ------------------------------------------------------------------------------------
def td3_extrinsic_critic_update(nets: TD3Nets, params: TD3Params, q_ex: ExtrinsicCritic,
                                batch: Transition, key: jax.Array, hp: TD3HParams,
                                lhp: LIRHParams):
    """One TD step of Q_ex on reward_scale * r with TD3's target (Q_ex's target critic at the
    smoothed action of the learner's target actor) and its Polyak target."""
    p = params._replace(critic=q_ex.critic, target_critic=q_ex.target)
    y = td3_lib.critic_target(nets, p, batch, hp.reward_scale * batch.reward, key, hp)
    (loss, _), g = jax.value_and_grad(td3_lib.critic_loss, has_aux=True)(q_ex.critic, nets,
                                                                         batch, y)
    upd, opt = _adam(lhp.extrinsic_critic_lr).update(g, q_ex.opt, q_ex.critic)
    critic = optax.apply_updates(q_ex.critic, upd)
    target = optax.incremental_update(critic, q_ex.target, nets.tau)
    return ExtrinsicCritic(critic, target, opt), loss


def td3_lookahead_update(eta, lcfg: LIRConfig, weight, nets: TD3Nets, params: TD3Params,
                         opt: TD3OptState, batch: Transition, key: jax.Array, hp: TD3HParams):
    """(critic', actor') after one full (delayed) TD3 update on ``r + weight * r_in_eta``,
    differentiable w.r.t. ``eta``. With the same ``key`` it is ``td3_update(...,
    delayed_step=True)``'s critic and actor (up to the look-ahead's ``eps_root``)."""
    reward = hp.reward_scale * (batch.reward
                                + weight * intrinsic_reward(lcfg, eta, batch.obs, batch.action))

    def loss_fn(c, r):
        y = td3_lib.critic_target(nets, params, batch, r, key, hp)
        return td3_lib.critic_loss(c, nets, batch, y)[0]

    c_grad = reward_sensitive_critic_grad(loss_fn, nets.critic.apply, params.critic, batch,
                                          reward)
    critic1 = _lookahead_adam_step(params.critic, c_grad, opt.critic)
    a_grad = jax.grad(td3_lib.actor_loss)(params.actor, nets, critic1, batch.obs)
    actor1 = _lookahead_adam_step(params.actor, a_grad, opt.actor)
    return critic1, actor1


def td3_lookahead_objective(eta, lcfg: LIRConfig, weight, nets: TD3Nets, params: TD3Params,
                            opt: TD3OptState, q_ex_critic, batch: Transition, key: jax.Array,
                            hp: TD3HParams):
    """J_ex(theta'(eta)) = mean_s min_i Q_ex_i(s, mu_theta'(s)) after one TD3 critic+actor step
    on ``r + weight * r_in_eta``. ``key`` splits as in ``lookahead_objective``; its first half is
    the update's key (TD3's target smoothing noise), the second is unused (mu is deterministic)."""
    k_update, _ = jax.random.split(key)
    _, actor1 = td3_lookahead_update(eta, lcfg, weight, nets, params, opt, batch, k_update, hp)
    a = nets.actor.apply(actor1, batch.obs)
    return jnp.mean(nets.critic.apply(q_ex_critic, batch.obs, a).min(axis=-1))


def td3_meta_gradient(eta, lcfg: LIRConfig, weight, nets: TD3Nets, params: TD3Params,
                      opt: TD3OptState, q_ex_critic, batch: Transition, key: jax.Array,
                      hp: TD3HParams):
    """TD3: (J_ex(theta'(eta)), dJ_ex/d eta)."""
    return jax.value_and_grad(td3_lookahead_objective)(eta, lcfg, weight, nets, params, opt,
                                                       q_ex_critic, batch, key, hp)


# ---- PPO ------------------------------------------------------------------------------------
class PPOMetaBatch(NamedTuple):
    """What the PPO look-ahead needs from a rollout (all rows [T, N] / [T, N, .])."""

    rollout: Rollout
    value: jax.Array
    """V(s_t) of the agent's value network (no gradient)."""
    next_value: jax.Array
    """V(s'_t) of the true next observation."""
    adv_ex: jax.Array
    """Extrinsic advantages (GAE of reward_scale * r under V_ex)."""
    rows: jax.Array
    """[B] flat row indices of the look-ahead minibatch."""


def ppo_lookahead_policy(eta, lcfg: LIRConfig, weight, ppo: PPO, params, opt, stats,
                         mb: PPOMetaBatch, key: jax.Array, hp: PPOHParams):
    """The policy parameters after one PPO minibatch step on ``r + weight * r_in_eta``
    (clipped surrogate + value + entropy loss of ``ppo.loss``, global-norm clip, Adam from
    ``opt``), differentiable w.r.t. ``eta`` through the GAE of the mixed reward."""
    ro = mb.rollout
    r_in = intrinsic_reward(lcfg, eta, ro.obs, jnp.tanh(ro.u))
    reward = hp.reward_scale * (ro.reward + weight * r_in)
    adv, target = gae(reward, mb.value, mb.next_value, ro.terminated, ro.done, ppo.cfg.discount,
                      hp.gae_lambda)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])[mb.rows]
    batch = PPOBatch(flat(ro.obs), flat(ro.u), flat(ro.log_prob), flat(adv), flat(target))
    grads, _ = jax.grad(ppo.loss, has_aux=True)(params, stats, batch, key, hp)
    grads, _ = clip_by_global_norm(grads, hp.max_grad_norm)
    return _lookahead_adam_step(params, grads, opt).policy


def ppo_lookahead_objective(eta, lcfg: LIRConfig, weight, ppo: PPO, params, opt, stats,
                            mb: PPOMetaBatch, key: jax.Array, hp: PPOHParams):
    """LIRPG's J_ex(theta'(eta)) = mean_b exp(log pi_theta'(u_b|s_b) - log pi_old(u_b|s_b)) *
    A_ex_b on the look-ahead minibatch (``key``: the update's entropy sample)."""
    policy1 = ppo_lookahead_policy(eta, lcfg, weight, ppo, params, opt, stats, mb, key, hp)
    ro = mb.rollout
    flat = lambda x: x.reshape((-1,) + x.shape[2:])[mb.rows]
    loc, scale = ppo.policy_net.apply(policy1, ppo.normalize(stats, flat(ro.obs)))
    ratio = jnp.exp(normal_log_prob(flat(ro.u), loc, scale) - flat(ro.log_prob))
    return jnp.mean(ratio * flat(mb.adv_ex))


def ppo_meta_gradient(eta, lcfg: LIRConfig, weight, ppo: PPO, params, opt, stats,
                      mb: PPOMetaBatch, key: jax.Array, hp: PPOHParams):
    """PPO: (J_ex(theta'(eta)), dJ_ex/d eta)."""
    return jax.value_and_grad(ppo_lookahead_objective)(eta, lcfg, weight, ppo, params, opt,
                                                       stats, mb, key, hp)


def ppo_extrinsic_value_update(ppo: PPO, v_ex: ExtrinsicCritic, stats, ro: Rollout,
                               key: jax.Array, hp: PPOHParams, lhp: LIRHParams):
    """V_ex's regression on the extrinsic GAE targets of a rollout: ``update_epochs`` x
    ``num_minibatches`` Adam steps on ``0.5 (V_ex(s) - target)^2`` (global-norm clip as PPO).
    Returns (V_ex, mean loss)."""
    cfg = ppo.cfg
    x, nx = ppo.normalize(stats, ro.obs), ppo.normalize(stats, ro.next_obs)
    value = ppo.value_net.apply(v_ex.critic, x)
    next_value = ppo.value_net.apply(v_ex.critic, nx)
    _, target = gae(hp.reward_scale * ro.reward, value, next_value, ro.terminated, ro.done,
                    cfg.discount, hp.gae_lambda)
    n, M, B = cfg.steps_per_iteration, cfg.num_minibatches, cfg.minibatch_size
    rows = (x.reshape((n,) + x.shape[2:]), jax.lax.stop_gradient(target).reshape(n))
    tx = _adam(lhp.extrinsic_critic_lr)

    def sgd(carry, mb):
        p, o = carry
        xb, tb = mb
        loss, g = jax.value_and_grad(
            lambda p: 0.5 * jnp.mean(jnp.square(ppo.value_net.apply(p, xb) - tb)))(p)
        g, _ = clip_by_global_norm(g, hp.max_grad_norm)
        upd, o = tx.update(g, o, p)
        return (optax.apply_updates(p, upd), o), loss

    def epoch(carry, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree_util.tree_map(lambda a: a[perm].reshape((M, B) + a.shape[1:]), rows)
        return jax.lax.scan(sgd, carry, mbs)

    (p, o), losses = jax.lax.scan(epoch, (v_ex.critic, v_ex.opt),
                                  jax.random.split(key, cfg.update_epochs))
    return ExtrinsicCritic(p, (), o), jnp.mean(losses)


def ppo_meta_batch(ppo: PPO, value_params, v_ex_params, stats, ro: Rollout, key: jax.Array,
                   hp: PPOHParams) -> PPOMetaBatch:
    """The look-ahead's minibatch (``minibatch_size`` random rows) with the agent's values and
    the extrinsic advantages under V_ex."""
    x, nx = ppo.normalize(stats, ro.obs), ppo.normalize(stats, ro.next_obs)
    sg = jax.lax.stop_gradient
    value, next_value = sg(ppo.value_net.apply(value_params, x)), sg(ppo.value_net.apply(
        value_params, nx))
    vx, nvx = ppo.value_net.apply(v_ex_params, x), ppo.value_net.apply(v_ex_params, nx)
    adv_ex, _ = gae(hp.reward_scale * ro.reward, vx, nvx, ro.terminated, ro.done,
                    ppo.cfg.discount, hp.gae_lambda)
    rows = jax.random.permutation(key, ppo.cfg.steps_per_iteration)[:ppo.cfg.minibatch_size]
    return PPOMetaBatch(ro, value, next_value, sg(adv_ex), rows)


@dataclasses.dataclass(frozen=True)
class LIR(FineTuner):
    """The agent's own algorithm (SAC, TD3 or PPO) on r + w r_in with a meta-learned intrinsic
    reward (pure ``init`` / ``train_step`` / ``chunk``)."""

    env: Any
    budget: BudgetConfig
    cfg: LIRConfig = LIRConfig()

    name = "lir"
    algos = ("sac", "td3", "ppo")

    def default_hparams(self) -> LIRHParams:
        """Default sweepable scalars."""
        return LIRHParams()

    def init(self, agent_state: Any, key: jax.Array, hp: Any = None,
             mhp: LIRHParams = LIRHParams()):
        """Fresh intrinsic reward (r_in = 0); Q_ex copied from the agent's critic (PPO: V_ex from
        the agent's value network)."""
        del hp
        self.budget.validate()
        self.cfg.validate()
        k_eta, k_run = jax.random.split(key)
        o, a = self.env.observation_size, self.env.action_size
        eta = IntrinsicReward(tuple(self.cfg.hidden)).init(k_eta, jnp.zeros((1, o)),
                                                           jnp.zeros((1, a)))
        if self.algo == "ppo":
            v = agent_state.params.value
            q_ex = ExtrinsicCritic(v, (), _adam(mhp.extrinsic_critic_lr).init(v))
        else:
            crit = agent_state.params.critic
            q_ex = ExtrinsicCritic(crit, agent_state.params.target_critic,
                                   _adam(mhp.extrinsic_critic_lr).init(crit))
        method = LIRMethod(eta, _eta_optimizer(self.cfg, mhp.intrinsic_lr).init(eta), q_ex)
        return start_state(agent_state, k_run, method), {}

    def _meta_step(self, eta, eta_opt, meta_fn, mhp: LIRHParams, r_in_of):
        """One ascent step of eta on ``meta_fn(eta) -> (J_ex, dJ_ex/d eta)``."""
        j, g = meta_fn(eta)
        neg = jax.tree_util.tree_map(jnp.negative, g)  # ascend J_ex
        upd, eta_opt = _eta_optimizer(self.cfg, mhp.intrinsic_lr).update(neg, eta_opt, eta)
        r_in = r_in_of(eta)
        return (optax.apply_updates(eta, upd), eta_opt), {
            "meta_j_ex": j, "meta_grad_norm": optax.global_norm(g),
            "r_in_mean": jnp.mean(r_in), "r_in_std": jnp.std(r_in)}

    def train_step(self, st: ImproveState, hp: Any, mhp: LIRHParams):
        """SAC / TD3: env step, G updates of the agent's algorithm on r + w r_in (each followed by
        a Q_ex step), meta steps. PPO: one iteration (see the module docstring)."""
        if self.algo == "ppo":
            return self._ppo_iteration(st, hp, mhp)
        core, ts, m = self.core, st.ts, st.method
        nets = core.nets
        if self.algo == "sac":
            ex_update, meta_gradient_fn = extrinsic_critic_update, meta_gradient
        else:
            ex_update, meta_gradient_fn = td3_extrinsic_critic_update, td3_meta_gradient
        key, k_act, k_upd, k_meta = jax.random.split(ts.key, 4)
        action, _, next_state, buffer = core.act_and_step(ts, k_act, hp)

        def after(params, opt, q_ex, batch, k):
            q_ex, loss = ex_update(nets, params, q_ex, batch, k, hp, mhp)
            return params, opt, q_ex, {"extrinsic_critic_loss": loss}

        ts1, q_ex, um = core.learn(ts, buffer, k_upd, hp, mixed_reward_fn(self.cfg),
                                   (m.eta, mhp.intrinsic_weight), after, m.q_ex)
        params, opt = ts1.params, ts1.opt

        def meta(carry, k):
            eta, eta_opt = carry
            k_s, k_g = jax.random.split(k)
            batch = buffer_sample(buffer, k_s, self.budget.sac.batch_size)
            return self._meta_step(
                eta, eta_opt,
                lambda e: meta_gradient_fn(e, self.cfg, mhp.intrinsic_weight, nets, params, opt,
                                           q_ex.critic, batch, k_g, hp),
                mhp, lambda e: intrinsic_reward(self.cfg, e, batch.obs, batch.action))

        (eta, eta_opt), mm = jax.lax.scan(meta, (m.eta, m.eta_opt),
                                          jax.random.split(k_meta, self.cfg.meta_updates_per_step))
        metrics = step_metrics(next_state, um)
        metrics.update(jax.tree_util.tree_map(jnp.mean, mm))
        ts = advance(ts1, key, params, opt, buffer, next_state, self.budget.sac.num_envs)
        return st._replace(ts=ts, method=LIRMethod(eta, eta_opt, q_ex)), metrics

    def _ppo_iteration(self, st: ImproveState, hp: Any, mhp: LIRHParams):
        core = PPOLearner(self.budget.sac, self.env, mixed_reward_fn(self.cfg))
        ppo, ts, m = core.agent, st.ts, st.method
        key, k_roll, k_upd, k_meta, k_vex = jax.random.split(ts.key, 5)
        env_state, ro, _ = core.rollout(ts, k_roll)
        stats = core.statistics(ts, ro)  # the statistics the update normalises with

        def meta(carry, k):
            eta, eta_opt = carry
            k_rows, k_g = jax.random.split(k)
            mb = ppo_meta_batch(ppo, ts.params.value, m.q_ex.critic, stats, ro, k_rows, hp)
            return self._meta_step(
                eta, eta_opt,
                lambda e: ppo_meta_gradient(e, self.cfg, mhp.intrinsic_weight, ppo, ts.params,
                                            ts.opt, stats, mb, k_g, hp),
                mhp, lambda e: intrinsic_reward(self.cfg, e, ro.obs, jnp.tanh(ro.u)))

        (eta, eta_opt), mm = jax.lax.scan(meta, (m.eta, m.eta_opt),
                                          jax.random.split(k_meta, self.cfg.meta_updates_per_step))
        # The policy update with the intrinsic reward the rollout was judged by (as LIRPG).
        ts, metrics = core.update(ts, env_state, ro, k_upd, hp, (m.eta, mhp.intrinsic_weight))
        v_ex, v_loss = ppo_extrinsic_value_update(ppo, m.q_ex, stats, ro, k_vex, hp, mhp)
        metrics.update(jax.tree_util.tree_map(jnp.mean, mm))
        metrics["extrinsic_critic_loss"] = v_loss
        ts = ts._replace(key=key)
        return st._replace(ts=ts, method=LIRMethod(eta, eta_opt, v_ex)), metrics

    def chunk(self, st: ImproveState, hp: Any = None, mhp: LIRHParams = LIRHParams()):
        """``steps_per_chunk`` train steps (PPO: iterations) under ``lax.scan``, then the common
        evaluation."""
        hp = self.agent_hparams(hp)
        return self.run_chunk(lambda s: self.train_step(s, hp, mhp), st)
