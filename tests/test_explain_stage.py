"""End to end: ``run_explanation`` on point_mass with a tiny config writes the report."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from utility_jax.envs import TraceCounter, make_env
from utility_jax.explain import (
    cost_fn,
    explain_preset,
    load_explanation,
    run_explanation,
)


@pytest.mark.slow
def test_run_explanation_on_point_mass_writes_the_report(tmp_path):
    T = 10
    # TraceCounter counts the env-step sites the stage compiles (one per traced scan body).
    env = TraceCounter(make_env("point_mass", delay=5, episode_length=T))
    # A deliberately non-optimal black-box agent: it heads for the corner (1, 1), not the goal.
    agent = lambda obs, key: jnp.clip((1.0 - obs[:, :2]) / 0.2, -1.0, 1.0)
    cfg = explain_preset("tiny")
    ex = run_explanation(env, agent, cfg, tmp_path, jax.random.PRNGKey(0))
    # Five env-step programs: demonstrations, pi_hat's warm-up and train steps, the pi_hat
    # episodes, the Monte-Carlo rollouts (docs/explain.md, "Compile cost").
    assert env.step_traces == 5, env.step_sites
    # Every program ran as compiled ahead of time (utility_jax.aot): no recompile.
    assert ex.metrics["aot_fallbacks"] == 0
    # ... and each program's compile time is kept (a device log's first question).
    assert ex.metrics["compile_s_irl_iteration"] > 0 and ex.metrics["compile_s_demonstrations"] > 0

    doc = json.loads((tmp_path / "explanation.json").read_text())
    assert doc["task"] == "point_mass" and doc["top_k"] == 4 and len(doc["pairs"]) == 4
    levels = [p["level"] for p in doc["pairs"]]
    assert levels == sorted(levels, reverse=True) and min(levels) >= 0.0
    for rank, p in enumerate(doc["pairs"], 1):
        assert p["rank"] == rank and 0 <= p["trajectory"] < 3 and 0 <= p["step"] < T
        assert len(p["state"]) == 4 and len(p["action"]) == 2 and len(p["best_action"]) == 2
        assert abs(p["level"] - float(ex.level[p["trajectory"], p["step"]])) < 1e-5
    m = doc["metrics"]
    for k in ("agent_return", "pi_hat_return", "log_likelihood", "action_error", "q_r2_heldout",
              "cost_bandwidth", "time_total_s"):
        assert m[k] is not None and np.isfinite(m[k]), k
    for name in ("rewards.png", "misleading.png", "trajectories.png", "irl_curve.png"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    assert len((tmp_path / "irl_metrics.jsonl").read_text().splitlines()) == 3
    assert not (tmp_path / "demo_viewer.html").exists()  # no Brax system for the probes

    # The Explanation is usable downstream: the cost is c_max on C, r_hat is bounded.
    c = cost_fn(ex.cost_params, ex.pairs.obs, ex.pairs.action)
    np.testing.assert_allclose(np.asarray(c), 1.0, rtol=1e-5)
    assert float(jnp.max(jnp.abs(ex.r_hat(ex.pairs.obs, ex.pairs.action)))) < 10.0
    a = ex.pi_hat(deterministic=True)(ex.pairs.obs, jax.random.PRNGKey(0))
    assert a.shape == (4, 2)

    # Saved and restored bit-identically (what a resumed CLI run loads).
    back = load_explanation(tmp_path, env, cfg)
    for a_, b_ in zip(jax.tree_util.tree_leaves(ex), jax.tree_util.tree_leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a_), np.asarray(b_))
    assert back.metrics["agent_return"] == ex.metrics["agent_return"]
    np.testing.assert_array_equal(np.asarray(back.cost_params.centers),
                                  np.asarray(ex.cost_params.centers))


def test_saved_q_ensemble_reads_the_members_an_explanation_was_written_with(tmp_path):
    from utility_jax.explain.stage import saved_q_ensemble

    assert saved_q_ensemble(tmp_path) is None  # nothing saved
    doc = {"config": {"explain": {"mc": {"q_hidden": [16, 16]}}}}
    (tmp_path / "explanation.json").write_text(json.dumps(doc))
    assert saved_q_ensemble(tmp_path) == 1  # written before Q_omega had members
    doc["config"]["explain"]["mc"]["q_ensemble"] = 5
    (tmp_path / "explanation.json").write_text(json.dumps(doc))
    assert saved_q_ensemble(tmp_path) == 5
