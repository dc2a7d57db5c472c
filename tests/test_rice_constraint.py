"""RICE + constraint: the cost is built on RICE's critical pairs (c = c_max there, 0 far away)
and its budget is the agent's own discounted cost; the CLI runs it with other methods."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from utility_jax import run
from utility_jax.agents.sac import SACHParams, make_nets, sac_init
from utility_jax.baselines import method_config
from utility_jax.baselines.rice import critical_pairs, rice_explain
from utility_jax.baselines.rice_constraint import rice_cost
from utility_jax.envs import make_env
from utility_jax.explain.cost import cost_fn


def test_rice_cost_is_cmax_at_the_critical_pairs_and_zero_far_away():
    env = make_env("point_mass", delay=5, episode_length=10)
    nets = make_nets(env.observation_size, env.action_size, (16, 16))
    params = sac_init(nets, jax.random.PRNGKey(0), env.observation_size, SACHParams())[0]
    cfg = method_config("rice", "tiny")
    key = jax.random.PRNGKey(3)
    cost, jc, diag = jax.jit(lambda k: rice_cost(env, nets, params.actor, k, num_demos=4,
                                                 discount=0.99, rice_cfg=cfg))(key)
    # The same key gives the same critical pairs as rice_explain itself.
    pool = rice_explain(env, nets, params.actor, jax.random.split(key)[0], cfg).pool
    obs, act = critical_pairs(pool)
    c = cost_fn(cost, obs, act)
    np.testing.assert_allclose(np.asarray(c), float(cost.c_max), rtol=1e-5)
    far = cost_fn(cost, obs + 1e3, act)
    assert np.all(np.asarray(far) == 0.0)
    assert cost.centers.shape[0] == cfg.pool_size and diag["critical_pairs"] == cfg.pool_size
    assert np.isfinite(float(jc)) and float(jc) >= 0.0


@pytest.mark.slow
def test_run_methods_list_runs_each_method_and_reports_it(tmp_path):
    argv = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
            "--no-progress", "--out", str(tmp_path), "--name", "m", "--seeds", "2",
            "--methods", "sac", "lir", "rice-constraint"]
    d = run.main(argv)
    rep = json.loads((d / "report.json").read_text())
    assert set(rep["final_returns"]) == {"SAC agent", "SAC continued", "LIR", "RICE+constraint"}
    assert rep["methods"] == ["sac", "lir", "rice-constraint"]
    for sub in ("continued", "lir", "rice-constraint"):
        assert (d / sub / "metrics.jsonl").exists(), sub
    # RICE+constraint has its own budget (from RICE's cost), and ran no shaping (no shaping.png).
    assert len(rep["method_budgets"]["rice-constraint"]) == 2
    assert all(b >= 0.0 for b in rep["method_budgets"]["rice-constraint"])
    assert all(len(v) == 2 for v in rep["final_returns_per_seed"].values())
    for i in (0, 1):  # the vmapped explanation wrote one report per seed, each in report.json
        ex = json.loads((d / "explain" / f"seed{i}" / "explanation.json").read_text())
        assert rep["explanation_per_seed"]["pi_hat_return"][i] == ex["metrics"]["pi_hat_return"]
    assert "shaping.png" not in (d / "report.md").read_text()
    assert set(rep["wall_ratio_vs_sac_continued"]) == {"LIR", "RICE+constraint"}
    # Resuming the finished run reruns nothing and reports the same numbers.
    run.main(["--resume", str(d), "--no-progress"])
    rep2 = json.loads((d / "report.json").read_text())
    assert rep2["final_returns"] == rep["final_returns"]


def test_unknown_method_is_refused_before_any_work(tmp_path):
    with pytest.raises(SystemExit):
        run.main(["--task", "point_mass", "--preset", "tiny", "--out", str(tmp_path),
                  "--methods", "utilty"])
    assert not any(tmp_path.iterdir())


def test_sac_only_methods_are_refused_for_other_agents_before_any_work(tmp_path):
    # RICE, SIL and LIR fine-tune TD3/PPO agents with their own algorithm; RICE+constraint is
    # still SAC-only.
    with pytest.raises(SystemExit, match="--agent-algo sac"):
        run.main(["--task", "point_mass", "--preset", "tiny", "--out", str(tmp_path),
                  "--agent-algo", "td3", "--methods", "utility", "rice", "rice-constraint"])
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_ppo_agent_is_explained_and_improved_as_a_black_box(tmp_path):
    d = run.main(["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset",
                  "tiny", "--no-progress", "--out", str(tmp_path), "--name", "ppo",
                  "--agent-algo", "ppo", "--methods", "sac", "constraint-only"])
    rep = json.loads((d / "report.json").read_text())
    assert set(rep["final_returns"]) == {"PPO agent", "PPO continued", "constraint only"}
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["agent_algo"] == "ppo" and "unroll_length" in cfg["agent"]
    # PPO continued spent the same env steps as the other baselines would.
    recs = [json.loads(x) for x in (d / "continued" / "metrics.jsonl").read_text().splitlines()]
    agent_steps = cfg["agent"]["total_env_steps"]
    assert recs[-1]["env_steps"] - agent_steps == rep["baseline_env_steps"]
