"""Twin delayed DDPG (Fujimoto et al. 2018) as pure functions, with the SAC core's protocol.

Same structure as ``train.py``: one *train step* = one vector env step from ``num_envs`` envs with
the exploration policy ``clip(mu(s) + exploration_noise * N(0, 1), -1, 1)`` -> ring-buffer insert
-> ``grad_updates_per_step`` TD3 updates (a ``lax.scan``). Before learning, ``learning_starts``
env steps are collected with uniform random actions (part of ``init``). A *chunk* is a
``lax.scan`` of ``steps_per_chunk`` train steps followed by a deterministic ground-truth
evaluation with ``mu(s)``. ``TD3.train`` is one jittable program; ``jax.vmap`` of it over keys
(and hparams) is a seed sweep; ``run_chunks`` drives ``init``/``chunk`` as a resumable host loop.

One update (``td3_update``), counted by the state's ``updates`` counter:

* **critic** (every update): both Q networks regress on
  ``y = r' + gamma (1 - terminated) min_i Q_targ_i(s', a~)`` with the *smoothed target action*
  ``a~ = clip(mu_targ(s') + clip(policy_noise * N(0, 1), -noise_clip, noise_clip), -1, 1)``,
  ``s'`` the true next observation (before auto-reset): truncations bootstrap, terminations do not;
* **actor and targets** (delayed): on every ``policy_delay``-th update (update numbers
  ``policy_delay, 2 policy_delay, ...``, counting from 1, as the reference implementation) the
  actor ascends ``Q_1(s, mu(s))`` and both target networks move by Polyak averaging with ``tau``;
  in between, the actor, its Adam state and both targets are left unchanged. When
  ``grad_updates_per_step`` is a multiple of ``policy_delay`` the train step applies this schedule
  statically (groups of ``policy_delay - 1`` critic-only updates and one full update), so a
  vmapped seed sweep does not pay for the actor update on every critic update; otherwise it uses
  a ``lax.cond`` on the counter. Both give the same result.
* **rewards are data**: the buffer stores the ground-truth env reward; the update uses
  ``reward_scale * reward_fn(reward_params, obs, action, next_obs, r)`` on the sampled batch.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.common import evaluate_policy, transition
from utility_jax.agents.networks import MLP, TwinQ
from utility_jax.agents.replay import (
    ReplayBuffer,
    Transition,
    buffer_init,
    buffer_insert,
    buffer_sample,
)
from utility_jax.agents.sac import RewardFn, identity_reward, injected_adam
from utility_jax.agents.train import validate_replay_budget


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """Static configuration of a TD3 run (shapes and sizes; changing one recompiles).

    The sizes mirror ``SACConfig`` (same defaults), plus ``policy_delay``."""

    num_envs: int = 256
    """Parallel environments stepped per train step."""
    batch_size: int = 256
    """Transitions per gradient update."""
    grad_updates_per_step: int = 8
    """Gradient (critic) updates G per vector env step."""
    buffer_size: int = 1_000_000
    """Ring replay buffer capacity in transitions (rounded down to a multiple of num_envs)."""
    learning_starts: int = 10_240
    """Env steps collected with uniform random actions before learning (multiple of num_envs)."""
    total_env_steps: int = 1_024_000
    """Total env steps of the run, random warm-up included."""
    steps_per_chunk: int = 100
    """Train steps per jitted chunk (one evaluation, metrics line and checkpoint per chunk)."""
    eval_episodes: int = 16
    """Episodes (parallel envs) of each deterministic evaluation."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of actor and critics."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak factor of both target networks (applied on delayed updates only)."""
    policy_delay: int = 2
    """Actor and target updates happen on every policy_delay-th critic update."""

    @property
    def steps_per_env_chunk(self) -> int:
        """Env steps collected per chunk."""
        return self.steps_per_chunk * self.num_envs

    @property
    def num_chunks(self) -> int:
        """Number of chunks after the random warm-up."""
        return (self.total_env_steps - self.learning_starts) // self.steps_per_env_chunk

    def validate(self) -> "TD3Config":
        """Raise BudgetError, saying what to change, when the budget cannot be run as given."""
        validate_replay_budget(self, extra_positive=("policy_delay",))
        return self


class TD3HParams(NamedTuple):
    """Sweepable scalars of TD3; each may carry a leading seed axis under vmap."""

    actor_lr: Any = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: Any = 3e-4
    """Adam learning rate of the twin critic."""
    exploration_noise: Any = 0.1
    """Std of the Gaussian noise added to mu(s) when collecting data (actions in [-1, 1])."""
    policy_noise: Any = 0.2
    """Std of the target policy smoothing noise."""
    noise_clip: Any = 0.5
    """The smoothing noise is clipped to [-noise_clip, noise_clip]."""
    reward_scale: Any = 1.0
    """Multiplies the (reshaped) reward in the critic target."""


class DeterministicActor(nn.Module):
    """mu(s) = tanh(MLP(s)) in [-1, 1]^A."""

    hidden: Sequence[int]
    """Width of each hidden layer."""
    action_size: int
    """Dimension of the action space."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden, self.action_size)(obs))


