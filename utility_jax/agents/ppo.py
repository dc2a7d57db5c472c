"""Proximal policy optimisation (Schulman et al. 2017) as pure functions, with the SAC core's protocol.

One *iteration* = a rollout of ``unroll_length`` steps from ``num_envs`` parallel envs with the
stochastic policy -> ``reward_fn`` on the rollout rewards -> GAE -> ``update_epochs`` epochs of
clipped-objective updates over ``num_minibatches`` shuffled minibatches. A *chunk* is a
``lax.scan`` of ``iterations_per_chunk`` iterations followed by a deterministic evaluation on the
ground-truth return, exactly as ``SAC.chunk``; ``PPO.train`` is one jittable program, and
``jax.vmap(ppo.train)`` over keys (and hparams) is a seed sweep. ``run_chunks`` (or
``utility_jax.agents.algos.run_agent``) drives ``init``/``chunk`` as a resumable host loop.

Semantics (see ``docs/agents.md``):

* **Policy**: tanh-Gaussian as in Brax's PPO: ``a = tanh(u)``, ``u ~ N(loc, scale)``,
  ``scale = softplus(.) + min_std``. The rollout stores the pre-tanh ``u`` and its log-density;
  the tanh Jacobian cancels in the probability ratio. Evaluation acts with ``tanh(loc)``.
* **GAE with time limits**: ``delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)`` with
  ``s'_t = info["next_obs"]`` the true next observation (before auto-reset), and
  ``A_t = delta_t + gamma lambda (1 - done_t) A_{t+1}``. So a time-limit truncation bootstraps
  from the value of the pre-reset next observation, a termination does not bootstrap, and no
  advantage leaks across an episode boundary. (Brax's PPO zeroes the truncated step instead, which
  on delayed tasks drops the last payout of every episode.) The rollout end bootstraps likewise.
* **Observation normalisation**: running mean/variance of every observation seen (in the state,
  so it is checkpointed and per seed); the policy and value see ``clip((o - mean) / std, +-10)``.
  The statistics are updated with each rollout before its update epochs (as Brax).
* **Rewards are data**: the rollout keeps the ground-truth env reward ``r``; the training reward
  is ``reward_scale * reward_fn(reward_params, obs, action, next_obs, r)`` on the rollout batch,
  with ``action = tanh(u)`` and raw (unnormalised) observations, as in the SAC core.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.common import clip_by_global_norm, evaluate_policy
from utility_jax.agents.sac import RewardFn, identity_reward, injected_adam
from utility_jax.errors import BudgetError

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "swish": nn.swish, "relu": nn.relu, "tanh": nn.tanh, "elu": nn.elu}
"""Hidden-layer activations selectable by name in ``PPOConfig.activation``."""

OBS_CLIP = 10.0
"""Normalised observations are clipped to [-OBS_CLIP, OBS_CLIP]."""
OBS_VAR_EPS = 1e-8
"""Added to the running variance before the square root (constant features stay finite)."""


# ---------------------------------------------------------------------------------------------
# Configuration and hyperparameters
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Static configuration of a PPO run (shapes and sizes; changing one recompiles).

    Defaults follow Brax's PPO (networks, clipping, entropy cost) at the scale of the DESIGN's
    anchor (2048 envs); ``discount`` matches the SAC core."""

    num_envs: int = 2048
    """Parallel environments of each rollout."""
    unroll_length: int = 20
    """Env steps per env per iteration (the rollout length T of GAE)."""
    num_minibatches: int = 32
    """Minibatches per epoch; must divide num_envs * unroll_length."""
    update_epochs: int = 4
    """Passes over each rollout batch (a fresh shuffle each)."""
    iterations_per_chunk: int = 10
    """Rollout+update iterations per jitted chunk (one evaluation, metrics line, checkpoint)."""
    total_env_steps: int = 10_240_000
    """Total env steps of the run; a multiple of iterations_per_chunk * num_envs * unroll_length."""
    eval_episodes: int = 16
    """Episodes (parallel envs) of each deterministic evaluation."""
    policy_hidden: tuple[int, ...] = (32, 32, 32, 32)
    """Hidden layer widths of the policy network (Brax's default)."""
    value_hidden: tuple[int, ...] = (256, 256, 256, 256, 256)
    """Hidden layer widths of the value network (Brax's default)."""
    activation: str = "swish"
    """Hidden activation of both networks: one of ACTIVATIONS."""
    discount: float = 0.99
    """Discount factor gamma."""
    min_std: float = 1e-3
    """Floor of the pre-tanh policy standard deviation (softplus(.) + min_std, as Brax)."""
    normalize_observations: bool = True
    """Normalise observations with running statistics kept in the state."""
    normalize_advantages: bool = True
    """Standardise advantages within each minibatch."""

    @property
    def steps_per_iteration(self) -> int:
        """Env steps collected per iteration."""
        return self.num_envs * self.unroll_length

    @property
    def steps_per_env_chunk(self) -> int:
        """Env steps collected per chunk."""
        return self.iterations_per_chunk * self.steps_per_iteration

    @property
    def minibatch_size(self) -> int:
        """Transitions per gradient step."""
        return self.steps_per_iteration // self.num_minibatches

    @property
    def num_chunks(self) -> int:
        """Number of chunks of the run."""
        return self.total_env_steps // self.steps_per_env_chunk

    def validate(self) -> "PPOConfig":
        """Raise BudgetError, saying what to change, when the budget cannot be run as given."""
        for name in ("num_envs", "unroll_length", "num_minibatches", "update_epochs",
                     "iterations_per_chunk", "eval_episodes", "total_env_steps"):
            if getattr(self, name) < 1:
                raise BudgetError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.activation not in ACTIVATIONS:
            raise BudgetError(f"activation={self.activation!r} is not one of {sorted(ACTIVATIONS)}")
        n = self.steps_per_iteration
        if n % self.num_minibatches:
            divisors = [d for d in range(1, n + 1) if n % d == 0]
            best = min(divisors, key=lambda d: abs(d - self.num_minibatches))
            raise BudgetError(
                f"num_minibatches={self.num_minibatches} must divide num_envs * unroll_length = "
                f"{n}; try num_minibatches={best}")
        if self.total_env_steps % self.steps_per_env_chunk:
            k = max(1, round(self.total_env_steps / self.steps_per_env_chunk))
            raise BudgetError(
                f"total_env_steps={self.total_env_steps} must be a positive multiple of "
                f"iterations_per_chunk * num_envs * unroll_length = {self.steps_per_env_chunk}; "
                f"e.g. total_env_steps={k * self.steps_per_env_chunk}")
        return self


