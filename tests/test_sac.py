"""SAC core: probes with known values, learning, resume, seed sweeps, tracing, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.agents.networks import tanh_gaussian_log_prob, tanh_gaussian_log_prob_of_action
from utility_jax.agents.replay import buffer_init, buffer_insert, buffer_sample
from utility_jax.agents.runner import run_sac
from utility_jax.agents.sac import SACHParams, policy_mode
from utility_jax.agents.train import SAC, SACConfig, make_train, sweep_hparams
from utility_jax.checkpoint import latest_checkpoint, restore_checkpoint, save_checkpoint
from utility_jax.envs import ACTION_TARGET, make_env
from utility_jax.errors import BudgetError, CheckpointError

# Tiny temperature, frozen: the soft values then equal the plain ones to ~1e-3.
NO_ENTROPY = SACHParams(init_alpha=1e-4, alpha_lr=0.0, critic_lr=1e-3, actor_lr=1e-3)


def _cfg(**kw) -> SACConfig:
    base = dict(num_envs=4, batch_size=64, grad_updates_per_step=2, buffer_size=2048,
                learning_starts=64, total_env_steps=64 + 4 * 50 * 4, steps_per_chunk=50,
                eval_episodes=2, hidden=(32, 32))
    base.update(kw)
    return SACConfig(**base)


def _q(sac, ts, obs, act):
    return sac.nets.critic.apply(ts.params.critic, obs, act)


def test_replay_ring_overwrites_oldest():
    buf = buffer_init(5, {"x": jnp.zeros(())})
    for start in (0, 3, 6):
        buf = buffer_insert(buf, {"x": jnp.arange(start, start + 3, dtype=jnp.float32)})
    # 9 rows written into 5 slots: rows 4..8 survive, the ring position is 9 % 5.
    assert int(buf.size) == 5 and int(buf.pos) == 4
    assert sorted(np.asarray(buf.data["x"]).tolist()) == [4, 5, 6, 7, 8]
    s = buffer_sample(buf, jax.random.PRNGKey(0), 1000)["x"]
    assert set(np.asarray(s).tolist()) == {4, 5, 6, 7, 8}


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean, log_std = jnp.array([0.3, -0.2]), jnp.array([-0.5, 0.1])
    u = jnp.array([0.7, -1.1])
    normal = jax.scipy.stats.norm.logpdf(u, mean, jnp.exp(log_std)).sum()
    expected = normal - jnp.log(1 - jnp.tanh(u) ** 2).sum()
    np.testing.assert_allclose(tanh_gaussian_log_prob(mean, log_std, u), expected, rtol=1e-5)
    np.testing.assert_allclose(tanh_gaussian_log_prob_of_action(mean, log_std, jnp.tanh(u)),
                               expected, rtol=1e-4)


def test_probe_one_step_value():
    env = make_env("probe_onestep", delay=0, episode_length=5)
    sac = SAC(_cfg(), env)
    ts, _ = jax.jit(sac.train)(jax.random.PRNGKey(0), NO_ENTROPY)
    obs = jnp.ones((8, 2))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (8, env.action_size), minval=-1, maxval=1)
    np.testing.assert_allclose(_q(sac, ts, obs, acts), 1.0, atol=0.05)


def test_probe_constant_reward_bootstraps_truncation():
    # Reward 1 forever, episodes truncated at 10 steps: with bootstrapping Q = 1/(1-gamma) = 5,
    # whereas treating truncation as termination would give at most 1 + 0.8 + ... < 5.
    env = make_env("probe_constant", delay=0, episode_length=10)
    sac = SAC(_cfg(discount=0.8, tau=0.05, total_env_steps=64 + 4 * 50 * 8), env)
    ts, _ = jax.jit(sac.train)(jax.random.PRNGKey(0), NO_ENTROPY)
    q = _q(sac, ts, jnp.ones((4, 2)), jnp.zeros((4, env.action_size)))
    np.testing.assert_allclose(q, 5.0, rtol=0.05)


def test_probe_action_dependent_reward_finds_optimal_action():
    env = make_env("probe_action", delay=0, episode_length=5)
    sac = SAC(_cfg(total_env_steps=64 + 4 * 50 * 8), env)
    ts, _ = jax.jit(sac.train)(jax.random.PRNGKey(0), NO_ENTROPY)
    a = policy_mode(sac.nets, ts.params.actor, jnp.ones((1, 2)))[0]
    np.testing.assert_allclose(a, jnp.asarray(ACTION_TARGET), atol=0.1)
    # Q is the reward -||a - a*||^2 itself (one-step episodes).
    probe = jnp.asarray([[0.0] * env.action_size, list(ACTION_TARGET)])
    np.testing.assert_allclose(_q(sac, ts, jnp.ones((2, 2)), probe).mean(-1),
                               -jnp.sum((probe - jnp.asarray(ACTION_TARGET)) ** 2, -1), atol=0.05)


@pytest.mark.slow
def test_sac_learns_point_mass():
    # Random policy: about -29 per episode of 25 steps; greedy to goal: about -2.4.
    env = make_env("point_mass", delay=0, episode_length=25)
    cfg = _cfg(num_envs=8, total_env_steps=64 + 8 * 100 * 6, steps_per_chunk=100,
               grad_updates_per_step=2, batch_size=128, buffer_size=8192, eval_episodes=16,
               hidden=(64, 64))
    _, m = jax.jit(make_train(cfg, env))(jax.random.PRNGKey(0), SACHParams(actor_lr=1e-3,
                                                                            critic_lr=1e-3))
    assert float(m["eval_return"][-1]) > -10.0, m["eval_return"]


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def test_seed_alone_equals_seed_in_vmapped_sweep():
    env = make_env("point_mass", delay=5, episode_length=10)
    sac = SAC(_cfg(steps_per_chunk=10, total_env_steps=64 + 4 * 10 * 2), env)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(3)])
    hps = sweep_hparams(SACHParams(), 3)
    sweep_ts, sweep_m = jax.jit(jax.vmap(sac.train))(keys, hps)
    alone_ts, alone_m = jax.jit(sac.train)(keys[1], SACHParams())
    seed1 = jax.tree_util.tree_map(lambda x: x[1], sweep_ts.params)
    leaves = zip(jax.tree_util.tree_leaves(seed1), jax.tree_util.tree_leaves(alone_ts.params),
                 strict=True)
    for x, y in leaves:
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sweep_m["eval_return"][1], alone_m["eval_return"], rtol=1e-4)


# One configuration for the resume, tracing and seed-mismatch tests, so that they share compiles.
RESUME_CFG = _cfg(steps_per_chunk=10, total_env_steps=64 + 4 * 10 * 4)


def test_resume_after_interruption_is_bit_identical(tmp_path):
    env = make_env("point_mass", delay=5, episode_length=10)
    sac = SAC(RESUME_CFG, env)
    full, _, _ = run_sac(sac, tmp_path / "full", seeds=2, progress=False)
    # Interrupted after 1 of 4 chunks, then resumed (a fresh SAC object, as a new process would).
    run_sac(sac, tmp_path / "cut", seeds=2, stop_after_chunks=1, progress=False)
    assert latest_checkpoint(tmp_path / "cut" / "checkpoints").name == "00000001"
    resumed, recs, _ = run_sac(SAC(sac.cfg, env), tmp_path / "cut", seeds=2, progress=False)
    assert {r["chunk"] for r in recs} == {1, 2, 3}
    assert _leaves_equal(full, resumed)
    # The metrics file has exactly one line per (chunk, seed), no duplicates after resuming.
    lines = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4 * 2


def test_chunk_traced_once_per_stage(tmp_path):
    traces = []
    env = make_env("point_mass", delay=5, episode_length=10)
    sac = SAC(RESUME_CFG, env, trace_hook=traces.append)
    run_sac(sac, tmp_path, seeds=2, progress=False)
    assert traces.count("chunk") == 1 and traces.count("init") == 1


def test_impossible_budgets_raise():
    with pytest.raises(BudgetError, match="multiple of steps_per_chunk"):
        _cfg(total_env_steps=64 + 4 * 50 * 4 + 3).validate()
    with pytest.raises(BudgetError, match="learning_starts"):
        _cfg(learning_starts=63).validate()
    with pytest.raises(BudgetError, match="buffer_size"):
        _cfg(buffer_size=32).validate()
    with pytest.raises(BudgetError, match="positive multiple"):
        _cfg(total_env_steps=64).validate()


def test_missing_and_corrupt_checkpoints_raise(tmp_path):
    state = {"w": jnp.arange(4.0), "k": jax.random.PRNGKey(0)}
    with pytest.raises(CheckpointError, match="no checkpoint"):
        restore_checkpoint(tmp_path / "nope", state)
    path = save_checkpoint(tmp_path, 1, state, {})
    assert _leaves_equal(restore_checkpoint(path, state), state)
    # Wrong configuration: another shape.
    with pytest.raises(CheckpointError):
        restore_checkpoint(path, {"w": jnp.arange(5.0), "k": jax.random.PRNGKey(0)})
    # Corrupt: overwrite every data file of the saved state with garbage.
    for f in (path / "state").rglob("*"):
        if f.is_file() and f.name not in ("_CHECKPOINT_METADATA",):
            f.write_bytes(b"\x00garbage")
    with pytest.raises(CheckpointError, match="could not be restored"):
        restore_checkpoint(path, state)
    (path / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt meta.json"):
        restore_checkpoint(path, state)


def test_resume_with_other_seeds_raises(tmp_path):
    # RESUME_CFG and 2 seeds, as in the resume test: its compiled programs are reused.
    env = make_env("point_mass", delay=5, episode_length=10)
    sac = SAC(RESUME_CFG, env)
    run_sac(sac, tmp_path, seeds=2, stop_after_chunks=1, progress=False)
    with pytest.raises(CheckpointError, match="same seeds"):
        run_sac(sac, tmp_path, seeds=3, progress=False)


def test_reward_fn_is_applied_at_sample_time():
    # reward_fn = r - 1 turns the constant probe's reward 1 into 0: Q must go to 0, not 1/(1-g).
    env = make_env("probe_constant", delay=0, episode_length=10)
    shift = lambda p, o, a, no, r: r - p
    sac = SAC(_cfg(discount=0.8, tau=0.05), env, reward_fn=shift)
    ts, _ = jax.jit(sac.train)(jax.random.PRNGKey(0), NO_ENTROPY, jnp.float32(1.0))
    np.testing.assert_allclose(_q(sac, ts, jnp.ones((2, 2)), jnp.zeros((2, env.action_size))),
                               0.0, atol=0.1)
    # The buffer still holds the ground-truth reward.
    assert float(ts.buffer.data.reward[: int(ts.buffer.size)].min()) == 1.0


def test_hparams_are_sweepable():
    hps = sweep_hparams(SACHParams(actor_lr=1e-3), 4)
    assert hps.actor_lr.shape == (4,) and float(hps.actor_lr[0]) == pytest.approx(1e-3)
