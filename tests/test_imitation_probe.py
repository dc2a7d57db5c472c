"""experiments/imitation_probe.py: a rerun with the same output file goes on where it stopped."""

from __future__ import annotations

import json

import pytest
from experiment_scripts import load_experiment

from utility_jax import run

TINY_AGENT = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset",
              "tiny", "--no-progress", "--agent-only", "--seeds", "1"]


def test_rerun_skips_the_variants_its_file_holds_and_adds_the_others(tmp_path, capsys,
                                                                     monkeypatch):
    probe = load_experiment("imitation_probe")
    d = run.main(TINY_AGENT + ["--out", str(tmp_path), "--name", "a"])
    out = tmp_path / "imitation.json"
    args = ["--agent-run", str(d), "--preset", "tiny", "--num-demos", "2", "--out", str(out)]
    first = probe.main(args + ["--variants", "base"])
    assert list(first["variants"]) == ["base"]
    second = probe.main(args + ["--variants", "base", "episode"])
    assert "base: already in" in capsys.readouterr().out
    assert list(second["variants"]) == ["base", "episode"]
    assert second["variants"]["base"] == first["variants"]["base"]  # kept, not recomputed
    assert [second["variants"][v]["objective"] for v in ("base", "episode")] == ["step", "episode"]
    # Each variant says the commit it ran at: a file written before that did reads as its own.
    assert second["variants"]["episode"]["commit"] == second["commit"]
    older = json.loads(out.read_text())
    del older["variants"]["base"]["commit"]
    out.write_text(json.dumps({**older, "commit": "0ld"}))
    assert probe.main(args + ["--variants", "base"])["variants"]["base"]["commit"] == "0ld"
    out.write_text(json.dumps(second))
    # Each variant keeps ML-IRL's per-iteration curve, one value per iteration, and its falls.
    for v in second["variants"].values():
        its = v["iterations"]
        assert {k: len(c) for k, c in v["curve"].items()} == dict.fromkeys(probe.CURVE_KEYS, its)
        assert v["curve"]["pi_hat_alive_fraction"][-1] == v["pi_hat_alive_fraction_last"]
        assert v["fell_at"] is None or 1 <= v["fell_at"] <= its
    # imitation_curves.py puts them side by side: one row per variant, a table and a figure.
    rows = load_experiment("imitation_curves").main([str(out), "--out", str(tmp_path / "c")])
    assert [r["variant"] for r in rows] == ["base", "episode"]
    base_level = second["variants"]["base"]["curve"]["train_reward"]
    assert rows[0]["level_min"] == min(base_level) and rows[0]["level_last"] == base_level[-1]
    assert (tmp_path / "c" / "curves.png").stat().st_size > 0
    assert "| episode | episode |" in (tmp_path / "c" / "curves.md").read_text()
    assert json.loads(out.read_text())["variants"].keys() == {"base", "episode"}
    # A file of another probe (here: other demonstrations) is not taken over.
    other = json.loads(out.read_text())
    out.write_text(json.dumps({**other, "num_demos": 3}))
    third = probe.main(args + ["--variants", "base"])
    assert list(third["variants"]) == ["base"]
    # A variant's IRLHParams overrides reach ML-IRL, and its record says them.
    monkeypatch.setitem(probe.VARIANTS, "zero", {"reward_lr": 1e-4, "reward_init_scale": 0.0})
    zero = probe.main(args + ["--variants", "zero"])["variants"]["zero"]
    assert (zero["reward_lr"], zero["reward_init_scale"]) == (pytest.approx(1e-4), 0.0)
    assert third["variants"]["base"]["reward_init_scale"] == 1.0


def test_curves_refuse_a_file_without_curves(tmp_path):
    curves = load_experiment("imitation_curves")
    old = {"task": "hopper", "variants": {"base": {"pi_hat_return": 1.0}}}  # before session 55
    with pytest.raises(ValueError, match="no variant in this file has ML-IRL's curve"):
        curves.summary_rows(old)


def test_a_ppo_agents_bundle_demonstrates_that_agents_deterministic_policy(tmp_path):
    """--bundle of a PPO agent (Table 4): D is the PPO actor's deterministic policy, tanh(loc),
    not a SAC policy read from the same leaves; the record says the agent's algorithm."""
    import jax
    import numpy as np

    from utility_jax import portable
    from utility_jax.agents.algos import policy_fn
    from utility_jax.explain.demos import black_box, collect_demos

    d = run.main(TINY_AGENT + ["--agent-algo", "ppo", "--out", str(tmp_path), "--name", "p"])
    bundle = portable.export_bundle(d, tmp_path / "p.tgz", agent_only=True)
    res = load_experiment("imitation_probe").main(
        ["--bundle", str(bundle), "--preset", "tiny", "--num-demos", "2", "--variants", "base",
         "--out", str(tmp_path / "p.json")])
    assert res["agent_algo"] == "ppo"
    env, agent, actors, _ = portable.bundle_actors(bundle)
    actor = jax.tree_util.tree_map(lambda x: x[0], actors)
    k_demo = jax.random.split(jax.random.PRNGKey(0), 3)[0]
    demos = collect_demos(env, black_box(policy_fn(agent, deterministic=True), actor), k_demo, 2)
    assert res["variants"]["base"]["agent_return"] == pytest.approx(
        float(np.mean(demos.returns())), rel=1e-5)
