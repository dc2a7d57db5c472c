"""High-level explanation: maximum-likelihood IRL (Zeng et al. 2022) on the SAC core.

ML-IRL learns a reward r_hat(s, a) to which the agent's demonstrations D are soft-optimal, and the
soft policy pi_hat of that reward (paper section 3). Its objective is the log-likelihood of D under
the soft-optimal policy of r_hat; its gradient in the reward parameters is

    grad L(theta) = E_D[grad r_hat(s, a)] - E_{pi_hat}[grad r_hat(s, a)],

the difference of the reward's expectation on the demonstrations and on the policy's own
state-action distribution. Like Zeng et al., the algorithm alternates, warm-started:

  1. one SAC *chunk* (``SACConfig.steps_per_chunk`` train steps, same replay buffer) on the relabelled
     reward r_hat (the buffer keeps the ground-truth reward; ``reward_fn`` = r_hat is applied at
     sample time, so r_hat can change between chunks without recompiling);
  2. samples of pi_hat's own state-action distribution: by default (``policy_samples="buffer"``)
     the learner's most recent T vector steps (T = D's horizon; ``num_envs * T`` rows of the
     replay buffer, each env contributing T consecutive steps of the stochastic pi_hat, so every
     time step of an episode is covered equally often), which costs no extra env steps and no
     extra compiled env-step program; or (``"rollouts"``) ``policy_episodes`` fresh stochastic
     episodes of T steps from the initial-state distribution;
  3. ``reward_steps`` Adam-with-weight-decay (``optax.adamw``) steps ascending
     J(theta) = mean_D r_hat - mean_{pi_hat} r_hat (``objective="step"``, the default: per-step
     means over the valid steps, as in the ML-IRL reference code), or its per-episode form
     (``objective="episode"``, below).

**Terminations.** On a task that terminates (a fallen hopper, walker or ant) the per-step means
leave r_hat's level free: adding a constant to r_hat changes neither mean difference, yet it
decides whether pi_hat, which maximises the sum of r_hat up to its termination (the terminal
state is absorbing with zero reward, as in SAC's targets), prefers to live or to fall. The
likelihood of D itself is not blind to it: with episodes of at most T steps its gradient is
E_D[sum_t grad r_hat] - E_{pi_hat}[sum_t grad r_hat], sums over each episode's steps, so a
constant's gradient is the difference of the two expected lengths. ``objective="episode"``
ascends that gradient divided by T: each side's sum of r_hat over its valid steps is divided by
its number of episodes times T, not by its number of valid steps (for the learner's buffer rows,
whose episodes run across the window, by the rows' number times T over pi_hat's mean episode
length, the renewal-reward identity; the length is the mean of the envs' last finished
episodes). Without terminations the two forms are equal.

The reward network's output is clipped smoothly: r_hat = clip * tanh(raw / clip), so
|r_hat| < ``reward_clip`` and the gradient never vanishes abruptly. Its inputs are normalised with
the mean and std of D's observations (fixed, not learned).

Optional warm start (off by default, see docs/explain.md): ``bc_steps`` steps of behaviour cloning of
pi_hat on D (maximising the same likelihood ML-IRL maximises) before the first chunk.

**Rescaling.** r_hat is identified only up to an affine map, so before it is compared with r it is
mapped to r's scale by :func:`fit_reward_scale` (rule ``"step"``, the default: match the mean and std
of the dense ground-truth reward over the valid steps of D; rule ``"return"``: match the mean and
std of the per-trajectory returns on D, which are equal for the delayed and the dense reward). The
scale is always positive (the ordering of r_hat is kept).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.networks import MLP, tanh_gaussian_log_prob_of_action
from utility_jax.agents.replay import buffer_recent
from utility_jax.agents.sac import SACHParams
from utility_jax.agents.train import SAC, SACConfig, TrainState
from utility_jax.explain.demos import Demos, collect_demos, sac_policy_fn


class RewardNet(nn.Module):
    """r_hat(s, a): an MLP on the normalised (obs, action), output clipped smoothly to (-clip, clip)."""

    hidden: Sequence[int]
    """Hidden layer widths."""
    clip: float
    """Output bound: r_hat = clip * tanh(raw / clip)."""

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        raw = MLP(self.hidden, 1)(jnp.concatenate([obs, action], axis=-1))[..., 0]
        return self.clip * jnp.tanh(raw / self.clip)


class RewardParams(NamedTuple):
    """Parameters of r_hat: the network (learned) and D's observation statistics (fixed)."""

    net: Any
    """flax parameters of the RewardNet."""
    obs_mean: jax.Array
    """[O] mean of D's observations (input normalisation)."""
    obs_std: jax.Array
    """[O] std of D's observations (floored at 1e-6 relative; input normalisation)."""


