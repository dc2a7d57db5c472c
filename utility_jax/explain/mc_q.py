"""Monte-Carlo Q of the imitation policy, Q^{pi_hat}_r, and its regression network Q_omega.

Appendix B.2 of the paper: roll out pi_hat to get many (s, a) samples; from each, restart the env,
take a, follow pi_hat to the episode end (M rollouts), and average the discounted ground-truth return;
then regress a network Q_omega on those targets.

* :func:`mc_returns` is the estimator: N restored env states x M rollouts = N * M envs stepped
  side by side (one vmapped loop of up to ``horizon`` steps that stops once every rollout has
  ended where ``horizon`` > 200, ``utility_jax.envs.rollout``; optionally in sequential slices of
  ``rollout_batch`` envs via ``lax.map`` to bound memory, still one program). Each rollout
  restores its state with its own auto-reset key and draws its own policy noise from its own key,
  so the result is a deterministic function of the key and does not depend on the slicing. The
  reward summed is the env's ground-truth *delayed* reward (the restored delay accumulator
  included), or the dense one with ``reward="dense"``. A rollout stops at its first episode end
  (termination or time limit): the terminal state is absorbing with zero reward (paper section 3).
* :func:`build_regression_set` picks the (s, a) samples: states drawn from fresh pi_hat rollouts
  and from the demonstrations (both stored as env-state snapshots), each with several actions
  (its own action, pi_hat samples, uniform samples), so Q_omega is also trained on the actions the
  misleading level compares (section "Low-level explanation" of DESIGN.md).
* :func:`fit_q` regresses Q_omega (MLP on normalised (obs, action, state features)) on the
  Monte-Carlo means, holding out a fraction of the *states* (with all their actions) to report R^2 on
  unseen states, next to the noise ceiling of R^2 implied by the finite M.

**State features.** The observation is not the Markov state of the delayed finite-horizon task: Q
also depends on the time step and on the reward accumulated since the last payout (which the next
payout includes). Both are in every env-state snapshot, so Q_omega gets them by default
(:func:`q_features`: t / T, the delay accumulator and the delay counter / delay). This makes Q_omega a
function of the full state; the misleading level compares actions at one and the same state, where
these features are fixed.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.networks import MLP
from utility_jax.envs.rollout import stops_early, until_all_done
from utility_jax.envs.snapshot import restore
from utility_jax.explain.demos import Demos, PolicyFn, collect_demos


@dataclasses.dataclass(frozen=True)
class MCQConfig:
    """Static configuration of the Monte-Carlo Q estimate and its regression."""

    num_states: int = 512
    """States of the regression set (from pi_hat rollouts and from D)."""
    demo_state_fraction: float = 0.75
    """Fraction of those states drawn from D's snapshots; the rest from pi_hat rollouts."""
    policy_actions: int = 3
    """Extra pi_hat action samples per state (besides the state's own action)."""
    uniform_actions: int = 12
    """Uniform action samples in [-1, 1]^A per state."""
    num_rollouts: int = 4
    """M: Monte-Carlo rollouts per (s, a)."""
    rollout_episodes: int = 16
    """Fresh stochastic pi_hat episodes from which the non-demo states are drawn."""
    rollout_batch: int = 0
    """Envs stepped at once in the Monte-Carlo program (0: all N * M together)."""
    reward: str = "delayed"
    """Reward summed by the rollouts: ``"delayed"`` (ground truth the agent gets) or ``"dense"``."""
    discount: float = 0.99
    """gamma of the Monte-Carlo returns."""
    time_feature: bool = True
    """Give Q_omega the time feature t / T."""
    delay_features: bool = True
    """Give Q_omega the delay accumulator and the delay counter / delay of the state."""
    q_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of Q_omega."""
    q_steps: int = 2000
    """Adam steps of the regression."""
    q_batch: int = 256
    """Minibatch size of the regression."""
    heldout_fraction: float = 0.2
    """Fraction of the states (with all their actions) held out to measure R^2."""
    validation_fraction: float = 0.15
    """Fraction of the states (taken from the training states, never from the held-out ones)
    whose loss picks the early-stopping point; 0 turns early stopping off."""
    eval_every: int = 50
    """Adam steps between two validation losses (early stopping keeps the best of them)."""
    q_ensemble: int = 5
    """Members of Q_omega, fitted from independent initialisations and minibatch orders; Q_omega
    is their mean (1: one network, as before session 8)."""

    @property
    def actions_per_state(self) -> int:
        """Actions per state: own + policy samples + uniform samples."""
        return 1 + self.policy_actions + self.uniform_actions

    @property
    def num_pairs(self) -> int:
        """N = num_states * actions_per_state (s, a) samples."""
        return self.num_states * self.actions_per_state

    def validate(self) -> "MCQConfig":
        """Raise ValueError for an impossible configuration."""
        if self.reward not in ("delayed", "dense"):
            raise ValueError(f"reward must be 'delayed' or 'dense', got {self.reward!r}")
        if not 0.0 <= self.demo_state_fraction <= 1.0:
            raise ValueError("demo_state_fraction must be in [0, 1]")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError("heldout_fraction must be in (0, 1)")
        if not 0.0 <= self.validation_fraction < 1.0 - self.heldout_fraction:
            raise ValueError("validation_fraction must be in [0, 1 - heldout_fraction)")
        if self.validation_fraction > 0 and not 1 <= self.eval_every <= self.q_steps:
            raise ValueError(f"eval_every must be in [1, q_steps={self.q_steps}], "
                             f"got {self.eval_every}")
        for name in ("num_states", "num_rollouts", "q_steps", "q_batch", "rollout_episodes",
                     "q_ensemble"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_states < 2:
            raise ValueError("num_states must be >= 2 (one held-out state at least)")
        return self


class MCQHParams(NamedTuple):
    """Sweepable scalars of the Q regression."""

    q_lr: Any = 1e-3
    """Adam learning rate of Q_omega."""
    q_weight_decay: Any = 1e-5
    """Decoupled weight decay of Q_omega (optax.adamw)."""


class QParams(NamedTuple):
    """Q_omega: network parameters plus the input/target normalisation fitted on the data."""

    net: Any
    x_mean: jax.Array
    x_std: jax.Array
    y_mean: jax.Array
    y_std: jax.Array


class RegressionSet(NamedTuple):
    """The (s, a) samples with their Monte-Carlo returns ([N] leading axes)."""

    obs: jax.Array
    """[N, O]"""
    action: jax.Array
    """[N, A]"""
    feat: jax.Array
    """[N, E] state features of the state (:func:`q_features`)."""
    returns: jax.Array
    """[N, M] discounted returns of the M rollouts."""
    weight: jax.Array
    """[N] 1.0 for usable samples (a valid state), else 0.0."""
    state_id: jax.Array
    """[N] int32 index of the state (0..num_states-1) the sample starts from."""
    heldout: jax.Array
    """[N] 1.0 for samples of held-out states."""
    from_demo: jax.Array
    """[N] 1.0 where the state is a demonstrated one."""

    @property
    def target(self) -> jax.Array:
        """[N] Monte-Carlo estimate of Q^{pi_hat}_r(s, a): the mean over the M rollouts."""
        return self.returns.mean(axis=1)


# ---------------------------------------------------------------------------------------------
def q_features(env, states, cfg: "MCQConfig") -> jax.Array:
    """State features [..., E] of Q_omega from env states (single, batched or [m, T] snapshots):
    t / T (``time_feature``), then the delay accumulator and delay counter / delay
    (``delay_features``); E may be 0."""
    info = states.info
    lead = info["steps"].shape
    parts = []
    if cfg.time_feature:
        parts.append(info["steps"].astype(jnp.float32) / env.episode_length)
    if cfg.delay_features:
        parts.append(info["delay_acc"].astype(jnp.float32))
        parts.append(info["delay_count"].astype(jnp.float32) / max(int(env.delay), 1))
    if not parts:
        return jnp.zeros(lead + (0,), jnp.float32)
    return jnp.stack(parts, axis=-1)


def mc_returns(env, policy_fn: PolicyFn, policy_params, states, actions: jax.Array, key: jax.Array,
               num_rollouts: int, discount: float = 0.99, reward: str = "delayed",
               horizon: int | None = None, rollout_batch: int = 0,
               rekey: Callable[[Any, jax.Array], Any] | None = None) -> jax.Array:
    """Discounted returns [N, M] of: restore state i, take actions[i], then follow the policy.

    Args:
      env: the env of the states (``make_env``).
      policy_fn: ``policy_fn(params, obs[B, O], key) -> action[B, A]`` followed after the first step.
      policy_params: its parameters (traced: no recompilation when they change).
      states: batched env-state snapshots [N] (``utility_jax.envs.snapshot``).
      actions: [N, A] first actions.
      key: PRNG key; rollout (i, j) uses its own key split from it (auto-reset key + policy noise).
      num_rollouts: M.
      discount: gamma.
      reward: ``"delayed"`` (the env's paid reward) or ``"dense"`` (``info["dense_reward"]``).
      horizon: steps simulated (default ``env.episode_length``, enough from any state); rollouts stop
        contributing at their first episode end.
      rollout_batch: envs stepped at once (0: all N * M); the rest is done sequentially (lax.map).
      rekey: optional ``rekey(state, key) -> state`` applied to each restored single state, for
        tasks whose transition noise lives in the task's own state (e.g. a key in
        ``pipeline_state``): without it all M rollouts of a pair would share that noise. Not needed
        for deterministic physics (all Brax/MJX tasks) or the probes.
    """
    if reward not in ("delayed", "dense"):
        raise ValueError(f"reward must be 'delayed' or 'dense', got {reward!r}")
    horizon = int(env.episode_length if horizon is None else horizon)
    n = actions.shape[0]
    m = int(num_rollouts)
    w = n * m
    rep = lambda x: jnp.repeat(x, m, axis=0)
    flat_states = jax.tree_util.tree_map(rep, states)
    flat_actions = rep(actions)
    keys = jax.random.split(key, w)

    def run(st, a0, ks):
        k_reset = jax.vmap(lambda k: jax.random.fold_in(k, 0))(ks)
        k_pol = jax.vmap(lambda k: jax.random.fold_in(k, 1))(ks)
        st = restore(st, k_reset)
        if rekey is not None:
            st = jax.vmap(rekey)(st, jax.vmap(lambda k: jax.random.fold_in(k, 2))(ks))

        def act_one(o, k):
            return policy_fn(policy_params, o[None], k)[0]

        def body(carry, t):
            s, alive, ret, disc = carry
            kt = jax.vmap(lambda k: jax.random.fold_in(k, t))(k_pol)
            pa = jax.vmap(act_one)(s.obs, kt)
            a = jnp.where(t == 0, a0, pa)
            nxt = jax.vmap(env.step)(s, a)
            r = nxt.reward if reward == "delayed" else nxt.info["dense_reward"]
            ret = ret + alive * disc * r
            alive = alive * (1.0 - nxt.done)
            return nxt, alive, ret, disc * discount

        b = a0.shape[0]
        init = (st, jnp.ones((b,), jnp.float32), jnp.zeros((b,), jnp.float32),
                jnp.ones((), jnp.float32))
        # Stops once every rollout has ended (utility_jax.envs.rollout: horizon > 200, on tasks
        # whose episodes can end early).
        (_, _, ret, _), _ = until_all_done(body, init, horizon, lambda c: c[1],
                                           stops_early(env, horizon))
        return ret

    if rollout_batch <= 0 or rollout_batch >= w:
        ret = run(flat_states, flat_actions, keys)
    else:
        nb = -(-w // rollout_batch)
        pad = nb * rollout_batch - w

        def split(x):
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x
            return x.reshape((nb, rollout_batch) + x.shape[1:])

        ret = jax.lax.map(lambda args: run(*args),
                          (jax.tree_util.tree_map(split, flat_states), split(flat_actions),
                           split(keys)))
        ret = ret.reshape(-1)[:w]
    return ret.reshape(n, m)


def _choose(key, weight: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """k indices drawn without replacement among entries with weight > 0 (Gumbel top-k); returns
    (indices, ok) where ok is 0 for picks beyond the number of valid entries."""
    g = jax.random.gumbel(key, weight.shape)
    score = jnp.where(weight > 0, g, -jnp.inf)
    vals, idx = jax.lax.top_k(score, k)
    return idx, jnp.isfinite(vals).astype(jnp.float32)


def build_regression_set(env, policy_fn: PolicyFn, policy_params, demos: Demos, key: jax.Array,
                         cfg: MCQConfig, rekey=None, pol: Demos | None = None) -> RegressionSet:
    """Draw the states and actions of the regression set and estimate their Monte-Carlo returns.

    States: ``round(num_states * demo_state_fraction)`` valid demonstrated states, the rest valid
    states of ``rollout_episodes`` fresh stochastic pi_hat episodes, all without replacement,
    then shuffled (the last ``heldout_fraction`` of them are held out). Actions per state: its own
    action (the agent's for a demonstrated state, pi_hat's for a rollout state), ``policy_actions``
    pi_hat samples and ``uniform_actions`` uniform samples. ``rekey``: see :func:`mc_returns`.
    ``pol``: those pi_hat episodes, already collected with snapshots (the explanation stage
    collects them in its one pi_hat rollout program); if None they are rolled out here.
    """
    cfg.validate()
    if demos.states is None:
        raise ValueError("demos were collected with keep_states=False: no snapshots to restart from")
    k_roll, k_d, k_p, k_perm, k_pa, k_ua, k_mc = jax.random.split(key, 7)
    T = demos.length
    n_demo = int(round(cfg.num_states * cfg.demo_state_fraction))
    n_pol = cfg.num_states - n_demo

    def flat(tree, lead):
        return jax.tree_util.tree_map(lambda x: x.reshape((lead,) + x.shape[2:]), tree)

    pieces = []
    if n_demo > 0:
        nd = demos.num_trajectories * T
        if n_demo > nd:
            raise ValueError(f"{n_demo} demonstrated states asked for, D has only {nd} steps: "
                             "lower num_states or demo_state_fraction")
        idx, ok = _choose(k_d, demos.valid.reshape(nd), n_demo)
        pieces.append((flat(demos.states, nd), flat(demos.obs, nd), flat(demos.action, nd),
                       flat(demos.step, nd), idx, ok, jnp.ones((n_demo,))))
    if n_pol > 0:
        if pol is None:
            pol = collect_demos(env, lambda o, k: policy_fn(policy_params, o, k), k_roll,
                                cfg.rollout_episodes, T, keep_states=True)
        elif pol.states is None or pol.length != T:
            raise ValueError("pol must hold snapshots (keep_states=True) of episodes of D's "
                             "length")
        npol = pol.num_trajectories * T
        if n_pol > npol:
            raise ValueError(f"{n_pol} pi_hat states asked for, {pol.num_trajectories} episodes "
                             f"have only {npol} steps: raise rollout_episodes")
        idx, ok = _choose(k_p, pol.valid.reshape(npol), n_pol)
        pieces.append((flat(pol.states, npol), flat(pol.obs, npol), flat(pol.action, npol),
                       flat(pol.step, npol), idx, ok, jnp.zeros((n_pol,))))

    take = lambda tree, idx: jax.tree_util.tree_map(lambda x: x[idx], tree)
    cat = lambda *xs: jax.tree_util.tree_map(lambda *ys: jnp.concatenate(ys, axis=0), *xs)
    states = cat(*[take(p[0], p[4]) for p in pieces])
    obs = jnp.concatenate([p[1][p[4]] for p in pieces])
    own = jnp.concatenate([p[2][p[4]] for p in pieces])
    step = jnp.concatenate([p[3][p[4]] for p in pieces])
    ok = jnp.concatenate([p[5] for p in pieces])
    from_demo = jnp.concatenate([p[6] for p in pieces])
    perm = jax.random.permutation(k_perm, cfg.num_states)
    states, obs, own, step, ok, from_demo = take((states, obs, own, step, ok, from_demo), perm)
    feat = q_features(env, states, cfg)

    S, A = cfg.num_states, own.shape[-1]
    pa = policy_fn(policy_params, jnp.repeat(obs, cfg.policy_actions, axis=0), k_pa)
    pa = pa.reshape(S, cfg.policy_actions, A)
    ua = jax.random.uniform(k_ua, (S, cfg.uniform_actions, A), minval=-1.0, maxval=1.0)
    acts = jnp.concatenate([own[:, None], pa, ua], axis=1)  # [S, P, A]
    P = cfg.actions_per_state
    pair_states = jax.tree_util.tree_map(lambda x: jnp.repeat(x, P, axis=0), states)
    acts = jnp.clip(acts.reshape(S * P, A), -1.0, 1.0)
    ret = mc_returns(env, policy_fn, policy_params, pair_states, acts, k_mc, cfg.num_rollouts,
                     cfg.discount, cfg.reward, T, cfg.rollout_batch, rekey)
    state_id = jnp.repeat(jnp.arange(S, dtype=jnp.int32), P)
    n_held = max(1, int(round(S * cfg.heldout_fraction)))
    heldout = (state_id >= S - n_held).astype(jnp.float32)
    return RegressionSet(
        obs=jnp.repeat(obs, P, axis=0), action=acts,
        feat=jnp.repeat(feat, P, axis=0), returns=ret,
        weight=jnp.repeat(ok, P), state_id=state_id, heldout=heldout,
        from_demo=jnp.repeat(from_demo, P))


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class QNet:
    """Q_omega(s, a, f): an MLP on the normalised (obs, action, state features f), de-normalised
    scalar output."""

    hidden: tuple[int, ...]
    """Hidden layer widths."""
    ensemble: int = 1
    """Members; with more than 1 every QParams leaf has a leading member axis and Q_omega is the
    members' mean."""

    @property
    def module(self) -> MLP:
        """The flax MLP."""
        return MLP(tuple(self.hidden), 1)

    @staticmethod
    def features(obs, action, feat):
        """The raw input vector (obs, action, feat)."""
        return jnp.concatenate([obs, action, feat], axis=-1)

    def apply_member(self, q: QParams, obs, action, feat) -> jax.Array:
        """One member's Q for batched inputs (any common leading shape)."""
        x = (self.features(obs, action, feat) - q.x_mean) / q.x_std
        return self.module.apply(q.net, x)[..., 0] * q.y_std + q.y_mean

    def apply(self, q: QParams, obs, action, feat) -> jax.Array:
        """Q_omega for batched inputs (any common leading shape): the members' mean."""
        if self.ensemble == 1:
            return self.apply_member(q, obs, action, feat)
        return jnp.mean(jax.vmap(lambda m: self.apply_member(m, obs, action, feat))(q), axis=0)


