"""The `python -m utility_jax.run` command: outputs, kill-and-resume, and bad input."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from utility_jax import run
from utility_jax.checkpoint import latest_checkpoint
from utility_jax.errors import RunDirError

PIPE = ["--task", "point_mass", "--delay", "5", "--episode-length", "10", "--preset", "tiny",
        "--no-progress"]
TINY = PIPE + ["--agent-only"]


def _final_state(run_dir, stage="agent"):
    ckpt = latest_checkpoint(run_dir / stage / "checkpoints")
    raw = ocp.Checkpointer(ocp.StandardCheckpointHandler()).restore((ckpt / "state").absolute())
    return ckpt.name, {k: np.asarray(v) for k, v in raw.items()}


def test_run_writes_run_directory_and_kill_and_resume_equals_uninterrupted(tmp_path, capsys):
    # One configuration for both halves, so that the cut and resumed runs reuse the compiled
    # programs of the full one.
    args = TINY + ["--out", str(tmp_path), "--seeds", "2"]
    d = run.main(args + ["--name", "full"])
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["task"] == "point_mass" and cfg["seeds"] == 2 and cfg["preset"] == "tiny"
    assert cfg["demo_policy"] == "deterministic"
    lines = (d / "agent" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 2  # 2 chunks x 2 seeds
    ev = json.loads((d / "agent" / "evaluation.json").read_text())
    assert len(ev["per_seed_eval_return"]) == 2
    assert ev["std"] == pytest.approx(np.std(ev["per_seed_eval_return"], ddof=1))  # sample std
    assert "agent (SAC) ground-truth return" in (d / "report.md").read_text()

    cut = run.main(args + ["--name", "cut", "--stop-after-chunks", "1"])
    assert not (cut / "agent" / "evaluation.json").exists()
    run.main(["--resume", str(cut), "--no-progress"])
    # The resumed run is still an --agent-only run: no explanation or improvement stage.
    assert not (cut / "explain").exists() and "--agent-only" in (cut / "report.md").read_text()
    name_a, a = _final_state(d)
    name_b, b = _final_state(cut)
    assert name_a == name_b
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert (cut / "agent" / "metrics.jsonl").read_text() == (d / "agent" / "metrics.jsonl").read_text()

    # Resuming a finished agent reuses its evaluation (and keeps its training timing) ...
    ev_path = d / "agent" / "evaluation.json"
    before = ev_path.read_text()
    capsys.readouterr()
    run.main(["--resume", str(d), "--no-progress"])
    assert ev_path.read_text() == before and f"loaded from {ev_path}" in capsys.readouterr().out
    # ... unless the file is unreadable (cut mid-write): then the agent is evaluated again, to the
    # same returns (CPU), and the file is written whole.
    ev_path.write_text(before[: len(before) // 2])
    run.main(["--resume", str(d), "--no-progress"])
    again = json.loads(ev_path.read_text())
    assert "loaded from" not in capsys.readouterr().out
    assert again["per_seed_eval_return"] == ev["per_seed_eval_return"]
    assert again["zero_action"] == ev["zero_action"]


def test_unknown_task_lists_known_tasks(tmp_path):
    with pytest.raises(ValueError, match="ant"):
        run.main(["--task", "antt", "--preset", "tiny", "--out", str(tmp_path)])


def test_resume_of_other_task_is_refused(tmp_path):
    d = run.main(TINY + ["--out", str(tmp_path), "--name", "x", "--stop-after-chunks", "1"])
    with pytest.raises(RunDirError, match="point_mass"):
        run.main(["--resume", str(d), "--task", "ant"])
    with pytest.raises(RunDirError, match="not a run directory"):
        run.main(["--resume", str(tmp_path / "nothing")])
    # Starting a new run under the name of an existing one is refused, and nothing is touched.
    before = {p: p.stat().st_mtime_ns for p in d.rglob("*")}
    with pytest.raises(SystemExit, match=f"--resume {d}"):
        run.main(TINY + ["--out", str(tmp_path), "--name", "x", "--seeds", "2"])
    assert {p: p.stat().st_mtime_ns for p in d.rglob("*")} == before


def test_impossible_budget_is_refused_before_any_work(tmp_path):
    from utility_jax.errors import BudgetError

    with pytest.raises(BudgetError, match="multiple"):
        run.main(TINY + ["--out", str(tmp_path), "--name", "b", "--total-env-steps", "13"])
    assert not (tmp_path / "b").exists()


def test_help_documents_every_option(capsys):
    with pytest.raises(SystemExit):
        run.main(["--help"])
    out = capsys.readouterr().out
    for opt in ("--task", "--seeds", "--resume", "--preset", "--delay", "--episode-length",
                "--demo-policy", "--theta-lr", "--critic-warmup-updates"):
        assert opt in out
    assert jax.default_backend() == "cpu"


@pytest.mark.slow
def test_full_pipeline_end_to_end_and_kill_resume_equals_uninterrupted(tmp_path):
    full = run.main(PIPE + ["--out", str(tmp_path), "--name", "full"])
    rep = json.loads((full / "report.json").read_text())
    assert set(rep["final_returns"]) == {"SAC agent", "SAC continued", "UTILITY"}
    for f in ("report.md", "returns.png", "dual.png", "explain/seed0/explanation.json"):
        assert (full / f).exists(), f
    # Each method's chunks after the first (compile excluded) are timed, and compared per env step.
    for m in ("utility", "sac"):
        t = rep["stage_timing"][m]
        assert t["chunks_run"] == 2 and 0 < t["steady_chunk_s"] <= t["loop_s"]
        assert 0 < t["save_s"] < t["loop_s"] and 0 < t["steady_compute_s"] < t["steady_chunk_s"]
        assert t["env_steps_per_chunk"] > 0
    assert rep["steady_wall_ratio_vs_sac_continued"]["UTILITY"] > 0
    # Killed during the agent stage, then resumed: every later stage runs and ends identically.
    cut = run.main(PIPE + ["--out", str(tmp_path), "--name", "cut", "--stop-after-chunks", "1"])
    assert not (cut / "report.json").exists()
    run.main(["--resume", str(cut), "--no-progress"])
    for stage in ("improve", "continued"):
        name_a, a = _final_state(full, stage)
        name_b, b = _final_state(cut, stage)
        assert name_a == name_b
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), stage


def test_steady_chunk_timing_leaves_out_the_first_chunk():
    from utility_jax.pipeline import steady_chunk_timing

    recs = [{"chunk": c, "seed": s, "env_steps": 100.0 * (c + 1)} for c in range(4) for s in (0, 1)]
    t = steady_chunk_timing({"chunks_run": 3, "first_chunk_s": 10.0, "loop_s": 14.0}, recs)
    # Chunks 1-3 ran here (chunk 0 before a resume): (14 - 10) s over the 2 chunks after the first.
    assert t == {"steady_chunk_s": 2.0, "env_steps_per_chunk": 100.0, "steady_s_per_env_step": 0.02}
    assert steady_chunk_timing({"chunks_run": 1, "first_chunk_s": 1.0, "loop_s": 1.0}, recs) is None
    # With the saves timed (1.5 s over the 3 chunks' saves): the 2 later chunks compute in
    # (14 - 10 - 1.5) / 2 = 1.25 s each, and each chunk's mean save (0.5 s) is added back.
    t = steady_chunk_timing({"chunks_run": 3, "first_chunk_s": 10.0, "loop_s": 14.0,
                             "save_s": 1.5}, recs)
    assert t["steady_compute_s"] == 1.25 and t["save_s_per_chunk"] == 0.5
    assert t["steady_chunk_s"] == 1.75 and t["steady_s_per_env_step"] == pytest.approx(0.0175)


def test_theta_lr_is_validated_recorded_and_reaches_the_hyperparameters(tmp_path):
    """--theta-lr < 0 is refused before any work; a given value is in config.json and in the
    per-seed ImproveHParams the pipeline builds (None keeps ImproveHParams's default)."""
    from utility_jax.improve import ImproveHParams
    from utility_jax.pipeline import PipelineConfig, improve_hparams
    from utility_jax.presets import agent_preset, improve_preset

    with pytest.raises(SystemExit, match="--theta-lr must be >= 0"):
        run.main(TINY + ["--out", str(tmp_path), "--name", "neg", "--theta-lr", "-1e-3"])
    assert not (tmp_path / "neg").exists()
    d = run.main(TINY + ["--out", str(tmp_path), "--name", "t", "--theta-lr", "1e-4",
                         "--stop-after-chunks", "1"])
    assert json.loads((d / "config.json").read_text())["theta_lr"] == 1e-4
    base = PipelineConfig(agent=agent_preset("sac", "tiny"), explain_preset="tiny",
                          improve=improve_preset("tiny"))
    hp = improve_hparams(base, [0.5, 0.25], 2)
    np.testing.assert_allclose(hp.theta_lr, [ImproveHParams().theta_lr] * 2)
    np.testing.assert_allclose(hp.budget, [0.5, 0.25])
    hp = improve_hparams(dataclasses.replace(base, theta_lr=1e-4), 0.0, 3)
    np.testing.assert_allclose(hp.theta_lr, [1e-4] * 3, rtol=1e-6)
    assert hp.budget.shape == (3,) and hp.dual_lr.shape == (3,)


def test_misleading_pair_batch_is_validated_and_reaches_the_explain_config(tmp_path,
                                                                          monkeypatch):
    """--misleading-pair-batch N is the explanation's MisleadingConfig.pair_batch (the
    preset's without it); a negative value is refused before anything runs."""
    from utility_jax import pipeline
    from utility_jax.pipeline import PipelineConfig, explain_config
    from utility_jax.presets import agent_preset, improve_preset

    with pytest.raises(SystemExit, match="--misleading-pair-batch must be >= 0"):
        run.main(TINY + ["--out", str(tmp_path), "--name", "neg", "--misleading-pair-batch",
                         "-1"])
    assert not (tmp_path / "neg").exists()
    seen = []

    def stop(env, pcfg, *a, **k):
        seen.append(pcfg)
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_after_agent", stop)
    with pytest.raises(KeyboardInterrupt):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "pb", "--misleading-pair-batch", "5"])
    assert seen[0].misleading_pair_batch == 5
    assert explain_config(seen[0]).misleading.pair_batch == 5
    base = PipelineConfig(agent=agent_preset("sac", "tiny"), explain_preset="tiny",
                          improve=improve_preset("tiny"))
    assert explain_config(base).misleading.pair_batch == 32  # the tiny preset's


