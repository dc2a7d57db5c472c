"""Demonstrations and the Monte-Carlo Q of a fixed policy: analytic and independent references,
determinism of restored rollouts, and the Q_omega regression."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.envs import ACTION_TARGET, index_state, make_env, restore
from utility_jax.explain.demos import collect_demos
from utility_jax.explain.mc_q import MCQConfig, MCQHParams, build_regression_set, fit_q, mc_returns

GAMMA = 0.9


def _zero_policy(params, obs, key):
    return jnp.zeros(obs.shape[:-1] + (1,))


def test_demos_record_first_episode_and_snapshots_restart_exactly():
    env = make_env("probe_onestep", delay=0, episode_length=4)
    d = jax.jit(lambda k: collect_demos(env, lambda o, k: jnp.zeros((o.shape[0], 1)), k, 3))(
        jax.random.PRNGKey(0))
    assert d.obs.shape == (3, 4, 2) and d.action.shape == (3, 4, 1)
    # Every episode of probe_onestep ends after its first step: only t = 0 belongs to D.
    np.testing.assert_array_equal(np.asarray(d.valid), [[1, 0, 0, 0]] * 3)
    np.testing.assert_allclose(np.asarray(d.returns()), [1.0, 1.0, 1.0])

    env = make_env("point_mass", delay=3, episode_length=7)
    pol = lambda o, k: jax.random.uniform(k, (o.shape[0], 2), minval=-1.0, maxval=1.0)
    d = jax.jit(lambda k: collect_demos(env, pol, k, 2))(jax.random.PRNGKey(1))
    assert np.all(np.asarray(d.valid) == 1.0)
    np.testing.assert_array_equal(np.asarray(d.step), [list(range(7))] * 2)
    # Delayed and dense returns of a whole episode agree.
    np.testing.assert_allclose(np.asarray(d.reward.sum(1)), np.asarray(d.returns()), rtol=1e-5)
    # The snapshot before step t, stepped with a_t, reproduces the recorded transition exactly.
    for j, t in [(0, 0), (1, 4), (0, 6)]:
        s = restore(index_state(index_state(d.states, j), t))
        nxt = jax.jit(env.step)(s, d.action[j, t])
        np.testing.assert_array_equal(np.asarray(nxt.info["next_obs"]), np.asarray(d.next_obs[j, t]))
        assert float(nxt.reward) == float(d.reward[j, t])


def _analytic_delayed_q(t: int, T: int, delay: int, gamma: float) -> float:
    """Q of probe_constant (reward 1 each step) from step t of an episode, on the delayed reward,
    including what the accumulator holds at t: payout at step j (0-based) when (j + 1) % delay == 0
    or j + 1 == T, of the number of steps since the previous payout."""
    q, last = 0.0, 0
    for j in range(T):
        if (j + 1) % delay == 0 or j + 1 == T:
            if j >= t:
                q += gamma ** (j - t) * (j + 1 - last)
            last = j + 1
    return q


def test_mc_q_matches_analytic_values_on_probe_constant():
    T, delay = 10, 3
    env = make_env("probe_constant", delay=delay, episode_length=T)
    d = jax.jit(lambda k: collect_demos(env, lambda o, k: jnp.zeros((o.shape[0], 1)), k, 1))(
        jax.random.PRNGKey(0))
    states = index_state(d.states, 0)  # the T states of the one trajectory, t = 0..T-1
    acts = jnp.zeros((T, 1))
    run = jax.jit(lambda k, reward: mc_returns(env, _zero_policy, None, states, acts, k, 2, GAMMA,
                                               reward), static_argnums=1)
    delayed = np.asarray(run(jax.random.PRNGKey(1), "delayed"))
    dense = np.asarray(run(jax.random.PRNGKey(1), "dense"))
    want_delayed = [_analytic_delayed_q(t, T, delay, GAMMA) for t in range(T)]
    want_dense = [(1 - GAMMA ** (T - t)) / (1 - GAMMA) for t in range(T)]
    np.testing.assert_allclose(delayed, np.repeat(np.array(want_delayed)[:, None], 2, 1), rtol=1e-5)
    np.testing.assert_allclose(dense, np.repeat(np.array(want_dense)[:, None], 2, 1), rtol=1e-5)
    # The rollouts stop at the episode end: no reward of the auto-reset episode leaks in.
    assert delayed[-1, 0] == 1.0


def _noisy_greedy(params, obs, key):
    """A fixed stochastic point_mass policy: towards the goal plus Gaussian noise."""
    a = jnp.clip(obs[..., 2:] / 0.2, -1.0, 1.0) * params
    return jnp.clip(a + 0.5 * jax.random.normal(key, a.shape), -1.0, 1.0)


def _numpy_reference_q(p0, a0, steps, gamma, n, seed, gain):
    """Independent long-rollout reference of point_mass's dense Q (numpy, n rollouts)."""
    rng = np.random.default_rng(seed)
    goal = np.array([0.5, 0.5])
    p = np.repeat(p0[None], n, 0).astype(np.float64)
    ret = np.zeros(n)
    for k in range(steps):
        if k == 0:
            a = np.repeat(a0[None], n, 0)
        else:
            a = np.clip(np.clip((goal - p) / 0.2, -1, 1) * gain + 0.5 * rng.normal(size=p.shape),
                        -1, 1)
        p = np.clip(p + 0.2 * a, -1, 1)
        ret += gamma ** k * -np.linalg.norm(p - goal, axis=1)
    return ret.mean(), ret.std() / np.sqrt(n)


