"""Rollouts that stop once every episode has ended (utility_jax.envs.rollout): the same returns,
lengths and valid rows as the full-length scan, from fewer steps."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State
from experiment_scripts import load_benchmark

from utility_jax.agents.common import evaluate_policy
from utility_jax.envs import index_state, make_env, register_task, rollout, stack_states
from utility_jax.envs.probes import _Probe
from utility_jax.envs.rollout import rows_until_all_done, until_all_done
from utility_jax.explain.demos import collect_demos
from utility_jax.explain.mc_q import mc_returns

T = 30
FALL = 0.1
"""Height lost per step at action 0 (an action a loses FALL * (1 + a / 2))."""


class Falling(_Probe):
    """A height h0 uniform in [0.3, 1.2] that falls by FALL * (1 + a / 2) a step; the episode
    terminates once h < 0, reward 1 a step: episodes of different lengths, all below T."""

    act_dim = 1

    def reset(self, rng: jax.Array) -> State:
        """obs = (h, 1)."""
        h = jax.random.uniform(rng, (), minval=0.3, maxval=1.2)
        z = jnp.zeros((), jnp.float32)
        return State(pipeline_state=None, obs=jnp.stack([h, 1.0]), reward=z, done=z,
                     metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        """Fall, reward 1, terminate below 0."""
        h = state.obs[0] - FALL * (1.0 + 0.5 * action[0])
        return state.replace(obs=jnp.stack([h, 1.0]), reward=jnp.ones((), jnp.float32),
                             done=(h < 0).astype(jnp.float32))


@pytest.fixture(scope="module")
def env():
    register_task("test_falling", lambda backend="none", **kw: Falling(backend), overwrite=True)
    return make_env("test_falling", delay=0, episode_length=T)


@pytest.fixture(autouse=True)
def early_stop_at_any_length(monkeypatch):
    """Loops of T = 30 steps would stay a scan (``SCAN_UP_TO``): these tests check the stop."""
    monkeypatch.setattr(rollout, "SCAN_UP_TO", 0)


@pytest.mark.parametrize("chunk, stop_at", [(1, 7), (4, 8)])
def test_until_all_done_stops_after_the_last_end_and_equals_the_scan(monkeypatch, chunk,
                                                                     stop_at):
    """It stops at the end of the chunk in which the last episode ended (chunks of 1 step: at
    that step)."""
    monkeypatch.setattr(rollout, "CHUNK", chunk)
    death = jnp.array([3, 7, 5])

    def step(c, t):
        alive, total = c
        total = total + alive * (t + 1.0)
        return alive * (t + 1 < death), total

    init = (jnp.ones(3), jnp.zeros(3))
    (alive, total), steps = jax.jit(lambda c: until_all_done(step, c, 20, lambda c: c[0]))(init)
    (_, ref), _ = jax.lax.scan(lambda c, t: (step(c, t), None), init, jnp.arange(20))
    assert int(steps) == stop_at
    np.testing.assert_array_equal(np.asarray(total), np.asarray(ref))
    np.testing.assert_array_equal(np.asarray(total), [6.0, 28.0, 15.0])
    # The length bounds it when an episode outlives it; rows of the steps not run are zeros.
    _, rows, steps = rows_until_all_done(lambda c, t: (step(c, t), t * c[0]), init, 4,
                                         lambda c: c[0])
    assert int(steps) == 4 and rows.shape == (4, 3)
    _, rows, steps = rows_until_all_done(lambda c, t: (step(c, t), t * c[0]), init, 16,
                                         lambda c: c[0])
    assert int(steps) == stop_at
    np.testing.assert_array_equal(np.asarray(rows[:, 0]), [0, 1, 2] + [0] * 13)
    np.testing.assert_array_equal(np.asarray(rows[:, 1]), list(range(7)) + [0] * 9)
    np.testing.assert_array_equal(np.asarray(rows[stop_at:]), 0)


def test_chunks_divide_the_length():
    assert rollout.chunk_size(1000) == 25 and rollout.chunk_size(300) == 25
    assert rollout.chunk_size(30) == 15 and rollout.chunk_size(7) == 7
    assert rollout.chunk_size(201) == 3 and rollout.chunk_size(211) == 1


def test_short_loops_stay_a_scan_of_every_step(monkeypatch):
    monkeypatch.setattr(rollout, "SCAN_UP_TO", 10)
    monkeypatch.setattr(rollout, "CHUNK", 1)
    alive0 = jnp.ones(2)
    step = lambda c, t: (c[0] * (t < 2), c[1] + 1.0)
    (_, count), steps = until_all_done(step, (alive0, jnp.zeros(2)), 10, lambda c: c[0])
    assert int(steps) == 10 and float(count[0]) == 10.0  # all 10 steps, though dead at t = 2
    (_, count), steps = until_all_done(step, (alive0, jnp.zeros(2)), 11, lambda c: c[0])
    assert int(steps) == 3 and float(count[0]) == 3.0  # above SCAN_UP_TO: stops
    _, rows, steps = rows_until_all_done(lambda c, t: (c * (t < 2), t), alive0, 10,
                                         lambda c: c)
    assert int(steps) == 10 and np.asarray(rows).tolist() == list(range(10))


def _evaluate_by_scan(env, act, key, episodes):
    """The evaluation as a scan of all T steps (evaluate_policy before session 65)."""
    states = jax.vmap(env.reset)(jax.random.split(key, episodes))

    def step(carry, _):
        state, ret, alive, length = carry
        state = jax.vmap(env.step)(state, act(state.obs))
        ret = ret + alive * state.info["dense_reward"]
        return (state, ret, alive * (1.0 - state.done), length + alive), None

    z = jnp.zeros(episodes)
    (_, ret, _, length), _ = jax.lax.scan(step, (states, z, z + 1.0, z), None,
                                          length=env.episode_length)
    return ret, length


def test_evaluation_equals_the_full_scan_under_vmap(env):
    act = lambda obs: jnp.tanh(obs[:, :1] - 0.7)  # state-dependent: lengths differ
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    got = jax.jit(jax.vmap(lambda k: evaluate_policy(env, act, k, 8)))(keys)
    ret, length = jax.vmap(lambda k: _evaluate_by_scan(env, act, k, 8))(keys)
    np.testing.assert_array_equal(np.asarray(got["eval_return"]), np.asarray(ret.mean(-1)))
    np.testing.assert_array_equal(np.asarray(got["eval_length"]), np.asarray(length.mean(-1)))
    assert float(length.max()) < T / 2  # the early stop had steps to skip


def test_demos_without_snapshots_keep_the_valid_rows_of_the_full_scan(env):
    policy = lambda obs, k: jax.random.uniform(k, obs.shape[:-1] + (1,), minval=-1, maxval=1)
    key = jax.random.PRNGKey(3)
    full = jax.jit(lambda k: collect_demos(env, policy, k, 6, keep_states=True))(key)
    short = jax.jit(lambda k: collect_demos(env, policy, k, 6, keep_states=False))(key)
    assert short.states is None
    valid = np.asarray(full.valid) > 0
    assert 0 < valid.sum(1).max() < T
    np.testing.assert_array_equal(np.asarray(short.valid), np.asarray(full.valid))
    # Equal up to float rounding: the two programs (with and without snapshots in the loop's
    # carry) fuse the step's arithmetic differently.
    for name in ("obs", "action", "reward", "dense_reward", "next_obs", "terminated", "step"):
        a, b = np.asarray(getattr(short, name)), np.asarray(getattr(full, name))
        np.testing.assert_allclose(a[valid], b[valid], rtol=1e-5, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(np.asarray(short.returns()), np.asarray(full.returns()),
                               rtol=1e-6)


def test_mc_returns_run_each_restart_to_its_own_end(env):
    """Action 0 from height h: reward 1 for floor(h / FALL) + 1 steps; the discounted return
    of each restored state, by counting steps, not by a scan."""
    gamma = 0.9
    demos = collect_demos(env, lambda obs, k: jnp.zeros(obs.shape[:-1] + (1,)),
                          jax.random.PRNGKey(5), 4)
    idx = [(0, 0), (1, 2), (2, 1), (3, 0)]
    states = stack_states([index_state(demos.states, (j, t)) for j, t in idx])
    zero = lambda p, obs, k: jnp.zeros(obs.shape[:-1] + (1,))
    ret = jax.jit(lambda s: mc_returns(env, zero, None, s, jnp.zeros((4, 1)),
                                       jax.random.PRNGKey(1), 2, gamma, reward="dense"))(states)
    h = np.asarray(jax.vmap(lambda s: s.obs[0])(states))
    steps = np.floor(h / FALL + 1e-6) + 1
    want = (1 - gamma ** steps) / (1 - gamma)
    np.testing.assert_allclose(np.asarray(ret), np.repeat(want[:, None], 2, 1), rtol=1e-5)


@pytest.mark.slow
def test_benchmark_times_both_loops_on_the_same_episodes(env, tmp_path):
    """benchmarks/rollout_early_stop.py: every row's scan and early stop agree on the return,
    and the JSON holds every row (written as each ends)."""
    mod = load_benchmark("rollout_early_stop")
    out = tmp_path / "r.json"
    res = mod.main(["--task", "test_falling", "--episode-length", str(T), "--delay", "0",
                    "--seeds", "2", "--episodes", "3", "--repeats", "1", "--policies", "zero",
                    "halfzero", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert len(saved["rows"]) == len(res["rows"]) == 4
    assert all(r["same_return"] and r["scan_check"] == pytest.approx(r["stop_check"], rel=1e-5)
               for r in saved["rows"])
    assert all(0 < r["mean_length"] < T / 2 for r in saved["rows"])


@pytest.mark.parametrize("task, kwargs, can_end", [
    ("test_falling", {}, True),
    ("point_mass", {}, False),           # done is the constant 0
    ("probe_onestep", {}, False),        # a constant done (1) counts as never ending
    ("hopper", {}, True),
    ("halfcheetah", {}, False),
    ("hopper", {"terminate_when_unhealthy": False}, False),
])
def test_episodes_can_end_reads_the_task_step(env, task, kwargs, can_end):
    e = make_env(task, delay=0, episode_length=T, **kwargs)
    assert e.episodes_can_end is can_end
    assert rollout.episodes_can_end(e.raw_env) is can_end  # the raw task, without the cache


def _has_while(fn, *args) -> bool:
    return "while[" in str(jax.make_jaxpr(fn)(*args))


def test_tasks_whose_episodes_never_end_keep_the_scan(env):
    """point_mass's episodes end only at T: its loops are a scan (there the while loop would
    only cost time); test_falling's stop early."""
    never = make_env("point_mass", delay=0, episode_length=T)
    zero = lambda obs: jnp.zeros(obs.shape[:-1] + (2,))
    key = jax.random.PRNGKey(0)
    assert not _has_while(lambda k: evaluate_policy(never, zero, k, 4), key)
    assert not _has_while(lambda k: collect_demos(never, lambda o, kk: zero(o), k, 4,
                                                  keep_states=False), key)
    one = lambda obs: jnp.zeros(obs.shape[:-1] + (1,))
    assert _has_while(lambda k: evaluate_policy(env, one, k, 4), key)
    assert _has_while(lambda k: collect_demos(env, lambda o, kk: one(o), k, 4,
                                              keep_states=False), key)
