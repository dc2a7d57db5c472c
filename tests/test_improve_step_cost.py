"""benchmarks/improve_step_cost.py: the record a cut call keeps (its full run is a GPU benchmark;
on the 2-core CPU ant's two compiles alone take about 4 minutes, so only a tiny point_mass run is
tested whole, and that one is marked slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from experiment_scripts import load_benchmark

bench = load_benchmark("improve_step_cost")


def test_each_timed_chunk_pair_rewrites_the_record_and_only_the_last_is_complete(tmp_path):
    out = tmp_path / "step_cost.json"
    res = {"seeds": 3, "env_steps_per_chunk_per_seed": 1000, "timed_chunks": 3}
    u, s = [], []
    bench._write(out, res, u, s, None, partial=True)
    rec = json.loads(out.read_text())
    assert rec["partial"] and rec["timed_chunks_done"] == 0
    assert "steady_ratio_utility_vs_sac_continued" not in rec

    m = {"eval_return": np.array([1.0, 2.0, 3.0])}
    for ut, st in ((2.0, 1.0), (3.0, 2.0), (10.0, 2.5)):
        u.append(ut)
        s.append(st)
        bench._write(out, res, u, s, m, partial=len(u) < 3)
        rec = json.loads(out.read_text())
        assert rec["timed_chunks_done"] == len(u) and rec["partial"] == (len(u) < 3)
    # medians 3.0 and 2.0: the ratio is of medians (one slow chunk does not move it)
    assert rec["steady_ratio_utility_vs_sac_continued"] == pytest.approx(1.5)
    assert (rec["utility_chunk_median_s"], rec["sac_continued_chunk_median_s"]) == (3.0, 2.0)
    assert rec["ratio_per_chunk"] == pytest.approx([2.0, 1.5, 4.0])
    assert rec["utility_env_steps_per_s"] == pytest.approx(3 * 1000 / 3.0)
    assert rec["sac_continued_env_steps_per_s"] == pytest.approx(3 * 1000 / 2.0)
    assert rec["utility_eval_return_last"] == [1.0, 2.0, 3.0]
    assert [p.name for p in tmp_path.iterdir()] == ["step_cost.json"]  # no temporary left


def test_no_timed_chunk_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--chunks", "0"])
    assert "--chunks must be at least 1" in capsys.readouterr().err


@pytest.mark.slow
def test_a_whole_tiny_run_records_each_phase_and_a_complete_ratio(tmp_path):
    """The whole benchmark on point_mass at the tiny preset (about a minute on the 2-core CPU):
    the record carries each phase's time (what a cut device call keeps) and one full chunk pair."""
    out = tmp_path / "step_cost.json"
    rec = bench.main(["--task", "point_mass", "--preset", "tiny", "--seeds", "1", "--chunks", "1",
                      "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rec))
    assert not rec["partial"] and rec["timed_chunks_done"] == 1
    assert rec["setup_s"] > 0 and rec["utility_first_call_s"] > 0
    assert rec["sac_continued_first_call_s"] > 0 and rec["reinit_s"] > 0
    assert rec["steady_ratio_utility_vs_sac_continued"] == pytest.approx(
        rec["utility_chunk_s"][0] / rec["sac_continued_chunk_s"][0])
