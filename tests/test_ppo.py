"""PPO base agent: GAE against a plain-Python reference, rollout wiring, learning, sweeps, resume."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.agents.algos import actor_params, make_agent, policy_fn, run_agent
from utility_jax.agents.ppo import (
    PPO,
    PPOConfig,
    PPOHParams,
    gae,
    obs_normalize,
    obs_stats_init,
    obs_stats_update,
)
from utility_jax.agents.runner import compile_sweep, run_chunks
from utility_jax.agents.train import sweep_hparams
from utility_jax.checkpoint import latest_checkpoint
from utility_jax.envs import make_env
from utility_jax.errors import BudgetError


def _cfg(**kw) -> PPOConfig:
    base = dict(num_envs=8, unroll_length=10, num_minibatches=4, update_epochs=2,
                iterations_per_chunk=2, total_env_steps=8 * 10 * 2 * 2, eval_episodes=4,
                policy_hidden=(16, 16), value_hidden=(16, 16))
    base.update(kw)
    return PPOConfig(**base)


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def _reference_gae(r, v, v_boot, terminated, truncated, gamma, lam):
    """Loops over time. v_boot[t, n] is V of the true next observation; it is used only where the
    episode was truncated at t or at the rollout's last step, else V(s_{t+1}) = v[t + 1]."""
    T, N = r.shape
    adv = np.zeros((T, N))
    for n in range(N):
        nxt = 0.0
        for t in reversed(range(T)):
            if terminated[t, n]:
                a = r[t, n] - v[t, n]
            elif truncated[t, n]:
                a = r[t, n] + gamma * v_boot[t, n] - v[t, n]
            else:
                v_next = v[t + 1, n] if t + 1 < T else v_boot[t, n]
                a = r[t, n] + gamma * v_next - v[t, n] + gamma * lam * nxt
            adv[t, n] = a
            nxt = a
    return adv


def test_gae_matches_python_reference_with_truncation_and_termination():
    rng = np.random.default_rng(0)
    T, N, gamma, lam = 13, 6, 0.9, 0.8
    r, v, v_boot = (rng.normal(size=(T, N)) for _ in range(3))
    u = rng.uniform(size=(T, N))
    terminated = (u < 0.12).astype(np.float32)
    truncated = ((u >= 0.12) & (u < 0.25)).astype(np.float32)
    done = terminated + truncated
    assert terminated.sum() > 3 and truncated.sum() > 3
    # What the learner is given: V(s'_t) of the true next observation at every step, which is
    # V(s_{t+1}) whenever the episode goes on (garbage where it terminated: must be ignored).
    next_value = np.where(done > 0, v_boot, np.concatenate([v[1:], v_boot[-1:]]))
    next_value = np.where(terminated > 0, 1e3, next_value)
    adv, target = gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(next_value),
                      jnp.asarray(terminated), jnp.asarray(done), gamma, lam)
    ref = _reference_gae(r, v, v_boot, terminated, truncated, gamma, lam)
    np.testing.assert_allclose(adv, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(target, ref + v, rtol=1e-5, atol=1e-5)
    # The data make the distinction matter: treating truncations as terminations (no bootstrap)
    # gives other advantages.
    wrong, _ = gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(next_value), jnp.asarray(done),
                   jnp.asarray(done), gamma, lam)
    assert np.abs(np.asarray(wrong) - ref).max() > 0.1


