"""``run_explanation_batched``: S agents explained at once (every program vmapped over the seeds)
give, seed by seed, the single-seed ``run_explanation`` of that agent and key."""

from __future__ import annotations

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.envs import make_env
from utility_jax.explain import (
    MLIRL,
    explain_preset,
    load_explanation,
    run_explanation,
    run_explanation_batched,
    sac_policy_fn,
)

T = 10
# vmapped and single-seed programs reduce in a different order, so float32 results differ at
# rounding level (1.9e-6 seen with XLA's optimisations off, JAX_DISABLE_MOST_OPTIMIZATIONS=1);
# a real mix-up (another seed's key or data) changes values at O(1e-1) or more.
RTOL, ATOL = 1e-4, 1e-5


def _seed(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _setup():
    env = make_env("point_mass", delay=5, episode_length=T)
    cfg = explain_preset("tiny")
    # The black-box agents: two randomly initialised SAC actors (stochastic tanh-Gaussian policy,
    # so the per-seed policy keys matter too).
    nets = MLIRL(cfg.irl, env).sac.nets
    policy_fn = sac_policy_fn(nets)
    obs = jnp.zeros((1, env.observation_size))
    actors = jax.vmap(lambda k: nets.actor.init(k, obs))(jax.random.split(jax.random.PRNGKey(7), 2))
    keys = jnp.stack([jax.random.PRNGKey(20_000), jax.random.PRNGKey(20_001)])
    return env, cfg, policy_fn, actors, keys


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The batched run of 2 seeds (ML-IRL iteration traces counted) and the 2 single-seed runs."""
    env, cfg, policy_fn, actors, keys = _setup()
    root = tmp_path_factory.mktemp("explain_batched")
    dirs = [root / "batched" / f"seed{i}" for i in range(2)]
    traces = []
    iteration = MLIRL.iteration

    def counted(self, *args, **kwargs):
        traces.append(1)  # a Python side effect: runs once per trace, not per call
        return iteration(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(MLIRL, "iteration", counted)
        batched = run_explanation_batched(env, policy_fn, actors, cfg, dirs, keys)
    n_traces = len(traces)
    singles = [run_explanation(env, partial(policy_fn, _seed(actors, i)), cfg,
                               root / "single" / f"seed{i}", keys[i]) for i in range(2)]
    return dict(env=env, cfg=cfg, dirs=dirs, batched=batched, singles=singles, n_traces=n_traces,
                num_iterations=MLIRL(cfg.irl, env).num_iterations)


def _close(a, b, what):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb) and la, what
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, what
        if np.issubdtype(x.dtype, np.integer):
            np.testing.assert_array_equal(x, y, err_msg=what)
        else:
            np.testing.assert_allclose(x, y, rtol=RTOL, atol=ATOL, err_msg=what)


@pytest.mark.slow
def test_batched_seed_equals_single_seed_run(runs):
    assert len(runs["batched"]) == 2
    for i, (b, s) in enumerate(zip(runs["batched"], runs["singles"], strict=True)):
        for name in ("reward_params", "reward_scale", "actor_params", "q_params", "pairs",
                     "cost_params", "level"):
            _close(getattr(b, name), getattr(s, name), f"seed {i}: {name}")
        np.testing.assert_array_equal(np.asarray(b.pairs.index), np.asarray(s.pairs.index))
        np.testing.assert_array_equal(np.asarray(b.pairs.traj), np.asarray(s.pairs.traj))
        np.testing.assert_array_equal(np.asarray(b.pairs.step), np.asarray(s.pairs.step))
        for k in ("agent_return", "pi_hat_return", "q_r2_heldout", "level_mean", "cost_return_demos"):
            np.testing.assert_allclose(b.metrics[k], s.metrics[k], rtol=1e-4, atol=1e-5, err_msg=k)
        assert b.metrics["batched_seeds"] == 2 and s.metrics["batched_seeds"] == 1
    # The seeds really are different agents (the test would otherwise pass trivially).
    b0, b1 = runs["batched"]
    assert not np.allclose(np.asarray(b0.level), np.asarray(b1.level))
    assert b0.metrics["agent_return"] != b1.metrics["agent_return"]


@pytest.mark.slow
def test_batched_writes_one_loadable_report_per_seed(runs):
    env, cfg = runs["env"], runs["cfg"]
    for out, ex in zip(runs["dirs"], runs["batched"], strict=True):
        doc = json.loads((out / "explanation.json").read_text())
        assert doc["task"] == "point_mass" and len(doc["pairs"]) == cfg.misleading.top_k
        assert doc["metrics"]["batched_seeds"] == 2 and np.isfinite(doc["metrics"]["time_total_s"])
        for p in doc["pairs"]:
            assert abs(p["level"] - float(ex.level[p["trajectory"], p["step"]])) < 1e-5
        lines = (out / "irl_metrics.jsonl").read_text().splitlines()
        assert len(lines) == runs["num_iterations"]
        assert json.loads(lines[-1])["iteration"] == runs["num_iterations"]
        for name in ("rewards.png", "misleading.png", "trajectories.png", "irl_curve.png"):
            assert (out / name).stat().st_size > 10_000, name
        back = load_explanation(out, env, cfg)
        for a, b in zip(jax.tree_util.tree_leaves(ex), jax.tree_util.tree_leaves(back), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert back.metrics["agent_return"] == ex.metrics["agent_return"]


@pytest.mark.slow
def test_batched_irl_iteration_is_traced_once(runs):
    assert runs["num_iterations"] == 3
    assert runs["n_traces"] == 1


def test_batched_rejects_mismatched_seed_axes(tmp_path):
    env, cfg, policy_fn, actors, keys = _setup()
    with pytest.raises(ValueError, match="stack one actor and one key per seed"):
        run_explanation_batched(env, policy_fn, actors, cfg, [tmp_path / "a"], keys[:1])
    with pytest.raises(ValueError, match="stack one actor and one key per seed"):
        run_explanation_batched(env, policy_fn, actors, cfg, [tmp_path / "a", tmp_path / "b"],
                                keys[:1])
    with pytest.raises(ValueError, match="distinct"):
        run_explanation_batched(env, policy_fn, actors, cfg, [tmp_path / "a", tmp_path / "a"], keys)
