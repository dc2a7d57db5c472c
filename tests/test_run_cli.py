"""The `python -m utility_jax.run` command: outputs, kill-and-resume, and bad input."""

from __future__ import annotations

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


def test_run_writes_run_directory(tmp_path):
    d = run.main(TINY + ["--out", str(tmp_path), "--name", "a", "--seeds", "2"])
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["task"] == "point_mass" and cfg["seeds"] == 2 and cfg["preset"] == "tiny"
    assert cfg["demo_policy"] == "deterministic"
    lines = (d / "agent" / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 2  # 2 chunks x 2 seeds
    ev = json.loads((d / "agent" / "evaluation.json").read_text())
    assert len(ev["per_seed_eval_return"]) == 2
    assert "agent (SAC) ground-truth return" in (d / "report.md").read_text()


def test_kill_and_resume_equals_uninterrupted(tmp_path):
    full = run.main(TINY + ["--out", str(tmp_path), "--name", "full"])
    cut = run.main(TINY + ["--out", str(tmp_path), "--name", "cut", "--stop-after-chunks", "1"])
    assert not (cut / "agent" / "evaluation.json").exists()
    run.main(["--resume", str(cut), "--no-progress"])
    # The resumed run is still an --agent-only run: no explanation or improvement stage.
    assert not (cut / "explain").exists() and "--agent-only" in (cut / "report.md").read_text()
    name_a, a = _final_state(full)
    name_b, b = _final_state(cut)
    assert name_a == name_b
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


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
                "--demo-policy"):
        assert opt in out
    assert jax.default_backend() == "cpu"


@pytest.mark.slow
def test_full_pipeline_end_to_end_and_kill_resume_equals_uninterrupted(tmp_path):
    full = run.main(PIPE + ["--out", str(tmp_path), "--name", "full"])
    rep = json.loads((full / "report.json").read_text())
    assert set(rep["final_returns"]) == {"SAC agent", "SAC continued", "UTILITY"}
    for f in ("report.md", "returns.png", "dual.png", "explain/seed0/explanation.json"):
        assert (full / f).exists(), f
    # Killed during the agent stage, then resumed: every later stage runs and ends identically.
    cut = run.main(PIPE + ["--out", str(tmp_path), "--name", "cut", "--stop-after-chunks", "1"])
    assert not (cut / "report.json").exists()
    run.main(["--resume", str(cut), "--no-progress"])
    for stage in ("improve", "continued"):
        name_a, a = _final_state(full, stage)
        name_b, b = _final_state(cut, stage)
        assert name_a == name_b
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), stage