def test_critic_warmup_updates_is_validated_recorded_and_reaches_the_improve_config(tmp_path):
    """--critic-warmup-updates < 0 is refused before any work; a given value is in config.json
    and in the improvement stage's ImproveConfig (None keeps the preset's 0)."""
    with pytest.raises(SystemExit, match="--critic-warmup-updates must be >= 0"):
        run.main(TINY + ["--out", str(tmp_path), "--name", "neg", "--critic-warmup-updates", "-1"])
    assert not (tmp_path / "neg").exists()
    d = run.main(TINY + ["--out", str(tmp_path), "--name", "w", "--critic-warmup-updates", "64",
                         "--stop-after-chunks", "1"])
    assert json.loads((d / "config.json").read_text())["critic_warmup_updates"] == 64
    assert run.improve_config("tiny", run.RunArgs()).critic_warmup_updates == 0
    args = run.RunArgs(critic_warmup_updates=64, improve_chunks=3)
    icfg = run.improve_config("tiny", args)
    assert icfg.critic_warmup_updates == 64
    per_chunk = icfg.sac.steps_per_chunk * icfg.env_steps_per_iteration
    assert icfg.sac.total_env_steps == icfg.sac.learning_starts + 3 * per_chunk


def test_hypergradient_baseline_is_recorded_and_reaches_the_improve_config(tmp_path):
    """--hypergradient-baseline mean is in config.json and in the ImproveConfig (None keeps the
    paper's estimator); an ImproveConfig with another value is refused by validate()."""
    import dataclasses

    d = run.main(TINY + ["--out", str(tmp_path), "--name", "hb", "--hypergradient-baseline",
                         "mean", "--stop-after-chunks", "1"])
    assert json.loads((d / "config.json").read_text())["hypergradient_baseline"] == "mean"
    assert run.improve_config("tiny", run.RunArgs()).hypergradient_baseline is None
    icfg = run.improve_config("tiny", run.RunArgs(hypergradient_baseline="mean"))
    assert icfg.hypergradient_baseline == "mean"
    with pytest.raises(ValueError, match="hypergradient_baseline must be None or 'mean'"):
        dataclasses.replace(icfg, hypergradient_baseline="median").validate()


