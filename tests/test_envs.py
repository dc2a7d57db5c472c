"""Tests of utility_jax.envs on the MJX tasks: delayed reward, episode flags, auto-reset, snapshots.

MJX compiles cost ~20 s per env function on CPU, so each task's (reset, rollout) pair is compiled
once (``_compiled`` is cached) and every test of that task reuses it under ``jit`` + ``lax.scan``.
"""

from __future__ import annotations

import functools

import brax.envs
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from utility_jax.envs import known_tasks, make_env, register_task, restore, snapshot

TASKS = ["ant", "halfcheetah", "hopper", "walker2d"]
N_ENVS = 2
N_STEPS = 70  # > 2 episodes of EP_LEN per env
EP_LEN = 30
DELAY = 7  # 30 % 7 == 2: every time-limit end falls mid-block


def _rollout(env, state, key):
    """``N_STEPS`` batched steps with uniform random actions; returns (final state, trajectory)."""

    def body(s, k):
        a = jax.random.uniform(k, (N_ENVS, env.action_size), minval=-1.0, maxval=1.0)
        s = jax.vmap(env.step)(s, a)
        rec = {
            "obs": s.obs,
            "reward": s.reward,
            "done": s.done,
            **{
                k: s.info[k]
                for k in (
                    "next_obs", "dense_reward", "truncation", "terminated", "steps",
                    "delay_acc", "episode_return", "last_return", "episodes_done",
                )
            },
        }
        return s, rec

    return jax.lax.scan(body, state, jax.random.split(key, N_STEPS))


def _reset_or_rollout(env, use_reset, reset_keys, state, key):
    """``_rollout`` from ``vmap(reset)(reset_keys)`` if ``use_reset`` else from ``state``: one
    compiled program for both saves a separate ~10 s MJX reset compile per task."""
    start = jax.lax.cond(use_reset, lambda: jax.vmap(env.reset)(reset_keys), lambda: state)
    return start, _rollout(env, start, key)


@functools.cache
def _compiled(task):
    """(env, rollout) of ``task``, compiled once per test session.

    ``rollout(state, key) -> (final state, trajectory)``; ``rollout(None, key, reset_keys)``
    starts from ``vmap(env.reset)(reset_keys)`` and also returns that initial state.
    """
    env = make_env(task, delay=DELAY, episode_length=EP_LEN)
    fn = jax.jit(functools.partial(_reset_or_rollout, env))
    keys0 = jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    dummy = jax.tree.map(
        lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(jax.vmap(env.reset), keys0)
    )

    def rollout(state, key, reset_keys=None):
        if state is None:
            s0, out = fn(True, reset_keys, dummy, key)
            return s0, out
        return fn(False, keys0, state, key)[1]

    return env, rollout


def _initial_and_rollout(task, key=1):
    """Initial batched state (reset key 0) and the rollout from it with key ``key``."""
    _, rollout = _compiled(task)
    s0, (final, traj) = rollout(
        None, jax.random.PRNGKey(key), jax.random.split(jax.random.PRNGKey(0), N_ENVS)
    )
    return s0, final, traj


def _np(tree):
    return jax.tree.map(np.asarray, tree)


# The MJX tasks run in the full suite (`make test-all`, ~100 s of compile each on CPU); the point
# mass runs the same wrapper checks in CI.
@pytest.fixture(scope="module",
                params=["point_mass", *(pytest.param(t, marks=pytest.mark.slow) for t in TASKS)])
def data(request):
    """One random-action rollout of a task: (task, initial state, trajectory, final state)."""
    task = request.param
    s0, final, traj = _initial_and_rollout(task)
    return task, _np(s0), _np(traj), _np(final)


def _episode_index(done):
    """1-based step count within the episode for each step of a [T] done sequence."""
    k, out = 0, []
    for d in done:
        k += 1
        out.append(k)
        if d:
            k = 0
    return np.array(out)


