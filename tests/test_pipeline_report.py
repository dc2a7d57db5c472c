"""utility_jax.report.pipeline_report: what report.md says about the explanation."""

from __future__ import annotations

import json

from utility_jax.report.pipeline_report import write_report


def _summary(**extra):
    return {"task": "ant", "delay": 20, "episode_length": 100, "preset": "tiny", "seeds": 2,
            "final_returns": {"SAC agent": (1.0, 0.5)}, **extra}


def test_report_shows_every_seeds_explanation_and_marks_seed_0_when_that_is_all(tmp_path):
    md = write_report(tmp_path, _summary(
        explanation={"pi_hat_return": 3.0},
        explanation_per_seed={"pi_hat_return": [3.0, 5.0], "q_r2_heldout": [0.25, 0.75]}),
        []).read_text().splitlines()
    assert "| metric | seed 0 | seed 1 | mean |" in md
    assert "| pi_hat_return | 3 | 5 | 4 |" in md and "| q_r2_heldout | 0.25 | 0.75 | 0.5 |" in md
    assert json.loads((tmp_path / "report.json").read_text())["explanation_per_seed"][
        "pi_hat_return"] == [3.0, 5.0]
    # A summary from before the per-seed numbers: seed 0's, said to be seed 0's.
    md = write_report(tmp_path, _summary(explanation={"pi_hat_return": 3.0}), []).read_text()
    assert "(seed 0)" in md and "- pi_hat_return: 3" in md and "| metric |" not in md