def test_rollout_advantages_bootstrap_true_next_obs_at_time_limit():
    # Episodes of 7 steps inside a rollout of 16: truncations mid-rollout (true next obs kept).
    env = make_env("point_mass", delay=3, episode_length=7)
    shift = lambda p, o, a, no, r: r - p
    ppo = PPO(_cfg(unroll_length=16, total_env_steps=8 * 16 * 2), env, reward_fn=shift)
    hp = PPOHParams(gae_lambda=0.9, reward_scale=2.0)
    ts = ppo.init(jax.random.PRNGKey(0), hp)
    _, ro = ppo.rollout(ts.params, ts.obs_stats, ts.env_state, jax.random.PRNGKey(1))
    stats = obs_stats_update(ts.obs_stats, ro.obs)
    reward, adv, _ = ppo.advantages(ts.params.value, stats, ro, hp, jnp.float32(0.5))
    done = np.asarray(ro.done)
    assert done.sum() == 2 * 8 and np.asarray(ro.terminated).sum() == 0
    # The rollout is consistent: s'_t == s_{t+1} unless the episode ended at t, where it is not.
    cont = np.asarray(ro.next_obs[:-1]) == np.asarray(ro.obs[1:])
    assert cont[done[:-1] == 0].all() and not cont[done[:-1] == 1].all(-1).any()
    # reward_fn and reward_scale are applied to the rollout's ground-truth rewards.
    np.testing.assert_allclose(reward, 2.0 * (np.asarray(ro.reward) - 0.5), rtol=1e-6)
    V = lambda o: np.asarray(ppo.value_net.apply(ts.params.value, ppo.normalize(stats, o)))
    ref = _reference_gae(np.asarray(reward), V(ro.obs), V(ro.next_obs),
                         np.asarray(ro.terminated), done, ppo.cfg.discount, 0.9)
    np.testing.assert_allclose(adv, ref, rtol=1e-4, atol=1e-5)


def test_gae_does_not_bootstrap_terminations():
    env = make_env("probe_onestep", delay=0, episode_length=5)
    ppo = PPO(_cfg(), env)
    ts = ppo.init(jax.random.PRNGKey(0))
    _, ro = ppo.rollout(ts.params, ts.obs_stats, ts.env_state, jax.random.PRNGKey(1))
    assert np.asarray(ro.terminated).all()
    _, adv, target = ppo.advantages(ts.params.value, ts.obs_stats, ro, PPOHParams())
    np.testing.assert_allclose(target, 1.0, rtol=1e-6)  # the reward alone: Q = 1


def test_running_obs_stats_match_numpy():
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(5, 7, 3)).astype(np.float32) for _ in range(4)]
    stats = obs_stats_init(3)
    np.testing.assert_allclose(obs_normalize(stats, batches[0]), batches[0])  # identity at first
    for b in batches:
        stats = obs_stats_update(stats, jnp.asarray(b))
    allx = np.concatenate([b.reshape(-1, 3) for b in batches])
    assert float(stats.count) == allx.shape[0]
    np.testing.assert_allclose(stats.mean, allx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.m2 / stats.count, allx.var(0), rtol=1e-4)
    z = obs_normalize(stats, jnp.asarray(allx))
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1.0, rtol=1e-4)


@pytest.mark.slow
def test_ppo_learns_point_mass():
    # Random policy about -25 per 25-step episode, greedy to goal about -2; half-way is -13.4.
    env = make_env("point_mass", delay=0, episode_length=25)
    cfg = PPOConfig(num_envs=32, unroll_length=25, num_minibatches=4, update_epochs=4,
                    iterations_per_chunk=10, total_env_steps=32 * 25 * 10 * 2, eval_episodes=32,
                    policy_hidden=(32, 32), value_hidden=(64, 64))
    _, m = jax.jit(PPO(cfg, env).train)(jax.random.PRNGKey(0), PPOHParams(learning_rate=1e-3))
    ev = np.asarray(m["eval_return"])
    assert ev[-1] > -13.0, ev
    assert np.all(np.asarray(m["env_steps"]) == 32 * 25 * 10 * np.arange(1, 3))