def q_net_of(cfg: "MCQConfig") -> QNet:
    """The Q_omega network of a configuration."""
    return QNet(tuple(cfg.q_hidden), cfg.q_ensemble)


def _wmoments(x, w):
    w = w / jnp.maximum(w.sum(), 1e-12)
    mean = jnp.tensordot(w, x, axes=1)
    var = jnp.tensordot(w, jnp.square(x - mean), axes=1)
    return mean, jnp.sqrt(var)


def r_squared(pred: jax.Array, target: jax.Array, weight: jax.Array) -> jax.Array:
    """Weighted coefficient of determination 1 - SSE / SST."""
    mu = jnp.sum(weight * target) / jnp.maximum(weight.sum(), 1e-12)
    sse = jnp.sum(weight * jnp.square(pred - target))
    sst = jnp.sum(weight * jnp.square(target - mu))
    return 1.0 - sse / jnp.maximum(sst, 1e-12)


def fit_q(data: RegressionSet, key: jax.Array, cfg: MCQConfig, hp: MCQHParams = MCQHParams()):
    """Regress Q_omega on the Monte-Carlo means of the training states (appendix B.2).

    With ``cfg.validation_fraction > 0`` (the default) a block of the training states is set
    aside for validation and the parameters with the lowest validation loss, checked every
    ``cfg.eval_every`` Adam steps, are returned (early stopping: with M noisy rollouts per (s, a)
    the full ``q_steps`` overfit the noise, and the misleading level's max over candidate actions
    then picks up that error; docs/explain.md section 3). The held-out states stay untouched.
    With ``cfg.q_ensemble > 1`` that many members are fitted (vmapped, keys split from ``key``)
    and the returned QParams carry a leading member axis; the metrics are those of their mean.

    Returns (QParams, metrics) with ``q_r2_heldout`` / ``q_r2_train`` (R^2 against the
    Monte-Carlo means; train = the states fitted), ``q_best_step`` (the Adam step kept),
    ``q_r2_ceiling_heldout`` (the R^2 a perfect Q would get against targets carrying the
    Monte-Carlo noise var/M, i.e. 1 - noise / total variance), the regression loss and the
    target scale.
    """
    net = q_net_of(cfg)
    if cfg.q_ensemble == 1:
        q, best_step, losses = _fit_member(data, key, cfg, hp)
    else:
        q, best_step, losses = jax.vmap(lambda k: _fit_member(data, k, cfg, hp))(
            jax.random.split(key, cfg.q_ensemble))
        best_step, losses = jnp.mean(best_step), jnp.mean(losses, axis=0)
    pred = net.apply(q, data.obs, data.action, data.feat)
    y = data.target
    w_train = data.weight * (1.0 - data.heldout)
    w_held = data.weight * data.heldout
    w_fit = w_train * (1.0 - _validation_mask(data, cfg))
    m = data.returns.shape[1]
    noise = jnp.var(data.returns, axis=1, ddof=1) / m if m > 1 else jnp.zeros_like(y)
    mu_h = jnp.sum(w_held * y) / jnp.maximum(w_held.sum(), 1e-12)
    sst_h = jnp.sum(w_held * jnp.square(y - mu_h))
    y_mean, y_std = _wmoments(y, w_fit)
    metrics = dict(
        q_r2_heldout=r_squared(pred, y, w_held),
        q_r2_train=r_squared(pred, y, w_fit),
        q_best_step=best_step,
        q_r2_ceiling_heldout=1.0 - jnp.sum(w_held * noise) / jnp.maximum(sst_h, 1e-12),
        q_loss_final=jnp.mean(losses[-max(1, cfg.q_steps // 20):]),
        q_target_mean=y_mean,
        q_target_std=y_std,
        q_mc_noise_std=jnp.sqrt(jnp.sum(data.weight * noise) / jnp.maximum(data.weight.sum(), 1)),
    )
    return q, metrics


def _validation_mask(data: RegressionSet, cfg: MCQConfig) -> jax.Array:
    """[N] 1.0 on the validation states: the block of state ids just below the held-out ones
    (ids are shuffled), ``validation_fraction`` of the states; all 0 without early stopping."""
    if cfg.validation_fraction <= 0:
        return jnp.zeros_like(data.heldout)
    n_val = max(1, int(round(cfg.num_states * cfg.validation_fraction)))
    first_held = jnp.min(jnp.where(data.heldout > 0, data.state_id, cfg.num_states))
    return ((data.state_id >= first_held - n_val) & (data.state_id < first_held)).astype(
        jnp.float32)


def _fit_member(data: RegressionSet, key: jax.Array, cfg: MCQConfig, hp: MCQHParams):
    """One member of Q_omega: (QParams, the Adam step kept, the training losses)."""
    net = QNet(tuple(cfg.q_hidden))
    y = data.target
    w_train = data.weight * (1.0 - data.heldout)
    early = cfg.validation_fraction > 0
    is_val = _validation_mask(data, cfg)
    w_val, w_fit = w_train * is_val, w_train * (1.0 - is_val)
    x = net.features(data.obs, data.action, data.feat)
    x_mean, x_std = _wmoments(x, w_fit)
    x_std = jnp.maximum(x_std, 1e-6 + 1e-3 * jnp.mean(x_std))
    y_mean, y_std = _wmoments(y, w_fit)
    y_std = jnp.maximum(y_std, 1e-6 + 1e-3 * jnp.abs(y_mean))
    k_init, k_train = jax.random.split(key)
    params = net.module.init(k_init, x[:1])
    q0 = QParams(params, x_mean, x_std, y_mean, y_std)
    opt = optax.adamw(hp.q_lr, weight_decay=hp.q_weight_decay)
    p = w_fit / jnp.maximum(w_fit.sum(), 1.0)

    def loss(net_params, idx):
        pred = net.apply(q0._replace(net=net_params), data.obs[idx], data.action[idx],
                         data.feat[idx])
        return jnp.mean(jnp.square((pred - y[idx]) / y_std))

    def body(carry, k):
        net_params, s = carry
        idx = jax.random.choice(k, y.shape[0], (cfg.q_batch,), p=p)
        l, g = jax.value_and_grad(loss)(net_params, idx)
        upd, s = opt.update(g, s, net_params)
        return (optax.apply_updates(net_params, upd), s), l

    def val_loss(net_params):
        pred = net.apply(q0._replace(net=net_params), data.obs, data.action, data.feat)
        return jnp.sum(w_val * jnp.square(pred - y)) / jnp.maximum(w_val.sum(), 1e-12)

    keys = jax.random.split(k_train, cfg.q_steps)
    if early:
        # Early stopping: blocks of eval_every Adam steps; keep the parameters of the block end
        # with the lowest validation loss (the initial ones count as step 0).
        n_blocks = cfg.q_steps // cfg.eval_every
        blocks = keys[:n_blocks * cfg.eval_every].reshape(n_blocks, cfg.eval_every, -1)

        def block(carry, ks):
            (net_params, s), best, best_loss, best_step, i = carry
            (net_params, s), ls = jax.lax.scan(body, (net_params, s), ks)
            v = val_loss(net_params)
            better = v < best_loss
            best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), net_params, best)
            return ((net_params, s), best, jnp.where(better, v, best_loss),
                    jnp.where(better, (i + 1) * cfg.eval_every, best_step), i + 1), ls

        init = ((params, opt.init(params)), params, val_loss(params), jnp.int32(0), jnp.int32(0))
        (_, params, _, best_step, _), losses = jax.lax.scan(block, init, blocks)
        losses = losses.reshape(-1)
    else:
        (params, _), losses = jax.lax.scan(body, (params, opt.init(params)), keys)
        best_step = jnp.int32(cfg.q_steps)
    return q0._replace(net=params), best_step, losses


def fidelity_check(env, policy_fn: PolicyFn, policy_params, demos: Demos, traj: jax.Array,
                   step: jax.Array, action: jax.Array, best_action: jax.Array, ok: jax.Array,
                   key: jax.Array, num_rollouts: int, discount: float = 0.99,
                   reward: str = "delayed", rollout_batch: int = 0, rekey=None) -> dict:
    """Monte-Carlo check of misleading pairs: from each demonstrated state s (D's snapshot at
    (traj, step)), the return of taking the best candidate a' vs the agent's a, then following the
    policy (``num_rollouts`` each, the same keys for both so the comparison is paired).

    Returns ``fidelity_fraction`` (share of the pairs where the a' return is higher),
    ``fidelity_gap_mean`` (mean of Q_mc(s, a') - Q_mc(s, a)), its standard error, and the per-pair
    arrays ``q_mc_action`` / ``q_mc_best`` [K].
    """
    states = jax.tree_util.tree_map(lambda x: x[traj, step], demos.states)
    both = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x], axis=0), states)
    acts = jnp.concatenate([action, best_action], axis=0)
    k = traj.shape[0]
    # Same key for (s, a) and (s, a'): common random numbers reduce the variance of the gap.
    keys = jax.random.split(key, k)
    ret = jax.vmap(lambda st, a, kk: mc_returns(
        env, policy_fn, policy_params, jax.tree_util.tree_map(lambda x: x[None], st), a[None],
        kk, num_rollouts, discount, reward, None, rollout_batch, rekey)[0])(
        both, acts, jnp.concatenate([keys, keys], axis=0))
    q_a, q_b = ret[:k].mean(axis=1), ret[k:].mean(axis=1)
    gap = q_b - q_a
    w = ok / jnp.maximum(ok.sum(), 1.0)
    mean_gap = jnp.sum(w * gap)
    se = jnp.sqrt(jnp.sum(w * jnp.square(gap - mean_gap)) / jnp.maximum(ok.sum() - 1.0, 1.0))
    return dict(fidelity_fraction=jnp.sum(w * (gap > 0)), fidelity_gap_mean=mean_gap,
                fidelity_gap_se=se, q_mc_action=q_a, q_mc_best=q_b)
