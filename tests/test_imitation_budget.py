"""experiments/imitation_budget.py: pi_hat against the agent's own curve at ML-IRL's budget."""

from __future__ import annotations

import json
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import imitation_budget as ib  # noqa: E402

IRL_SAC = {"num_envs": 64, "grad_updates_per_step": 4, "learning_starts": 6400}
AGENT = {"num_envs": 256, "grad_updates_per_step": 8, "learning_starts": 10240}


def _write_run(root: Path, name: str = "delayed_walker2d_s2", first_seed: int = 3,
               explained: bool = True) -> Path:
    """A run folder of 2 seeds (first_seed, first_seed + 1): the agent evaluated at 100k, 200k
    and 300k env steps (returns 10, 20, 30, plus 100 for the second seed), ML-IRL for 134,400
    env steps with a stochastic return rising 2 per iteration over 12 iterations."""
    d = root / name
    (d / "agent").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"task": "walker2d", "delay": 20,
                                               "episode_length": 100, "seed": first_seed,
                                               "agent": AGENT}))
    (d / "paper_run_id").write_text("cell-1\n")
    lines = [{"chunk": c, "seed": first_seed + i, "env_steps": 100_000.0 * (c + 1),
              "eval_return": 10.0 * (c + 1) + 100 * i} for c in range(3) for i in range(2)]
    (d / "agent" / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    for i in range(2 if explained else 0):
        e = d / "explain" / f"seed{first_seed + i}"
        e.mkdir(parents=True)
        (e / "explanation.json").write_text(json.dumps({
            "metrics": {"pi_hat_return": 5.0 + i, "irl_env_steps": 134_400},
            "config": {"explain": {"irl": {"sac": IRL_SAC}}}}))
        (e / "irl_metrics.jsonl").write_text("\n".join(
            json.dumps({"iteration": k + 1, "pi_hat_return_stochastic": 2.0 * k + i})
            for k in range(12)) + "\n")
    return d


def test_the_budgets_and_the_curve_are_read_as_documented(tmp_path):
    run = _write_run(tmp_path)
    (tmp_path / "records").mkdir()
    rec = {"run": "cell-1", "improve_env_steps": 65_600,
           "methods": {"constraint-only": {"final_per_seed": [7.0, 8.0]}}}
    other = {"run": "cell-2", "improve_env_steps": 1,
             "methods": {"sac": {"final_per_seed": [0.0, 0.0]}}}
    (tmp_path / "records" / "delayed_walker2d.json").write_text(
        json.dumps({"runs": [other, rec]}))
    row = ib.run_row(run, [tmp_path / "records"])
    s3, s4 = row["seeds"]
    assert (s3["seed"], s4["seed"]) == (3, 4)
    # ML-IRL: (134,400 - 6,400) / 64 * 4 = 8,000 updates; the agent makes them by
    # 10,240 + 8,000 * 256 / 8 = 266,240 env steps.
    assert s3["irl_updates"] == 8000.0 and s3["agent_env_steps_same_updates"] == 266_240.0
    assert ib.agent_updates(266_240, 256, 8, 10_240) == pytest.approx(8000.0)
    assert s3["agent_at_irl_env_steps"] == pytest.approx(13.44)  # between 10 at 100k, 20 at 200k
    assert s4["agent_at_irl_updates"] == pytest.approx(126.624)
    assert s4["agent_final"] == 130.0 and s3["pi_hat"] == 5.0 and s4["pi_hat"] == 6.0
    assert s3["irl_tail_slope"] == pytest.approx(2.0) and s4["irl_stochastic_final"] == 23.0
    # The records of run cell-1 only, per seed by the run's first seed (3).
    assert (s3["constraint_only_final"], s4["constraint_only_final"]) == (7.0, 8.0)
    assert s3["agent_at_irl_plus_improve_env_steps"] == pytest.approx(20.0)  # at 200k
    assert "sac_continued_final" not in s3
    m = ib.summarise(row)
    assert m["pi_hat"] == pytest.approx((5.5, np.std([5.0, 6.0], ddof=1)))


def test_an_archive_reads_as_its_folder_and_incomplete_runs_are_named(tmp_path):
    src = tmp_path / "runs"
    _write_run(src)
    _write_run(src, name="delayed_walker2d_s2+utility")  # a method's copy: not a run of its own
    _write_run(src, name="delayed_hopper_s2", explained=False)
    with tarfile.open(tmp_path / "runs.tgz", "w:gz") as tf:
        tf.add(src, arcname=".")
    got = [ib.main([str(p), "--out", str(tmp_path / f"out{i}")])
           for i, p in enumerate((src, tmp_path / "runs.tgz"))]
    for g in got:
        assert [r["run"] for r in g["runs"]] == ["delayed_walker2d_s2"]
        assert [s["run"] for s in g["skipped"]] == ["delayed_hopper_s2"]
    assert got[0]["runs"][0]["seeds"] == got[1]["runs"][0]["seeds"]
    md = (tmp_path / "out1" / "imitation_budget.md").read_text()
    assert "| delayed_walker2d_s2 | 2 | 80.0 ± 70.7 |" in md
    doc = json.loads((tmp_path / "out1" / "imitation_budget.json").read_text())
    assert doc["runs"][0]["curves"]["4"]["eval_return"] == [110.0, 120.0, 130.0]
    assert (tmp_path / "out1" / "imitation_budget.png").stat().st_size > 10_000
    with pytest.raises(SystemExit, match="does not exist"):
        ib.main([str(tmp_path / "none.tgz"), "--out", str(tmp_path / "x")])


def test_a_fall_is_a_drop_below_a_quarter_of_the_best_once_pi_hat_has_learned(tmp_path):
    """`falls`: the first iteration whose stochastic return is below a quarter of the best so
    far, counted once that best is at least half of the curve's maximum (the first iterations'
    noise around 0 is not a fall, nor a learner that never climbed above its first return), and
    whether the curve is back to 3/4 of that best at the end; a negative curve (halfcheetah's)
    never falls. The run's rows carry it and r_hat's level."""
    assert ib.falls(np.array([3.0, -30.0, 50.0, 100.0, 104.0, 20.0, -3.0, -3.0])) == (6, False)
    assert ib.falls(np.array([3.0, -30.0, 100.0, 20.0, 90.0])) == (4, True)
    assert ib.falls(np.array([3.0, -30.0, 50.0, 100.0, 80.0])) == (None, False)
    assert ib.falls(np.array([-30.0, -20.0, -28.0])) == (None, False)
    # seed 1 of session 57's reward-step probe: a learner that only went down from its first 3.3
    assert ib.falls(np.array([3.3, -10.0, -25.0, -20.0])) == (None, False)
    assert ib.falls(np.array([3.3, 4.0, -25.0, 60.0, 5.0])) == (5, False)
    run = _write_run(tmp_path)
    irl = run / "explain" / "seed3" / "irl_metrics.jsonl"
    irl.write_text("\n".join(json.dumps({"pi_hat_return_stochastic": x, "train_reward": -k})
                             for k, x in enumerate([5.0, 80.0, 1.0])) + "\n")
    s3, s4 = ib.run_row(run)["seeds"]
    assert (s3["irl_fell_at"], s3["irl_recovered"], s3["r_hat_level_last"]) == (3, False, -2.0)
    assert s3["r_hat_level_it40"] == -2.0  # fewer than 40 iterations: the last
    assert s4["irl_fell_at"] is None and s4["r_hat_level_last"] is None  # no train_reward
