"""RICE, SIL and LIR fine-tuning a PPO agent with PPO (issue 7; the original on-policy settings):
the common budget and evaluation, PPO's own iteration, the PPO SIL loss, the LIR meta-gradient
through one PPO policy update, RICE's critical-state restarts inside the rollout."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from trees import assert_trees_equal as _assert_trees_equal
from trees import trees_differ as _changed

from utility_jax.agents.common import clip_by_global_norm
from utility_jax.agents.ppo import PPO, PPOBatch, PPOConfig, PPOHParams, gae
from utility_jax.baselines import (
    BudgetConfig,
    IntrinsicReward,
    LIRConfig,
    RICEHParams,
    SILHParams,
    improve_with,
    make_improver,
    method_config,
    ppo_lookahead_objective,
    ppo_meta_gradient,
    ppo_sil_losses,
)
from utility_jax.baselines.lir import PPOMetaBatch, ppo_lookahead_policy
from utility_jax.baselines.sil import ppo_sil_update, sil_buffer_init, sil_insert
from utility_jax.envs import make_env

# Full suite only (`make test-all`): PPO mirrors of the SAC baseline tests (about 150 s of CI).
pytestmark = pytest.mark.slow

ENV = make_env("point_mass", delay=5, episode_length=20)
AGENT_CFG = PPOConfig(num_envs=4, unroll_length=10, num_minibatches=2, update_epochs=2,
                      iterations_per_chunk=2, total_env_steps=4 * 10 * 2 * 2, eval_episodes=4,
                      policy_hidden=(16, 16), value_hidden=(16, 16))
BUDGET = BudgetConfig(env_steps=4 * 10 * 2 * 2, sac=AGENT_CFG)
METHOD_HP = {"rice": RICEHParams(reset_prob=1.0)}
_RUNS: dict = {}


@pytest.fixture(scope="module")
def agent():
    ts, _ = jax.jit(PPO(AGENT_CFG, ENV).train)(jax.random.PRNGKey(0))
    return ts


def _run(method, agent_state, key=1):
    if (method, key) not in _RUNS:
        f = jax.jit(lambda s, k: improve_with(method, s, ENV, BUDGET, k,
                                              method_cfg=method_config(method, "tiny", "ppo"),
                                              method_hp=METHOD_HP.get(method)))
        _RUNS[method, key] = jax.device_get(f(agent_state, jax.random.PRNGKey(key)))
    return _RUNS[method, key]


@pytest.mark.parametrize("method", ["continued", "rice", "sil", "lir"])
def test_ppo_baselines_spend_the_budget_with_ppo_and_the_common_evaluation(agent, method):
    st, m = _run(method, agent)
    for path, v in jax.tree_util.tree_leaves_with_path(m):
        assert np.all(np.isfinite(np.asarray(v))), f"{method}: non-finite {path}"
    ch = m["chunks"]
    np.testing.assert_array_equal(ch["env_steps"], [80, 160])
    assert int(st.ts.env_steps) == int(agent.env_steps) + BUDGET.env_steps
    assert int(st.ts.step) == int(agent.step) + 4  # PPO iterations
    assert _changed(st.ts.params.policy, agent.params.policy)
    assert _changed(st.ts.params.value, agent.params.value)
    assert float(st.ts.obs_stats.count) == float(agent.obs_stats.count) + BUDGET.env_steps
    start = _run("continued", agent)[1]["start"]
    np.testing.assert_array_equal(m["start"]["eval_return"], start["eval_return"])
    if method == "rice":
        rcfg = method_config("rice", "tiny")
        assert int(m["final"]["explain_env_steps"]) == rcfg.mask.env_steps + rcfg.pool_size * 20
        starts = ch["critical_starts"].sum() * AGENT_CFG.iterations_per_chunk
        ends = ch["episode_ends"].sum() * AGENT_CFG.iterations_per_chunk
        assert ends >= 4 and starts == ends
        assert ch["rnd_raw_bonus"].min() > 0
    else:
        assert int(m["final"]["explain_env_steps"]) == 0
    if method == "sil":
        assert ch["sil_buffer_size"][-1] > 0
    if method == "lir":
        assert ch["r_in_std"][-1] > 0 and ch["meta_grad_norm"].min() > 0
        assert ch["extrinsic_critic_loss"].min() > 0


def test_ppo_continued_is_the_ppo_agent_continued(agent):
    imp = make_improver("continued", ENV, BUDGET)
    st, _ = imp.init(agent, jax.random.PRNGKey(5))
    got, _ = jax.jit(imp.chunk)(st)
    want, _ = jax.jit(PPO(AGENT_CFG, ENV).chunk)(st.ts)
    _assert_trees_equal(got.ts, want)


def test_rice_on_ppo_restarts_rollout_episodes_from_exact_critical_states(agent):
    imp = make_improver("rice", ENV, BUDGET, method_config("rice", "tiny", "ppo"))
    mhp = RICEHParams(reset_prob=1.0)
    st, _ = jax.jit(lambda k: imp.init(agent, k, None, mhp))(jax.random.PRNGKey(4))
    roll = jax.jit(lambda s, k: imp.ppo_rollout(s, k, mhp))
    restarts = 0
    for i in range(4):
        env_state, ro, pool, tracker, counts = roll(st, jax.random.PRNGKey(10 + i))
        done = np.asarray(ro.done) > 0
        assert float(counts[0]) == float(counts[1]) == done.sum()
        obs, pool_obs = np.asarray(ro.obs), np.asarray(pool.obs)
        steps = np.asarray(pool.step)
        for t, n in zip(*np.nonzero(done[:-1]), strict=True):
            # The next rollout step starts from a pool state (its observation, exactly).
            hit = np.flatnonzero(np.all(obs[t + 1, n] == pool_obs, axis=-1))
            assert hit.size > 0, (t, n)
            restarts += 1
        # Envs whose episode ended on the last step: the whole next state is a pool state.
        for n in np.flatnonzero(done[-1]):
            k = np.flatnonzero(np.all(np.asarray(env_state.obs[n]) == pool_obs, axis=-1))
            assert k.size > 0
            assert int(env_state.info["steps"][n]) == int(steps[k[0]])
            np.testing.assert_array_equal(env_state.info["delay_acc"][n],
                                          pool.state.info["delay_acc"][k[0]])
        st = st._replace(ts=st.ts._replace(env_state=env_state),
                         method=st.method._replace(pool=pool, tracker=tracker))
    assert restarts >= 2


def test_ppo_sil_loss_is_zero_where_the_return_is_not_above_v(agent):
    ppo = PPO(AGENT_CFG, ENV)
    params, stats = agent.params, agent.obs_stats
    k_o, k_u = jax.random.split(jax.random.PRNGKey(1))
    b = 32
    obs = jax.random.normal(k_o, (b, ENV.observation_size))
    u = 0.5 * jax.random.normal(k_u, (b, ENV.action_size))
    w = jnp.ones(b)
    v = ppo.value_net.apply(params.value, ppo.normalize(stats, obs))
    hp = SILHParams(adv_clip=100.0)

    @jax.jit
    def losses_and_grads(ret):
        f = lambda p: ppo_sil_losses(ppo, p, stats, obs, u, ret, w, hp, 1)
        a, c, adv = f(params)
        g = jax.grad(lambda p: sum(f(p)[:2]))(params)
        return a, c, adv, g

    a, c, adv, g = losses_and_grads(v - 0.5)
    assert float(a) == 0.0 and float(c) == 0.0 and float(jnp.abs(adv).max()) == 0.0
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g))
    h = b // 2
    ret = jnp.where(jnp.arange(b) < h, v + 0.3, v - 0.5)
    a, c, adv, g = losses_and_grads(ret)
    loc, scale = ppo.policy_net.apply(params.policy, ppo.normalize(stats, obs))
    nlogp = np.asarray(jnp.sum(0.5 * ((u - loc) / scale) ** 2 + jnp.log(scale)
                               + 0.5 * jnp.log(2 * jnp.pi), -1))
    np.testing.assert_allclose(adv[:h], 0.3, rtol=1e-5)
    np.testing.assert_allclose(a, np.sum(0.3 * nlogp[:h]) / h, rtol=1e-4)
    np.testing.assert_allclose(c, h * 0.5 * 0.3 ** 2 / h, rtol=1e-4)
    assert all(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(g.policy))

    # One SIL step with PPO's Adam state: rows above V move both networks.
    buf = sil_insert(sil_buffer_init(64, ENV.observation_size, ENV.action_size), obs, u, v + 1.0,
                     jnp.ones(b))
    p1, _, _, mm = jax.jit(lambda p, o, bb: ppo_sil_update(
        ppo, p, o, stats, bb, jax.random.PRNGKey(2), PPOHParams(), SILHParams(),
        method_config("sil", "tiny", "ppo")))(params, agent.opt, buf)
    assert float(mm["sil_actor_loss"]) > 0 and float(mm["sil_critic_loss"]) > 0
    assert _changed(p1.policy, params.policy) and _changed(p1.value, params.value)


def _f64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64)
                        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)


def test_ppo_lir_meta_gradient_equals_finite_difference_through_one_ppo_update(agent):
    ppo = PPO(AGENT_CFG, ENV)
    lcfg = LIRConfig(hidden=(8,))
    hp = PPOHParams(learning_rate=0.05)
    o, a = ENV.observation_size, ENV.action_size

    @jax.jit
    def make():
        ts = agent
        _, ro = ppo.rollout(ts.params, ts.obs_stats, ts.env_state, jax.random.PRNGKey(1))
        eta = IntrinsicReward(lcfg.hidden).init(jax.random.PRNGKey(6), jnp.zeros((1, o)),
                                                jnp.zeros((1, a)))
        eta = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(7), x.shape),
                           eta)
        x = ppo.normalize(ts.obs_stats, ro.obs)
        nx = ppo.normalize(ts.obs_stats, ro.next_obs)
        value, next_value = ppo.value_net.apply(ts.params.value, x), ppo.value_net.apply(
            ts.params.value, nx)
        adv_ex = jax.random.normal(jax.random.PRNGKey(9), value.shape)
        rows = jnp.arange(AGENT_CFG.minibatch_size)
        mb = PPOMetaBatch(ro, value, next_value, adv_ex, rows)
        # The agent's (non-fresh) Adam state, with a large learning rate for a clear signal.
        opt = ts.opt._replace(hyperparams={**ts.opt.hyperparams,
                                           "learning_rate": jnp.asarray(hp.learning_rate)})
        return ts.params, opt, ts.obs_stats, mb, eta

    with jax.enable_x64(True):
        params, opt, stats, mb, eta = _f64(make())
        key, w = jax.random.PRNGKey(3), 1.5
        j_fn = jax.jit(lambda e: ppo_lookahead_objective(e, lcfg, w, ppo, params, opt, stats, mb,
                                                         key, hp))
        _, g = jax.jit(lambda e: ppo_meta_gradient(e, lcfg, w, ppo, params, opt, stats, mb, key,
                                                   hp))(eta)
        leaves, tdef = jax.tree.flatten(eta)
        ks = jax.random.split(jax.random.PRNGKey(11), len(leaves))
        d = jax.tree.unflatten(tdef, [jax.random.normal(k, x.shape, jnp.float64)
                                      for k, x in zip(ks, leaves, strict=True)])
        eps = 1e-4
        plus = j_fn(jax.tree.map(lambda x, y: x + eps * y, eta, d))
        minus = j_fn(jax.tree.map(lambda x, y: x - eps * y, eta, d))
        fd = float((plus - minus) / (2 * eps))
        an = float(sum(jnp.vdot(x, y) for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(d),
                                                      strict=True)))
        print("PPO meta-gradient . d:", an, "finite difference:", fd)
        assert abs(fd) > 1e-6, "the tiny problem must have a non-trivial meta-gradient"
        np.testing.assert_allclose(an, fd, rtol=1e-4)
        assert all(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(g))

        # The look-ahead is one real PPO minibatch step (PPO's loss, clip and Adam) on the
        # mixed-reward advantages.
        pol1 = jax.jit(lambda e: ppo_lookahead_policy(e, lcfg, w, ppo, params, opt, stats, mb,
                                                      key, hp))(eta)
        ro = mb.rollout
        from utility_jax.baselines.lir import intrinsic_reward

        r = hp.reward_scale * (ro.reward + w * intrinsic_reward(lcfg, eta, ro.obs,
                                                                jnp.tanh(ro.u)))
        adv, target = gae(r, mb.value, mb.next_value, ro.terminated, ro.done,
                          AGENT_CFG.discount, hp.gae_lambda)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])[mb.rows]
        batch = PPOBatch(flat(ro.obs), flat(ro.u), flat(ro.log_prob), flat(adv), flat(target))
        grads, _ = jax.grad(ppo.loss, has_aux=True)(params, stats, batch, key, hp)
        grads, _ = clip_by_global_norm(grads, hp.max_grad_norm)
        upd, _ = optax.inject_hyperparams(optax.adam)(learning_rate=0.0).update(grads, opt, params)
        real = optax.apply_updates(params, upd).policy
        for x, y in zip(jax.tree.leaves(pol1), jax.tree.leaves(real), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_cli_runs_rice_sil_lir_on_a_ppo_agent_with_the_continued_budget(tmp_path):
    import json

    from utility_jax import run

    argv = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
            "--no-progress", "--out", str(tmp_path), "--name", "p", "--agent-algo", "ppo",
            "--methods", "sac", "rice", "sil", "lir"]
    d = run.main(argv)
    rep = json.loads((d / "report.json").read_text())
    assert set(rep["final_returns"]) == {"PPO agent", "PPO continued", "RICE", "SIL", "LIR"}
    agent_steps = json.loads((d / "config.json").read_text())["agent"]["total_env_steps"]

    def last(sub):
        recs = [json.loads(x) for x in (d / sub / "metrics.jsonl").read_text().splitlines()]
        return max(recs, key=lambda r: r["chunk"])

    budget = last("continued")["env_steps"] - agent_steps
    assert budget == rep["baseline_env_steps"] > 0
    for sub in ("rice", "sil", "lir"):
        assert last(sub)["env_steps"] == budget, sub