def test_improve_init_alpha_is_validated_recorded_and_reaches_the_hyperparameters(tmp_path):
    """--improve-init-alpha <= 0 is refused before any work; a given value is in config.json,
    and in the per-seed ImproveHParams, where only the inner SAC's starting temperature changes
    (test_improve checks that the stage starts from it)."""
    from utility_jax.improve import ImproveHParams
    from utility_jax.pipeline import PipelineConfig, improve_hparams
    from utility_jax.presets import agent_preset, improve_preset

    for bad in ("0", "-0.1"):
        with pytest.raises(SystemExit, match="--improve-init-alpha must be > 0"):
            run.main(TINY + ["--out", str(tmp_path), "--name", "neg",
                             "--improve-init-alpha", bad])
    assert not (tmp_path / "neg").exists()
    d = run.main(TINY + ["--out", str(tmp_path), "--name", "a", "--improve-init-alpha", "0.1",
                         "--stop-after-chunks", "1"])
    assert json.loads((d / "config.json").read_text())["improve_init_alpha"] == 0.1
    base = PipelineConfig(agent=agent_preset("sac", "tiny"), explain_preset="tiny",
                          improve=improve_preset("tiny"))
    default = improve_hparams(base, 0.0, 2)
    np.testing.assert_allclose(default.sac.init_alpha, [ImproveHParams().sac.init_alpha] * 2)
    hp = improve_hparams(dataclasses.replace(base, improve_init_alpha=0.1), 0.0, 2)
    np.testing.assert_allclose(hp.sac.init_alpha, [0.1] * 2, rtol=1e-6)
    from_agent = dataclasses.replace(base, improve_init_alpha="agent")
    np.testing.assert_allclose(improve_hparams(from_agent, 0.0, 2, [0.2, 0.05]).sac.init_alpha,
                               [0.2, 0.05], rtol=1e-6)
    with pytest.raises(ValueError, match="needs the agents' temperatures"):
        improve_hparams(from_agent, 0.0, 2)
    same = jax.tree_util.tree_map(lambda a, b: bool(np.all(a == b)),
                                  hp._replace(sac=hp.sac._replace(init_alpha=0.0)),
                                  default._replace(sac=default.sac._replace(init_alpha=0.0)))
    assert all(jax.tree_util.tree_leaves(same))