class RewardScale(NamedTuple):
    """Affine map r_hat -> scale * r_hat + shift onto r's scale (scale > 0)."""

    scale: jax.Array
    shift: jax.Array


OBJECTIVES = ("step", "episode")
"""The normalisations of ML-IRL's reward objective (``IRLConfig.objective``)."""


@dataclasses.dataclass(frozen=True)
class IRLConfig:
    """Static configuration of ML-IRL (sizes; changing one recompiles)."""

    sac: SACConfig = SACConfig(num_envs=64, batch_size=256, grad_updates_per_step=4,
                               buffer_size=200_000, learning_starts=6_400,
                               total_env_steps=6_400 + 64 * 50 * 40, steps_per_chunk=50,
                               eval_episodes=16, hidden=(256, 256))
    """The SAC learner of pi_hat. One ML-IRL iteration = ``sac.steps_per_chunk`` SAC train steps
    (no evaluation inside the iteration), so the number of iterations is ``sac.num_chunks``;
    ``sac.eval_episodes`` is the number of deterministic episodes the stage evaluates pi_hat on
    at the end."""
    reward_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the reward network r_hat."""
    reward_clip: float = 10.0
    """Bound on |r_hat| (smooth clip)."""
    reward_steps: int = 1
    """Reward gradient steps per ML-IRL iteration."""
    policy_samples: str = "auto"
    """Where E_{pi_hat}[r_hat] is estimated: ``"buffer"`` (the learner's last T vector steps,
    ``sac.num_envs * T`` rows), ``"rollouts"`` (``policy_episodes`` fresh episodes per
    iteration; one more env-step program to compile), or ``"auto"``: ``"buffer"`` while those T
    vector steps lie within the last two iterations (T <= 2 * ``sac.steps_per_chunk``: the
    T = 100 tasks), ``"rollouts"`` otherwise, where the buffer's rows would come from policies up
    to T / steps_per_chunk - 1 iterations old (19 of 40 at T = 1000) and its training episodes,
    the stochastic return's source, would end only every T / steps_per_chunk iterations
    (`MLIRL.samples_mode`)."""
    policy_episodes: int = 16
    """Fresh stochastic pi_hat episodes (T steps each) per iteration, for E_{pi_hat}[r_hat], when
    ``policy_samples="rollouts"``."""
    bc_steps: int = 0
    """Behaviour-cloning steps of pi_hat on D before the first iteration (0: no warm start)."""
    bc_batch: int = 256
    """Pairs of D per behaviour-cloning step."""
    rescale: str = "step"
    """Rescaling rule of r_hat onto r's scale: ``"step"`` or ``"return"`` (module docstring)."""
    objective: str = "step"
    """Normalisation of the reward objective: ``"step"`` (per-step means of r_hat on D and on
    pi_hat's samples, the ML-IRL reference code's) or ``"episode"`` (per-episode sums over T,
    the likelihood's gradient where episodes terminate; module docstring, "Terminations")."""

    def with_iterations(self, n: int) -> "IRLConfig":
        """This config with ``n`` ML-IRL iterations (SAC chunks after the same random warm-up)."""
        s = self.sac
        return dataclasses.replace(self, sac=dataclasses.replace(
            s, total_env_steps=s.learning_starts + n * s.steps_per_env_chunk))

    def validate(self) -> "IRLConfig":
        """Raise ValueError for an impossible configuration."""
        self.sac.validate()
        if self.rescale not in ("step", "return"):
            raise ValueError(f"rescale must be 'step' or 'return', got {self.rescale!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be 'step' or 'episode', got {self.objective!r}")
        if self.policy_samples not in ("auto", "buffer", "rollouts"):
            raise ValueError("policy_samples must be 'auto', 'buffer' or 'rollouts', got "
                             f"{self.policy_samples!r}")
        for name in ("reward_steps", "policy_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.reward_clip <= 0:
            raise ValueError(f"reward_clip must be > 0, got {self.reward_clip}")
        return self


class IRLHParams(NamedTuple):
    """Sweepable scalars of ML-IRL."""

    sac: SACHParams = SACHParams(init_alpha=1.0, alpha_lr=0.0)
    """SAC learning rates and temperature of the pi_hat learner. The temperature is fixed at
    alpha = 1 (``alpha_lr = 0``): ML-IRL's likelihood is that of the soft-optimal policy of r_hat
    at a fixed temperature (the paper's alpha = 1; the reward's scale sets how deterministic
    pi_hat is). A learned temperature with SAC's entropy target drove pi_hat to near-deterministic
    saturated actions whatever r_hat said (docs/explain.md, "Temperature")."""
    reward_lr: Any = 1e-3
    """Adam learning rate of the reward network."""
    reward_init_scale: Any = 1.0
    """Factor on the reward network's initial output-layer weights (1: flax's default init; 0:
    r_hat = 0 everywhere at the start, so that the first ranking of the learner's pairs against
    D's comes from the reward step, not from the random init: docs/explain.md,
    "Terminations")."""
    reward_weight_decay: Any = 1e-3
    """Decoupled weight decay of the reward network (optax.adamw)."""
    bc_lr: Any = 1e-3
    """Adam learning rate of the optional behaviour-cloning warm start."""


class IRLState(NamedTuple):
    """Everything ML-IRL carries between iterations."""

    sac: TrainState
    """The SAC learner of pi_hat (parameters, optimisers, replay buffer, env states)."""
    reward_params: RewardParams
    reward_opt: Any
    """optax.adamw state of the reward network."""
    key: jax.Array
    iteration: jax.Array
    """int32: ML-IRL iterations done."""


def _reward_opt(hp: IRLHParams):
    return optax.inject_hyperparams(optax.adamw)(learning_rate=hp.reward_lr,
                                                 weight_decay=hp.reward_weight_decay)


def obs_stats(obs: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Weighted per-dim mean and std of obs[N, O] (std floored: 1e-6 + 1e-3 * mean |std|)."""
    w = weights / jnp.maximum(weights.sum(), 1.0)
    mean = jnp.sum(w[:, None] * obs, axis=0)
    std = jnp.sqrt(jnp.sum(w[:, None] * jnp.square(obs - mean), axis=0))
    std = jnp.maximum(std, 1e-6 + 1e-3 * jnp.mean(std))
    return mean, std


def reward_objective(net: RewardNet, reward_params: RewardParams, demo_obs, demo_action,
                     demo_weight, pol_obs, pol_action, pol_weight, demo_norm=None,
                     pol_norm=None) -> jax.Array:
    """ML-IRL's reward objective J = E_D[r_hat] - E_pi[r_hat], each side the weighted sum of
    r_hat over its batch (weights: validity masks, or importance weights) divided by its
    ``*_norm`` (None: the sum of its weights, a weighted mean; `IRLConfig.objective`
    ``"episode"``: episodes times T); ascending it follows grad log-likelihood."""
    def mean_reward(obs, action, w, norm):
        r = apply_reward(net, reward_params, obs, action)
        return jnp.sum(w * r) / jnp.maximum(jnp.sum(w) if norm is None else norm, 1e-12)

    return (mean_reward(demo_obs, demo_action, demo_weight, demo_norm)
            - mean_reward(pol_obs, pol_action, pol_weight, pol_norm))


def alive_fraction(env_state: Any, length: int) -> jax.Array:
    """pi_hat's mean episode length over ``length`` (in (0, 1]), from the learner's batched env
    state: the mean ``info["last_length"]`` of the envs that have finished an episode (1.0 before
    any has)."""
    done = env_state.info["episodes_done"] > 0
    n = jnp.sum(done)
    mean_len = jnp.sum(jnp.where(done, env_state.info["last_length"], 0)) / jnp.maximum(n, 1)
    return jnp.where(n > 0, jnp.clip(mean_len / length, 1.0 / length, 1.0), 1.0)


def scaled_output_layer(net_params: Any, num_hidden: int, scale: Any) -> Any:
    """``net_params`` of a RewardNet with its output layer's kernel (the MLP's last Dense, after
    ``num_hidden`` hidden layers) multiplied by ``scale``; its bias is flax's zero already."""
    last = f"Dense_{num_hidden}"

    def scaled(path, leaf):
        names = [getattr(k, "key", None) for k in path]
        return leaf * scale if last in names and names[-1] == "kernel" else leaf

    return jax.tree_util.tree_map_with_path(scaled, net_params)


def apply_reward(net: RewardNet, reward_params: RewardParams, obs, action) -> jax.Array:
    """r_hat(s, a) for batched obs [..., O] and actions [..., A]."""
    z = (obs - reward_params.obs_mean) / reward_params.obs_std
    return net.apply(reward_params.net, z, action)


def fit_reward_scale(r_hat: jax.Array, dense_reward: jax.Array, valid: jax.Array,
                     rule: str = "step") -> RewardScale:
    """The affine map of r_hat onto r's scale, from D (arrays [m, T]; see the module docstring).

    ``"step"``: scale = std(r) / std(r_hat), shift = mean(r) - scale * mean(r_hat) over the valid
    steps. ``"return"``: the same on per-trajectory returns (shift spread over the mean length);
    falls back to ``"step"`` when the returns of r_hat do not vary (m = 1 or a constant r_hat).
    A constant r_hat maps to the constant mean(r).
    """
    w = valid
    n = jnp.maximum(w.sum(), 1.0)

    def moments(x):
        mu = jnp.sum(w * x) / n
        return mu, jnp.sqrt(jnp.sum(w * jnp.square(x - mu)) / n)

    mu_h, sd_h = moments(r_hat)
    mu_r, sd_r = moments(dense_reward)
    step_scale = jnp.where(sd_h > 1e-8, sd_r / jnp.maximum(sd_h, 1e-8), 0.0)
    step = RewardScale(step_scale, mu_r - step_scale * mu_h)
    if rule == "step":
        return step
    if rule != "return":
        raise ValueError(f"unknown rescaling rule {rule!r}")
    R_h, R = jnp.sum(w * r_hat, axis=1), jnp.sum(w * dense_reward, axis=1)
    length = jnp.maximum(w.sum(axis=1).mean(), 1.0)
    sd_Rh, sd_R = jnp.std(R_h), jnp.std(R)
    ok = sd_Rh > 1e-6 * (1.0 + jnp.abs(R_h).mean())
    scale = jnp.where(ok, sd_R / jnp.maximum(sd_Rh, 1e-12), step.scale)
    shift = jnp.where(ok, (R.mean() - scale * R_h.mean()) / length, step.shift)
    return RewardScale(scale, shift)


def scaled_reward(net: RewardNet, reward_params: RewardParams, scale: RewardScale, obs, action):
    """The rescaled r_hat(s, a) on r's scale (what r - r_hat is formed with)."""
    return scale.scale * apply_reward(net, reward_params, obs, action) + scale.shift


def scaled_reward_fn(net: RewardNet) -> Callable[[Any, jax.Array, jax.Array], jax.Array]:
    """``f((reward_params, reward_scale), obs, action)`` = :func:`scaled_reward`: the
    ``r_hat_apply`` of the improvement stage, whose parameters travel as one pytree (the
    explanation's ``(reward_params, reward_scale)``, in ``ImproveContext.r_hat``)."""
    return lambda p, obs, action: scaled_reward(net, p[0], p[1], obs, action)


@dataclasses.dataclass(frozen=True)
class MLIRL:
    """ML-IRL bound to a config and an env; every method is pure and jittable."""

    cfg: IRLConfig
    env: Any

    @property
    def net(self) -> RewardNet:
        """The reward network module."""
        return RewardNet(tuple(self.cfg.reward_hidden), float(self.cfg.reward_clip))

    def reward_fn(self, reward_params: RewardParams, obs, action, next_obs, r):
        """SAC's ``reward_fn``: the training reward is r_hat(s, a) (ground-truth r unused)."""
        del next_obs, r
        return apply_reward(self.net, reward_params, obs, action)

    @property
    def sac(self) -> SAC:
        """The SAC core learning pi_hat on r_hat."""
        return SAC(self.cfg.sac, self.env, self.reward_fn)

    @property
    def num_iterations(self) -> int:
        """ML-IRL iterations (= SAC chunks after the random warm-up)."""
        return self.cfg.sac.num_chunks

    def policy_fn(self, deterministic: bool = False):
        """``policy_fn(actor_params, obs, key)`` of pi_hat."""
        return sac_policy_fn(self.sac.nets, deterministic)

    # ------------------------------------------------------------------------------------------
    def init(self, key: jax.Array, demos: Demos, hp: IRLHParams = IRLHParams()) -> IRLState:
        """SAC init (random warm-up included), a fresh reward net, and the optional BC warm start."""
        self.cfg.validate()
        k_sac, k_rew, k_bc, k_run = jax.random.split(key, 4)
        ts = self.sac.init(k_sac, hp.sac)
        m, T = demos.num_trajectories, demos.length
        flat_obs = demos.obs.reshape(m * T, -1)
        flat_valid = demos.valid.reshape(m * T)
        mean, std = obs_stats(flat_obs, flat_valid)
        net_params = scaled_output_layer(
            self.net.init(k_rew, flat_obs[:1], demos.action.reshape(m * T, -1)[:1]),
            len(self.cfg.reward_hidden), hp.reward_init_scale)
        rp = RewardParams(net_params, mean, std)
        opt = _reward_opt(hp).init(net_params)
        if self.cfg.bc_steps > 0:
            actor = behaviour_cloning(self.sac.nets, ts.params.actor, flat_obs,
                                      demos.action.reshape(m * T, -1), flat_valid, k_bc,
                                      self.cfg.bc_steps, self.cfg.bc_batch, hp.bc_lr)
            ts = ts._replace(params=ts.params._replace(actor=actor))
        return IRLState(ts, rp, opt, k_run, jnp.zeros((), jnp.int32))

    def reward_step(self, st: IRLState, demos: Demos, pol, hp: IRLHParams, pol_alive=None):
        """``reward_steps`` adamw steps ascending mean_D r_hat - mean_pi r_hat (or its
        per-episode form, `IRLConfig.objective`).

        ``pol``: pi_hat's samples, a ``Demos`` or a tuple ``(obs [n, O], action [n, A], weight
        [n])`` of rows whose episodes run across the batch; ``pol_alive``: for such rows, pi_hat's
        mean episode length over T (`alive_fraction`; None: 1). Returns (state, J, gradient norm)
        of the first step."""
        m, T = demos.num_trajectories, demos.length
        d_obs, d_act = demos.obs.reshape(m * T, -1), demos.action.reshape(m * T, -1)
        d_w = demos.valid.reshape(m * T)
        if isinstance(pol, Demos):
            n, Tp = pol.num_trajectories, pol.length
            p_obs, p_act = pol.obs.reshape(n * Tp, -1), pol.action.reshape(n * Tp, -1)
            p_w = pol.valid.reshape(n * Tp)
        else:
            p_obs, p_act, p_w = pol
        d_norm = p_norm = None  # "step": weighted means
        if self.cfg.objective == "episode":
            d_norm = float(m * T)
            p_norm = (float(pol.num_trajectories * pol.length) if isinstance(pol, Demos)
                      else jnp.sum(p_w) / (1.0 if pol_alive is None else pol_alive))
        net = self.net
        opt = _reward_opt(hp)

        def one(carry, _):
            net_params, opt_state = carry
            def loss(p):
                return -reward_objective(net, st.reward_params._replace(net=p), d_obs, d_act,
                                         d_w, p_obs, p_act, p_w, d_norm, p_norm)
            val, g = jax.value_and_grad(loss)(net_params)
            upd, opt_state = opt.update(g, opt_state, net_params)
            return (optax.apply_updates(net_params, upd), opt_state), (-val, optax.global_norm(g))

        (net_params, opt_state), (J, gnorm) = jax.lax.scan(
            one, (st.reward_params.net, st.reward_opt), None, length=self.cfg.reward_steps)
        st = st._replace(reward_params=st.reward_params._replace(net=net_params),
                         reward_opt=opt_state)
        return st, J[0], gnorm[0]

    def samples_mode(self, length: int) -> str:
        """``"buffer"`` or ``"rollouts"``: ``IRLConfig.policy_samples`` for episodes of
        ``length`` steps, ``"auto"`` resolved (see there)."""
        if self.cfg.policy_samples != "auto":
            return self.cfg.policy_samples
        return "buffer" if length <= 2 * self.cfg.sac.steps_per_chunk else "rollouts"

    def policy_samples(self, ts: TrainState, length: int):
        """pi_hat's samples from the learner's replay buffer: the rows of its last ``length``
        vector steps (``(obs, action, weight)``, [num_envs * length] each), the weight 0 for rows
        of the random warm-up (vector steps before the first train step)."""
        n_env = self.cfg.sac.num_envs
        w_rows = n_env * length
        rows, valid = buffer_recent(ts.buffer, w_rows)
        lag = (w_rows - 1 - jnp.arange(w_rows)) // n_env  # 0 for the most recent vector step
        weight = valid * (lag < ts.step).astype(jnp.float32)
        return rows.obs, rows.action, weight

    def iteration(self, st: IRLState, demos: Demos, hp: IRLHParams = IRLHParams()):
        """One ML-IRL iteration: ``steps_per_chunk`` SAC steps on r_hat, pi_hat's samples (the
        last T vector steps of the learner, or fresh rollouts), reward step(s)."""
        ts, m = self.sac.train_steps(st.sac, hp.sac, st.reward_params)
        key, k_roll = jax.random.split(st.key)
        alive = None
        if self.samples_mode(demos.length) == "buffer":
            pol = self.policy_samples(ts, demos.length)
            alive = alive_metric = alive_fraction(ts.env_state, demos.length)
            stochastic_return = m["train_return"]
        else:
            actor = ts.params.actor
            pf = self.policy_fn()
            pol = collect_demos(self.env, lambda o, k: pf(actor, o, k), k_roll,
                                self.cfg.policy_episodes, demos.length, keep_states=False)
            stochastic_return = jnp.mean(pol.returns())
            alive_metric = jnp.mean(pol.valid)
        st = st._replace(sac=ts, key=key)
        st, J, gnorm = self.reward_step(st, demos, pol, hp, alive)
        metrics = dict(m)
        metrics.update(
            irl_objective=J,
            reward_grad_norm=gnorm,
            pi_hat_return_stochastic=stochastic_return,
            # pi_hat's mean episode length over T (the demonstrations': demo_alive_fraction).
            pi_hat_alive_fraction=alive_metric,
            demo_alive_fraction=jnp.mean(demos.valid),
            env_steps=ts.env_steps,
            iteration=st.iteration + 1,
        )
        return st._replace(iteration=st.iteration + 1), metrics

    def train(self, key: jax.Array, demos: Demos, hp: IRLHParams = IRLHParams()):
        """The whole of ML-IRL as one program: init then ``num_iterations`` iterations (scan)."""
        st = self.init(key, demos, hp)
        return jax.lax.scan(lambda s, _: self.iteration(s, demos, hp), st, None,
                            length=self.num_iterations)

    # ------------------------------------------------------------------------------------------
    def imitation_metrics(self, st: IRLState, demos: Demos, key: jax.Array | None = None,
                          eval_returns: jax.Array | None = None) -> dict:
        """How well pi_hat imitates the agent: returns, log-likelihood and action error on D.

        ``agent_return``: mean return of D (pi_A); ``pi_hat_return``: deterministic pi_hat on
        fresh episodes: ``eval_returns`` [E] if given (the stage passes those of its one pi_hat
        rollout program), else ``sac.eval_episodes`` episodes run here with ``key`` (the SAC
        evaluation's protocol);
        ``log_likelihood``: mean over D's valid steps of log pi_hat(a|s) (summed over action dims;
        the actions clipped into [-0.999, 0.999] first, since a deterministic agent's saturated
        actions +-1 have no finite log-density under a tanh-Gaussian), with
        ``log_likelihood_uniform`` = -A log 2 of the uniform policy for reference;
        ``action_error``: mean Euclidean distance between tanh(mean pi_hat(s)) and a over D, with
        ``action_error_zero`` that of the zero action for reference.
        """
        nets = self.sac.nets
        actor = st.sac.params.actor
        m, T = demos.num_trajectories, demos.length
        obs, act = demos.obs.reshape(m * T, -1), demos.action.reshape(m * T, -1)
        w = demos.valid.reshape(m * T)
        n = jnp.maximum(w.sum(), 1.0)
        mean, log_std = nets.actor.apply(actor, obs)
        ll = tanh_gaussian_log_prob_of_action(mean, log_std, act, eps=1e-3)
        err = jnp.linalg.norm(jnp.tanh(mean) - act, axis=-1)
        if eval_returns is None:
            ev = self.sac.evaluate(actor, key)
        else:
            ev = {"eval_return": jnp.mean(eval_returns), "eval_return_std": jnp.std(eval_returns)}
        agent = jnp.mean(demos.returns())
        return dict(
            agent_return=agent,
            agent_return_std=jnp.std(demos.returns()),
            pi_hat_return=ev["eval_return"],
            pi_hat_return_std=ev["eval_return_std"],
            return_gap=agent - ev["eval_return"],
            log_likelihood=jnp.sum(w * ll) / n,
            log_likelihood_uniform=jnp.asarray(-act.shape[-1] * jnp.log(2.0)),
            action_error=jnp.sum(w * err) / n,
            action_error_zero=jnp.sum(w * jnp.linalg.norm(act, axis=-1)) / n,
        )

    def reward_scale(self, st: IRLState, demos: Demos) -> RewardScale:
        """The rescaling of r_hat onto r's scale fitted on D (rule ``cfg.rescale``)."""
        r_hat = apply_reward(self.net, st.reward_params, demos.obs, demos.action)
        return fit_reward_scale(r_hat, demos.dense_reward, demos.valid, self.cfg.rescale)


def behaviour_cloning(nets, actor_params, obs, action, valid, key, steps: int, batch: int, lr):
    """Maximise the mean log-likelihood of D's actions under the tanh-Gaussian actor (Adam)."""
    opt = optax.adam(lr)
    p = jnp.where(valid > 0, 1.0, 0.0)
    p = p / jnp.maximum(p.sum(), 1.0)

    def loss(params, idx):
        mean, log_std = nets.actor.apply(params, obs[idx])
        return -jnp.mean(tanh_gaussian_log_prob_of_action(mean, log_std, action[idx]))

    def body(carry, k):
        params, s = carry
        idx = jax.random.choice(k, obs.shape[0], (batch,), p=p)
        g = jax.grad(loss)(params, idx)
        upd, s = opt.update(g, s, params)
        return (optax.apply_updates(params, upd), s), None

    (actor_params, _), _ = jax.lax.scan(body, (actor_params, opt.init(actor_params)),
                                        jax.random.split(key, steps))
    return actor_params
