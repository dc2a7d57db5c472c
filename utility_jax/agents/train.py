"""SAC training as pure functions: ``make_train(cfg, env, reward_fn) -> train(key, hparams)``.

One *train step* = one vector env step from ``num_envs`` envs -> insert into the ring buffer ->
``grad_updates_per_step`` SAC updates (a ``lax.scan``). A *chunk* is a ``lax.scan`` of
``steps_per_chunk`` train steps followed by a deterministic evaluation on the ground-truth return.
The whole of ``train`` is one jittable program, and ``jax.vmap(train)`` over keys (and hparams) is
a seed sweep in one compiled program. The CLI drives the same ``init``/``chunk`` functions as a
host loop so that it can checkpoint, log and show progress between chunks.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from utility_jax.agents.common import evaluate_policy
from utility_jax.agents.replay import (
    ReplayBuffer,
    Transition,
    buffer_init,
    buffer_insert,
    buffer_sample,
)
from utility_jax.agents.sac import (
    RewardFn,
    SACHParams,
    SACNets,
    SACOptState,
    SACParams,
    identity_reward,
    make_nets,
    policy_mode,
    policy_sample,
    sac_init,
    sac_update,
)
from utility_jax.errors import BudgetError


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static configuration of a SAC run (shapes and sizes; changing one recompiles)."""

    num_envs: int = 256
    """Parallel environments stepped per train step."""
    batch_size: int = 256
    """Transitions per gradient update."""
    grad_updates_per_step: int = 8
    """Gradient updates (G) per vector env step."""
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
    """Polyak factor of the target critic."""
    target_entropy: float | None = None
    """Target entropy of the automatic temperature; None means -0.5 * action_size."""

    @property
    def steps_per_env_chunk(self) -> int:
        """Env steps collected per chunk."""
        return self.steps_per_chunk * self.num_envs

    @property
    def num_chunks(self) -> int:
        """Number of chunks after the random warm-up."""
        return (self.total_env_steps - self.learning_starts) // self.steps_per_env_chunk

    def validate(self) -> "SACConfig":
        """Raise BudgetError, saying what to change, when the budget cannot be run as given."""
        validate_replay_budget(self)
        return self


def validate_replay_budget(cfg, extra_positive: tuple[str, ...] = ()) -> None:
    """Budget checks shared by the off-policy learners (SAC, TD3): raise BudgetError with a
    suggested value when sizes are < 1, learning_starts is not a multiple of num_envs, the
    post-warm-up steps are not a multiple of steps_per_chunk * num_envs, or the buffer is too
    small. `extra_positive` names more fields that must be >= 1."""
    for name in ("num_envs", "batch_size", "grad_updates_per_step", "steps_per_chunk",
                 "eval_episodes", "total_env_steps") + tuple(extra_positive):
        if getattr(cfg, name) < 1:
            raise BudgetError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.learning_starts < cfg.num_envs or cfg.learning_starts % cfg.num_envs:
        raise BudgetError(
            f"learning_starts={cfg.learning_starts} must be a positive multiple of "
            f"num_envs={cfg.num_envs}; try "
            f"{max(1, round(cfg.learning_starts / cfg.num_envs)) * cfg.num_envs}")
    rest = cfg.total_env_steps - cfg.learning_starts
    if rest <= 0 or rest % cfg.steps_per_env_chunk:
        n = max(1, round(rest / cfg.steps_per_env_chunk))
        raise BudgetError(
            f"total_env_steps - learning_starts = {rest} must be a positive multiple of "
            f"steps_per_chunk * num_envs = {cfg.steps_per_env_chunk}; e.g. "
            f"total_env_steps={cfg.learning_starts + n * cfg.steps_per_env_chunk}")
    if cfg.buffer_size < max(cfg.learning_starts, cfg.num_envs, cfg.batch_size):
        raise BudgetError(
            f"buffer_size={cfg.buffer_size} must hold at least learning_starts, num_envs and "
            f"batch_size ({max(cfg.learning_starts, cfg.num_envs, cfg.batch_size)})")


class TrainState(NamedTuple):
    """The whole state of a SAC run: enough to continue it bit-identically."""

    params: SACParams
    opt: SACOptState
    buffer: ReplayBuffer
    env_state: Any
    """Batched env state (num_envs), including delay accumulators and auto-reset keys."""
    key: jax.Array
    """PRNG key (raw uint32[2]) of the run."""
    step: jax.Array
    """int32: train steps done after warm-up."""
    env_steps: jax.Array
    """int32: env steps done, warm-up included."""


def _transition(env_state, action, next_state) -> Transition:
    return Transition(
        obs=env_state.obs,
        action=action,
        reward=next_state.reward,
        next_obs=next_state.info["next_obs"],
        discount=1.0 - next_state.info["terminated"],
    )


