"""UTILITY's improvement: hypergradient vs the tabular oracle, dual dynamics, switches, tracing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from utility_jax import tabular as T
from utility_jax.agents.runner import run_chunks, seed_keys
from utility_jax.agents.sac import SACHParams
from utility_jax.agents.train import SAC, SACConfig
from utility_jax.envs import make_env
from utility_jax.errors import BudgetError
from utility_jax.improve import (
    ImproveConfig,
    ImproveContext,
    ImproveHParams,
    Improver,
    ShapingNet,
    SurrogateBatch,
    dual_step,
    kappa_from_terms,
    kappa_terms,
    shaping_init,
    shaping_reward,
    surrogate_hypergradient,
)


# ---- the hypergradient estimator against the exact tabular engine -------------------------------
def _lemma2_setup(lam):
    mdp = T.random_mdp(jax.random.PRNGKey(3), num_states=6, num_actions=3, gamma=0.8)
    r_hat = jax.random.uniform(jax.random.PRNGKey(4), mdp.r.shape)
    net = ShapingNet(16)
    theta = shaping_init(net, jax.random.PRNGKey(5))
    # Perturb the zero output layer so that every parameter has a non-zero gradient.
    theta = jax.tree_util.tree_map(
        lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(x.size), x.shape, x.dtype), theta)

    def reward_of_theta(th, r, rh):
        return shaping_reward(net, th, r, rh)

    c = jnp.zeros(mdp.r.shape).at[0, 1].set(1.0).at[2, 0].set(1.0).at[4, 2].set(1.0)
    r_theta = reward_of_theta(theta, mdp.r, r_hat)
    sol = T.constrained_soft_policy(mdp, r_theta, c, lam)
    exact = T.hypergradient_lemma2(mdp, lambda th: reward_of_theta(th, mdp.r, r_hat), theta, c,
                                   lam, sol.logpi)
    return mdp, r_hat, theta, reward_of_theta, c, sol, exact


# lam = 0 (no C_pi term) runs in the full suite only: the CI case lam > 0 exercises every term.
@pytest.mark.parametrize("lam", [pytest.param(0.0, marks=pytest.mark.slow), 0.7])
def test_surrogate_fed_exact_advantages_reproduces_lemma2(lam):
    with jax.enable_x64(True):
        mdp, r_hat, theta, reward_of_theta, c, sol, exact = _lemma2_setup(lam)
        pi = jnp.exp(sol.logpi)
        horizon = 60  # gamma^60 = 1.5e-6: truncation bias far below the Monte-Carlo error
        traj = T.sample_trajectories(jax.random.PRNGKey(7), mdp, pi, 40_000, horizon)

        @jax.jit  # one program for the batch and both estimates: eager ops on 2.4M steps are slow
        def estimates(s, a):
            adv_r = T.advantage(mdp, pi, mdp.r)
            adv_c = T.advantage(mdp, pi, c)
            batch = SurrogateBatch(
                r=mdp.r[s, a], r_hat=r_hat[s, a], cost=c[s, a],
                disc=jnp.broadcast_to(mdp.gamma ** jnp.arange(horizon), s.shape),
                lam_r=jnp.cumsum(adv_r[s, a], axis=1), lam_c=jnp.cumsum(adv_c[s, a], axis=1))
            kappa = kappa_from_terms(*kappa_terms(batch), lam)
            # The estimator's mean over steps is E[sum_k ...] / T.
            flat = lambda k: jax.flatten_util.ravel_pytree(
                surrogate_hypergradient(reward_of_theta, theta, batch, k, alpha=1.0))[0] * horizon
            return flat(kappa), (flat(0.0) if lam > 0 else None)  # kappa = 0: checked at lam > 0

        g, g0 = estimates(traj.states, traj.actions)
        ref = jax.flatten_util.ravel_pytree(exact)[0]
        rel = float(jnp.linalg.norm(g - ref) / jnp.linalg.norm(ref))
        assert rel < 0.05, rel
        if lam > 0:  # the C_pi term matters: dropping kappa gives a clearly different gradient
            assert float(jnp.linalg.norm(g0 - ref) / jnp.linalg.norm(ref)) > 3 * rel


def test_kappa_is_zero_when_lambda_is_zero():
    b = SurrogateBatch(*(jnp.ones(4) for _ in range(6)))
    assert float(kappa_from_terms(*kappa_terms(b), 0.0)) == 0.0
    assert float(kappa_from_terms(*kappa_terms(b), 0.1)) == pytest.approx(1.0)


def test_shaping_starts_at_r():
    net = ShapingNet()
    theta = shaping_init(net, jax.random.PRNGKey(0))
    r = jnp.linspace(-3, 3, 7)
    np.testing.assert_array_equal(shaping_reward(net, theta, r, r * 0.5), r)


# ---- the dual variable -------------------------------------------------------------------------
def test_dual_step_rises_when_violated_and_falls_to_zero_when_slack():
    lam = jnp.float32(0.0)
    for _ in range(5):
        new = dual_step(lam, jc_hat=2.0, budget=1.0, step_size=0.5)
        assert new > lam
        lam = new
    for _ in range(50):
        lam = dual_step(lam, jc_hat=0.0, budget=1.0, step_size=0.5)
        assert lam >= 0
    assert float(lam) == 0.0


# ---- the triple loop on a probe task -----------------------------------------------------------
ENV = make_env("point_mass", delay=5, episode_length=10)
SCFG = SACConfig(num_envs=4, batch_size=32, grad_updates_per_step=1, buffer_size=1024,
                 learning_starts=32, total_env_steps=32 + 4 * 2 * 10 * 3, steps_per_chunk=10,
                 eval_episodes=2, hidden=(16, 16))


def _rhat(p, obs, act):
    return -jnp.linalg.norm(obs[..., 2:], axis=-1) * p


def _cost_left_half(p, obs, act):
    return (obs[..., 0] < 0).astype(jnp.float32) * p


def _ctx():
    agent = SAC(SCFG, ENV)
    ts = jax.jit(agent.init)(jax.random.PRNGKey(0), SACHParams())
    return ImproveContext(ts.params.actor, jnp.float32(1.0), jnp.float32(1.0))


CTX = None


def _run(variant, budget, traces=None, **kw):
    global CTX
    CTX = CTX or _ctx()
    imp = Improver(ImproveConfig(sac=SCFG, variant=variant, eval_critic_hidden=(16, 16), **kw),
                   ENV, _rhat, _cost_left_half,
                   trace_hook=None if traces is None else traces.append)
    hp = ImproveHParams(budget=budget, dual_lr=1.0)
    st0 = jax.jit(imp.init)(jax.random.PRNGKey(1), hp, CTX)
    st, m = jax.jit(imp.train)(jax.random.PRNGKey(1), hp, CTX)
    return imp, st0, st, m


def _constant_cost(p, obs, act):
    return jnp.ones(obs.shape[:-1]) * p


def test_constraint_only_keeps_r_theta_equal_r_lambda_rises_and_monte_carlo_jc_is_unbiased():
    # Constant cost 1 and no termination: every full episode costs sum_{t<10} gamma^t exactly.
    global CTX
    CTX = CTX or _ctx()
    imp = Improver(ImproveConfig(sac=SCFG, variant="constraint_only", eval_critic_hidden=(16, 16)),
                   ENV, _rhat, _constant_cost)
    hp = ImproveHParams(budget=0.0, dual_lr=1.0)
    st0 = jax.jit(imp.init)(jax.random.PRNGKey(1), hp, CTX)
    st, m = jax.jit(imp.train)(jax.random.PRNGKey(1), hp, CTX)
    # constraint only: theta never moves and r_theta = r.
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(st0.theta),
                                                     jax.tree_util.tree_leaves(st.theta),
                                                     strict=True))
    r = jnp.linspace(-1, 1, 5)
    np.testing.assert_array_equal(imp.shaped_reward(st.theta, r, r + 3.0), r)
    assert np.all(np.asarray(m["shaping_abs_minus_r"]) == 0.0)
    # Budget 0 under a cost paid at every step: J_c > b, so lambda keeps rising.
    lam = np.asarray(m["lambda"])
    assert lam[0] > 0 and np.all(np.diff(lam) > 0), lam
    # Monte-Carlo J_c: the pi_hat warm-up (8 vector steps) stops mid-episode, so the first episode
    # of the stage is partial: it must not count, and the EMA must not be pulled towards its 0
    # start.
    assert float(st0.trace.full.max()) == 0.0  # all envs are mid-episode after the warm-up
    exact = sum(SCFG.discount ** t for t in range(10))
    assert float(st.jc_mc_weight) > 0.9
    np.testing.assert_allclose(float(st.jc_mc), exact, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(m["jc_mc"]), exact, rtol=1e-5)


@pytest.mark.slow
def test_slack_constraint_keeps_lambda_at_zero():
    _, _, _, m = _run("utility", budget=1e6, jc_estimator="critic")
    assert np.all(np.asarray(m["lambda"]) == 0.0) and np.all(np.asarray(m["kappa"]) == 0.0)


def test_shaping_only_has_no_constraint_and_learns_theta():
    imp, st0, st, m = _run("shaping_only", budget=0.0)
    assert np.all(np.asarray(m["lambda"]) == 0.0) and np.all(np.asarray(m["cost_rate"]) == 0.0)
    changed = [not np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(st0.theta),
                                                         jax.tree_util.tree_leaves(st.theta),
                                                         strict=True)]
    assert any(changed)
    # the mean size of r_theta - r bounds its mean offset (and is what the offset can hide)
    size, offset = np.asarray(m["shaping_abs_minus_r"]), np.asarray(m["shaping_minus_r"])
    assert size[-1] > 0 and np.all(size >= np.abs(offset) - 1e-7)


@pytest.mark.slow
def test_shaping_without_diff_ignores_r_hat():
    imp, _, st, _ = _run("shaping_no_diff", budget=0.0)
    r = jnp.linspace(-1, 1, 5)
    np.testing.assert_array_equal(imp.shaped_reward(st.theta, r, r * 0.0),
                                  imp.shaped_reward(st.theta, r, r + 5.0))
    full = Improver(ImproveConfig(sac=SCFG, variant="utility"), ENV)
    assert not np.array_equal(full.shaped_reward(st.theta, r, r * 0.0),
                              full.shaped_reward(st.theta, r, r + 5.0))


def test_triple_loop_traced_once_over_chunks(tmp_path):
    global CTX
    CTX = CTX or _ctx()
    traces = []
    imp = Improver(ImproveConfig(sac=SCFG, eval_critic_hidden=(16, 16)), ENV, _rhat,
                   _cost_left_half, trace_hook=traces.append)
    hps = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (2,)),
                                 ImproveHParams(budget=0.1))
    ctxs = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), CTX)
    init = jax.jit(jax.vmap(imp.init))
    chunk = jax.jit(jax.vmap(imp.chunk), donate_argnums=(0,))
    _, recs, _ = run_chunks(init, chunk, imp.cfg.num_chunks, tmp_path, seed=0, seeds=2, hps=hps,
                            context=ctxs, progress=False)
    assert len(recs) == 2 * imp.cfg.num_chunks
    assert traces.count("chunk") == 1 and traces.count("init") == 1
    assert seed_keys(0, 2).shape == (2, 2)


def test_bad_improvement_budgets_raise():
    with pytest.raises(BudgetError, match="n_mid"):
        ImproveConfig(sac=SCFG.__class__(**{**SCFG.__dict__, "total_env_steps": 32 + 4 * 10 * 3})
                      ).validate()
    with pytest.raises(ValueError, match="variant"):
        ImproveConfig(sac=SCFG, variant="magic").validate()


def _init_only(variant, hp):
    global CTX
    CTX = CTX or _ctx()
    imp = Improver(ImproveConfig(sac=SCFG, variant=variant, eval_critic_hidden=(16, 16)),
                   ENV, _rhat, _cost_left_half)
    return imp, jax.jit(imp.init)(jax.random.PRNGKey(1), hp, CTX)


def test_the_inner_sac_starts_from_init_alpha_and_learns_it_from_there():
    """hp.sac.init_alpha (--improve-init-alpha): the stage's inner SAC starts at that
    temperature, not at 1, and the temperature is still learned (it moves in training)."""
    global CTX
    CTX = CTX or _ctx()
    imp = Improver(ImproveConfig(sac=SCFG, eval_critic_hidden=(16, 16)), ENV, _rhat,
                   _cost_left_half)
    alphas = {}
    for a in (1.0, 0.1):
        hp = ImproveHParams(budget=0.1, dual_lr=1.0, sac=SACHParams(init_alpha=a))
        st0 = jax.jit(imp.init)(jax.random.PRNGKey(1), hp, CTX)
        st, _ = jax.jit(imp.train)(jax.random.PRNGKey(1), hp, CTX)
        alphas[a] = float(jnp.exp(st0.sac.log_alpha)), float(jnp.exp(st.sac.log_alpha))
    assert alphas[1.0][0] == pytest.approx(1.0) and alphas[0.1][0] == pytest.approx(0.1)
    assert alphas[0.1][1] != pytest.approx(0.1, rel=1e-3)
    assert alphas[0.1][1] < alphas[1.0][1]


def test_critic_warmup_fits_the_critic_and_leaves_pi_hat_and_the_buffer_alone():
    """critic_warmup_updates > 0: after init the actor is still exactly pi_hat and the buffer
    the same pi_hat steps, while the SAC critic's soft Bellman residual on that buffer fell
    (against its moving target, so by a quarter here, not to 0)."""
    from utility_jax.agents.replay import buffer_sample
    from utility_jax.agents.sac import critic_loss

    global CTX
    CTX = CTX or _ctx()
    hp = ImproveHParams(budget=0.1, dual_lr=1.0)
    states = {}
    for n in (0, 200):
        imp = Improver(ImproveConfig(sac=SCFG, eval_critic_hidden=(16, 16),
                                     critic_warmup_updates=n), ENV, _rhat, _cost_left_half)
        states[n] = jax.jit(imp.init)(jax.random.PRNGKey(1), hp, CTX)
    cold, warm = states[0], states[200]
    for a, b in zip(jax.tree_util.tree_leaves(CTX.actor),
                    jax.tree_util.tree_leaves(warm.sac.actor), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree_util.tree_leaves(cold.buffer), jax.tree_util.tree_leaves(warm.buffer),
                    strict=True):
        np.testing.assert_array_equal(a, b)

    def residual(st):
        batch = buffer_sample(st.buffer, jax.random.PRNGKey(7), 256)
        reward, _ = imp.reward_and_cost(st.theta, st.lam, CTX, batch.obs, batch.action,
                                        batch.reward)
        return float(critic_loss(st.sac.critic, st.sac, imp.nets, batch,
                                 hp.sac.reward_scale * reward, jax.random.PRNGKey(8))[0])

    assert residual(warm) < 0.8 * residual(cold)  # 3.7 vs 5.0 when written


def test_hypergradient_sample_is_the_gradient_the_iteration_ascends():
    hp = ImproveHParams(budget=0.1, dual_lr=1.0)
    imp, st0 = _init_only("utility", hp)
    g = jax.jit(imp.hypergradient_sample)(st0, hp, CTX)
    st1, m, g_it = jax.jit(imp.iteration_with_gradient)(st0, hp, CTX)
    np.testing.assert_allclose(float(optax.global_norm(g)), float(m["theta_grad_norm"]), rtol=1e-5)
    for x, y in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_it), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-8)
    assert float(m["theta_grad_norm"]) > 0
    # Adam's first step from g moves every parameter by about -lr * sign(-g) = lr * sign(g).
    lr = float(hp.theta_lr)
    for x0, x1, gx in zip(jax.tree_util.tree_leaves(st0.theta), jax.tree_util.tree_leaves(st1.theta),
                          jax.tree_util.tree_leaves(g), strict=True):
        big = np.abs(np.asarray(gx)) > 1e-6
        np.testing.assert_allclose((np.asarray(x1) - np.asarray(x0))[big],
                                   lr * np.sign(np.asarray(gx))[big], rtol=1e-2, atol=1e-7)
    # A different key gives a different estimate (the estimator is stochastic) ...
    g2 = jax.jit(imp.hypergradient_sample)(st0._replace(key=jax.random.PRNGKey(7)), hp, CTX)
    assert not np.allclose(optax.global_norm(g), optax.global_norm(g2))
    # ... and constraint only has no hypergradient at all.
    imp_c, st0_c = _init_only("constraint_only", hp)
    g_c = jax.jit(imp_c.hypergradient_sample)(st0_c, hp, CTX)
    assert float(optax.global_norm(g_c)) == 0.0