class TD3Nets(NamedTuple):
    """The flax modules and static constants of one TD3 instance."""

    actor: DeterministicActor
    critic: TwinQ
    discount: float
    tau: float
    policy_delay: int


class TD3Params(NamedTuple):
    """All learned parameters of TD3."""

    actor: Any
    critic: Any
    target_actor: Any
    target_critic: Any


class TD3OptState(NamedTuple):
    """Optimiser states (learning rates injected as state, so they are sweepable)."""

    actor: Any
    critic: Any


def make_nets(obs_size: int, action_size: int, hidden: tuple[int, ...] = (256, 256),
              discount: float = 0.99, tau: float = 0.005, policy_delay: int = 2) -> TD3Nets:
    """TD3 modules for the given sizes."""
    del obs_size
    return TD3Nets(DeterministicActor(hidden, action_size), TwinQ(hidden), discount, tau,
                   int(policy_delay))


def td3_init(nets: TD3Nets, key: jax.Array, obs_size: int, hp: TD3HParams):
    """Fresh parameters (targets equal to the online networks) and optimiser states."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, nets.actor.action_size), jnp.float32)
    actor = nets.actor.init(k_actor, obs)
    critic = nets.critic.init(k_critic, obs, act)
    params = TD3Params(actor, critic, actor, critic)
    opt = TD3OptState(injected_adam(hp.actor_lr).init(actor), injected_adam(hp.critic_lr).init(critic))
    return params, opt


def smoothing_noise(key: jax.Array, shape: tuple[int, ...], policy_noise: Any,
                    noise_clip: Any) -> jax.Array:
    """clip(policy_noise * N(0, 1), -noise_clip, noise_clip) of the given shape."""
    eps = policy_noise * jax.random.normal(key, shape)
    return jnp.clip(eps, -noise_clip, noise_clip)


def target_action(nets: TD3Nets, target_actor_params, next_obs: jax.Array, key: jax.Array,
                  policy_noise: Any, noise_clip: Any) -> jax.Array:
    """The smoothed target action clip(mu_targ(s') + smoothing_noise, -1, 1)."""
    mu = nets.actor.apply(target_actor_params, next_obs)
    return jnp.clip(mu + smoothing_noise(key, mu.shape, policy_noise, noise_clip), -1.0, 1.0)


def critic_target(nets: TD3Nets, params: TD3Params, batch: Transition, reward: jax.Array,
                  key: jax.Array, hp: TD3HParams) -> jax.Array:
    """y = reward + gamma * discount_mask * min_i Q_targ_i(s', a~) (no gradient)."""
    a = target_action(nets, params.target_actor, batch.next_obs, key, hp.policy_noise,
                      hp.noise_clip)
    next_q = nets.critic.apply(params.target_critic, batch.next_obs, a).min(axis=-1)
    return jax.lax.stop_gradient(reward + batch.discount * nets.discount * next_q)


def critic_loss(critic_params, nets: TD3Nets, batch: Transition, target: jax.Array):
    """0.5 * sum_i E[(Q_i(s, a) - y)^2]; returns (loss, mean Q)."""
    q = nets.critic.apply(critic_params, batch.obs, batch.action)
    return 0.5 * jnp.mean(jnp.sum(jnp.square(q - target[:, None]), axis=-1)), q.mean()


def actor_loss(actor_params, nets: TD3Nets, critic_params, obs: jax.Array):
    """-E[Q_1(s, mu(s))] (the deterministic policy gradient on the first critic)."""
    return -jnp.mean(nets.critic.apply(critic_params, obs, nets.actor.apply(actor_params, obs))[..., 0])


def td3_update(
    nets: TD3Nets,
    params: TD3Params,
    opt: TD3OptState,
    batch: Transition,
    key: jax.Array,
    hp: TD3HParams,
    update_index: jax.Array,
    reward_fn: RewardFn = identity_reward,
    reward_params: Any = None,
    delayed_step: bool | None = None,
):
    """One TD3 update; ``update_index`` counts the updates done before this one (0-based).

    The critic always moves; the actor (with its Adam state) and both targets move only when
    ``(update_index + 1) % policy_delay == 0`` (a ``lax.cond``). A Python bool ``delayed_step``
    fixes that choice statically instead (``update_index`` is then ignored): under ``vmap`` a
    ``cond`` on a per-seed counter runs both branches, so the train step uses static schedules
    where it can. Returns (params, opt, metrics).
    """
    reward = hp.reward_scale * reward_fn(reward_params, batch.obs, batch.action, batch.next_obs,
                                         batch.reward)
    target = critic_target(nets, params, batch, reward, key, hp)
    (c_loss, q_mean), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(
        params.critic, nets, batch, target)
    c_upd, c_opt = injected_adam(hp.critic_lr).update(c_grad, opt.critic, params.critic)
    critic = optax.apply_updates(params.critic, c_upd)

    def delayed(_):
        a_loss, a_grad = jax.value_and_grad(actor_loss)(params.actor, nets, critic, batch.obs)
        a_upd, a_opt = injected_adam(hp.actor_lr).update(a_grad, opt.actor, params.actor)
        actor = optax.apply_updates(params.actor, a_upd)
        t_actor = optax.incremental_update(actor, params.target_actor, nets.tau)
        t_critic = optax.incremental_update(critic, params.target_critic, nets.tau)
        return actor, a_opt, t_actor, t_critic, a_loss

    def skip(_):
        return (params.actor, opt.actor, params.target_actor, params.target_critic,
                jnp.zeros((), jnp.float32))

    if delayed_step is None:
        do_actor = (update_index + 1) % nets.policy_delay == 0
        actor, a_opt, t_actor, t_critic, a_loss = jax.lax.cond(do_actor, delayed, skip, None)
    else:
        do_actor = jnp.asarray(bool(delayed_step))
        actor, a_opt, t_actor, t_critic, a_loss = (delayed if delayed_step else skip)(None)
    metrics = {
        "critic_loss": c_loss,
        "actor_loss": a_loss,
        "q_mean": q_mean,
        "train_reward": jnp.mean(reward),
        "actor_updated": do_actor.astype(jnp.float32),
    }
    return TD3Params(actor, critic, t_actor, t_critic), TD3OptState(a_opt, c_opt), metrics


class TD3TrainState(NamedTuple):
    """The whole state of a TD3 run: enough to continue it bit-identically."""

    params: TD3Params
    opt: TD3OptState
    buffer: ReplayBuffer
    env_state: Any
    """Batched env state (num_envs), including delay accumulators and auto-reset keys."""
    key: jax.Array
    """PRNG key (raw uint32[2]) of the run."""
    step: jax.Array
    """int32: train steps done after warm-up."""
    env_steps: jax.Array
    """int32: env steps done, warm-up included."""
    updates: jax.Array
    """int32: gradient updates done (drives the policy delay)."""


@dataclasses.dataclass(frozen=True)
class TD3:
    """Pure TD3 functions bound to a config, an env and a reward_fn (see module docstring)."""

    cfg: TD3Config
    env: Any
    reward_fn: RewardFn = identity_reward
    trace_hook: Callable[[str], None] | None = None
    """Called with a function's name each time it is traced (for no-retracing tests)."""

    @property
    def nets(self) -> TD3Nets:
        """The TD3 modules."""
        return make_nets(self.env.observation_size, self.env.action_size, self.cfg.hidden,
                         self.cfg.discount, self.cfg.tau, self.cfg.policy_delay)

    def _traced(self, name: str) -> None:
        if self.trace_hook is not None:
            self.trace_hook(name)

    def default_hparams(self) -> TD3HParams:
        """The default sweepable hyperparameters."""
        return TD3HParams()

    def _buffer_capacity(self) -> int:
        return (self.cfg.buffer_size // self.cfg.num_envs) * self.cfg.num_envs

    # ---- acting ------------------------------------------------------------------------------
    def actor_params(self, ts: TD3TrainState):
        """What ``evaluate`` and ``policy_fn`` need from a train state."""
        return ts.params.actor

    def act(self, actor_params, obs: jax.Array, key: jax.Array | None = None,
            deterministic: bool = False, exploration_noise: Any = 0.1) -> jax.Array:
        """mu(s), or clip(mu(s) + exploration_noise * N(0, 1), -1, 1) when not deterministic."""
        mu = self.nets.actor.apply(actor_params, obs)
        if deterministic:
            return mu
        noise = exploration_noise * jax.random.normal(key, mu.shape, mu.dtype)
        return jnp.clip(mu + noise, -1.0, 1.0)

    def policy_fn(self, deterministic: bool = False, exploration_noise: float = 0.1):
        """``policy_fn(actor_params, obs[B, O], key) -> action[B, A]`` (the explain stage's
        PolicyFn), with ``actor_params = actor_params(ts)``."""
        return lambda p, obs, key: self.act(p, obs, key, deterministic, exploration_noise)

    # ---- env interaction -----------------------------------------------------------------------
    def _env_step(self, env_state, action):
        return jax.vmap(self.env.step)(env_state, action)

    def _random_step(self, carry, key):
        env_state, buffer = carry
        action = jax.random.uniform(key, (self.cfg.num_envs, self.env.action_size), minval=-1.0,
                                    maxval=1.0)
        next_state = self._env_step(env_state, action)
        return (next_state, buffer_insert(buffer, transition(env_state, action, next_state))), None

    def init(self, key: jax.Array, hp: TD3HParams = TD3HParams()) -> TD3TrainState:
        """Fresh run: networks, empty buffer, reset envs, then the random warm-up collection."""
        self._traced("init")
        self.cfg.validate()
        k_net, k_env, k_warm, k_run = jax.random.split(key, 4)
        params, opt = td3_init(self.nets, k_net, self.env.observation_size, hp)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
        obs0 = env_state.obs[0]
        example = Transition(obs0, jnp.zeros(self.env.action_size), jnp.zeros(()), obs0,
                             jnp.zeros(()))
        buffer = buffer_init(self._buffer_capacity(), example)
        n_warm = self.cfg.learning_starts // self.cfg.num_envs
        (env_state, buffer), _ = jax.lax.scan(self._random_step, (env_state, buffer),
                                              jax.random.split(k_warm, n_warm))
        zero = jnp.zeros((), jnp.int32)
        return TD3TrainState(params, opt, buffer, env_state, k_run, zero,
                             jnp.asarray(self.cfg.learning_starts, jnp.int32), zero)

    def updates(self, params, opt, updates, buffer, key: jax.Array, hp: TD3HParams,
                reward_params: Any = None, reward_fn: RewardFn | None = None,
                after_update: Callable | None = None, extra: Any = None):
        """``grad_updates_per_step`` TD3 updates on uniform batches of ``buffer`` with the policy
        delay counted by ``updates`` (static groups of ``policy_delay`` updates when it divides G,
        else the counter decides). ``reward_fn`` defaults to the agent's. ``after_update(params,
        opt, extra, batch, key) -> (params, opt, extra, metrics)``, if given, runs after each
        update on the same batch (the baselines' extra steps). Returns ``(params, opt, updates,
        extra, metrics)``; ``actor_loss`` is averaged over the delayed updates only."""
        nets = self.nets
        reward_fn = self.reward_fn if reward_fn is None else reward_fn

        def update(carry, k, delayed_step=None):
            params, opt, n, extra = carry
            k_s, k_u = jax.random.split(k)
            batch = buffer_sample(buffer, k_s, self.cfg.batch_size)
            params, opt, m = td3_update(nets, params, opt, batch, k_u, hp, n, reward_fn,
                                        reward_params, delayed_step)
            if after_update is not None:
                params, opt, extra, m2 = after_update(params, opt, extra, batch,
                                                      jax.random.fold_in(k, 1))
                m = {**m, **m2}
            return (params, opt, n + 1, extra), m

        G, d = self.cfg.grad_updates_per_step, self.cfg.policy_delay
        keys = jax.random.split(key, G)
        carry = (params, opt, updates, extra)
        if G % d == 0:
            # Static schedule: every train step starts at a multiple of policy_delay updates, so
            # each group of d updates is (d - 1) critic-only updates then one delayed update.
            def group(carry, ks):
                ms = []
                if d > 1:
                    carry, m0 = jax.lax.scan(lambda c, k: update(c, k, False), carry, ks[:-1])
                    ms.append(m0)
                carry, m1 = update(carry, ks[-1], True)
                ms.append(jax.tree_util.tree_map(lambda x: x[None], m1))
                return carry, jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *ms)

            (params, opt, updates, extra), m = jax.lax.scan(group, carry,
                                                            keys.reshape(G // d, d, -1))
        else:
            (params, opt, updates, extra), m = jax.lax.scan(update, carry, keys)
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        # Mean over the delayed updates only (the others report 0).
        metrics["actor_loss"] = m["actor_loss"].sum() / jnp.maximum(m["actor_updated"].sum(), 1.0)
        return params, opt, updates, extra, metrics

    def train_step(self, ts: TD3TrainState, hp: TD3HParams, reward_params: Any = None):
        """One vector env step with exploration noise, buffer insert, G TD3 updates."""
        key, k_act, k_upd = jax.random.split(ts.key, 3)
        action = self.act(ts.params.actor, ts.env_state.obs, k_act,
                          exploration_noise=hp.exploration_noise)
        next_state = self._env_step(ts.env_state, action)
        buffer = buffer_insert(ts.buffer, transition(ts.env_state, action, next_state))

        params, opt, updates, _, metrics = self.updates(ts.params, ts.opt, ts.updates, buffer,
                                                         k_upd, hp, reward_params)
        metrics["train_return"] = jnp.mean(next_state.info["last_return"])
        metrics["env_reward"] = jnp.mean(next_state.reward)
        ts = TD3TrainState(params, opt, buffer, next_state, key, ts.step + 1,
                           ts.env_steps + self.cfg.num_envs, updates)
        return ts, metrics

    # ---- the SAC-core protocol ---------------------------------------------------------------
    def chunk(self, ts: TD3TrainState, hp: TD3HParams = TD3HParams(), reward_params: Any = None):
        """steps_per_chunk train steps (lax.scan) then a deterministic evaluation."""
        self._traced("chunk")
        ts, m = jax.lax.scan(lambda t, _: self.train_step(t, hp, reward_params), ts, None,
                             length=self.cfg.steps_per_chunk)
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        metrics["train_return"] = m["train_return"][-1]
        key, k_eval = jax.random.split(ts.key)
        ts = ts._replace(key=key)
        metrics.update(self.evaluate(ts.params.actor, k_eval))
        metrics["env_steps"] = ts.env_steps
        return ts, metrics

    def evaluate(self, actor_params, key: jax.Array) -> dict:
        """Deterministic policy mu(s) on eval_episodes fresh episodes; ground-truth return (mean
        and std over episodes), as ``SAC.evaluate``."""
        return evaluate_policy(self.env, lambda obs: self.act(actor_params, obs, deterministic=True),
                               key, self.cfg.eval_episodes)

    def train(self, key: jax.Array, hp: TD3HParams = TD3HParams(), reward_params: Any = None):
        """The whole run as one program: init, then num_chunks chunks. Returns (state, metrics)
        with one metrics entry per chunk. Vmap this over keys (and hparams) for a sweep."""
        ts = self.init(key, hp)
        return jax.lax.scan(lambda t, _: self.chunk(t, hp, reward_params), ts, None,
                            length=self.cfg.num_chunks)


def make_train(cfg: TD3Config, env: Any, reward_fn: RewardFn = identity_reward):
    """PureJaxRL-style entry point: ``train(key, hparams, reward_params=None) -> (state, metrics)``."""
    cfg.validate()
    return TD3(cfg, env, reward_fn).train