@pytest.mark.slow
def test_seed_alone_equals_seed_in_vmapped_sweep():
    env = make_env("point_mass", delay=5, episode_length=10)
    ppo = PPO(_cfg(), env)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(3)])
    hps = sweep_hparams(PPOHParams(), 3)
    sweep_ts, sweep_m = jax.jit(jax.vmap(ppo.train))(keys, hps)
    alone_ts, alone_m = jax.jit(ppo.train)(keys[1], PPOHParams())
    seed1 = jax.tree_util.tree_map(lambda x: x[1], (sweep_ts.params, sweep_ts.obs_stats))
    leaves = zip(jax.tree_util.tree_leaves(seed1),
                 jax.tree_util.tree_leaves((alone_ts.params, alone_ts.obs_stats)), strict=True)
    for x, y in leaves:
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sweep_m["eval_return"][1], alone_m["eval_return"], rtol=1e-4)
    # The seeds really differ.
    assert not np.allclose(sweep_m["eval_return"][0], sweep_m["eval_return"][1])


@pytest.mark.slow
def test_resume_after_interruption_is_bit_identical(tmp_path):
    # run_chunks with one compiled (init, chunk) pair for the three runs: the uninterrupted run,
    # the run stopped after 1 of 3 chunks, and its resumption from the checkpoint.
    traces = []
    env = make_env("point_mass", delay=5, episode_length=10)
    ppo = PPO(_cfg(total_env_steps=8 * 10 * 2 * 3), env, trace_hook=traces.append)
    init, chunk = compile_sweep(ppo)
    hps = sweep_hparams(PPOHParams(), 2)
    # Committed like a restored checkpoint, so the resumed run reuses the compiled chunk.
    start = lambda k, h, c: jax.device_put(init(k, h), jax.devices()[0])
    run = lambda d, **kw: run_chunks(start, chunk, ppo.cfg.num_chunks,
                                     tmp_path / d, seed=0, seeds=2, hps=hps, progress=False, **kw)
    full, _, _ = run("full")
    assert traces.count("chunk") == 1 and traces.count("init") == 1  # compiled once per stage
    run("cut", stop_after_chunks=1)
    assert latest_checkpoint(tmp_path / "cut" / "checkpoints").name == "00000001"
    resumed, recs, _ = run("cut")
    assert {r["chunk"] for r in recs} == {1, 2}
    assert _leaves_equal(full, resumed)
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 3 * 2
    assert traces.count("chunk") == 1
    # The black-box policy of the trained state acts in [-1, 1].
    actor = jax.tree_util.tree_map(lambda x: x[0], actor_params(ppo, resumed))
    a = policy_fn(ppo)(actor, jnp.ones((3, env.observation_size)), jax.random.PRNGKey(0))
    assert a.shape == (3, env.action_size) and float(jnp.abs(a).max()) <= 1.0


def test_run_agent_entry_point(tmp_path):
    # The generic host loop for any --agent-algo (run_sac's equivalent), on a one-chunk budget.
    env = make_env("point_mass", delay=5, episode_length=10)
    ppo = make_agent("ppo", env, _cfg(), reward_fn=lambda p, o, a, no, r: r - p,
                     total_env_steps=8 * 10 * 2)
    _, recs, _ = run_agent(ppo, tmp_path, seeds=2, reward_params=jnp.float32(0.5),
                           progress=False)
    assert [r["env_steps"] for r in recs] == [160.0, 160.0] and "eval_return" in recs[0]
    for r in recs:  # reward_params reach reward_fn (broadcast over seeds)
        assert r["train_reward"] == pytest.approx(r["env_reward"] - 0.5, abs=1e-5)
    assert latest_checkpoint(tmp_path / "checkpoints").name == "00000001"
    with pytest.raises(ValueError, match="unknown agent algorithm"):
        make_agent("dqn", env)


def test_impossible_budgets_raise():
    with pytest.raises(BudgetError, match="num_minibatches=5"):
        _cfg(num_minibatches=6).validate()   # 80 rows: 5 is the nearest divisor
    with pytest.raises(BudgetError, match="total_env_steps=320"):
        _cfg(total_env_steps=300).validate()
    with pytest.raises(BudgetError, match="activation"):
        _cfg(activation="gelu?").validate()
    with pytest.raises(BudgetError, match="update_epochs"):
        _cfg(update_epochs=0).validate()