@dataclasses.dataclass(frozen=True)
class SAC:
    """Pure SAC functions bound to a config, an env and a reward_fn (see module docstring)."""

    cfg: SACConfig
    env: Any
    reward_fn: RewardFn = identity_reward
    trace_hook: Callable[[str], None] | None = None
    """Called with a function's name each time it is traced (used by the no-retracing test)."""

    @property
    def nets(self) -> SACNets:
        """The SAC modules."""
        return make_nets(self.env.observation_size, self.env.action_size, self.cfg.hidden,
                         self.cfg.discount, self.cfg.tau, self.cfg.target_entropy)

    def _traced(self, name: str) -> None:
        if self.trace_hook is not None:
            self.trace_hook(name)

    def _buffer_capacity(self) -> int:
        return (self.cfg.buffer_size // self.cfg.num_envs) * self.cfg.num_envs

    # ---- env interaction -------------------------------------------------------------------
    def _env_step(self, env_state, action):
        return jax.vmap(self.env.step)(env_state, action)

    def _random_step(self, carry, key):
        env_state, buffer = carry
        action = jax.random.uniform(key, (self.cfg.num_envs, self.env.action_size), minval=-1.0,
                                    maxval=1.0)
        next_state = self._env_step(env_state, action)
        buffer = buffer_insert(buffer, _transition(env_state, action, next_state))
        return (next_state, buffer), None

    def init(self, key: jax.Array, hp: SACHParams = SACHParams()) -> TrainState:
        """Fresh run: networks, empty buffer, reset envs, then the random warm-up collection."""
        self._traced("init")
        self.cfg.validate()
        k_net, k_env, k_warm, k_run = jax.random.split(key, 4)
        params, opt = sac_init(self.nets, k_net, self.env.observation_size, hp)
        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, self.cfg.num_envs))
        obs0 = env_state.obs[0]
        example = Transition(obs0, jnp.zeros(self.env.action_size), jnp.zeros(()), obs0,
                             jnp.zeros(()))
        buffer = buffer_init(self._buffer_capacity(), example)
        n_warm = self.cfg.learning_starts // self.cfg.num_envs
        (env_state, buffer), _ = jax.lax.scan(self._random_step, (env_state, buffer),
                                              jax.random.split(k_warm, n_warm))
        return TrainState(params, opt, buffer, env_state, k_run, jnp.zeros((), jnp.int32),
                          jnp.asarray(self.cfg.learning_starts, jnp.int32))

    def train_step(self, ts: TrainState, hp: SACHParams, reward_params: Any = None):
        """One vector env step with the stochastic policy, buffer insert, G SAC updates."""
        key, k_act, k_upd = jax.random.split(ts.key, 3)
        nets = self.nets
        action, _ = policy_sample(nets, ts.params.actor, ts.env_state.obs, k_act)
        next_state = self._env_step(ts.env_state, action)
        buffer = buffer_insert(ts.buffer, _transition(ts.env_state, action, next_state))

        def update(carry, k):
            params, opt = carry
            k_s, k_u = jax.random.split(k)
            batch = buffer_sample(buffer, k_s, self.cfg.batch_size)
            params, opt, m = sac_update(nets, params, opt, batch, k_u, hp, self.reward_fn,
                                        reward_params)
            return (params, opt), m

        (params, opt), m = jax.lax.scan(update, (ts.params, ts.opt),
                                        jax.random.split(k_upd, self.cfg.grad_updates_per_step))
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        metrics["train_return"] = jnp.mean(next_state.info["last_return"])
        metrics["env_reward"] = jnp.mean(next_state.reward)
        ts = TrainState(params, opt, buffer, next_state, key, ts.step + 1,
                        ts.env_steps + self.cfg.num_envs)
        return ts, metrics

    def train_steps(self, ts: TrainState, hp: SACHParams = SACHParams(),
                    reward_params: Any = None):
        """steps_per_chunk train steps (lax.scan), no evaluation: one env-step site to compile.

        Returns (state, metrics averaged over the steps; ``train_return`` is the last step's)."""
        ts, m = jax.lax.scan(lambda t, _: self.train_step(t, hp, reward_params), ts, None,
                             length=self.cfg.steps_per_chunk)
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        metrics["train_return"] = m["train_return"][-1]
        return ts, metrics

    def chunk(self, ts: TrainState, hp: SACHParams = SACHParams(), reward_params: Any = None):
        """steps_per_chunk train steps (lax.scan) then a deterministic evaluation."""
        self._traced("chunk")
        ts, metrics = self.train_steps(ts, hp, reward_params)
        key, k_eval = jax.random.split(ts.key)
        ts = ts._replace(key=key)
        metrics.update(self.evaluate(ts.params.actor, k_eval))
        metrics["env_steps"] = ts.env_steps
        return ts, metrics

    def evaluate(self, actor_params, key: jax.Array) -> dict:
        """Deterministic policy (tanh of the mean) on eval_episodes fresh episodes; ground truth.

        Returns the mean and std of the undiscounted ground-truth return of the first episode of
        each eval env (the delayed return equals the dense return, so either can be summed) and
        their mean length (``utility_jax.agents.common.evaluate_policy``).
        """
        return evaluate_policy(self.env, lambda obs: policy_mode(self.nets, actor_params, obs),
                               key, self.cfg.eval_episodes)

    def train(self, key: jax.Array, hp: SACHParams = SACHParams(), reward_params: Any = None):
        """The whole run as one program: init, then num_chunks chunks. Returns (state, metrics).

        ``metrics`` stacks one entry per chunk. Vmap this over keys (and hparams) for a sweep.
        """
        ts = self.init(key, hp)
        return jax.lax.scan(lambda t, _: self.chunk(t, hp, reward_params), ts, None,
                            length=self.cfg.num_chunks)


def make_train(cfg: SACConfig, env: Any, reward_fn: RewardFn = identity_reward):
    """PureJaxRL-style entry point: ``train(key, hparams, reward_params=None) -> (state, metrics)``."""
    cfg.validate()
    return SAC(cfg, env, reward_fn).train


def sweep_hparams(hp: Any, n: int) -> Any:
    """Broadcast every field of hp (SACHParams, or any pytree of scalar hyperparameters such as
    ImproveHParams) to a leading seed axis of size n (for vmapped sweeps)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,)), hp)