class PPOHParams(NamedTuple):
    """Sweepable scalars of PPO; each may carry a leading seed axis under vmap."""

    learning_rate: Any = 3e-4
    """Adam learning rate (one optimiser over policy and value parameters)."""
    clip_eps: Any = 0.3
    """Clipping range epsilon of the probability ratio (Brax's default 0.3)."""
    gae_lambda: Any = 0.95
    """GAE lambda."""
    entropy_cost: Any = 1e-2
    """Weight of the entropy bonus."""
    value_cost: Any = 0.5
    """Weight of the value loss 0.5 * E[(V - R)^2]."""
    max_grad_norm: Any = 1.0
    """Global gradient-norm clip (inf disables it)."""
    reward_scale: Any = 1.0
    """Multiplies the (reshaped) reward before GAE."""


# ---------------------------------------------------------------------------------------------
# Networks and the running observation normaliser
# ---------------------------------------------------------------------------------------------
class _MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    activation: str = "swish"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class GaussianPolicy(nn.Module):
    """Pre-tanh Gaussian policy: returns (loc, scale) with scale = softplus(.) + min_std."""

    hidden: Sequence[int]
    """Width of each hidden layer."""
    action_size: int
    """Dimension of the action space."""
    activation: str = "swish"
    """Hidden activation (a key of ACTIVATIONS)."""
    min_std: float = 1e-3
    """Floor of the standard deviation."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = _MLP(self.hidden, 2 * self.action_size, self.activation)(obs)
        loc, raw = jnp.split(out, 2, axis=-1)
        return loc, jax.nn.softplus(raw) + self.min_std


class ValueNet(nn.Module):
    """State-value network V(s) (scalar per observation)."""

    hidden: Sequence[int]
    """Width of each hidden layer."""
    activation: str = "swish"
    """Hidden activation (a key of ACTIVATIONS)."""

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return _MLP(self.hidden, 1, self.activation)(obs)[..., 0]


class ObsStats(NamedTuple):
    """Running observation statistics (parallel Welford / Chan et al.)."""

    count: jax.Array
    """float32 number of observations seen."""
    mean: jax.Array
    """[O] running mean."""
    m2: jax.Array
    """[O] running sum of squared deviations from the mean."""


def obs_stats_init(obs_size: int) -> ObsStats:
    """Empty statistics (normalisation is the identity until the first update)."""
    return ObsStats(jnp.zeros((), jnp.float32), jnp.zeros(obs_size, jnp.float32),
                    jnp.zeros(obs_size, jnp.float32))


def obs_stats_update(stats: ObsStats, obs: jax.Array) -> ObsStats:
    """Fold a batch of observations (any leading axes) into the running statistics."""
    x = obs.reshape(-1, obs.shape[-1]).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    b_mean = x.mean(axis=0)
    b_m2 = jnp.sum(jnp.square(x - b_mean), axis=0)
    total = stats.count + n
    delta = b_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.m2 + b_m2 + jnp.square(delta) * (stats.count * n / total)
    return ObsStats(total, mean, m2)


def obs_normalize(stats: ObsStats, obs: jax.Array) -> jax.Array:
    """clip((obs - mean) / sqrt(var + eps), +-OBS_CLIP); the identity while count == 0."""
    seen = stats.count > 0
    var = jnp.where(seen, stats.m2 / jnp.maximum(stats.count, 1.0), 1.0)
    mean = jnp.where(seen, stats.mean, 0.0)
    z = (obs - mean) / jnp.sqrt(var + OBS_VAR_EPS)
    return jnp.where(seen, jnp.clip(z, -OBS_CLIP, OBS_CLIP), obs)


def normal_log_prob(u: jax.Array, loc: jax.Array, scale: jax.Array) -> jax.Array:
    """log N(u | loc, scale^2), summed over the action axis."""
    z = (u - loc) / scale
    return jnp.sum(-0.5 * z**2 - jnp.log(scale) - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def tanh_normal_entropy(loc: jax.Array, scale: jax.Array, key: jax.Array) -> jax.Array:
    """Entropy of tanh(u), u ~ N(loc, scale): the Gaussian entropy plus E[log|d tanh/du|], the
    expectation estimated with one reparameterised sample (as Brax)."""
    gauss = jnp.sum(jnp.log(scale) + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)
    u = loc + scale * jax.random.normal(key, loc.shape, loc.dtype)
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return gauss + jnp.sum(log_det, axis=-1)


# ---------------------------------------------------------------------------------------------
# GAE
# ---------------------------------------------------------------------------------------------
def gae(reward: jax.Array, value: jax.Array, next_value: jax.Array, terminated: jax.Array,
        done: jax.Array, discount: Any, gae_lambda: Any) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over a rollout with time axis 0 (any trailing axes).

    Args:
      reward: [T, ...] training reward r_t of step t.
      value: [T, ...] V(s_t).
      next_value: [T, ...] V(s'_t) of the true next observation (``info["next_obs"]``, before any
        auto-reset); equals V(s_{t+1}) unless the episode ended at t.
      terminated: [T, ...] 1.0 where the task terminated at t (no bootstrap).
      done: [T, ...] 1.0 where the episode ended at t (termination or truncation): the
        advantage recursion is cut there.
    Returns:
      (advantages A_t, value targets A_t + V(s_t)).
    """
    delta = reward + discount * (1.0 - terminated) * next_value - value

    def body(acc, x):
        d, end = x
        acc = d + discount * gae_lambda * (1.0 - end) * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(delta[0]), (delta, done), reverse=True)
    return adv, adv + value


