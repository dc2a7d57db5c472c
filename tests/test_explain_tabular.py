"""The deep low-level estimators on a finite MDP, against the exact tabular engine.

A random finite MDP (``utility_jax.tabular``) is wrapped as an env of the project (one-hot
observation, a 1-D action in [-1, 1] cut into A equal bins, sampled transitions), so the very same
functions that run on MJX -- demonstrations with snapshots, Monte-Carlo Q from restored states, the
Q_omega regression, the misleading level over candidate actions and the top-K -- run on it; the exact
Q^pi_r, l and top-K come from the tabular engine's linear solves.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from utility_jax.envs import make_env, register_task
from utility_jax.explain.demos import collect_demos, flatten_pairs
from utility_jax.explain.mc_q import (
    MCQConfig,
    MCQHParams,
    build_regression_set,
    fit_q,
    mc_returns,
    q_features,
    q_net_of,
)
from utility_jax.explain.misleading import MisleadingConfig, misleading_level
from utility_jax.tabular.evaluation import q_value
from utility_jax.tabular.mdp import random_mdp
from utility_jax.tabular.misleading import misleading_level as exact_misleading_level
from utility_jax.tabular.misleading import top_k_misleading

S, A, GAMMA, T = 6, 3, 0.9, 100
T_USE = 20  # only steps t < T_USE are compared: the time limit cuts at most gamma^80 / (1 - gamma)


class TabularEnv(Env):
    """A FiniteMDP as a Brax-protocol env: obs one-hot(s), action x in [-1, 1] -> bin a."""

    def __init__(self, mdp, backend="none"):
        self.mdp = mdp

    @property
    def observation_size(self):
        return S

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "jax"

    def reset(self, rng):
        k0, k = jax.random.split(rng)
        s = jax.random.categorical(k0, jnp.log(self.mdp.P0))
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state={"s": s, "key": k}, obs=jax.nn.one_hot(s, S), reward=zero,
                     done=zero, metrics={}, info={})

    def step(self, state, action):
        s, key = state.pipeline_state["s"], state.pipeline_state["key"]
        a = action_bin(action[0])
        key, k = jax.random.split(key)
        s2 = jax.random.categorical(k, jnp.log(self.mdp.P[s, a]))
        return state.replace(pipeline_state={"s": s2, "key": key}, obs=jax.nn.one_hot(s2, S),
                             reward=self.mdp.r[s, a].astype(jnp.float32),
                             done=jnp.zeros((), jnp.float32))


def rekey(state, key):
    """Fresh transition noise for a restored state (it lives in the task state here)."""
    return state.replace(pipeline_state={**state.pipeline_state, "key": key})


def action_bin(x):
    return jnp.clip(jnp.floor((x + 1.0) / 2.0 * A), 0, A - 1).astype(jnp.int32)


def bin_center(a):
    return -1.0 + (2.0 * a + 1.0) / A


def _setup():
    mdp = random_mdp(jax.random.PRNGKey(3), num_states=S, num_actions=A, gamma=GAMMA)
    register_task("tabular_explain_test", lambda backend="none", **kw: TabularEnv(mdp, backend),
                  overwrite=True)
    env = make_env("tabular_explain_test", delay=0, episode_length=T)
    logits = 1.5 * jax.random.normal(jax.random.PRNGKey(4), (S, A))
    logpi = jax.nn.log_softmax(logits, axis=-1)

    def policy_fn(lp, obs, key):
        s = jnp.argmax(obs, axis=-1)
        a = jax.random.categorical(key, lp[s], axis=-1)
        return bin_center(a)[..., None].astype(jnp.float32)

    return mdp, env, logpi, policy_fn


def test_monte_carlo_q_matches_the_exact_q():
    mdp, env, logpi, policy_fn = _setup()
    Q_exact, _ = q_value(mdp, jnp.exp(logpi), mdp.r)
    demos = jax.jit(lambda k: collect_demos(env, lambda o, k: policy_fn(logpi, o, k), k, 8))(
        jax.random.PRNGKey(0))
    s_of = np.asarray(jnp.argmax(demos.obs, -1))
    picks = []  # one early snapshot per state, all actions
    for s in range(S):
        where = np.argwhere((s_of == s) & (np.arange(T)[None] < T_USE))
        assert len(where), f"state {s} not visited early"
        j, t = where[0]
        picks += [(j, t, s, a) for a in range(A)]
    states = jax.tree_util.tree_map(lambda x: jnp.stack([x[j, t] for j, t, _, _ in picks]),
                                    demos.states)
    acts = jnp.array([[bin_center(a)] for *_, a in picks], jnp.float32)
    M = 1024
    ret = np.asarray(jax.jit(lambda k: mc_returns(env, policy_fn, logpi, states, acts, k, M, GAMMA,
                                                  "dense", rekey=rekey))(jax.random.PRNGKey(1)))
    for i, (_, t, s, a) in enumerate(picks):
        se = ret[i].std() / np.sqrt(M)
        trunc = GAMMA ** (T - t) * float(jnp.max(jnp.abs(mdp.r))) / (1 - GAMMA)
        assert abs(ret[i].mean() - float(Q_exact[s, a])) < 4 * se + trunc, (s, a, ret[i].mean(),
                                                                         float(Q_exact[s, a]))


def test_misleading_level_and_top_k_match_the_exact_ones():
    mdp, env, logpi, policy_fn = _setup()
    pi = jnp.exp(logpi)
    demos = jax.jit(lambda k: collect_demos(env, lambda o, k: policy_fn(logpi, o, k), k, 8))(
        jax.random.PRNGKey(0))
    early = (jnp.arange(T)[None] < T_USE).astype(jnp.float32)
    demos = demos._replace(valid=demos.valid * early)
    cfg = MCQConfig(num_states=128, demo_state_fraction=1.0, policy_actions=2, uniform_actions=6,
                    num_rollouts=32, q_hidden=(64, 64), q_steps=1500, q_batch=128,
                    discount=GAMMA, reward="dense")
    data = jax.jit(lambda k: build_regression_set(env, policy_fn, logpi, demos, k, cfg, rekey))(
        jax.random.PRNGKey(1))
    q_params, qm = jax.jit(lambda d, k: fit_q(d, k, cfg, MCQHParams(q_lr=3e-3)))(
        data, jax.random.PRNGKey(2))
    fl = flatten_pairs(demos)
    feat = q_features(env, demos.states, cfg).reshape(fl["obs"].shape[0], -1)
    mis = MisleadingConfig(top_k=4, policy_candidates=4, uniform_candidates=16, ascent_starts=0)
    lv = jax.jit(lambda k: misleading_level(q_net_of(cfg).apply, q_params, fl["obs"],
                                            fl["action"], feat, k, policy_fn, logpi, mis))(
        jax.random.PRNGKey(3))

    # Our per-step levels, averaged over the occurrences of each distinct (s, a) of D.
    s = np.asarray(jnp.argmax(fl["obs"], -1))
    a = np.asarray(action_bin(fl["action"][:, 0]))
    v = np.asarray(fl["valid"]) > 0
    ours = np.full((S, A), -np.inf)
    for si in range(S):
        for ai in range(A):
            sel = v & (s == si) & (a == ai)
            if sel.any():
                ours[si, ai] = np.asarray(lv.level)[sel].mean()
    visited = np.isfinite(ours)
    exact = np.asarray(exact_misleading_level(mdp, pi))
    corr = np.corrcoef(ours[visited], exact[visited])[0, 1]
    k = mis.top_k
    top_exact = top_k_misleading(jnp.asarray(exact), jnp.asarray(visited), k)
    exact_set = set(zip(np.asarray(top_exact.states).tolist(), np.asarray(top_exact.actions).tolist(),
                        strict=True))
    flat = np.where(visited, ours, -np.inf).reshape(-1)
    ours_set = {(int(i) // A, int(i) % A) for i in np.argsort(-flat)[:k]}
    overlap = len(exact_set & ours_set) / k
    print(f"\ntabular comparison: Q_omega held-out R^2 {float(qm['q_r2_heldout']):.3f} "
          f"(ceiling {float(qm['q_r2_ceiling_heldout']):.3f}), "
          f"corr(l, exact l) {corr:.3f}, top-{k} overlap {overlap:.2f} "
          f"({sorted(ours_set)} vs exact {sorted(exact_set)})")
    assert float(qm["q_r2_heldout"]) > float(qm["q_r2_ceiling_heldout"]) - 0.1
    assert corr > 0.9
    assert overlap >= 0.75