def test_agent_final_alpha_takes_each_seeds_last_chunk_and_names_a_missing_seed():
    from utility_jax.pipeline import agent_final_alpha

    rows = [{"chunk": c, "seed": s, "alpha": 1.0 / (c + 1) + s} for c in range(3) for s in (3, 4)]
    np.testing.assert_allclose(agent_final_alpha(rows, 3, 2), [1 / 3 + 3, 1 / 3 + 4], rtol=1e-6)
    with pytest.raises(ValueError, match=r"seed\(s\) \[5\]"):
        agent_final_alpha(rows, 4, 2)
    with pytest.raises(ValueError, match="only a SAC agent"):
        agent_final_alpha([{"chunk": 0, "seed": 0, "eval_return": 1.0}], 0, 1)


@pytest.mark.slow
def test_improve_init_alpha_agent_starts_each_seed_at_its_own_agents_temperature(tmp_path,
                                                                                 capsys):
    """--improve-init-alpha agent: refused for an agent without a temperature; otherwise each
    seed's inner SAC starts at its own SAC agent's last recorded alpha (seeds 1 and 2 here)."""
    from utility_jax.report.metrics import read_jsonl

    with pytest.raises(SystemExit, match="needs a SAC agent"):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "td3", "--agent-algo", "td3",
                         "--improve-init-alpha", "agent"])
    assert not (tmp_path / "td3").exists()
    d = run.main(PIPE + ["--out", str(tmp_path), "--name", "ag", "--seed", "1", "--seeds", "2",
                         "--methods", "constraint-only", "--improve-init-alpha", "agent"])
    assert json.loads((d / "config.json").read_text())["improve_init_alpha"] == "agent"
    agent = read_jsonl(d / "agent" / "metrics.jsonl")
    last = max(r["chunk"] for r in agent)
    alphas = [next(r["alpha"] for r in agent if r["chunk"] == last and r["seed"] == s)
              for s in (1, 2)]
    assert alphas[0] != alphas[1] and 1.0 not in alphas  # per seed, not the default
    assert (f"inner temperature from {[round(a, 4) for a in alphas]}"
            in capsys.readouterr().out)


