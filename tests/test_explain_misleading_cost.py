"""Misleading level and top-K set C; the cost on C and the J_c estimator."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.agents.networks import MLP
from utility_jax.explain.cost import CostConfig, CostHParams, cost_fn, cost_return, make_cost
from utility_jax.explain.misleading import (
    MisleadingConfig,
    MisleadingHParams,
    misleading_level,
    top_k_pairs,
)

TARGET = jnp.array([0.5, -0.3])


def _uniform_policy(params, obs, key):
    return jax.random.uniform(key, obs.shape[:-1] + (2,), minval=-1.0, maxval=1.0)


def test_level_is_nonnegative_and_top_k_is_sorted_and_maximal():
    key = jax.random.PRNGKey(0)
    n, O = 60, 3
    obs = jax.random.normal(key, (n, O))
    act = jax.random.uniform(jax.random.PRNGKey(1), (n, 2), minval=-1.0, maxval=1.0)
    feat = jnp.zeros((n, 1))
    mlp = MLP((16, 16), 1)
    params = mlp.init(jax.random.PRNGKey(2), jnp.zeros((1, O + 2 + 1)))
    q_apply = lambda p, o, a, f: mlp.apply(p, jnp.concatenate([o, a, f], -1))[..., 0]
    cfg = MisleadingConfig(top_k=7, policy_candidates=4, uniform_candidates=8, ascent_starts=2,
                           ascent_steps=5)
    lv = jax.jit(lambda k: misleading_level(q_apply, params, obs, act, feat, k, _uniform_policy,
                                            None, cfg))(jax.random.PRNGKey(3))
    level = np.asarray(lv.level)
    assert np.all(level >= 0.0)
    np.testing.assert_allclose(level, np.asarray(lv.q_best - lv.q_action), rtol=1e-6)
    # The best candidate's Q is what Q_omega gives at it.
    np.testing.assert_allclose(np.asarray(q_apply(params, obs, lv.best_action, feat)),
                               np.asarray(lv.q_best), rtol=1e-4, atol=1e-5)
    assert np.all(np.abs(np.asarray(lv.best_action)) <= 1.0)

    valid = jnp.ones(n).at[jnp.array([3, 10, 11])].set(0.0)
    pairs = top_k_pairs(lv, obs, act, valid, 10, cfg.top_k)
    pl = np.asarray(pairs.level)
    assert np.all(np.diff(pl) <= 0)  # sorted, most misleading first
    chosen = set(np.asarray(pairs.index).tolist())
    assert not chosen & {3, 10, 11}  # invalid steps are never chosen
    others = [level[i] for i in range(n) if i not in chosen and valid[i] > 0]
    assert pl.min() >= max(others)
    np.testing.assert_array_equal(np.asarray(pairs.traj), np.asarray(pairs.index) // 10)
    np.testing.assert_array_equal(np.asarray(pairs.step), np.asarray(pairs.index) % 10)
    np.testing.assert_allclose(np.asarray(pairs.obs), np.asarray(obs)[np.asarray(pairs.index)])
    # Fewer valid pairs than K: the extra entries are flagged.
    few = top_k_pairs(lv, obs, act, jnp.zeros(n).at[:4].set(1.0), 10, cfg.top_k)
    np.testing.assert_array_equal(np.asarray(few.ok), [1, 1, 1, 1, 0, 0, 0])


def test_pairs_scored_in_batches_give_the_levels_of_all_at_once():
    # lax.map over batches of 7 of 60 pairs (a remainder of 4): the same levels, Q values and
    # best actions as one batch, and no buffer over one batch's pairs x candidates.
    n, O = 60, 3
    obs = jax.random.normal(jax.random.PRNGKey(0), (n, O))
    act = jax.random.uniform(jax.random.PRNGKey(1), (n, 2), minval=-1.0, maxval=1.0)
    feat = jax.random.normal(jax.random.PRNGKey(4), (n, 1))
    mlp = MLP((16, 16), 1)
    params = mlp.init(jax.random.PRNGKey(2), jnp.zeros((1, O + 2 + 1)))
    q_apply = lambda p, o, a, f: mlp.apply(p, jnp.concatenate([o, a, f], -1))[..., 0]
    base = dict(top_k=5, policy_candidates=4, uniform_candidates=8, ascent_starts=2,
                ascent_steps=5)

    def levels(pair_batch):
        cfg = MisleadingConfig(pair_batch=pair_batch, **base)
        return jax.jit(lambda k: misleading_level(q_apply, params, obs, act, feat, k,
                                                  _uniform_policy, None, cfg))(
            jax.random.PRNGKey(3))

    whole, batched = levels(0), levels(7)
    for name in ("level", "q_action", "q_best", "best_action"):
        np.testing.assert_allclose(np.asarray(getattr(batched, name)),
                                   np.asarray(getattr(whole, name)), rtol=1e-5, atol=1e-6,
                                   err_msg=name)
    # The batched program holds no [n, candidates, hidden] activation.
    cfg7 = MisleadingConfig(pair_batch=7, **base)
    hlo = jax.jit(lambda k: misleading_level(q_apply, params, obs, act, feat, k, _uniform_policy,
                                             None, cfg7)).lower(jax.random.PRNGKey(3)).as_text()
    assert not re.search(r"tensor<60x(1x)?13x16x", hlo)
    assert re.search(r"tensor<7x(1x)?13x16x", hlo)
    with pytest.raises(ValueError, match="must be >= 0"):
        MisleadingConfig(pair_batch=-1).validate()


def test_level_with_known_q_finds_the_best_action():
    # Q(s, a) = -|a - TARGET|^2: l(s, a) = |a - TARGET|^2 and the best a' is TARGET.
    n = 16
    obs = jnp.ones((n, 2))
    act = jax.random.uniform(jax.random.PRNGKey(0), (n, 2), minval=-1.0, maxval=1.0)
    q_apply = lambda p, o, a, f: -jnp.sum(jnp.square(a - TARGET), -1)
    cfg = MisleadingConfig(top_k=3, policy_candidates=0, uniform_candidates=16, ascent_starts=2,
                           ascent_steps=40)
    lv = misleading_level(q_apply, None, obs, act, jnp.zeros((n, 0)), jax.random.PRNGKey(1),
                          _uniform_policy, None, cfg, MisleadingHParams(ascent_step_size=0.02))
    np.testing.assert_allclose(np.asarray(lv.level),
                               np.asarray(jnp.sum(jnp.square(act - TARGET), -1)), atol=2e-3)
    np.testing.assert_allclose(np.asarray(lv.best_action), np.tile(np.asarray(TARGET), (n, 1)),
                               atol=0.03)
    # Without the gradient ascent the uniform candidates alone are worse.
    lv0 = misleading_level(q_apply, None, obs, act, jnp.zeros((n, 0)), jax.random.PRNGKey(1),
                           _uniform_policy, None, cfg.__class__(top_k=3, policy_candidates=0,
                                                                uniform_candidates=16,
                                                                ascent_starts=0))
    assert float(jnp.mean(lv0.q_best)) < float(jnp.mean(lv.q_best))


def _demo_set(key, n=200):
    k1, k2 = jax.random.split(key)
    obs = jax.random.normal(k1, (n, 5)) * jnp.array([1.0, 2.0, 0.5, 3.0, 1.0])
    act = jnp.tanh(jax.random.normal(k2, (n, 2)))
    return obs, act


def test_cost_is_c_max_at_C_zero_far_away_and_bandwidth_follows_the_rule():
    obs, act = _demo_set(jax.random.PRNGKey(0))
    valid = jnp.ones(obs.shape[0])
    idx = jnp.array([5, 17, 42])
    hp = CostHParams(c_max=2.5, bandwidth_scale=1.0, min_bandwidth=0.0, cutoff=0.1)
    cp = make_cost(obs[idx], act[idx], jnp.ones(3), obs, act, valid, CostConfig(), hp)
    c_at = np.asarray(cost_fn(cp, obs[idx], act[idx]))
    np.testing.assert_allclose(c_at, 2.5, rtol=1e-6)
    c_far = np.asarray(cost_fn(cp, obs[idx] + 100.0, act[idx]))
    np.testing.assert_array_equal(c_far, 0.0)
    c_all = np.asarray(cost_fn(cp, obs, act))
    assert np.all((c_all == 0.0) | ((c_all >= 0.1 * 2.5 - 1e-6) & (c_all <= 2.5 + 1e-6)))
    assert 0 < np.mean(c_all > 0) < 0.25  # near C only: about 10 pairs per bump

    # Bandwidth: the support ends at the median over C of the distance to its 10th nearest other
    # demonstrated pair, in the block-balanced normalised metric (numpy brute force).
    x = np.concatenate([np.asarray(obs), np.asarray(act)], 1)
    z = (x - x.mean(0)) / x.std(0)
    w = np.concatenate([np.full(5, 1 / 5), np.full(2, 1 / 2)])
    d = np.sqrt((((z[np.asarray(idx)][:, None] - z[None]) ** 2) * w).sum(-1))
    want = np.median(np.sort(d, axis=1)[:, 10]) / np.sqrt(2 * np.log(10.0))
    np.testing.assert_allclose(float(cp.bandwidth), want, rtol=1e-4)
    # A pair's own action matters as much as its state: another action at the same state is cheap.
    c_other = np.asarray(cost_fn(cp, obs[idx], -act[idx]))
    assert np.all(c_other < c_at)

    # Repeated identical pairs: the floor keeps the bandwidth positive.
    rep_obs, rep_act = jnp.ones((50, 5)), jnp.zeros((50, 2))
    cp2 = make_cost(rep_obs[:1], rep_act[:1], jnp.ones(1), rep_obs, rep_act, jnp.ones(50))
    np.testing.assert_allclose(float(cp2.bandwidth), CostHParams().min_bandwidth, rtol=1e-6)


def test_fixed_action_scale_widens_the_support_of_a_nearly_constant_agent():
    # An agent whose actions barely vary (std 0.01): with D's std the cost is 0 a small action
    # change away; with the action space's scale (1/sqrt(3)) the same change stays inside.
    obs, _ = _demo_set(jax.random.PRNGKey(2))
    act = 0.3 + 0.01 * jax.random.normal(jax.random.PRNGKey(3), (obs.shape[0], 2))
    valid = jnp.ones(obs.shape[0])
    idx = jnp.array([5, 17, 42])
    data = make_cost(obs[idx], act[idx], jnp.ones(3), obs, act, valid)
    space = make_cost(obs[idx], act[idx], jnp.ones(3), obs, act, valid,
                      CostConfig(action_scale="space"))
    np.testing.assert_allclose(np.asarray(space.std[5:]), 1.0 / np.sqrt(3.0), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(space.std[:5]), np.asarray(data.std[:5]))
    moved = act[idx] + 0.2
    assert np.all(np.asarray(cost_fn(data, obs[idx], moved)) == 0.0)
    assert np.all(np.asarray(cost_fn(space, obs[idx], moved)) > 0.0)
    np.testing.assert_allclose(np.asarray(cost_fn(space, obs[idx], act[idx])), 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="action_scale"):
        make_cost(obs[idx], act[idx], jnp.ones(3), obs, act, valid, CostConfig(action_scale="x"))


def test_cost_return_estimates_discounted_cost_of_episodes_and_streams():
    obs, act = _demo_set(jax.random.PRNGKey(1))
    cp = make_cost(obs[:1], act[:1], jnp.ones(1), obs, act, jnp.ones(obs.shape[0]))
    T, gamma = 6, 0.9
    # Two episodes sitting on the pair of C (cost c_max every step) and one far from it.
    ep_obs = jnp.stack([jnp.repeat(obs[:1], T, 0)] * 2 + [jnp.repeat(obs[:1] + 50.0, T, 0)])
    ep_act = jnp.stack([jnp.repeat(act[:1], T, 0)] * 3)
    steps = jnp.tile(jnp.arange(T), (3, 1))
    want = (2.0 / 3.0) * sum(gamma ** t for t in range(T))
    np.testing.assert_allclose(float(cost_return(cp, ep_obs, ep_act, steps, gamma)), want, rtol=1e-5)
    # The same steps as one auto-reset stream (episodes back to back) give the same estimate.
    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    np.testing.assert_allclose(
        float(cost_return(cp, flat(ep_obs), flat(ep_act), flat(steps), gamma)), want, rtol=1e-5)
    # Invalid steps are ignored.
    valid = jnp.ones((3, T)).at[2].set(0.0)
    np.testing.assert_allclose(float(cost_return(cp, ep_obs, ep_act, steps, gamma, valid)),
                               sum(gamma ** t for t in range(T)), rtol=1e-5)
