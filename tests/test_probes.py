"""Tests of the pure-JAX probe tasks (through the full make_env wrapper stack) and of the snapshot
helpers on cheap states."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.envs import (
    ACTION_TARGET,
    index_state,
    make_env,
    point_mass_levels,
    restore,
    snapshot,
    stack_states,
    tile_state,
)

N_ENVS = 4
GAMMA = 0.9


def _run(env, n_steps, policy="random", seed=0, state=None):
    """jit+scan rollout of ``N_ENVS`` envs; returns (initial state, final state, trajectory).

    ``policy``: "random" (uniform in [-1, 1]), "greedy" (point_mass straight-to-goal), or an array
    of shape [n_steps, N_ENVS, action_size] of actions.
    """
    key_reset, key_act = jax.random.split(jax.random.PRNGKey(seed))
    greedy = getattr(env.raw_env, "greedy_action", None)

    @jax.jit
    def go(s0, actions):
        def body(s, x):
            k, a_given = x
            if isinstance(policy, str) and policy == "random":
                a = jax.random.uniform(k, (N_ENVS, env.action_size), minval=-1.0, maxval=1.0)
            elif isinstance(policy, str) and policy == "greedy":
                a = greedy(s.obs)
            else:
                a = a_given
            s2 = jax.vmap(env.step)(s, a)
            return s2, {"obs_before": s.obs, "action": a, "obs": s2.obs, "reward": s2.reward,
                        "done": s2.done, **s2.info}

        return jax.lax.scan(body, s0, (jax.random.split(key_act, n_steps), actions))

    s0 = state if state is not None else jax.vmap(env.reset)(jax.random.split(key_reset, N_ENVS))
    actions = (
        jnp.zeros((n_steps, N_ENVS, env.action_size)) if isinstance(policy, str) else policy
    )
    final, traj = go(s0, actions)
    return s0, final, jax.tree.map(np.asarray, traj)


@functools.cache
def _env(task, **kw):
    return make_env(task, **kw)


@pytest.mark.parametrize("episode_length", [100, 1])
def test_onestep_probe_every_episode_is_one_terminal_step(episode_length):
    """Termination wins over a time limit reached at the same step (episode_length=1)."""
    env = _env("probe_onestep", delay=20, episode_length=episode_length)
    assert (env.observation_size, env.action_size) == (2, 1)
    _, final, tr = _run(env, 12)
    assert np.all(tr["done"] == 1.0) and np.all(tr["terminated"] == 1.0)
    assert np.all(tr["truncation"] == 0.0)
    assert np.all(tr["reward"] == 1.0) and np.all(tr["dense_reward"] == 1.0)  # paid at episode end
    assert np.all(tr["last_return"] == 1.0) and np.all(tr["last_length"] == 1)
    np.testing.assert_array_equal(tr["episodes_done"][:, 0], np.arange(1, 13))
    assert np.all(tr["obs"] == 1.0) and np.all(tr["next_obs"] == 1.0)
    # Q = 1: the TD target r + gamma (1 - terminated) V(s') is 1 whatever V is.
    for v in (0.0, 7.0, -3.0):
        np.testing.assert_array_equal(tr["reward"] + GAMMA * (1 - tr["terminated"]) * v, 1.0)


def test_constant_probe_never_terminates_and_q_is_one_over_one_minus_gamma():
    env = _env("probe_constant", delay=0, episode_length=10)
    _, _, tr = _run(env, 35)
    assert np.all(tr["terminated"] == 0.0)
    assert np.all(tr["reward"] == 1.0)  # delay=0: dense
    t_trunc = np.flatnonzero(tr["truncation"][:, 0])
    np.testing.assert_array_equal(t_trunc, [9, 19, 29])
    np.testing.assert_array_equal(tr["done"], tr["truncation"])
    assert np.all(tr["last_length"][t_trunc] == 10) and np.all(tr["last_return"][t_trunc] == 10.0)
    # V = 1/(1-gamma) is the fixed point of the bootstrapped target on every transition ...
    v = 1.0 / (1.0 - GAMMA)
    np.testing.assert_allclose(tr["reward"] + GAMMA * (1 - tr["terminated"]) * v, v, rtol=1e-6)
    # ... which treating truncation as terminal (1 - done) would break.
    target_wrong = tr["reward"] + GAMMA * (1 - tr["done"]) * v
    assert not np.allclose(target_wrong, v)


def test_constant_probe_delayed_payout_pattern():
    env = _env("probe_constant", delay=7, episode_length=30)
    _, final, tr = _run(env, 65)
    expected = np.zeros(65, np.float32)
    for start in (0, 30, 60):
        for t in (6, 13, 20, 27):
            if start + t < 65:
                expected[start + t] = 7.0
        if start + 29 < 65:
            expected[start + 29] = 2.0  # episode end mid-block pays the partial block
    for e in range(N_ENVS):
        np.testing.assert_array_equal(tr["reward"][:, e], expected)
    # 5 steps into the third episode: the accumulator holds them
    np.testing.assert_array_equal(np.asarray(final.info["delay_acc"]), 5.0)
    np.testing.assert_array_equal(np.asarray(final.info["delay_count"]), 5)


def test_delay_longer_than_episode_pays_once_at_episode_end():
    env = _env("probe_constant", delay=50, episode_length=10)
    _, _, tr = _run(env, 20)
    expected = np.zeros(20)
    expected[[9, 19]] = 10.0
    np.testing.assert_array_equal(tr["reward"][:, 0], expected)


def test_action_probe_reward_is_quadratic_around_target():
    env = _env("probe_action", delay=20, episode_length=100)
    assert env.action_size == 2
    target = np.asarray(ACTION_TARGET, np.float32)
    assert np.all(np.abs(target) < 1)
    actions = np.stack(
        [
            np.broadcast_to(target, (N_ENVS, 2)),
            np.tile([[1.0, 1.0]], (N_ENVS, 1)),
            np.tile([[5.0, -5.0]], (N_ENVS, 1)),  # clipped to (1, -1)
            np.random.default_rng(0).uniform(-1, 1, (N_ENVS, 2)),
        ]
    ).astype(np.float32)
    _, _, tr = _run(env, 4, policy=jnp.asarray(actions))
    assert np.all(tr["done"] == 1.0) and np.all(tr["terminated"] == 1.0)
    clipped = np.clip(actions, -1, 1)
    expected = -np.sum((clipped - target) ** 2, axis=-1)
    np.testing.assert_allclose(tr["reward"], expected, rtol=1e-6, atol=1e-7)
    assert np.all(tr["reward"][0] == 0.0) and np.all(tr["reward"][1:] < 0.0)


def test_point_mass_dynamics_reward_and_levels():
    env = _env("point_mass", delay=0, episode_length=25)
    assert (env.observation_size, env.action_size) == (4, 2)
    _, _, tr = _run(env, 50)
    goal = np.array([0.5, 0.5])
    pos_before, pos_after = tr["obs_before"][..., :2], tr["next_obs"][..., :2]
    np.testing.assert_allclose(tr["next_obs"][..., 2:], goal - pos_after, atol=1e-6)
    np.testing.assert_allclose(
        pos_after, np.clip(pos_before + 0.2 * tr["action"], -1, 1), atol=1e-6
    )
    np.testing.assert_allclose(
        tr["dense_reward"], -np.linalg.norm(pos_after - goal, axis=-1), rtol=1e-5, atol=1e-6
    )
    assert np.all(tr["terminated"] == 0.0)
    random_returns = tr["last_return"][tr["done"] > 0]
    _, _, tg = _run(env, 50, policy="greedy")
    good_returns = tg["last_return"][tg["done"] > 0]
    levels = point_mass_levels(25, num_episodes=2048)
    # the documented levels (PointMass docstring) and the wrapped env agree
    assert -27.0 < levels["random"] < -22.0 and -2.5 < levels["good"] < -1.5
    assert good_returns.mean() > levels["good"] - 1.5
    assert random_returns.mean() < 0.5 * (levels["random"] + levels["good"])
    assert np.all(good_returns > -8.0)


@pytest.mark.parametrize("fresh", [True, False])
def test_auto_reset_fresh_or_cached(fresh):
    env = make_env("point_mass", delay=5, episode_length=4, fresh_reset=fresh)
    s0, _, tr = _run(env, 12)
    starts = np.concatenate([np.asarray(s0.obs)[None], tr["obs"][tr["done"][:, 0] > 0]])
    assert len(starts) == 4
    if fresh:
        for i in range(4):
            for j in range(i):
                assert np.all(np.any(starts[i] != starts[j], axis=-1))
    else:
        for i in range(1, 4):
            np.testing.assert_array_equal(starts[i], starts[0])
    done = tr["done"] > 0
    np.testing.assert_array_equal(tr["obs"][~done], tr["next_obs"][~done])
    assert np.all(np.any(tr["obs"][done] != tr["next_obs"][done], axis=-1))


def _eq(a, b):
    la, ta = jax.tree.flatten(jax.tree.map(np.asarray, a))
    lb, tb = jax.tree.flatten(jax.tree.map(np.asarray, b))
    return ta == tb and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_snapshot_restore_on_probe_states():
    env = _env("point_mass", delay=3, episode_length=5)
    _, s, _ = _run(env, 7)  # mid-episode, mid-block (7 = 5 + 2)
    snap = snapshot(s)
    assert snap.obs.unsafe_buffer_pointer() != s.obs.unsafe_buffer_pointer()
    np.testing.assert_array_equal(np.asarray(snap.info["delay_count"]), 2)
    _, f1, t1 = _run(env, 9, seed=1, state=s)
    _, f2, t2 = _run(env, 9, seed=1, state=restore(snap))
    assert _eq((f1, t1), (f2, t2))
    # a replacement key changes only what happens after the next auto-reset (step 3)
    keys = jax.random.split(jax.random.PRNGKey(5), N_ENVS)
    _, _, t3 = _run(env, 9, seed=1, state=restore(snap, keys))
    _, _, t4 = _run(env, 9, seed=1, state=restore(snap, keys))
    assert _eq(t3, t4)
    np.testing.assert_array_equal(t3["obs"][:2], t1["obs"][:2])
    assert np.all(t3["done"][2] == 1.0)
    assert np.all(np.any(t3["obs"][2] != t1["obs"][2], axis=-1))
    # typed keys are converted to the stored raw-key representation
    typed = jax.random.split(jax.random.key(5), N_ENVS)
    assert _eq(restore(snap, typed), restore(snap, keys))
    with pytest.raises(ValueError):
        restore(snap, jax.random.PRNGKey(0))  # one key for a batch of 4


def test_index_stack_tile_roundtrip():
    env = _env("point_mass", delay=3, episode_length=5)
    _, s, _ = _run(env, 7)
    singles = [index_state(s, i) for i in range(N_ENVS)]
    assert singles[0].obs.shape == (4,)
    assert _eq(stack_states(singles), s)
    assert _eq(stack_states(singles[::-1]), index_state(s, jnp.arange(N_ENVS)[::-1]))
    tiled = tile_state(singles[2], N_ENVS)
    assert _eq(index_state(tiled, 3), singles[2])
    # N restarts from one stored state, each with its own auto-reset key
    restarts = restore(tiled, jax.random.split(jax.random.PRNGKey(3), N_ENVS))
    _, _, tr = _run(env, 4, state=restarts, policy=jnp.zeros((4, N_ENVS, 2)))
    first = tr["obs"][2]  # step 3 ends the episode (5 steps) for every copy
    assert np.all(tr["done"][2] == 1.0)
    assert len({tuple(x) for x in first}) == N_ENVS
    with pytest.raises(ValueError):
        stack_states([])


def test_single_env_step_matches_batched():
    """The interface is ONE env; vmap is the batching. A single-env jit gives the same result."""
    env = _env("point_mass", delay=3, episode_length=5)
    key = jax.random.PRNGKey(0)
    s = jax.jit(env.reset)(key)
    assert s.obs.shape == (4,) and s.reward.shape == () and s.done.dtype == jnp.float32
    a = jnp.array([0.3, -0.7])
    s1 = jax.jit(env.step)(s, a)
    sb = jax.jit(jax.vmap(env.step))(tile_state(s, 2), jnp.stack([a, a]))
    np.testing.assert_allclose(np.asarray(index_state(sb, 0).obs), np.asarray(s1.obs), atol=1e-6)
    assert jax.tree.structure(s1) == jax.tree.structure(s)


def test_probe_arguments_are_checked():
    with pytest.raises(ValueError):
        make_env("probe_action", a_target=(1.5, 0.0))
    with pytest.raises(ValueError):
        make_env("point_mass", max_speed=0.0)
    env = make_env("point_mass", backend="mjx", goal=(0.0, 0.0))  # backend accepted, ignored
    assert env.raw_env.goal == (0.0, 0.0)


@pytest.mark.parametrize("task, length", [("probe_onestep", 1.0), ("probe_constant", 7.0)])
def test_evaluation_counts_the_first_episodes_return_and_length(task, length):
    """evaluate_policy: the first episode only (one-step episodes: return 1, length 1, although
    the env auto-resets and keeps paying); a time-limited episode: return = length = T."""
    from utility_jax.agents.common import evaluate_policy

    env = make_env(task, delay=0, episode_length=7)
    ev = jax.jit(lambda k: evaluate_policy(env, lambda o: jnp.zeros((o.shape[0], 1)), k, 3))(
        jax.random.PRNGKey(0))
    assert float(ev["eval_length"]) == length
    assert float(ev["eval_return"]) == pytest.approx(length) and float(ev["eval_return_std"]) == 0.0


def test_evaluation_of_a_stochastic_policy_draws_one_key_per_step():
    """evaluate_policy with ``act_key``: ``act(obs, k)`` gets the keys of ``split(act_key, T)``
    in order. probe_action ends after one step and pays -|a - a_target|^2, so the return is the
    function of the first key's draw that is computed here by hand."""
    from utility_jax.agents.common import evaluate_policy
    from utility_jax.envs.probes import ACTION_TARGET

    env = make_env("probe_action", delay=0, episode_length=5)
    act = lambda o, k: jax.random.uniform(k, (o.shape[0], 2), minval=-1.0, maxval=1.0)  # noqa: E731
    run = jax.jit(lambda k: evaluate_policy(env, act, jax.random.PRNGKey(0), 4, act_key=k))
    a, b = run(jax.random.PRNGKey(1)), run(jax.random.PRNGKey(2))
    assert float(a["eval_return"]) != float(b["eval_return"])  # the keys reach the policy
    assert float(a["eval_length"]) == 1.0
    first = act(jnp.zeros((4, 2)), jax.random.split(jax.random.PRNGKey(1), 5)[0])
    want = -jnp.sum((first - jnp.asarray(ACTION_TARGET)) ** 2, axis=-1).mean()
    np.testing.assert_allclose(float(a["eval_return"]), float(want), rtol=1e-5)
