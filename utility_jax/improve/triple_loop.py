"""UTILITY's improvement (Algorithm 1, warm-started as in appendix F.6) as one jitted scan body.

One *iteration* (Algorithm 1 lines 3-12 with N_tilde = n_inner, N_bar = n_mid):

    for n_bar in 0..n_mid-1:                                    # middle loop
        one vector env step with the current policy -> buffer; running Lam^r, Lam^c per env
        n_inner x G SAC updates on r_theta - lambda_nbar * c    # inner loop (soft PI, warm)
        + TD updates of the policy critics Q_r, Q_c
        lambda_{nbar+1} = max(0, lambda_nbar - a_nbar (b - J_c_hat))     # Lemma 1
    lambda_hat = mean(lambda_0 .. lambda_{n_mid-1})             # line 11
    theta <- theta + beta g_theta (Adam), g_theta the Lemma 2 surrogate     # line 12

The next iteration warm-starts the policy and the critics from this one, and lambda from
lambda_hat. Everything is a pure function of (state, hparams, context); `chunk` is a lax.scan of
iterations followed by the SAC core's deterministic ground-truth evaluation.

Variants (paper Tables 2-3): "utility" (shaping + constraint), "shaping_only" (lambda = 0, no
cost), "constraint_only" (r_theta = r, theta never updated), "shaping_no_diff" (shaping from r
alone, no constraint).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from utility_jax.agents.networks import MLP
from utility_jax.agents.replay import ReplayBuffer, Transition, buffer_init, buffer_insert, buffer_sample
from utility_jax.agents.sac import (
    SACHParams,
    SACOptState,
    SACParams,
    critic_loss,
    injected_adam,
    make_nets,
    policy_sample,
    sac_update,
)
from utility_jax.agents.train import SAC, SACConfig
from utility_jax.errors import BudgetError
from utility_jax.improve.critics import (
    EvalCritic,
    eval_advantage,
    eval_critic_init,
    eval_critic_update,
    eval_value,
)
from utility_jax.improve.dual import dual_step, dual_step_size
from utility_jax.improve.hypergradient import (
    SurrogateBatch,
    kappa_from_terms,
    kappa_terms,
    surrogate_hypergradient,
)
from utility_jax.improve.shaping import ShapingNet, shaping_init, shaping_reward

Variant = Literal["utility", "shaping_only", "constraint_only", "shaping_no_diff"]
VARIANTS: tuple[str, ...] = ("utility", "shaping_only", "constraint_only", "shaping_no_diff")


@dataclasses.dataclass(frozen=True)
class ImproveConfig:
    """Static configuration of the improvement stage."""

    sac: SACConfig = SACConfig()
    """Sizes of the constrained SAC (num_envs, batch, G, buffer, hidden, discount, tau, eval).
    Its total_env_steps is the improvement budget; learning_starts env steps are collected with
    pi_hat before the first iteration; steps_per_chunk counts iterations per chunk."""
    variant: Variant = "utility"
    """Which parts are on: utility, shaping_only, constraint_only, shaping_no_diff."""
    n_inner: int = 1
    """Inner-loop rounds (each G SAC updates) per middle step (appendix F.6: 1)."""
    n_mid: int = 2
    """Middle-loop dual steps per iteration, one env step each (appendix F.6: 2)."""
    shaping_hidden: int = 64
    """Width of the two hidden layers of r_theta."""
    shaping_scale: float = 1.0
    """Inputs (r, r - r_hat) are divided by this (set it to r's scale on the demonstrations)."""
    eval_critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the policy critics Q_r and Q_c."""
    adv_samples: int = 4
    """Policy samples a ~ pi(.|s) for the expectations in V_r, V_c and the SARSA targets."""
    critic_warmup_updates: int = 0
    """Critic-only updates (SAC critic, Q_r, Q_c; actor frozen) after the pi_hat warm-up
    collection, so the first actor updates see sensible values."""
    jc_estimator: Literal["critic", "mc"] = "mc"
    """J_c_hat for the dual step: "mc" = bias-corrected EMA (rate ``jc_mc_rate``) of the
    discounted cost of finished episodes that began inside the stage (the mean over the envs
    that finished at that step; updated when episodes end, lambda held until the first one
    does); "critic" = mean of V_c over the current episodes' first observations (fresh every
    step, but biased while Q_c learns)."""
    jc_mc_rate: float = 0.5
    """EMA rate of the "mc" J_c_hat per update (each update already averages all the envs whose
    episode ended at that step)."""
    hypergradient_baseline: Optional[Literal["mean"]] = None
    """None: the paper's surrogate hypergradient; "mean": its weights minus their batch mean, so
    that g_theta never moves r_theta's level everywhere at once (`surrogate_hypergradient`)."""

    @property
    def constrained(self) -> bool:
        """Whether the cost constraint (lambda, c) is used."""
        return self.variant in ("utility", "constraint_only")

    @property
    def shaped(self) -> bool:
        """Whether r_theta is learned (else r_theta = r)."""
        return self.variant != "constraint_only"

    @property
    def env_steps_per_iteration(self) -> int:
        """Env steps of one iteration (n_mid vector steps)."""
        return self.n_mid * self.sac.num_envs

    @property
    def num_chunks(self) -> int:
        """Chunks of the stage."""
        per_chunk = self.sac.steps_per_chunk * self.env_steps_per_iteration
        return (self.sac.total_env_steps - self.sac.learning_starts) // per_chunk

    def validate(self) -> "ImproveConfig":
        """Raise BudgetError/ValueError, saying what to change, for configurations that cannot run."""
        if not 0.0 < self.jc_mc_rate <= 1.0:
            raise ValueError(f"jc_mc_rate must be in (0, 1], got {self.jc_mc_rate}")
        if self.jc_estimator not in ("critic", "mc"):
            raise ValueError(f"jc_estimator must be 'critic' or 'mc', got {self.jc_estimator!r}")
        if self.hypergradient_baseline not in (None, "mean"):
            raise ValueError(f"hypergradient_baseline must be None or 'mean', got "
                             f"{self.hypergradient_baseline!r}")
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.n_inner < 1 or self.n_mid < 1 or self.adv_samples < 1:
            raise BudgetError("n_inner, n_mid and adv_samples must be >= 1")
        s = self.sac
        if s.learning_starts < s.num_envs or s.learning_starts % s.num_envs:
            raise BudgetError(f"learning_starts={s.learning_starts} must be a positive multiple of "
                              f"num_envs={s.num_envs}")
        per_chunk = s.steps_per_chunk * self.env_steps_per_iteration
        rest = s.total_env_steps - s.learning_starts
        if rest <= 0 or rest % per_chunk:
            n = max(1, round(rest / per_chunk))
            raise BudgetError(
                f"improvement budget: total_env_steps - learning_starts = {rest} must be a positive "
                f"multiple of steps_per_chunk * n_mid * num_envs = {per_chunk}; e.g. "
                f"total_env_steps={s.learning_starts + n * per_chunk}")
        if s.buffer_size < max(s.learning_starts, s.num_envs, s.batch_size):
            raise BudgetError("buffer_size must hold at least learning_starts, num_envs, batch_size")
        return self