def test_irl_options_set_ml_irl_and_a_resume_cannot_change_them(tmp_path):
    """--irl-iterations N: the explanation runs N ML-IRL iterations (tiny preset: 3 by default,
    each 4 envs x 10 vector steps after 32 warm-up steps); --irl-objective episode is the
    explanation's IRLConfig.objective, --irl-reward-lr its reward network's Adam step,
    --irl-reward-init-scale the factor on its initial output layer, --irl-alpha its inner SAC's
    fixed temperature; config.json keeps them,
    and a resume that gives another value is refused (the explanations were made with
    these)."""
    with pytest.raises(SystemExit, match="--irl-iterations must be >= 1"):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "bad", "--irl-iterations", "0"])
    with pytest.raises(SystemExit, match="--irl-reward-lr must be > 0"):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "bad", "--irl-reward-lr", "0"])
    with pytest.raises(SystemExit, match="--irl-reward-init-scale must be >= 0"):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "bad", "--irl-reward-init-scale",
                         "-1"])
    with pytest.raises(SystemExit, match="--irl-alpha must be > 0"):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "bad", "--irl-alpha", "0"])
    with pytest.raises(SystemExit):
        run.main(PIPE + ["--out", str(tmp_path), "--name", "bad", "--irl-objective", "sum"])
    assert not (tmp_path / "bad").exists()
    d = run.main(PIPE + ["--out", str(tmp_path), "--name", "it2", "--methods", "constraint-only",
                         "--irl-iterations", "2", "--irl-objective", "episode",
                         "--irl-reward-lr", "3e-4", "--irl-reward-init-scale", "0",
                         "--irl-alpha", "0.3"])
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["irl_iterations"] == 2 and cfg["irl_objective"] == "episode"
    assert cfg["irl_reward_lr"] == 3e-4 and cfg["irl_reward_init_scale"] == 0.0
    ex = json.loads((d / "explain" / "seed0" / "explanation.json").read_text())
    assert ex["config"]["explain"]["irl"]["objective"] == "episode"
    assert ex["config"]["hparams"]["irl"]["reward_lr"] == pytest.approx(3e-4)
    assert ex["config"]["hparams"]["irl"]["reward_weight_decay"] == pytest.approx(1e-3)
    assert ex["config"]["hparams"]["irl"]["reward_init_scale"] == 0.0
    # --irl-alpha: ML-IRL's inner SAC at that fixed temperature (alpha_lr stays 0).
    assert cfg["irl_alpha"] == 0.3
    assert ex["config"]["hparams"]["irl"]["sac"]["init_alpha"] == pytest.approx(0.3)
    assert ex["config"]["hparams"]["irl"]["sac"]["alpha_lr"] == 0.0
    ex = ex["metrics"]
    assert ex["irl_iterations"] == 2 and ex["irl_env_steps"] == 32 + 2 * 4 * 10
    rows = (d / "explain" / "seed0" / "irl_metrics.jsonl").read_text().splitlines()
    assert len(rows) == 2 and "pi_hat_alive_fraction" in json.loads(rows[0])
    with pytest.raises(RunDirError, match="irl_iterations=2, not 3"):
        run.main(["--resume", str(d), "--no-progress", "--irl-iterations", "3"])
    with pytest.raises(RunDirError, match="irl_objective='episode', not 'step'"):
        run.main(["--resume", str(d), "--no-progress", "--irl-objective", "step"])
    with pytest.raises(RunDirError, match="irl_reward_lr=0.0003, not 0.001"):
        run.main(["--resume", str(d), "--no-progress", "--irl-reward-lr", "1e-3"])
    with pytest.raises(RunDirError, match="irl_reward_init_scale=0.0, not 1.0"):
        run.main(["--resume", str(d), "--no-progress", "--irl-reward-init-scale", "1"])
    with pytest.raises(RunDirError, match="irl_alpha=0.3, not 1.0"):
        run.main(["--resume", str(d), "--no-progress", "--irl-alpha", "1"])


@pytest.mark.slow
def test_theta_lr_zero_freezes_the_shaping_and_resume_keeps_it(tmp_path):
    """--theta-lr 0: r_theta stays r in every chunk of shaping only (with the default step it
    moves: -0.09 and -0.14 per step on this tiny run), and a resumed run that adds a method
    keeps the option."""
    d = run.main(PIPE + ["--out", str(tmp_path), "--name", "z", "--methods", "shaping-only",
                         "--theta-lr", "0"])
    rows = [json.loads(ln) for ln in (d / "shaping-only" / "metrics.jsonl").open()]
    assert rows and all(r["shaping_minus_r"] == 0.0 for r in rows)
    run.main(["--resume", str(d), "--no-progress", "--methods", "shaping-only",
              "shaping-no-diff"])
    rows = [json.loads(ln) for ln in (d / "shaping-no-diff" / "metrics.jsonl").open()]
    assert rows and all(r["shaping_minus_r"] == 0.0 for r in rows)
    assert json.loads((d / "config.json").read_text())["theta_lr"] == 0.0
