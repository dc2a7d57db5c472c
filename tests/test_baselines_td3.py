"""RICE, SIL and LIR fine-tuning a TD3 agent with TD3 (issue 7): the common budget and evaluation,
TD3's own update, the TD3 SIL loss, the LIR meta-gradient through one TD3 update, RICE's exact
critical-state restarts, seed sweeps, checkpoints, and the CLI's method check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from trees import assert_trees_equal as _assert_trees_equal
from trees import trees_differ as _changed

from utility_jax.agents.replay import Transition
from utility_jax.agents.td3 import TD3, TD3Config, TD3HParams, make_nets, td3_init, td3_update
from utility_jax.baselines import (
    BudgetConfig,
    IntrinsicReward,
    LIRConfig,
    RICEHParams,
    SILHParams,
    TD3Learner,
    improve_with,
    make_improver,
    method_config,
    mixed_reward_fn,
    supported_algos,
    td3_lookahead_objective,
    td3_meta_gradient,
    td3_sil_losses,
    td3_sil_value,
)
from utility_jax.baselines.lir import td3_lookahead_update
from utility_jax.baselines.rice import KEEP_LIVE_INFO, critical_rollout
from utility_jax.baselines.sil import sil_buffer_init, sil_insert, td3_sil_update
from utility_jax.checkpoint import restore_checkpoint, save_checkpoint
from utility_jax.envs import index_state, make_env
from utility_jax.pipeline import check_methods

# Full suite only (`make test-all`): TD3 mirrors of the SAC baseline tests (about 300 s of CI).
pytestmark = pytest.mark.slow

ENV = make_env("point_mass", delay=5, episode_length=20)
AGENT_CFG = TD3Config(num_envs=4, batch_size=32, grad_updates_per_step=2, buffer_size=2048,
                      learning_starts=64, total_env_steps=64 + 4 * 20, steps_per_chunk=20,
                      eval_episodes=4, hidden=(32, 32))
BUDGET = BudgetConfig(env_steps=4 * 20 * 2, sac=AGENT_CFG)
METHOD_HP = {"rice": RICEHParams(reset_prob=1.0)}  # every episode after the first restarts
_RUNS: dict = {}


@pytest.fixture(scope="module")
def agent():
    ts, _ = jax.jit(TD3(AGENT_CFG, ENV).train)(jax.random.PRNGKey(0))
    return ts


def _run(method, agent_state, key=1):
    if (method, key) not in _RUNS:
        f = jax.jit(lambda s, k: improve_with(method, s, ENV, BUDGET, k,
                                              method_cfg=method_config(method, "tiny", "td3"),
                                              method_hp=METHOD_HP.get(method)))
        _RUNS[method, key] = jax.device_get(f(agent_state, jax.random.PRNGKey(key)))
    return _RUNS[method, key]


@pytest.mark.parametrize("method", ["continued", "rice", "sil", "lir"])
def test_td3_baselines_spend_the_budget_with_td3_and_the_common_evaluation(agent, method):
    st, m = _run(method, agent)
    for path, v in jax.tree_util.tree_leaves_with_path(m):
        assert np.all(np.isfinite(np.asarray(v))), f"{method}: non-finite {path}"
    ch = m["chunks"]
    np.testing.assert_array_equal(ch["env_steps"], [80, 160])
    assert int(m["final"]["env_steps"]) == BUDGET.env_steps
    assert int(st.ts.env_steps) == int(agent.env_steps) + BUDGET.env_steps
    # TD3's own schedule: G updates per vector step, counted by the state (policy delay).
    n_steps = BUDGET.env_steps // AGENT_CFG.num_envs
    assert int(st.ts.updates) == int(agent.updates) + n_steps * AGENT_CFG.grad_updates_per_step
    assert int(st.ts.buffer.size) == min(int(agent.buffer.size) + BUDGET.env_steps,
                                         st.ts.buffer.capacity)  # the agent's buffer, continued
    for part in ("actor", "critic", "target_actor", "target_critic"):
        assert _changed(getattr(st.ts.params, part), getattr(agent.params, part)), part
    # The same evaluation protocol: the agent's start evaluation is identical for every method.
    start = _run("continued", agent)[1]["start"]
    np.testing.assert_array_equal(m["start"]["eval_return"], start["eval_return"])
    if method == "rice":
        rcfg = method_config("rice", "tiny")
        assert int(m["final"]["explain_env_steps"]) == rcfg.mask.env_steps + rcfg.pool_size * 20
        starts = ch["critical_starts"].sum() * AGENT_CFG.steps_per_chunk
        ends = ch["episode_ends"].sum() * AGENT_CFG.steps_per_chunk
        assert ends >= 4 and starts == ends  # reset_prob = 1: every new episode is a critical one
        assert ch["rnd_raw_bonus"].min() > 0
    else:
        assert int(m["final"]["explain_env_steps"]) == 0
    if method == "sil":
        assert ch["sil_buffer_size"][-1] > 0
    if method == "lir":
        assert ch["r_in_std"][-1] > 0 and ch["meta_grad_norm"].min() > 0


def test_td3_continued_is_the_td3_agent_continued_and_the_learner_is_td3s_train_step(agent):
    imp = make_improver("continued", ENV, BUDGET)
    st, _ = imp.init(agent, jax.random.PRNGKey(5))
    got, _ = jax.jit(imp.chunk)(st)
    want, _ = jax.jit(TD3(AGENT_CFG, ENV).chunk)(st.ts)
    _assert_trees_equal(got.ts, want)

    # The learner's act_and_step + learn (what RICE, SIL and LIR build on) is TD3.train_step.
    learner, hp = TD3Learner(AGENT_CFG, ENV), TD3HParams()

    def step(ts):
        key, k_act, k_upd = jax.random.split(ts.key, 3)
        _, _, nxt, buffer = learner.act_and_step(ts, k_act, hp)
        ts1, _, _ = learner.learn(ts, buffer, k_upd, hp)
        return ts1._replace(buffer=buffer, env_state=nxt, key=key, step=ts.step + 1,
                            env_steps=ts.env_steps + AGENT_CFG.num_envs)

    ts = st.ts
    _assert_trees_equal(jax.jit(step)(ts), jax.jit(lambda t: TD3(AGENT_CFG, ENV).train_step(
        t, hp)[0])(ts))


def _td3_problem(b=32, dtype=jnp.float32):
    nets = make_nets(3, 2, (16, 16))
    params, opt = td3_init(nets, jax.random.PRNGKey(0), 3, TD3HParams())
    k_o, k_a = jax.random.split(jax.random.PRNGKey(1))
    obs = jax.random.normal(k_o, (b, 3))
    act = jax.random.uniform(k_a, (b, 2), minval=-0.9, maxval=0.9)
    return nets, params, opt, obs, act


def test_td3_sil_loss_is_zero_where_the_return_is_not_above_q():
    nets, params, _, obs, act = _td3_problem()
    hp, w = SILHParams(adv_clip=100.0), jnp.ones(obs.shape[0])
    value = td3_sil_value(nets, params, obs)
    np.testing.assert_allclose(value, nets.critic.apply(
        params.critic, obs, nets.actor.apply(params.actor, obs)).min(-1), rtol=1e-6)
    q = nets.critic.apply(params.critic, obs, act)

    @jax.jit
    def losses_and_grads(ret):
        f = lambda a, c: td3_sil_losses(a, c, nets, obs, act, ret, w, value, hp, 1)
        (a, c, adv) = f(params.actor, params.critic)
        ga, gc = jax.grad(lambda a, c: sum(f(a, c)[:2]), argnums=(0, 1))(params.actor,
                                                                          params.critic)
        return a, c, adv, ga, gc

    low = jnp.minimum(value, q.min(-1)) - 0.5  # R <= V and R <= Q_i everywhere
    a, c, adv, ga, gc = losses_and_grads(low)
    assert float(a) == 0.0 and float(c) == 0.0 and float(jnp.abs(adv).max()) == 0.0
    for g in jax.tree.leaves((ga, gc)):
        assert float(jnp.abs(g).max()) == 0.0

    # R above V and Q on half the rows: exactly the documented terms on that half.
    high = jnp.maximum(value, q.max(-1)) + 0.3
    half = jnp.arange(obs.shape[0]) < obs.shape[0] // 2
    a, c, adv, ga, gc = losses_and_grads(jnp.where(half, high, low))
    h = obs.shape[0] // 2
    mu = nets.actor.apply(params.actor, obs)
    bc = 0.5 * np.sum(np.square(np.asarray(mu - act)), axis=-1)
    d = np.asarray(high - value)
    np.testing.assert_allclose(adv[:h], d[:h], rtol=1e-5)
    np.testing.assert_allclose(a, np.sum(d[:h] * bc[:h]) / h, rtol=1e-5)
    np.testing.assert_allclose(c, np.sum(0.5 * np.square(np.asarray(high[:h, None] - q[:h])))
                               / h, rtol=1e-5)
    assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(ga))
    # The actor term pulls mu(s) toward the replayed action: one small step lowers ||mu - a||.
    a1 = jax.tree.map(lambda p, g: p - 1e-2 * g, params.actor, ga)
    mu1 = nets.actor.apply(a1, obs)
    assert float(jnp.sum(jnp.square(mu1 - act)[:h])) < float(jnp.sum(jnp.square(mu - act)[:h]))

    # One SIL update with TD3's Adam states: rows above Q move actor and critic; targets stay.
    nets, params, opt, obs, act = _td3_problem()
    buf = sil_buffer_init(64, 3, 2)
    buf = sil_insert(buf, obs, act, jnp.maximum(value, q.max(-1)) + 1.0, jnp.ones(obs.shape[0]))
    cfg = method_config("sil", "tiny", "td3")
    p1, o1, b1, mm = jax.jit(lambda p, o, b: td3_sil_update(nets, p, o, b, jax.random.PRNGKey(2),
                                                            SILHParams(), cfg))(params, opt, buf)
    assert float(mm["sil_valid_frac"]) == 1.0 and float(mm["sil_actor_loss"]) > 0
    assert _changed(p1.actor, params.actor) and _changed(p1.critic, params.critic)
    _assert_trees_equal(p1.target_actor, params.target_actor)
    _assert_trees_equal(p1.target_critic, params.target_critic)


def _f64(tree):
    return jax.tree.map(lambda x: x.astype(jnp.float64)
                        if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)


def test_td3_lir_meta_gradient_equals_finite_difference_through_one_td3_update():
    O, A, B = 3, 2, 16
    nets = make_nets(O, A, (8, 8))
    hp = TD3HParams(actor_lr=0.05, critic_lr=0.05)
    lcfg = LIRConfig(hidden=(8,))

    @jax.jit
    def make():
        params, opt = td3_init(nets, jax.random.PRNGKey(0), O, hp)
        other, _ = td3_init(nets, jax.random.PRNGKey(1), O, hp)  # targets differ from online
        params = params._replace(target_actor=other.actor, target_critic=other.critic)
        adam = optax.inject_hyperparams(optax.adam)(learning_rate=0.0)
        for i in range(3):  # non-fresh Adam moments, as after some training
            for name in ("actor", "critic"):
                p, k = getattr(params, name), jax.random.PRNGKey(10 + i)
                g = jax.tree.map(lambda x, k=k: 0.05 * jax.random.normal(k, x.shape), p)
                _, o = adam.update(g, getattr(opt, name), p)
                opt = opt._replace(**{name: o})
        q_ex, _ = td3_init(nets, jax.random.PRNGKey(5), O, hp)
        eta = IntrinsicReward(lcfg.hidden).init(jax.random.PRNGKey(6), jnp.zeros((1, O)),
                                                jnp.zeros((1, A)))
        eta = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(7), x.shape),
                           eta)
        k = jax.random.split(jax.random.PRNGKey(8), 4)
        batch = Transition(jax.random.normal(k[0], (B, O)),
                           jax.random.uniform(k[1], (B, A), minval=-0.9, maxval=0.9),
                           jax.random.normal(k[2], (B,)), jax.random.normal(k[3], (B, O)),
                           (jnp.arange(B) % 4 != 0).astype(jnp.float32))
        return params, opt, q_ex.critic, batch, eta

    with jax.enable_x64(True):
        params, opt, q_ex, batch, eta = _f64(make())
        key, w = jax.random.PRNGKey(3), 1.5
        j_fn = jax.jit(lambda e: td3_lookahead_objective(e, lcfg, w, nets, params, opt, q_ex,
                                                         batch, key, hp))
        _, g = jax.jit(lambda e: td3_meta_gradient(e, lcfg, w, nets, params, opt, q_ex, batch,
                                                   key, hp))(eta)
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
        print("TD3 meta-gradient . d:", an, "finite difference:", fd)
        assert abs(fd) > 1e-6, "the tiny problem must have a non-trivial meta-gradient"
        np.testing.assert_allclose(an, fd, rtol=1e-4)
        assert all(float(jnp.abs(x).max()) > 0 for x in jax.tree.leaves(g))

        # The look-ahead is TD3's real delayed update on r + w * r_in (same key, Adam states).
        k_update, _ = jax.random.split(key)
        critic1, actor1 = jax.jit(lambda e: td3_lookahead_update(e, lcfg, w, nets, params, opt,
                                                                 batch, k_update, hp))(eta)
        real = jax.jit(lambda e: td3_update(nets, params, opt, batch, k_update, hp, 0,
                                            mixed_reward_fn(lcfg), (e, w), True)[0])(eta)
        for x, y in zip(jax.tree.leaves((critic1, actor1)),
                        jax.tree.leaves((real.critic, real.actor)), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-10)


def test_rice_on_td3_stores_and_restores_exactly_the_critical_state(agent):
    # The critical state of a rollout of the TD3 agent's deterministic policy is exactly the
    # state it visited.
    td3 = TD3(AGENT_CFG, ENV)
    mcfg = method_config("rice", "tiny").mask
    from utility_jax.baselines.mask_net import importance, mask_init

    mask = mask_init(jax.random.PRNGKey(1), ENV.observation_size, mcfg).mask
    n, key = 5, jax.random.PRNGKey(2)
    pool = jax.jit(lambda k: critical_rollout(ENV, td3, agent.params.actor, mask, k, n, mcfg))(key)
    s0 = jax.vmap(ENV.reset)(jax.random.split(jax.random.split(key)[0], n))

    def body(s, _):
        return jax.vmap(ENV.step)(s, td3.act(agent.params.actor, s.obs, deterministic=True)), s

    _, traj = jax.lax.scan(body, s0, None, length=ENV.episode_length)
    best_t = np.argmax(np.asarray(importance(mcfg, mask, traj.obs)), axis=0)
    np.testing.assert_array_equal(np.asarray(pool.step), best_t)
    for i in range(n):
        _assert_trees_equal(index_state(pool.state, i), index_state(index_state(traj, best_t[i]), i))
    np.testing.assert_allclose(pool.action, td3.act(agent.params.actor, pool.obs,
                                                    deterministic=True), atol=1e-6)

    # In RICE's TD3 train steps (reset_prob = 1) every env whose episode ended starts from a pool
    # state restored exactly (all leaves but the fresh auto-reset key and the live bookkeeping).
    imp = make_improver("rice", ENV, BUDGET, method_config("rice", "tiny", "td3"))
    mhp = RICEHParams(reset_prob=1.0)
    st, _ = jax.jit(lambda k: imp.init(agent, k, None, mhp))(jax.random.PRNGKey(4))
    step = jax.jit(lambda s: imp.train_step(s, TD3HParams(), mhp))
    skip = {"rng", *KEEP_LIVE_INFO}
    restarts = 0
    for _ in range(30):
        before = st.ts.env_state
        st, m = step(st)
        ended = np.asarray(before.info["steps"]) == ENV.episode_length - 1
        assert int(m["critical_starts"]) == int(ended.sum())
        pool = st.method.pool
        for i in np.flatnonzero(ended):
            row = index_state(st.ts.env_state, int(i))
            leaves = {jax.tree_util.keystr(p): np.asarray(x)
                      for p, x in jax.tree_util.tree_leaves_with_path(row)
                      if not any(f"'{k}'" in jax.tree_util.keystr(p) for k in skip)}
            matches = []
            for k in range(int(pool.size)):
                cand = index_state(pool.state, k)
                c = {jax.tree_util.keystr(p): np.asarray(x)
                     for p, x in jax.tree_util.tree_leaves_with_path(cand)
                     if not any(f"'{kk}'" in jax.tree_util.keystr(p) for kk in skip)}
                matches.append(all(np.array_equal(leaves[p], c[p]) for p in leaves))
            assert any(matches), f"env {i} did not restart from a pool state"
            restarts += 1
    assert restarts >= 4


def test_td3_seed_sweep_by_vmap_and_checkpoint_round_trip(agent, tmp_path):
    keys = jnp.stack([jax.random.PRNGKey(1), jax.random.PRNGKey(2)])
    agents = jax.tree.map(lambda x: jnp.stack([x, x]), agent)
    f = jax.jit(jax.vmap(lambda s, k: improve_with("lir", s, ENV, BUDGET, k,
                                                   method_cfg=method_config("lir", "tiny"))))
    st, m = jax.device_get(f(agents, keys))
    single = _run("lir", agent, key=1)[1]
    np.testing.assert_allclose(m["chunks"]["eval_return"][0], single["chunks"]["eval_return"],
                               rtol=1e-4, atol=1e-3)
    assert not np.array_equal(m["chunks"]["eval_return"][0], m["chunks"]["eval_return"][1])
    # The improvement state (TD3 state + LIR's) is a checkpointable pytree.
    path = save_checkpoint(tmp_path, 1, st, {"chunks_done": 2})
    back = restore_checkpoint(path, jax.eval_shape(lambda: st))
    _assert_trees_equal(back, st)


def test_check_methods_accepts_the_td3_and_ppo_baselines_and_refuses_the_rest():
    for algo in ("td3", "ppo"):
        assert check_methods(["sac", "rice", "sil", "lir", "utility"], algo) == (
            "sac", "rice", "sil", "lir", "utility")
        with pytest.raises(ValueError, match=f"not for a {algo.upper()} agent.*--agent-algo sac"):
            check_methods(["rice", "rice-constraint"], algo)
    assert check_methods(["rice-constraint"], "sac") == ("rice-constraint",)
    with pytest.raises(ValueError, match="unknown method"):
        check_methods(["rice-td3"], "td3")
    for m in ("rice", "sil", "lir", "continued"):
        assert supported_algos(m) == ("sac", "td3", "ppo")
    with pytest.raises(ValueError, match="unknown improvement method"):
        make_improver("nope", ENV, BUDGET)


@pytest.mark.slow
def test_cli_runs_rice_sil_lir_on_a_td3_agent_with_the_continued_budget(tmp_path):
    import json

    from utility_jax import run

    argv = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
            "--no-progress", "--out", str(tmp_path), "--name", "t", "--agent-algo", "td3",
            "--methods", "sac", "rice", "sil", "lir"]
    d = run.main(argv)
    rep = json.loads((d / "report.json").read_text())
    assert set(rep["final_returns"]) == {"TD3 agent", "TD3 continued", "RICE", "SIL", "LIR"}
    agent_steps = json.loads((d / "config.json").read_text())["agent"]["total_env_steps"]

    def last(sub):
        recs = [json.loads(x) for x in (d / sub / "metrics.jsonl").read_text().splitlines()]
        return max(recs, key=lambda r: r["chunk"])

    budget = last("continued")["env_steps"] - agent_steps  # TD3 continued counts from the agent
    assert budget == rep["baseline_env_steps"] > 0
    for sub in ("rice", "sil", "lir"):
        assert last(sub)["env_steps"] == budget, sub
        assert (d / sub / "checkpoints").is_dir()
    run.main(["--resume", str(d), "--no-progress"])  # resumes from the checkpoints, reruns nothing
    assert json.loads((d / "report.json").read_text())["final_returns"] == rep["final_returns"]