class ImproveHParams(NamedTuple):
    """Sweepable scalars of the improvement stage (each may carry a seed axis)."""

    sac: SACHParams = SACHParams()
    """Learning rates / temperature of the constrained SAC (the inner loop)."""
    theta_lr: Any = 1e-3
    """Adam step of the outer ascent on theta (beta_n)."""
    dual_lr: Any = 0.05
    """Dual step a_n = dual_lr / (n_bar + 1)^dual_eta."""
    dual_eta: Any = 0.75
    """Exponent of the dual step schedule, in (1/2, 1) (Lemma 4)."""
    budget: Any = 0.0
    """Cost budget b of the constraint J_c(pi) <= b."""
    init_lambda: Any = 0.0
    """lambda_0."""
    critic_lr: Any = 3e-4
    """Adam step of Q_r and Q_c."""
    kappa_ema: Any = 0.05
    """EMA rate of kappa's numerator and denominator across iterations."""


class ImproveContext(NamedTuple):
    """Per-run inputs from the explanation stage (arrays; may carry a seed axis)."""

    actor: Any
    """pi_hat's actor parameters: UTILITY starts from the imitation policy."""
    r_hat: Any
    """Parameters of the rescaled learned reward, passed to ``r_hat_apply``."""
    cost: Any
    """Parameters of the cost, passed to ``cost_apply``."""

    @classmethod
    def from_explanation(cls, explanation, cost: Any = None) -> "ImproveContext":
        """The context of an ``Explanation``: its pi_hat, its rescaled r_hat (the parameters of
        ``explain.scaled_reward_fn``) and its cost, or ``cost`` instead (RICE+constraint)."""
        return cls(explanation.actor_params,
                   (explanation.reward_params, explanation.reward_scale),
                   explanation.cost_params if cost is None else cost)


