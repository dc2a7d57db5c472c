"""benchmarks/improve_step_cost.py: the record a cut call keeps (its full run is a GPU benchmark;
on the 2-core CPU ant's two compiles alone take about 4 minutes, so only a tiny point_mass run is
tested whole, and that one is marked slow)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from experiment_scripts import load_benchmark

bench = load_benchmark("improve_step_cost")


def test_each_timed_chunk_rewrites_the_record_and_only_the_last_is_complete(tmp_path):
    out = tmp_path / "step_cost.json"
    res = {"seeds": 3, "env_steps_per_chunk_per_seed": 1000, "timed_chunks": 3}
    times = {"sac": [], "utility": [], "rice": []}
    last = {}
    bench._write(out, res, times, last, partial=True)
    rec = json.loads(out.read_text())
    assert rec["partial"] and rec["timed_chunks_done"] == 0
    assert "steady_ratio_utility_vs_sac_continued" not in rec
    assert "chunk_median_s" not in rec["methods"]["rice"]

    for i, (ut, st, rt) in enumerate(((2.0, 1.0, 4.0), (3.0, 2.0, 4.0), (10.0, 2.5, 5.0))):
        for name, t in (("sac", st), ("utility", ut), ("rice", rt)):
            times[name].append(t)
            last[name] = {"eval_return": np.array([1.0, 2.0, 3.0]) * (i + 1)}
        bench._write(out, res, times, last, partial=i < 2)
        rec = json.loads(out.read_text())
        assert rec["timed_chunks_done"] == i + 1 and rec["partial"] == (i < 2)
    # medians 3.0, 2.0 and 4.0: the ratios are of medians (one slow chunk does not move them)
    per = rec["methods"]
    assert per["utility"]["steady_ratio_vs_sac_continued"] == pytest.approx(1.5)
    assert per["rice"]["steady_ratio_vs_sac_continued"] == pytest.approx(2.0)
    assert per["sac"]["steady_ratio_vs_sac_continued"] == pytest.approx(1.0)
    assert per["rice"]["ratio_per_chunk"] == pytest.approx([4.0, 2.0, 2.0])
    assert per["rice"]["env_steps_per_s"] == pytest.approx(3 * 1000 / 4.0)
    assert per["rice"]["eval_return_last"] == [3.0, 6.0, 9.0]
    assert per["rice"]["label"] == "RICE"
    # the top-level keys of the records before the per-method table, for UTILITY and SAC
    assert rec["steady_ratio_utility_vs_sac_continued"] == pytest.approx(1.5)
    assert (rec["utility_chunk_median_s"], rec["sac_continued_chunk_median_s"]) == (3.0, 2.0)
    assert rec["ratio_per_chunk"] == pytest.approx([2.0, 1.5, 4.0])
    assert rec["utility_env_steps_per_s"] == pytest.approx(3 * 1000 / 3.0)
    assert rec["sac_continued_env_steps_per_s"] == pytest.approx(3 * 1000 / 2.0)
    assert rec["utility_eval_return_last"] == [3.0, 6.0, 9.0]
    assert "rice_chunk_s" not in rec
    assert [p.name for p in tmp_path.iterdir()] == ["step_cost.json"]  # no temporary left


def test_a_cut_chunk_keeps_the_methods_already_timed_in_it(tmp_path):
    """A call cut between two methods of one chunk: the chunks done count only whole rounds,
    and each method's ratio pairs only the chunks both have."""
    out = tmp_path / "step_cost.json"
    res = {"seeds": 1, "env_steps_per_chunk_per_seed": 10, "timed_chunks": 4}
    bench._write(out, res, {"sac": [1.0, 1.0], "lir": [3.0]}, {}, partial=True)
    rec = json.loads(out.read_text())
    assert rec["timed_chunks_done"] == 1
    assert rec["methods"]["lir"]["ratio_per_chunk"] == [3.0]
    assert rec["methods"]["lir"]["steady_ratio_vs_sac_continued"] == 3.0


@pytest.mark.parametrize("argv, message", [
    (["--chunks", "0"], "--chunks must be at least 1"),
    (["--methods", "utility", "ppo"], "unknown method(s) ppo"),
])
def test_bad_arguments_are_refused_before_any_work(capsys, argv, message):
    with pytest.raises(SystemExit):
        bench.main(argv)
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_a_whole_tiny_run_records_each_phase_and_a_complete_ratio(tmp_path):
    """The whole benchmark on point_mass at the tiny preset, every method (a few minutes on the
    2-core CPU): the record carries each phase's time (what a cut device call keeps) and one full
    round of chunks."""
    out = tmp_path / "step_cost.json"
    rec = bench.main(["--task", "point_mass", "--preset", "tiny", "--seeds", "1", "--chunks", "1",
                      "--methods", "utility", "rice", "sil", "lir", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(rec))
    assert not rec["partial"] and rec["timed_chunks_done"] == 1
    assert rec["method_order"] == ["utility", "sac", "rice", "sil", "lir"]
    assert rec["setup_s"] > 0 and rec["utility_first_call_s"] > 0
    assert rec["sac_continued_first_call_s"] > 0 and rec["reinit_s"] > 0
    assert rec["steady_ratio_utility_vs_sac_continued"] == pytest.approx(
        rec["utility_chunk_s"][0] / rec["sac_continued_chunk_s"][0])
    for name in ("rice", "sil", "lir"):
        r = rec["methods"][name]
        assert r["init_first_s"] > 0 and r["init_s"] > 0 and r["first_call_s"] > 0
        assert r["steady_ratio_vs_sac_continued"] == pytest.approx(
            r["chunk_s"][0] / rec["sac_continued_chunk_s"][0])
        assert np.all(np.isfinite(r["eval_return_last"]))