def test_mc_q_of_stochastic_policy_matches_independent_long_rollouts():
    T = 12
    env = make_env("point_mass", delay=0, episode_length=T)
    d = jax.jit(lambda k: collect_demos(env, lambda o, k: _noisy_greedy(0.5, o, k), k, 2))(
        jax.random.PRNGKey(3))
    idx = [(0, 0), (0, 5), (1, 9)]
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x[j, t] for j, t in idx]), d.states)
    acts = jnp.array([[1.0, -1.0], [0.3, 0.2], [-0.5, 0.9]])
    M = 2048
    q = jax.jit(lambda k: mc_returns(env, _noisy_greedy, 0.5, states, acts, k, M, GAMMA,
                                     "dense"))(jax.random.PRNGKey(4))
    q = np.asarray(q)
    for i, (j, t) in enumerate(idx):
        p0 = np.asarray(d.states.pipeline_state["pos"][j, t])
        ref, ref_se = _numpy_reference_q(p0, np.asarray(acts[i]), T - t, GAMMA, 20000, i, 0.5)
        se = np.hypot(q[i].std() / np.sqrt(M), ref_se)
        assert abs(q[i].mean() - ref) < 4 * se + 1e-4, (i, q[i].mean(), ref, se)


def test_restored_rollouts_are_deterministic_given_the_key():
    T = 8
    env = make_env("point_mass", delay=3, episode_length=T)
    d = jax.jit(lambda k: collect_demos(env, lambda o, k: _noisy_greedy(1.0, o, k), k, 1))(
        jax.random.PRNGKey(0))
    states = index_state(d.states, 0)
    acts = d.action[0]
    run = jax.jit(lambda k, b: mc_returns(env, _noisy_greedy, 1.0, states, acts, k, 3, GAMMA,
                                          rollout_batch=b), static_argnums=1)
    a = np.asarray(run(jax.random.PRNGKey(7), 0))
    b = np.asarray(run(jax.random.PRNGKey(7), 0))
    c = np.asarray(run(jax.random.PRNGKey(8), 0))
    sliced = np.asarray(run(jax.random.PRNGKey(7), 5))  # 24 rollouts in slices of 5 (padded)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, sliced)
    assert not np.allclose(a, c)
    # The M rollouts of one pair differ from each other (own policy noise per rollout).
    assert np.all(np.std(a[:-1], axis=1) > 0)