class OnPolicyTrace(NamedTuple):
    """Per-env running quantities of the current episode."""

    lam_r: jax.Array
    lam_c: jax.Array
    disc: jax.Array
    """gamma^k of the next step."""
    start_obs: jax.Array
    """First observation of the current episode (for J_c_hat = E[V_c(s_0)])."""
    cost_acc: jax.Array
    """Discounted cost so far in the episode (Monte-Carlo J_c)."""
    full: jax.Array
    """1 where the current episode began inside the stage (so cost_acc covers it from t = 0);
    episodes already running when the stage started are left out of J_c_hat."""


class ImproveState(NamedTuple):
    """The whole state of the improvement stage."""

    sac: SACParams
    sac_opt: SACOptState
    q: EvalCritic
    """The policy critics stacked on a leading axis: [Q_r, Q_c] when the variant is constrained,
    [Q_r] otherwise. One vmapped update trains both (half the kernels of two separate ones)."""
    theta: Any
    theta_opt: Any
    lam: jax.Array
    """Current lambda (the warm start of the next middle loop: lambda_hat of the last iteration)."""
    kappa_num: jax.Array
    kappa_den: jax.Array
    jc_mc: jax.Array
    """Bias-corrected EMA of finished episodes' discounted cost (Monte-Carlo J_c, see
    ImproveConfig.jc_estimator); 0 until the first full episode ends."""
    jc_mc_ema: jax.Array
    """The EMA itself, started at 0 (jc_mc = jc_mc_ema / jc_mc_weight)."""
    jc_mc_weight: jax.Array
    """1 - (1 - rate)^n after n EMA updates (0: no full episode has ended yet)."""
    buffer: ReplayBuffer
    env_state: Any
    trace: OnPolicyTrace
    key: jax.Array
    iteration: jax.Array
    env_steps: jax.Array


def _zero_fn(params, obs, action):
    return jnp.zeros(obs.shape[:-1], obs.dtype)


def _precomputed_reward(reward, obs, action, next_obs, r):
    """A reward_fn whose reward_params are the batch's rewards, already computed."""
    del obs, action, next_obs, r
    return reward