# ---------------------------------------------------------------------------------------------
# State
# ---------------------------------------------------------------------------------------------
class PPOParams(NamedTuple):
    """Learned parameters of PPO."""

    policy: Any
    value: Any


class PPOActor(NamedTuple):
    """What acting needs: the policy parameters and the observation statistics."""

    policy: Any
    obs_stats: ObsStats


class PPOTrainState(NamedTuple):
    """The whole state of a PPO run: enough to continue it bit-identically."""

    params: PPOParams
    opt: Any
    """Adam state (learning rate injected, so it is sweepable) over ``params``."""
    obs_stats: ObsStats
    env_state: Any
    """Batched env state (num_envs), including delay accumulators and auto-reset keys."""
    key: jax.Array
    """PRNG key (raw uint32[2]) of the run."""
    step: jax.Array
    """int32: iterations done."""
    env_steps: jax.Array
    """int32: env steps done."""


class Rollout(NamedTuple):
    """One rollout, leading axes [T, num_envs]."""

    obs: jax.Array
    """Raw observation s_t the action was taken in."""
    u: jax.Array
    """Pre-tanh action sample; the env action is tanh(u)."""
    log_prob: jax.Array
    """log N(u | behaviour policy) (pre-tanh density)."""
    reward: jax.Array
    """Ground-truth env reward paid at t (delayed on delayed tasks)."""
    next_obs: jax.Array
    """True next observation s'_t (before any auto-reset)."""
    terminated: jax.Array
    done: jax.Array
    last_return: jax.Array
    """info["last_return"] after the step (for the train_return metric)."""


