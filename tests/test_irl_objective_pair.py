"""experiments/irl_objective_pair.py: the two ML-IRL objectives paired seed by seed."""

from __future__ import annotations

import json
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import irl_objective_pair as iop  # noqa: E402


def _write_run(root: Path, name: str, objective: str, pi_hat: tuple[float, float],
               fall_at: int | None, agent_offset: float = 0.0, reward_lr: float = 1e-3) -> Path:
    """A run of seeds 0 and 1 with 12 ML-IRL iterations: a stochastic return rising 10 per
    iteration, then at ``fall_at`` (1-based; seed 0 only) dropping to -3 for good; the level
    -0.5 per iteration; J = iteration / 2; alpha 1 and entropy 2."""
    d = root / name
    (d / "agent").mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"task": "walker2d"}))
    lines = [{"seed": s, "env_steps": 1e5 * (c + 1), "eval_return": 50.0 * (c + 1) + s
              + agent_offset} for c in range(2) for s in range(2)]
    (d / "agent" / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    for s in range(2):
        e = d / "explain" / f"seed{s}"
        e.mkdir(parents=True)
        (e / "explanation.json").write_text(json.dumps({
            "metrics": {"pi_hat_return": pi_hat[s], "agent_return": 100.0 + s,
                        "log_likelihood": -1.0 - s, "action_error": 0.5},
            "config": {"explain": {"irl": {"objective": objective}},
                       "hparams": {"irl": {"reward_lr": reward_lr}}}}))
        rows = []
        for k in range(12):
            fallen = s == 0 and fall_at is not None and k + 1 >= fall_at
            rows.append({"iteration": k + 1,
                         "pi_hat_return_stochastic": -3.0 if fallen else 10.0 * (k + 1),
                         "train_reward": -0.5 * (k + 1), "irl_objective": (k + 1) / 2,
                         "pi_hat_alive_fraction": 0.1 if fallen else 1.0,
                         "alpha": 1.0, "entropy": 2.0})
        (e / "irl_metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return d


def test_the_seeds_are_paired_and_the_fall_read_as_documented(tmp_path):
    src = tmp_path / "runs"
    _write_run(src, "cell", "episode", (30.0, 50.0), fall_at=None)
    _write_run(src, "cell+utility", "episode", (0.0, 0.0), fall_at=None)  # a method's copy
    _write_run(src, "from_bundle", "step", (10.0, 20.0), fall_at=9)
    with tarfile.open(tmp_path / "runs.tgz", "w:gz") as tf:
        tf.add(src / "cell", arcname="cell")
        tf.add(src / "cell+utility", arcname="cell+utility")
    p = iop.main([str(tmp_path / "runs.tgz"), str(src / "from_bundle"),
                  "--out", str(tmp_path / "out")])
    step, episode = p["runs"]  # the run at the defaults is the reference, whatever the order
    assert (step["run"], step["variant"]) == ("from_bundle", "step")
    assert (episode["run"], episode["variant"]) == ("cell", "episode")
    assert p["pi_hat_difference"]["of"] == "episode - step"
    assert p["pi_hat_difference"]["per_seed"] == [20.0, 30.0]
    assert p["pi_hat_difference"]["mean"] == 25.0
    assert p["pi_hat_difference"]["ci95"] == [20.0, 30.0]  # two seeds: their min and max
    s0 = step["seeds"][0]
    assert (s0["fell_at"], s0["recovered"]) == (9, False)
    # The iteration before the fall: 8, where J = 4 (its largest so far), level -4 + 1 * 2.
    assert s0["pre_fall_iteration"] == 8 and s0["pre_fall_objective"] == 4.0
    assert s0["pre_fall_objective_max"] == 4.0 and s0["pre_fall_living_reward"] == -2.0
    assert (s0["level_min"], s0["level_min_at"], s0["level_last"]) == (-6.0, 12, -6.0)
    assert s0["alive_min"] == 0.1
    e1 = episode["seeds"][1]
    assert e1["fell_at"] is None and e1["pre_fall_iteration"] == 12
    assert e1["pre_fall_living_reward"] == pytest.approx(-4.0)
    assert p["summary"]["step"]["falls"] == 1 and p["summary"]["step"]["fallen_at_end"] == 1
    assert p["summary"]["episode"]["falls"] == 0
    assert p["summary"]["episode"]["pi_hat_std"] == pytest.approx(np.std([30, 50], ddof=1))
    md = (tmp_path / "out" / "pair.md").read_text()
    assert "| 0 | 100.0 | step | 100.0 | 10.0 |" in md and "9 (no)" in md
    assert "episode - step: +25.0 [+20.0, +30.0]" in md
    assert (tmp_path / "out" / "pair.png").stat().st_size > 0
    saved = json.loads((tmp_path / "out" / "pair.json").read_text())
    assert saved["summary"] == p["summary"]


def test_runs_that_cannot_be_paired_are_refused_with_the_reason(tmp_path):
    _write_run(tmp_path / "a", "cell", "episode", (1.0, 2.0), fall_at=None)
    _write_run(tmp_path / "a", "other_agent", "step", (1.0, 2.0), fall_at=None,
               agent_offset=1.0)
    with pytest.raises(SystemExit, match="do not have the same agents"):
        iop.main([str(tmp_path / "a"), "--out", str(tmp_path / "out")])
    _write_run(tmp_path / "b", "cell", "episode", (1.0, 2.0), fall_at=None)
    with pytest.raises(SystemExit, match=r"two explained runs .*\[\('cell', 'episode'\)\]"):
        iop.main([str(tmp_path / "b"), "--out", str(tmp_path / "out")])
    _write_run(tmp_path / "b", "again", "episode", (1.0, 2.0), fall_at=None)
    with pytest.raises(SystemExit, match="of different ML-IRL variants"):
        iop.main([str(tmp_path / "b"), "--out", str(tmp_path / "out")])
    _write_run(tmp_path / "b", "step", "step", (1.0, 2.0), fall_at=None)
    three = r"found \[\('again', 'episode'\), \('cell', 'episode'\), \('step', 'step'\)\]"
    with pytest.raises(SystemExit, match=three):
        iop.main([str(tmp_path / "b"), "--out", str(tmp_path / "out")])
    with pytest.raises(SystemExit, match="does not exist"):
        iop.main([str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")])


def test_seeds_explained_with_different_objectives_are_refused(tmp_path):
    d = _write_run(tmp_path, "cell", "episode", (1.0, 2.0), fall_at=None)
    ex = d / "explain" / "seed1" / "explanation.json"
    e = json.loads(ex.read_text())
    e["config"]["explain"]["irl"]["objective"] = "step"
    ex.write_text(json.dumps(e))
    with pytest.raises(ValueError, match=r"variants \['episode', 'step'\]"):
        iop.read_run(d)


def test_a_reward_step_is_a_variant_of_its_own_and_the_defaults_are_the_reference(tmp_path):
    """Two runs of the per-step objective, one with --irl-reward-lr 1e-4: labelled apart, the
    run at IRLHParams's default step is the reference though given second."""
    from utility_jax.explain.irl import IRLHParams

    assert iop.DEFAULT_REWARD_LR == IRLHParams().reward_lr
    small = _write_run(tmp_path, "small", "step", (9.0, 9.0), fall_at=None, reward_lr=1e-4)
    default = _write_run(tmp_path, "default", "step", (4.0, 5.0), fall_at=None)
    p = iop.pair([iop.read_run(small), iop.read_run(default)])
    assert [r["variant"] for r in p["runs"]] == ["step", "step, reward lr 0.0001"]
    assert p["pi_hat_difference"]["per_seed"] == [5.0, 4.0]
    assert set(p["summary"]) == {"step", "step, reward lr 0.0001"}


def test_a_zero_reward_init_is_labelled_and_older_explanations_read_as_the_default():
    """The label names IRLHParams.reward_init_scale where it is not 1; an explanation.json
    written before that field existed reads as 1."""
    from utility_jax.explain.irl import IRLHParams

    def ex(**irl):
        return {"config": {"explain": {"irl": {"objective": "step"}}, "hparams": {"irl": irl}}}

    assert IRLHParams().reward_init_scale == 1.0
    assert iop.variant(ex(reward_lr=1e-3)) == "step"
    assert iop.variant(ex(reward_lr=1e-4, reward_init_scale=0.0)) == (
        "step, reward lr 0.0001, reward init x0")
    assert iop.variant(ex(reward_lr=1e-3, reward_init_scale=1.0)) == "step"