def test_q_regression_fits_probe_action_with_high_heldout_r2():
    env = make_env("probe_action", delay=0, episode_length=1)
    target = jnp.asarray(ACTION_TARGET)
    pol_fn = lambda p, o, k: jax.random.uniform(k, o.shape[:-1] + (2,), minval=-1.0, maxval=1.0)
    d = jax.jit(lambda k: collect_demos(env, lambda o, k: pol_fn(None, o, k), k, 64))(
        jax.random.PRNGKey(0))
    cfg = MCQConfig(num_states=64, demo_state_fraction=1.0, policy_actions=1, uniform_actions=6,
                    num_rollouts=1, q_hidden=(32, 32), q_steps=1500, q_batch=128,
                    heldout_fraction=0.25)
    data = jax.jit(lambda k: build_regression_set(env, pol_fn, None, d, k, cfg))(
        jax.random.PRNGKey(1))
    want = -jnp.sum(jnp.square(data.action - target), -1)
    np.testing.assert_allclose(np.asarray(data.target), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(data.heldout.mean()) == 0.25 and float(data.from_demo.min()) == 1.0
    _, m = jax.jit(lambda d, k: fit_q(d, k, cfg, MCQHParams(q_lr=3e-3)))(data, jax.random.PRNGKey(2))
    assert float(m["q_r2_heldout"]) > 0.95, m
    assert float(m["q_r2_ceiling_heldout"]) == 1.0  # deterministic targets: no Monte-Carlo noise


def _noisy_set(key, n_states=64, per_state=8, noise=1.0):
    """A synthetic regression set: Q = sin(3 s) + a, targets with Monte-Carlo-like noise."""
    from utility_jax.explain.mc_q import RegressionSet

    k1, k2, k3, k4 = jax.random.split(key, 4)
    s = jnp.repeat(jax.random.uniform(k1, (n_states, 2), minval=-1, maxval=1), per_state, 0)
    a = jax.random.uniform(k2, (n_states * per_state, 1), minval=-1, maxval=1)
    q = jnp.sin(3 * s[:, 0]) + a[:, 0]
    ret = (q + noise * jax.random.normal(k3, q.shape))[:, None]
    sid = jnp.repeat(jnp.arange(n_states, dtype=jnp.int32), per_state)
    held = (sid >= n_states - n_states // 4).astype(jnp.float32)
    return RegressionSet(obs=s, action=a, feat=jnp.zeros((q.shape[0], 1)), returns=ret,
                         weight=jnp.ones_like(q), state_id=sid, heldout=held,
                         from_demo=jnp.ones_like(q)), q, k4


def test_early_stopping_beats_overfitting_and_never_looks_at_the_heldout_states():
    data, q_true, k = _noisy_set(jax.random.PRNGKey(0))
    base = dict(num_states=64, q_hidden=(128, 128), q_steps=3000, q_batch=64,
                heldout_fraction=0.25, q_ensemble=1)
    fit = lambda cfg: jax.jit(lambda d, kk: fit_q(d, kk, cfg, MCQHParams(q_lr=3e-3)))
    es_cfg = MCQConfig(**base, validation_fraction=0.2, eval_every=50)
    full_cfg = MCQConfig(**base, validation_fraction=0.0)
    q_es, m_es = fit(es_cfg)(data, k)
    q_full, m_full = fit(full_cfg)(data, k)
    from utility_jax.explain.mc_q import QNet

    net = QNet((128, 128))
    held = np.asarray(data.heldout) > 0
    err = lambda qp: float(np.mean((np.asarray(net.apply(qp, data.obs, data.action, data.feat))
                                    - np.asarray(q_true))[held] ** 2))
    # 3000 steps on 48 noisy states overfit: the stopped fit is closer to the true Q off-sample.
    assert int(m_es["q_best_step"]) < 3000 and int(m_full["q_best_step"]) == 3000
    assert err(q_es) < 0.8 * err(q_full), (err(q_es), err(q_full))
    assert float(m_es["q_r2_heldout"]) > float(m_full["q_r2_heldout"])
    # The held-out targets play no part in the fit: replacing them changes nothing.
    other = data._replace(returns=jnp.where(data.heldout[:, None] > 0, 1e3, data.returns))
    q_other, _ = fit(es_cfg)(other, k)
    for x, y in zip(jax.tree_util.tree_leaves(q_es), jax.tree_util.tree_leaves(q_other),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Bad early-stopping settings are refused.
    import pytest

    with pytest.raises(ValueError, match="validation_fraction"):
        MCQConfig(validation_fraction=0.9).validate()
    with pytest.raises(ValueError, match="eval_every"):
        MCQConfig(q_steps=10, eval_every=20).validate()