class PPOBatch(NamedTuple):
    """Flattened training rows of one iteration."""

    obs: jax.Array
    u: jax.Array
    log_prob: jax.Array
    advantage: jax.Array
    target: jax.Array


# ---------------------------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PPO:
    """Pure PPO functions bound to a config, an env and a reward_fn (see module docstring)."""

    cfg: PPOConfig
    env: Any
    reward_fn: RewardFn = identity_reward
    trace_hook: Callable[[str], None] | None = None
    """Called with a function's name each time it is traced (for no-retracing tests)."""

    # ---- networks ----------------------------------------------------------------------------
    @property
    def policy_net(self) -> GaussianPolicy:
        """The policy module."""
        return GaussianPolicy(self.cfg.policy_hidden, self.env.action_size, self.cfg.activation,
                              self.cfg.min_std)

    @property
    def value_net(self) -> ValueNet:
        """The value module."""
        return ValueNet(self.cfg.value_hidden, self.cfg.activation)

    def _traced(self, name: str) -> None:
        if self.trace_hook is not None:
            self.trace_hook(name)

    def default_hparams(self) -> PPOHParams:
        """The default sweepable hyperparameters."""
        return PPOHParams()

    def normalize(self, stats: ObsStats, obs: jax.Array) -> jax.Array:
        """Observations as the networks see them."""
        return obs_normalize(stats, obs) if self.cfg.normalize_observations else obs

    # ---- acting ------------------------------------------------------------------------------
    def actor_params(self, ts: PPOTrainState) -> PPOActor:
        """What ``evaluate`` and ``policy_fn`` need from a train state."""
        return PPOActor(ts.params.policy, ts.obs_stats)

    def act(self, actor: PPOActor, obs: jax.Array, key: jax.Array | None = None,
            deterministic: bool = False) -> jax.Array:
        """Action in [-1, 1]: tanh(loc) when deterministic, else tanh of a Gaussian sample."""
        loc, scale = self.policy_net.apply(actor.policy, self.normalize(actor.obs_stats, obs))
        if deterministic:
            return jnp.tanh(loc)
        return jnp.tanh(loc + scale * jax.random.normal(key, loc.shape, loc.dtype))

    def policy_fn(self, deterministic: bool = False):
        """``policy_fn(actor, obs[B, O], key) -> action[B, A]`` (the explain stage's PolicyFn),
        with ``actor = actor_params(ts)``."""
        return lambda actor, obs, key: self.act(actor, obs, key, deterministic)

    # ---- init --------------------------------------------------------------------------------
    def init(self, key: jax.Array, hp: PPOHParams = PPOHParams()) -> PPOTrainState:
        """Fresh run: networks, optimiser, empty observation statistics, reset envs."""
        self._traced("init")
        self.cfg.validate()
        k_pol, k_val, k_env, k_run = jax.random.split(key, 4)
        obs = jnp.zeros((1, self.env.observation_size), jnp.float32)
        params = PPOParams(self.policy_net.init(k_pol, obs), self.value_net.init(k_val, obs))
        opt = injected_adam(hp.learning_rate).init(params)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
        return PPOTrainState(params, opt, obs_stats_init(self.env.observation_size), env_state,
                             k_run, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    # ---- one iteration -----------------------------------------------------------------------
    def rollout(self, params: PPOParams, stats: ObsStats, env_state, key: jax.Array):
        """``unroll_length`` vector env steps with the stochastic policy: (env_state, Rollout)."""
        def step(state, k):
            loc, scale = self.policy_net.apply(params.policy, self.normalize(stats, state.obs))
            u = loc + scale * jax.random.normal(k, loc.shape, loc.dtype)
            nxt = jax.vmap(self.env.step)(state, jnp.tanh(u))
            row = Rollout(state.obs, u, normal_log_prob(u, loc, scale), nxt.reward,
                          nxt.info["next_obs"], nxt.info["terminated"], nxt.done,
                          nxt.info["last_return"])
            return nxt, row

        return jax.lax.scan(step, env_state, jax.random.split(key, self.cfg.unroll_length))

    def advantages(self, value_params, stats: ObsStats, ro: Rollout, hp: PPOHParams,
                   reward_params: Any = None) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Training reward, GAE advantages and value targets of a rollout (all [T, num_envs])."""
        T, N = ro.reward.shape
        flat = lambda x: x.reshape((T * N,) + x.shape[2:])
        reward = self.reward_fn(reward_params, flat(ro.obs), flat(jnp.tanh(ro.u)),
                                flat(ro.next_obs), flat(ro.reward))
        reward = hp.reward_scale * reward.reshape(T, N)
        value = self.value_net.apply(value_params, self.normalize(stats, ro.obs))
        next_value = self.value_net.apply(value_params, self.normalize(stats, ro.next_obs))
        adv, target = gae(reward, value, next_value, ro.terminated, ro.done, self.cfg.discount,
                          hp.gae_lambda)
        return reward, adv, target

    def loss(self, params: PPOParams, stats: ObsStats, mb: PPOBatch, key: jax.Array,
             hp: PPOHParams):
        """Clipped surrogate + value_cost * value loss - entropy_cost * entropy; (loss, metrics)."""
        obs = self.normalize(stats, mb.obs)
        loc, scale = self.policy_net.apply(params.policy, obs)
        log_ratio = normal_log_prob(mb.u, loc, scale) - mb.log_prob
        ratio = jnp.exp(log_ratio)
        adv = mb.advantage
        if self.cfg.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = jnp.minimum(ratio * adv,
                                jnp.clip(ratio, 1.0 - hp.clip_eps, 1.0 + hp.clip_eps) * adv)
        policy_loss = -jnp.mean(surrogate)
        value_loss = 0.5 * jnp.mean(jnp.square(self.value_net.apply(params.value, obs) - mb.target))
        entropy = jnp.mean(tanh_normal_entropy(loc, scale, key))
        total = policy_loss + hp.value_cost * value_loss - hp.entropy_cost * entropy
        metrics = {
            "policy_loss": policy_loss,
            "value_loss": value_loss,
            "entropy": entropy,
            "approx_kl": jnp.mean((ratio - 1.0) - log_ratio),
            "clip_frac": jnp.mean((jnp.abs(ratio - 1.0) > hp.clip_eps).astype(jnp.float32)),
        }
        return total, metrics

    def update(self, params: PPOParams, opt, stats: ObsStats, batch: PPOBatch, key: jax.Array,
               hp: PPOHParams):
        """update_epochs epochs over shuffled minibatches of ``batch``: (params, opt, metrics)."""
        M, B = self.cfg.num_minibatches, self.cfg.minibatch_size
        tx = injected_adam(hp.learning_rate)

        def sgd_step(carry, xs):
            params, opt = carry
            mb, k = xs
            (_, m), grads = jax.value_and_grad(self.loss, has_aux=True)(params, stats, mb, k, hp)
            grads, m["grad_norm"] = clip_by_global_norm(grads, hp.max_grad_norm)
            upd, opt = tx.update(grads, opt, params)
            return (optax.apply_updates(params, upd), opt), m

        def epoch(carry, k):
            k_perm, k_ent = jax.random.split(k)
            perm = jax.random.permutation(k_perm, M * B)
            mbs = jax.tree_util.tree_map(lambda x: x[perm].reshape((M, B) + x.shape[1:]), batch)
            return jax.lax.scan(sgd_step, carry, (mbs, jax.random.split(k_ent, M)))

        (params, opt), m = jax.lax.scan(epoch, (params, opt),
                                        jax.random.split(key, self.cfg.update_epochs))
        return params, opt, jax.tree_util.tree_map(jnp.mean, m)

    def iteration(self, ts: PPOTrainState, hp: PPOHParams, reward_params: Any = None):
        """Rollout -> observation statistics -> GAE -> update epochs."""
        key, k_roll, k_upd = jax.random.split(ts.key, 3)
        env_state, ro = self.rollout(ts.params, ts.obs_stats, ts.env_state, k_roll)
        ts, metrics = self.learn(ts, env_state, ro, k_upd, hp, reward_params)
        return ts._replace(key=key), metrics

    def learn(self, ts: PPOTrainState, env_state, ro: Rollout, key: jax.Array, hp: PPOHParams,
              reward_params: Any = None):
        """The update of one iteration after its rollout ``ro`` (observation statistics, GAE of
        ``reward_fn``, update epochs) and the advance of the counters; ``ts.key`` is kept.
        Returns ``(ts, metrics)``."""
        stats = obs_stats_update(ts.obs_stats, ro.obs) if self.cfg.normalize_observations \
            else ts.obs_stats
        reward, adv, target = self.advantages(ts.params.value, stats, ro, hp, reward_params)
        n = self.cfg.steps_per_iteration
        flat = lambda x: x.reshape((n,) + x.shape[2:])
        batch = PPOBatch(flat(ro.obs), flat(ro.u), flat(ro.log_prob), flat(adv), flat(target))
        params, opt, metrics = self.update(ts.params, ts.opt, stats, batch, key, hp)
        metrics["train_reward"] = reward.mean()
        metrics["env_reward"] = ro.reward.mean()
        metrics["train_return"] = ro.last_return[-1].mean()
        metrics["advantage_abs"] = jnp.abs(adv).mean()
        ts = ts._replace(params=params, opt=opt, obs_stats=stats, env_state=env_state,
                         step=ts.step + 1, env_steps=ts.env_steps + n)
        return ts, metrics

    # ---- the SAC-core protocol ---------------------------------------------------------------
    def chunk(self, ts: PPOTrainState, hp: PPOHParams = PPOHParams(), reward_params: Any = None):
        """iterations_per_chunk iterations (lax.scan) then a deterministic evaluation."""
        self._traced("chunk")
        ts, m = jax.lax.scan(lambda t, _: self.iteration(t, hp, reward_params), ts, None,
                             length=self.cfg.iterations_per_chunk)
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        metrics["train_return"] = m["train_return"][-1]
        key, k_eval = jax.random.split(ts.key)
        ts = ts._replace(key=key)
        metrics.update(self.evaluate(self.actor_params(ts), k_eval))
        metrics["env_steps"] = ts.env_steps
        return ts, metrics

    def evaluate(self, actor: PPOActor, key: jax.Array) -> dict:
        """Deterministic policy tanh(loc) on eval_episodes fresh episodes; ground-truth return
        (mean and std over episodes), as ``SAC.evaluate``."""
        return evaluate_policy(self.env, lambda obs: self.act(actor, obs, deterministic=True), key,
                               self.cfg.eval_episodes)

    def train(self, key: jax.Array, hp: PPOHParams = PPOHParams(), reward_params: Any = None):
        """The whole run as one program: init, then num_chunks chunks. Returns (state, metrics)
        with one metrics entry per chunk. Vmap this over keys (and hparams) for a sweep."""
        ts = self.init(key, hp)
        return jax.lax.scan(lambda t, _: self.chunk(t, hp, reward_params), ts, None,
                            length=self.cfg.num_chunks)


def make_train(cfg: PPOConfig, env: Any, reward_fn: RewardFn = identity_reward):
    """PureJaxRL-style entry point: ``train(key, hparams, reward_params=None) -> (state, metrics)``."""
    cfg.validate()
    return PPO(cfg, env, reward_fn).train