@dataclasses.dataclass(frozen=True)
class Improver:
    """UTILITY's triple loop bound to a config, an env, and the explanation's r_hat and cost."""

    cfg: ImproveConfig
    env: Any
    r_hat_apply: Callable[[Any, jax.Array, jax.Array], jax.Array] = _zero_fn
    """r_hat(params, obs[B,O], action[B,A]) -> [B], already rescaled to r's scale."""
    cost_apply: Callable[[Any, jax.Array, jax.Array], jax.Array] = _zero_fn
    """c(params, obs[B,O], action[B,A]) -> [B] in [0, c_max]."""
    trace_hook: Callable[[str], None] | None = None
    """Called with "init" / "chunk" each time that program is traced (tests count retraces)."""

    # ---- pieces ------------------------------------------------------------------------------
    @property
    def nets(self):
        """The inner SAC's actor and twin critics, sized as the agent's (``cfg.sac``)."""
        s = self.cfg.sac
        return make_nets(self.env.observation_size, self.env.action_size, s.hidden, s.discount,
                         s.tau, s.target_entropy)

    @property
    def shaping_net(self) -> ShapingNet:
        """The network of r_theta(r, r - r_hat) (``improve.shaping``)."""
        return ShapingNet(self.cfg.shaping_hidden)

    @property
    def eval_net(self) -> MLP:
        """The policy critics Q_r and Q_c (one scalar output each; stacked, see `_eval_critic_updates`)."""
        return MLP(self.cfg.eval_critic_hidden, 1)

    @property
    def evaluator(self) -> SAC:
        """The SAC core's deterministic ground-truth evaluation with the same env and sizes."""
        return SAC(self.cfg.sac, self.env)

    def shaped_reward(self, theta, r, r_hat):
        """r_theta(r, r - r_hat) of this variant (r itself for constraint_only)."""
        if not self.cfg.shaped:
            return r
        return shaping_reward(self.shaping_net, theta, r, r_hat,
                              use_diff=self.cfg.variant != "shaping_no_diff",
                              scale=self.cfg.shaping_scale)

    def cost(self, ctx: ImproveContext, obs, action):
        """c(s, a), or 0 when the variant has no constraint."""
        if not self.cfg.constrained:
            return jnp.zeros(obs.shape[:-1], obs.dtype)
        return self.cost_apply(ctx.cost, obs, action)

    def reward_and_cost(self, theta, lam, ctx, obs, action, r):
        """(r_theta(r, r - r_hat) - lambda c, c) on a batch: the inner SAC's reward (appendix C,
        eq. 4) and the cost Q_c learns, from one evaluation of c."""
        c = self.cost(ctx, obs, action)
        r_hat = self.r_hat_apply(ctx.r_hat, obs, action)
        return self.shaped_reward(theta, r, r_hat) - lam * c, c

    def _sample_actions(self, actor, obs, key):
        keys = jax.random.split(key, self.cfg.adv_samples)
        return jax.vmap(lambda k: policy_sample(self.nets, actor, obs, k)[0])(keys)

    # ---- init --------------------------------------------------------------------------------
    def init(self, key: jax.Array, hp: ImproveHParams, ctx: ImproveContext) -> ImproveState:
        """Start from pi_hat: fresh critics, theta_0 (r_theta = r), lambda_0, a buffer filled with
        learning_starts env steps of pi_hat, then optional critic-only warm-up updates."""
        if self.trace_hook:
            self.trace_hook("init")
        self.cfg.validate()
        s = self.cfg.sac
        nets = self.nets
        obs_size, act_size = self.env.observation_size, self.env.action_size
        k_c, k_qr, k_qc, k_th, k_env, k_warm, k_upd, k_run = jax.random.split(key, 8)
        obs0 = jnp.zeros((1, obs_size))
        critic = nets.critic.init(k_c, obs0, jnp.zeros((1, act_size)))
        sac = SACParams(ctx.actor, critic, critic,
                        jnp.log(jnp.asarray(hp.sac.init_alpha, jnp.float32)))
        sac_opt = SACOptState(injected_adam(hp.sac.actor_lr).init(ctx.actor),
                              injected_adam(hp.sac.critic_lr).init(critic),
                              injected_adam(hp.sac.alpha_lr).init(sac.log_alpha))
        q_keys = jnp.stack([k_qr, k_qc])[:self.num_eval_critics]
        q = jax.vmap(lambda k: eval_critic_init(self.eval_net, k, obs_size, act_size,
                                                hp.critic_lr))(q_keys)
        theta = shaping_init(self.shaping_net, k_th)
        theta_opt = injected_adam(hp.theta_lr).init(theta)

        env_state = jax.vmap(self.env.reset)(jax.random.split(k_env, s.num_envs))
        example = Transition(env_state.obs[0], jnp.zeros(act_size), jnp.zeros(()),
                             env_state.obs[0], jnp.zeros(()))
        buffer = buffer_init((s.buffer_size // s.num_envs) * s.num_envs, example)

        def collect(carry, k):
            es, buf = carry
            a, _ = policy_sample(nets, ctx.actor, es.obs, k)
            ns = jax.vmap(self.env.step)(es, a)
            buf = buffer_insert(buf, Transition(es.obs, a, ns.reward, ns.info["next_obs"],
                                                1.0 - ns.info["terminated"]))
            return (ns, buf), None

        (env_state, buffer), _ = jax.lax.scan(collect, (env_state, buffer),
                                              jax.random.split(k_warm, s.learning_starts // s.num_envs))
        lam0 = jnp.asarray(hp.init_lambda, jnp.float32) if self.cfg.constrained else jnp.zeros(())
        state = ImproveState(
            sac=sac, sac_opt=sac_opt, q=q, theta=theta, theta_opt=theta_opt,
            lam=lam0, kappa_num=jnp.zeros(()), kappa_den=jnp.zeros(()), jc_mc=jnp.zeros(()),
            jc_mc_ema=jnp.zeros(()), jc_mc_weight=jnp.zeros(()),
            buffer=buffer, env_state=env_state,
            # The warm-up may stop mid-episode: gamma^t of the true step t, and those episodes
            # are not "full" (their cost before the stage is not in cost_acc).
            trace=OnPolicyTrace(jnp.zeros(s.num_envs), jnp.zeros(s.num_envs),
                                jnp.power(jnp.float32(s.discount),
                                          env_state.info["steps"].astype(jnp.float32)),
                                env_state.obs, jnp.zeros(s.num_envs),
                                (env_state.info["steps"] == 0).astype(jnp.float32)),
            key=k_run, iteration=jnp.zeros((), jnp.int32),
            env_steps=jnp.asarray(s.learning_starts, jnp.int32))
        if self.cfg.critic_warmup_updates:
            state = self._critic_warmup(state, hp, ctx, k_upd)
        return state

    def _critic_warmup(self, st: ImproveState, hp, ctx, key):
        nets = self.nets

        def body(st, k):
            k_b, k_n, k_q = jax.random.split(k, 3)
            batch = buffer_sample(st.buffer, k_b, self.cfg.sac.batch_size)
            reward, cost = self.reward_and_cost(st.theta, st.lam, ctx, batch.obs, batch.action,
                                                batch.reward)
            reward = hp.sac.reward_scale * reward
            g = jax.grad(lambda c: critic_loss(c, st.sac, nets, batch, reward, k_q)[0])(st.sac.critic)
            upd, c_opt = injected_adam(hp.sac.critic_lr).update(g, st.sac_opt.critic, st.sac.critic)
            critic = optax.apply_updates(st.sac.critic, upd)
            target = optax.incremental_update(critic, st.sac.target_critic, nets.tau)
            q = self._eval_critic_updates(st, hp, batch, cost, k_n)
            return st._replace(sac=st.sac._replace(critic=critic, target_critic=target),
                               sac_opt=st.sac_opt._replace(critic=c_opt), q=q), None

        st, _ = jax.lax.scan(body, st, jax.random.split(key, self.cfg.critic_warmup_updates))
        return st

    def _eval_critic_updates(self, st: ImproveState, hp, batch: Transition, cost, key):
        """One expected-SARSA step of each policy critic (Q_r on r; Q_c on `cost`, the batch's
        c(s, a), if constrained), vmapped over the stacked critics; returns the stacked critics."""
        next_a = self._sample_actions(st.sac.actor, batch.next_obs, key)
        g, tau = self.cfg.sac.discount, self.cfg.sac.tau
        signals = [batch.reward]
        if self.cfg.constrained:
            signals.append(cost)

        def update(crit, signal):
            return eval_critic_update(self.eval_net, crit, batch.obs, batch.action, signal,
                                      batch.next_obs, batch.discount, next_a, g, tau,
                                      hp.critic_lr)[0]

        return jax.vmap(update)(st.q, jnp.stack(signals))

    @property
    def num_eval_critics(self) -> int:
        """2 (Q_r, Q_c) when the variant is constrained, else 1 (Q_r)."""
        return 2 if self.cfg.constrained else 1

    # ---- one iteration -----------------------------------------------------------------------
    def _env_step(self, st: ImproveState, ctx, key):
        """One vector env step with the current policy; updates the running Lam^r, Lam^c."""
        k_a, k_v = jax.random.split(key)
        obs = st.env_state.obs
        action, _ = policy_sample(self.nets, st.sac.actor, obs, k_a)
        ns = jax.vmap(self.env.step)(st.env_state, action)
        buffer = buffer_insert(st.buffer, Transition(obs, action, ns.reward, ns.info["next_obs"],
                                                     1.0 - ns.info["terminated"]))
        samples = self._sample_actions(st.sac.actor, obs, k_v)
        adv = jax.vmap(lambda p: eval_advantage(self.eval_net, p, obs, action, samples))(
            st.q.params)
        c = self.cost(ctx, obs, action)
        a_r = adv[0]
        a_c = adv[1] if self.cfg.constrained else jnp.zeros_like(a_r)
        tr = st.trace
        lam_r, lam_c = tr.lam_r + a_r, tr.lam_c + a_c
        step = SurrogateBatch(r=ns.reward, r_hat=self.r_hat_apply(ctx.r_hat, obs, action), cost=c,
                              disc=tr.disc, lam_r=lam_r, lam_c=lam_c)
        cost_acc = tr.cost_acc + tr.disc * c
        done = ns.done
        counted = done * tr.full
        finished = jnp.sum(counted)
        new = finished > 0
        rate = self.cfg.jc_mc_rate
        ema = jnp.where(new, (1 - rate) * st.jc_mc_ema
                        + rate * jnp.sum(counted * cost_acc) / jnp.maximum(finished, 1), st.jc_mc_ema)
        weight = jnp.where(new, (1 - rate) * st.jc_mc_weight + rate, st.jc_mc_weight)
        jc_mc = jnp.where(weight > 0, ema / jnp.maximum(weight, 1e-8), 0.0)
        keep = 1.0 - done
        trace = OnPolicyTrace(lam_r * keep, lam_c * keep,
                              jnp.where(done > 0, 1.0, tr.disc * self.cfg.sac.discount),
                              jnp.where(done[:, None] > 0, ns.obs, tr.start_obs), cost_acc * keep,
                              jnp.where(done > 0, 1.0, tr.full))
        st = st._replace(buffer=buffer, env_state=ns, trace=trace, jc_mc=jc_mc, jc_mc_ema=ema,
                         jc_mc_weight=weight,
                         env_steps=st.env_steps + self.cfg.sac.num_envs)
        return st, step, ns

    def _inner(self, st: ImproveState, hp: ImproveHParams, ctx, lam, key):
        """n_inner x G constrained-SAC updates (reward r_theta - lam c) + Q_r, Q_c TD updates."""
        nets = self.nets

        def body(st, k):
            k_b, k_u, k_e = jax.random.split(k, 3)
            batch = buffer_sample(st.buffer, k_b, self.cfg.sac.batch_size)
            reward, cost = self.reward_and_cost(st.theta, lam, ctx, batch.obs, batch.action,
                                                batch.reward)
            # The SAC core's reward_fn hook, fed the reward computed above (with its cost).
            sac, sac_opt, m = sac_update(nets, st.sac, st.sac_opt, batch, k_u, hp.sac,
                                         _precomputed_reward, reward)
            q = self._eval_critic_updates(st, hp, batch, cost, k_e)
            return st._replace(sac=sac, sac_opt=sac_opt, q=q), m

        n = self.cfg.n_inner * self.cfg.sac.grad_updates_per_step
        st, m = jax.lax.scan(body, st, jax.random.split(key, n))
        return st, jax.tree_util.tree_map(jnp.mean, m)

    def jc_hat(self, st: ImproveState, key) -> jax.Array:
        """J_c(pi) = E_{s_0}[V_c(s_0)] over the current episodes' first observations (Q_c critic)."""
        samples = self._sample_actions(st.sac.actor, st.trace.start_obs, key)
        q_c = jax.tree_util.tree_map(lambda x: x[1], st.q.params)
        v = eval_value(self.eval_net, q_c, st.trace.start_obs, samples)
        return jnp.maximum(jnp.mean(v), 0.0)  # costs are >= 0, so is J_c

    def _middle(self, st: ImproveState, hp: ImproveHParams, ctx: ImproveContext):
        """The middle loop (lines 4-11): n_mid x (env step, inner updates, dual step).

        Returns the state, the on-policy steps of the surrogate ([n_mid, num_envs] leaves), the
        lambdas used ([n_mid]: lambda_0 .. lambda_{n_mid-1}), lambda after the last dual step,
        the inner SAC's metrics ([n_mid] leaves) and the J_c estimates ([n_mid]; zeros when
        unconstrained). A ``lax.scan`` over n_bar, not an unrolled loop: the env step is traced
        and compiled once, not n_mid times."""
        n_mid = self.cfg.n_mid
        keys = jax.random.split(st.key, 3 * n_mid + 2)
        st = st._replace(key=keys[0])
        per_step = keys[1:1 + 3 * n_mid].reshape((n_mid, 3) + keys.shape[1:])

        def body(carry, x):
            st, lam = carry
            n_bar, k = x
            st, step, _ = self._env_step(st, ctx, k[0])
            st, m = self._inner(st, hp, ctx, lam, k[1])
            if self.cfg.constrained:
                # "mc": until a full episode has ended there is no estimate: g = 0, lambda stays.
                jc = self.jc_hat(st, k[2]) if self.cfg.jc_estimator == "critic" \
                    else jnp.where(st.jc_mc_weight > 0, st.jc_mc, hp.budget)
                new_lam = dual_step(lam, jc, hp.budget,
                                    dual_step_size(hp.dual_lr, n_bar, hp.dual_eta))
            else:
                jc, new_lam = jnp.zeros(()), lam
            return (st, new_lam), (lam, step, m, jc)

        (st, lam), (lams, batch, sac_m, jcs) = jax.lax.scan(
            body, (st, st.lam), (jnp.arange(n_mid), per_step))
        return st, batch, lams, lam, sac_m, jcs

    def _outer_gradient(self, st: ImproveState, hp: ImproveHParams, batch: SurrogateBatch,
                        lam_last):
        """Line 12's g_theta from this iteration's on-policy steps; kappa only while the
        constraint is active (lambda > 0). Returns (g, kappa, kappa_num EMA, kappa_den EMA)."""
        num, den = kappa_terms(batch)
        rate = hp.kappa_ema
        k_num = (1 - rate) * st.kappa_num + rate * num
        k_den = (1 - rate) * st.kappa_den + rate * den
        kappa = kappa_from_terms(k_num, k_den, lam_last) if self.cfg.constrained else jnp.zeros(())
        alpha = jnp.exp(st.sac.log_alpha)
        g = surrogate_hypergradient(self.shaped_reward, st.theta, batch, kappa, alpha,
                                    self.cfg.hypergradient_baseline) \
            if self.cfg.shaped else jax.tree_util.tree_map(jnp.zeros_like, st.theta)
        return g, kappa, k_num, k_den

    def hypergradient_sample(self, st: ImproveState, hp: ImproveHParams, ctx: ImproveContext):
        """The g_theta that `iteration` would ascend from state `st` (its key included).

        For measuring the estimator (e.g. its signal-to-noise ratio over many keys at one state,
        experiments/hypergradient_snr.py); the training path is `iteration`."""
        return self.iteration_with_gradient(st, hp, ctx)[2]

    def iteration(self, st: ImproveState, hp: ImproveHParams, ctx: ImproveContext):
        """One outer iteration (module docstring)."""
        st, metrics, _ = self.iteration_with_gradient(st, hp, ctx)
        return st, metrics

    def iteration_with_gradient(self, st: ImproveState, hp: ImproveHParams, ctx: ImproveContext):
        """`iteration`, also returning the g_theta it ascended (zeros when theta is not learned)."""
        st, batch, lams, lam_last, sac_m, jcs = self._middle(st, hp, ctx)
        lam_hat = jnp.mean(lams)
        g, kappa, k_num, k_den = self._outer_gradient(st, hp, batch, lam_last)
        if self.cfg.shaped:
            upd, theta_opt = injected_adam(hp.theta_lr).update(jax.tree_util.tree_map(jnp.negative, g),
                                                      st.theta_opt, st.theta)
            theta = optax.apply_updates(st.theta, upd)
            g_norm = optax.global_norm(g)
        else:
            theta, theta_opt, g_norm = st.theta, st.theta_opt, jnp.zeros(())
        st = st._replace(theta=theta, theta_opt=theta_opt, lam=lam_hat, kappa_num=k_num,
                         kappa_den=k_den, iteration=st.iteration + 1)
        metrics = jax.tree_util.tree_map(jnp.mean, sac_m)
        shaped = self.shaped_reward(theta, batch.r, batch.r_hat)
        metrics.update({
            "lambda": lam_hat, "lambda_last": lam_last, "kappa": kappa, "theta_grad_norm": g_norm,
            "jc_hat": jnp.mean(jcs), "jc_mc": st.jc_mc,
            "cost_rate": jnp.mean(batch.cost), "shaping_minus_r": jnp.mean(shaped - batch.r),
            # the mean offset can stay near 0 while r_theta reshapes r: also its mean size
            "shaping_abs_minus_r": jnp.mean(jnp.abs(shaped - batch.r)),
            "train_return": jnp.mean(st.env_state.info["last_return"]),
        })
        return st, metrics, g

    def chunk(self, st: ImproveState, hp: ImproveHParams, ctx: ImproveContext):
        """steps_per_chunk iterations (lax.scan), then the deterministic ground-truth evaluation."""
        if self.trace_hook:
            self.trace_hook("chunk")
        st, m = jax.lax.scan(lambda s, _: self.iteration(s, hp, ctx), st, None,
                             length=self.cfg.sac.steps_per_chunk)
        metrics = jax.tree_util.tree_map(jnp.mean, m)
        for k in ("lambda", "jc_hat", "jc_mc", "kappa"):
            metrics[k] = m[k][-1]
        key, k_eval = jax.random.split(st.key)
        st = st._replace(key=key)
        metrics.update(self.evaluator.evaluate(st.sac.actor, k_eval))
        metrics["env_steps"] = st.env_steps
        return st, metrics

    def train(self, key, hp: ImproveHParams, ctx: ImproveContext):
        """The whole stage as one program; returns (state, per-chunk metrics)."""
        st = self.init(key, hp, ctx)
        return jax.lax.scan(lambda s, _: self.chunk(s, hp, ctx), st, None, length=self.cfg.num_chunks)