def _check_delayed_matches_dense(reward, dense, done, final_acc, delay):
    """For one env's [T] sequences: reward is 0 off block/episode ends; each payout is the sum of
    the dense rewards since the previous payout; per episode delayed return == dense return (the
    unfinished last episode's remainder sits in the accumulator)."""
    k = _episode_index(done)
    pay = (done > 0) | (k % delay == 0)
    assert np.all(reward[~pay] == 0.0), "delayed reward paid off a block or episode end"
    start = 0
    for t in np.flatnonzero(pay):
        np.testing.assert_allclose(reward[t], dense[start : t + 1].sum(), rtol=1e-5, atol=1e-4)
        start = t + 1
    ends = np.flatnonzero(done > 0)
    bounds = [0, *(ends + 1)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        np.testing.assert_allclose(reward[a:b].sum(), dense[a:b].sum(), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(
        reward[bounds[-1] :].sum() + final_acc, dense[bounds[-1] :].sum(), rtol=1e-5, atol=1e-3
    )


def test_delayed_return_equals_dense_return(data):
    task, _, tr, final = data
    for e in range(N_ENVS):
        done = tr["done"][:, e]
        assert done.sum() >= 2, f"{task}: expected >= 2 finished episodes in {N_STEPS} steps"
        _check_delayed_matches_dense(
            tr["reward"][:, e], tr["dense_reward"][:, e], done, final.info["delay_acc"][e], DELAY
        )
    # Some payout must be a genuine multi-step sum (guards against a silently dense reward).
    assert np.count_nonzero(tr["reward"]) < 0.5 * tr["reward"].size


@pytest.mark.slow
def test_hopper_terminates_early_and_pays_at_termination():
    """Random actions make hopper fall before the time limit: the termination payout path."""
    _, _, tr = _np(_initial_and_rollout("hopper"))
    term = tr["terminated"] > 0
    assert term.any(), "hopper never terminated under random actions"
    mid_block = np.zeros_like(term)
    for e in range(N_ENVS):
        k = _episode_index(tr["done"][:, e])
        assert np.all(k[term[:, e]] < EP_LEN)
        mid_block[:, e] = term[:, e] & (k % DELAY != 0)
    # A termination mid-block is paid only by the episode-end rule: it pays a non-zero block sum
    # (checked against the dense rewards in test_delayed_return_equals_dense_return) and empties
    # the accumulator.
    assert mid_block.any(), "no termination fell mid-block in this rollout"
    assert np.all(tr["reward"][mid_block] != 0.0)
    assert np.all(tr["delay_acc"][mid_block] == 0.0)


def test_episode_flags_and_stats(data):
    task, _, tr, _ = data
    for e in range(N_ENVS):
        done, trunc, term = tr["done"][:, e], tr["truncation"][:, e], tr["terminated"][:, e]
        k = _episode_index(done)
        np.testing.assert_array_equal(done, np.maximum(trunc, term))
        assert np.all(trunc * term == 0)
        # truncation exactly when the time limit is reached without a termination
        np.testing.assert_array_equal(trunc, ((k == EP_LEN) & (term == 0)).astype(np.float32))
        assert np.all(k <= EP_LEN)
        np.testing.assert_array_equal(tr["steps"][:, e], np.where(done > 0, 0, k))
        # episode statistics
        dense = tr["dense_reward"][:, e]
        start = 0
        n_done = 0
        for t in range(N_STEPS):
            ret = dense[start : t + 1].sum()
            if done[t]:
                n_done += 1
                np.testing.assert_allclose(tr["last_return"][t, e], ret, rtol=1e-5, atol=1e-4)
                assert tr["episode_return"][t, e] == 0.0
                start = t + 1
            else:
                np.testing.assert_allclose(tr["episode_return"][t, e], ret, rtol=1e-5, atol=1e-4)
            assert tr["episodes_done"][t, e] == n_done


def test_auto_reset_fresh_states_and_next_obs(data):
    task, s0, tr, _ = data
    for e in range(N_ENVS):
        done = tr["done"][:, e] > 0
        obs, next_obs = tr["obs"][:, e], tr["next_obs"][:, e]
        # next_obs is the true next observation: equals obs unless the episode ended
        np.testing.assert_array_equal(obs[~done], next_obs[~done])
        assert np.all(np.any(obs[done] != next_obs[done], axis=-1))
        # consecutive episodes start from different (fresh) initial states
        starts = np.concatenate([s0.obs[e][None], obs[done]])
        assert len(starts) >= 3
        for i in range(len(starts)):
            for j in range(i):
                assert np.any(starts[i] != starts[j]), f"{task}: episodes {j}, {i} share a start"
    assert np.any(s0.obs[0] != s0.obs[1]), "envs of one batch must start differently"


def _assert_trees_equal(a, b):
    la, ta = jax.tree.flatten(_np(a))
    lb, tb = jax.tree.flatten(_np(b))
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_restore_then_step_equals_original():
    """halfcheetah: 70 steps (two truncations, then 10 steps: 3 steps of reward accumulated);
    the continuation from the stored state is bit-identical, accumulator and rng included."""
    _, rollout = _compiled("halfcheetah")
    _, s_a, tr_a = _initial_and_rollout("halfcheetah")
    snap = snapshot(s_a)
    assert np.all(np.asarray(snap.info["delay_acc"]) != 0.0), "snapshot should be mid-block"
    assert np.all(np.asarray(snap.info["delay_count"]) == 3)

    k2 = jax.random.PRNGKey(2)
    s_b, tr_b = rollout(s_a, k2)  # the original continuation (uses s_a after it was stored)
    s_b2, tr_b2 = rollout(restore(snap), k2)
    _assert_trees_equal((s_b, tr_b), (s_b2, tr_b2))
    assert np.asarray(tr_b["done"]).sum() >= 2  # the continuation auto-resets (uses info["rng"])

    # The accumulator travels with the snapshot: delayed == dense across the split.
    tr_a, tr_b2, fin = _np(tr_a), _np(tr_b2), _np(s_b2)
    for e in range(N_ENVS):
        cat = {k: np.concatenate([tr_a[k][:, e], tr_b2[k][:, e]]) for k in tr_a}
        _check_delayed_matches_dense(
            cat["reward"], cat["dense_reward"], cat["done"], fin.info["delay_acc"][e], DELAY
        )
    # ... and a restore that dropped it would break that (the check can fail).
    lossy = restore(snap)
    lossy = lossy.replace(info={**lossy.info, "delay_acc": jnp.zeros_like(lossy.info["delay_acc"])})
    _, tr_l = _np(rollout(lossy, k2))
    with pytest.raises(AssertionError):
        cat = {k: np.concatenate([tr_a[k][:, 0], tr_l[k][:, 0]]) for k in tr_a}
        _check_delayed_matches_dense(cat["reward"], cat["dense_reward"], cat["done"], 0.0, DELAY)

    # Replacing the auto-reset key: deterministic given the key, and it changes the resets only.
    keys_x = jax.random.split(jax.random.PRNGKey(10), N_ENVS)
    keys_y = jax.random.split(jax.random.PRNGKey(11), N_ENVS)
    _, tr_x1 = _np(rollout(restore(snap, keys_x), k2))
    _, tr_x2 = _np(rollout(restore(snap, keys_x), k2))
    _, tr_y = _np(rollout(restore(snap, keys_y), k2))
    _assert_trees_equal(tr_x1, tr_x2)
    first_done = int(np.flatnonzero(tr_x1["done"][:, 0])[0])
    np.testing.assert_array_equal(tr_x1["obs"][:first_done], tr_y["obs"][:first_done])
    np.testing.assert_array_equal(
        tr_x1["next_obs"][first_done], tr_y["next_obs"][first_done]
    )  # same pre-reset observation ...
    assert np.any(tr_x1["obs"][first_done] != tr_y["obs"][first_done])  # ... different new start
    _assert_trees_equal(restore(snap, snap.info["rng"]), restore(snap))


def test_any_brax_task_builds_with_mjx_backend():
    """humanoid (not one of the paper's tasks) needs no code change; backend is always passed."""
    env = make_env("humanoid", delay=5, episode_length=10)
    assert env.raw_env.backend == "mjx"
    assert env.task == "humanoid" and env.delay == 5 and env.episode_length == 10
    assert env.action_size == 17
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert shapes.obs.shape == (env.observation_size,)
    assert shapes.reward.shape == () and shapes.reward.dtype == jnp.float32
    for k in ("next_obs", "truncation", "terminated", "dense_reward", "episode_return",
              "last_return", "episodes_done", "steps", "delay_acc", "rng"):
        assert k in shapes.info


class _DummyBraxEnv(Env):
    """A trivial Brax-protocol env registered in Brax's own registry."""

    def __init__(self, backend="mjx"):
        self._b = backend

    def reset(self, rng):
        z = jnp.zeros(())
        return State(pipeline_state=None, obs=jnp.zeros(3), reward=z, done=z)

    def step(self, state, action):
        return state.replace(reward=jnp.ones(()))

    @property
    def observation_size(self):
        return 3

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return self._b


def test_tasks_registered_in_brax_later_resolve():
    brax.envs.register_environment("utility_test_dummy", _DummyBraxEnv)
    try:
        assert "utility_test_dummy" in known_tasks()
        env = make_env("utility_test_dummy", delay=0, episode_length=3)
        assert env.raw_env.backend == "mjx" and env.observation_size == 3
    finally:
        brax.envs._envs.pop("utility_test_dummy", None)


def test_unknown_task_lists_known_tasks():
    with pytest.raises(ValueError) as err:
        make_env("no_such_task")
    msg = str(err.value)
    assert "no_such_task" in msg
    for name in ("ant", "halfcheetah", "hopper", "walker2d", "humanoid", "point_mass"):
        assert name in msg


@pytest.mark.parametrize(
    "kwargs",
    [{"delay": -1}, {"delay": 2.5}, {"delay": True}, {"episode_length": 0},
     {"episode_length": -3}, {"episode_length": 10.0}],
)
def test_bad_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        make_env("probe_constant", **kwargs)


def test_delay_larger_than_episode_is_allowed():
    env = make_env("probe_constant", delay=50, episode_length=10)
    assert env.delay == 50


def test_register_task_rejects_duplicates():
    with pytest.raises(ValueError):
        register_task("point_mass", lambda backend="none": None)
    with pytest.raises(ValueError):
        register_task("", lambda backend="none": None)
